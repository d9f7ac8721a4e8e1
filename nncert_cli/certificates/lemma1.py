"""The Lipschitz baseline (Lemma 1, Section 3.1) in its general form, around K0 = K_d.

The residual policy u0 = pi~(e) - K0 e has an l_inf -> l_inf gain gamma_pi over ||e|| <= y_inf.
Two ways to get it:
  'certified': an upper bound from interval bounds on the network's Jacobian over the box;
  'sampled':   the paper's choice, the largest Jacobian gain at sampled points: a LOWER bound,
               so the resulting "certificate" is reported with sound = False.
With the equilibrium shift, the constant residual r and the offset a* of the uncertainty input
enter as constant inputs, bounded like w (they vanish when pi(0) = 0 and x* = 0).
"""

from __future__ import annotations

import numpy as np

from nncert_cli.bounds.crown import jacobian_bounds
from nncert_cli.certificates.alg1 import limit_sides
from nncert_cli.loop.problem import (
    CERTIFIED,
    INCONCLUSIVE,
    NOT_CERTIFIED,
    Certificate,
    Problem,
    answers,
    first_violation,
)
from nncert_cli.loop.setup import Setup, no_stabilising_k, prepare
from nncert_cli.loop.transfer import TailBoundError, loop_response, outward
from nncert_cli.types import Matrix

GAMMA_KINDS = ("certified", "sampled")
N_SAMPLES = 2000


def residual_gain(setup: Setup, K0: Matrix, y_inf: float, kind: str = "certified", seed: int = 0) -> float:
    """gamma_pi: the l_inf gain of pi~(e) - K0 e over ||e||_inf <= y_inf (see module doc)."""
    pi = setup.pi_tilde
    p = pi.n_in
    if kind == "certified":
        J_lo, J_hi = jacobian_bounds(pi.network, np.zeros((1, p)), np.full((1, p), y_inf))
        dev = np.maximum(np.abs(J_lo[0] - K0), np.abs(J_hi[0] - K0))
        return float(outward(dev.sum(axis=1)).max())
    rng = np.random.default_rng(seed)
    points = np.vstack([np.zeros((1, p)), rng.uniform(-y_inf, y_inf, size=(N_SAMPLES, p))])
    return float(np.abs(pi.jacobian(points) - K0).sum(axis=2).max())


