"""Numbers and tables for people (on stdout; with --json the document replaces them).

A number compared with a limit is printed with the digits that decide the comparison: a peak of
49.998 against a limit of 50 reads '49.998', never '50' (which would read as touching it).
"""

from __future__ import annotations

from typing import cast

import numpy as np
from rich.table import Table

from nncert_cli.spec.loader import Spec

STATUS_STYLE = {"certified": "bold green", "not_certified": "bold red", "inconclusive": "bold yellow"}
DIGITS = 4  # significant digits of a number that decides nothing


TITLE_WIDTH = 110  # the width stdout has off a terminal (cli/app.py)


def titled_table(title: str) -> Table:
    """A table with its title above it, at least as wide as the title: rich wraps a title to its
    table's width, mid-word where one word is longer than a narrow table (a spec name in a
    two-column table read from a pipe)."""
    from rich.markup import escape

    return Table(title=escape(title), title_justify="left", min_width=min(len(title), TITLE_WIDTH))


def fmt(value, digits: int = DIGITS) -> str:
    if value is None:
        return "-"
    v = float(value)
    if not np.isfinite(v):
        return "inf" if v == np.inf else "-"
    return f"{v:.{digits}g}"


def fmt_limit(value) -> str:
    """A limit as the user wrote it (the shortest text that reads back as the same float);
    '-' where there is none (inf or None); an interval [lo, hi] as '[lo, hi]', or '>= lo' /
    '<= hi' with one side free."""
    if isinstance(value, (list, tuple)):
        lo, hi = (fmt_limit(v) for v in value)
        if lo == "-":
            return f"<= {hi}"
        return f">= {lo}" if hi == "-" else f"[{lo}, {hi}]"
    if value is None or not np.isfinite(float(value)):
        return "-"
    text = repr(float(value))
    return text[:-2] if text.endswith(".0") else text


def fmt_against(value, limit) -> str:
    """`value` with as many significant digits as it takes for the printed value to compare
    with the limit as the numbers do (<, = or >), at least DIGITS, at most 17; the limit is
    printed exactly (fmt_limit)."""
    if value is None or limit is None:
        return fmt(value)
    if isinstance(limit, (list, tuple)):  # an interval: the side the value is nearer decides
        sides = [float(b) for b in limit if b is not None and np.isfinite(float(b))]
        if not sides:
            return fmt(value)
        limit = min(sides, key=lambda b: abs(float(value) - b))
    v, lim = float(value), float(limit)
    if not (np.isfinite(v) and np.isfinite(lim)):
        return fmt(v)
    for digits in range(DIGITS, 18):
        text = fmt(v, digits)
        if np.sign(float(text) - lim) == np.sign(v - lim):
            return text
    return fmt(v, 17)


def certificate_table(doc: dict, spec: Spec) -> Table:
    """The certify table: each bound against its limit, and the equilibrium. Where nothing was
    certified the numbers are the last iterate's, and the column says so: they bound nothing."""
    proved = doc["status"] == "certified"
    table = Table()
    table.add_column("signal")
    table.add_column("bound" if proved else "last iterate", justify="right")
    table.add_column("limit", justify="right")
    table.add_column("equilibrium", justify="right")
    observed = doc.get("observed")
    if observed is not None:  # no certificate around x*: what the attacks reached instead
        table.add_column("sign attack reaches", justify="right")
        table.add_column("Monte Carlo reaches", justify="right")
    eq_x = doc["equilibrium"]["x"]
    sides = doc.get("sides")
    for signal in ("x", "y", "u"):
        for i, (b, lim) in enumerate(zip(doc["bounds"][signal], doc["limits"][signal])):
            name = spec.state_names[i] if signal == "x" else f"{signal}[{i}]"
            if not spec.uniform_units:
                name = f"{name} ({spec.unit_names(signal)[i]})"
            star = fmt(eq_x[i]) if signal == "x" else (fmt(doc["equilibrium"]["u"][i]) if signal == "u" else "")
            seen = (
                ()
                if observed is None
                else tuple(_reached(observed[k], signal, i) for k in ("sign_attack", "montecarlo"))
            )
            if isinstance(lim, list):  # an interval: both sides of the bound against it
                lo, hi = (None, None) if sides is None else (sides[signal]["lower"][i], sides[signal]["upper"][i])
                table.add_row(name, _range_cell(lo, hi, lim, proved), fmt_limit(lim), star, *seen)
                continue
            limited = lim is not None and np.isfinite(lim)
            over = limited and b is not None and b > lim
            style = "red" if over else ("green" if limited and proved else "")
            text = fmt_against(b, lim) if limited else fmt(b)
            table.add_row(name, f"[{style}]{text}[/]" if style else text, fmt_limit(lim), star, *seen)
    u_names = [f"u[{i}]" for i in range(len(doc["limits"]["u"]))]
    for k, comb in enumerate(doc["limits"].get("z", [])):
        lo, hi = (None, None) if sides is None else (sides["z"][k]["lower"], sides["z"][k]["upper"])
        table.add_row(
            f"{comb['name']} = {fmt_row([*comb['row'], *comb.get('u_row', [])], [*spec.state_names, *u_names])}",
            _range_cell(lo, hi, [comb["lo"], comb["hi"]], proved),
            fmt_limit([comb["lo"], comb["hi"]]),
            "",
            *(() if observed is None else ("", "")),
        )
    return table


