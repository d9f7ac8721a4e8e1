"""The nominal closed-loop equilibrium x* = A x* + B pi(C x*) + c (docs/method.md, "The loop"),
c the plant's offset (zero unless the model has one).

A trained policy rarely has pi(0) = 0, so the loop rests at x* != 0 and nncert certifies the
deviations xi = x - x*. Soundness does not need x* exact: the residual r = A x* + B pi(C x*) + c - x*
enters the deviation dynamics as a constant input and is bounded like any other.

x* is a float vector, exact by definition; y*, r and a* are computed from it in float, so each
comes with a bound that holds for the exact value (the standard model, |fl(a.b) - a.b| <=
k eps |a|.|b| with k above the number of roundings): `y_error`, `r_bound`, `a_bound`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import numpy as np

from nncert_cli.loop.plant import Plant
from nncert_cli.policy.network import Policy
from nncert_cli.types import Vector

__all__ = ["Equilibrium", "NEWTON_STEPS", "find_equilibrium"]

NEWTON_STEPS = 60


@dataclass(frozen=True)
class Equilibrium:
    x_star: Vector  # n
    y_star: Vector  # p, = C x*
    u_star: Vector  # m, = pi(y*)
    a_star: Vector  # na, = C_a x* + D_au u*
    residual: Vector  # n, = A x* + B u* + c - x*
    converged: bool
    y_error: Vector  # p: |C x* - y_star|, exact against float
    r_bound: Vector  # n: >= |A x* + B u* + c - x*| in exact arithmetic
    a_bound: Vector  # na: >= |C_a x* + D_au u*| in exact arithmetic

    @property
    def y_bound(self) -> Vector:
        """>= |C x*| in exact arithmetic."""
        return _up(np.abs(self.y_star) + self.y_error)


def find_equilibrium(plant: Plant, policy: Policy, mode: str = "auto", start: Vector | None = None) -> Equilibrium:
    """Newton from `start` (default 0) on F(x) = A x + B pi_c(C x) + c - x, with pi_c the
    continuous part of pi. A start near x* matters where the policy saturates at 0 (a plant
    written in absolute coordinates, its rest point far from the origin: no slope to follow).

    mode 'zero' skips the search (x* = 0, the paper's setting); a failed search falls back to
    the start (x* = 0 without one), which stays sound because the residual is carried along.
    """
    x0 = np.zeros(plant.n) if start is None else np.asarray(start, dtype=np.float64)
    x = np.zeros(plant.n)
    converged = mode == "zero"
    if mode == "auto":
        x, converged = _newton(plant, policy, x0)
        if not converged:
            x = x0
    return _at(plant, policy, x, converged)


def _newton(plant: Plant, policy: Policy, x0: Vector) -> tuple[Vector, bool]:
    x = x0.copy()
    eye = np.eye(plant.n)
    best, best_norm = x, _residual_norm(plant, policy, x)
    for _ in range(NEWTON_STEPS):
        F = plant.A @ x + plant.B @ policy.continuous(plant.C @ x) + plant.offset - x
        J = plant.A + plant.B @ policy.jacobian(plant.C @ x) @ plant.C - eye
        try:
            dx = np.linalg.solve(J, -F)
        except np.linalg.LinAlgError:
            return best, False
        if not np.all(np.isfinite(dx)):
            return best, False
        x = x + dx
        norm = _residual_norm(plant, policy, x)
        if norm < best_norm:
            best, best_norm = x, norm
        if norm <= 1e-13 * (1.0 + np.abs(x).max()):
            return x, True
    return best, False


def _residual_norm(plant: Plant, policy: Policy, x: Vector) -> float:
    return float(np.abs(plant.A @ x + plant.B @ policy.continuous(plant.C @ x) + plant.offset - x).max())


def _at(plant: Plant, policy: Policy, x: Vector, converged: bool) -> Equilibrium:
    y = plant.C @ x
    u = policy(y)
    a = plant.C_a @ x + plant.D_au @ u
    c = cast(Vector, plant.offset)
    r = plant.A @ x + plant.B @ u + c - x
    ax, au = np.abs(x), np.abs(u)
    n, m = plant.n, plant.m
    return Equilibrium(
        x_star=x,
        y_star=y,
        u_star=u,
        a_star=a,
        residual=r,
        converged=converged,
        y_error=_up((n + 2) * EPS * (np.abs(plant.C) @ ax)),
        r_bound=_up(np.abs(r) + (n + m + 4) * EPS * (np.abs(plant.A) @ ax + np.abs(plant.B) @ au + np.abs(c) + ax)),
        a_bound=_up(np.abs(a) + (n + m + 2) * EPS * (np.abs(plant.C_a) @ ax + np.abs(plant.D_au) @ au)),
    )


EPS = np.finfo(np.float64).eps


def _up(v: Vector) -> Vector:
    """v, a few ulps larger: the bound's own float evaluation rounds the right way."""
    return v * (1.0 + 8.0 * EPS)
