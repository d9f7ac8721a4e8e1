"""Rich tables for people (always on stderr; stdout is kept for results)."""

from __future__ import annotations

import numpy as np
from rich.table import Table

from nncert_cli.spec import Spec

STATUS_STYLE = {"certified": "bold green", "not_certified": "bold red", "inconclusive": "bold yellow"}


def fmt(value) -> str:
    if value is None:
        return "-"
    v = float(value)
    if not np.isfinite(v):
        return "-"
    return f"{v:.4g}"


def certificate_table(doc: dict, spec: Spec) -> Table:
    """The certify table: each bound against its limit, and the equilibrium."""
    table = Table()
    table.add_column("signal")
    table.add_column("bound", justify="right")
    table.add_column("limit", justify="right")
    table.add_column("equilibrium", justify="right")
    eq_x = doc["equilibrium"]["x"]
    for signal in ("x", "y", "u"):
        for i, (b, lim) in enumerate(zip(doc["bounds"][signal], doc["limits"][signal])):
            name = spec.state_names[i] if signal == "x" else f"{signal}[{i}]"
            if not spec.uniform_units:
                name = f"{name} ({spec.unit_names(signal)[i]})"
            star = fmt(eq_x[i]) if signal == "x" else (fmt(doc["equilibrium"]["u"][i]) if signal == "u" else "")
            over = lim is not None and b is not None and np.isfinite(lim) and b > lim
            style = "red" if over else ("green" if lim is not None and np.isfinite(lim) else "")
            table.add_row(name, f"[{style}]{fmt(b)}[/]" if style else fmt(b), fmt(lim), star)
    return table


def certificate_summary(doc: dict, spec: Spec) -> str:
    """The lines printed under the certify table: verdict, iteration, linear part, units."""
    status = doc["status"]
    K = np.array2string(np.asarray(doc["K"], dtype=float), precision=4) if doc["K"] is not None else "-"
    return (
        f"{spec.name}, method {doc['method']}, w_inf = {fmt(doc['w_inf'])} ({spec.level_name})\n"
        f"status [{STATUS_STYLE.get(status, '')}]{status}[/] ({doc['reason']}), {doc['iterations']} iteration(s)\n"
        f"K = {K}, rho(A + B K C) = {fmt(doc['rho'])}\n"
        + (f"units: x, y, w in {spec.unit}; u in the policy's output units" if spec.uniform_units
           else "units: per component, as in the table")
        + (f"\nsensor noise on w{list(spec.noise_channels)} fixed at its bound; w_inf scales the other channels"
           if spec.noise_channels else "")
        + ("" if any(v is not None for s in ("x", "y", "u") for v in doc["limits"][s])
           else "\nno limits in the spec: this certifies the bounds above, nothing more")
    )
