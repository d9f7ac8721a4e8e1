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
"""

from __future__ import annotations

from dataclasses import dataclass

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
    """Impulse responses of the closed loop around K, with the tail bound.

    H[t] (T, n_out, n_in) = C_all A_cl^t B_all for t < T (so Phi[t+1] = H[t]); D the feedthrough;
    tail_factor (n, n_in) = P (I - P)^-1 sum_{s<T} |A^s B_all|, so that for any row vector L over
    the outputs, sum_{s>=T} |L C_all A^s B_all| <= |L C_all| tail_factor.
    """

    K: Matrix
    A_cl: Matrix
    C_all: Matrix
    D: Matrix
    H: np.ndarray
    tail_factor: Matrix
    abs_sum: Matrix  # |D| + sum_t |H[t]| + |C_all| tail_factor, rounded outward
    out_slices: dict[str, slice]
    in_slices: dict[str, slice]

    @property
    def T(self) -> int:
        return self.H.shape[0]

    @property
    def tail(self) -> Matrix:
        return np.abs(self.C_all) @ self.tail_factor

    def block(self, out: str, inp: str) -> Matrix:
        """abs(Phi_{out,inp}): the sound elementwise bound of sum_t |Phi[t]|."""
        return self.abs_sum[self.out_slices[out], self.in_slices[inp]]

    def l1_norm(self, out: str, inp: str) -> float:
        """The L1 system norm: max row sum of abs(Phi) (0 for an empty block)."""
        blk = self.block(out, inp)
        return float(blk.sum(axis=1).max()) if blk.size else 0.0

    def support(self, L: np.ndarray, out: str, inp: str) -> np.ndarray:
        """sum_t |L Phi_{out,inp}[t]| for rows L (k, n_out_block) -> (k, n_in_block), with tail."""
        o, i = self.out_slices[out], self.in_slices[inp]
        LC = L @ self.C_all[o]
        head = np.abs(L @ self.D[o, i]) + np.abs(np.matmul(L, self.H[:, o, i])).sum(axis=0)
        return outward(head + np.abs(LC) @ self.tail_factor[:, i])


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


@np.errstate(over="ignore", invalid="ignore")  # overflow is detected below and named
def loop_response(plant: Plant, K: Matrix) -> LoopResponse:
    """Closed-loop impulse responses around u = K y + u0 (Section 3.3, eqs. LLTI1-3).

    Raises TailBoundError when no sound tail bound can be had, including when the powers of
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

    powers = np.eye(n)[None]  # A^s for s < T
    A_T = A_cl.copy()  # A^T
    while True:
        T = powers.shape[0]
        if not (np.all(np.isfinite(A_T)) and np.all(np.isfinite(powers[-1])) and np.all(np.isfinite(B_all))):
            raise TailBoundError(f"the powers of A_cl overflow float64 before T = {2 * T}")
        if T >= T_MIN:
            P = np.abs(A_T)
            if spectral_radius(P) < 1.0:
                AsB = powers @ B_all
                S_A = np.abs(AsB).sum(axis=0)
                tail_factor = P @ np.linalg.solve(np.eye(n) - P, S_A)
                if np.all(tail_factor >= 0) and np.all(np.isfinite(tail_factor)):
                    H = C_all @ AsB
                    head = np.abs(D) + np.abs(H).sum(axis=0)
                    tail = np.abs(C_all) @ tail_factor
                    if tail.sum() <= TAIL_RTOL * max(head.sum(), np.finfo(float).tiny) or 2 * T > T_MAX:
                        return LoopResponse(
                            K=K,
                            A_cl=A_cl,
                            C_all=C_all,
                            D=D,
                            H=H,
                            tail_factor=tail_factor,
                            abs_sum=outward(head + tail),
                            out_slices=out_slices,
                            in_slices=in_slices,
                        )
        if 2 * T > T_MAX:
            raise TailBoundError(f"rho(|A_cl^T|) >= 1 up to T = {T}")
        powers = np.concatenate([powers, powers @ A_T])
        A_T = A_T @ A_T


def _slices(names, sizes) -> dict[str, slice]:
    out, start = {}, 0
    for name, size in zip(names, sizes):
        out[name] = slice(start, start + size)
        start += size
    return out
