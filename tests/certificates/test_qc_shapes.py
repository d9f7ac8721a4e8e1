"""The intersection of invariant ellipsoids (certificates/qc_shapes.py).

Support functions over an intersection (the smallest one's, exactly); the gallery ACC past one
ellipsoid's ceiling, attacked at its level; an ellipsoid P_j corrupted one ulp past its
threshold failing the exact check; random clipped loops certified by the intersection, attacked.
"""

from __future__ import annotations

from dataclasses import replace
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from nncert_cli.attacks.search import attack
from nncert_cli.certificates import exact, qc, qc_shapes
from nncert_cli.certificates.quadratic import qc_certificate
from nncert_cli.loop.problem import answers
from nncert_cli.loop.setup import prepare
from tests.certificates.test_qc import SETTINGS, random_loop

pytest.importorskip("cvxpy")

ACC = Path(__file__).resolve().parents[2] / "specs" / "acc.yaml"


class _Two:
    """A lifted loop with nothing to eliminate: zeta = [xi (2), omega (1), 1]."""

    n, k, one, phis = 2, 1, 3, []

    def eliminate(self, C):
        return np.atleast_2d(C)

    def pad(self, C):
        return np.atleast_2d(C)


def test_upper_over_an_intersection_is_the_smallest_support():
    lf = _Two()
    wide, flat = np.diag([1.0, 4.0]), np.diag([9.0, 0.25])  # P^-1 of two ellipses
    C = np.array([[1.0, 0.0, 0.5, 0.1], [0.0, 1.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0]])
    both = qc._upper(lf, C, (wide, flat))
    assert np.allclose(both, np.minimum(qc._upper(lf, C, wide), qc._upper(lf, C, flat)))
    assert np.allclose(both, [1.0 + 0.5 + 0.1, 0.5, np.sqrt(5.0)])


def test_exact_claim_over_an_intersection_needs_one_ellipsoid():
    lf = _Two()
    wide, flat = (exact.fractions(np.diag(d)) for d in ([1.0, 4.0], [9.0, 0.25]))
    C = exact.fractions(np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]))
    # x0 <= 1 holds over `wide` alone, x1 <= 0.5 over `flat` alone: both over the intersection.
    claim = [Fraction(1), Fraction(1, 2)]
    assert list(qc._proves_at_most(lf, C, claim, (wide, flat))) == [True, True]
    assert list(qc._proves_at_most(lf, C, claim, wide)) == [True, False]
    assert list(qc._proves_at_most(lf, C, claim, flat)) == [False, True]
    below = [Fraction(1) - Fraction(1, 2**60), Fraction(1, 2) - Fraction(1, 2**60)]
    assert list(qc._proves_at_most(lf, C, below, (wide, flat))) == [False, False]


def _acc(w: float):
    from nncert_cli.spec.loader import load_spec

    return load_spec(str(ACC)).with_w(w).problem


def _captured(problem, monkeypatch):
    """(certificate, ctx, solutions, bounds) of the intersection's passing exact check."""
    seen = {}
    original = qc_shapes.verify

    def spy(ctx, sols, bounds):
        out = original(ctx, sols, bounds)
        if out[0] is None:
            seen.update(ctx=ctx, sols=sols, bounds=bounds)
        return out

    monkeypatch.setattr(qc_shapes, "verify", spy)
    cert = qc_certificate(problem)
    return cert, seen


@pytest.mark.slow
def test_acc_past_one_ellipsoid_is_certified_and_attacked_inside(monkeypatch):
    # One ellipsoid's bound is 5.9 m at 1.56 m of spoofing (past the 5 m limit); two certify it.
    problem = _acc(1.56)
    cert, seen = _captured(problem, monkeypatch)
    assert cert.certified, cert.reason
    assert cert.extras["ellipsoids"] == 2 and "intersection" in cert.reason
    assert cert.x_bar[0] <= 5.0
    for i in range(problem.plant.n):
        for name in ("sign", "best"):
            res = attack(problem, ("x", i), name, T=300, settings=SETTINGS)
            assert res.max_deviation <= cert.x_bar[i], (name, i, res.max_deviation, cert.x_bar[i])
    _corrupted_P_j_one_ulp_past_its_threshold_fails(seen["ctx"], seen["sols"], seen["bounds"])


