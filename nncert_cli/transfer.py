"""Closed-loop transfer matrices around a linear part K (Section 3.3) and their sound abs-sums.

Around u = K y + u0 the loop is driven by four inputs, stacked in this order:
    w  (attack, q),  u0 (residual policy, m),  d (uncertainty output, nd),  r (constant residual, n)
and watched through three outputs, stacked in this order:
    x  (state, n),   y (measurement, p),       a (uncertainty input, na)
Each Phi_{out,in} has Phi[0] = feedthrough and Phi[t] = C_out A_cl^(t-1) B_in for t >= 1.

abs(Phi) = sum_t |Phi[t]| is an infinite sum. A truncated sum is a LOWER bound, which would make a
certificate unsound, so we add the elementwise tail bound of docs/method.md: with P = |A_cl^T|,
    sum_{s >= T} |C A^s B| <= |C| P (I - P)^-1 sum_{s < T} |A^s B|     when rho(P) < 1,
doubling T until rho(P) < 1 and the tail is small against the sum.

The sums are streamed: A^t B_all is advanced a block of BLOCK steps at a time (one matrix product
per block with the stored powers A^0..A^(BLOCK-1)), and only the running sums |A^t B_all| and
|C_all A^t B_all| are kept, never the (T, n, n) powers: memory O(BLOCK n (n + n_in)) whatever T,
and doubling T continues the sums instead of recomputing them. The checks happen at the same
T = 64, 128, ... with the same tail bound. Responses are cached per (plant, K) (a few entries):
the iterations and a bisection ask for the same K again and again.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from nncert_cli.plant import Plant
from nncert_cli.types import Matrix

INPUTS = ("w", "u0", "d", "r")
OUTPUTS = ("x", "y", "a")
TAIL_RTOL = 1e-7  # stop doubling T once the tail is this small against the sum
T_MIN, T_MAX = 64, 1 << 17
# Relative outward rounding of every bound nncert reports or compares:
# float64 error in sums of up to T_MAX terms stays orders of magnitude below it.
ROUND_REL = 1e-9


def outward(v: np.ndarray) -> np.ndarray:
    """Round nonnegative bounds up, so floating-point error cannot pass a violated check."""
    return v + np.abs(v) * ROUND_REL


def spectral_radius(M: Matrix) -> float:
    """max |eigenvalue|; inf for a matrix that overflowed float64 (no stability can be shown)."""
    if not M.size:
        return 0.0
    if not np.all(np.isfinite(M)):
        return float("inf")
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def closed_loop_matrix(plant: Plant, K: Matrix) -> Matrix:
    return plant.A + plant.B @ K @ plant.C


@dataclass(frozen=True)
class LoopResponse:
    """Impulse responses of the closed loop around K, summed, with the tail bound.

    Phi[0] = D (the feedthrough), Phi[t+1] = C_all A_cl^t B_all; T the number of terms summed
    before the tail bound; tail_factor (n, n_in) = P (I - P)^-1 sum_{s<T} |A^s B_all|, so that for
    any row vector L over the outputs, sum_{s>=T} |L C_all A^s B_all| <= |L C_all| tail_factor.
    """

    K: Matrix
    A_cl: Matrix
    B_all: Matrix
    C_all: Matrix
    D: Matrix
    T: int
    tail_factor: Matrix
    abs_sum: Matrix  # |D| + sum_t |C_all A^t B_all| + |C_all| tail_factor, rounded outward
    out_slices: dict[str, slice]
    in_slices: dict[str, slice]

    def block(self, out: str, inp: str) -> Matrix:
        """abs(Phi_{out,inp}): the sound elementwise bound of sum_t |Phi[t]|."""
        return self.abs_sum[self.out_slices[out], self.in_slices[inp]]

    def l1_norm(self, out: str, inp: str) -> float:
        """The L1 system norm: max row sum of abs(Phi) (0 for an empty block)."""
        blk = self.block(out, inp)
        return float(blk.sum(axis=1).max()) if blk.size else 0.0

    def impulse(self, out: str | None = None, steps: int | None = None) -> np.ndarray:
        """H[t] = C_out A_cl^t B_all for t < steps (default: the T terms summed) -> (steps, n_out, n_in):
        Phi[t+1] of the outputs `out` (default all), computed on demand (memory steps n_out n_in)."""
        C = self.C_all if out is None else self.C_all[self.out_slices[out]]
        steps = self.T if steps is None else int(steps)
        H = np.empty((steps, C.shape[0], self.B_all.shape[1]))
        X = self.B_all.copy()
        for t in range(steps):
            H[t] = C @ X
            X = self.A_cl @ X
        return H

    @cached_property
    def H(self) -> np.ndarray:
        """impulse(): all T terms (T, n_out, n_in), computed on first use and kept (the memory the
        summed certificate avoids: only methods that need every term ask for it)."""
        return self.impulse()

    @cached_property
    def measurement_impulse(self) -> np.ndarray:
        """impulse('y'): (T, p, n_in), computed once (the support certificate's h_Y needs it)."""
        return self.impulse("y")


def closed_loop_ss(plant: Plant, K: Matrix, dt: float | bool = True):
    """The closed loop around K as a python-control discrete StateSpace, inputs [w; u0; d; r] and
    outputs [x; y; a] in the order of this module: for analysis with python-control's tools
    (poles, frequency response, simulation) beside nncert's certificate."""
    import control

    resp = loop_response(plant, K)
    names_in = [f"{name}[{i}]" for name in INPUTS for i in range(_width(resp.in_slices[name]))]
    names_out = [f"{name}[{i}]" for name in OUTPUTS for i in range(_width(resp.out_slices[name]))]
    B_all = np.hstack([plant.B @ K @ plant.D_w + plant.B_w, plant.B, plant.B_d, np.eye(plant.n)])
    return control.ss(resp.A_cl, B_all, resp.C_all, resp.D, dt, inputs=names_in, outputs=names_out)


def _width(s: slice) -> int:
    return s.stop - s.start


class TailBoundError(Exception):
    """The tail of the infinite sum could not be bounded (rho(|A^T|) >= 1 up to T_MAX)."""


BLOCK = 64  # steps per block of the streamed sums; divides T_MIN, so the checks fall on block ends
_CACHE_SIZE = 8
_cache: dict[bytes, LoopResponse] = {}


def loop_response(plant: Plant, K: Matrix) -> LoopResponse:
    """Closed-loop impulse responses around u = K y + u0 (Section 3.3, eqs. LLTI1-3), summed with
    the sound tail bound. Cached per (plant, K): the result is a pure function of both."""
    K = np.asarray(K, dtype=np.float64)
    key = _key(plant, K)
    hit = _cache.get(key)
    if hit is not None:
        return hit
    resp = _loop_response(plant, K)
    if len(_cache) >= _CACHE_SIZE:
        _cache.pop(next(iter(_cache)))
    _cache[key] = resp
    return resp


def _key(plant: Plant, K: Matrix) -> bytes:
    parts = [K, plant.A, plant.B, plant.C, plant.B_w, plant.D_w, plant.B_d, plant.C_a, plant.D_au, plant.D_aw]
    # The module's constants are part of the result (a caller may change them, as tests do).
    settings = repr((ROUND_REL, TAIL_RTOL, T_MIN, T_MAX, BLOCK)).encode()
    return settings + b"".join(
        np.ascontiguousarray(a, dtype=np.float64).tobytes() + repr(np.shape(a)).encode() for a in parts
    )


@np.errstate(over="ignore", invalid="ignore")  # overflow is detected below and named
def _loop_response(plant: Plant, K: Matrix) -> LoopResponse:
    """Raises TailBoundError when no sound tail bound can be had, including when the powers of
    A_cl overflow float64 (a stable loop with huge entries): then no sum can be bounded."""
    n, m = plant.n, plant.m
    A_cl = closed_loop_matrix(plant, K)
    B_all = np.hstack([plant.B @ K @ plant.D_w + plant.B_w, plant.B, plant.B_d, np.eye(n)])
    C_a_cl = plant.C_a + plant.D_au @ K @ plant.C
    C_all = np.vstack([np.eye(n), plant.C, C_a_cl])
    sizes_in = [plant.q, m, plant.nd, n]
    sizes_out = [n, plant.p, plant.na]
    in_slices = _slices(INPUTS, sizes_in)
    out_slices = _slices(OUTPUTS, sizes_out)
    D = np.zeros((C_all.shape[0], B_all.shape[1]))
    D[out_slices["y"], in_slices["w"]] = plant.D_w
    D[out_slices["a"], in_slices["w"]] = plant.D_au @ K @ plant.D_w + plant.D_aw
    D[out_slices["a"], in_slices["u0"]] = plant.D_au

    # The x rows of C_all are the identity: their sums are S_A itself; only [C; C_a_cl] is applied.
    C_rest = C_all[n:]
    n_in, n_rest = B_all.shape[1], C_rest.shape[0]
    powers = np.empty((BLOCK, n, n))  # A^j, j < BLOCK
    powers[0] = np.eye(n)
    for j in range(1, BLOCK):
        powers[j] = powers[j - 1] @ A_cl
    # Rows of C_rest that pick one state (y = x for full-state measurement: 1.0 once, zeros
    # elsewhere) have the sums of that state's row of S_A: only the other rows are multiplied.
    picks = [
        (r, int(np.flatnonzero(row)[0]))
        for r, row in enumerate(C_rest)
        if np.count_nonzero(row) == 1 and row.max() == 1.0
    ]
    picked = {r for r, _ in picks}
    general = np.array([r for r in range(n_rest) if r not in picked], dtype=np.int64)
    n_gen = general.size
    C_powers = (C_rest[general] @ powers).reshape(BLOCK * n_gen, n)  # C_rest A^j, stacked
    powers_flat = powers.reshape(BLOCK * n, n)
    A_block = powers[-1] @ A_cl  # A^BLOCK
    X = B_all.copy()  # A^T B_all
    A_T = np.eye(n)  # A^T
    S_A = np.zeros((n, n_in))  # sum_{s<T} |A^s B_all|
    S_gen = np.zeros((n_gen, n_in))  # sum_{s<T} |C_rest A^s B_all|, the multiplied rows
    T = 0
    while True:
        if not (np.all(np.isfinite(A_T)) and np.all(np.isfinite(S_A)) and np.all(np.isfinite(S_gen))):
            raise TailBoundError(f"the powers of A_cl overflow float64 before T = {max(T, 1)}")
        if T >= T_MIN:
            P = np.abs(A_T)
            if spectral_radius(P) < 1.0:
                tail_factor = P @ np.linalg.solve(np.eye(n) - P, S_A)
                if np.all(tail_factor >= 0) and np.all(np.isfinite(tail_factor)):
                    S_rest = np.empty((n_rest, n_in))
                    S_rest[general] = S_gen
                    for r, i in picks:
                        S_rest[r] = S_A[i]
                    head = np.abs(D) + np.vstack([S_A, S_rest])
                    tail = np.abs(C_all) @ tail_factor
                    if tail.sum() <= TAIL_RTOL * max(head.sum(), np.finfo(float).tiny) or 2 * T > T_MAX:
                        return LoopResponse(
                            K=K,
                            A_cl=A_cl,
                            B_all=B_all,
                            C_all=C_all,
                            D=D,
                            T=T,
                            tail_factor=tail_factor,
                            abs_sum=outward(head + tail),
                            out_slices=out_slices,
                            in_slices=in_slices,
                        )
            if 2 * T > T_MAX:
                raise TailBoundError(f"rho(|A_cl^T|) >= 1 up to T = {T}")
        target = max(2 * T, T_MIN)
        while T < target:  # one block: A^(T+j) B_all for j < BLOCK, two matrix products
            S_A += np.abs(powers_flat @ X).reshape(BLOCK, n, n_in).sum(axis=0)
            if n_gen:
                S_gen += np.abs(C_powers @ X).reshape(BLOCK, n_gen, n_in).sum(axis=0)
            X = A_block @ X
            A_T = A_block @ A_T
            T += BLOCK


def _slices(names, sizes) -> dict[str, slice]:
    out, start = {}, 0
    for name, size in zip(names, sizes):
        out[name] = slice(start, start + size)
        start += size
    return out
