"""Floating-point soundness: the certificate speaks of the float64 policy that actually runs.

Each case sits on a rounding boundary: an exactly saturated output under a quantiser, a very
high-gain clip, a network whose activations are huge. The simulated loop must never leave the
certified bounds."""

import numpy as np
import pytest

from nncert_cli.bounds import crown
from nncert_cli.certify import algorithm1
from nncert_cli.errors import PolicyError
from nncert_cli.lipschitz import lemma1
from nncert_cli.plant import make_plant
from nncert_cli.policy import Quantiser, make_policy
from nncert_cli.problem import Limits, Problem
from nncert_cli.simulate import closed_loop, simulate
from nncert_cli.support import support_certificate

METHODS = (algorithm1, support_certificate)


def two_relu_gain(g: float):
    """v = g y as relu(g y) - relu(-g y)."""
    return [(np.array([[g], [-g]]), np.zeros(2)), (np.array([[1.0, -1.0]]), np.zeros(1))]


def peaks(problem, w):
    traj = simulate(closed_loop(problem), w)
    return np.abs(traj.x).max(), np.abs(traj.u).max()


def test_saturated_output_on_a_rounding_boundary_cannot_jump_a_level():
    # clip hi = 0.3 is where floor(v / 0.1) * 0.1 steps; a ReLU-form clip would overshoot 0.3 by an
    # ulp and floor to 0.3 where exact arithmetic gives 0.2 (or the other way round).
    policy = make_policy(two_relu_gain(-10.0), clip=([-0.2], [0.3]), quantiser=Quantiser(step=0.1, rule="floor"))
    y = np.linspace(-1, 1, 200_001)[:, None]
    lb = crown(policy, np.zeros((1, 1)), np.ones((1, 1)))
    u = policy(y)
    assert lb.lower[0, 0] <= u.min() and u.max() <= lb.upper[0, 0]
    plant = make_plant([[0.5]], [[0.1]], B_w=[[1.0]])
    problem = Problem(plant, policy, Limits(np.array([np.inf]), np.array([np.inf]), np.array([0.25])), 1.0)
    w = np.random.default_rng(0).uniform(-1, 1, (16, 500, 1))
    traj = simulate(closed_loop(problem), w)
    # The runs drive the clip to its edge, where the float arithmetic decides the level.
    assert policy._clipped(traj.y.reshape(-1, 1)).max() == 0.3
    certs = [method(problem) for method in METHODS]
    assert any(cert.certified for cert in certs)  # otherwise the check below proves nothing
    u_max = np.abs(traj.u).max()
    for cert in certs:
        assert not cert.certified or u_max <= cert.u_bar[0]


@pytest.mark.parametrize("gain", [1e6, 1e12])
def test_high_gain_clip_never_overshoots_its_bound(gain):
    policy = make_policy(two_relu_gain(gain), clip=([-0.3], [0.3]))
    plant = make_plant([[0.5]], [[0.1]], B_w=[[1.0]])
    problem = Problem(plant, policy, Limits.none(plant), 1.0, K_d=np.zeros((1, 1)))
    w = np.random.default_rng(1).choice([-1.0, 1.0], (8, 400, 1))
    x_max, u_max = peaks(problem, w)
    for cert in (algorithm1(problem, K=np.zeros((1, 1))), support_certificate(problem)):
        assert cert.certified
        assert x_max <= cert.x_bar[0] and u_max <= cert.u_bar[0]


def test_huge_activations_are_covered_by_the_float_error_bound():
    # pi(y) = -0.5 y exactly in real arithmetic, but through activations of 1e8 in float64.
    big = 1e8
    policy = make_policy([(np.array([[1.0]]), np.array([big])), (np.array([[-0.5]]), np.array([0.5 * big]))])
    plant = make_plant([[0.9]], [[1.0]], B_w=[[1.0]])
    for w0 in np.linspace(0.3, 0.31, 11):
        problem = Problem(plant, policy, Limits.none(plant), float(w0))
        x_max, _ = peaks(problem, np.full((1, 400, 1), w0))
        for cert in (algorithm1(problem), support_certificate(problem), lemma1(problem)):
            assert cert.certified and x_max <= cert.x_bar[0]


def test_clip_outside_the_levels_is_refused():
    with pytest.raises(PolicyError, match="outside the quantisation levels"):
        make_policy(two_relu_gain(1.0), clip=([2.0], [3.0]), quantiser=Quantiser(levels=(0.0, 1.0)))


def test_unsorted_levels_have_the_right_error_range():
    assert Quantiser(levels=(0.0, 1.0, -5.0)).error_range == (-2.5, 2.5)


def test_sampled_lemma1_is_never_a_proof():
    plant = make_plant([[0.5]], [[1.0]], D_w=[[1.0]])
    policy = make_policy([(np.array([[-0.1]]), np.array([10.0])), (np.array([[1.0]]), np.array([-10.0]))])
    cert = lemma1(Problem(plant, policy, Limits.none(plant), 0.1), gamma="sampled")
    assert cert.claims and not cert.sound and not cert.certified
