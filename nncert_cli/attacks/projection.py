"""The certified set projected on two states, with attack trajectories in it (`certify --plot`).

The certificate bounds the deviation from the equilibrium, |x - x*| <= xi_bar, for all time; the
reported bound is |x| <= x_bar = |x*| + xi_bar (rounded outward), so x* +- (x_bar - |x*|) is a
box that contains the invariant set. Inside it: the trajectories of the sign attack on each
limited component (and its mirror image), simulated from x*; a certified box is never left by
any of them. The figure itself is drawn by cli/set_plot.py.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from nncert_cli.attacks.search import attack
from nncert_cli.attacks.sweep import default_targets
from nncert_cli.errors import ArgumentError
from nncert_cli.loop.problem import Certificate
from nncert_cli.loop.simulate import closed_loop, simulate
from nncert_cli.spec.loader import Spec
from nncert_cli.spec.targets import parse_target, signal_sizes

__all__ = ["ATTACK_HORIZON", "Projection", "plot_states", "projection"]

ATTACK_HORIZON = 2500


def plot_states(spec: Spec, text: str | None) -> tuple[int, int]:
    """Two distinct state indices from 'theta,theta_dot' or '2,3'; default: the watched state and
    the next one."""
    n = spec.plant.n
    if n < 2:
        raise ArgumentError("plot_states", f"the plant has {n} state: a projection needs two")
    if text is None:
        i = spec.watch[1] if spec.watch[0] == "x" else 0
        return i, (i + 1) % n
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 2:
        raise ArgumentError("plot_states", f"expected two states separated by a comma, got {text!r}")
    found = [
        parse_target(
            p, sizes=signal_sizes(spec.plant), names=spec.state_names, default_signal="x", argument="plot_states"
        )
        for p in parts
    ]
    if any(t[0] != "x" or len(t) != 2 for t in found):
        raise ArgumentError("plot_states", f"expected two states (x, without a side), got {text!r}")
    (_, i), (_, j) = (t[:2] for t in found)
    if i == j:
        raise ArgumentError("plot_states", f"expected two different states, got {text!r}")
    return i, j


@dataclass(frozen=True)
class Projection:
    """What the figure shows, in spec units: the box around x* on states (i, j) (None where the
    bounds are not finite), whether it is a proof, and the attack trajectories (name, x (T+2, n))."""

    states: tuple[int, int]
    x_star: np.ndarray
    box: tuple[np.ndarray, np.ndarray] | None  # (lower, upper), each (n,)
    proved: bool
    trajectories: list[tuple[str, np.ndarray]]


def projection(cert: Certificate, spec: Spec, states: str | None = None, horizon: int = ATTACK_HORIZON) -> Projection:
    i, j = plot_states(spec, states)
    x_star = spec.to_units("x", cert.equilibrium.x_star)
    x_bar = spec.to_units("x", np.asarray(cert.x_bar, dtype=np.float64))
    box = None
    if np.all(np.isfinite(x_bar[[i, j]])):
        half = np.maximum(x_bar - np.abs(x_star), 0.0)  # >= xi_bar: x_bar was rounded outward
        box = (x_star - half, x_star + half)
    problem = replace(spec.problem, w_inf=cert.w_inf)
    loop = closed_loop(problem)
    trajectories = []
    for target in default_targets(problem, spec.watch):
        result = attack(problem, target, "sign", T=horizon, loop=loop)
        name = f"sign attack on {spec.label(target)}"
        trajectories.append((name, spec.to_units("x", result.trajectory.x[0])))
        mirrored = simulate(loop, -result.w, x0=result.x0).x[0]
        trajectories.append((f"{name} (mirrored)", spec.to_units("x", mirrored)))
    return Projection((i, j), x_star, box, cert.certified, trajectories)
