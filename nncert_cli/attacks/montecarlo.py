"""Monte Carlo attacks (Section 5.1, Figure 3b): i.i.d. w[t], many trajectories in parallel.

w[t] is uniform in [-w_inf, w_inf] or a random sign times w_inf, independently per step,
trajectory and input. All trajectories start at the equilibrium x* (or, with an initial set,
each at a uniform random point of it) and run side by side, one
numpy step per time step for the whole batch (the per-step Python cost is paid once per step,
not once per trajectory). Samples are drawn at unit level from a seeded numpy Generator and
scaled by w_inf: the same seed gives the same numbers, and the same random pattern at every
level (so a bisection on w sees a monotone-looking curve).

Statistics of the watched signal z (physical units), one sample per step of every trajectory
(x[1..H] for a state or a combination of states, y[0..H-1] / u[0..H-1] otherwise): mean and std
of the signed z, and the max of |z|, the quantity its limit bounds (for a target pushed one way,
the largest z, or the smallest, against the side of its interval limit).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from nncert_cli.errors import ArgumentError
from nncert_cli.loop.equilibrium import find_equilibrium
from nncert_cli.loop.initial import active
from nncert_cli.loop.problem import Problem, combination_rows
from nncert_cli.loop.simulate import SIGNALS, ClosedLoop, broken_limits, closed_loop, policy_forward, rest_value
from nncert_cli.spec.targets import parts, signal_sizes
from nncert_cli.types import Vector

__all__ = ["DISTS", "MonteCarloResult", "STEPS_DEFAULT", "TRAJECTORIES_DEFAULT", "montecarlo"]

DISTS = ("uniform", "sign")
STEPS_DEFAULT = 1_000_000
TRAJECTORIES_DEFAULT = 1000
MIN_HORIZON = 1000  # steps per trajectory the budget is spread over before adding trajectories
CHUNK = 50  # time steps of samples drawn per call of the generator (part of the seed's stream)

Progress = Callable[[int, int], None]  # progress(steps_done, steps_total)


@dataclass(frozen=True)
class MonteCarloResult:
    """Physical units. steps = samples of z = transitions simulated, over all trajectories."""

    dist: str
    w_inf: float
    seed: int
    steps: int
    trajectories: int
    horizon: int  # steps per trajectory (the last one counts only the first steps - (horizon-1) N)
    target: tuple
    plant: str
    mean: float
    std: float
    max_abs: float  # max |z| over every sample (inf if the loop diverged); max z / min z for a side
    t_max: int  # step (within its trajectory) of that maximum
    equilibrium_value: float
    violates: bool
    violations: tuple[str, ...]
    peaks: dict[str, Vector]  # max |x|, |y|, |u| per component over every sample
    extremes: dict[str, tuple[Vector, Vector]] | None = None  # (min, max) of x, y, u, z per component


def montecarlo(
    problem: Problem,
    target: tuple,
    *,
    loop: ClosedLoop | None = None,
    steps: int = STEPS_DEFAULT,
    dist: str = "uniform",
    seed: int = 0,
    trajectories: int = TRAJECTORIES_DEFAULT,
    progress: Progress | None = None,
    ranges: bool = False,
) -> MonteCarloResult:
    """i.i.d. attacks at level problem.w_inf on `loop` (default: the problem's linear plant).

    Runs min(trajectories, steps // MIN_HORIZON) (at least 1) trajectories of ceil(steps / N)
    steps; the last step counts only as many trajectories as make exactly `steps` samples.
    ranges: keep (min, max) of every component (`extremes`) even where no limit needs them.
    """
    if dist not in DISTS:
        raise ArgumentError("dist", f"expected one of {', '.join(DISTS)}, got {dist!r}")
    for name, value in (("steps", steps), ("trajectories", trajectories)):
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
            raise ArgumentError(name, f"expected a positive integer, got {value!r}")
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ArgumentError("seed", f"expected a nonnegative integer, got {seed!r}")
    plant = problem.plant
    signal, index, side = parts(target)
    sizes = signal_sizes(plant, len(problem.limits.z))
    if signal not in sizes or not 0 <= index < sizes[signal] or side not in (-1, 0, 1):
        raise ArgumentError("target", f"{signal}[{index}] is not a component of the plant")
    rows, u_rows = combination_rows(problem.limits.z, plant.n, plant.m)
    over_u = np.array([c.over_u for c in problem.limits.z], dtype=bool)
    if loop is None:
        loop = closed_loop(
            problem, x0=find_equilibrium(plant, problem.policy, problem.equilibrium, problem.equilibrium_start).x_star
        )
    # Up to `trajectories` side by side, but each at least MIN_HORIZON steps long when the budget
    # allows: one-step trajectories from x* would say nothing about the loop.
    N = int(max(1, min(trajectories, steps // MIN_HORIZON)))
    horizon = -(-int(steps) // N)
    last = int(steps) - (horizon - 1) * N  # trajectories counted in the final step
    rng = np.random.default_rng(seed)
    w_inf = float(problem.w_inf)
    w_bar = problem.w_bar  # (q,): per-channel attack level and fixed noise bounds
    q = plant.q

    x = np.broadcast_to(loop.x0, (N, plant.n)).copy()
    if active(problem.initial):
        # Every trajectory starts at its own point of the initial set, drawn uniformly by a second
        # stream of the seed, so the attack samples stay those of the same seed without the set.
        x_star = find_equilibrium(plant, problem.policy, problem.equilibrium, problem.equilibrium_start).x_star
        c, r = problem.initial.deviation(x_star)
        x = x_star + c + r * np.random.default_rng([seed, 1]).uniform(-1.0, 1.0, (N, plant.n))
    if signal == "z":  # row . x* (+ u_row . u*)
        u_star = [rest_value(loop, "u", i) for i in range(plant.m)] if over_u[index] else np.zeros(plant.m)
        z_star = float(loop.x0 @ rows[index] + u_rows[index] @ u_star)
    else:
        z_star = rest_value(loop, signal, index)
    acc = _Stats(z_star)
    peaks = {s: np.zeros(sizes[s]) for s in SIGNALS}
    # Sides of every signal and combination: what interval and combination limits are checked on.
    lows = {s: np.full(n_s, np.inf) for s, n_s in {**sizes, "z": rows.shape[0]}.items()}
    highs = {s: np.full(n_s, -np.inf) for s, n_s in {**sizes, "z": rows.shape[0]}.items()}
    sided = ranges or bool(problem.limits.z) or not all(np.all(problem.limits.symmetric(s)) for s in SIGNALS)
    policy = policy_forward(loop.policy)  # pi(y) with its lookups done once (bit-identical)
    done = 0
    with np.errstate(over="ignore", invalid="ignore"):
        for start in range(0, horizon, CHUNK):
            count = min(CHUNK, horizon - start)
            unit = (
                rng.uniform(-1.0, 1.0, size=(count, N, q))
                if dist == "uniform"
                else rng.choice(np.array([-1.0, 1.0]), size=(count, N, q))
            )
            w_chunk = w_bar * unit
            for k in range(count):
                t = start + k
                n_live = last if t == horizon - 1 else N
                w = w_chunk[k]
                y = loop.output(x, w)
                u = policy(y)
                x_t, x = x, loop.advance(x, u, w)
                sig = {"x": x, "y": y, "u": u}
                if rows.shape[0]:  # a state row at x[t+1], with x; a row with a control part at t, with u
                    sig["z"] = x @ rows.T
                    if over_u.any():
                        sig["z"] = np.where(over_u, x_t @ rows.T + u @ u_rows.T, sig["z"])
                for s in SIGNALS:
                    np.maximum(peaks[s], np.abs(sig[s][:n_live]).max(axis=0), out=peaks[s])
                if sided:
                    for s, v in sig.items():
                        live = np.nan_to_num(v[:n_live], nan=np.inf)
                        np.minimum(lows[s], np.nan_to_num(v[:n_live], nan=-np.inf).min(axis=0), out=lows[s])
                        np.maximum(highs[s], live.max(axis=0), out=highs[s])
                state_like = signal == "x" or (signal == "z" and not over_u[index])
                acc.add(sig[signal][:n_live, index], t + 1 if state_like else t, side)
            done += count * N
            if progress is not None:
                progress(min(done, int(steps)), int(steps))
    for s in SIGNALS:  # a diverged run: nan compares false, report it as unbounded
        peaks[s] = np.where(np.isnan(peaks[s]), np.inf, peaks[s])
    extremes = {s: (lows[s], highs[s]) for s in lows} if sided else None
    violations = broken_limits(problem.limits, peaks, extremes)
    mean, std, max_abs, t_max = acc.result()
    return MonteCarloResult(
        dist=dist,
        w_inf=w_inf,
        seed=int(seed),
        steps=int(steps),
        trajectories=N,
        horizon=horizon,
        target=tuple(target),
        plant=loop.name,
        mean=mean,
        std=std,
        max_abs=max_abs,
        t_max=t_max,
        equilibrium_value=z_star,
        violates=bool(violations),
        violations=violations,
        peaks=peaks,
        extremes=extremes,
    )


class _Stats:
    """Running sums of z - z* (shifted, so a large equilibrium value costs no precision)."""

    def __init__(self, z_star: float):
        self.z_star = z_star
        self.n = 0
        self.s1 = 0.0
        self.s2 = 0.0
        self.max_abs = 0.0
        self.t_max = 0
        self.side = 0

    def add(self, z: np.ndarray, t: int, side: int = 0) -> None:
        """One step's samples; side 0 tracks max |z|, +1 max z, -1 min z (as max -z)."""
        dz = z - self.z_star
        self.n += z.size
        self.s1 += float(dz.sum())
        self.s2 += float(dz @ dz)
        self.side = side
        peak = float((np.abs(z) if side == 0 else side * z).max())
        if peak > self.max_abs or np.isnan(peak) or self.n == z.size:
            self.max_abs = np.inf if np.isnan(peak) else peak
            self.t_max = t

    def result(self) -> tuple[float, float, float, int]:
        mean_dev = self.s1 / self.n
        var = max(self.s2 / self.n - mean_dev**2, 0.0)
        return self.z_star + mean_dev, float(np.sqrt(var)), self.max_abs * (self.side or 1), self.t_max
