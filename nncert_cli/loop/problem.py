"""What is to be certified, and the shape of every answer: the core's inputs and outputs."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from nncert_cli.loop.equilibrium import Equilibrium
from nncert_cli.loop.initial import InitialSet
from nncert_cli.loop.plant import Plant
from nncert_cli.policy.network import Policy
from nncert_cli.types import Matrix, Vector

CERTIFIED = "certified"
NOT_CERTIFIED = "not_certified"
INCONCLUSIVE = "inconclusive"


@dataclass(frozen=True)
class Limits:
    """|x| <= x, |y| <= y, |u| <= u elementwise, in physical units; inf where unconstrained."""

    x: Vector
    y: Vector
    u: Vector

    @staticmethod
    def none(plant: Plant) -> Limits:
        return Limits(np.full(plant.n, np.inf), np.full(plant.p, np.inf), np.full(plant.m, np.inf))


@dataclass(frozen=True)
class Problem:
    """A closed loop to certify: plant, policy, limits and the attack level (physical units)."""

    plant: Plant
    policy: Policy
    limits: Limits
    w_inf: float
    K_d: Matrix | None = None  # default linear part; None: the Jacobian of pi at the equilibrium
    max_iter: int = 200
    eps: float = 1e-6
    equilibrium: str = "auto"  # 'auto' (Newton) or 'zero'
    initial: InitialSet | None = None  # where x[0] may lie; None: at the equilibrium x*
    # Per-channel attack bounds: |w_j| <= w_inf * w_dir[j] + w_fixed[j]. w_dir (default all 1)
    # scales the attack level per channel (its unit), w_fixed is a sensor-noise bound that the
    # attack level does not scale. Both None: |w_j| <= w_inf on every channel.
    w_dir: Vector | None = None
    w_fixed: Vector | None = None

    @property
    def w_bar(self) -> Vector:
        """(q,) the bound of |w[t]| per channel, physical units."""
        q = self.plant.q
        if self.w_dir is None and self.w_fixed is None:
            return np.full(q, self.w_inf)
        w_dir = np.ones(q) if self.w_dir is None else self.w_dir
        w_fixed = np.zeros(q) if self.w_fixed is None else self.w_fixed
        return self.w_inf * w_dir + w_fixed


@dataclass(frozen=True)
class Certificate:
    """The answer of one certification method. Bounds are absolute and physical:
    |x[t]| <= x_bar, |y[t]| <= y_bar, |u[t]| <= u_bar for all t when status is 'certified'.

    The deviation bounds xi_bar (state), e_bar (measurement, the box the network was certified
    on), a_bar, and u0_bar (residual policy) belong to the last iterate together with K.
    """

    method: str
    status: str
    reason: str
    w_inf: float
    iterations: int
    x_bar: Vector
    y_bar: Vector
    u_bar: Vector
    K: Matrix | None
    rho: float | None
    equilibrium: Equilibrium
    u0_bar: Vector | None = None
    e_bar: Vector | None = None
    a_bar: Vector | None = None
    horizon: int | None = None
    extras: dict = field(default_factory=dict)
    sound: bool = True  # False for a method whose claim is not a proof (Lemma 1, sampled gain)

    @property
    def claims(self) -> bool:
        """The method says 'certified' (a proof only when `sound`)."""
        return self.status == CERTIFIED

    @property
    def certified(self) -> bool:
        """A proof: the method says 'certified' and is sound."""
        return self.claims and self.sound


def first_violation(limits: Limits, x_bar: Vector, y_bar: Vector, u_bar: Vector) -> str | None:
    """'x[2] bound exceeds its limit by 6.5%' for the first violated limit, or None. The excess
    is relative (bound / limit - 1), so it reads the same in every unit."""
    for name, bound, limit in (("x", x_bar, limits.x), ("y", y_bar, limits.y), ("u", u_bar, limits.u)):
        over = np.nonzero(~(bound <= limit))[0]
        if over.size:
            i = int(over[0])
            b, lim = float(bound[i]), float(limit[i])
            if not np.isfinite(b):
                return f"{name}[{i}] bound exceeds its limit (bound not finite)"
            if lim > 0:
                return f"{name}[{i}] bound exceeds its limit by {100.0 * (b / lim - 1.0):.3g}%"
            return f"{name}[{i}] bound exceeds its limit ({b:.4g} against {lim:g})"
    return None


def answers(
    method: str, problem: Problem, equilibrium: Equilibrium, *, sound: bool = True, **defaults
) -> Callable[..., Certificate]:
    """result(status, reason, iterations, **fields) -> Certificate, for one run of `method`.

    Fields a result does not give are `defaults` (K, rho, extras), else NaN bounds: no bound
    holds. `extras` given to a result are merged over the default ones.
    """
    plant = problem.plant
    nan = {"x_bar": np.full(plant.n, np.nan), "y_bar": np.full(plant.p, np.nan), "u_bar": np.full(plant.m, np.nan)}
    base_extras = defaults.pop("extras", {})

    def result(status: str, reason: str, iterations: int, **fields) -> Certificate:
        extras = {**base_extras, **fields.pop("extras", {})}
        return Certificate(
            method=method,
            status=status,
            reason=reason,
            w_inf=problem.w_inf,
            iterations=iterations,
            equilibrium=equilibrium,
            sound=sound,
            extras=extras,
            **{**nan, **defaults, **fields},
        )

    return result
