"""A validated enclosure of the sampled map of dx/dt = f(x, u) over one sample, input held.

For every start z = (x0, u) in a box Z, the state x(dt) and the Jacobian W(dt) = d x(dt) / d z
(n x (n + m)) are enclosed by intervals, so a certificate can take the mean-value remainder of
the sampled map as it does that of a discrete-time plant (certificates/remainder.py).

The sample [0, dt] is cut into N = 2**k substeps of length h = dt / N (exact in binary, so the
substeps sum to dt exactly). Over each substep, as validated ODE integrators do:

1. an a priori enclosure: a box C with X + [0, h] f(C, U) inside C (tried from the Euler step,
   inflated, up to a few times). By Picard-Lindelof every solution starting in X stays in
   E = X + [0, h] f(C, U) over the substep;
2. the state at the end: x(t + h) = x(t) + integral f(x(s), u) ds lies in X + h f(E, U);
3. the Jacobian: W' = J_x(x, u) W + [0, J_u(x, u)], W(0) = [I 0] (the variational equation),
   J evaluated over E; an a priori enclosure of W over the substep the same way, then
   W(t + h) in W(t) + h (J_x(E) W~ + [0, J_u(E)]).

Each step is first order in h with a remainder enclosed, not dropped: the enclosure's width
shrinks with the box Z (the Jacobian's spread over E is proportional to its size) plus a term
of order h |J|^2 dt that more substeps reduce. All arithmetic is bounds/interval.py's.
"""

from __future__ import annotations

from typing import cast

import numpy as np

from nncert_cli.bounds.interval import Interval, IntervalDomainError, point
from nncert_cli.loop.dynamics import INTERVAL, Dynamics

__all__ = ["SUBSTEPS", "flow_enclosure"]

SUBSTEPS = 64  # a power of two: dt / SUBSTEPS is exact
_A_PRIORI_TRIES = 12


def _hull(a: Interval, b: Interval) -> Interval:
    return Interval(np.minimum(a.lo, b.lo), np.maximum(a.hi, b.hi))


def _inflate(a: Interval) -> Interval:
    """The box a little larger: 10% of its width plus a relative 1e-12, for the a priori search."""
    pad = 0.1 * (a.hi - a.lo) + 1e-12 * (1.0 + np.maximum(np.abs(a.lo), np.abs(a.hi)))
    return Interval(a.lo - pad, a.hi + pad)


def _stack(rows: list[list[Interval]]) -> Interval:
    """A matrix of scalar Intervals as one Interval of arrays."""
    return Interval(
        np.array([[float(v.lo) for v in row] for row in rows]), np.array([[float(v.hi) for v in row] for row in rows])
    )


def _inside(a: Interval, b: Interval) -> bool:
    return bool(np.all(b.lo <= a.lo) and np.all(a.hi <= b.hi))


def _a_priori(start: list[Interval], rhs, tau: Interval, what: str) -> list[Interval]:
    """E with start + tau rhs(C) inside C for some C: every solution from `start` stays in E over
    [0, h] (tau = [0, h]). IntervalDomainError when no such box is found."""
    C = [_inflate(s + tau * r) for s, r in zip(start, rhs(start))]
    for _ in range(_A_PRIORI_TRIES):
        E = [s + tau * r for s, r in zip(start, rhs(C))]
        if all(_inside(e, c) for e, c in zip(E, C)):
            return E
        C = [_inflate(_hull(c, e)) for c, e in zip(C, E)]
    raise IntervalDomainError(f"no a priori enclosure of the {what} over a substep (the flow grows too fast)")


def flow_enclosure(
    dynamics: Dynamics, Z: list[Interval], dt: float, substeps: int = SUBSTEPS, jacobian: bool = True
) -> tuple[list[Interval], list[list[Interval]] | None]:
    """(x(dt) for every z in Z: n Intervals, W(dt) = dx(dt)/dz: n x (n + m) Intervals, or None
    without `jacobian`), for dx/dt = f(x, u) with u held. Z: n + m Intervals, [x0, u].

    Raises IntervalDomainError where the box or the flow leaves the domain of the expressions."""
    n, m = dynamics.n, dynamics.m
    if substeps < 1 or substeps & (substeps - 1):
        raise ValueError("substeps must be a power of two")
    h = float(dt) / substeps  # exact: dt times a power of two
    tau = Interval(np.float64(0.0), np.float64(h))
    X, U = list(Z[:n]), list(Z[n:])
    jac = dynamics.jacobian_exprs

    def f(states: list[Interval]) -> list[Interval]:
        return [e.eval(states + U, INTERVAL) for e in dynamics.exprs]

    # W as one Interval of (n, n + m) arrays: the matrix products run as array operations.
    W = point(np.eye(n, n + m)) if jacobian else None
    for _ in range(substeps):
        E = _a_priori(X, f, tau, "state")
        if jacobian:
            J = _stack([[d.eval(E + U, INTERVAL) for d in row] for row in jac])  # (n, n + m)
            G = Interval(
                np.concatenate([np.zeros((n, n)), J.lo[:, n:]], 1), np.concatenate([np.zeros((n, n)), J.hi[:, n:]], 1)
            )
            Jx = J[:, :n]

            def w_rhs(Wc: list[Interval], Jx=Jx, G=G) -> list[Interval]:
                acc = G
                for j in range(n):  # (J_x W)_ik = sum_j J_ij W_jk, each term rounded outward
                    acc = acc + Jx[:, j : j + 1] * Wc[0][j : j + 1, :]
                return [acc]

            W_tilde = _a_priori([cast(Interval, W)], w_rhs, tau, "Jacobian")  # (W is set with the jacobian)

            W = W + point(h) * w_rhs(W_tilde)[0]
        X = [x + point(h) * fx for x, fx in zip(X, f(E))]
    if W is not None:
        W = [[W[i, k] for k in range(n + m)] for i in range(n)]  # type: ignore[assignment]  # the n x (n + m) form
    return X, W  # type: ignore[return-value]
