"""What every method needs before iterating (docs/method.md, "The loop"): the equilibrium x*, the
shifted policy pi~(e) = pi(y* + e) - u*, the Jacobian K_d, and the verdict of an iterate.

Every method (alg1, support, tight, lemma1) and every attack starts from `prepare`; `verdict` is
the one rule by which an iterate becomes 'certified': every bound finite, no limit violated, the set
invariant.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from nncert_cli.loop.equilibrium import Equilibrium, find_equilibrium
from nncert_cli.loop.initial import FreeResponse, active
from nncert_cli.loop.problem import (
    CERTIFIED,
    INCONCLUSIVE,
    NOT_CERTIFIED,
    Problem,
    Sides,
    combination_rows,
    first_violation,
)
from nncert_cli.loop.transfer import (
    ROUND_REL,
    LoopResponse,
    TailBoundError,
    closed_loop_matrix,
    gamma,
    loop_response,
    outward,
    spectral_radius,
)
from nncert_cli.policy.network import Policy
from nncert_cli.types import Matrix, Vector

__all__ = [
    "Setup",
    "deviation_bounds",
    "limit_sides",
    "no_stabilising_k",
    "prepare",
    "stable_response",
    "unstable_at_equilibrium",
    "verdict",
]


@dataclass(frozen=True)
class Setup:
    """What every method needs before iterating: the equilibrium, the shifted policy pi~ and K_d."""

    equilibrium: Equilibrium
    pi_tilde: Policy
    K_d: Matrix
    rho_d: float
    x0_dev: tuple[Vector, Vector] | None = None  # (c, r): xi[0] in c +/- r; None: xi[0] = 0
    K_d_given: bool = False  # K_d from the spec (policy.K_d), not the policy's Jacobian at x*


@np.errstate(over="ignore", invalid="ignore")  # a policy that overflows float64 gives a non-finite K_d
def prepare(problem: Problem) -> Setup:
    eq = find_equilibrium(problem.plant, problem.policy, problem.equilibrium, problem.equilibrium_start)
    K_d = problem.K_d if problem.K_d is not None else problem.policy.jacobian(eq.y_star)
    x0_dev = problem.initial.deviation(eq.x_star) if active(problem.initial) else None
    return Setup(
        eq,
        problem.policy.shifted(eq.y_star, eq.y_error),
        K_d,
        spectral_radius(closed_loop_matrix(problem.plant, K_d)),
        x0_dev,
        problem.K_d is not None,
    )


def no_stabilising_k(setup: Setup) -> str:
    """The reason when no stabilising K is available: why, where it can be said. A policy whose
    own linearisation at x* is unstable (rho >= 1) has no invariant set around x* for any method
    here to find: every one works on deviations from x*, through a K that must stabilise them."""
    if not np.all(np.isfinite(setup.K_d)):
        return "no stabilising K (the policy's Jacobian at the equilibrium overflows float64)"
    if setup.rho_d >= 1.0 and not setup.K_d_given:
        return (
            f"no stabilising K: the policy's linearisation at x* is unstable (rho {setup.rho_d:.3g}); "
            "no certificate around x*"
        )
    if setup.rho_d >= 1.0:
        return f"no stabilising K: policy.K_d does not stabilise the loop (rho {setup.rho_d:.3g})"
    return "no stabilising K"


def unstable_at_equilibrium(setup: Setup) -> bool:
    """True when the policy's own linearisation at x* does not stabilise the loop (False where
    K_d overflows float64: there is no linearisation to speak of, and nothing to simulate)."""
    return bool(np.all(np.isfinite(setup.K_d))) and not setup.rho_d < 1.0 and not setup.K_d_given


def stable_response(plant, K: Matrix) -> LoopResponse | None:
    """The loop's transfer matrices around K, or None where K is not finite, does not stabilise
    the loop, or its tail bound cannot be had (the linear loop then drives nothing bounded)."""
    if not (np.all(np.isfinite(K)) and spectral_radius(closed_loop_matrix(plant, K)) < 1.0):
        return None
    try:
        return loop_response(plant, K)
    except TailBoundError:
        return None


def deviation_bounds(
    resp: LoopResponse,
    w_bar: Vector,
    u0_bar: Vector,
    d_bar: Vector,
    r_abs: Vector,
    free: FreeResponse | None = None,
):
    """[xi; e; a]_bar = abs(Phi_.w) w_bar + abs(Phi_.u0) u0_bar + abs(Phi_.d) d_bar + abs(Phi_.r) |r|
    (Theorem 1's feedback condition, line 7 of Algorithm 1), rounded outward; with an initial set,
    plus sup_t |C_. A_cl^t| of the start (docs/method.md, "Initial set")."""
    forced = tuple(
        resp.block(o, "w") @ w_bar
        + resp.block(o, "u0") @ u0_bar
        + resp.block(o, "d") @ d_bar
        + resp.block(o, "r") @ r_abs
        for o in ("x", "y", "a")
    )
    if free is None:
        return tuple(outward(v) for v in forced)
    F = free.bound()
    return tuple(outward(v + F[resp.out_slices[o]]) for v, o in zip(forced, ("x", "y", "a")))


def verdict(
    problem: Problem, last: dict, parts: tuple, invariant: bool | np.bool_, success: str
) -> tuple[str, str] | None:
    """(status, reason) once an iterate settles the question, None to iterate on. Certified only
    when every bound is finite, no limit is violated (each side of an interval or combination
    limit against last['sides']) and the set is invariant."""
    if not all(np.all(np.isfinite(v)) for v in (*parts, last["x_bar"], last["y_bar"], last["u_bar"])):
        return INCONCLUSIVE, "bound not finite"
    violation = first_violation(problem.limits, last["x_bar"], last["y_bar"], last["u_bar"], last.get("sides"))
    if violation is not None:
        return NOT_CERTIFIED, violation
    if invariant:
        return CERTIFIED, success
    return None


def limit_sides(
    problem: Problem,
    eq: Equilibrium,
    xi_bar: Vector,
    e_bar: Vector,
    u_lower: Vector,
    u_upper: Vector,
    h_x: Callable[[Matrix], Vector] | None = None,
) -> Sides:
    """Absolute per-side bounds from the deviation bounds: x in x* +- xi_bar, y in y* +- (its
    rounding + e_bar), u in [u_lower, u_upper] (absolute), and each combination row . x in
    row . x* +- h(row), h the support function of the set of state deviations (h_x: exact for the
    support methods, which keep the set; |row| xi_bar, the box's, when None), plus, for a row with
    a control part, u_row . u over the box of u (a sum of sound bounds at the same step: sound,
    tight for a row over the controls alone up to the box of u). Every side is
    rounded outward by ROUND_REL of the magnitudes that entered it (far above the float error of
    the one sum or dot product that formed it)."""
    x_star, u_star = eq.x_star, eq.u_star
    sides = {
        "x": _interval(x_star, xi_bar),
        "y": _interval(eq.y_star, eq.y_error + e_bar),
        "u": (
            u_lower - ROUND_REL * (2.0 * np.abs(u_star) + np.abs(u_lower)),
            u_upper + ROUND_REL * (2.0 * np.abs(u_star) + np.abs(u_upper)),
        ),
    }
    rows, u_rows = combination_rows(problem.limits.z, x_star.size, u_star.size)
    if rows.shape[0]:
        h = outward(np.abs(rows) @ xi_bar) if h_x is None else h_x(rows)
        centre = rows @ x_star
        err = gamma(x_star.size) * (np.abs(rows) @ np.abs(x_star))
        lo, hi = _interval(centre, h + err)
        if np.any(u_rows):  # + u_row . u over the certified box of u, at the same step
            u_lo, u_hi = _dot_interval(u_rows, *sides["u"])
            lo = lo + u_lo - ROUND_REL * (np.abs(lo) + np.abs(u_lo))  # each side rounded outward
            hi = hi + u_hi + ROUND_REL * (np.abs(hi) + np.abs(u_hi))
        sides["z"] = (lo, hi)
    else:
        sides["z"] = (np.zeros(0), np.zeros(0))
    return sides


def _dot_interval(rows: Matrix, lower: Vector, upper: Vector) -> tuple[Vector, Vector]:
    """[min, max] of rows . u over the box lower <= u <= upper (interval arithmetic, each end
    rounded outward by gamma of its terms; a zero coefficient contributes 0, even of an
    unbounded side)."""
    with np.errstate(invalid="ignore"):
        a, b = rows * lower, rows * upper
    a, b = np.where(rows == 0, 0.0, a), np.where(rows == 0, 0.0, b)
    lo, hi = np.minimum(a, b).sum(axis=1), np.maximum(a, b).sum(axis=1)
    err = gamma(rows.shape[1]) * np.maximum(np.abs(a), np.abs(b)).sum(axis=1)
    return lo - err, hi + err


def _interval(centre: Vector, radius: Vector) -> tuple[Vector, Vector]:
    """[centre - radius, centre + radius], each end rounded outward (radius >= 0)."""
    margin = ROUND_REL * (np.abs(centre) + radius)
    return centre - radius - margin, centre + radius + margin
