"""Numbers and tables for people (on stdout; with --json the document replaces them).

A number compared with a limit is printed with the digits that decide the comparison: a peak of
49.998 against a limit of 50 reads '49.998', never '50' (which would read as touching it).
"""

from __future__ import annotations

import numpy as np
from rich.table import Table

from nncert_cli.spec.loader import Spec

STATUS_STYLE = {"certified": "bold green", "not_certified": "bold red", "inconclusive": "bold yellow"}
DIGITS = 4  # significant digits of a number that decides nothing


def fmt(value, digits: int = DIGITS) -> str:
    if value is None:
        return "-"
    v = float(value)
    if not np.isfinite(v):
        return "inf" if v == np.inf else "-"
    return f"{v:.{digits}g}"


def fmt_limit(value) -> str:
    """A limit as the user wrote it (the shortest text that reads back as the same float);
    '-' where there is none (inf or None)."""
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
    eq_x = doc["equilibrium"]["x"]
    for signal in ("x", "y", "u"):
        for i, (b, lim) in enumerate(zip(doc["bounds"][signal], doc["limits"][signal])):
            name = spec.state_names[i] if signal == "x" else f"{signal}[{i}]"
            if not spec.uniform_units:
                name = f"{name} ({spec.unit_names(signal)[i]})"
            star = fmt(eq_x[i]) if signal == "x" else (fmt(doc["equilibrium"]["u"][i]) if signal == "u" else "")
            limited = lim is not None and np.isfinite(lim)
            over = limited and b is not None and b > lim
            style = "red" if over else ("green" if limited and proved else "")
            text = fmt_against(b, lim) if limited else fmt(b)
            table.add_row(name, f"[{style}]{text}[/]" if style else text, fmt_limit(lim), star)
    return table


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
    if not any(v is not None for s in ("x", "y", "u") for v in doc["limits"][s]):
        lines.append("no limits in the spec: this certifies the bounds above, nothing more")
    return "\n".join(lines)
