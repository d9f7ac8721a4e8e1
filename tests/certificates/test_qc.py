"""The qc certificate (certificates/qc.py) and its exact proof (certificates/exact.py).

A 1-state loop whose invariant interval is known by hand; the exact check failing one ulp past
its threshold (a corrupted multiplier, a corrupted P); random loops attacked at the certified
level (the slow tier for the larger ones).
"""

from __future__ import annotations

from dataclasses import replace
from fractions import Fraction

import numpy as np
import pytest

from nncert_cli.attacks.search import AttackSettings, attack
from nncert_cli.certificates import exact, qc
from nncert_cli.certificates.quadratic import qc_certificate
from nncert_cli.loop.initial import InitialSet
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Limits, Problem
from nncert_cli.loop.setup import prepare
from nncert_cli.policy.network import Quantiser, make_policy

pytest.importorskip("cvxpy")


def one_state(w: float, clip: float) -> Problem:
    """x+ = 0.5 x + clip(-0.3 x, +-clip) + w, |w| <= w: the loop is monotone in x, so the
    smallest invariant interval is the fixed point of r = 0.5 r + min(0.3 r, clip) ... with the
    constant attack: linear, r = w / 0.8; saturated, r = (w - clip) / 0.5."""
    plant = make_plant([[0.5]], [[1.0]], B_w=[[1.0]])
    # -0.3 x through one stably active neuron: relu(x + 10) - 10 = x for |x| < 10
    layers = [(np.array([[1.0]]), np.array([10.0])), (np.array([[-0.3]]), np.array([3.0]))]
    policy = make_policy(layers, clip=([-clip], [clip]))
    return Problem(plant, policy, Limits.none(plant), w, equilibrium="zero")


def test_exact_positive_definite_by_pivots():
    assert exact.is_positive_definite(exact.fractions(np.array([[2.0, 1.0], [1.0, 2.0]])))[0]
    # det = 0 exactly: positive semidefinite, not definite
    assert not exact.is_positive_definite(exact.fractions(np.array([[1.0, 1.0], [1.0, 1.0]])))[0]
    eps = 2.0**-52
    assert exact.is_positive_definite(exact.fractions(np.array([[1.0, 1.0], [1.0, 1.0 + eps]])))[0]
    M = exact.fractions(np.array([[3.0, 1.0], [1.0, 2.0]]))
    assert np.all(exact.inverse(M) @ M == exact.fractions(np.eye(2)))
    assert exact.quadratic_at_most(exact.fractions([1.0, 0.0]), exact.fractions(np.eye(2)), Fraction(1))
    below_one = Fraction(1) - Fraction(eps)
    assert not exact.quadratic_at_most(exact.fractions([1.0, 0.0]), exact.fractions(np.eye(2)), below_one)


def test_one_state_linear_piece_matches_the_hand_value():
    # |0.3 x| <= 0.375 < 1 on |x| <= 1.25: the clip never acts; the sup of |x| is 1 / 0.8.
    cert = qc_certificate(one_state(1.0, 1.0))
    assert cert.certified, cert.reason
    assert 1.25 <= cert.x_bar[0] <= 1.25 * 1.01


def test_one_state_saturated_is_sound_and_close():
    # w = 0.9, clip 0.3: the constant attack settles at x = (0.9 - 0.3) / 0.5 = 1.2, saturated.
    cert = qc_certificate(one_state(0.9, 0.3))
    assert cert.certified, cert.reason
    assert cert.extras["switching"] >= 1
    assert 1.2 <= cert.x_bar[0] <= 1.2 * 1.15


def _captured(problem: Problem, monkeypatch):
    """(ctx, sol, bounds) of the certificate's passing exact check."""
    seen = {}
    original = qc.verify

    def spy(ctx, sol, bounds):
        out = original(ctx, sol, bounds)
        if out[0] is None:
            seen.update(ctx=ctx, sol=sol, bounds=bounds)
        return out

    monkeypatch.setattr(qc, "verify", spy)
    cert = qc_certificate(problem)
    assert cert.certified, cert.reason
    return seen["ctx"], seen["sol"], seen["bounds"]


def _lmi(ctx, sol, bounds):
    n, k = ctx.problem.plant.n, ctx.loop.bound.size
    lf = qc._lift(ctx.net, ctx.loop.input_rows(qc._Exact), qc._Exact, n, k, bounds)
    M, prods, eqs = qc._lmi_parts(lf, ctx.loop, qc._rows(lf))
    tau = np.where(sol.tau > 1e-12, sol.tau, 0.0)
    mu = np.where(np.abs(sol.mu) > 1e-12, sol.mu, 0.0)
    P = exact.fractions((sol.P + sol.P.T) / 2)
    R = qc._residual_form(lf, M, prods, eqs, P, Fraction(sol.lam), exact.fractions(tau), exact.fractions(mu))
    return lf, R


def test_corrupted_multiplier_one_ulp_past_the_threshold_fails(monkeypatch):
    ctx, sol, bounds = _captured(one_state(0.9, 0.3), monkeypatch)
    lf, R = _lmi(ctx, sol, bounds)
    # The pair (0, 0) multiplies 1 * 1: raising its multiplier by d subtracts d from R's
    # constant corner, and R - d e e' > 0 exactly when d < 1 / (R^-1)_ee.
    d_star = 1 / exact.inverse(R)[lf.one, lf.one]
    t_star = Fraction(float(sol.tau[0]) if sol.tau[0] > 1e-12 else 0.0) + d_star
    below = float(t_star)
    if Fraction(below) >= t_star:
        below = np.nextafter(below, 0.0)
    above = np.nextafter(below, np.inf)
    assert Fraction(below) < t_star <= Fraction(above)
    for value, passes in ((below, True), (above, False)):
        tau = sol.tau.copy()
        tau[0] = value
        failed, _ = qc.verify(ctx, qc._Solution(sol.P, sol.lam, tau, sol.mu, sol.t), bounds)
        assert (failed is None) == passes, failed
        if not passes:
            assert "LMI" in failed


