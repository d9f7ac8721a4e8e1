"""The gradient of one sample of the closed loop's response with respect to the whole attack.

For attack sequences w (N, T, q) with their trajectories, d (s_i z_i[t*_i]) / d w_i, where z is a
state, measurement or control component, t*_i a step and s_i = +-1. The loop is piecewise linear
in w on a linear plant (ReLU network, saturation; a quantiser passes its gradient straight
through), so this is the impulse response of the loop re-linearised along the trajectory (on a
nonlinear plant, with the plant's own Jacobians along it). Two ways, equal to rounding (tested):

    adjoint  the backward recursion lambda_t = lambda_{t+1} (F_x + F_u J_t C), grad_t =
             lambda_{t+1} (F_u J_t D_w + F_w), batched over the N sequences. On a linear plant F_u J_t C
             has rank m, so one step is lambda F_x + (lambda F_u) (J_t C): two products with the
             plant's matrices and m rows, never an n x n matrix per step.
    torch    autograd through the whole `simulate_torch` graph (slow at T = 2500: a long chain of
             tiny operations).
"""

from __future__ import annotations

from typing import NamedTuple, cast

import numpy as np

from nncert_cli.attacks.affine_piece import AffinePiece, base_piece
from nncert_cli.attacks.candidates import Probe, as_probe
from nncert_cli.errors import ArgumentError
from nncert_cli.loop.simulate import ClosedLoop, StepFn, Trajectory, simulate_torch
from nncert_cli.policy.jacobians import policy_jacobians
from nncert_cli.spec.targets import Target

GRADIENTS = ("auto", "adjoint", "torch")


class LoopGradient(NamedTuple):
    """d (s z[t*]) / d w (N, T, q) and d (s z[t*]) / d x[0] (N, n): what the start adds."""

    w: np.ndarray
    x0: np.ndarray


def loop_gradient(
    loop: ClosedLoop,
    w: np.ndarray,
    traj: Trajectory,
    target: Target | Probe,
    t_star: np.ndarray,
    sign: np.ndarray,
    method: str = "auto",
) -> LoopGradient:
    """d (sign_i z_i[t*_i]) / d w_i (N, T, q) and / d x_i[0] (N, n), z the target of trajectories
    `traj` of `loop` under w (N, T, q) from traj.x[:, 0]. t_star (N,) indexes x[0..T] for a state
    target, y / u [0..T-1] otherwise."""
    if method not in GRADIENTS:
        raise ArgumentError("gradient", f"expected one of {', '.join(GRADIENTS)}, got {method!r}")
    t_star = np.asarray(t_star, dtype=np.int64)
    sign = np.asarray(sign, dtype=np.float64)
    if method == "torch":
        return _torch_gradient(loop, w, traj.x[:, 0], target, t_star, sign)
    return _adjoint(loop, w, traj, target, t_star, sign)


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
    step = cast(StepFn, loop.step)  # (called for a loop with a step function only)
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
            cols.append((step(*plus) - step(*minus)) / (2.0 * h)[:, None])
        out.append(np.stack(cols, axis=2).reshape(N, T, n, size) if size else np.zeros((N, T, n, 0)))
    return tuple(out)


def _adjoint(
    loop: ClosedLoop, w: np.ndarray, traj: Trajectory, target: Target | Probe, t_star: np.ndarray, sgn: np.ndarray
) -> LoopGradient:
    probe = as_probe(target)
    signal, index = probe.signal, probe.index
    M = loop._np  # transposed (effective) matrices: A^T, B^T, B_w^T, C^T, D_w^T
    C, D_w = M["C"].T, M["D_w"].T
    N, T, q = w.shape
    n, m = loop.plant.n, loop.plant.m
    F_x, F_u, F_w = plant_jacobians(loop, traj, w)
    piece = None if F_x.ndim == 4 else base_piece(loop)
    J, on = _jacobians(loop, piece, traj.y)  # (N, T, m, p), (N, T) on the base piece or None
    JC, JD = J @ C, J @ D_w  # (N, T, m, n), (N, T, m, q)
    varying = F_x.ndim == 4
    rows = np.arange(N)
    grad = np.zeros_like(w)
    # Seeds lambda_{t*} = d z / d x[t*], and the direct term of z[t*] on w[t*].
    if signal == "z":  # row . x[t*] (+ u_row . u[t*], u = pi(C x + D_w w))
        seed = np.broadcast_to(np.asarray(probe.row, dtype=np.float64), (N, n))
        if probe.u_row is not None:
            u_row = np.asarray(probe.u_row, dtype=np.float64)
            seed = seed + u_row @ JC[rows, t_star]
            grad[rows, t_star] += u_row @ JD[rows, t_star]
    elif signal == "x":
        seed = np.broadcast_to(np.eye(n)[index], (N, n))
    elif signal == "y":
        seed = np.broadcast_to(C[index], (N, n))
        grad[rows, t_star] += D_w[index]
    else:
        seed = JC[rows, t_star, index]
        grad[rows, t_star] += JD[rows, t_star, index]
    t_end = int(t_star.max()) if N else 0
    if on is not None and N:
        fast = _piecewise_adjoint(loop, cast(AffinePiece, piece), on, JC, JD, seed, grad, t_star)
        if fast is not None:
            return LoopGradient(fast[0] * sgn[:, None, None], fast[1] * sgn[:, None])
    starts: dict[int, np.ndarray] = {}
    for t in np.unique(t_star):
        starts[int(t)] = np.nonzero(t_star == t)[0]
    lam = np.zeros((N, n))
    L = np.zeros((N, max(t_end, 1), n))  # lambda_{t+1}, for the w terms after the sweep
    G = np.zeros((N, max(t_end, 1), m))  # lambda_{t+1} F_u
    JC1 = JC[:, :, 0, :] if m == 1 else None
    # x[t+1] = f(x, pi(C x + D_w w), w): one backward sweep over t < t*, every sequence at once
    # (a sequence whose t* lies below t still has lambda = 0 there).
    for t in range(t_end - 1, -1, -1):
        idx = starts.get(t + 1)
        if idx is not None:
            lam[idx] += seed[idx]
        L[:, t] = lam
        if varying:
            g = np.matmul(lam[:, None, :], F_u[:, t])[:, 0]
            lam_x = np.matmul(lam[:, None, :], F_x[:, t])[:, 0]
        else:
            g = lam @ F_u
            lam_x = lam @ F_x
        G[:, t] = g
        lam = lam_x + (g * JC1[:, t] if JC1 is not None else np.matmul(g[:, None, :], JC[:, t])[:, 0])
    zero = starts.get(0)  # a target at the start itself: lambda_0 is its seed
    if zero is not None:
        lam[zero] += seed[zero]
    if t_end > 0:
        direct = np.matmul(G[:, :t_end, None, :], JD[:, :t_end])[:, :, 0, :]
        if varying:
            direct += np.matmul(L[:, :t_end, None, :], F_w[:, :t_end])[:, :, 0, :]
        else:
            direct += L[:, :t_end] @ F_w
        grad[:, :t_end] += direct
    return LoopGradient(grad * sgn[:, None, None], lam * sgn[:, None])