def _corrupted_P_j_one_ulp_past_its_threshold_fails(ctx, sols, bounds) -> None:
    """Raise P_1[0, 0] to the last float at which E_1's exact LMI holds, and one ulp past it."""
    j, sol = 1, sols[1]
    n, k = ctx.problem.plant.n, ctx.loop.bound.size
    lf = qc._lift(ctx.net, ctx.loop.input_rows(qc._Exact), qc._Exact, n, k, bounds)
    M, prods, eqs = qc._lmi_parts(lf, ctx.loop, qc._rows(lf))
    tau = exact.fractions(np.where(sol.tau > 1e-12, sol.tau, 0.0))
    mu = exact.fractions(np.where(np.abs(sol.mu) > 1e-12, sol.mu, 0.0))
    P = (sol.P + sol.P.T) / 2.0
    lam = Fraction(sol.lam)
    R = qc._residual_form(lf, M, prods, eqs, exact.fractions(P), lam, tau, mu)
    # R is affine in P: raising P[0, 0] by d adds d (lam e0 e0' - m0' m0), m0 = M's first row.
    step = np.outer(M[0], M[0]) * -1
    step[0, 0] = step[0, 0] + lam

    def holds(p: float) -> bool:
        return exact.is_positive_definite(R + (Fraction(p) - Fraction(P[0, 0])) * step)[0]

    good, bad = float(P[0, 0]), float(P[0, 0]) * 2.0
    for _ in range(60):  # a large enough P[0, 0] cannot hold the attack's response
        if not holds(bad):
            break
        bad *= 2.0
    while np.nextafter(good, np.inf) < bad:
        mid = good + (bad - good) / 2.0
        if mid in (good, bad):
            mid = np.nextafter(good, np.inf)
        good, bad = (mid, bad) if holds(mid) else (good, mid)
    assert bad == np.nextafter(good, np.inf)

    def corrupted(p: float) -> list:
        Pc = P.copy()
        Pc[0, 0] = p
        return [s if i != j else qc._Solution(Pc, s.lam, s.tau, s.mu, s.t) for i, s in enumerate(sols)]

    assert qc._prove_invariance(ctx, corrupted(good)[j], bounds) is not None
    failed, _ = qc_shapes.verify(ctx, corrupted(bad), bounds)
    assert failed is not None and failed.startswith(f"E_{j}:") and "LMI" in failed
    assert qc_shapes.verify(ctx, sols, bounds)[0] is None


def _intersection(problem):
    """The intersection's own certificate (qc tries it only where one ellipsoid fails)."""
    setup = prepare(problem)
    result = answers("qc", problem, setup.equilibrium, K=None, rho=None)
    return qc_shapes.intersection(qc._context(problem, setup, result), result)


@pytest.mark.slow
def test_soundness_random_clipped_loops_by_intersection():
    """Random clipped loops at levels where the clip switches, certified by the intersection
    itself, every state attacked at that level: no attack leaves the bounds."""
    certified = 0
    for seed, factor in ((40, 3.0), (40, 8.0), (43, 3.0), (43, 8.0)):
        problem = random_loop(seed)
        assert problem.policy.clip_range is not None and prepare(problem).rho_d < 1.0
        level = replace(problem, w_inf=problem.w_inf * factor)
        cert = _intersection(level)
        if cert is None or not cert.certified:
            continue
        certified += 1
        assert cert.extras["ellipsoids"] >= 2
        for i in range(level.plant.n):
            for name in ("sign", "best"):
                res = attack(level, ("x", i), name, T=200, settings=SETTINGS)
                assert res.max_deviation <= cert.x_bar[i], (seed, name, i, res.max_deviation, cert.x_bar[i])
    assert certified >= 2
