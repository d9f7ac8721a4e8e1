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

Float error is bounded as in transfer.py (its docstring): the powers, formed by doubling
(A^(s+T) = A^s A^T, A^(2T) = A^T A^T, log2 T levels), carry an elementwise bound E_s >=
|A^s - A^s exact| (exact: the exact loop matrix, within dA of the computed one); G = C A^s
adds gamma_n |C| |A^s| and dC; `support` adds |L| max_s errG (|c| + r) and the products'
rounding; the tail uses P_up = |A^T| + E_T and the checked solve of transfer._tail_factor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nncert_cli.transfer import (
    ADD_UP,
    ERR_SELF,
    T_MAX,
    T_MIN,
    TailBoundError,
    _tail_factor,
    gamma,
    outward,
    spectral_radius,
)
from nncert_cli.types import Matrix, Vector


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


def active(initial: InitialSet | None) -> bool:
    """True when the set is more than the equilibrium (and so changes any result)."""
    return initial is not None and not initial.is_equilibrium


@dataclass(frozen=True)
class FreeResponse:
    """The free response C_all A_cl^t of the loop, for the initial-set terms.

    G (T, n_out, n) = C_all A_cl^s for s < T; tail_v (n,) = P (I - P)^-1 v, so that for any rows L
    over the outputs, sup_{t >= T} |L C_all A^t xi0| <= |L C_all| tail_v for every xi0 in c +/- r.
    """

    G: np.ndarray
    C_all: Matrix
    c: Vector
    r: Vector
    tail_v: Vector
    err_G: Matrix | None = None  # (n_out, n) >= max_s |G[s] - C_all A^s exact| (elementwise)
    abs_G: Matrix | None = None  # (n_out, n) max_s |G[s]|

    def bound(self) -> Vector:
        """F (n_out,): sup over t of |C_all A^t xi0| over the set, rounded outward."""
        return self.support(np.eye(self.C_all.shape[0]))

    def support(self, L: np.ndarray, rows: slice = slice(None)) -> np.ndarray:
        """sup_t max over the set of |L C_rows A^t xi0| for rows L (k, len(rows)) -> (k,), with
        C_rows the outputs `rows` of C_all (e.g. the measurement block y)."""
        LG = np.matmul(L, self.G[:, rows])  # (T, k, n)
        head = (np.abs(LG @ self.c) + np.abs(LG) @ self.r).max(axis=0)
        absL, cr = np.abs(L), np.abs(self.c) + self.r
        g_k = gamma(max(L.shape[1], self.G.shape[2]) + 1)
        if self.err_G is not None:  # G's own error and the rounding of L G, G c, |G| r
            head = head + (absL @ (self.err_G[rows] + g_k * self.abs_G[rows])) @ cr * ERR_SELF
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
    dA = np.zeros((n, n)) if dA is None else dA
    dC = np.zeros_like(C_all) if dC is None else dC
    g = gamma(max(n, 1))
    powers = np.eye(n)[None]  # A^s for s < T
    E_pow = np.zeros((1, n, n))  # >= |powers - A^s exact|
    A_T = A_cl.copy()
    E_T = dA.copy()  # >= |A_T - A^T exact|
    cr = np.abs(c) + r
    absC = np.abs(C_all)
    with np.errstate(over="ignore", invalid="ignore"):
        while True:
            T = powers.shape[0]
            if T >= T_MIN:
                P = (np.abs(A_T) + E_T) * ADD_UP  # >= |A^T exact|
                if np.all(np.isfinite(P)) and np.all(np.isfinite(E_pow)) and spectral_radius(P) < 1.0:
                    absPow = np.abs(powers)
                    v = (np.abs(powers @ c) + absPow @ r).max(axis=0)
                    v = (v + ((g * absPow + E_pow) @ cr).max(axis=0) * ERR_SELF) * ADD_UP  # >= exact v
                    Z = _tail_factor(P, v[:, None])
                    if Z is not None:
                        tail_v = Z[:, 0]
                        G = C_all @ powers
                        head = (np.abs(G @ c) + np.abs(G) @ r).max(axis=0)
                        tail = np.abs(C_all) @ tail_v
                        if np.all(tail <= head) or 2 * T > T_MAX:
                            # |G - C A^s exact| <= gamma_n |C||A^s| + |C| E_s + dC (|A^s| + E_s)
                            err_G = (absC @ (g * absPow + E_pow) + dC @ (absPow + E_pow)).max(axis=0) * ERR_SELF
                            return FreeResponse(
                                G=G, C_all=C_all, c=c, r=r, tail_v=tail_v, err_G=err_G, abs_G=np.abs(G).max(axis=0)
                            )
            if 2 * T > T_MAX or not (np.all(np.isfinite(A_T)) and np.all(np.isfinite(E_T))):
                raise TailBoundError(f"initial set: rho(|A_cl^T|) >= 1 up to T = {T}")
            absPow, absAT = np.abs(powers), np.abs(A_T)
            # fl(A^s A^T) errs by gamma_n |A^s||A^T|, plus the carried errors of both factors.
            E_new = g * (absPow @ absAT) + E_pow @ (absAT + E_T) + absPow @ E_T
            powers = np.concatenate([powers, powers @ A_T])
            E_pow = np.concatenate([E_pow, E_new * ERR_SELF])
            E_T = (g * (absAT @ absAT) + E_T @ (absAT + E_T) + absAT @ E_T) * ERR_SELF
            A_T = A_T @ A_T