def _jacobians(loop: ClosedLoop, piece, y: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """(policy_jacobians along y (N, T, p), the flags of the points on the base piece or None).
    Points on the piece get its Jacobian K_b directly: the derivative rule depends on the
    activation pattern only, and it is the piece's."""
    if piece is None:
        return policy_jacobians(loop.policy, y), None
    on = piece.on_piece(y)
    J = np.empty((*on.shape, *piece.K.shape))
    J[on] = piece.K
    off = ~on
    if np.any(off):
        J[off] = policy_jacobians(loop.policy, y[off])
    return J, on


def _piecewise_adjoint(
    loop: ClosedLoop,
    piece: AffinePiece,
    on: np.ndarray,
    JC: np.ndarray,
    JD: np.ndarray,
    seed: np.ndarray,
    grad: np.ndarray,
    t_star: np.ndarray,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The backward sweep of one sequence at a time, crossing each run of steps on the base
    piece (where lambda_t = lambda_{t+1} A_cl) with one product by the powers of A_cl:
    lambda_t = lambda_b A_cl^(b - t). Steps off the piece are stepped as in the batched sweep.
    None where that would take more numpy calls than the batched sweep (most steps off the
    piece) or the powers overflow."""
    N = on.shape[0]
    t_end = int(t_star.max())
    runs, off = [], 0
    for i in range(N):
        f = on[i, : t_star[i]].astype(np.int8)
        cuts = np.flatnonzero(np.diff(f)) + 1
        bounds = np.concatenate([[0], cuts, [f.size]]) if f.size else np.zeros(1, dtype=np.int64)
        runs.append(bounds)
        off += int(f.size - f.sum())
    calls = sum(3 * (b.size - 1) for b in runs) + 4 * off
    if calls >= 6 * t_end:
        return None
    P = piece.powers(t_end)
    if P is None:
        return None
    M = loop._np
    A, B, B_w = M["A"].T, M["B"].T, M["B_w"].T
    n = A.shape[0]
    L = np.zeros((N, max(t_end, 1), n))  # lambda_{t+1}
    lam0 = np.empty((N, n))
    for i in range(N):
        lam = np.array(seed[i], dtype=np.float64)
        bounds = runs[i]
        for k in range(bounds.size - 2, -1, -1):  # segments [a, b), the last first
            a, b = int(bounds[k]), int(bounds[k + 1])
            if b <= a:
                continue
            if on[i, a]:  # lambda_{t+1} = lambda_b A_cl^(b - 1 - t) for t in [a, b)
                L[i, a:b] = (lam @ P[: b - a])[::-1]
                lam = lam @ P[b - a]
            else:
                for t in range(b - 1, a - 1, -1):
                    L[i, t] = lam
                    lam = lam @ A + (lam @ B) @ JC[i, t]
        lam0[i] = lam
    if t_end > 0:
        G = L[:, :t_end] @ B  # lambda_{t+1} F_u
        grad[:, :t_end] += np.matmul(G[:, :, None, :], JD[:, :t_end])[:, :, 0, :] + L[:, :t_end] @ B_w
    return grad, lam0


def _torch_gradient(
    loop: ClosedLoop, w: np.ndarray, x0: np.ndarray, target: Target | Probe, t_star: np.ndarray, sgn: np.ndarray
) -> LoopGradient:
    import torch

    probe = as_probe(target)
    wt = torch.tensor(w, requires_grad=True)
    xt = torch.tensor(np.ascontiguousarray(x0), requires_grad=True)
    x, y, u = simulate_torch(loop, wt, x0=xt)
    if probe.signal == "z":
        z = x @ torch.from_numpy(np.asarray(probe.row, dtype=np.float64))
        if probe.u_row is not None:
            z = z[:, : u.shape[1]] + u @ torch.from_numpy(np.asarray(probe.u_row, dtype=np.float64))
    else:
        z = {"x": x, "y": y, "u": u}[probe.signal][:, :, probe.index]
    rows = torch.arange(z.shape[0])
    (torch.from_numpy(sgn) * z[rows, torch.from_numpy(t_star)]).sum().backward()
    return LoopGradient(cast(torch.Tensor, wt.grad).numpy().copy(), cast(torch.Tensor, xt.grad).numpy().copy())