def _reached(run: dict, signal: str, i: int) -> str:
    """'min .. max' a run reached on signal[i] (an observation, not a bound)."""
    lo, hi = run["range"][signal]["lower"][i], run["range"][signal]["upper"][i]
    return f"{fmt(lo)} .. {fmt(hi)}"


def _range_cell(lo, hi, limit: list, proved: bool) -> str:
    """'lo .. hi' of a bound against an interval limit, red where a side is past its limit."""
    if lo is None or hi is None:
        return "-"
    l_lim, h_lim = (None if v is None else float(v) for v in limit)
    over = (l_lim is not None and lo < l_lim) or (h_lim is not None and hi > h_lim)
    text = f"{fmt_against(lo, l_lim)} .. {fmt_against(hi, h_lim)}"
    style = "red" if over else ("green" if proved else "")
    return f"[{style}]{text}[/]" if style else text


def certificate_summary(doc: dict, spec: Spec) -> str:
    """The lines printed under the certify table: verdict, iteration, linear part, units."""
    status = doc["status"]
    K = np.array2string(np.asarray(doc["K"], dtype=float), precision=4) if doc["K"] is not None else "-"
    lines = [
        f"{spec.name}, method {doc['method']}, w_inf = {fmt(doc['w_inf'])} ({spec.level_name})",
        f"status [{STATUS_STYLE.get(status, '')}]{status}[/] ({doc['reason']}), {doc['iterations']} iteration(s)",
        f"K = {K}, rho(A + B K C) = {fmt(doc['rho'])}",
        f"units: x, y, w in {spec.unit}; u in the policy's output units"
        if spec.uniform_units
        else "units: per component, as in the table",
    ]
    if spec.noise_channels:
        lines.append(
            f"sensor noise on w{list(spec.noise_channels)} fixed at its bound; w_inf scales the other channels"
        )
    if status != "certified":
        lines.append("no bound holds: the numbers are the last iterate's, not a certificate")
    if "observed" in doc:
        obs = doc["observed"]
        broken = sorted(set(obs["sign_attack"]["violations"]) | set(obs["montecarlo"]["violations"]))
        sign_t, mc = obs["sign_attack"]["T"], obs["montecarlo"]
        tail = f"; limits broken: {', '.join(broken)}" if broken else "; no limit broken"
        lines.append(
            f"the last columns: what the sign attack (T = {sign_t}) and {mc['steps']:,} steps of {mc['dist']} "
            f"Monte Carlo reach at this level (observations, not bounds){tail}"
        )
    if not doc["limits"].get("z") and not any(v is not None for s in ("x", "y", "u") for v in doc["limits"][s]):
        lines.append("no limits in the spec: this certifies the bounds above, nothing more")
    return "\n".join(lines)


def fmt_row(row, names) -> str:
    """A combination row . x (+ u_row . u) as 'D - 1.4 v'."""
    text = ""
    for c, name in zip(row, names):
        if not c:
            continue
        mag = "" if abs(c) == 1 else f"{abs(c):g} "
        text += (" - " if c < 0 else " + ") if text else ("-" if c < 0 else "")
        text += f"{mag}{name}"
    return text


def peak_name(target: dict) -> str:
    """What a run's peak is, by its target: 'max |theta|', 'max D' or 'min safe_gap'."""
    name = target["name"].rsplit(":", 1)[0] if "side" in target else target["name"]
    return {"upper": f"max {name}", "lower": f"min {name}"}.get(cast(str, target.get("side")), f"max |{name}|")
