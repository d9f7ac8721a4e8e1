"""The smallest attack level that pushes the target past its limit (Figure 3b's unsafe curves).

The same bracketing and bisection as the certified level (bisect.find_edge), on "the attack's
max |z| stays within x_lim": attacks are not monotone in w in general, so the result is the edge
of the bracket the search followed, to rel_tol.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import numpy as np

from nncert_cli.attacks.montecarlo import STEPS_DEFAULT, MonteCarloResult, montecarlo
from nncert_cli.attacks.search import METHODS, T_DEFAULT, AttackResult, AttackSettings, Target, attack
from nncert_cli.attacks.sweep import limit_ratio, peak
from nncert_cli.errors import ArgumentError
from nncert_cli.levels.bisection import find_edge
from nncert_cli.loop.simulate import closed_loop
from nncert_cli.spec.loader import Spec
from nncert_cli.spec.targets import parts


@dataclass(frozen=True)
class BreakingLevel:
    """The smallest attack level (spec units) found to push the target past z_lim.

    w_break: the smallest level that broke it (None: none up to w_max); w_hold: the largest level
    below it that did not; result: the attack (or Monte Carlo run) at w_break. Attacks are not
    monotone in w in general, so this is the edge of the bracket the search followed, to rel_tol.
    """

    x_lim: float
    method: str
    w_break: float | None
    w_hold: float
    result: AttackResult | MonteCarloResult | None
    evaluations: int
    rel_tol: float


def smallest_breaking_level(
    spec: Spec,
    x_lim: float | None = None,
    *,
    method: str = "sign",
    T: int = T_DEFAULT,
    plant: str = "linear",
    target: Target | None = None,
    settings: AttackSettings = AttackSettings(),
    rel_tol: float = 1e-3,
    w_max: float = 1e9,
    mc_steps: int = STEPS_DEFAULT,
    mc_dist: str = "uniform",
    seed: int = 0,
    progress: Callable[[float], None] | None = None,
) -> BreakingLevel:
    """Bisect w (spec units) on "the attack's max |z| exceeds x_lim".

    method: one of attack.METHODS, or 'montecarlo' (i.i.d. attacks, mc_steps steps, mc_dist,
    seed: the same random pattern scaled at every level). x_lim in spec units (default: the
    spec's limit on the target); target default the spec's watch. Only the target's limit counts.
    progress(w): called before each evaluation, with its level in spec units.
    """
    if method not in (*METHODS, "montecarlo"):
        raise ArgumentError("method", f"expected one of {', '.join(METHODS)} or montecarlo, got {method!r}")
    target = spec.watch if target is None else target
    signal, index, side = parts(target)
    limits = spec.problem.limits
    sided = signal == "z" or side != 0 or not limits.symmetric(signal)[index]
    if sided:  # an interval or combination limit: each side is its own target
        if x_lim is not None:
            raise ArgumentError(
                "x_lim", f"{spec.label(target)} has an interval or combination limit (set it in the spec)"
            )
        sides = [
            (signal, index, s) for s in ((side,) if side else (1, -1)) if np.isfinite(_bound(limits, signal, index, s))
        ]
        return _sided_breaking(
            spec, sides, method, T, plant, settings, rel_tol, w_max, mc_steps, mc_dist, seed, progress
        )
    unit = spec.unit_of(signal, index)
    lim = float(getattr(spec.problem.limits, signal)[index]) / unit if x_lim is None else float(x_lim)
    if not (np.isfinite(lim) and lim > 0):
        raise ArgumentError("x_lim", f"expected a positive finite limit on {signal}[{index}], got {lim:g}")
    if not (0 < rel_tol < 1):
        raise ArgumentError("rel_tol", f"expected a number in (0, 1), got {rel_tol:g}")
    loop = closed_loop(spec.problem, plant=plant, simulator=spec.simulator, dynamics=spec.dynamics)

    def holds(w: float) -> tuple[bool, AttackResult | MonteCarloResult]:
        if progress is not None:
            progress(w)
        problem = spec.with_w(w).problem
        res: AttackResult | MonteCarloResult
        if method == "montecarlo":
            res = montecarlo(problem, target, loop=loop, steps=mc_steps, dist=mc_dist, seed=seed)
            return res.max_abs <= lim * unit, res
        res = attack(problem, target, method, T=T, loop=loop, settings=settings)
        return res.max_deviation <= lim * unit, res

    # A first guess from the response at one unit: exact for a linear loop, a good start otherwise.
    _, probe = holds(1.0)
    rest = abs(probe.equilibrium_value) / unit
    peak = probe.max_abs if isinstance(probe, MonteCarloResult) else probe.max_from_equilibrium
    gain = (peak if isinstance(probe, AttackResult) else peak - abs(probe.equilibrium_value)) / unit
    w = (lim - rest) / gain if gain > 0 and np.isfinite(gain) and lim > rest else 1.0
    w = float(min(max(w, 1e-9), w_max))
    edge = find_edge(holds, w, rel_tol=rel_tol, w_max=w_max, w_min=1e-9 * max(w, 1.0))
    return BreakingLevel(lim, method, edge.bad, edge.good, edge.bad_result, edge.evaluations + 1, rel_tol)


def _bound(limits, signal: str, index: int, side: int) -> float:
    """The side `side` (+1 upper, -1 lower) of the target's limit."""
    if signal == "z":
        comb = limits.z[index]
        return comb.hi if side > 0 else comb.lo
    return float((limits.upper(signal) if side > 0 else limits.lower(signal))[index])


def _sided_breaking(
    spec: Spec, sides, method, T, plant, settings, rel_tol, w_max, mc_steps, mc_dist, seed, progress
) -> BreakingLevel:
    """The smallest level at which an attack on some side of an interval or combination limit
    pushes past that side (each side attacked on its own, the first that breaks reported)."""
    if not (0 < rel_tol < 1):
        raise ArgumentError("rel_tol", f"expected a number in (0, 1), got {rel_tol:g}")
    limits = spec.problem.limits
    loop = closed_loop(spec.problem, plant=plant, simulator=spec.simulator)

    def run(w: float, target):
        problem = spec.with_w(w).problem
        if method == "montecarlo":
            return montecarlo(problem, target, loop=loop, steps=mc_steps, dist=mc_dist, seed=seed)
        return attack(problem, target, method, T=T, loop=loop, settings=settings)

    def holds(w: float) -> tuple[bool, AttackResult | MonteCarloResult]:
        if progress is not None:
            progress(w)
        worst, worst_ratio = None, -np.inf
        for target in sides:
            res = run(w, target)
            ratio = limit_ratio(spec.problem, target, peak(res), res.equilibrium_value)
            if ratio > worst_ratio or worst is None:
                worst, worst_ratio = res, ratio
        return not worst_ratio > 1.0, cast("AttackResult | MonteCarloResult", worst)  # (sides is not empty)

    # A first guess: the deviation grows about linearly with w, so the ratio at one unit says.
    _, probe = holds(1.0)
    ratio = limit_ratio(spec.problem, probe.target, peak(probe), probe.equilibrium_value)
    w = 1.0 / ratio if ratio > 0 and np.isfinite(ratio) else 1.0
    w = float(min(max(w, 1e-9), w_max))
    edge = find_edge(holds, w, rel_tol=rel_tol, w_max=w_max, w_min=1e-9 * max(w, 1.0))
    lim = _bound(limits, *probe.target)
    return BreakingLevel(lim, method, edge.bad, edge.good, edge.bad_result, edge.evaluations + 1, rel_tol)
