"""Outward-rounded interval arithmetic (nncert_cli/interval.py) against mpmath at 60 digits.

Every operation's interval must contain the exact value at every float point of its argument
intervals: endpoints, random interior points, and the critical points of sin/cos (k pi/2, where
their extremes are) and of even powers (0). mpmath reads each float exactly.
"""

from __future__ import annotations

import mpmath
import numpy as np
import pytest

from nncert_cli.bounds.interval import Interval, IntervalDomainError, point

mpmath.mp.dps = 60

UNARY = {
    "sin": mpmath.sin,
    "cos": mpmath.cos,
    "tan": mpmath.tan,
    "exp": mpmath.exp,
    "log": mpmath.log,
    "sqrt": mpmath.sqrt,
    "tanh": mpmath.tanh,
}


def _intervals(rng: np.random.Generator, count: int, scale: float):
    """Random intervals over many magnitudes, some degenerate, some straddling 0."""
    a = rng.normal(size=count) * scale * 10.0 ** rng.integers(-3, 2, size=count)
    width = np.abs(rng.normal(size=count)) * scale * 10.0 ** rng.integers(-12, 1, size=count)
    width[::7] = 0.0
    return a, a + width


def _points(lo: float, hi: float, rng: np.random.Generator, extra=()) -> list[float]:
    pts = [lo, hi, *rng.uniform(lo, hi, size=5)]
    pts += [float(e) for e in extra if lo <= e <= hi]
    return pts


def _inside(value, iv_lo: float, iv_hi: float) -> bool:
    return mpmath.mpf(float(iv_lo)) <= value <= mpmath.mpf(float(iv_hi))


@pytest.mark.parametrize("name", sorted(UNARY))
def test_unary_functions_enclose_mpmath(name):
    rng = np.random.default_rng(sum(map(ord, name)))
    scale = {"exp": 5.0, "tan": 0.5, "log": 10.0, "sqrt": 10.0}.get(name, 4.0)
    lo, hi = _intervals(rng, 300, scale)
    if name in ("log", "sqrt"):
        lo, hi = np.abs(lo) + 1e-300, np.abs(lo) + 1e-300 + (hi - lo)
    checked = 0
    for a, b in zip(lo, hi):
        try:
            iv = getattr(Interval(np.array(a), np.array(b)), name)()
        except IntervalDomainError:
            assert name == "tan"  # only tan has poles inside its arguments here
            continue
        # sin/cos take their extremes at k pi/2: the float nearest each in [a, b] is tried too.
        crit = [k * np.pi / 2 for k in range(int(np.floor(a / (np.pi / 2))), int(np.ceil(b / (np.pi / 2))) + 1)]
        for x in _points(a, b, rng, crit if name in ("sin", "cos") else ()):
            exact = UNARY[name](mpmath.mpf(x))
            assert _inside(exact, iv.lo, iv.hi), (name, a, b, x, iv)
            checked += 1
        # The true extremes of sin/cos over [a, b] (at exact k pi/2) are enclosed as well.
        if name in ("sin", "cos"):
            for k in range(int(np.floor(a / (np.pi / 2))) - 1, int(np.ceil(b / (np.pi / 2))) + 2):
                c = k * mpmath.pi / 2
                if mpmath.mpf(a) <= c <= mpmath.mpf(b):
                    assert _inside(UNARY[name](c), iv.lo, iv.hi), (name, a, b, k)
    assert checked > 1000


def test_sin_cos_extremes_are_found_on_tight_intervals():
    # An interval around pi/2 only 1e-15 wide: sin's maximum 1 is inside and must be the upper bound.
    c = np.pi / 2
    iv = Interval(np.array(np.nextafter(c, 0)), np.array(np.nextafter(c, 4)))
    assert iv.sin().hi == 1.0
    iv = Interval(np.array(np.pi - 1e-15), np.array(np.pi + 1e-15))
    assert iv.cos().lo == -1.0
    # Away from an extreme the bound is tight: [0.1, 0.2] -> sin in [sin 0.1, sin 0.2] to a few ulps.
    s = Interval(np.array(0.1), np.array(0.2)).sin()
    assert np.sin(0.1) - 1e-15 < s.lo <= np.sin(0.1) and np.sin(0.2) <= s.hi < np.sin(0.2) + 1e-15


