"""Outward-rounded interval arithmetic on float64 arrays, for enclosures that are proofs.

An `Interval` holds elementwise bounds lo <= hi (numpy arrays that broadcast). Every operation
returns an interval containing every exact real result for exact reals in its operands:

- + - * / and sqrt are correctly rounded in IEEE 754 (the error is at most half an ulp), so one
  step of np.nextafter outward from the rounded result encloses the exact one;
- sin, cos, tan, exp, log, tanh come from the platform's libm, which is accurate to a few ulps
  but not correctly rounded: their endpoints are widened by LIBM_ULPS ulps (checked against
  mpmath at high precision in the tests);
- sin and cos take their extremes at the interior points pi/2 + k pi; an interval that may
  contain one (decided with a margin larger than the error of the float test) takes +-1;
- tan, log, sqrt and division are only defined away from their poles and below-zero
  arguments: an interval reaching one raises `IntervalDomainError`, never a wrong bound.

A NaN anywhere (an infinite input times zero) also raises IntervalDomainError.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["LIBM_ULPS", "Interval", "IntervalDomainError", "IntervalOverflow", "point"]

LIBM_ULPS = 4  # widening of libm results, in ulps of the result (glibc's documented bound is <= 2)
_TWO_PI = 2.0 * np.pi
# Margin, relative to the magnitude of the argument, for "may this interval contain k pi/2":
# far above the error of the float test (a few eps), so a near miss counts as contained.
_PERIOD_MARGIN = 1e-12


class IntervalDomainError(ArithmeticError):
    """An operation's argument interval reaches outside its domain (a pole, a negative log)."""


class IntervalOverflow(IntervalDomainError):
    """A bound overflowed float64 and met 0 (inf * 0): the arguments are too large to bound."""


def _down(v):
    return np.nextafter(v, -np.inf)


def _up(v):
    return np.nextafter(v, np.inf)


def _widen_down(v, ulps: int = LIBM_ULPS):
    return v - ulps * np.spacing(np.abs(v))


def _widen_up(v, ulps: int = LIBM_ULPS):
    return v + ulps * np.spacing(np.abs(v))


