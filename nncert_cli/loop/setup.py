"""What every method needs before iterating (docs/method.md, "The loop"): the equilibrium x*, the
shifted policy pi~(e) = pi(y* + e) - u*, the Jacobian K_d, and the verdict of an iterate.

Every method (alg1, support, tight, lemma1) and every attack starts from `prepare`; `verdict` is
the one rule by which an iterate becomes 'certified': every bound finite, no limit violated, the set
invariant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nncert_cli.loop.equilibrium import Equilibrium, find_equilibrium
from nncert_cli.loop.initial import FreeResponse, active
from nncert_cli.loop.problem import CERTIFIED, INCONCLUSIVE, NOT_CERTIFIED, Problem, first_violation
from nncert_cli.loop.transfer import LoopResponse, closed_loop_matrix, outward, spectral_radius
from nncert_cli.policy.network import Policy
from nncert_cli.types import Matrix, Vector


@dataclass(frozen=True)
class Setup:
    """What every method needs before iterating: the equilibrium, the shifted policy pi~ and K_d."""

    equilibrium: Equilibrium
    pi_tilde: Policy
    K_d: Matrix
    rho_d: float
    x0_dev: tuple[Vector, Vector] | None = None  # (c, r): xi[0] in c +/- r; None: xi[0] = 0


@np.errstate(over="ignore", invalid="ignore")  # a policy that overflows float64 gives a non-finite K_d
def prepare(problem: Problem) -> Setup:
    eq = find_equilibrium(problem.plant, problem.policy, problem.equilibrium)
    K_d = problem.K_d if problem.K_d is not None else problem.policy.jacobian(eq.y_star)
    x0_dev = problem.initial.deviation(eq.x_star) if active(problem.initial) else None
    return Setup(
        eq,
        problem.policy.shifted(eq.y_star, eq.y_error),
        K_d,
        spectral_radius(closed_loop_matrix(problem.plant, K_d)),
        x0_dev,
    )


def no_stabilising_k(setup: Setup) -> str:
    """The reason when no stabilising K is available, saying so when K_d itself overflowed."""
    if np.all(np.isfinite(setup.K_d)):
        return "no stabilising K"
    return "no stabilising K (the policy's Jacobian at the equilibrium overflows float64)"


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


def verdict(problem: Problem, last: dict, parts: tuple, invariant: bool, success: str) -> tuple[str, str] | None:
    """(status, reason) once an iterate settles the question, None to iterate on. Certified only
    when every bound is finite, no limit is violated and the set is invariant."""
    if not all(np.all(np.isfinite(v)) for v in (*parts, last["x_bar"], last["y_bar"], last["u_bar"])):
        return INCONCLUSIVE, "bound not finite"
    violation = first_violation(problem.limits, last["x_bar"], last["y_bar"], last["u_bar"])
    if violation is not None:
        return NOT_CERTIFIED, violation
    if invariant:
        return CERTIFIED, success
    return None
