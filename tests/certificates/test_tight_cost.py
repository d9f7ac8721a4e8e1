"""What tight skips and keeps (tight.py): support's answer when refining cannot pay, the estimate
past a limit, the reachable-set sums kept per K and streamed over the horizon."""

from __future__ import annotations

import numpy as np

from nncert_cli.certificates import residual, tight
from nncert_cli.certificates.residual import ReachableSet, default_directions
from nncert_cli.certificates.support import support_certificate
from nncert_cli.certificates.tight import tight_certificate
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import CERTIFIED, Limits, Problem
from nncert_cli.loop.setup import prepare
from nncert_cli.loop.transfer import loop_response
from nncert_cli.policy.network import make_policy


def scalar_problem(w: float) -> Problem:
    """x+ = 0.5 x + w, y = x + w, pi(y) = relu(y), no limits: with K = 0.5 the residual is
    0.5 |e|, which one CROWN pass over Y = [-3w, 3w] bounds exactly (support is final)."""
    plant = make_plant([[0.5]], [[0.0]], B_w=[[1.0]], D_w=[[1.0]])
    policy = make_policy([(np.array([[1.0]]), np.zeros(1)), (np.array([[1.0]]), np.zeros(1))])
    return Problem(plant, policy, Limits.none(plant), w)


def x_limit(value: float) -> Limits:
    return Limits(np.array([value]), np.full(1, np.inf), np.full(1, np.inf))


def kinked_problem(w: float) -> Problem:
    """The double integrator with an LQR-like gain and 4 neurons whose kinks lie inside Y: one
    CROWN pass over Y is loose, so tight refines by tiles."""
    rng = np.random.default_rng(3)
    A = np.array([[1.0, 1.0], [0.0, 1.0]])
    B = np.array([[0.5], [1.0]])
    K = np.array([[-0.4, -1.0]])
    a = rng.normal(size=(4, 2))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    W1 = np.vstack([K, a])
    b1 = np.concatenate([[50.0], -rng.uniform(0.02, 0.1, size=4)])
    W2 = np.hstack([[[1.0]], np.full((1, 4), 0.1)])
    plant = make_plant(A, B, D_w=[[1.0], [0.0]])
    policy = make_policy([(W1, b1), (W2, np.array([-50.0]))])
    return Problem(plant, policy, Limits.none(plant), w)


def test_support_final_returns_supports_certificate_without_tiles():
    problem = scalar_problem(0.2)
    K = np.array([[0.5]])
    cert = tight_certificate(problem, K=K)
    support = support_certificate(problem, K=K)
    assert cert.status == CERTIFIED and cert.method == "tight"
    assert cert.extras["tiles"] == 0 and cert.extras["from"] == "support"
    np.testing.assert_array_equal(cert.x_bar, support.x_bar)
    np.testing.assert_array_equal(cert.u_bar, support.u_bar)


def test_refining_goes_on_where_support_is_loose():
    problem = kinked_problem(0.05)
    setup = prepare(problem)
    support = support_certificate(problem, setup=setup)
    assert support.certified
    assert tight.support_is_final(problem, setup, support) is None
    cert = tight_certificate(problem, setup=setup)
    assert cert.certified and cert.extras["tiles"] > 0
    assert np.all(cert.x_bar <= support.x_bar)


def test_estimate_past_a_limit_is_not_certified_without_tiles():
    problem = scalar_problem(0.2)
    # |x| reaches 2w = 0.4 at the estimate already (B = 0: the attack alone drives x).
    limited = Problem(problem.plant, problem.policy, x_limit(0.3), 0.2)
    cert = tight_certificate(limited, K=np.array([[0.5]]), with_support=False)
    assert cert.status == "not_certified" and cert.extras["tiles"] == 0
    assert "at the estimate" in cert.reason
    # Just inside the limit the estimate breaks nothing: the check goes on to the tiles' proof.
    inside = Problem(problem.plant, problem.policy, x_limit(0.41), 0.2)
    assert tight_certificate(inside, K=np.array([[0.5]]), with_support=False).status == CERTIFIED


def test_streamed_sums_match_one_block(monkeypatch):
    problem = kinked_problem(0.05)
    K = np.array([[-0.4, -1.0]])
    resp = loop_response(problem.plant, K)
    L = default_directions(problem.policy, K, 2)
    whole = ReachableSet(resp, L, rows=K)
    monkeypatch.setattr(residual, "T_BLOCK", 7)  # many blocks, the last one short
    blocks = ReachableSet(resp, L, rows=K)
    np.testing.assert_allclose(blocks._G, whole._G, rtol=1e-12, atol=0)
    np.testing.assert_allclose(blocks._M, whole._M, rtol=1e-12, atol=1e-300)


def test_kept_sets_give_the_certificate_a_fresh_build_gives():
    problem = kinked_problem(0.05)
    setup = prepare(problem)
    tight._sets.clear()
    fresh = tight_certificate(problem, setup=setup)
    tight_certificate(Problem(problem.plant, problem.policy, problem.limits, 0.02), setup=setup)  # another level
    assert tight._sets  # kept
    again = tight_certificate(problem, setup=setup)
    for f in ("x_bar", "y_bar", "u_bar", "u0_bar"):
        np.testing.assert_array_equal(getattr(again, f), getattr(fresh, f))
