"""The largest certified attack level w* at a limit, by bracketing and bisection (Section 5.1).

"Certified at w" is not monotone in w in general: the fixed-point iteration can jump between
basins (measured on a PPO policy: the angle bound is 4.9 at w = 0.50 and 19.2 at 0.55). The
search assumes monotonicity between the bracket's ends: it returns a level that WAS certified
(its certificate is returned with it), the smallest level found to fail above it, and the
relative tolerance between them. A level above w_fail might still certify; none below w* was
tried and found to fail.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar, cast

from nncert_cli.loop.problem import Certificate

__all__ = ["parse_levels"]

W_MAX = 1e9  # spec units: beyond this the level is reported as unbounded
R = TypeVar("R")


@dataclass(frozen=True)
class Edge(Generic[R]):
    """The edge between good levels (below) and bad levels (above) that a search followed.

    good: the largest level found good (0.0 when none above w_min was); bad: the smallest level
    found bad above it (None: good up to w_max); each with the result computed there.
    """

    good: float
    bad: float | None
    good_result: R | None
    bad_result: R | None
    evaluations: int


def find_edge(
    is_good: Callable[[float], tuple[bool, R]],
    w_start: float,
    *,
    rel_tol: float,
    w_max: float = W_MAX,
    w_min: float | None = None,
    try_zero: bool = False,
) -> Edge[R]:
    """Bracket [good, bad] by doubling or halving from w_start, then bisect until
    bad - good <= rel_tol * bad. The one level search of nncert: the largest certified level
    (good = certified) and the smallest breaking level of an attack (good = the limit holds).

    Halving stops below w_min (default w_start * 1e-9): then level 0 is tried when try_zero,
    else the search returns good = 0 with the smallest bad level found.
    """
    evals = 0

    def check(w: float) -> tuple[bool, R]:
        nonlocal evals
        evals += 1
        return is_good(w)

    floor = w_start * 1e-9 if w_min is None else w_min
    ok, res = check(w_start)
    lo, lo_res, hi, hi_res = (w_start, res, None, None) if ok else (None, None, w_start, res)
    while lo is None:  # halve until a level is good (or give up near 0)
        w = cast(float, hi) / 2.0  # (hi is set while lo is not)
        if w < floor:
            if try_zero:
                ok, res = check(0.0)
                if ok:
                    lo, lo_res = 0.0, res
                    break
                return Edge(0.0, 0.0, None, res, evals)
            return Edge(0.0, hi, None, hi_res, evals)
        ok, res = check(w)
        if ok:
            lo, lo_res = w, res
        else:
            hi, hi_res = w, res
    while hi is None:  # double until a level is bad
        w = lo * 2.0
        if w > w_max:
            return Edge(lo, None, lo_res, None, evals)
        ok, res = check(w)
        if ok:
            lo, lo_res = w, res
        else:
            hi, hi_res = w, res
    while hi - lo > rel_tol * hi:
        mid = (lo + hi) / 2.0
        ok, res = check(mid)
        if ok:
            lo, lo_res = mid, res
        else:
            hi, hi_res = mid, res
    return Edge(lo, hi, lo_res, hi_res, evals)


@dataclass(frozen=True)
class SearchResult:
    """w_star (certified, spec units) with its certificate; w_fail the first failing level above it."""

    w_star: float
    w_fail: float | None  # None: certified up to W_MAX
    certificate: Certificate | None  # at w_star (None when even w = 0 fails)
    evaluations: int
    rel_tol: float
    failure: Certificate | None = None  # at w_fail: why the level above w* failed


def largest_certified(
    certify_at: Callable[[float], Certificate],
    *,
    w_start: float = 1.0,
    rel_tol: float = 1e-3,
) -> SearchResult:
    """Bracket [certified, failing] by doubling/halving from w_start, then bisect to rel_tol."""

    def ok(w: float) -> tuple[bool, Certificate]:
        cert = certify_at(w)
        # A method's own claim: a sampled-gain Lemma 1 is bisected too, and labelled unsound.
        return cert.claims, cert

    edge = find_edge(ok, w_start, rel_tol=rel_tol, w_max=W_MAX, try_zero=True)
    return SearchResult(edge.good, edge.bad, edge.good_result, edge.evaluations, rel_tol, edge.bad_result)


def parse_levels(text: str) -> list[float]:
    """'50', '10,20,50' or '10:100:10' (start:stop:step, stop included) -> list of floats."""
    text = text.strip()
    try:
        if ":" in text:
            parts = [float(p) for p in text.split(":")]
            if len(parts) != 3:
                raise ValueError
            start, stop, step = parts
            if not step > 0:
                raise ValueError(f"the step of the range {text!r} must be positive")
            if stop < start:
                raise ValueError(f"the range {text!r} ends before it starts (start:stop:step)")
            count = int(round((stop - start) / step)) + 1
            values = [start + i * step for i in range(count) if start + i * step <= stop + 1e-9 * step]
        else:
            values = [float(p) for p in text.split(",") if p.strip()]
    except ValueError as exc:
        if str(exc).startswith("the "):
            raise
        raise ValueError(f"expected a number, a list '10,20,50' or a range '10:100:10', got {text!r}") from None
    if not values or any(not (v > 0) or v != v or v == float("inf") for v in values):
        raise ValueError(f"limits must be positive finite numbers, got {text!r}")
    return values


SOUND_CERTIFIERS = ("alg1", "support", "lemma1", "tight", "qc", "cells")
ATTACKS = ("attack", "attack-sign")


def gap_summary(methods: dict) -> dict:
    """From one limit's per-method results ({name: {"w_star"| "w_break": ...}}): the best sound
    certified level, the smallest level a designed attack breaks, and their ratio, gap_ratio
    (1.0: the question is settled; below 1 would mean an unsound certificate)."""
    certified = [m["w_star"] for n, m in methods.items() if n in SOUND_CERTIFIERS and m["w_star"] is not None]
    best = max(certified) if certified else None
    breaking = [m["w_break"] for n, m in methods.items() if n in ATTACKS and m.get("w_break")]
    out = {"best_certified": best}
    if breaking:
        out["smallest_breaking"] = min(breaking)
        out["gap_ratio"] = min(breaking) / best if best else None
    return out
