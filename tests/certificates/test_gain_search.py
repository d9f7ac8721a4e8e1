"""The sound-score search for tight's K (tight.search_gain): it keeps the K whose sound residual
bound drives the smallest bounds, leaves a K that is already exact alone, and whatever K it
picks the certificate still holds under attack."""

from __future__ import annotations

import numpy as np
import pytest

from nncert_cli.attacks.search import AttackSettings, attack
from nncert_cli.certificates import tight
from nncert_cli.certificates.tight import fit_gain, search_gain, sound_score, tight_certificate
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Limits, Problem
from nncert_cli.loop.setup import prepare
from nncert_cli.policy.network import make_policy

SETTINGS = AttackSettings(pgd_steps=6, adjoint_steps=3, square_freqs=6, square_phases=2)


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


def test_the_search_keeps_the_lowest_sound_score():
    searched = 0
    for seed in (0, 1):  # seed 0: the bound proves the least-squares estimate; seed 1: it does not
        problem = kinked_loop(seed)
        setup = prepare(problem)
        K_ls, _ = fit_gain(problem, setup, setup.K_d, search=False)
        K, history = search_gain(problem, setup, K_ls)
        scores = [h["score"] for h in history]
        assert all(h["sound"] for h in history)
        assert scores[0] == sound_score(problem, setup, K_ls)[0]
        chosen = [h["score"] for h in history if np.array_equal(h["K"], K)]
        # The chosen K's score is the start's or lower, and no gain tried beat it by the step rule.
        assert chosen and chosen[0] <= scores[0]
        assert all(s >= chosen[0] * (1.0 - tight.SEARCH_GAIN) for s in scores)
        searched += len(history) > 1  # the bound did not prove K_ls's estimate: gains were tried
    assert searched >= 1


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
def test_searched_certificates_hold_under_attack(monkeypatch):
    # Loops where the search moves K away from the least-squares fit: the certificate with the
    # searched K is attacked at its level, and no attack leaves its bounds.
    moved, worst = 0, 0.0
    for seed in range(6):
        problem = kinked_loop(seed)
        setup = prepare(problem)
        K_ls, _ = fit_gain(problem, setup, setup.K_d, search=False)
        K, _ = search_gain(problem, setup, K_ls)
        moved += not np.array_equal(K, K_ls)
        cert = tight_certificate(problem, setup=setup, with_support=False)
        assert cert.certified, (seed, cert.reason)
        worst = max(worst, _attacked(problem, cert))
    assert moved >= 2  # the search is exercised, not skipped
    assert worst > 0.3  # the attacks reach the bounds' scale: the check can fail


def test_a_searched_certificate_holds_under_attack():
    problem = kinked_loop(1, w=0.3)
    cert = tight_certificate(problem, with_support=False)
    assert cert.certified, cert.reason
    assert tight.SEARCH_STEPS > 0
    assert _attacked(problem, cert) > 0.3


def test_a_bound_that_proves_the_estimate_stops_the_search():
    # pi(y) = relu(y) on x+ = 0.5 x + w, y = x + w, K = 0.5: the residual 0.5 |e| is not zero
    # (the network is not linear on Y), but one CROWN pass over Y bounds it exactly, so the
    # sound bound proves K's estimate and there is nothing for another K to gain.
    plant = make_plant([[0.5]], [[0.0]], B_w=[[1.0]], D_w=[[1.0]])
    policy = make_policy([(np.array([[1.0]]), np.zeros(1)), (np.array([[1.0]]), np.zeros(1))])
    problem = Problem(plant, policy, Limits.none(plant), 0.2)
    setup = prepare(problem)
    K = np.array([[0.5]])
    score, at = sound_score(problem, setup, K)
    assert at is not None and at["proved"] and np.isfinite(score)
    K_out, history = search_gain(problem, setup, K)
    assert np.array_equal(K_out, K) and len(history) == 1