@pytest.mark.slow
def test_corrupted_P_one_ulp_past_the_threshold_fails(monkeypatch):
    ctx, sol, bounds = _captured(one_state(0.9, 0.3), monkeypatch)

    def lmi_holds(p: float) -> bool:
        s = qc._Solution(np.array([[p]]), sol.lam, sol.tau, sol.mu, sol.t)
        return exact.is_positive_definite(_lmi(ctx, s, bounds)[1])[0]

    # A larger P is a smaller interval: past some float it cannot hold the attack's response.
    good, bad = float(sol.P[0, 0]), float(sol.P[0, 0]) * 2.0
    assert lmi_holds(good) and not lmi_holds(bad)
    while np.nextafter(good, np.inf) < bad:
        mid = good + (bad - good) / 2.0
        if mid in (good, bad):
            mid = np.nextafter(good, np.inf)
        good, bad = (mid, bad) if lmi_holds(mid) else (good, mid)
    assert bad == np.nextafter(good, np.inf)
    ok_good, _ = qc.verify(ctx, qc._Solution(np.array([[good]]), sol.lam, sol.tau, sol.mu, sol.t), bounds)
    ok_bad, _ = qc.verify(ctx, qc._Solution(np.array([[bad]]), sol.lam, sol.tau, sol.mu, sol.t), bounds)
    assert ok_good is None
    assert ok_bad is not None and "LMI" in ok_bad


def test_unsupported_uncertainty_is_inconclusive_with_a_reason():
    plant = make_plant([[0.5]], [[1.0]], B_w=[[1.0]], B_d=[[1.0]], C_a=[[1.0]], Gamma=[[0.01]])
    policy = make_policy([(np.array([[-0.3]]), np.zeros(1))])
    cert = qc_certificate(Problem(plant, policy, Limits.none(plant), 0.1, equilibrium="zero"))
    assert cert.status == "inconclusive" and "Gamma" in cert.reason


SETTINGS = AttackSettings(pgd_steps=6, adjoint_steps=3, square_freqs=6, square_phases=2)


def random_loop(seed: int) -> Problem:
    """A stable random plant and a small network near a stabilising gain: ReLU, leaky ReLU or
    Tanh hidden units, often clipped, sometimes quantised, with biases (pi(0) != 0), C != I on
    some, one or two attack channels (the second a fixed noise bound) and sometimes an initial box."""
    rng = np.random.default_rng(seed)
    n, q = int(rng.integers(1, 4)), int(rng.integers(1, 3))
    A = rng.normal(size=(n, n))
    A *= rng.uniform(0.3, 0.9) / max(np.abs(np.linalg.eigvals(A)).max(), 1e-9)
    B = rng.normal(size=(n, 1))
    C = np.eye(n) if rng.random() < 0.5 else np.eye(n) + 0.2 * rng.normal(size=(n, n))
    width = int(rng.integers(2, 7))
    W1 = rng.normal(size=(width, n)) * 0.5
    b1 = rng.normal(size=width) * 0.2
    W2 = rng.normal(size=(1, width)) * 0.2
    b2 = rng.normal(size=1) * 0.05
    clip = ([-0.3], [0.3]) if rng.random() < 0.6 else None
    activation = str(rng.choice(["relu", "relu", "leaky_relu(0.1)", "tanh"]))
    quantiser = Quantiser(step=0.002) if rng.random() < 0.25 else None
    policy = make_policy([(W1, b1), (W2, b2)], activation=activation, clip=clip, quantiser=quantiser)
    plant = make_plant(A, B, C=C, B_w=rng.normal(size=(n, q)) * 0.5, D_w=rng.normal(size=(n, q)) * 0.5)
    fixed = np.zeros(q)
    fixed[-1] = 0.01 if q > 1 else 0.0
    initial = InitialSet(np.zeros(n), np.full(n, 0.05)) if rng.random() < 0.3 else None
    w = float(rng.uniform(0.05, 1.0))
    return Problem(plant, policy, Limits.none(plant), w, w_fixed=fixed, initial=initial)


def _attacked_inside(problem: Problem, cert, methods=("sign", "best")) -> None:
    for i in range(problem.plant.n):
        for name in methods:
            res = attack(problem, ("x", i), name, T=200, settings=SETTINGS)
            assert res.max_deviation <= cert.x_bar[i], (name, i, res.max_deviation, cert.x_bar[i])


def _soundness(seeds, push: bool = False) -> int:
    """Certify each loop (with push: at the largest of w, 2w, 4w, 8w that qc certifies, where
    neurons switch) and attack every state at that level: no attack may leave the bounds."""
    certified = 0
    for seed in seeds:
        problem = random_loop(seed)
        if not prepare(problem).rho_d < 1.0:
            continue
        best = None
        for factor in (1.0, 2.0, 4.0, 8.0) if push else (1.0,):
            level = replace(problem, w_inf=problem.w_inf * factor)
            cert = qc_certificate(level)
            assert cert.status in ("certified", "not_certified", "inconclusive")
            if not cert.certified:
                break
            best = (level, cert)
        if best is not None:
            certified += 1
            _attacked_inside(*best)
    return certified


@pytest.mark.slow
def test_soundness_few_random_loops():
    assert _soundness(range(2)) >= 1


@pytest.mark.slow
def test_soundness_random_loops_slow():
    assert _soundness(range(2, 14), push=True) >= 4
