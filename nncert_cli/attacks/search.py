"""Persistent l_inf attacks on the closed loop (Section 4.2 and docs/method.md, "Attacks").

Every attack is a sequence w[0..T] with |w[t]| <= w_inf, run through the TRUE closed loop (the
real network, `simulate.py`) from the equilibrium x*; its score is the peak of the target,
max_t |z[t]|, the quantity a limit |z| <= z_lim bounds (absolute, like the certificate's box).

    sign  the paper's attack (eq. wattack): w_j[t] = w_inf sign((Phi_zw[T - t])_j), t = 0..T, with
          Phi_zw the impulse response of the target in the loop linearised around u = K y
          (K = K_d, the network's Jacobian at the equilibrium, unless given).
    pgd   projected (sign-)gradient ascent on the whole sequence, started from the sign attack;
          it keeps the best sequence seen, so it is never weaker than `sign`.
    best  every attack of docs/method.md, "Attacks": both signs, a square wave at the
          closed-loop resonance (frequency and phase scanned), the adjoint iteration
          (re-linearise along the current worst trajectory, take the sign of the new impulse
          response, repeat) and pgd, both run from the `restarts` strongest of these at once
          (one batched simulation per step); pgd stops after `best_patience` steps without a
          gain. The strongest wins; the sign candidate is always a start, so best >= sign.

Candidates (attack_candidates.py), the iterative optimisers (attack_optimisers.py) and the
loop gradient they follow (loop_gradient.py: the adjoint recursion, or torch autograd) each live
in a module of their own; this one runs them and reports the strongest.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import cast

import numpy as np

from nncert_cli.attacks.affine_piece import base_piece
from nncert_cli.attacks.candidates import (
    Probe,
    Scored,
    Target,
    evaluate,
    join,
    resonance,
    sign_pattern,
    square_grid,
    square_waves,
    target_row,
    worst_start,
)
from nncert_cli.attacks.loop_gradient import GRADIENTS, LoopGradient, loop_gradient
from nncert_cli.attacks.optimisers import adjoint_iteration, pgd
from nncert_cli.errors import ArgumentError, NumericError
from nncert_cli.loop.problem import Problem
from nncert_cli.loop.setup import prepare
from nncert_cli.loop.simulate import ClosedLoop, Trajectory, broken_limits, closed_loop, rest_value
from nncert_cli.spec.targets import parts, signal_sizes
from nncert_cli.types import Matrix, Vector

__all__ = [
    "AttackResult",
    "AttackSettings",
    "METHODS",
    "T_DEFAULT",
    "Target",
    "attack",
    "make_probe",
    "resonance",
    "sign_pattern",
    "square_waves",
    "target_row",
]

METHODS = ("sign", "pgd", "best")
T_DEFAULT = 2500


@dataclass(frozen=True)
class AttackSettings:
    """Knobs of the iterative attacks (the sign attack has none)."""

    pgd_steps: int = 30
    pgd_step: float = 0.5  # first step, as a fraction of w_inf; decays linearly to 1/pgd_steps of it
    adjoint_steps: int = 10
    square_freqs: int = 25  # frequencies scanned over [0.5, 2] x the resonance (geometric grid)
    square_phases: int = 4
    restarts: int = 4  # best: the adjoint iteration and pgd run from this many of the strongest candidates
    pgd_scales: tuple[float, ...] = (1.0,)  # each pgd step tries these multiples of its step at once
    best_patience: int = 10  # best's pgd stage stops after this many steps without a gain (0: never)
    gradient: str = "auto"
    # Search on the loop's base affine piece where it has one (affine_piece.py), replaying what
    # is reported through the real loop; False: every candidate through `simulate`.
    search: bool = True


@dataclass(frozen=True)
class AttackResult:
    """One attack, physical units (the CLI converts): the peak of the target and the sequence.

    max_deviation = max_t |z[t]| (absolute, as the limit bounds it; inf if the loop diverged); for a
    target pushed one way (target (signal, index, side)) the extreme it reached on that side:
    max_t z[t] (side +1) or min_t z[t] (side -1);
    max_from_equilibrium = max_t |z[t] - z*|; t_max the step of the peak (index into x[0..T+1]
    for a state target, y[0..T] / u[0..T] otherwise); violates: any limit of the problem broken
    anywhere on the trajectory (violations names them, 'x[2]'); w (T+1, q) the sequence.
    """

    method: str
    target: Target
    w_inf: float
    T: int
    plant: str
    max_deviation: float
    max_from_equilibrium: float
    t_max: int
    equilibrium_value: float
    violates: bool
    violations: tuple[str, ...]
    w: Matrix
    trajectory: Trajectory
    peaks: dict[str, Vector]  # max_t |x|, |y|, |u| of every component
    K: Matrix
    candidates: tuple[tuple[str, float], ...] = field(default_factory=tuple)  # (name, max_deviation)
    x0: Vector | None = None  # the start x[0] of the returned trajectory (in the initial set, if any)


def attack(
    problem: Problem,
    target: Target,
    method: str = "sign",
    *,
    T: int = T_DEFAULT,
    loop: ClosedLoop | None = None,
    K: Matrix | None = None,
    settings: AttackSettings = AttackSettings(),
    progress: Callable[[str], None] | None = None,
) -> AttackResult:
    """Attack `target` of the loop at level problem.w_inf (physical) with one of METHODS.

    problem: the design model (the sign attack is built on its linear plant) and the limits;
    loop: what is simulated (default: the problem's linear plant from its equilibrium);
    progress(stage): called before each batch of simulations ('sign', 'square', 'adjoint', 'pgd').
    """
    if method not in METHODS:
        raise ArgumentError("method", f"expected one of {', '.join(METHODS)}, got {method!r}")
    if settings.gradient not in GRADIENTS:
        raise ArgumentError("gradient", f"expected one of {', '.join(GRADIENTS)}, got {settings.gradient!r}")
    _check_target(problem, target)
    probe = make_probe(problem, target)
    if not isinstance(T, (int, np.integer)) or isinstance(T, bool) or T < 1:
        raise ArgumentError("T", f"expected a positive integer, got {T!r}")
    setup = prepare(problem)
    K = setup.K_d if K is None else np.asarray(K, dtype=np.float64)
    if K.shape != (problem.plant.m, problem.plant.p):
        raise ArgumentError("K", f"expected {problem.plant.m}x{problem.plant.p}, got {'x'.join(map(str, K.shape))}")
    if not np.all(np.isfinite(K)):  # the sign attack is built on K: nothing to build on
        raise NumericError("K: the policy's Jacobian at the equilibrium overflows float64 (give policy.K_d)")
    if (
        settings.pgd_steps < 0
        or settings.adjoint_steps < 0
        or not settings.pgd_step > 0
        or settings.restarts < 1
        or settings.best_patience < 0
    ):
        raise ArgumentError(
            "settings", "pgd_steps, adjoint_steps and best_patience must be >= 0, pgd_step > 0, restarts >= 1"
        )
    if loop is None:
        loop = closed_loop(problem, x0=setup.equilibrium.x_star)
    box = None
    if setup.x0_dev is not None:  # the attack also picks the start in the initial set
        c, r = setup.x0_dev
        box = (setup.equilibrium.x_star + c, r)
    run = _Attack(problem, loop, probe, K, int(T), settings, box)
    run.progress = progress
    if box is None:
        pattern = sign_pattern(problem.plant, K, probe, int(T))
    else:
        pattern, run.x0_sign = worst_start(
            problem.plant, K, probe, int(T), problem.w_bar, box, setup.equilibrium.x_star, run.z_star
        )
    # The sign candidate is scored by this one evaluation (a batch of one) whatever the method:
    # batched matmuls round differently by batch size and CPU kernel, and pgd and best keep it as
    # a start, so they can never fall below `sign`, not even by an ulp.
    sign = run.evaluate(["sign"], run.w_bar * pattern[None], search=False)
    if method == "sign":
        best = sign
    elif method == "pgd":
        best = run.replay(sign, [("pgd", run.pgd(sign))])
    else:
        best = run.strongest(sign, pattern)
    return run.result(method, best, tuple(target))


def make_probe(problem: Problem, target) -> Probe:
    """The Probe of a target (signal, index[, side]): a combination's row from problem.limits."""
    signal, index, side = parts(target)
    if signal != "z":
        return Probe(signal, index, side)
    comb = problem.limits.z[index]
    return Probe(signal, index, side, comb.row, comb.u_row if comb.over_u else None)


class _Attack:
    """One attack: the loop, the target, the level, and a log of the candidates' scores."""

    def __init__(
        self,
        problem: Problem,
        loop: ClosedLoop,
        target: Probe,
        K: Matrix,
        T: int,
        settings: AttackSettings,
        box: tuple[Vector, Vector] | None = None,
    ):
        self.problem, self.loop, self.target, self.K, self.T, self.settings = problem, loop, target, K, T, settings
        self.w_inf = float(problem.w_inf)
        self.w_bar = problem.w_bar  # (q,) per-channel bound: attack level and fixed noise
        # The initial set (centre, r): candidates may start anywhere in it; None: at loop.x0.
        self.box = box
        self.x0_sign: Vector | None = None  # the sign attack's worst start (set with the box)
        self.log: list[tuple[str, float]] = []
        self.progress: Callable[[str], None] | None = None
        if target.signal == "z":
            self.z_star = float(loop.x0 @ cast(Vector, target.row))
            if target.u_row is not None:  # + u_row . u* at the rest point
                self.z_star += float(target.u_row @ [rest_value(loop, "u", i) for i in range(loop.plant.m)])
        else:
            self.z_star = rest_value(loop, target.signal, target.index)
        method = "adjoint" if settings.gradient == "auto" else settings.gradient

        def gradient(scored: Scored, t_star: np.ndarray, sgn: np.ndarray) -> LoopGradient:
            return loop_gradient(loop, scored.w, scored.traj, target, t_star, sgn, method)

        self.gradient = gradient
        # The search runs on the loop's base affine piece where it has one (affine_piece.py:
        # equal to `simulate` up to rounding); what it finds is replayed through `simulate`.
        piece = base_piece(loop)
        self.search = settings.search and piece is not None and piece.quantiser is None and piece.powers(T) is not None

    def evaluate(self, names: list[str], w: np.ndarray, x0: np.ndarray | None = None, search: bool = True) -> Scored:
        """Simulate and score; x0 (N, n) the starts (default: the sign attack's worst start with
        an initial set, else loop.x0). search: by the search engine where the loop has one."""
        if self.progress is not None:
            self.progress(names[0].split(":")[0])
        if x0 is None and self.x0_sign is not None:
            x0 = np.broadcast_to(self.x0_sign, (len(names), self.loop.plant.n))
        return evaluate(self.loop, self.target, names, w, x0, search=search and self.search)

    def replay(self, sign: Scored, found: list[tuple[str, Scored]]) -> Scored:
        """The candidates the search found (name, a batch of one), replayed through the real loop
        (`simulate`) in one batch and logged with those peaks; the strongest of them and `sign`
        (the first on a tie). Without the search engine they were simulated so already."""
        todo = [i for i, (_, c) in enumerate(found) if c is not sign]
        if self.search and todo:  # (no progress stage: a short last step)
            batch = join(*(found[i][1] for i in todo))
            ref = evaluate(self.loop, self.target, batch.names, batch.w, batch.x0)
            for k, i in enumerate(todo):
                found[i] = (found[i][0], ref.pick(k))
        best = sign
        for name, c in found:
            self.log.append((name, float(c.score[0])))
            if c.score[0] > best.score[0]:
                best = c
        return best

    def pgd(self, starts: Scored, patience: int = 0) -> Scored:
        """pgd from every start; the strongest iterate (a batch of one, not yet replayed)."""
        s = self.settings
        best = pgd(
            self.evaluate,
            self.gradient,
            starts,
            self.w_bar,
            s.pgd_steps,
            s.pgd_step,
            s.pgd_scales,
            patience,
            self.box,
        )
        return best.pick(best.top())

    def strongest(self, sign: Scored, pattern: Matrix) -> Scored:
        """docs/method.md, "Attacks": the designed candidates in one batch, then the adjoint
        iteration and pgd from the strongest few of them at once; the best wins."""
        s = self.settings
        w_bar, T, q = self.w_bar, self.T, self.problem.plant.q
        names, seqs = ["sign-"], [-w_bar * pattern[None]]
        omegas = phases = None
        if s.square_freqs > 0 and s.square_phases > 0:
            omegas, phases = square_grid(self.problem.plant, self.K, self.target, T, s.square_freqs, s.square_phases)
            waves = square_waves(omegas, phases, T, q)
            names += [f"square:{i}" for i in range(len(waves))]
            seqs.append(w_bar * waves)
        x0 = None
        if self.x0_sign is not None:  # sign- starts from the mirrored vertex, the others at the sign start
            x0 = np.broadcast_to(self.x0_sign, (len(names), self.loop.plant.n)).copy()
            centre, r = cast(tuple[Vector, Vector], self.box)  # (clipped: 2 c - x0 may round an ulp out of the set)
            x0[0] = np.clip(2.0 * centre - self.x0_sign, centre - r, centre + r)
        designed = self.evaluate(names, np.concatenate(seqs), x0)
        found: list[tuple[str, Scored]] = []
        if omegas is not None:
            i = 1 + int(np.argmax(designed.score[1:]))
            f, ph = divmod(i - 1, s.square_phases)
            found.append((f"square(omega={omegas[f]:.4g}, phase={cast(Vector, phases)[ph]:.3g})", designed.pick(i)))
        found += [("sign", sign), ("sign-", designed.pick(0))]
        # Starts: the sign attack first (so ties keep it), then the strongest other candidates.
        pool = join(sign, designed)
        order = np.argsort(-pool.score[1:], kind="stable")[: s.restarts - 1] + 1
        starts = pool.pick(np.concatenate([[0], order]))
        chains = adjoint_iteration(self.evaluate, self.gradient, starts, w_bar, s.adjoint_steps, self.box)
        if chains.score.max() > starts.score.max():
            found.append(("adjoint", chains.pick(chains.top())))
        found.append(("pgd", self.pgd(chains, s.best_patience)))
        return self.replay(sign, found)

    def result(self, method: str, best: Scored, target: tuple) -> AttackResult:
        i = best.top()
        traj = Trajectory(best.traj.x[i : i + 1], best.traj.y[i : i + 1], best.traj.u[i : i + 1])
        peaks = {k: v[0] for k, v in traj.peaks().items()}
        violations = broken_limits(self.problem.limits, peaks, traj.extremes(self.problem.limits))
        dev = np.nan_to_num(np.abs(best.z[i] - self.z_star), nan=np.inf)
        side = self.target.side
        return AttackResult(
            method=method,
            target=target,
            w_inf=self.w_inf,
            T=self.T,
            plant=self.loop.name,
            max_deviation=float(best.score[i]) * (side or 1),
            max_from_equilibrium=float(dev.max()),
            t_max=int(best.t_peak[i]),
            equilibrium_value=self.z_star,
            violates=bool(violations),
            violations=violations,
            w=best.w[i],
            trajectory=traj,
            peaks=peaks,
            K=self.K,
            candidates=tuple((name, v * (side or 1)) for name, v in self.log),
            x0=traj.x[0, 0].copy(),
        )


def _check_target(problem: Problem, target: Target) -> None:
    plant = problem.plant
    sizes = signal_sizes(plant, len(problem.limits.z))
    if not isinstance(target, tuple) or len(target) not in (2, 3):
        raise ArgumentError("target", f"expected (signal, index) or (signal, index, side), got {target!r}")
    signal, index = target[:2]
    side = target[2] if len(target) == 3 else 0
    if (
        signal not in sizes
        or not isinstance(index, (int, np.integer))
        or isinstance(index, bool)
        or not 0 <= index < sizes[signal]
        or side not in (-1, 0, 1)
    ):
        combos = f", z[0..{sizes['z'] - 1}]" if "z" in sizes else ""
        raise ArgumentError(
            "target",
            f"expected x[0..{plant.n - 1}], y[0..{plant.p - 1}]{combos} or u[0..{plant.m - 1}] "
            f"(and a side -1 or +1), got {target!r}",
        )