@pytest.mark.parametrize("op", ["+", "-", "*", "/"])
def test_field_operations_enclose_mpmath(op):
    rng = np.random.default_rng(ord(op))
    a_lo, a_hi = _intervals(rng, 300, 3.0)
    b_lo, b_hi = _intervals(rng, 300, 3.0)
    fn = {"+": lambda x, y: x + y, "-": lambda x, y: x - y, "*": lambda x, y: x * y, "/": lambda x, y: x / y}[op]
    for al, ah, bl, bh in zip(a_lo, a_hi, b_lo, b_hi):
        A, B = Interval(np.array(al), np.array(ah)), Interval(np.array(bl), np.array(bh))
        try:
            R = fn(A, B)
        except IntervalDomainError:
            assert op == "/" and bl <= 0 <= bh
            continue
        for x in _points(al, ah, rng):
            for y in _points(bl, bh, rng):
                assert _inside(fn(mpmath.mpf(x), mpmath.mpf(y)), R.lo, R.hi), (op, al, ah, bl, bh, x, y)


@pytest.mark.parametrize("n", [-3, -2, 2, 3, 4, 5, 7])
def test_integer_powers_enclose_mpmath_and_keep_their_shape(n):
    rng = np.random.default_rng(n + 10)
    lo, hi = _intervals(rng, 200, 2.0)
    for a, b in zip(lo, hi):
        try:
            R = Interval(np.array(a), np.array(b)) ** n
        except IntervalDomainError:
            assert n < 0 and a <= 0 <= b
            continue
        for x in _points(a, b, rng, (0.0,)):
            if n < 0 and x == 0:
                continue
            assert _inside(mpmath.mpf(x) ** n, R.lo, R.hi), (n, a, b, x)
    # x**2 over [-1, 2] is [0, 4], not the [-2, 4] of x*x.
    sq = Interval(np.array(-1.0), np.array(2.0)) ** 2
    assert sq.lo == 0.0 and 4.0 <= sq.hi < 4.0 + 1e-14


def test_abs_and_sign():
    a = abs(Interval(np.array(-3.0), np.array(2.0)))
    assert (a.lo, a.hi) == (0.0, 3.0)
    assert (abs(Interval(np.array(-3.0), np.array(-2.0))).lo) == 2.0
    s = Interval(np.array(-1.0), np.array(1.0)).sign()
    assert (s.lo, s.hi) == (-1.0, 1.0)
    s = Interval(np.array(0.5), np.array(1.0)).sign()
    assert (s.lo, s.hi) == (1.0, 1.0)


@pytest.mark.parametrize(
    "build",
    [
        lambda: Interval(np.array(-1.0), np.array(1.0)).log(),
        lambda: Interval(np.array(0.0), np.array(1.0)).log(),
        lambda: Interval(np.array(-1e-9), np.array(1.0)).sqrt(),
        lambda: point(1.0) / Interval(np.array(-1.0), np.array(1.0)),
        lambda: Interval(np.array(1.0), np.array(2.0)).tan(),  # holds pi/2
        lambda: Interval(np.array(-np.inf), np.array(1.0)) * Interval(np.array(0.0), np.array(0.0)),
    ],
)
def test_domain_errors_are_raised_not_bounded(build):
    with pytest.raises(IntervalDomainError):
        build()


def test_rounding_is_outward_even_when_floats_are_exact_looking():
    # 0.1 + 0.2 is not 0.3 in float64: the exact sum of the two floats lies strictly inside.
    s = point(0.1) + point(0.2)
    exact = mpmath.mpf(0.1) + mpmath.mpf(0.2)
    assert s.lo < s.hi and _inside(exact, s.lo, s.hi)
    # 1/3 is enclosed by the two floats around it.
    q = point(1.0) / point(3.0)
    assert _inside(mpmath.mpf(1) / 3, q.lo, q.hi) and q.lo < q.hi
