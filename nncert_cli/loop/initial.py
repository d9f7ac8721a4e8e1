"""Initial-state sets (docs/method.md, "Initial set"): the loop may start anywhere in a box.

In deviation coordinates xi = x - x* the start is xi[0] = c + delta, |delta| <= r (c = 0 for a
box around x*; c = (lower + upper)/2 - x* for an absolute box). Its contribution to every
output of the loop around K is the free response C_out A_cl^t xi[0], so for all t

    |C_out A_cl^t xi[0]| <= F = sup_t ( |C_out A_cl^t c| + |C_out A_cl^t| r )      (elementwise)

is added to each bound (a sup over t, not a sum: the free response is one trajectory).

The sup runs over ALL t >= 0; a maximum over the first T steps alone is a lower bound, so the
tail is bounded like transfer.py bounds its sums. With P = |A_cl^T| (elementwise) and
t = k T + s (k >= 1, s < T), A^t = A^s (A^T)^k gives
    |C A^t c| + |C A^t| r <= |C| P^k v,     v = max_{s<T} ( |A^s c| + |A^s| r )   (elementwise),
and sup_{k>=1} P^k v <= sum_{k>=1} P^k v = P (I - P)^-1 v when rho(P) < 1. F is then the
elementwise max of the head (t < T) and that tail, rounded outward. T doubles until rho(P) < 1
and the tail is no larger than the head (then F is the head itself, exact up to rounding).

The powers are streamed, never stored: A^(kB + j) = A^j A^(kB) for j < B = transfer.BLOCK,
with the stored A^0..A^(B-1) of transfer.block_powers and the running A^(kB) advanced by one
product per block, so memory is O(B n (n + n_out)) whatever T; only running maxima over t are
kept (of |A^t c| + |A^t| r, of |C_all A^t c| + |C_all A^t| r, of |C_all A^t| and of the error
bounds). The checks happen at the same T = 64, 128, ... as before, and doubling T continues the
maxima. The terms C_all A^t themselves are computed again (the same products, so the same
numbers) only for `support` with rows of its own (support.py, residual.py), on first use.

Float error is bounded as in transfer.py (its docstring): the stored powers carry f_j (every
entry of |A^j^ - A^j| <= f_j on the reach pattern R of |A_cl| + dA); the running A^(kB)^ errs
entrywise by at most e_k = sum_(i<k) ||A^((k-1-i)B)||_inf max|l_i| (l_i the error of block i's
product, gamma_n |A^B^||A^(iB)^| + f_B R |A^(iB)^|); a block's terms fl(A^j^ A^(kB)^) err by at
most E = gamma_n Pmax |A^(kB)^| + fmax R |A^(kB)^| + (Pmax + fmax R) e_k R (Pmax = max_j |A^j^|,
fmax = max_(j<B) f_j), a bound for every term of the block; G = C A^t adds gamma_n |C| |A^t^|,
|C| E and dC (|A^t^| + E); `support` adds |L| max_t errG (|c| + r) and the products' rounding;
the tail uses P_up = |A^T^| + e_T R and the checked solve of transfer._tail_factor.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TypeGuard, cast

import numpy as np

from nncert_cli.loop.transfer import (
    ADD_UP,
    BLOCK,
    ERR_SELF,
    T_MAX,
    T_MIN,
    TailBoundError,
    _reach,
    _rowsum_max,
    _tail_factor,
    block_powers,
    gamma,
    outward,
    spectral_radius,
)
from nncert_cli.types import Matrix, Vector

__all__ = ["FreeResponse", "InitialSet", "active", "free_response"]


@dataclass(frozen=True)
class InitialSet:
    """x[0] in center +/- radius: around the equilibrium (relative) or in absolute coordinates.

    center, radius (n,), physical units, radius >= 0.
    """

    center: Vector
    radius: Vector
    relative: bool = True

    @property
    def is_equilibrium(self) -> bool:
        """The set {x*}: the loop starts at its equilibrium, as without an initial set."""
        return self.relative and not np.any(self.radius) and not np.any(self.center)

    def deviation(self, x_star: Vector) -> tuple[Vector, Vector]:
        """(c, r): xi[0] = x[0] - x* lies in c +/- r."""
        r = np.asarray(self.radius, dtype=np.float64)
        if self.relative:
            return np.asarray(self.center, dtype=np.float64), r
        # center - x* is rounded (by at most half an ulp of it): the radius takes that in.
        c = np.asarray(self.center - x_star, dtype=np.float64)
        return c, r + np.finfo(np.float64).eps * np.abs(c)

    def bounds(self, x_star: Vector) -> tuple[Vector, Vector]:
        """(lower, upper) of x[0], absolute."""
        c, r = self.deviation(x_star)
        return x_star + c - r, x_star + c + r


def active(initial: InitialSet | None) -> TypeGuard[InitialSet]:
    """True when the set is more than the equilibrium (and so changes any result)."""
    return initial is not None and not initial.is_equilibrium


@dataclass(frozen=True)
class FreeResponse:
    """The free response C_all A_cl^t of the loop, for the initial-set terms, summarised.

    Over the T head terms (t < T): head (n_out,) = max_t (|C_all A^t c| + |C_all A^t| r),
    abs_G (n_out, n) = max_t |C_all A^t|, err_G (n_out, n) >= max_t |fl(C_all A^t) - C_all A^t
    exact| (elementwise); tail_v (n,) = P (I - P)^-1 v, so that for any rows L over the outputs,
    sup_{t >= T} |L C_all A^t xi0| <= |L C_all| tail_v for every xi0 in c +/- r. A_cl and dA
    are kept so that `terms` can compute the head terms again for `support`.
    """

    C_all: Matrix
    c: Vector
    r: Vector
    tail_v: Vector
    T: int
    head: Vector
    abs_G: Matrix
    err_G: Matrix
    A_cl: Matrix
    dA: Matrix
    _terms: dict = field(default_factory=dict, repr=False, compare=False)  # rows -> (G rows, max |G rows|)

    def bound(self) -> Vector:
        """F (n_out,): sup over t of |C_all A^t xi0| over the set, rounded outward.

        support() with L = I, from the summaries (L G = G exactly for the identity)."""
        n_out, n = self.C_all.shape
        cr = np.abs(self.c) + self.r
        g_k = gamma(max(n_out, n) + 1)
        head = self.head + (self.err_G + g_k * self.abs_G) @ cr * ERR_SELF
        absC = np.abs(self.C_all)
        tail = (absC + g_k * absC) @ self.tail_v
        return outward(np.maximum(head, tail) * ADD_UP)

    def terms(self, rows: slice = slice(None)) -> tuple[np.ndarray, Matrix]:
        """(G, max_t |G|): G (T, len(rows), n) = the head terms C_rows A^t, t < T, of the outputs
        `rows`, computed again on first use (the same products as the stream) and kept."""
        k = (rows.start, rows.stop, rows.step)
        if k not in self._terms:
            C = self.C_all[rows]
            picks = _row_picks(C)
            G = np.empty((self.T, C.shape[0], self.A_cl.shape[0]))
            for b, (block, *_) in zip(range(self.T // BLOCK), _power_blocks(self.A_cl, self.dA)):
                G[b * BLOCK : (b + 1) * BLOCK] = _outputs(C, picks, block)
            self._terms[k] = (G, np.abs(G).max(axis=0))
        return self._terms[k]

    def support(self, L: np.ndarray, rows: slice = slice(None)) -> np.ndarray:
        """sup_t max over the set of |L C_rows A^t xi0| for rows L (k, len(rows)) -> (k,), with
        C_rows the outputs `rows` of C_all (e.g. the measurement block y)."""
        G, abs_G = self.terms(rows)
        LG = np.matmul(L, G)  # (T, k, n)
        head = (np.abs(LG @ self.c) + np.abs(LG) @ self.r).max(axis=0)
        absL, cr = np.abs(L), np.abs(self.c) + self.r
        g_k = gamma(max(L.shape[1], G.shape[2]) + 1)
        # G's own error and the rounding of L G, G c, |G| r
        head = head + (absL @ (self.err_G[rows] + g_k * abs_G)) @ cr * ERR_SELF
        LC = np.abs(L @ self.C_all[rows]) + g_k * (absL @ np.abs(self.C_all[rows]))
        tail = LC @ self.tail_v
        return outward(np.maximum(head, tail) * ADD_UP)


def free_response(
    A_cl: Matrix, C_all: Matrix, c: Vector, r: Vector, dA: Matrix | None = None, dC: Matrix | None = None
) -> FreeResponse:
    """The sound free-response bound of the module docstring; TailBoundError when rho(P) >= 1
    up to T_MAX (the loop does not decay fast enough to be bounded). dA, dC: elementwise bounds of
    the rounding of A_cl and C_all (LoopResponse.dA, .dC), so F speaks of the exact loop."""
    n = A_cl.shape[0]
    if not spectral_radius(A_cl) < 1.0:
        raise TailBoundError(f"initial set: the loop is not stable (rho(A_cl) = {spectral_radius(A_cl):.6g})")
    dA = np.zeros((n, n)) if dA is None else np.asarray(dA, dtype=np.float64)
    dC = np.zeros_like(C_all) if dC is None else dC
    g = gamma(max(n, 1))
    n_out = C_all.shape[0]
    cr = np.abs(c) + r
    absC = np.abs(C_all)
    picked, states, general = _row_picks(C_all)
    R = _reach(np.abs(A_cl) + dA)
    # Running maxima over t < T (all start below every possible value: they are maxima of |.|).
    v = np.zeros(n)  # max_t |A^t c| + |A^t| r
    v_err = np.zeros(n)  # max_t (gamma_n |A^t^| + E_t) (|c| + r): v's float error
    head = np.zeros(n_out)  # max_t |G_t c| + |G_t| r
    abs_G = np.zeros((n_out, n))  # max_t |G_t|
    err_G = np.zeros((n_out, n))  # max_t |G_t - C A^t exact|
    T = 0
    blocks = _power_blocks(A_cl, dA, R)
    with np.errstate(over="ignore", invalid="ignore"):
        while True:
            target = max(2 * T, T_MIN)
            while target > T:
                terms, E, A_T, e_T = next(blocks)
                abs_terms = np.abs(terms)
                v_block = (np.abs(terms @ c) + abs_terms @ r).max(axis=0)
                v = np.maximum(v, v_block)
                A_max = abs_terms.max(axis=0)  # max over the block of |A^t^|
                v_err = np.maximum(v_err, (g * A_max + E) @ cr)
                # Rows of C_all that pick a state are that state's row of A^t: its maxima.
                head[picked] = np.maximum(head[picked], v_block[states])
                abs_G[picked] = np.maximum(abs_G[picked], A_max[states])
                if general.size:
                    G = np.matmul(C_all[general], terms)
                    abs_Gb = np.abs(G)
                    head[general] = np.maximum(head[general], (np.abs(G @ c) + abs_Gb @ r).max(axis=0))
                    abs_G[general] = np.maximum(abs_G[general], abs_Gb.max(axis=0))
                # |G - C A^t exact| <= gamma_n |C||A^t^| + |C| E + dC (|A^t^| + E)
                err_G = np.maximum(err_G, absC @ (g * A_max + E) + dC @ (A_max + E))
                T += BLOCK
            finite = all(np.all(np.isfinite(M)) for M in (A_T, v, v_err, head, abs_G, err_G)) and np.isfinite(e_T)
            if finite:
                P = (np.abs(A_T) + e_T * ERR_SELF * R) * ADD_UP  # >= |A^T exact|
                if spectral_radius(P) < 1.0:
                    v_up = (v + v_err * ERR_SELF) * ADD_UP  # >= exact v
                    Z = _tail_factor(P, v_up[:, None])
                    if Z is not None:
                        tail_v = Z[:, 0]
                        tail = absC @ tail_v
                        if np.all(tail <= head) or 2 * T > T_MAX:
                            return FreeResponse(
                                C_all=C_all,
                                c=c,
                                r=r,
                                tail_v=tail_v,
                                T=T,
                                head=head,
                                abs_G=abs_G,
                                err_G=err_G * ERR_SELF,
                                A_cl=A_cl,
                                dA=dA,
                            )
            if 2 * T > T_MAX or not finite:
                raise TailBoundError(f"initial set: rho(|A_cl^T|) >= 1 up to T = {T}")


def _row_picks(C: Matrix) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(picked rows, the state each picks, the other rows): a row of C that is a unit vector
    (1.0 once, zeros elsewhere: the state rows, a full-state measurement) picks that row of A^t
    exactly, so only the other rows are multiplied."""
    picked, states, general = [], [], []
    for i, row in enumerate(C):
        nz = np.flatnonzero(row)
        if nz.size == 1 and row[nz[0]] == 1.0:
            picked.append(i)
            states.append(int(nz[0]))
        else:
            general.append(i)
    return cast(
        "tuple[np.ndarray, np.ndarray, np.ndarray]",
        tuple(np.asarray(x, dtype=np.int64) for x in (picked, states, general)),
    )


