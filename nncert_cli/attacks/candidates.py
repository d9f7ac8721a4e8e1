"""Designed attack sequences and their scores (docs/method.md, "Attacks").

Every candidate is a sequence w[0..T] with |w[t]| <= w_inf, scored by the peak of the target,
max_t |z[t]|, in the TRUE closed loop (`simulate.py`). The designed ones:

    sign     the paper's attack (eq. wattack): w_j[t] = w_inf sign((Phi_zw[T - t])_j), Phi_zw the
             target's impulse response in the loop linearised around u = K y;
    sign-    its negation (the loop around x* need not be symmetric);
    square   square waves at the closed-loop resonance, frequencies and phases scanned.

With an initial set the sign attack also picks its start (worst_start): the vertex of the set and
the aim time that the linearised loop says reach farthest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nncert_cli.attacks.affine_piece import simulate_search
from nncert_cli.loop.plant import Plant
from nncert_cli.loop.simulate import ClosedLoop, Trajectory, simulate
from nncert_cli.loop.transfer import closed_loop_matrix
from nncert_cli.spec.targets import Target
from nncert_cli.types import Matrix, Vector


@dataclass(frozen=True)
class Probe:
    """What an attack scores: the target z along a trajectory and the way it is pushed.

    z is x[index], y[index] or u[index], or row . x + u_row . u for a limit on a combination
    (signal 'z'; sampled like a state, x[0..T], when it has no control part, else like u, t < T).
    side 0: the peak of |z| (a symmetric limit); +1: the largest z; -1: the smallest z (scored
    as the largest -z)."""

    signal: str
    index: int
    side: int = 0
    row: Vector | None = None
    u_row: Vector | None = None  # the control part of a combination, or None

    def values(self, traj: Trajectory) -> np.ndarray:
        """(N, len) z along each trajectory."""
        if self.signal == "z":
            if self.u_row is not None:
                return traj.x[:, : traj.u.shape[1]] @ self.row + traj.u @ self.u_row
            return traj.x @ self.row
        return traj.signal(self.signal)[:, :, self.index]

    def pushed(self, z: np.ndarray) -> np.ndarray:
        """What the attack maximises: |z|, z or -z (nan, a diverged loop, scores inf)."""
        v = np.abs(z) if self.side == 0 else self.side * z
        return np.nan_to_num(v, nan=np.inf)

    @property
    def state_like(self) -> bool:
        """Sampled at x[0..T] (a state or a combination of states), not y, u [0..T-1]."""
        return self.signal == "x" or (self.signal == "z" and self.u_row is None)


def as_probe(target: Target | Probe) -> Probe:
    """A Probe as it is, or one of a (signal, index[, side]) target of x, y or u."""
    if isinstance(target, Probe):
        return target
    if target[0] == "z":
        raise ValueError("a combination target needs its row: make it with attack.probe(problem, target)")
    return Probe(target[0], int(target[1]), int(target[2]) if len(target) == 3 else 0)


@dataclass(frozen=True)
class Scored:
    """Candidate sequences w (N, T+1, q) with their trajectories and scores (max |z| each)."""

    names: tuple[str, ...]
    w: np.ndarray
    traj: Trajectory
    score: np.ndarray  # (N,), inf where the loop diverged
    t_peak: np.ndarray  # (N,)
    z: np.ndarray  # (N, len) the target along each trajectory
    side: int = 0  # the probe's side: the optimisers ascend side * z (0: sign(z) at the peak)

    @property
    def x0(self) -> np.ndarray:
        """(N, n) the start of each candidate."""
        return self.traj.x[:, 0]

    def top(self) -> int:
        return int(np.argmax(self.score))

    def pick(self, idx) -> Scored:
        """The candidates at indices `idx` (an int or an index array), as a batch."""
        idx = np.atleast_1d(np.asarray(idx, dtype=np.int64))
        return Scored(
            tuple(self.names[i] for i in idx),
            self.w[idx],
            Trajectory(self.traj.x[idx], self.traj.y[idx], self.traj.u[idx]),
            self.score[idx],
            self.t_peak[idx],
            self.z[idx],
            self.side,
        )


def evaluate(
    loop: ClosedLoop, target: Target | Probe, names, w: np.ndarray, x0: np.ndarray | None = None, search: bool = False
) -> Scored:
    """Simulate the sequences w (N, T+1, q) in one batch, from x0 (N, n) (default loop.x0), and
    score them. search: by the search engine (affine_piece.simulate_search: equal to rounding,
    not bit for bit) instead of `simulate`."""
    probe = as_probe(target)
    w = np.asarray(w, dtype=np.float64)
    if search:
        traj = simulate_search(loop, w, None if x0 is None else np.asarray(x0, dtype=np.float64))
    else:
        traj = simulate(loop, w) if x0 is None else simulate(loop, w, x0=np.asarray(x0, dtype=np.float64))
    z = probe.values(traj)
    mag = probe.pushed(z)
    return Scored(tuple(names), w, traj, mag.max(axis=1), mag.argmax(axis=1), z, probe.side)


def join(*batches: Scored) -> Scored:
    """Several scored batches as one (same T)."""
    return Scored(
        tuple(n for b in batches for n in b.names),
        np.concatenate([b.w for b in batches]),
        Trajectory(*(np.concatenate([getattr(b.traj, s) for b in batches]) for s in ("x", "y", "u"))),
        np.concatenate([b.score for b in batches]),
        np.concatenate([b.t_peak for b in batches]),
        np.concatenate([b.z for b in batches]),
        batches[0].side,
    )


def sign_pattern(plant: Plant, K: Matrix, target: Target | Probe, T: int) -> Matrix:
    """sign((Phi_zw[T - t])_j) for t = 0..T -> (T+1, q) in {-1, 0, 1} (Section 4.2, eq. wattack).

    Phi_zw is the target's impulse response in the loop u = K y: Phi[0] the feedthrough,
    Phi[k] = c A_cl^(k-1) B_cl with B_cl = B K D_w + B_w and c = e_i (x), C_i (y) or K_i C (u).
    """
    c, d = target_row(plant, K, target)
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
    # A target pushed down (side -1) takes the opposite signs: the sign attack on -z.
    return np.sign(phi[::-1]) * (-1.0 if as_probe(target).side < 0 else 1.0)


def worst_start(
    plant: Plant,
    K: Matrix,
    target: Target | Probe,
    T: int,
    w_bar: Vector,
    box: tuple[Vector, Vector],
    x_star: Vector,
    z_star: float,
) -> tuple[Matrix, Vector]:
    """The sign attack with the worst start of the initial set x0 in centre +/- r, on the loop
    linearised around u = K y: for each time tau <= T and direction s = +-1, the target can reach
        s (z* + c_z A^tau (centre - x*)) + |c_z A^tau| r + sum_{k<=tau} |Phi[k]| w_bar
    (the free response of the start plus the sign attack aimed at tau). The best (tau, s) gives
    w[t] = s sign(Phi[tau - t]) for t <= tau (0 after) and x0 = centre + s r sign(c_z A^tau).
    Returns (pattern (T+1, q) in {-1, 0, 1}, x0 (n,)). z*: the target at x* with w = 0."""
    centre, r = box
    c_z, d = target_row(plant, K, target)
    A_cl = closed_loop_matrix(plant, K)
    B_cl = plant.B @ K @ plant.D_w + plant.B_w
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
    side = as_probe(target).side
    if side:  # a target pushed one way: only that direction counts
        scores[0 if side < 0 else 1] = -np.inf
    s_index, tau = np.unravel_index(int(np.argmax(scores)), scores.shape)  # type: ignore[assignment]
    s = 1.0 if s_index == 0 else -1.0
    pattern = np.zeros((T + 1, plant.q))
    pattern[: tau + 1] = s * np.sign(phi[tau::-1])
    x0 = centre + s * r * np.sign(free[tau])
    return pattern, x0


def resonance(plant: Plant, K: Matrix, target: Target | Probe, n_grid: int = 2048, T: int = 2500) -> float:
    """The frequency (rad/step) maximising sum_j |G_j(e^{i omega})| of the target's channel in the
    loop around K, on a geometric grid over [pi / T, pi]."""
    c, d = target_row(plant, K, target)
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


def square_grid(
    plant: Plant, K: Matrix, target: Target | Probe, T: int, freqs: int, phases: int
) -> tuple[Vector, Vector]:
    """(omegas, phases) scanned by the square-wave candidates: `freqs` frequencies over [0.5, 2] x
    the resonance (geometric) and `phases` phases over [0, 2 pi)."""
    omega_r = resonance(plant, K, target, T=T)
    omegas = np.clip(omega_r * np.geomspace(0.5, 2.0, freqs), np.pi / T, np.pi)
    return omegas, 2 * np.pi * np.arange(phases) / phases


def target_row(plant: Plant, K: Matrix, target: Target | Probe) -> tuple[Vector, Vector]:
    """(c, d): z = c x + d w in the loop u = K y (+ u0), so Phi[0] = d, Phi[k] = c A_cl^(k-1) B_cl."""
    probe = as_probe(target)
    signal, i = probe.signal, probe.index
    if signal == "z":
        c, d = np.asarray(probe.row, dtype=np.float64).copy(), np.zeros(plant.q)
        if probe.u_row is not None:  # + u_row . u, u = K (C x + D_w w)
            c, d = c + probe.u_row @ K @ plant.C, probe.u_row @ K @ plant.D_w
        return c, d
    if signal == "x":
        return np.eye(plant.n)[i], np.zeros(plant.q)
    if signal == "y":
        return plant.C[i].copy(), plant.D_w[i].copy()
    return K[i] @ plant.C, K[i] @ plant.D_w
