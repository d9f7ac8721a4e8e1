"""`certify --plot`: the certified set projected on two states, with attack trajectories in it
(computed by attacks/projection.py; drawn here)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nncert_cli.attacks.projection import projection
from nncert_cli.cli.plot import pyplot, save_figure
from nncert_cli.loop.problem import Certificate
from nncert_cli.spec.loader import Spec

__all__ = ["certified_set_plot"]


def certified_set_plot(cert: Certificate, spec: Spec, path: Path, states: str | None = None) -> None:
    view = projection(cert, spec, states)
    i, j = view.states
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 5.0))
    if view.box is not None:
        lo, hi = view.box
        ax.add_patch(
            plt.Rectangle(
                (lo[i], lo[j]),
                hi[i] - lo[i],
                hi[j] - lo[j],
                fill=view.proved,
                alpha=0.15 if view.proved else 1.0,
                ls="-" if view.proved else "--",
                ec="tab:blue",
                fc="tab:blue",
                label="certified set (box around x*)" if view.proved else "last iterate (no bound holds)",
            )
        )
    limits, named = spec.problem.limits, False
    for k, axline in ((i, ax.axvline), (j, ax.axhline)):
        for bound in (limits.lower("x")[k], limits.upper("x")[k]):  # each side, absolute
            if np.isfinite(bound):
                axline(
                    float(bound) / spec.unit_of("x", k),
                    color="tab:red",
                    ls=":",
                    lw=1.0,
                    label=None if named else "limit",
                )
                named = True
    for name, x in view.trajectories:
        ax.plot(x[:, i], x[:, j], "--" if name.endswith("(mirrored)") else "-", lw=0.6, label=name)
    ax.plot([view.x_star[i]], [view.x_star[j]], "k+", ms=10, label="equilibrium x*")
    ax.set_xlabel(f"{spec.state_names[i]} ({spec.unit_names('x')[i]})")
    ax.set_ylabel(f"{spec.state_names[j]} ({spec.unit_names('x')[j]})")
    verdict = "certified" if view.proved else "not certified: no bound holds"
    ax.set_title(
        f"{spec.name}: {cert.method} at w_inf = {cert.w_inf / spec.level_unit:g} {spec.level_name} ({verdict})"
    )
    ax.autoscale_view()
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    save_figure(fig, path)
