"""The support-function certificate: never looser than the box with the same K, and sound."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.certificates.support import support_certificate
from nncert_cli.levels.bisection import largest_certified
from nncert_cli.loop.problem import Limits
from nncert_cli.loop.setup import prepare
from tests.randomcases import random_problem
from tests.test_properties import simulate_worst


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
