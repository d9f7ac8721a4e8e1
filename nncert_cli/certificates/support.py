"""The support-function certificate (docs/method.md, "Methods"): Algorithm 1 without the box.

With K fixed, every reachable deviation e = y - y* lies in
    Y = sum_t Phi_ew[t] W + sum_t Phi_eu0[t] U0 + sum_t Phi_ed[t] D + sum_t Phi_er[t] {r},
W, U0, D the boxes of w, u0, d. Its support function is exact and cheap:
    h_Y(L) = sum_t |L Phi_e.[t]| [w_bar; u0_bar; d_bar; |r|]    (+ the sound tail bound)
CROWN meets its input set only through such maxima, so it runs over Y itself. The iteration is
on u0_bar: if |u0| <= u0_bar in the past keeps e in Y, and CROWN over Y gives |u0| <= u0_new
<= u0_bar, the assumption holds for ever (induction, as for Algorithm 1's box). Y is contained
in the box of its coordinate bounds, so this is never looser than the box in any direction.
"""

from __future__ import annotations

import numpy as np

from nncert_cli.bounds.crown import SupportSet, crown_over
from nncert_cli.certificates.alg1 import limit_sides
from nncert_cli.loop.initial import FreeResponse, free_response
from nncert_cli.loop.problem import CERTIFIED, INCONCLUSIVE, NOT_CERTIFIED, Certificate, Problem, answers
from nncert_cli.loop.setup import Setup, deviation_bounds, no_stabilising_k, prepare, verdict
from nncert_cli.loop.transfer import (
    ADD_UP,
    ERR_SELF,
    LoopResponse,
    TailBoundError,
    closed_loop_matrix,
    gamma,
    loop_response,
    outward,
    spectral_radius,
)
from nncert_cli.types import Matrix, Vector

__all__ = ["measurement_support"]

DESCENT_MAX = 8  # steps down from a proof found after an extrapolated jump
# Aitken's step up to this contraction: a CROWN pass is cheap, so an overshoot (caught by the
# limits or stepped down from) costs little, and near the edge the contraction is close to 1.
RATIO_MAX = 0.999


def measurement_support(resp: LoopResponse, bounds: Vector, free: FreeResponse | None = None):
    """h_Y for the set of deviations e driven by inputs bounded by `bounds` ([w; u0; d; r]), plus
    the support of the initial set's free response {C A^t xi0} (a union over t) when given."""
    return output_support(resp, "y", bounds, free)


def state_support(resp: LoopResponse, bounds: Vector, free: FreeResponse | None = None):
    """h_Xi, the support function of the set of state deviations xi = x - x* (the same sum over
    the state outputs): exact bounds of combinations row . xi, for limits on them."""
    return output_support(resp, "x", bounds, free)


def output_support(resp: LoopResponse, out: str, bounds: Vector, free: FreeResponse | None = None):
    """h(L) = sum_t |L Phi_out,.[t]| bounds (+ the tail bound, + the free response's support) for
    rows L over the outputs `out` ('y' or 'x'); symmetric, h(-L) = h(L)."""
    o = resp.out_slices[out]
    H, H_err = resp.output_impulse(out)
    D, C = resp.D[o], resp.C_all[o]
    # Float error, bounded (transfer.py's docstring): H's own error (H_err), the products with L
    # (gamma_p |L| |M|) and the sum of T nonnegative terms (gamma_T).
    H_abs = np.abs(H).sum(axis=0)
    g_p, g_T = gamma(max(C.shape[0], 1)), gamma(H.shape[0] + 1)
    absD, absC = np.abs(D), np.abs(C)

    def h(L: np.ndarray) -> np.ndarray:
        absL = np.abs(L)
        head = np.abs(L @ D) + np.abs(np.matmul(L, H)).sum(axis=0)
        err = absL @ H_err + g_p * (absL @ (absD + H_abs)) + g_T * head
        LC = np.abs(L @ C) + g_p * (absL @ absC)
        forced = outward(((head + err * ERR_SELF) * ADD_UP + LC @ resp.tail_factor) @ bounds)
        return forced if free is None else outward(forced + free.support(L, o))

    return h


