"""Certificates for the true nonlinear plant x+ = f(x, u) + B_w w + B_d d (docs/method.md,
"The nonlinear plant").

Around the nonlinear equilibrium z* = (x*, u*), f(x*, u*) = x* (Newton on the loop), with
A = df/dx and B = df/du at z*,

    x+ - x* = [f(z*) - x*] + A (x - x*) + B (u - u*) + r(x, u) + B_w w + B_d d,
    r(x, u) = f(x, u) - f(z*) - A (x - x*) - B (u - u*).

The first bracket is the equilibrium residual the methods already carry as a bounded state input
(`Equilibrium.r_bound`); the remainder r is one more bounded state input, |r| <= r_bar, where
r_bar must hold over the set the certificate proves. By the mean-value theorem (Clarke's, for
abs), r_i(z) = (J_i(xi) - [A B]_i) (z - z*) for a point xi of the segment [z*, z], so over a box Z
containing z*,

    |r_i| <= mag( sum_k ([J_ik](Z) - M_ik) [Z_k - z*_k] ),

evaluated in outward-rounded interval arithmetic with the symbolic Jacobian (dynamics.py): the
bound shrinks quadratically with the box, since [J](Z) - M does linearly.

The fixed point: certify with r_bar (0 at first), take the box Z the certificate proves (states
x* +- (x_bar - |x*|), controls |u| <= u_bar), bound r over it; if that bound is within r_bar, the
certificate holds for the nonlinear plant, otherwise grow r_bar and certify again. Why it is a
proof: let t0 be the first time with |r(x[t0], u[t0])| > r_bar. Up to t0 the true trajectory is
one of the linear loop under an admissible input sequence (r[t] for t < t0, anything later), so
the certificate puts x[t0], u[t0] in Z, where |r| <= r_bar: no such t0 exists.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace

import numpy as np

from nncert_cli.bounds.flow import flow_enclosure
from nncert_cli.bounds.interval import Interval, IntervalDomainError, IntervalOverflow, point
from nncert_cli.loop.dynamics import INTERVAL, ZERO, Const, Dynamics
from nncert_cli.loop.equilibrium import NEWTON_STEPS, Equilibrium, _at, find_equilibrium
from nncert_cli.loop.initial import active
from nncert_cli.loop.problem import CERTIFIED, INCONCLUSIVE, Certificate, Problem, answers
from nncert_cli.loop.setup import Setup
from nncert_cli.loop.transfer import closed_loop_matrix, spectral_radius
from nncert_cli.types import Matrix, Vector

__all__ = ["NonlinearLoop", "certify_nonlinear", "nonlinear_equilibrium", "nonlinear_loop", "remainder_bound"]

MAX_ROUNDS = 30
DIVERGED = 1e100  # a remainder bound this large means the iteration runs away (it would overflow next)
GROWTH = 0.02  # r_bar grows to (1 + GROWTH) times the bound it must cover: the check then closes


@dataclass(frozen=True)
class NonlinearLoop:
    """What every nonlinear certificate of one spec shares, whatever the level and limits.

    plant: the spec's plant with A, B replaced by the Jacobian of f at z*; setup: the methods'
    setup at the nonlinear equilibrium (its r_bound bounds |f(z*) - x*| only); refusal: why no
    nonlinear certificate can be had (then everything else may be None).
    """

    dynamics: Dynamics
    plant: object | None
    setup: Setup | None
    x_star_linear: Vector | None
    refusal: str | None = None

    def problem(self, problem: Problem) -> Problem:
        """`problem` (its level, limits, settings) on the plant linearised at z*."""
        return replace(problem, plant=self.plant)


def nonlinear_equilibrium(dynamics: Dynamics, problem: Problem) -> tuple[Vector, bool]:
    """x* with f(x*, pi_c(C x*)) = x* (= 0 for dx), by Newton from 0 (pi_c: the policy without
    quantisation).

    Returns (x*, converged); a failed search returns the best iterate found (soundness does not
    need x* exact: the residual f(z*) - x* is carried as a bounded input)."""
    plant, policy = problem.plant, problem.policy
    x = np.zeros(plant.n)
    eye = np.eye(plant.n)

    # A continuous-time plant rests where dx = f(x*, u*) = 0 (with u* held, the sampled map too).
    shift = 0.0 if dynamics.continuous else 1.0

    def residual(x: Vector) -> Vector:
        u = policy.continuous(plant.C @ x)
        return dynamics(x[None], u[None])[0] - shift * x

    with np.errstate(all="ignore"):
        F = residual(x)
        best, best_norm = x, float(np.abs(F).max())
        for _ in range(NEWTON_STEPS):
            y = plant.C @ x
            A, B = dynamics.jacobian(x, policy.continuous(y))
            J = A + B @ policy.jacobian(y) @ plant.C - shift * eye
            try:
                dx = np.linalg.solve(J, -F)
            except np.linalg.LinAlgError:
                return best, False
            if not np.all(np.isfinite(dx)):
                return best, False
            x = x + dx
            F = residual(x)
            norm = float(np.abs(F).max())
            if norm < best_norm:
                best, best_norm = x, norm
            if norm <= 1e-13 * (1.0 + np.abs(x).max()):
                return x, True
    return best, False


def nonlinear_loop(dynamics: Dynamics, problem: Problem) -> NonlinearLoop:
    """The plant linearised at the nonlinear equilibrium, and the setup the methods start from."""
    if dynamics.continuous:
        why = _continuous_refusal(dynamics, problem)
        if why is not None:
            return NonlinearLoop(dynamics, None, None, None, refusal=why)
    linear = find_equilibrium(problem.plant, problem.policy, problem.equilibrium).x_star
    if problem.equilibrium == "zero":
        x_star, converged = np.zeros(problem.plant.n), True
    else:
        x_star, converged = nonlinear_equilibrium(dynamics, problem)
    u_star = problem.policy(problem.plant.C @ x_star)
    z_star = [point(v) for v in (*x_star, *u_star)]
    try:
        if dynamics.continuous:
            # The sampled map's value and Jacobian at z*, enclosed; A, B are the midpoints.
            f_star, W = flow_enclosure(dynamics, z_star, dynamics.dt)
            J = np.array([[(float(w.lo) + float(w.hi)) / 2.0 for w in row] for row in W])
            A, B = J[:, : dynamics.n], J[:, dynamics.n :]
        else:
            f_star = dynamics.interval(z_star)
            A, B = dynamics.jacobian(x_star, u_star)
    except IntervalDomainError as exc:
        return NonlinearLoop(dynamics, None, None, linear, refusal=f"the dynamics are not defined at x* ({exc})")
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        return NonlinearLoop(dynamics, None, None, linear, refusal="the Jacobian of the dynamics at x* is not finite")
    plant = replace(problem.plant, A=A, B=B)
    eq = _at(plant, problem.policy, x_star, converged)  # y*, u*, a* and their float-error bounds
    residual = np.array([float(v.lo + v.hi) / 2.0 for v in f_star]) - x_star
    r_bound = np.array([(fi - xi).mag for fi, xi in zip(f_star, x_star)], dtype=np.float64).reshape(-1)
    eq = replace(eq, residual=residual, r_bound=r_bound)
    K_d = problem.K_d if problem.K_d is not None else problem.policy.jacobian(eq.y_star)
    x0_dev = problem.initial.deviation(x_star) if active(problem.initial) else None
    setup = Setup(
        eq,
        problem.policy.shifted(eq.y_star, eq.y_error),
        K_d,
        spectral_radius(closed_loop_matrix(plant, K_d)),
        x0_dev,
    )
    return NonlinearLoop(dynamics, plant, setup, linear)


def remainder_bound(dynamics: Dynamics, M: Matrix, z_star: Vector, lo: Vector, hi: Vector) -> Vector:
    """r_bar >= |f(z) - f(z*) - M (z - z*)| for every z in the box [lo, hi] (which holds z*).

    M: n x (n + m), [A B]; z = [x, u]. Raises IntervalDomainError where the box leaves the domain
    of the expressions or of their derivatives."""
    Z = [Interval(np.float64(a), np.float64(b)) for a, b in zip(lo, hi)]
    if dynamics.continuous:
        return _sampled_remainder(dynamics, M, z_star, Z)
    names = dynamics.names
    delta = [Zk - point(zk) for Zk, zk in zip(Z, z_star)]  # contains z_k - z*_k, outward
    out = np.empty(dynamics.n)
    for i, row in enumerate(dynamics.jacobian_exprs):
        acc = point(0.0)
        for k, d in enumerate(row):
            if isinstance(d, Const) and d.value == M[i, k]:
                continue  # (J_ik - M_ik) is exactly 0 everywhere: no term (also where the box is unbounded)
            try:
                J = d.eval(Z, INTERVAL) if d != ZERO else point(0.0)
            except IntervalOverflow:
                raise
            except IntervalDomainError as exc:
                raise IntervalDomainError(f"{exc}, in the derivative of {dynamics.field(i)} by {names[k]}") from None
            acc = acc + (J - M[i, k]) * delta[k]
        out[i] = float(acc.mag)
    return out


def _sampled_remainder(dynamics: Dynamics, M: Matrix, z_star: Vector, Z: list[Interval]) -> Vector:
    """The mean-value remainder of the sampled map over Z, with its Jacobian enclosed by the
    variational equation (bounds/flow.py) instead of the symbolic derivative."""
    _, W = flow_enclosure(dynamics, Z, dynamics.dt)
    delta = [Zk - point(zk) for Zk, zk in zip(Z, z_star)]
    out = np.empty(dynamics.n)
    for i, row in enumerate(W):
        acc = point(0.0)
        for k, Wik in enumerate(row):
            acc = acc + (Wik - M[i, k]) * delta[k]
        out[i] = float(acc.mag)
    return out


def _continuous_refusal(dynamics: Dynamics, problem: Problem) -> str | None:
    """Why a continuous-time plant cannot be certified here, or None."""
    plant = problem.plant
    if np.any(plant.B_w) or (plant.has_uncertainty and np.any(plant.B_d)):
        # With the attack (or d) held inside the flow, the sampled map depends on it nonlinearly.
        return (
            "continuous-time dynamics with an attack or uncertainty on the state (B_w, B_d): the sampled "
            "map is enclosed for attacks on the measurement only"
        )
    if any(re.search(r"\babs\s*\(", text) for text in dynamics.texts):
        return "continuous-time dynamics with abs(): the flow is not differentiable, its Jacobian is not enclosed"
    return None


def _up(v: Vector) -> Vector:
    return np.nextafter(v, np.inf)


def certify_nonlinear(problem: Problem, loop: NonlinearLoop, method, name: str) -> Certificate:
    """The certificate of `method` (a METHODS entry: (problem, setup) -> Certificate) for the
    nonlinear plant: the remainder's fixed point (module docstring). Certified only when the
    remainder bound over the certified set is within the bound the certificate assumed."""
    if loop.refusal is not None:
        eq = loop.setup.equilibrium if loop.setup is not None else _fallback_equilibrium(problem)
        return answers(name, problem, eq, K=None, rho=None)(
            INCONCLUSIVE, loop.refusal, 0, extras={"plant": "nonlinear"}
        )
    nl_problem = loop.problem(problem)
    eq0 = loop.setup.equilibrium
    x_star, u_star = eq0.x_star, eq0.u_star
    z_star = np.concatenate([x_star, u_star])
    M = np.hstack([loop.plant.A, loop.plant.B])
    r_bar = np.zeros(loop.plant.n)
    base = {"plant": "nonlinear", "x_star_linear": loop.x_star_linear}
    cert = None
    for k in range(1, MAX_ROUNDS + 1):
        eq = replace(eq0, r_bound=_up(eq0.r_bound + r_bar))
        cert = method(nl_problem, replace(loop.setup, equilibrium=eq))
        info = {**base, "remainder_bar": r_bar.copy(), "remainder_rounds": k}
        if cert.status != CERTIFIED:
            return replace(cert, extras={**cert.extras, **info})
        xi = _up(cert.x_bar - np.abs(x_star))
        u_bar = cert.u_bar
        # The box must hold z* (the mean-value segments start there): it does, and min/max say so.
        lo = np.minimum(np.concatenate([np.nextafter(x_star - xi, -np.inf), -u_bar]), z_star)
        hi = np.maximum(np.concatenate([_up(x_star + xi), u_bar]), z_star)
        try:
            need = remainder_bound(loop.dynamics, M, z_star, lo, hi)
        except IntervalOverflow:
            need = np.full(loop.plant.n, np.inf)
        except IntervalDomainError as exc:
            return replace(
                cert,
                status=INCONCLUSIVE,
                reason=f"the certified set leaves the domain of the dynamics ({exc})",
                extras={**cert.extras, **info},
            )
        info["remainder_needed"] = need
        if not (np.all(np.isfinite(need)) and np.all(need < DIVERGED)):
            reason = "the nonlinear remainder fixed point diverges (the remainder outgrows the set it must cover)"
            return replace(cert, status=INCONCLUSIVE, reason=reason, extras={**cert.extras, **info})
        if np.all(need <= r_bar):
            reason = f"{cert.reason}; nonlinear remainder covered (round {k})"
            return replace(cert, reason=reason, extras={**cert.extras, **info})
        r_bar = np.maximum(r_bar, need * (1.0 + GROWTH))
    return replace(
        cert,
        status=INCONCLUSIVE,
        reason=f"nonlinear remainder fixed point did not close in {MAX_ROUNDS} rounds",
        extras={**cert.extras, **base, "remainder_bar": r_bar},
    )


def _fallback_equilibrium(problem: Problem) -> Equilibrium:
    return find_equilibrium(problem.plant, problem.policy, problem.equilibrium)
