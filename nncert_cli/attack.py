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
          response, repeat) and pgd from the best of these; the strongest wins.

Gradients: the loop is piecewise linear in w on a linear plant (ReLU network, saturation; a
quantiser passes its gradient straight through), so d z[t*] / d w is the impulse response of
the loop re-linearised along the trajectory (on the nonlinear plant, with the plant's own
Jacobians along it). `gradient='adjoint'` computes it by the backward (adjoint) recursion in
numpy (plant Jacobians of a step function by one batched torch pass), `gradient='torch'` by
autograd through the whole `simulate_torch` graph. They agree to rounding (tested); 'auto' is the
adjoint, about 25x faster at T = 2500 (a 2,500-step autograd graph of tiny ops is slow on CPU).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from nncert_cli.certify import prepare
from nncert_cli.errors import ArgumentError, NumericError
from nncert_cli.montecarlo import STEPS_DEFAULT, MonteCarloResult, montecarlo
from nncert_cli.plant import Plant
from nncert_cli.policy import Policy
from nncert_cli.problem import Problem
from nncert_cli.simulate import (
    ClosedLoop,
    Trajectory,
    broken_limits,
    closed_loop,
    rest_value,
    simulate,
    simulate_torch,
)
from nncert_cli.spec import Spec
from nncert_cli.target import Target
from nncert_cli.transfer import closed_loop_matrix
from nncert_cli.types import Matrix, Vector

METHODS = ("sign", "pgd", "best")
GRADIENTS = ("auto", "adjoint", "torch")
T_DEFAULT = 2500

@dataclass(frozen=True)
class AttackSettings:
    """Knobs of the iterative attacks (the sign attack has none)."""

    pgd_steps: int = 30
    pgd_step: float = 0.5  # first step, as a fraction of w_inf; decays linearly to 1/pgd_steps of it
    adjoint_steps: int = 10
    square_freqs: int = 25  # frequencies scanned over [0.5, 2] x the resonance (geometric grid)
    square_phases: int = 4
    gradient: str = "auto"