@dataclass(frozen=True)
class Interval:
    """[lo, hi] elementwise; lo and hi are float64 arrays of one broadcast shape."""

    lo: np.ndarray
    hi: np.ndarray

    __array_ufunc__ = None  # numpy arrays and scalars defer to Interval's own (reflected) operators

    def __post_init__(self):
        lo = np.asarray(self.lo, dtype=np.float64)
        hi = np.asarray(self.hi, dtype=np.float64)
        if np.isnan(lo).any() or np.isnan(hi).any():  # min/max propagate NaN: this one check catches them
            raise IntervalOverflow("an interval bound is NaN (an infinite value met zero)")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    # ---------------------------------------------------------------- shape and helpers
    @property
    def mag(self) -> np.ndarray:
        """max |x| over the interval (exact)."""
        return np.maximum(np.abs(self.lo), np.abs(self.hi))

    def contains(self, v) -> np.ndarray:
        return (self.lo <= v) & (v <= self.hi)

    def __getitem__(self, key) -> Interval:
        return Interval(self.lo[key], self.hi[key])

    @staticmethod
    def of(value) -> Interval:
        """An Interval as is, a float as the degenerate interval [v, v]."""
        return value if isinstance(value, Interval) else point(value)

    # ---------------------------------------------------------------- field operations
    def __neg__(self) -> Interval:
        return Interval(-self.hi, -self.lo)

    def __add__(self, other) -> Interval:
        o = Interval.of(other)
        with np.errstate(over="ignore", invalid="ignore"):
            return Interval(_down(self.lo + o.lo), _up(self.hi + o.hi))

    __radd__ = __add__

    def __sub__(self, other) -> Interval:
        o = Interval.of(other)
        with np.errstate(over="ignore", invalid="ignore"):
            return Interval(_down(self.lo - o.hi), _up(self.hi - o.lo))

    def __rsub__(self, other) -> Interval:
        return Interval.of(other) - self

    def __mul__(self, other) -> Interval:
        o = Interval.of(other)
        with np.errstate(invalid="ignore", over="ignore"):
            products = [self.lo * o.lo, self.lo * o.hi, self.hi * o.lo, self.hi * o.hi]
        # inf * 0 is NaN, which min/max carry into the result: Interval() raises IntervalOverflow.
        return Interval(_down(np.minimum.reduce(products)), _up(np.maximum.reduce(products)))

    __rmul__ = __mul__

    def __truediv__(self, other) -> Interval:
        o = Interval.of(other)
        if np.any((o.lo <= 0.0) & (o.hi >= 0.0)):
            raise IntervalDomainError("division by an interval containing 0")
        with np.errstate(invalid="ignore", over="ignore"):
            quotients = [self.lo / o.lo, self.lo / o.hi, self.hi / o.lo, self.hi / o.hi]
        return Interval(_down(np.minimum.reduce(quotients)), _up(np.maximum.reduce(quotients)))

    def __rtruediv__(self, other) -> Interval:
        return Interval.of(other) / self

    def __pow__(self, n: int) -> Interval:
        """Integer powers, exact in shape: x**2 of [-1, 2] is [0, 4], not [-2, 4]."""
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool):
            raise TypeError("interval powers are integer powers")
        n = int(n)
        if n == 0:
            return point(np.ones(np.broadcast(self.lo, self.hi).shape))
        if n < 0:
            return 1.0 / (self**-n)
        if n % 2 == 0:
            a = abs(self)
            return Interval(_pow_down(a.lo, n), _pow_up(a.hi, n))
        # Odd powers are increasing: x**n = sign(x) |x|**n, rounded away from the inside.
        lo = np.where(self.lo >= 0, _pow_down(np.abs(self.lo), n), -_pow_up(np.abs(self.lo), n))
        hi = np.where(self.hi >= 0, _pow_up(np.abs(self.hi), n), -_pow_down(np.abs(self.hi), n))
        return Interval(lo, hi)

    def __abs__(self) -> Interval:
        straddles = (self.lo < 0) & (self.hi > 0)
        lo = np.where(straddles, 0.0, np.minimum(np.abs(self.lo), np.abs(self.hi)))
        return Interval(lo, self.mag)

    # ---------------------------------------------------------------- elementary functions
    def sqrt(self) -> Interval:
        if np.any(self.lo < 0):
            raise IntervalDomainError(f"sqrt of an interval reaching below 0 (down to {float(np.min(self.lo)):.6g})")
        return Interval(np.maximum(_down(np.sqrt(self.lo)), 0.0), _up(np.sqrt(self.hi)))

    def exp(self) -> Interval:
        with np.errstate(over="ignore"):
            return Interval(np.maximum(_widen_down(np.exp(self.lo)), 0.0), _widen_up(np.exp(self.hi)))

    def log(self) -> Interval:
        if np.any(self.lo <= 0):
            raise IntervalDomainError(f"log of an interval reaching 0 or below (down to {float(np.min(self.lo)):.6g})")
        return Interval(_widen_down(np.log(self.lo)), _widen_up(np.log(self.hi)))

    def tanh(self) -> Interval:
        return Interval(np.maximum(_widen_down(np.tanh(self.lo)), -1.0), np.minimum(_widen_up(np.tanh(self.hi)), 1.0))

    def sin(self) -> Interval:
        # Maxima at pi/2 + 2k pi, minima at -pi/2 + 2k pi.
        return self._periodic(np.sin, peak=0.5 * np.pi, trough=-0.5 * np.pi)

    def cos(self) -> Interval:
        # Maxima at 2k pi, minima at pi + 2k pi.
        return self._periodic(np.cos, peak=0.0, trough=np.pi)

    def tan(self) -> Interval:
        # Increasing between the poles pi/2 + k pi: an interval that may hold one has no bound.
        if np.any(_may_contain(self.lo, self.hi, 0.5 * np.pi, np.pi)):
            raise IntervalDomainError("tan of an interval that may contain a pole (pi/2 + k pi)")
        with np.errstate(over="ignore"):
            return Interval(_widen_down(np.tan(self.lo)), _widen_up(np.tan(self.hi)))

    def sign(self) -> Interval:
        """An enclosure of the derivative of |x|: its Clarke gradient, [-1, 1] where 0 is inside."""
        return Interval(np.where(self.lo > 0, 1.0, -1.0), np.where(self.hi < 0, -1.0, 1.0))

    def _periodic(self, fn, peak: float, trough: float) -> Interval:
        lo, hi = self.lo, self.hi
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            full = np.isinf(lo) | np.isinf(hi)
            lo, hi = np.where(full, 0.0, lo), np.where(full, _TWO_PI, hi)  # a full period: [-1, 1]
        f_lo, f_hi = fn(lo), fn(hi)
        low = _widen_down(np.minimum(f_lo, f_hi))
        high = _widen_up(np.maximum(f_lo, f_hi))
        low = np.where(_may_contain(lo, hi, trough, _TWO_PI), -1.0, np.maximum(low, -1.0))
        high = np.where(_may_contain(lo, hi, peak, _TWO_PI), 1.0, np.minimum(high, 1.0))
        return Interval(low, high)


def point(value) -> Interval:
    """The degenerate interval [v, v] of a float (or array): exact, v is the number meant."""
    v = np.asarray(value, dtype=np.float64)
    return Interval(v, v)


def _may_contain(lo, hi, offset: float, period: float) -> np.ndarray:
    """True where [lo, hi] may contain offset + k period for an integer k (conservatively: a
    point within a relative margin of the interval counts, as does any interval of a period)."""
    margin = _PERIOD_MARGIN * (1.0 + np.maximum(np.abs(lo), np.abs(hi)))
    k = np.ceil((lo - margin - offset) / period)
    return (hi - lo >= period) | (offset + k * period <= hi + margin)


def _pow_down(a: np.ndarray, n: int) -> np.ndarray:
    """A lower bound of a**n for a >= 0, by repeated multiplication rounded down."""
    out = a
    for _ in range(n - 1):
        out = np.maximum(_down(out * a), 0.0)
    return out


def _pow_up(a: np.ndarray, n: int) -> np.ndarray:
    """An upper bound of a**n for a >= 0, by repeated multiplication rounded up."""
    out = a
    with np.errstate(over="ignore"):
        for _ in range(n - 1):
            out = _up(out * a)
    return out
