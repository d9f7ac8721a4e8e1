"""The sound-score search for tight's K (tight.search_gain): it keeps the K whose sound residual
bound drives the smallest bounds, leaves a K that is already exact alone, and whatever K it
picks the certificate still holds under attack."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from nncert_cli.attacks.search import AttackSettings, attack
from nncert_cli.certificates import tight
from nncert_cli.certificates.tight import fit_gain, search_gain, sound_score, tight_certificate
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Limits, Problem
from nncert_cli.loop.setup import prepare
from nncert_cli.policy.network import make_policy

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "soundness"))
from test_soundness import random_general_loop  # noqa: E402

SETTINGS = AttackSettings(pgd_steps=6, adjoint_steps=3, square_freqs=6, square_phases=2)
# Loops of the soundness suite on which the bound over Y is looser than the residual seen in it
# (deeper networks, 4 states), so that the search runs: on seed 3 it moves K.
SEARCHED, MOVED = (0, 2, 3, 6, 11), 3


def kinked_loop(seed: int, k: int = 6, w: float = 0.4) -> Problem:
    """The double integrator with an LQR-like gain and k neurons of total slope 0.6 whose kinks
    lie inside Y (several linear pieces: the least-squares K is not the best for the bound)."""
    rng = np.random.default_rng(seed)
    A = np.array([[1.0, 1.0], [0.0, 1.0]])
    B = np.array([[0.5], [1.0]])
    K = np.array([[-0.4, -1.0]])
    a = rng.normal(size=(k, 2))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    W1 = np.vstack([K, a])
    b1 = np.concatenate([[50.0], -rng.uniform(0.05, 0.6, size=k)])
    W2 = np.hstack([[[1.0]], np.full((1, k), 0.6 / k) * rng.choice([-1.0, 1.0], size=(1, k))])
    plant = make_plant(A, B, D_w=[[1.0], [0.0]])
    return Problem(plant, make_policy([(W1, b1), (W2, np.array([-50.0]))]), Limits.none(plant), w)


@pytest.mark.slow  # 4 inputs: each sound score splits neurons where the tiles run out (5-15 s in all)
@pytest.mark.parametrize("seed", [0, MOVED])
def test_the_search_keeps_the_lowest_sound_score(seed):
    problem = random_general_loop(seed)
    setup = prepare(problem)
    K_ls, _ = fit_gain(problem, setup, setup.K_d, search=False)
    K, history = search_gain(problem, setup, K_ls)
    scores = [h["score"] for h in history]
    assert len(history) > 1 and all(h["sound"] for h in history)  # the bound is loose: gains were tried
    assert scores[0] == sound_score(problem, setup, K_ls)[0]
    chosen = [h["score"] for h in history if np.array_equal(h["K"], K)]
    # The chosen K's score is the start's or lower, and no gain tried beat it by the step rule.
    assert chosen and chosen[0] <= scores[0]
    assert all(s >= chosen[0] * (1.0 - tight.SEARCH_GAIN) for s in scores)
    if seed == MOVED:
        assert not np.array_equal(K, K_ls) and chosen[0] < scores[0] * (1.0 - tight.SEARCH_GAIN)


def test_a_bound_that_meets_the_residual_on_the_double_integrator_stops_the_search():
    # Two dimensions, one hidden layer: the tiles bound the residual to within 1% of what is seen.
    problem = kinked_loop(0)
    setup = prepare(problem)
    K_ls, _ = fit_gain(problem, setup, setup.K_d, search=False)
    K, history = search_gain(problem, setup, K_ls)
    assert np.array_equal(K, K_ls) and len(history) == 1 and history[0]["score"] < np.inf


def test_an_exact_k_is_left_alone():
    # pi(y) = K y exactly (a pass-through neuron): the least-squares K is exact, nothing is tried.
    plant = make_plant([[1.0, 1.0], [0.0, 1.0]], [[0.5], [1.0]], D_w=[[1.0], [0.0]])
    K = np.array([[-0.4, -1.0]])
    policy = make_policy([(K, np.array([50.0])), (np.eye(1), np.array([-50.0]))])
    problem = Problem(plant, policy, Limits.none(plant), 0.3)
    K_out, history = search_gain(problem, prepare(problem), K)
    assert np.array_equal(K_out, K) and len(history) == 1


def test_a_k_that_does_not_stabilise_scores_infinite():
    problem = kinked_loop(0)
    assert sound_score(problem, prepare(problem), np.array([[0.0, 0.0]]))[0] == np.inf


def _attacked(problem: Problem, cert) -> float:
    """The largest attack peak over the certified bound (sign and pgd on every state)."""
    worst = 0.0
    for i in range(problem.plant.n):
        for name in ("sign", "pgd"):
            res = attack(problem, ("x", i), name, T=300, settings=SETTINGS)
            assert np.all(res.peaks["x"] <= cert.x_bar), (name, i, res.peaks["x"], cert.x_bar)
            assert np.all(res.peaks["u"] <= cert.u_bar), (name, i)
            worst = max(worst, float(np.max(res.peaks["x"] / cert.x_bar)))
    return worst


@pytest.mark.slow
def test_searched_certificates_hold_under_attack():
    # Loops where the search runs: the certificate with the searched K is attacked at its level,
    # and no attack leaves its bounds.
    certified, worst = 0, 0.0
    for seed in SEARCHED:
        problem = random_general_loop(seed)
        cert = tight_certificate(problem, with_support=False)
        if not cert.certified:
            continue
        certified += 1
        worst = max(worst, _attacked(problem, cert))
    assert certified >= 3
    assert worst > 0.2  # the attacks reach the bounds' scale: the check can fail


@pytest.mark.slow
def test_a_searched_certificate_holds_under_attack():
    problem = random_general_loop(MOVED)
    cert = tight_certificate(problem, with_support=False)
    assert cert.certified, cert.reason
    assert _attacked(problem, cert) > 0.2
