"""Attacks and Monte Carlo runs on several targets at once: every limited component by default.

A designed attack pushes one component; a loop with several limits (a quadrotor's position,
attitude and thrust) can break any of them. Each target gets its own attack (or random run);
the worst one is the one that comes closest to its limit, or furthest past it (the largest
peak / limit), and `violates` is true when any run breaks any limit.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from nncert_cli.attacks.montecarlo import STEPS_DEFAULT, TRAJECTORIES_DEFAULT, MonteCarloResult, montecarlo
from nncert_cli.attacks.search import T_DEFAULT, AttackResult, AttackSettings, attack
from nncert_cli.loop.problem import Problem
from nncert_cli.loop.simulate import ClosedLoop
from nncert_cli.spec.targets import Target, limited_targets, parts
from nncert_cli.types import Matrix

__all__ = ["Sweep", "TargetProgress", "attack_targets", "default_targets", "limit_ratio", "montecarlo_targets", "peak"]

Result = AttackResult | MonteCarloResult
# progress(target, k, count): called before the k-th of `count` targets runs.
TargetProgress = Callable[[Target, int, int], None]


@dataclass(frozen=True)
class Sweep:
    """One result per target (in the order given); `worst` indexes the largest peak / limit."""

    targets: tuple[Target, ...]
    results: tuple[Result, ...]
    worst: int

    @property
    def violates(self) -> bool:
        return any(r.violates for r in self.results)

    @property
    def violations(self) -> tuple[str, ...]:
        """Every limit broken by some run, once each, in the order they were found."""
        return tuple(dict.fromkeys(v for r in self.results for v in r.violations))

    @property
    def worst_result(self) -> Result:
        return self.results[self.worst]


def default_targets(problem: Problem, watch: Target) -> list[Target]:
    """Every component with a finite limit; the watched one when nothing is limited."""
    return limited_targets(problem.limits) or [watch]


def peak(result: Result) -> float:
    """max_t |z[t]| of the run's target (physical; inf where the loop diverged); for a target
    pushed one way, the extreme it reached on that side (max z, or min z)."""
    return result.max_deviation if isinstance(result, AttackResult) else result.max_abs


def limit_ratio(problem: Problem, target: Target, value: float, rest: float) -> float:
    """How far the run went toward its limit (> 1: past it); nan where the target has none.

    A symmetric limit: peak / limit. One side of an interval (or combination) limit: the way
    from the rest value z* to the reached extreme over the way from z* to that side, so 1 is
    the side itself whatever the interval's position (inf where z* already lies beyond it)."""
    signal, index, side = parts(target)
    limits = problem.limits
    if signal == "z":
        comb = limits.z[index]
        lo, hi = comb.lo, comb.hi
    else:
        lo, hi = float(limits.lower(signal)[index]), float(limits.upper(signal)[index])
    if side == 0:
        if lo == -hi:
            return value / hi if np.isfinite(hi) else np.nan
        # an interval limit scored by its magnitude: the nearer of the two sides decides
        side = 1 if value >= 0 else -1
    bound = hi if side > 0 else lo
    if not np.isfinite(bound):
        return np.nan
    room = side * (bound - rest)
    reached = side * (value - rest) if np.isfinite(value) else np.inf
    if room <= 0:
        return np.inf
    return reached / room


def worst_index(problem: Problem, results: Sequence[Result]) -> int:
    """The run whose peak is largest against its own limit (the first on ties); where no target
    has a limit, the largest peak."""
    ratios = np.asarray(
        [limit_ratio(problem, r.target, peak(r), r.equilibrium_value) for r in results], dtype=np.float64
    )
    ratios = np.where(np.isnan(ratios) & np.isinf([peak(r) for r in results]), np.inf, ratios)
    if np.all(np.isnan(ratios)):
        return int(np.argmax([peak(r) for r in results]))
    return int(np.nanargmax(ratios))


def attack_targets(
    problem: Problem,
    targets: Sequence[Target],
    method: str = "sign",
    *,
    T: int = T_DEFAULT,
    loop: ClosedLoop | None = None,
    K: Matrix | None = None,
    settings: AttackSettings = AttackSettings(),
    progress: TargetProgress | None = None,
    stage: Callable[[str], None] | None = None,
) -> Sweep:
    """`attack(problem, target, method, ...)` on each target; the worst one marked. progress is
    called before each target, stage (attack's progress) before each batch of simulations."""
    results = []
    for k, target in enumerate(targets):
        if progress is not None:
            progress(target, k, len(targets))
        results.append(attack(problem, target, method, T=T, loop=loop, K=K, settings=settings, progress=stage))
    return Sweep(tuple(targets), tuple(results), worst_index(problem, results))


def montecarlo_targets(
    problem: Problem,
    targets: Sequence[Target],
    *,
    loop: ClosedLoop | None = None,
    steps: int = STEPS_DEFAULT,
    dist: str = "uniform",
    seed: int = 0,
    trajectories: int = TRAJECTORIES_DEFAULT,
    progress: TargetProgress | None = None,
    step_progress: Callable[[int, int], None] | None = None,
) -> Sweep:
    """`montecarlo(problem, target, ...)` on each target (the same seed: the same random
    sequences, each run watching its own target); the worst one marked."""
    results = []
    for k, target in enumerate(targets):
        if progress is not None:
            progress(target, k, len(targets))
        results.append(
            montecarlo(
                problem,
                target,
                loop=loop,
                steps=steps,
                dist=dist,
                seed=seed,
                trajectories=trajectories,
                progress=step_progress,
            )
        )
    return Sweep(tuple(targets), tuple(results), worst_index(problem, results))
