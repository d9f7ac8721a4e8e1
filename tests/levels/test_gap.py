"""Both sides of the gap: no certified level may exceed a level an attack breaks, and the K
search never returns a K worse than the one it started from."""

import json
from dataclasses import replace

import numpy as np
from click.testing import CliRunner

from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.cli.main import main
from nncert_cli.levels.ksearch import tune_k
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Limits, Problem
from nncert_cli.loop.setup import prepare
from nncert_cli.loop.transfer import closed_loop_matrix, spectral_radius
from tests.bounds.test_reference import linear_relu_policy


def test_bisect_gap_on_the_shipped_case_is_never_below_one():
    result = CliRunner().invoke(main, ["bisect", "--xlim", "10,50", "--method", "alg1,support,attack-sign", "--json"])
    assert result.exit_code == 0, result.stderr
    doc = json.loads(result.stdout)
    for entry in doc["results"]:
        assert entry["best_certified"] == max(entry["methods"][m]["w_star"] for m in ("alg1", "support"))
        assert entry["smallest_breaking"] == entry["methods"]["attack-sign"]["w_break"]
        # Certified below, broken above: a ratio under 1 would mean an unsound certificate.
        assert entry["gap_ratio"] >= 1.0
    # At x_lim = 10 the loop stays linear: the question is settled to the tolerance.
    assert doc["results"][0]["gap_ratio"] < 1.01


def test_tune_k_never_returns_a_worse_K_and_improves_a_poor_start():
    # pi(y) = -0.7 y exactly, x+ = 1.2 x + u, y = x + w: with K fixed away from -0.7 the residual
    # u0 = (-0.7 - K) y costs certified level, so the search must move K towards -0.7.
    plant = make_plant([[1.2]], [[1.0]], D_w=[[1.0]])
    problem = Problem(
        plant, linear_relu_policy(-0.7), Limits(np.array([1.0]), np.array([np.inf]), np.array([np.inf])), 0.1
    )
    setup = prepare(problem)

    def certify_with_k(K, w):
        return algorithm1(replace(problem, w_inf=w), K=K, setup=setup)

    poor = np.array([[-0.45]])
    assert spectral_radius(closed_loop_matrix(plant, poor)) < 1
    found = tune_k(certify_with_k, plant, poor, budget=40)
    assert found.w_star > 1.2 * found.w_start
    assert abs(found.K[0, 0] + 0.7) < abs(poor[0, 0] + 0.7)
    assert spectral_radius(closed_loop_matrix(plant, found.K)) < 1
    # From the best K there is nothing to gain.
    best = tune_k(certify_with_k, plant, np.array([[-0.7]]), budget=20)
    assert best.w_star >= best.w_start and abs(best.K[0, 0] + 0.7) < 1e-2