def _outputs(C: Matrix, picks: tuple[np.ndarray, np.ndarray, np.ndarray], terms: np.ndarray) -> np.ndarray:
    """C @ terms[j] for every term of a block (B, n_out, n): the picked rows copied, the rest multiplied."""
    picked, states, general = picks
    G = np.empty((terms.shape[0], C.shape[0], terms.shape[2]))
    G[:, picked] = terms[:, states]
    if general.size:
        G[:, general] = np.matmul(C[general], terms)
    return G


def _power_blocks(A: Matrix, dA: Matrix, R: Matrix | None = None) -> Iterator[tuple[np.ndarray, Matrix, Matrix, float]]:
    """Block k = 0, 1, ...: (terms, E, A_next, e_next) with terms (BLOCK, n, n) = fl(A^(kB + j)),
    E (n, n) >= |terms[j] - A^(kB + j) exact| for every j, A_next = fl(A^((k+1)B)) and every
    entry of |A_next - A^((k+1)B) exact| <= e_next (on R). The same products every time: two
    passes give the same numbers."""
    n = A.shape[0]
    g = gamma(max(n, 1))
    R = _reach(np.abs(A) + dA) if R is None else R
    powers, f, _, A_block = block_powers(A, dA)
    P_max = np.abs(powers).max(axis=0)  # >= |powers[j]| for every j
    f_max = float(f[:BLOCK].max())
    F_max = f_max * R  # >= |powers[j] - A^j exact| for every j < BLOCK
    F_block = f[BLOCK] * R  # >= |A_block - A^BLOCK exact|
    absAb = np.abs(A_block)
    X = np.eye(n)  # A^(kB)
    aT = [1.0 if n else 0.0]  # aT[q] >= ||A^(qB) exact||_inf
    lT: list[float] = []  # the local errors of the block products
    e_X = 0.0
    while True:
        absX = np.abs(X)
        if not lT:  # X = I exactly: the terms are the stored powers
            terms, E = powers, F_max
        else:
            terms = np.matmul(powers, X)
            # fl(P_j X) - A^j A^(kB) = rounding + (P_j - A^j) X + A^j (X - A^(kB)), |A^j| <= |P_j| + F_j
            E = (g * (P_max @ absX) + F_max @ absX + (P_max + F_max) @ (e_X * R)) * ERR_SELF
        lT.append(float((g * (absAb @ absX) + F_block @ absX).max(initial=0.0)) * ERR_SELF)
        X = A_block @ X
        back = np.asarray(aT[::-1])  # aT[k-1-i] for i = 0..k-1
        e_X = float(np.dot(back, lT)) * ERR_SELF
        aT.append((_rowsum_max(np.abs(X)) + n * e_X) * ERR_SELF)
        yield terms, E, X, e_X
