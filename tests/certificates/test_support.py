"""The support-function certificate: never looser than the box with the same K, and sound."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.certificates.support import support_certificate
from nncert_cli.levels.bisection import largest_certified
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import CERTIFIED, Limits, Problem
from nncert_cli.loop.setup import prepare
from nncert_cli.policy.network import make_policy
from tests.randomcases import random_problem
from tests.soundness.test_properties import simulate_worst


@pytest.mark.parametrize("seed", range(8))
def test_support_never_certifies_less_than_the_box_with_the_same_K(seed):
    problem = random_problem(seed, clip=seed % 2 == 1)
    problem = replace(
        problem, limits=Limits(np.full(problem.plant.n, 1.5), np.full(problem.plant.p, np.inf), np.full(1, np.inf))
    )
    setup = prepare(problem)
    box = largest_certified(lambda w: algorithm1(replace(problem, w_inf=w), K=setup.K_d, setup=setup), rel_tol=1e-3)
    sup = largest_certified(lambda w: support_certificate(replace(problem, w_inf=w), setup=setup), rel_tol=1e-3)
    assert sup.w_star >= box.w_star * (1 - 2e-3)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), w=st.floats(0.01, 2.0))
def test_support_certified_set_is_never_left(seed, w):
    problem = random_problem(seed, w_inf=w)
    cert = support_certificate(problem)
    if not cert.certified:
        return
    x_max, y_max, u_max = simulate_worst(problem, cert, 300, np.random.default_rng(seed))
    assert np.all(x_max <= cert.x_bar) and np.all(y_max <= cert.y_bar) and np.all(u_max <= cert.u_bar)


def test_support_bounds_are_no_looser_than_the_box_at_the_same_level():
    problem = random_problem(1, w_inf=0.3)
    setup = prepare(problem)
    box = algorithm1(problem, K=setup.K_d, setup=setup)
    sup = support_certificate(problem, setup=setup)
    assert box.certified and sup.certified
    assert np.all(sup.x_bar <= box.x_bar * (1 + 1e-5))


def test_a_slowly_contracting_iteration_is_certified_at_its_fixed_point():
    # x+ = 0.5 x - 0.5 u + w, y = x + w, pi(y) = K y + s |y| (two ReLUs), K = 0.5: the residual
    # s |e| feeds back with a gain of about s / 1.5, so each iteration closes only 1 - s / 1.5
    # of the gap: at s = 1.49, 0.7% (200 iterations end far below the fixed point). The least
    # invariant set has |x| <= 0.3 / (1.5 - s) - 0.1 (w = 0.1), here 29.9.
    K, s, w = 0.5, 1.49, 0.1
    plant = make_plant([[0.5]], [[-0.5]], B_w=[[1.0]], D_w=[[1.0]])
    policy = make_policy([(np.array([[1.0], [-1.0]]), np.zeros(2)), (np.array([[K + s, -(K - s)]]), np.zeros(1))])
    cert = support_certificate(Problem(plant, policy, Limits.none(plant), w), K=np.array([[K]]))
    assert cert.status == CERTIFIED, cert.reason
    assert 29.9 * (1 - 1e-9) <= cert.x_bar[0] <= 29.9 * 1.001
