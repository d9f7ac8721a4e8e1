"""Algorithm 1 (Section 4.1): a positively invariant box for the closed loop, by fixed-point
iteration between the network certificate (CROWN) and the closed-loop transfer matrices.

Everything runs in deviation coordinates around the nominal equilibrium x* (docs/method.md); the
reported bounds are absolute: |x| <= |x*| + xi_bar. Only a passed invariance check, with all
bounds finite and rounded outward, ever gives status 'certified'.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import numpy as np

from nncert_cli.bounds.crown import crown
from nncert_cli.loop.initial import FreeResponse, free_response
from nncert_cli.loop.problem import (
    INCONCLUSIVE,
    Certificate,
    Problem,
    answers,
)
from nncert_cli.loop.setup import Setup, deviation_bounds, limit_sides, no_stabilising_k, prepare, verdict
from nncert_cli.loop.transfer import (
    LoopResponse,
    TailBoundError,
    closed_loop_matrix,
    loop_response,
    outward,
    spectral_radius,
)
from nncert_cli.types import Matrix, Vector


@dataclass(frozen=True)
class NetworkCertificate:
    """NN-CERTIFICATION of Algorithm 1 over |e| <= e_ref (deviation coordinates)."""

    K: Matrix
    u0_bar: Vector  # bounds |pi~(e) - K e|
    u_lower: Vector  # bounds on the absolute control u = u* + pi~(e)
    u_upper: Vector


def certify_network(
    problem: Problem, setup: Setup, e_ref: Vector, K: Matrix | None = None
) -> NetworkCertificate | None:
    """CROWN over the box; K = (K_L + K_U)/2 when it stabilises the loop, else K_d (docs/method.md).

    A fixed K may be given (K search). None when no stabilising K is available.
    """
    lb = crown(setup.pi_tilde, np.zeros((1, e_ref.size)), e_ref[None])
    K_L, b_L, K_U, b_U = lb.K_L[0], lb.b_L[0], lb.K_U[0], lb.b_U[0]
    if K is None:
        K = (K_L + K_U) / 2.0
        if not spectral_radius(closed_loop_matrix(problem.plant, K)) < 1.0:
            if not setup.rho_d < 1.0:
                return None
            K = setup.K_d
    u0_linear = np.maximum(np.abs(K_U - K) @ e_ref + b_U, np.abs(K_L - K) @ e_ref - b_L)
    # |pi~(e) - K e| <= |pi~(e)| + |K| e_ref as well: tighter where the output saturates.
    u0_range = np.maximum(np.abs(lb.lower[0]), np.abs(lb.upper[0])) + np.abs(K) @ e_ref
    u0_bar = outward(np.minimum(u0_linear, u0_range))
    u_star = setup.equilibrium.u_star
    return NetworkCertificate(K=K, u0_bar=u0_bar, u_lower=u_star + lb.lower[0], u_upper=u_star + lb.upper[0])


class ResponseCache:
    """Transfer matrices per K: K changes between iterations, but often repeats."""

    def __init__(self, problem: Problem):
        self.plant = problem.plant
        self._cache: dict[bytes, LoopResponse] = {}
        self._free: dict[bytes, FreeResponse] = {}

    def __call__(self, K: Matrix) -> LoopResponse:
        key = K.tobytes()
        if key not in self._cache:
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[key] = loop_response(self.plant, K)
        return self._cache[key]

    def free(self, K: Matrix, setup: Setup) -> FreeResponse | None:
        """The initial set's free response around K (None without an initial set)."""
        if setup.x0_dev is None:
            return None
        key = K.tobytes()
        if key not in self._free:
            if len(self._free) > 64:
                self._free.clear()
            resp = self(K)
            self._free[key] = free_response(resp.A_cl, resp.C_all, *setup.x0_dev, dA=resp.dA, dC=resp.dC)
        return self._free[key]


@np.errstate(over="ignore", invalid="ignore")  # overflow is caught below as "bound not finite"
def algorithm1(problem: Problem, *, K: Matrix | None = None, setup: Setup | None = None) -> Certificate:
    """Algorithm 1 with the sound tail bound and outward rounding. K fixes the linear part."""
    plant = problem.plant
    setup = setup or prepare(problem)
    eq = setup.equilibrium
    w_bar = problem.w_bar
    r_abs = eq.r_bound
    e_ref = np.zeros(plant.p)
    a_ref = np.zeros(plant.na)
    responses = ResponseCache(problem)

    result = answers("alg1", problem, eq)

    last = None
    for k in range(1, problem.max_iter + 1):
        net = certify_network(problem, setup, e_ref, K)
        if net is None:
            return result(
                INCONCLUSIVE,
                no_stabilising_k(setup),
                k,
                K=setup.K_d,
                rho=setup.rho_d,
            )
        try:
            resp = responses(net.K)
            free = responses.free(net.K, setup)
        except TailBoundError as exc:
            return result(
                INCONCLUSIVE,
                f"tail bound could not be established ({exc})",
                k,
                K=net.K,
                rho=spectral_radius(closed_loop_matrix(plant, net.K)),
            )
        d_bar = plant.Gamma @ (eq.a_bound + a_ref)
        xi_bar, e_bar, a_bar = deviation_bounds(resp, w_bar, net.u0_bar, d_bar, r_abs, free)
        x_bar = outward(np.abs(eq.x_star) + xi_bar)
        y_bar = outward(eq.y_bound + e_bar)
        u_bar = outward(np.maximum(np.abs(net.u_lower), np.abs(net.u_upper)))
        last = dict(
            x_bar=x_bar,
            y_bar=y_bar,
            u_bar=u_bar,
            K=net.K,
            rho=spectral_radius(resp.A_cl),
            u0_bar=net.u0_bar,
            e_bar=e_ref.copy(),
            a_bar=a_ref.copy(),
            horizon=resp.T,
            sides=limit_sides(problem, eq, xi_bar, e_bar, net.u_lower, net.u_upper),
        )
        done = verdict(
            problem,
            last,
            (xi_bar, e_bar, a_bar, net.u0_bar),
            np.all(e_bar <= e_ref) and np.all(a_bar <= a_ref),
            "invariant box found",
        )
        if done is not None:
            return result(*done, k, **last)
        e_ref = (1.0 + problem.eps) * e_bar
        a_ref = (1.0 + problem.eps) * a_bar
    # (max_iter >= 1: the loop ran and set `last`)
    return result(INCONCLUSIVE, f"iteration limit ({problem.max_iter}) reached", problem.max_iter, **cast(dict, last))
