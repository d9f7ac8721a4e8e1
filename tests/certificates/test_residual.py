"""The branch-and-bound residual bound (residual.py) and the tight certificate (tight.py)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from nncert_cli.certificates.residual import ReachableSet, default_directions, residual_bound
from nncert_cli.certificates.tight import tight_certificate
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import CERTIFIED, INCONCLUSIVE, NOT_CERTIFIED, Limits, Problem
from nncert_cli.loop.setup import prepare
from nncert_cli.loop.transfer import loop_response
from nncert_cli.policy.network import make_policy
from tests.randomcases import random_mlp


def scalar_loop(w: float):
    """x+ = 0.5 x + w, y = x + w, pi(y) = relu(y): with K = 0.5 the residual is
    relu(e) - 0.5 e = 0.5 |e|, and Y = [-3w, 3w] (|x| <= 2w, plus the direct w)."""
    plant = make_plant([[0.5]], [[0.0]], B_w=[[1.0]], D_w=[[1.0]])
    policy = make_policy([(np.array([[1.0]]), np.zeros(1)), (np.array([[1.0]]), np.zeros(1))])
    return plant, policy


def test_scalar_residual_is_the_hand_derived_maximum():
    w = 0.2
    plant, policy = scalar_loop(w)
    K = np.array([[0.5]])
    resp = loop_response(plant, K)
    Y = ReachableSet(resp, default_directions(policy, K, 1)).set_bounds(np.array([w, 0.0, 0.0]))
    assert Y.box[0] == pytest.approx(3 * w, rel=1e-8)
    rb = residual_bound(policy, K, Y, np.zeros(1), rel_tol=1e-4)
    exact = 0.5 * 3 * w
    assert exact <= rb.upper[0] <= exact * (1 + 2e-4)
    assert rb.lower[0] == pytest.approx(exact, rel=1e-6)  # attained at the support point e = 3w
    assert not rb.exhausted


def reachable_samples(resp, bounds, rng, count=400, T=None):
    """Deviations actually reached: random input sequences within the bounds through Phi."""
    o = resp.out_slices["y"]
    D, H = resp.D[o], resp.H[:, o]
    T = H.shape[0] if T is None else T
    signs = rng.choice([-1.0, 1.0], size=(count, T + 1, bounds.size)) * rng.uniform(0.5, 1, (count, 1, 1))
    inputs = signs * bounds
    return inputs[:, 0] @ D.T + np.einsum("tpi,nti->np", H[:T], inputs[:, 1:])


@pytest.mark.parametrize("seed", range(6))
def test_residual_bound_contains_every_reached_point_and_is_tight(seed):
    rng = np.random.default_rng(seed)
    n, p = 3, 2
    A = rng.normal(size=(n, n))
    A *= 0.7 / np.abs(np.linalg.eigvals(A)).max()
    plant = make_plant(A, rng.normal(size=(n, 1)), C=rng.normal(size=(p, n)), D_w=rng.normal(size=(p, 1)))
    policy = make_policy(random_mlp(rng, p, 1, 2, 16, scale=1.0))
    K = np.zeros((1, p))  # A itself is stable, so K = 0 is a valid linear part
    resp = loop_response(plant, K)
    bounds = np.concatenate([[0.3], [0.05], np.zeros(plant.nd), np.zeros(n)])
    Y = ReachableSet(resp, default_directions(policy, K, p)).set_bounds(bounds)
    rb = residual_bound(policy, K, Y, np.zeros(1), rel_tol=1e-3)
    e = np.vstack([reachable_samples(resp, bounds, rng, T=60), Y.points])
    u0 = np.abs(policy(e) - e @ K.T)
    assert np.all(u0 <= rb.upper)
    assert np.all(policy(e) >= rb.u_lower - 1e-12) and np.all(policy(e) <= rb.u_upper + 1e-12)
    # Refined to the tolerance: the bound is within 1e-3 of a value attained in Y (or its polytope).
    assert not rb.exhausted
    assert rb.upper[0] <= (1 + 1e-3) * rb.lower[0] * (1 + 1e-8) + 1e-9


def test_tile_budget_exhaustion_is_inconclusive_and_says_so():
    rng = np.random.default_rng(3)
    plant = make_plant([[0.5, 0.1], [0.0, 0.6]], [[0.0], [0.1]], B_w=[[1.0], [0.5]], D_w=[[0.3], [0.0]])
    policy = make_policy(random_mlp(rng, 2, 1, 2, 32, scale=1.0))
    problem = Problem(plant, policy, Limits.none(plant), 0.5)
    full = tight_certificate(problem, with_support=False)  # tight's own iteration: its budgets
    assert full.status == CERTIFIED
    # A small budget per bound: the bound of the unrefined tiles is taken instead (sound, looser).
    coarse = tight_certificate(problem, max_tiles=4, with_support=False)
    assert coarse.status == CERTIFIED and np.all(coarse.u0_bar >= full.u0_bar)
    cert = tight_certificate(problem, max_tiles=4, total_tiles=4, with_support=False)
    assert cert.status == INCONCLUSIVE and cert.reason.startswith("tile budget (4 tiles in all) ran out")


def test_no_stabilising_k_is_never_certified():
    plant, policy = scalar_loop(0.1)
    problem = Problem(plant, policy, Limits.none(plant), 0.1)
    cert = tight_certificate(problem, K=np.array([[0.0]]), fit=False)
    assert cert.status == CERTIFIED  # A = 0.5 is stable: K = 0 is a valid linear part
    unstable = make_plant([[1.5]], [[1.0]], B_w=[[1.0]], D_w=[[1.0]])
    cert = tight_certificate(Problem(unstable, policy, Limits.none(unstable), 0.1), K=np.array([[0.0]]))
    assert cert.status == INCONCLUSIVE and cert.reason.startswith("no stabilising K")


def test_scalar_certificate_matches_the_hand_derived_bound():
    # K = 0.5: u0 = 0.5 |e| <= 0.5 (|x| + w) and B = 0, so x is driven by w alone: |x| <= 2w.
    w = 0.2
    plant, policy = scalar_loop(w)
    cert = tight_certificate(Problem(plant, policy, Limits.none(plant), w), K=np.array([[0.5]]))
    assert cert.status == CERTIFIED
    assert cert.x_bar[0] == pytest.approx(2 * w, rel=1e-6)
    assert cert.u0_bar[0] == pytest.approx(1.5 * w, rel=3e-3)
    assert cert.u_bar[0] >= 3 * w  # relu(3w) is reached


def test_not_certified_names_the_limit_and_the_excess():
    w = 0.2
    plant, policy = scalar_loop(w)
    limits = Limits(np.array([0.3]), np.array([np.inf]), np.array([np.inf]))
    cert = tight_certificate(Problem(plant, policy, limits, w), K=np.array([[0.5]]))
    assert cert.status == NOT_CERTIFIED
    # A bound past the limit, or (found before any tile) the estimate, a lower bound of any proof's.
    excess = f"{100 * (cert.x_bar[0] / 0.3 - 1):.3g}%"
    assert re.search(rf"x\[0\] (bound exceeds|reaches past) its limit by {re.escape(excess)}", cert.reason)
    assert cert.x_bar[0] == pytest.approx(0.4, rel=1e-6)


def test_fitted_k_beats_the_jacobian_on_a_clone_with_a_kink_near_zero():
    """A network equal to 2e near 0 and to e beyond |e| = 0.01 (a clone that matches its expert
    only away from x*): against the Jacobian the residual grows with the set; a K fitted over
    the set leaves a small flat one, so the certificate holds at a larger level."""
    # f(e) = 2 (relu(e + 100) - 100) - relu(e - 0.01) + relu(-e - 0.01): 2e on |e| <= 0.01,
    # e +- 0.01 beyond (for e > -100, far beyond anything reached).
    W1 = np.array([[1.0], [1.0], [-1.0]])
    b1 = np.array([100.0, -0.01, -0.01])
    W2 = np.array([[2.0, -1.0, 1.0]])
    policy = make_policy([(W1, b1), (W2, np.array([-200.0]))])
    plant = make_plant([[1.0]], [[-0.5]], D_w=[[1.0]])  # x+ = x - 0.5 pi(x + w)
    limits = Limits(np.array([0.5]), np.array([np.inf]), np.array([np.inf]))
    problem = Problem(plant, policy, limits, 0.3)
    setup = prepare(problem)
    assert setup.K_d[0, 0] == pytest.approx(2.0)
    fitted = tight_certificate(problem, setup=setup)
    jac = tight_certificate(problem, setup=setup, fit=False)
    assert fitted.status == CERTIFIED and jac.status == NOT_CERTIFIED
    assert abs(fitted.K[0, 0] - 1.0) < 0.1
    assert fitted.u0_bar[0] < 0.5 * jac.u0_bar[0]


def test_shipped_double_integrator_certificate_holds_against_attacks():
    from pathlib import Path

    from nncert_cli.attacks.search import attack
    from nncert_cli.certificates.support import support_certificate
    from nncert_cli.spec.loader import load_spec

    spec = load_spec(Path(__file__).resolve().parents[2] / "specs" / "double-integrator.yaml")
    problem = spec.with_limit(2.0).with_w(1.7).problem
    setup = prepare(problem)
    cert = tight_certificate(problem, setup=setup)
    assert cert.status == CERTIFIED
    assert support_certificate(problem, setup=setup).status == NOT_CERTIFIED  # the box-free CROWN bound is 4x loose
    for how in ("sign", "best"):
        for i in range(2):
            res = attack(problem, ("x", i), how, T=400)
            assert np.all(res.peaks["x"] <= cert.x_bar) and np.all(res.peaks["u"] <= cert.u_bar), (how, i)
    # The bound is close to what the attack reaches: within the 7% the bisection table shows.
    assert attack(problem, ("x", 0), "best", T=400).peaks["x"][0] >= 0.8 * cert.x_bar[0]


def test_the_folded_frame_covers_the_first_layers_coefficient_error():
    # W1 = [1, -1] folded into a frame T along Y's long diagonal: W1 T cancels there, so rel |W1 T| |s|
    # is far below rel |W1| |e|, the coefficient error the exact network may have. The tiles'
    # bound must still hold for every exact network within that error (_Frame.tile_bounds' proof).
    rel = 1e-3
    plant = make_plant([[0.5, 0.0], [0.0, 0.5]], [[0.0], [0.0]], B_w=[[1.0], [1.0]], D_w=[[1.0], [1.0]])
    layers = [(np.array([[1.0, -1.0]]), np.zeros(1)), (np.array([[1.0]]), np.zeros(1))]
    policy = make_policy(layers, activation="identity", coefficient_error=[(rel, np.zeros(1)), (0.0, np.zeros(1))])
    K = np.array([[1.0, -1.0]])  # the float network exactly: its residual is 0
    resp = loop_response(plant, K)
    Y = ReachableSet(resp, default_directions(policy, K, 2)).set_bounds(np.array([0.1, 0.0, 0.0, 0.0]))
    rb = residual_bound(policy, K, Y, np.zeros(1), rel_tol=1e-3)
    # The exact network W1* = W1 + rel |W1| sign(e) reaches rel |W1| |e| at Y's points.
    worst = rel * np.max(np.abs(Y.points) @ np.abs(layers[0][0]).T)
    assert worst > 0.0 and rb.upper[0] >= worst, (rb.upper, worst)