@np.errstate(over="ignore", invalid="ignore")  # overflow is caught below as "bound not finite"
def support_certificate(problem: Problem, *, K: Matrix | None = None, setup: Setup | None = None) -> Certificate:
    plant = problem.plant
    setup = setup or prepare(problem)
    eq = setup.equilibrium
    K = setup.K_d if K is None else K
    result = answers("support", problem, eq, K=K, rho=spectral_radius(closed_loop_matrix(plant, K)))

    if not spectral_radius(closed_loop_matrix(plant, K)) < 1.0:
        return result(INCONCLUSIVE, no_stabilising_k(setup), 0)
    try:
        resp = loop_response(plant, K)
        free = None
        if setup.x0_dev is not None:
            free = free_response(resp.A_cl, resp.C_all, *setup.x0_dev, dA=resp.dA, dC=resp.dC)
    except TailBoundError as exc:
        return result(INCONCLUSIVE, f"tail bound could not be established ({exc})", 0)

    w_bar = problem.w_bar
    r_abs = eq.r_bound

    def check(u0_bar: Vector, a_ref: Vector):
        """The candidate's verdict: (done, bounds, u0_new, a_bar); u0_new bounds the residual
        over Y(u0_bar), a_bar the uncertainty input."""
        d_bar = plant.Gamma @ (eq.a_bound + a_ref)
        h = measurement_support(resp, np.concatenate([w_bar, u0_bar, d_bar, r_abs]), free)
        lb = crown_over(setup.pi_tilde, SupportSet(h, plant.p))
        K_L, b_L, K_U, b_U = lb.K_L[0], lb.b_L[0], lb.K_U[0], lb.b_U[0]
        u0_linear = np.maximum(h(K_U - K) + b_U, h(K_L - K) - b_L)
        u0_range = np.maximum(np.abs(lb.lower[0]), np.abs(lb.upper[0])) + h(K)
        u0_new = outward(np.minimum(u0_linear, u0_range))
        xi_bar, e_bar, a_bar = deviation_bounds(resp, w_bar, u0_bar, d_bar, r_abs, free)
        x_bar = outward(np.abs(eq.x_star) + xi_bar)
        y_bar = outward(eq.y_bound + e_bar)
        u_lower, u_upper = eq.u_star + lb.lower[0], eq.u_star + lb.upper[0]
        u_bar = outward(np.maximum(np.abs(u_lower), np.abs(u_upper)))
        inputs = np.concatenate([w_bar, u0_bar, d_bar, r_abs])
        h_x = None if not problem.limits.z else state_support(resp, inputs, free)
        bounds = dict(
            x_bar=x_bar,
            y_bar=y_bar,
            u_bar=u_bar,
            u0_bar=u0_bar.copy(),
            e_bar=e_bar,
            a_bar=a_ref.copy(),
            horizon=resp.T,
            sides=limit_sides(problem, eq, xi_bar, e_bar, u_lower, u_upper, h_x),
        )
        done = verdict(
            problem,
            bounds,
            (u0_new, xi_bar, e_bar, a_bar),
            np.all(u0_new <= u0_bar) and np.all(a_bar <= a_ref),
            "invariant support set found",
        )
        return done, bounds, u0_new, a_bar

    # The iteration u0_bar <- (1 + eps) u0_new creeps where it converges slowly (near the edge,
    # the contraction is close to 1): Aitken's step jumps ahead (any candidate that proves
    # invariant is a proof). A jump into a limit goes back to where it jumped from, and later
    # jumps go at most a quarter as far; a limit met later, after earlier jumps, goes back to
    # before the first and on without jumps: a "not certified" is always the plain iteration's.
    # A proof after a jump steps down while the smaller candidates still prove (it may overshoot).
    m = plant.m
    u0_bar, a_ref = np.zeros(m), np.zeros(plant.na)
    # anchor: the history's length when the last jump was taken (None: none since the last
    # return); first: when the first was taken (None: none, or jumps are off).
    history, anchor, first, reach, last = [], None, None, np.inf, {}
    for k in range(1, problem.max_iter + 1):
        done, last, u0_new, a_bar = check(u0_bar, a_ref)
        if done is not None and done[0] == NOT_CERTIFIED and (anchor is not None or first is not None):
            if anchor is not None:
                del history[anchor:]
                reach = _jump_length(history) / 4.0
            else:
                del history[first:]
                reach, first = 0.0, None
            z, anchor = history[-1], None
        elif done is not None and done[0] == CERTIFIED and (anchor is not None or first is not None):
            for _ in range(DESCENT_MAX):
                lower = check((1.0 + problem.eps) * u0_new, (1.0 + problem.eps) * a_bar)
                if lower[0] is None or lower[0][0] != CERTIFIED:
                    break
                done, last, u0_new, a_bar = lower
            return result(*done, k, **last)
        elif done is not None:
            return result(*done, k, **last)
        else:
            history.append(np.concatenate([u0_new, a_bar]))
            z = extrapolate(history, RATIO_MAX, reach)
            if np.any(z > history[-1]):
                anchor = len(history)
                first = anchor if first is None else first
        u0_bar = (1.0 + problem.eps) * z[:m]
        a_ref = (1.0 + problem.eps) * z[m:]
    return result(INCONCLUSIVE, f"iteration limit ({problem.max_iter}) reached", problem.max_iter, **last)


def extrapolate(history: list[Vector], ratio_max: float = 0.95, reach: float = np.inf) -> Vector:
    """Aitken's step on a slowly converging increasing sequence: the predicted limit when the
    last increments shrink geometrically (ratio s < ratio_max), else the last value; the step
    goes at most `reach` times the last increment. Only a guess for the next candidate; the
    candidate is then checked."""
    z = history[-1]
    if len(history) < 3:
        return z
    d1, d2 = history[-2] - history[-3], history[-1] - history[-2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(d1 > 0, d2 / d1, 0.0)
    ok = (d2 > 0) & (s > 0) & (s < ratio_max)
    return np.where(ok, z + d2 * np.minimum(np.where(ok, s / (1.0 - s), 0.0), reach), z)


def _jump_length(history: list[Vector]) -> float:
    """The multiple of the last increment that Aitken's step would go from `history` (0 if none)."""
    if len(history) < 3:
        return 0.0
    d1, d2 = history[-2] - history[-3], history[-1] - history[-2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where((d1 > 0) & (d2 > 0), d2 / d1, 0.0)
    s = np.clip(s, 0.0, RATIO_MAX)
    return float(np.max(s / (1.0 - s)))
