"""The largest certified level: search, level parsing, and Theorem 2 (Lemma 1 never beats Alg. 1)."""

import numpy as np
import pytest

from nncert_cli.certificates.methods import METHODS
from nncert_cli.levels.bisection import largest_certified, parse_levels
from nncert_cli.loop.problem import Certificate, Limits
from nncert_cli.loop.setup import prepare
from tests.randomcases import random_problem


def fake(threshold):
    def certify_at(w):
        status = "certified" if w <= threshold else "not_certified"
        return Certificate("fake", status, "", w, 1, np.zeros(1), np.zeros(1), np.zeros(1), None, None, None)

    return certify_at


@pytest.mark.parametrize("threshold", [0.0123, 0.7, 1.0, 3.3, 1234.5])
def test_search_brackets_threshold(threshold):
    found = largest_certified(fake(threshold), rel_tol=1e-4)
    assert found.w_star <= threshold < found.w_fail
    assert found.w_fail - found.w_star <= 1e-4 * found.w_fail
    assert found.certificate.certified


def test_search_when_nothing_certifies():
    found = largest_certified(lambda w: fake(-1.0)(w))
    assert found.w_star == 0.0 and found.certificate is None


def test_parse_levels():
    assert parse_levels("50") == [50.0]
    assert parse_levels("10,20,50") == [10.0, 20.0, 50.0]
    assert parse_levels("10:100:5") == [10.0 + 5 * i for i in range(19)]
    for bad in ("", "a", "10:5:1", "0", "-3", "1:2", "nan", "inf"):
        with pytest.raises(ValueError):
            parse_levels(bad)


@pytest.mark.parametrize("seed", range(12))
def test_algorithm1_certifies_at_least_lemma1_on_random_cases(seed):
    # Theorem 2: Lemma 1's conditions imply Theorem 1's.
    problem = random_problem(seed)
    limits = Limits(np.full(problem.plant.n, 2.0), np.full(problem.plant.p, np.inf), np.full(1, np.inf))
    from dataclasses import replace

    problem = replace(problem, limits=limits)
    setup = prepare(problem)
    star = {}
    for name in ("alg1", "lemma1", "lemma1-sampled"):
        star[name] = largest_certified(lambda w: METHODS[name](replace(problem, w_inf=w), setup), rel_tol=1e-3).w_star
    assert star["alg1"] >= star["lemma1"] * (1 - 2e-3)
    # (Not asserted against lemma1-sampled: its gain is a lower bound, so its "certificate" can
    # claim more than any sound method, Algorithm 1 included.)
    # The certified gain is an upper bound of the sampled one, so it never certifies more.
    assert star["lemma1"] <= star["lemma1-sampled"] * (1 + 2e-3)


def test_a_limit_the_equilibrium_already_breaks_has_no_w_star():
    """The double integrator rests away from 0 (its clone has pi(0) != 0): a limit below |x*|
    fails even at w = 0. Its w* is None, not 0 (which would read as 'certified at 0'), and the
    best certified level skips it; a limit above |x*| still gets a positive w*."""
    from pathlib import Path

    from nncert_cli import api

    spec = Path(__file__).resolve().parents[2] / "specs" / "double-integrator.yaml"
    doc = api.bisect(str(spec), [0.01, 1.0], methods=["alg1"]).to_dict()
    low, high = doc["results"]
    assert low["methods"]["alg1"]["w_star"] is None and low["best_certified"] is None
    assert "exceeds its limit" in low["methods"]["alg1"]["reason_at_w_fail"]
    assert high["methods"]["alg1"]["w_star"] > 0 and high["best_certified"] == high["methods"]["alg1"]["w_star"]