@np.errstate(over="ignore", invalid="ignore")  # overflow is caught as a non-finite bound or gain
def lemma1(problem: Problem, *, gamma: str = "certified", setup: Setup | None = None, seed: int = 0) -> Certificate:
    """Lemma 1 with the search over y_inf (a fixed-point iteration like Algorithm 1's)."""
    if gamma not in GAMMA_KINDS:
        raise ValueError(f"gamma kind must be one of {GAMMA_KINDS}")
    plant = problem.plant
    setup = setup or prepare(problem)
    eq = setup.equilibrium
    K0 = setup.K_d
    result = answers(
        "lemma1", problem, eq, sound=gamma == "certified", K=K0, rho=setup.rho_d, extras={"gamma_kind": gamma}
    )

    if not problem.policy.is_lipschitz:
        return result(INCONCLUSIVE, "policy not Lipschitz", 0)
    if setup.x0_dev is not None:
        return result(INCONCLUSIVE, "lemma1 takes no initial set (use alg1 or support)", 0)
    if not setup.rho_d < 1.0:
        return result(INCONCLUSIVE, no_stabilising_k(setup), 0)
    try:
        resp = loop_response(plant, K0)
    except TailBoundError as exc:
        return result(INCONCLUSIVE, f"tail bound could not be established ({exc})", 0)

    norm = resp.l1_norm
    # Lemma 1 speaks of ||w||_inf: the largest per-channel bound (noise channels included).
    w_inf = float(problem.w_bar.max()) if plant.q else problem.w_inf
    gamma_D = float(plant.Gamma.sum(axis=1).max()) if plant.Gamma.size else 0.0
    beta1 = gamma_D * norm("a", "d")
    if not beta1 < 1.0:
        return result(INCONCLUSIVE, "beta1 >= 1 (uncertainty loop gain)", 0, extras={"beta1": beta1})
    r_inf = float(eq.r_bound.max())
    a_star = float(eq.a_bound.max()) if eq.a_star.size else 0.0
    through_d = gamma_D / (1.0 - beta1) * norm("y", "d")
    # Constant part of ||e||: the attack, the residual r and the uncertainty offset gamma_D ||a*||.
    c = (
        (norm("y", "w") + through_d * norm("a", "w")) * w_inf
        + (norm("y", "r") + through_d * norm("a", "r")) * r_inf
        + (norm("y", "d") + through_d * norm("a", "d")) * gamma_D * a_star
    )
    c = float(outward(np.array(c)))
    loop_gain = norm("y", "u0") + through_d * norm("a", "u0")

    y_inf = c
    for k in range(1, problem.max_iter + 1):
        g = residual_gain(setup, K0, y_inf, gamma, seed)
        beta2 = g * loop_gain
        info = {"gamma_pi": g, "y_inf": y_inf, "beta1": beta1, "beta2": beta2}
        if not beta2 < 1.0:
            return result(NOT_CERTIFIED, "beta2 >= 1 (small-gain condition fails)", k, extras=info)
        # ||u0|| <= gamma_pi ||e|| + float_err: the policy that runs is float64 (as in bounds.py).
        float_err = float(2.0 * setup.pi_tilde.float_error(np.full((1, plant.p), y_inf)).max())
        needed = float(outward(np.array((c + loop_gain * float_err) / (1.0 - beta2))))
        bounds = _bounds(problem, resp, eq, K0, w_inf, g * y_inf + float_err, y_inf, gamma_D, a_star, norm, beta1)
        info["y_inf"] = y_inf
        sides = bounds[3]
        bounds = bounds[:3]
        violation = first_violation(problem.limits, *bounds, sides)  # type: ignore[call-arg]  # *bounds: x, y, u
        if violation is not None:
            return result(
                NOT_CERTIFIED, violation, k, x_bar=bounds[0], y_bar=bounds[1], u_bar=bounds[2], sides=sides, extras=info
            )
        if needed <= y_inf:
            return result(
                CERTIFIED,
                "small-gain conditions hold",
                k,
                x_bar=bounds[0],
                y_bar=bounds[1],
                u_bar=bounds[2],
                horizon=resp.T,
                sides=sides,
                extras=info,
            )
        y_inf = (1.0 + problem.eps) * needed
    return result(INCONCLUSIVE, f"iteration limit ({problem.max_iter}) reached", problem.max_iter)


def _bounds(problem, resp, eq, K0, w_inf, u0_inf, y_inf, gamma_D, a_star, norm, beta1):
    """Absolute x, y, u bounds implied by ||e|| <= y_inf, ||u0|| <= u0_inf, and their sides."""
    a_inf = (
        (
            norm("a", "w") * w_inf
            + norm("a", "u0") * u0_inf
            + norm("a", "r") * float(eq.r_bound.max())
            + norm("a", "d") * gamma_D * a_star
        )
        / (1.0 - beta1)
        if resp.block("a", "d").size
        else 0.0
    )
    d_inf = gamma_D * (a_star + a_inf)
    q, m, nd, n = (resp.block("x", s).shape[1] for s in ("w", "u0", "d", "r"))
    xi = (
        resp.block("x", "w") @ np.full(q, w_inf)
        + resp.block("x", "u0") @ np.full(m, u0_inf)
        + resp.block("x", "d") @ np.full(nd, d_inf)
        + resp.block("x", "r") @ eq.r_bound
    )
    x_bar = outward(np.abs(eq.x_star) + xi)
    y_bar = outward(eq.y_bound + y_inf)
    u_reach = outward(np.abs(K0).sum(axis=1) * y_inf + u0_inf)
    u_bar = outward(np.abs(eq.u_star) + u_reach)
    p = eq.y_star.size
    sides = limit_sides(problem, eq, outward(xi), np.full(p, y_inf), eq.u_star - u_reach, eq.u_star + u_reach)
    return x_bar, y_bar, u_bar, sides
