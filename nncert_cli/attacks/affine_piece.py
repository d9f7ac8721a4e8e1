"""The closed loop on the affine piece of its policy around the start: a fast search engine.

A ReLU network (leaky ReLU, identity layers and a saturation included) is affine on each region
where its activation pattern is fixed: pi(y) = K_b y + k_b there, K_b the Jacobian at any point of
the region. While a trajectory of the loop on a linear plant stays in the region of its start
x_ref (w = 0), the loop is the LTI system

    e[t+1] = A_cl e[t] + B_cl w[t] + r,   e = x - x_ref,  A_cl = A + B K_b C,  B_cl = B K_b D_w + B_w,

with r = f(x_ref) - x_ref (zero at an equilibrium, up to rounding), so its whole trajectory is a
convolution with the powers of A_cl: a few FFTs instead of T steps of Python. The region is a
polyhedron in y (every pre-activation is affine in y on it), so one product over every point
finds the first step where a trajectory leaves it; from there on that trajectory is stepped
through the real loop (`simulate._run`).

This is a SEARCH engine: it agrees with `simulate` up to rounding (FFT sums, powers of A_cl), not
bit for bit, so the attacks use it only to rank and move candidates and replay whatever they
report through `simulate` (attack.py). The same region flags let the adjoint sweep
(loop_gradient.py) cross a run of steps on the base piece with one product by a power of A_cl.

It applies to a linear update (no step function), a plain `Policy` whose activations are
piecewise linear, without a quantiser, and a state size up to MAX_STATES (the powers are stored:
(T+1) n^2 floats); elsewhere `simulate_search` is `simulate`. A quantised loop runs open between
level changes, so a difference of rounding grows at the open-loop rate until it moves a level
change: on the quantised cart-pole a different summation order gives a trajectory 3% away
after 400 steps (measured), no longer a search model of the real one. Its piece still serves
the gradient, which passes the quantiser straight through.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import cast

import numpy as np

from nncert_cli.loop.simulate import ClosedLoop, Trajectory, _run
from nncert_cli.policy.jacobians import policy_jacobians
from nncert_cli.policy.network import Policy

MAX_STATES = 32  # the powers of A_cl take (T+1) n^2 floats: 20 MB at n = 32, T = 2500
MAX_POWER_FLOATS = 8_000_000  # 64 MB of powers at most (a longer horizon keeps the real loop)
_PWL = ("relu", "leaky_relu", "identity")
_CHUNK = 16  # sequences per FFT batch: bounds the (chunk, nfft, n) work arrays


@dataclass
class AffinePiece:
    """The base piece of a loop: the region of the activation pattern at y_ref = C x_ref (w = 0)
    and the loop on it. Matrices in the math convention (x[t+1] = A_cl x[t] + ...)."""

    x_ref: np.ndarray
    r: np.ndarray  # f(x_ref) - x_ref
    K: np.ndarray  # (m, p) the network's Jacobian on the piece
    A_cl: np.ndarray
    B_cl: np.ndarray
    region: tuple[np.ndarray, np.ndarray]  # (G (p, c), g (c,)): the region is y G + g >= 0
    affine: tuple[np.ndarray, np.ndarray]  # (K^T, k): clip(v(y)) = y K^T + k on the region
    offset: np.ndarray  # (m,) pi = quantise(clip(v)) + offset
    quantiser: object  # Quantiser or None
    _powers: np.ndarray | None = None
    _cache: dict = field(default_factory=dict)  # T -> the convolution's spectra

    def powers(self, T: int) -> np.ndarray | None:
        """A_cl^k for k = 0..T (T+1, n, n), by doubling; None if they overflow or would take more
        than MAX_POWER_FLOATS."""
        if (T + 1) * self.A_cl.size > MAX_POWER_FLOATS:
            return None
        P = self._powers
        if P is None or P.shape[0] < T + 1:
            n = self.A_cl.shape[0]
            size = 1
            P = np.empty((T + 1, n, n))
            P[0] = np.eye(n)
            with np.errstate(over="ignore", invalid="ignore"):
                while size < T + 1:
                    step = P[size - 1] @ self.A_cl  # A_cl^size
                    take = min(size, T + 1 - size)
                    P[size : size + take] = P[:take] @ step
                    size += take
            self._powers = P
        if not np.all(np.isfinite(P[-1])):
            return None
        return P[: T + 1]

    def on_piece(self, y: np.ndarray) -> np.ndarray:
        """Whether each point y (N, T, p) lies in the base region (the activation pattern and the
        saturation's side at y_ref; a quantiser plays no part) -> (N, T).

        On the region every pre-activation is affine in y, so the region is the polyhedron
        y G + g >= 0 (one column per kink: s z >= 0 with s = +1 for an active neuron, -1 for an
        inactive one, and the saturation's sides). Columns that cannot reach 0 over a sequence's
        bounding box are dropped for it, so the test is usually a product with a few columns, on
        a few of the sequences."""
        N, T, p = y.shape
        G, g = self.region
        lo, hi = y.min(axis=1), y.max(axis=1)  # (N, p); nan where a point is nan
        finite = np.isfinite(lo).all(axis=1) & np.isfinite(hi).all(axis=1)
        on = np.ones((N, T), dtype=bool)
        if not finite.all():  # a diverged trajectory: its non-finite points are off the piece
            bad = np.nonzero(~finite)[0]
            on[bad] = np.isfinite(y[bad]).all(axis=-1)
        if not G.shape[1]:
            return on
        with np.errstate(invalid="ignore"):
            reach = g + np.minimum(lo[:, :, None] * G, hi[:, :, None] * G).sum(axis=1)  # (N, c) box minima
        near = ~(reach > 0.0)  # nan (a diverged trajectory) counts as near
        rows = np.nonzero(near.any(axis=1))[0]
        if rows.size:
            cols = np.nonzero(near[rows].any(axis=0))[0]
            with np.errstate(invalid="ignore"):
                on[rows] &= ((y[rows] @ G[:, cols] + g[cols]) >= 0.0).all(axis=-1)
        return on

    def _spectra(self, T: int, P: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
        """(nfft, rfft of G_k = (A_cl^k B_cl)^T for k < T, x_ref + sum_{k<t} A_cl^k r (T+1, n))."""
        hit = self._cache.get(T)
        if hit is None:
            nfft = _fast_length(2 * T - 1)
            G = np.einsum("kij,jq->kqi", P[:T], self.B_cl)  # (T, q, n)
            S = np.zeros((T + 1, self.A_cl.shape[0]))
            np.cumsum(P[:T] @ self.r, axis=0, out=S[1:])
            hit = self._cache[T] = (nfft, np.fft.rfft(G, n=nfft, axis=0), S + self.x_ref)
        return hit


def base_piece(loop: ClosedLoop) -> AffinePiece | None:
    """The loop's base piece (cached on the loop), or None where the engine does not apply."""
    cache = loop.__dict__
    if "_affine_piece" not in cache:
        cache["_affine_piece"] = _build(loop)
    return cache["_affine_piece"]


def _build(loop: ClosedLoop) -> AffinePiece | None:
    policy = loop.policy
    if loop.step is not None or type(policy) is not Policy or loop.plant.n > MAX_STATES:
        return None
    activations = list(getattr(policy, "activations", None) or ())
    *hidden, (W, b) = policy.layers
    if not activations:
        from nncert_cli.policy.activations import Activation

        activations = [Activation("relu")] * len(hidden)
    if any(a.name not in _PWL for a in activations):
        return None

    M = loop._np
    C, D_w, A, B, B_w = (M[k].T for k in ("C", "D_w", "A", "B", "B_w"))
    x_ref = np.asarray(loop.x0, dtype=np.float64)
    y_ref = x_ref @ M["C"]
    # On the piece every pre-activation is an affine map of y, z = y Lz + lz; each kink gives a
    # column s z >= 0 of the region (s = +1 on an active neuron, -1 on an inactive one).
    h = y_ref
    Lz, lz = np.eye(y_ref.size), np.zeros(y_ref.size)
    cols, offs = [], []
    for (Wk, bk), act in zip(hidden, activations):
        z = h @ Wk.T + bk
        Lz, lz = Lz @ Wk.T, lz @ Wk.T + bk
        if act.name != "identity":
            active = z > 0.0
            s = np.where(active, 1.0, -1.0)
            cols.append(Lz * s)
            offs.append(lz * s)
            slope = np.where(active, 1.0, act.slope)
            Lz, lz = Lz * slope, lz * slope
        h = act(z)
    v = h @ W.T + b
    Lz, lz = Lz @ W.T, lz @ W.T + b
    rng = policy.clip_range
    if rng is not None:  # inside: v - lo >= 0 and hi - v >= 0; at lo: lo - v >= 0; at hi: v - hi >= 0
        lo, hi = rng
        state = (v > hi).astype(np.int8) - (v <= lo).astype(np.int8)
        inside, low, high = state == 0, state < 0, state > 0
        cols += [Lz[:, inside], -Lz[:, inside], -Lz[:, low], Lz[:, high]]
        offs += [(lz - lo)[inside], (hi - lz)[inside], (lo - lz)[low], (lz - hi)[high]]
    p = y_ref.size
    G = np.ascontiguousarray(np.hstack(cols)) if cols else np.zeros((p, 0))
    g = np.concatenate(offs) if offs else np.zeros(0)
    c_ref = v if rng is None else np.minimum(np.maximum(v, rng[0]), rng[1])
    offset = np.zeros(v.size) if policy.offset is None else np.asarray(policy.offset, dtype=np.float64)
    K = policy_jacobians(policy, y_ref[None])[0]
    with np.errstate(over="ignore", invalid="ignore"):
        # r: the step from x_ref on the piece's affine map (the quantiser, if any, left out: the
        # piece then serves the gradient only, which passes it straight through)
        f_ref = loop.advance(x_ref[None], (c_ref + offset)[None], np.zeros((1, loop.plant.q)))[0]
        A_cl = A + B @ K @ C
        B_cl = B @ K @ D_w + B_w
    if not (np.all(np.isfinite(f_ref)) and np.all(np.isfinite(A_cl)) and np.all(np.isfinite(B_cl))):
        return None
    return AffinePiece(
        x_ref=x_ref,
        r=f_ref - x_ref,
        K=K,
        A_cl=A_cl,
        B_cl=B_cl,
        region=(G, g),
        affine=(np.ascontiguousarray(K.T), c_ref - y_ref @ K.T),
        offset=offset,
        quantiser=policy.quantiser,
    )


def simulate_search(loop: ClosedLoop, w: np.ndarray, x0: np.ndarray | None = None) -> Trajectory:
    """The loop under w (N, T, q) from x0 (N, n) (default loop.x0): on the base piece by
    convolution, through the real loop from each trajectory's first step off it. Equal to
    `simulate` up to rounding; `simulate` itself wherever the piece does not apply."""
    from nncert_cli.loop.simulate import simulate

    piece = base_piece(loop)
    N, T, q = w.shape
    P = None if piece is None or piece.quantiser is not None else piece.powers(T)
    if P is None:
        return simulate(loop, w) if x0 is None else simulate(loop, w, x0=x0)
    piece = cast(AffinePiece, piece)  # (P is None without a piece)
    n = loop.plant.n
    M = loop._np
    nfft, G_hat, S = piece._spectra(T, P)
    KT, k = piece.affine
    x = np.empty((N, T + 1, n))
    with np.errstate(over="ignore", invalid="ignore"):
        for a in range(0, N, _CHUNK):  # the spectra of a chunk of sequences at a time
            W_hat = np.fft.rfft(w[a : a + _CHUNK], n=nfft, axis=1)  # (chunk, F, q)
            conv = np.fft.irfft(np.einsum("nfq,fqi->nfi", W_hat, G_hat), n=nfft, axis=1)
            x[a : a + _CHUNK, 1:] = conv[:, :T]
        x[:, 0] = 0.0
        x += S
        if x0 is not None:
            x0 = np.asarray(x0, dtype=np.float64)
            e0 = x0 - piece.x_ref
            if np.any(e0 != 0):
                x += np.einsum("tij,nj->nti", P, e0)
            x[:, 0] = x0  # the start itself, not x_ref + (x0 - x_ref): it may be a vertex of the initial set
        y = x[:, :T] @ M["C"] + w @ M["D_w"]
        u = y @ KT + k + piece.offset
        on = piece.on_piece(y)
        left = np.nonzero(~on.all(axis=1))[0]
        if left.size:  # the real loop from the first step off the piece (x there is right)
            t0 = int(np.argmin(on[left], axis=1).min())
            xs, ys, us = x[left], y[left], u[left]
            _run(loop, loop.policy, w[left], xs, ys, us, t0)
            x[left], y[left], u[left] = xs, ys, us
    return Trajectory(x=x, y=y, u=u)


def _fast_length(size: int) -> int:
    """The smallest 2^a 3^b 5^c >= size (a fast FFT length)."""
    best = 1 << (size - 1).bit_length()
    p5 = 1
    while p5 < best:
        p35 = p5
        while p35 < best:
            v = p35
            while v < size:
                v *= 2
            best = min(best, v)
            p35 *= 3
        p5 *= 5
    return best
