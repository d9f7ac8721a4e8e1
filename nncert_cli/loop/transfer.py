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

Float error is bounded, not hoped small. For a non-normal A_cl the rounding errors of the
powers grow far beyond any fixed relative margin, so a rigorous elementwise forward-error bound
is carried beside the streamed sums (standard analysis, u = 2^-53, gamma_k = k u / (1 - k u),
|fl(M N) - M N| <= gamma_k |M| |N| for inner dimension k):
  * the inputs A_cl = fl(A + B K C), B_all, C_all, D are rounded: dA, dB, dC, dD bound that
    error elementwise, so the certificate speaks of the exact real matrices of the loop;
  * the stored powers P^_j ~ A^j carry F_j >= |P^_j - A^j|. The recursion
    F_j = F_(j-1) |A^| + ... would grow like rho(|A^|)^j (hopeless for a non-normal A_cl), so it is
    unrolled: P^_j - A^j = sum_(i<=j) L_i A^(j-i), |L_i| <= gamma_n |P^_(i-1)||A^| + |P^_(i-1)| dA,
    and each entry is <= f_j = sum_i ||L_i||_inf max|A^(j-i)| (max|A^k| <= max|P^_k| + f_k), so
    F_j = f_j R with R the pattern where any power of A_cl can be nonzero; likewise A_block;
  * the block level is unrolled the same way with aT[q] >= ||A^(q BLOCK)||_inf: the running A^T
    errs by at most e_T = sum_(i<k) aT[k-1-i] max|lT_i| (lT_i the error made by block i's product,
    gamma_n |A_block||A^T| + F_block |A^T|), and X^ ~ A^T B_all, column c, by at most
    e_X[c] = aT[k] max|dB[:, c]| + sum_(i<k) aT[k-1-i] max|lX_i[:, c]|;
  * a block's terms fl(P^_j X^) err in total by at most
    gamma_n Psum |X^| + Fsum |X^| + (Psum + Fsum) E_X (Psum = sum_j |P^_j|, Fsum = sum_j F_j,
    E_X = e_X on X's pattern), the rows of C_all by at most |C| 3 times that (two products), and
    | |a| - |b| | <= |a - b| carries this to the sums of absolute values;
  * adding up N nonnegative terms errs by at most gamma_N of the sum (N = T/BLOCK + BLOCK here);
  * the rows of C_all whose matrix was rounded (C_a + D_au K C) add dC sum_t |A^t B_all|;
  * the tail uses P_up = |A^_T| + e_T R >= |A^T| and S_up >= sum_{s<T} |A^s B_all| exactly; the
    linear solve is not trusted: Z = (I - P_up)^-1 P_up S_up is solved, inflated, and accepted only
    if (I - P_up) Z >= P_up S_up and (I - P_up) z > 0 for a z > 0 are checked with a margin for
    the check's own rounding. z > 0 with P_up z < z proves rho(P_up) < 1 (Collatz-Wielandt), so
    (I - P_up)^-1 = sum_k P_up^k >= 0 and Z >= (I - P_up)^-1 P_up S_up.
The bound arithmetic is itself in float, but every term is nonnegative, so a final factor
(1 + 2^-40) on each error bound (and 2 gamma where a product of bounds is rounded) covers its own
rounding, and (1 + 4u) the few additions of a sum and its error bound. The norm-based steps make
the bound pessimistic: on the shipped cart-pole loop (T = 4096) it adds ~5e-10 relative to x_bar;
on strongly non-normal loops it can exceed the sums (sound, but loose).
`impulse()` carries the same bound for its step-by-step powers (`impulse_error`), so the
methods that sum H[t] themselves (support.py, residual.py) add it too.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from nncert_cli.loop.plant import Plant
from nncert_cli.types import Matrix

__all__ = [
    "ADD_UP",
    "ERR_SELF",
    "LoopResponse",
    "TailBoundError",
    "closed_loop_matrix",
    "gamma",
    "loop_response",
    "outward",
    "spectral_radius",
]

INPUTS = ("w", "u0", "d", "r")
OUTPUTS = ("x", "y", "a")
TAIL_RTOL = 1e-7  # stop doubling T once the tail is this small against the sum
T_MIN, T_MAX = 64, 1 << 17
# Relative outward rounding of every bound nncert reports or compares:
# float64 error in sums of up to T_MAX terms stays orders of magnitude below it.
ROUND_REL = 1e-9


U = 2.0**-53  # unit roundoff of float64
ERR_SELF = 1.0 + 2.0**-40  # covers the rounding of the (nonnegative) error-bound arithmetic
ADD_UP = 1.0 + 4.0 * U  # covers the rounding of adding a few nonnegative terms (a bound + its error)


def gamma(k: int) -> float:
    """gamma_k = k u / (1 - k u): |fl(M N) - M N| <= gamma_k |M| |N| for inner dimension k."""
    ku = k * U
    if ku >= 0.5:
        return float("inf")
    return 2.0 * ku / (1.0 - ku)  # twice gamma_k: covers the rounding of the bound's own product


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
    # Elementwise bounds of the rounding of the inputs (exact loop matrix = computed +- these).
    dA: Matrix | None = None
    dB: Matrix | None = None
    dC: Matrix | None = None
    power_norms: np.ndarray | None = None  # (T,): >= ||A_cl^t||_inf of the exact loop matrix, t < T
    reach: Matrix | None = None  # 1.0 where some power of A_cl can be nonzero (errors live there)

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
        return self._impulse(out, steps, with_error=False)[0]

    def impulse_error(self, out: str | None = None, steps: int | None = None) -> tuple[np.ndarray, Matrix]:
        """(H, err): impulse() and an elementwise bound err >= sum_t |H[t] - H_exact[t]| (H_exact of
        the exact loop matrices, see the module docstring), for methods that sum H themselves."""
        return self._impulse(out, steps, with_error=True)

    @np.errstate(over="ignore", invalid="ignore")
    def _impulse(self, out: str | None, steps: int | None, with_error: bool) -> tuple[np.ndarray, Matrix]:
        sel = slice(None) if out is None else self.out_slices[out]
        C = self.C_all[sel]
        steps = self.T if steps is None else int(steps)
        n, n_in = self.B_all.shape
        H = np.empty((steps, C.shape[0], n_in))
        X = self.B_all.copy()
        if not with_error:
            for t in range(steps):
                H[t] = C @ X
                X = self.A_cl @ X
            return H, np.zeros((C.shape[0], n_in))
        # X^_(t+1) = fl(A^ X^_t) errs locally by l_t <= gamma_n |A^||X^_t| + dA |X^_t|; unrolled,
        # max|X^_t - A^t B_all|[:, c] <= b(t) max|dB[:, c]| + sum_{i<t} b(t-1-i) max|l_i[:, c]|,
        # b(t) >= ||A^t||_inf (power_norms), so the sum over t < steps has the closed form below.
        dA = np.zeros((n, n)) if self.dA is None else self.dA
        dB = np.zeros((n, n_in)) if self.dB is None else self.dB
        R = np.ones((n, n)) if self.reach is None else self.reach
        b = _power_norms(self, steps)
        absA, absC, g = np.abs(self.A_cl), np.abs(C), gamma(max(n, 1))
        sum_absX = np.zeros((n, n_in))
        l_max = np.empty((steps, n_in))
        for t in range(steps):
            H[t] = C @ X
            absX = np.abs(X)
            sum_absX += absX
            l_max[t] = (g * (absA @ absX) + dA @ absX).max(axis=0, initial=0.0)
            X = self.A_cl @ X
        B_cum = np.concatenate([[0.0], np.cumsum(b)])  # B_cum[m] = sum_{s<m} b(s)
        weights = B_cum[np.maximum(steps - 1 - np.arange(steps), 0)]  # l_i counts in t = i+1..steps-1
        sum_E = dB.max(axis=0, initial=0.0) * B_cum[steps] + weights @ l_max
        MX = ((R @ ((np.abs(self.B_all) + dB) > 0)) > 0).astype(np.float64)
        err = absC @ (g * sum_absX + MX * sum_E)
        if self.dC is not None:  # the rounded rows of C_all: dC sum_t |A^t B_all|
            err = err + self.dC[sel] @ (np.abs(self.abs_sum[:n]))
        return H, err * ERR_SELF

    @cached_property
    def H(self) -> np.ndarray:
        """impulse(): all T terms (T, n_out, n_in), computed on first use and kept (the memory the
        summed certificate avoids: only methods that need every term ask for it)."""
        return self.impulse()

    @cached_property
    def _measurement(self) -> tuple[np.ndarray, Matrix]:
        return self.impulse_error("y")

    @cached_property
    def measurement_impulse(self) -> np.ndarray:
        """impulse('y'): (T, p, n_in), computed once (the support certificate's h_Y needs it)."""
        return self._measurement[0]

    @cached_property
    def measurement_impulse_err(self) -> Matrix:
        """Bound of sum_t |H_y[t] - exact| for measurement_impulse (see impulse_error)."""
        return self._measurement[1]

    @cached_property
    def state_impulse(self) -> tuple[np.ndarray, Matrix]:
        """impulse_error('x'): (T, n, n_in) and its error bound, computed once (the support of
        the state deviations, for limits on combinations of the states)."""
        return self.impulse_error("x")

    def output_impulse(self, out: str) -> tuple[np.ndarray, Matrix]:
        """(H_out, its error bound) for out 'y' or 'x', each computed once."""
        if out == "y":
            return self.measurement_impulse, self.measurement_impulse_err
        if out == "x":
            return self.state_impulse
        raise ValueError(f"no cached impulse response for {out!r}")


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
    A_cl overflow float64 (a stable loop with huge entries): then no sum can be bounded.
    Every float error is bounded and added (see the module docstring)."""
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

    # Rounding of the inputs: X + M1 M2 M3 with inner sizes m, p errs by gamma_(m+p+1) (|X| + |M1||M2||M3|).
    g_in = gamma(m + plant.p + 1)
    absK = np.abs(K)
    dA = g_in * (np.abs(plant.A) + np.abs(plant.B) @ absK @ np.abs(plant.C))
    dB = np.zeros_like(B_all)
    dB[:, in_slices["w"]] = g_in * (np.abs(plant.B) @ absK @ np.abs(plant.D_w) + np.abs(plant.B_w))
    dC = np.zeros_like(C_all)
    dC[n + plant.p :] = g_in * (np.abs(plant.C_a) + np.abs(plant.D_au) @ absK @ np.abs(plant.C))
    dD = np.zeros_like(D)
    dD[out_slices["a"], in_slices["w"]] = g_in * (np.abs(plant.D_au) @ absK @ np.abs(plant.D_w) + np.abs(plant.D_aw))
    g = gamma(max(n, 1))
    absA = np.abs(A_cl)
    absA_up = absA + dA  # >= |A| of the exact loop matrix

    # The x rows of C_all are the identity: their sums are S_A itself; only [C; C_a_cl] is applied.
    C_rest = C_all[n:]
    n_in, n_rest = B_all.shape[1], C_rest.shape[0]
    # R: where any power of the (exact or computed) A_cl can be nonzero; every error lives there.
    R = _reach(absA_up)
    powers, f, a_row, A_block = block_powers(A_cl, dA)
    P_sum = np.abs(powers).sum(axis=0)  # sum_j |powers[j]|
    F_sum = float(f[:BLOCK].sum()) * R  # >= sum_j |powers[j] - A^j|
    F_block = f[BLOCK] * R  # >= |A_block - A^BLOCK|
    PF_sum = P_sum + F_sum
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
    absAb = np.abs(A_block)
    X = B_all.copy()  # A^T B_all
    # Where X's error can be nonzero (R times the pattern of B_all and its rounding).
    MX = ((R @ ((np.abs(B_all) + dB) > 0)) > 0).astype(np.float64)
    A_T = np.eye(n)  # A^T
    # Block level, unrolled the same way: with aT[q] >= ||A^(q BLOCK)||_inf,
    #   err(A_T after k blocks) <= sum_{i<k} aT[k-1-i] max|lT_i|,  lT_i the product's own error;
    #   err(X after k blocks)[:, c] <= aT[k] max|dB[:, c]| + sum_{i<k} aT[k-1-i] max|lX_i[:, c]|.
    aT = [1.0 if n else 0.0]
    lT: list[float] = []
    lX: list[np.ndarray] = []
    dB_max = dB.max(axis=0, initial=0.0)
    e_T = 0.0
    e_X = dB_max.copy()
    S_A = np.zeros((n, n_in))  # sum_{s<T} |A^s B_all|
    S_gen = np.zeros((n_gen, n_in))  # sum_{s<T} |C_rest A^s B_all|, the multiplied rows
    Err = np.zeros((n, n_in))  # >= sum_{s<T} |fl(A^s B_all) - A^s B_all exact| (the x rows)
    absC_rest = np.abs(C_rest)
    T = 0
    while True:
        finite = all(np.all(np.isfinite(M)) for M in (A_T, S_A, S_gen, Err, e_X)) and np.isfinite(e_T)
        if not finite:
            raise TailBoundError(f"the powers of A_cl overflow float64 before T = {max(T, 1)}")
        if T >= T_MIN:
            g_sum = gamma(T // BLOCK + BLOCK)  # adding up nonnegative terms
            S_up = (S_A + g_sum * S_A + Err * ERR_SELF) * ADD_UP  # >= sum_{s<T} |A^s B_all| exact
            P_up = (np.abs(A_T) + e_T * ERR_SELF * R) * ADD_UP  # >= |A^T| exact
            if spectral_radius(P_up) < 1.0:
                tail_factor = _tail_factor(P_up, S_up)
                if tail_factor is not None:
                    S_rest = np.empty((n_rest, n_in))
                    S_rest[general] = S_gen
                    for r, i in picks:
                        S_rest[r] = S_A[i]
                    head = np.abs(D) + np.vstack([S_A, S_rest])
                    tail = np.abs(C_all) @ tail_factor
                    if tail.sum() <= TAIL_RTOL * max(head.sum(), np.finfo(float).tiny) or 2 * T > T_MAX:
                        # The error of the head: the x rows' Err, the others' |C| 3 Err (two products),
                        # the sums' rounding, the rounded inputs (dC, dD), the tail's |C| rounding.
                        err_rest = 3.0 * (absC_rest @ Err)
                        for r, i in picks:  # a picked row is the state's sum itself: the same error
                            err_rest[r] = Err[i]
                        err_head = np.vstack([Err, err_rest]) + g_sum * np.vstack([S_A, S_rest])
                        err_in = dD + dC @ (S_up + tail_factor) + gamma(n) * tail
                        total = (head + tail + (err_head + err_in) * ERR_SELF) * ADD_UP
                        if not np.all(np.isfinite(total)):
                            raise TailBoundError(f"the error bound of the sums overflows float64 at T = {T}")
                        q = np.asarray(aT[: T // BLOCK])
                        return LoopResponse(
                            K=K,
                            A_cl=A_cl,
                            B_all=B_all,
                            C_all=C_all,
                            D=D,
                            T=T,
                            tail_factor=tail_factor,
                            abs_sum=outward(total),
                            out_slices=out_slices,
                            in_slices=in_slices,
                            dA=dA,
                            dB=dB,
                            dC=dC,
                            power_norms=np.outer(q, a_row[:BLOCK]).ravel() * ERR_SELF,
                            reach=R,
                        )
            if 2 * T > T_MAX:
                raise TailBoundError(f"rho(|A_cl^T|) >= 1 up to T = {T}")
        target = max(2 * T, T_MIN)
        while target > T:  # one block: A^(T+j) B_all for j < BLOCK, two matrix products
            absX = np.abs(X)
            S_A += np.abs(powers_flat @ X).reshape(BLOCK, n, n_in).sum(axis=0)
            if n_gen:
                S_gen += np.abs(C_powers @ X).reshape(BLOCK, n_gen, n_in).sum(axis=0)
            E_X = MX * e_X  # >= |X - A^T B_all exact|
            Err += (g * (P_sum @ absX) + F_sum @ absX + PF_sum @ E_X) * ERR_SELF
            absAT = np.abs(A_T)
            lX.append((g * (absAb @ absX) + F_block @ absX).max(axis=0, initial=0.0) * ERR_SELF)
            lT.append(float((g * (absAb @ absAT) + F_block @ absAT).max(initial=0.0)) * ERR_SELF)
            X = A_block @ X
            A_T = A_block @ A_T
            T += BLOCK
            k = len(lT)
            back = np.asarray(aT[::-1])  # aT[k-1-i] for i = 0..k-1
            e_T = float(np.dot(back, lT)) * ERR_SELF
            aT.append((_rowsum_max(np.abs(A_T)) + n * e_T) * ERR_SELF)
            e_X = (aT[k] * dB_max + back @ np.asarray(lX)) * ERR_SELF


_powers_last: dict[bytes, tuple] = {}  # the last block_powers result (one entry)


def block_powers(A_cl: Matrix, dA: Matrix) -> tuple[np.ndarray, np.ndarray, np.ndarray, Matrix]:
    """(powers, f, a_row, A_block): powers[j] = fl(A_cl^j) for j < BLOCK (by successive
    products), A_block = fl(A_cl^BLOCK), f[j] >= every entry of |fl(A_cl^j) - A^j| (A the exact
    loop matrix, within dA of A_cl; the error lives on the reach pattern of |A_cl| + dA) and
    a_row[j] >= ||A^j||_inf, for j <= BLOCK. Shared by the streamed sums here and initial.py;
    the last result is kept (read-only): the free response of an initial set asks for the same
    loop matrix right after its loop response."""
    key = repr((A_cl.shape, BLOCK)).encode() + np.ascontiguousarray(A_cl).tobytes() + np.ascontiguousarray(dA).tobytes()
    hit = _powers_last.get(key)
    if hit is None:
        hit = _block_powers(A_cl, dA)
        for a in hit:
            a.flags.writeable = False
        _powers_last.clear()
        _powers_last[key] = hit
    return hit


def _block_powers(A_cl: Matrix, dA: Matrix) -> tuple[np.ndarray, np.ndarray, np.ndarray, Matrix]:
    n = A_cl.shape[0]
    g = gamma(max(n, 1))
    absA = np.abs(A_cl)
    powers = np.empty((BLOCK, n, n))  # A^j, j < BLOCK
    powers[0] = np.eye(n)
    # f[j] >= max entry of |powers[j] - A^j|, by the unrolled recursion
    # powers[j] - A^j = sum_{i<=j} L_i A^(j-i), |L_i| <= gamma_n |P^_(i-1)| |A^| + |P^_(i-1)| dA:
    # each entry <= sum_i rowsum(|L_i|) max|A^(j-i)|. (The recursion F_j = F_(j-1) |A^| + ... grows
    # like rho(|A|)^j, hopeless for a non-normal A_cl; this one follows the true transient.)
    lam = np.zeros(BLOCK + 1)
    f = np.zeros(BLOCK + 1)
    pmax = np.zeros(BLOCK + 1)
    pmax[0] = 1.0 if n else 0.0
    a_row = np.zeros(BLOCK + 1)  # >= ||A^j||_inf (row sums)
    a_row[0] = 1.0 if n else 0.0
    for j in range(1, BLOCK + 1):
        prev = powers[j - 1]
        absP = np.abs(prev)
        cur = prev @ A_cl
        if j < BLOCK:
            powers[j] = cur
        else:
            A_block = cur  # A^BLOCK
        lam[j] = _rowsum_max(g * (absP @ absA) + absP @ dA)
        f[j] = float(np.dot(lam[1 : j + 1], (pmax + f)[j - 1 :: -1][:j])) * ERR_SELF
        pmax[j] = np.abs(cur).max(initial=0.0)
        a_row[j] = (_rowsum_max(np.abs(cur)) + n * f[j]) * ERR_SELF
    return powers, f, a_row, A_block


def _power_norms(resp: LoopResponse, steps: int) -> np.ndarray:
    """b(t) >= ||A_cl^t||_inf for t < steps: the stored bounds, extended by submultiplicativity."""
    n = resp.A_cl.shape[0]
    b = list(np.ones(1) if resp.power_norms is None else resp.power_norms)
    if resp.power_norms is None:  # no stored bounds: ||A^t|| <= (||A^|| + ||dA||)^t
        a1 = _rowsum_max(np.abs(resp.A_cl) + (0 if resp.dA is None else resp.dA)) * ERR_SELF
        b = [a1**t for t in range(max(steps, 1))]
    L = len(b)
    while len(b) < steps:
        t = len(b)
        b.append(b[L - 1] * b[t - L + 1] * ERR_SELF)
    return np.asarray(b[:steps]) if n else np.zeros(steps)


def _rowsum_max(M: Matrix) -> float:
    """||M||_inf of a nonnegative matrix (0 for an empty one)."""
    return float(M.sum(axis=1).max(initial=0.0)) if M.size else 0.0


def _reach(M: Matrix) -> Matrix:
    """1.0 where some power M^k, k >= 0, of the nonnegative M can be nonzero, else 0.0."""
    n = M.shape[0]
    R = ((M > 0) | np.eye(n, dtype=bool)).astype(np.float64)
    for _ in range(max(int(np.ceil(np.log2(max(n, 2)))), 1)):
        R = ((R @ R) > 0).astype(np.float64)
    return R


def _tail_factor(P: Matrix, S: Matrix) -> Matrix | None:
    """Z >= (I - P)^-1 P S for P >= 0, S >= 0, checked rather than trusted; None if no check passed.

    Z solves (I - P) Z = P S in float and is inflated; it is accepted only if (I - P) Z >= P S
    holds with a margin for the check's own rounding, together with a z > 0 with (I - P) z > 0:
    then rho(P) < 1 (Collatz-Wielandt), (I - P)^-1 >= 0, and Z - (I - P)^-1 P S
    = (I - P)^-1 ((I - P) Z - P S) >= 0."""
    n = P.shape[0]
    if n == 0:
        return np.zeros_like(S)
    g = gamma(n + 2)
    rhs = (P @ S) * (1.0 + gamma(n)) * ERR_SELF  # >= P S exact (nonnegative terms)
    ones = np.ones((n, 1))
    I_P = np.eye(n) - P
    try:
        Z0 = np.linalg.solve(I_P, np.hstack([rhs, ones]))
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(Z0)):
        return None
    z1 = Z0[:, -1:]
    scale = np.hstack([rhs.max(axis=0, initial=0.0), [1.0]])  # per column: size of its right side
    for delta in (1e-12, 1e-9, 1e-6):
        Z = np.maximum(Z0 * (1.0 + delta) + delta * np.abs(z1) * scale, 0.0)
        R = np.hstack([rhs, ones])
        absZ = np.abs(Z)
        resid = Z - P @ Z - R  # computed (I - P) Z - R
        margin = g * (absZ + P @ absZ + R) * 2.0  # >= the rounding of resid (and of itself)
        if np.all(Z[:, -1] > 0) and np.all(resid >= margin):
            return Z[:, :-1]
    return None


def _slices(names, sizes) -> dict[str, slice]:
    out, start = {}, 0
    for name, size in zip(names, sizes):
        out[name] = slice(start, start + size)
        start += size
    return out