@dataclass(frozen=True)
class AttackResult:
    """One attack, physical units (the CLI converts): the peak of the target and the sequence.

    max_deviation = max_t |z[t]| (absolute, as the limit bounds it; inf if the loop diverged);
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
    _check_target(problem.plant, target)
    if not isinstance(T, (int, np.integer)) or isinstance(T, bool) or T < 1:
        raise ArgumentError("T", f"expected a positive integer, got {T!r}")
    setup = prepare(problem)
    K = setup.K_d if K is None else np.asarray(K, dtype=np.float64)
    if K.shape != (problem.plant.m, problem.plant.p):
        raise ArgumentError("K", f"expected {problem.plant.m}x{problem.plant.p}, got {'x'.join(map(str, K.shape))}")
    if not np.all(np.isfinite(K)):  # the sign attack is built on K: nothing to build on
        raise NumericError("K: the policy's Jacobian at the equilibrium overflows float64 (give policy.K_d)")
    if settings.pgd_steps < 0 or settings.adjoint_steps < 0 or not settings.pgd_step > 0:
        raise ArgumentError("settings", "pgd_steps and adjoint_steps must be >= 0 and pgd_step > 0")
    if loop is None:
        loop = closed_loop(problem, x0=setup.equilibrium.x_star)
    box = None
    if setup.x0_dev is not None:  # the attack also picks the start in the initial set
        c, r = setup.x0_dev
        centre = setup.equilibrium.x_star + c
        box = (centre, r)
    run = _Runner(problem, loop, target, K, int(T), settings, box)
    run.progress = progress
    if box is None:
        pattern = sign_pattern(problem.plant, K, target, int(T))
    else:
        pattern, run.x0_sign = worst_start(
            problem, K, target, int(T), box, setup.equilibrium.x_star, rest_value(loop, *target)
        )
    if method == "sign":
        best = run.evaluate({"sign": run.w_bar * pattern})
    elif method == "pgd":
        start = run.evaluate({"sign": run.w_bar * pattern})
        best = run.pgd(start)
    else:
        best = run.strongest(pattern)
    return run.result(method, best)


def worst_start(
    problem: Problem, K: Matrix, target: Target, T: int, box: tuple[Vector, Vector], x_star: Vector, z_star: float
) -> tuple[Matrix, Vector]:
    """The sign attack with the worst start of the initial set x0 in centre +/- r, on the loop
    linearised around u = K y: for each time tau <= T and direction s = +-1, the target can reach
        s (z* + c_z A^tau (centre - x*)) + |c_z A^tau| r + sum_{k<=tau} |Phi[k]| w_bar
    (the free response of the start plus the sign attack aimed at tau). The best (tau, s) gives
    w[t] = s sign(Phi[tau - t]) for t <= tau (0 after) and x0 = centre + s r sign(c_z A^tau).
    Returns (pattern (T+1, q) in {-1, 0, 1}, x0 (n,)). z*: the target at x* with w = 0."""
    plant = problem.plant
    centre, r = box
    c_z, d = _target_row(plant, K, target)
    A_cl = closed_loop_matrix(plant, K)
    B_cl = plant.B @ K @ plant.D_w + plant.B_w
    w_bar = problem.w_bar
    free = np.empty((T + 1, plant.n))  # c_z A^tau
    v = c_z.copy()
    with np.errstate(over="ignore", invalid="ignore"):
        for tau in range(T + 1):
            free[tau] = v
            v = v @ A_cl
        phi = np.vstack([d[None], free[:T] @ B_cl])  # Phi[0..T]
        reach = np.cumsum(np.abs(phi) @ w_bar)  # sum_{k <= tau} |Phi[k]| w_bar
        offset = free @ (centre - x_star)  # c_z A^tau (centre - x*): the free response of the centre
        spread = np.abs(free) @ r
        scores = np.stack([z_star + offset, -(z_star + offset)]) + spread + reach
    scores = np.where(np.isfinite(scores), scores, -np.inf)
    s_index, tau = np.unravel_index(int(np.argmax(scores)), scores.shape)
    s = 1.0 if s_index == 0 else -1.0
    pattern = np.zeros((T + 1, plant.q))
    pattern[: tau + 1] = s * np.sign(phi[tau::-1])
    x0 = centre + s * r * np.sign(free[tau])
    return pattern, x0


def sign_pattern(plant: Plant, K: Matrix, target: Target, T: int) -> Matrix:
    """sign((Phi_zw[T - t])_j) for t = 0..T -> (T+1, q) in {-1, 0, 1} (Section 4.2, eq. wattack).

    Phi_zw is the target's impulse response in the loop u = K y: Phi[0] the feedthrough,
    Phi[k] = c A_cl^(k-1) B_cl with B_cl = B K D_w + B_w and c = e_i (x), C_i (y) or K_i C (u).
    """
    c, d = _target_row(plant, K, target)
    A_cl = closed_loop_matrix(plant, K)
    B_cl = plant.B @ K @ plant.D_w + plant.B_w
    phi = np.empty((T + 1, plant.q))
    phi[0] = d
    v = c.copy()
    for k in range(1, T + 1):
        phi[k] = v @ B_cl
        v = v @ A_cl
        # Only signs matter: rescale so an unstable or slow loop cannot overflow.
        scale = np.abs(v).max()
        if scale > 0 and np.isfinite(scale):
            v /= scale
    return np.sign(phi[::-1])


def resonance(plant: Plant, K: Matrix, target: Target, n_grid: int = 2048, T: int = T_DEFAULT) -> float:
    """The frequency (rad/step) maximising sum_j |G_j(e^{i omega})| of the target's channel in the
    loop around K, on a geometric grid over [pi / T, pi]."""
    c, d = _target_row(plant, K, target)
    A_cl = closed_loop_matrix(plant, K)
    B_cl = plant.B @ K @ plant.D_w + plant.B_w
    omega = np.geomspace(np.pi / max(T, 2), np.pi, n_grid)
    z = np.exp(1j * omega)
    resolvent = np.linalg.solve(z[:, None, None] * np.eye(plant.n) - A_cl, np.broadcast_to(B_cl, (n_grid, *B_cl.shape)))
    gain = np.abs(np.einsum("i,kij->kj", c, resolvent) + d).sum(axis=1)
    return float(omega[int(np.argmax(gain))])


def square_waves(omegas: Vector, phases: Vector, T: int, q: int) -> np.ndarray:
    """Unit square waves sign(cos(omega (t - T) + phase)) for every (omega, phase) -> (F*P, T+1, q)."""
    t = np.arange(T + 1) - T
    arg = omegas[:, None, None] * t[None, None, :] + phases[None, :, None]
    waves = np.where(np.cos(arg) >= 0.0, 1.0, -1.0).reshape(-1, T + 1)
    return np.repeat(waves[:, :, None], q, axis=2)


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
) -> BreakingLevel:
    """Bisect w (spec units) on "the attack's max |z| exceeds x_lim" (Figure 3b's unsafe curves).

    method: one of METHODS, or 'montecarlo' (i.i.d. attacks, mc_steps steps, mc_dist, seed: the
    same random pattern scaled at every level). x_lim in spec units (default: the spec's limit
    on the target); target default the spec's watch. Only the target's limit counts here.
    """
    if method not in (*METHODS, "montecarlo"):
        raise ArgumentError("method", f"expected one of {', '.join(METHODS)} or montecarlo, got {method!r}")
    target = spec.watch if target is None else target
    signal, index = target
    unit = spec.unit_of(signal, index)
    lim = float(getattr(spec.problem.limits, signal)[index]) / unit if x_lim is None else float(x_lim)
    if not (np.isfinite(lim) and lim > 0):
        raise ArgumentError("x_lim", f"expected a positive finite limit on {signal}[{index}], got {lim:g}")
    if not (0 < rel_tol < 1):
        raise ArgumentError("rel_tol", f"expected a number in (0, 1), got {rel_tol:g}")
    loop = closed_loop(spec.problem, plant=plant, simulator=spec.simulator)
    evals = 0

    def broken(w: float) -> tuple[bool, AttackResult | MonteCarloResult]:
        nonlocal evals
        evals += 1
        problem = spec.with_w(w).problem
        if method == "montecarlo":
            res = montecarlo(problem, target, loop=loop, steps=mc_steps, dist=mc_dist, seed=seed)
            return not (res.max_abs <= lim * unit), res
        res = attack(problem, target, method, T=T, loop=loop, settings=settings)
        return not (res.max_deviation <= lim * unit), res

    # A first guess from the response at one unit: exact for a linear loop, a good start otherwise.
    _, probe = broken(1.0)
    rest = abs(probe.equilibrium_value) / unit
    peak = probe.max_abs if isinstance(probe, MonteCarloResult) else probe.max_from_equilibrium
    gain = (peak if isinstance(probe, AttackResult) else peak - abs(probe.equilibrium_value)) / unit
    w = (lim - rest) / gain if gain > 0 and np.isfinite(gain) and lim > rest else 1.0
    w = float(min(max(w, 1e-9), w_max))
    hold, hi, hi_res = 0.0, None, None
    ok, res = broken(w)
    if ok:
        hi, hi_res = w, res
    else:
        hold = w
    while hi is None:  # grow until the attack breaks the limit
        w = hold * 2.0
        if w > w_max:
            return BreakingLevel(lim, method, None, hold, None, evals, rel_tol)
        ok, res = broken(w)
        if ok:
            hi, hi_res = w, res
        else:
            hold = w
    while hold == 0.0:  # shrink until it holds (or the level is negligible)
        w = hi / 2.0
        if w < 1e-9 * max(hi, 1.0):
            break
        ok, res = broken(w)
        if ok:
            hi, hi_res = w, res
        else:
            hold = w
    while hi - hold > rel_tol * hi:
        mid = 0.5 * (hold + hi)
        ok, res = broken(mid)
        if ok:
            hi, hi_res = mid, res
        else:
            hold = mid
    return BreakingLevel(lim, method, hi, hold, hi_res, evals, rel_tol)


# --- internals ----------------------------------------------------------------------------------


@dataclass
class _Scored:
    """Candidate sequences (N, T+1, q) with their trajectories and scores (max |z| each)."""

    names: list[str]
    w: np.ndarray
    traj: Trajectory
    score: np.ndarray  # (N,), inf where the loop diverged
    t_peak: np.ndarray  # (N,)

    @property
    def x0(self) -> np.ndarray:
        """(N, n) the start of each candidate."""
        return self.traj.x[:, 0]

    def top(self) -> int:
        return int(np.argmax(self.score))

    def pick(self, i: int) -> _Scored:
        return _Scored(
            [self.names[i]],
            self.w[i : i + 1],
            Trajectory(self.traj.x[i : i + 1], self.traj.y[i : i + 1], self.traj.u[i : i + 1]),
            self.score[i : i + 1],
            self.t_peak[i : i + 1],
        )


class _Runner:
    """Shared state of one attack: the loop, the target, the level and a log of candidates."""

    def __init__(
        self,
        problem: Problem,
        loop: ClosedLoop,
        target: Target,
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
        signal, index = target
        self.z_star = rest_value(loop, signal, index)
        grad = "adjoint" if settings.gradient == "auto" else settings.gradient
        self.gradient: Callable[[_Scored, np.ndarray, np.ndarray], np.ndarray] = (
            self._adjoint if grad == "adjoint" else self._torch_gradient
        )

    def evaluate(self, named: dict[str, np.ndarray], log: bool = True, x0: np.ndarray | None = None) -> _Scored:
        """Simulate and score the named sequences; x0 (N, n) their starts (default: the sign
        attack's worst start with an initial set, else loop.x0)."""
        names = list(named)
        if self.progress is not None:
            self.progress(names[0].split(":")[0])
        w = np.stack([np.asarray(v, dtype=np.float64).reshape(self.T + 1, -1) for v in named.values()])
        if x0 is None and self.x0_sign is not None:
            x0 = np.broadcast_to(self.x0_sign, (len(names), self.loop.plant.n))
        traj = simulate(self.loop, w) if x0 is None else simulate(self.loop, w, x0=np.asarray(x0, dtype=np.float64))
        z = self._z(traj)
        mag = np.nan_to_num(np.abs(z), nan=np.inf)
        scored = _Scored(names, w, traj, mag.max(axis=1), mag.argmax(axis=1))
        if log:
            self.log.extend((n, float(s)) for n, s in zip(names, scored.score))
        return scored

    def _z(self, traj: Trajectory) -> np.ndarray:
        signal, index = self.target
        return traj.signal(signal)[:, :, index]

    def strongest(self, pattern: Matrix) -> _Scored:
        """docs/method.md, "Attacks": try them all, keep the best."""
        s = self.settings
        w_inf, T, q = self.w_bar, self.T, self.problem.plant.q
        # The sign candidate is scored by the very evaluation `method='sign'` makes (a batch of
        # one): batched matmuls round differently by batch size and CPU kernel, and `best` must
        # never fall below `sign`, not even by an ulp.
        sign = self.evaluate({"sign": w_inf * pattern}, log=False)
        cands = {"sign-": -w_inf * pattern}
        if s.square_freqs > 0 and s.square_phases > 0:
            omega_r = resonance(self.problem.plant, self.K, self.target, T=T)
            omegas = np.clip(omega_r * np.geomspace(0.5, 2.0, s.square_freqs), np.pi / T, np.pi)
            phases = 2 * np.pi * np.arange(s.square_phases) / s.square_phases
            waves = square_waves(omegas, phases, T, q)
            square = self.evaluate({f"square:{i}": wv for i, wv in enumerate(w_inf * waves)}, log=False)
            i = square.top()
            f, ph = divmod(i, s.square_phases)
            self.log.append((f"square(omega={omegas[f]:.4g}, phase={phases[ph]:.3g})", float(square.score[i])))
            cands["square"] = square.w[i]
        starts = None
        if self.x0_sign is not None:  # sign- starts from the mirrored vertex, the others at the sign start
            centre = self.box[0]
            starts = np.stack([2.0 * centre - self.x0_sign if n == "sign-" else self.x0_sign for n in cands])
        scored = self.evaluate(cands, log=False, x0=starts)
        self.log.append(("sign", float(sign.score[0])))
        self.log.extend((n, float(v)) for n, v in zip(scored.names, scored.score) if n != "square")
        i = scored.top()
        best = scored.pick(i) if scored.score[i] > sign.score[0] else sign
        best = self.adjoint_iteration(best)
        return self.pgd(best)

    def adjoint_iteration(self, start: _Scored) -> _Scored:
        """Re-linearise along the worst trajectory, take the sign of its impulse response, repeat."""
        best = start
        for k in range(self.settings.adjoint_steps):
            g = self.gradient(best, *self._objective(best))
            w_new = np.where(g != 0, self.w_bar * np.sign(g), best.w)
            x0_new = None
            if self.box is not None:  # the start goes to the vertex its gradient points at
                gx = self.start_gradient
                centre, r = self.box
                x0_new = np.where(gx != 0, centre + r * np.sign(gx), best.x0)
                if np.array_equal(w_new, best.w) and np.array_equal(x0_new, best.x0):
                    break
            elif np.array_equal(w_new, best.w):
                break
            cand = self.evaluate({f"adjoint:{k + 1}": w_new[0]}, log=False, x0=x0_new)
            if not cand.score[0] > best.score[0]:
                break
            best = cand
        if best is not start:
            self.log.append(("adjoint", float(best.score[0])))
        return best

    def pgd(self, start: _Scored) -> _Scored:
        """Projected sign-gradient ascent on max_t |z[t]| from `start`, keeping the best iterate.

        Two chains run side by side (one batched simulation): one ascends z at its current peak,
        the other at the designed time T. The peak's gradient alone stalls when the network's
        nonlinearity moves the peak early (measured on a saturating loop: 3.9 against 7.8).
        """
        s = self.settings
        best = start
        x0 = None if self.box is None else np.repeat(start.x0, 2, axis=0)
        current = self.evaluate({"pgd:peak": start.w[0], "pgd:final": start.w[0]}, log=False, x0=x0)
        at_final = np.array([False, True])
        for k in range(s.pgd_steps):
            decay = 1.0 - k / s.pgd_steps
            step = s.pgd_step * self.w_bar * decay
            g = self.gradient(current, *self._objective(current, at_final))
            w_new = np.clip(current.w + step * np.sign(g), -self.w_bar, self.w_bar)
            if self.box is not None:  # projected ascent on the start too, inside the initial set
                centre, r = self.box
                x0 = np.clip(current.x0 + s.pgd_step * r * decay * np.sign(self.start_gradient), centre - r, centre + r)
            current = self.evaluate({"pgd:peak": w_new[0], "pgd:final": w_new[1]}, log=False, x0=x0)
            i = current.top()
            if current.score[i] > best.score[0]:
                best = current.pick(i)
            if not np.all(np.isfinite(current.score)):
                break
        self.log.append(("pgd", float(best.score[0])))
        return best

    def _objective(self, scored: _Scored, at_final: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(t*, s) per candidate: ascend s z[t*], t* the peak of |z| (or the designed time T)."""
        z = self._z(scored.traj)
        t = scored.t_peak.copy()
        if at_final is not None:
            t[at_final] = self.T
        return t, np.where(z[np.arange(z.shape[0]), t] >= 0, 1.0, -1.0)

    def _adjoint(self, scored: _Scored, t_star: np.ndarray, sgn: np.ndarray) -> np.ndarray:
        """d (s z[t*]) / d w for each candidate (N, T+1, q): the backward recursion of the loop
        linearised along its trajectory, lambda_t = lambda_{t+1} (F_x + F_u J_t C)."""
        loop, (signal, index) = self.loop, self.target
        M = loop._np  # transposed (effective) matrices: A^T, B^T, B_w^T, C^T, D_w^T
        C, D_w = M["C"].T, M["D_w"].T
        J = policy_jacobians(loop.policy, scored.traj.y)  # (N, T+1, m, p)
        F_x, F_u, F_w = plant_jacobians(loop, scored.traj, scored.w)
        grad = np.zeros_like(scored.w)
        grad_x0 = np.zeros((scored.w.shape[0], loop.plant.n))
        for i in range(scored.w.shape[0]):
            ts = int(t_star[i])
            if signal == "x":
                lam, direct = np.eye(loop.plant.n)[index], None
            elif signal == "y":
                lam, direct = C[index].copy(), D_w[index]
            else:
                lam, direct = J[i, ts, index] @ C, J[i, ts, index] @ D_w
            if direct is not None:
                grad[i, ts] += direct
            # x[t+1] = f(x, pi(C x + D_w w), w): one backward sweep over t < t*.
            Fu_J = _at(F_u, i, ts) @ J[i, :ts]  # (ts, n, p)
            A_t = _at(F_x, i, ts) + Fu_J @ C  # (ts, n, n)
            B_t = Fu_J @ D_w + _at(F_w, i, ts)  # (ts, n, q)
            for t in range(ts - 1, -1, -1):
                grad[i, t] += lam @ B_t[t]
                lam = lam @ A_t[t]
            grad[i] *= sgn[i]
            grad_x0[i] = sgn[i] * lam  # d (s z[t*]) / d x[0]: what the start adds
        self.start_gradient = grad_x0
        return grad

    def _torch_gradient(self, scored: _Scored, t_star: np.ndarray, sgn: np.ndarray) -> np.ndarray:
        """The same gradient by autograd through the whole torch simulation."""
        import torch

        signal, index = self.target
        w = torch.tensor(scored.w, requires_grad=True)
        x0 = torch.tensor(np.ascontiguousarray(scored.x0), requires_grad=True)
        x, y, u = simulate_torch(self.loop, w, x0=x0)
        z = {"x": x, "y": y, "u": u}[signal][:, :, index]
        rows = torch.arange(z.shape[0])
        (torch.from_numpy(sgn) * z[rows, torch.from_numpy(t_star)]).sum().backward()
        self.start_gradient = x0.grad.numpy().copy()
        return w.grad.numpy().copy()

    def result(self, method: str, best: _Scored) -> AttackResult:
        signal, index = self.target
        i = best.top()
        traj = Trajectory(best.traj.x[i : i + 1], best.traj.y[i : i + 1], best.traj.u[i : i + 1])
        z = self._z(traj)[0]
        peaks = {k: v[0] for k, v in traj.peaks().items()}
        violations = broken_limits(self.problem.limits, peaks)
        dev = np.nan_to_num(np.abs(z - self.z_star), nan=np.inf)
        return AttackResult(
            method=method,
            target=(signal, index),
            w_inf=self.w_inf,
            T=self.T,
            plant=self.loop.name,
            max_deviation=float(best.score[i]),
            max_from_equilibrium=float(dev.max()),
            t_max=int(best.t_peak[i]),
            equilibrium_value=self.z_star,
            violates=bool(violations),
            violations=violations,
            w=best.w[i],
            trajectory=traj,
            peaks=peaks,
            K=self.K,
            candidates=tuple(self.log),
            x0=traj.x[0, 0].copy(),
        )


def policy_jacobians(policy: Policy, y: np.ndarray) -> np.ndarray:
    """d pi_c / d y at every point of y (..., p) -> (..., m, p): Policy.jacobian, batched over any
    leading axes; pi_c is pi without its quantiser (straight-through)."""
    y = np.asarray(y, dtype=np.float64)
    J = policy.jacobian(y.reshape(-1, y.shape[-1]))
    return J.reshape(*y.shape[:-1], *J.shape[1:])


def plant_jacobians(loop: ClosedLoop, traj: Trajectory, w: np.ndarray):
    """Jacobians of the state update x+ = f(x, u, w) along trajectories: (F_x, F_u, F_w), each
    (N, T, n, .) for a step function (by torch autograd on the whole batch at once: rows are
    independent, so n backward passes give every Jacobian), or the constant (n, .) matrices of
    a linear update."""
    M = loop._np
    if loop.step is None:
        return M["A"].T, M["B"].T, M["B_w"].T
    if getattr(loop.step, "numpy_only", False):
        return _difference_jacobians(loop, traj, w)
    import torch

    N, T = w.shape[:2]
    n, m, q = loop.plant.n, loop.plant.m, loop.plant.q
    x = torch.tensor(traj.x[:, :T].reshape(-1, n), requires_grad=True)
    u = torch.tensor(traj.u.reshape(-1, m), requires_grad=True)
    ww = torch.tensor(w.reshape(-1, q), requires_grad=True)
    out = loop.step(x, u, ww)
    rows = [torch.autograd.grad(out[:, k].sum(), (x, u, ww), retain_graph=True, allow_unused=True) for k in range(n)]

    def stack(j: int, size: int) -> np.ndarray:
        cols = [np.zeros((N * T, size)) if r[j] is None else r[j].numpy() for r in rows]
        return np.stack(cols, axis=1).reshape(N, T, n, size)

    return stack(0, n), stack(1, m), stack(2, q)


def _difference_jacobians(loop: ClosedLoop, traj: Trajectory, w: np.ndarray):
    """(F_x, F_u, F_w) of a numpy-only step by central differences, batched over every point: a
    user's simulator need not be differentiable, and the attack only needs a search direction."""
    N, T = w.shape[:2]
    n, m, q = loop.plant.n, loop.plant.m, loop.plant.q
    args = [traj.x[:, :T].reshape(-1, n), traj.u.reshape(-1, m), w.reshape(-1, q)]
    out = []
    for k, size in enumerate((n, m, q)):
        cols = []
        for j in range(size):
            h = 1e-6 * np.maximum(1.0, np.abs(args[k][:, j]))
            plus = [a.copy() for a in args]
            minus = [a.copy() for a in args]
            plus[k][:, j] += h
            minus[k][:, j] -= h
            cols.append((loop.step(*plus) - loop.step(*minus)) / (2.0 * h)[:, None])
        out.append(np.stack(cols, axis=2).reshape(N, T, n, size) if size else np.zeros((N, T, n, 0)))
    return tuple(out)


def _at(F: np.ndarray, i: int, ts: int) -> np.ndarray:
    """The first ts Jacobians of candidate i, or the constant matrix of a linear update."""
    return F if F.ndim == 2 else F[i, :ts]


def _target_row(plant: Plant, K: Matrix, target: Target) -> tuple[Vector, Vector]:
    """(c, d): z = c x + d w in the loop u = K y (+ u0), so Phi[0] = d, Phi[k] = c A_cl^(k-1) B_cl."""
    signal, i = target
    if signal == "x":
        return np.eye(plant.n)[i], np.zeros(plant.q)
    if signal == "y":
        return plant.C[i].copy(), plant.D_w[i].copy()
    return K[i] @ plant.C, K[i] @ plant.D_w


def _check_target(plant: Plant, target: Target) -> None:
    sizes = {"x": plant.n, "y": plant.p, "u": plant.m}
    try:
        signal, index = target
    except (TypeError, ValueError):
        raise ArgumentError("target", f"expected (signal, index), got {target!r}") from None
    if signal not in sizes or not isinstance(index, (int, np.integer)) or not 0 <= index < sizes[signal]:
        raise ArgumentError(
            "target", f"expected x[0..{plant.n - 1}], y[0..{plant.p - 1}] or u[0..{plant.m - 1}], got {target!r}"
        )
