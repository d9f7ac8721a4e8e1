"""What is to be certified, and the shape of every answer: the core's inputs and outputs."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from nncert_cli.loop.equilibrium import Equilibrium
from nncert_cli.loop.initial import InitialSet
from nncert_cli.loop.plant import Plant
from nncert_cli.policy.network import Policy
from nncert_cli.types import Matrix, Vector

__all__ = [
    "CERTIFIED",
    "Certificate",
    "Combination",
    "combination_rows",
    "INCONCLUSIVE",
    "Limits",
    "NOT_CERTIFIED",
    "Problem",
    "answers",
    "first_violation",
]

CERTIFIED = "certified"
NOT_CERTIFIED = "not_certified"
INCONCLUSIVE = "inconclusive"


@dataclass(frozen=True)
class Combination:
    """A limit on a combination of the states and controls: lo <= row . x + u_row . u <= hi
    (physical units, absolute x and u at the same step t; -inf / inf where a side is free), e.g.
    a following gap D - 1.4 v >= 10, or a total thrust F_x + F_y <= 1. u_row None: the states
    only (sampled like a state, x[0..T]); with a control part it is sampled like u, t < T."""

    row: Vector  # (n,)
    lo: float
    hi: float
    name: str
    u_row: Vector | None = None  # (m,)

    @property
    def over_u(self) -> bool:
        """Whether the combination has a control part."""
        return self.u_row is not None and bool(np.any(self.u_row))


def combination_rows(combinations: tuple[Combination, ...], n: int, m: int) -> tuple[Matrix, Matrix]:
    """(R_x, R_u): the combinations' state rows (k, n) and control rows (k, m; zero where none)."""
    k = len(combinations)
    R_x = np.array([c.row for c in combinations], dtype=np.float64).reshape(k, n)
    R_u = np.array([c.u_row if c.u_row is not None else np.zeros(m) for c in combinations], dtype=np.float64)
    return R_x, R_u.reshape(k, m)


@dataclass(frozen=True)
class Limits:
    """lower <= x <= upper, elementwise for x, y and u, in physical units (absolute values).

    x, y, u are the upper sides; x_lo, y_lo, u_lo the lower ones (default -x, -y, -u: a limit
    |x_i| <= x_i, the symmetric case). inf / -inf where a side is unconstrained. z: limits on
    combinations of the states.
    """

    x: Vector
    y: Vector
    u: Vector
    x_lo: Vector | None = None
    y_lo: Vector | None = None
    u_lo: Vector | None = None
    z: tuple[Combination, ...] = ()

    def __post_init__(self) -> None:
        for s in SIGNALS:
            if getattr(self, f"{s}_lo") is None:
                object.__setattr__(self, f"{s}_lo", -np.asarray(getattr(self, s), dtype=np.float64))

    @staticmethod
    def none(plant: Plant) -> Limits:
        return Limits(np.full(plant.n, np.inf), np.full(plant.p, np.inf), np.full(plant.m, np.inf))

    def upper(self, signal: str) -> Vector:
        return getattr(self, signal)

    def lower(self, signal: str) -> Vector:
        return getattr(self, f"{signal}_lo")

    def symmetric(self, signal: str) -> np.ndarray:
        """(size,) True where the limit is |z_i| <= lim (or absent), False for an interval."""
        return self.lower(signal) == -self.upper(signal)

    def limited(self, signal: str) -> np.ndarray:
        """(size,) True where some side is finite."""
        return np.isfinite(self.lower(signal)) | np.isfinite(self.upper(signal))

    def with_symmetric(self, signal: str, index: int, value: float) -> Limits:
        """The same limits with |signal[index]| <= value (both sides)."""
        hi, lo = self.upper(signal).copy(), self.lower(signal).copy()
        hi[index], lo[index] = value, -value
        return replace(self, **{signal: hi, f"{signal}_lo": lo})


SIGNALS = ("x", "y", "u")
Sides = dict  # {'x': (lo, hi), 'y': ..., 'u': ..., 'z': (lo, hi)}: absolute per-side bounds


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
    equilibrium_start: Vector | None = None  # where Newton starts (physical x); None: 0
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
    sound: bool = True
    # Absolute per-side bounds {'x': (lo, hi), 'y', 'u', 'z': one entry per combination limit}:
    # lo <= x[t] <= hi for all t (what interval and combination limits are checked against).
    sides: Sides = field(default_factory=dict)  # False for a method whose claim is not a proof (Lemma 1, sampled gain)

    @property
    def claims(self) -> bool:
        """The method says 'certified' (a proof only when `sound`)."""
        return self.status == CERTIFIED

    @property
    def certified(self) -> bool:
        """A proof: the method says 'certified' and is sound."""
        return self.claims and self.sound


def first_violation(
    limits: Limits, x_bar: Vector, y_bar: Vector, u_bar: Vector, sides: Sides | None = None
) -> str | None:
    """'x[2] bound exceeds its limit by 6.5%' for the first violated limit, or None.

    A symmetric limit |z_i| <= lim is checked against the magnitude bound (x_bar, ...), with the
    excess relative (bound / limit - 1), so it reads the same in every unit. An interval limit
    and a combination are checked side by side against `sides` (absolute lo, hi per signal; the
    magnitude bound, -bar..bar, where no sides are given; a combination without sides has no
    bound and fails)."""
    sides = sides or {}
    for name, bar in (("x", x_bar), ("y", y_bar), ("u", u_bar)):
        limit, sym = limits.upper(name), limits.symmetric(name)
        lo_b, hi_b = sides.get(name, (-bar, bar))
        for i in range(limit.size):
            if sym[i]:
                b, lim = float(bar[i]), float(limit[i])
                if b <= lim:
                    continue
                if not np.isfinite(b):
                    return f"{name}[{i}] bound exceeds its limit (bound not finite)"
                if lim > 0:
                    return f"{name}[{i}] bound exceeds its limit by {100.0 * (b / lim - 1.0):.3g}%"
                return f"{name}[{i}] bound exceeds its limit ({b:.4g} against {lim:g})"
            found = _side_violation(f"{name}[{i}]", lo_b[i], hi_b[i], limits.lower(name)[i], limit[i])
            if found:
                return found
    z_lo, z_hi = sides.get("z", (np.full(len(limits.z), -np.inf), np.full(len(limits.z), np.inf)))
    for k, comb in enumerate(limits.z):
        found = _side_violation(comb.name, z_lo[k], z_hi[k], comb.lo, comb.hi)
        if found:
            return found
    return None


def _side_violation(name: str, lo_b: float, hi_b: float, lo: float, hi: float) -> str | None:
    """The message for an interval limit lo..hi that the bounds lo_b..hi_b leave, or None."""
    if not lo_b >= lo:
        what = "not finite" if not np.isfinite(lo_b) else f"{lo_b:.6g}"
        return f"{name} lower bound {what} is below its limit {lo:g}"
    if not hi_b <= hi:
        what = "not finite" if not np.isfinite(hi_b) else f"{hi_b:.6g}"
        return f"{name} upper bound {what} is above its limit {hi:g}"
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
