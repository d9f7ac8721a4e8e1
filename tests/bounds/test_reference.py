"""Reference cases derivable by hand."""

import numpy as np
import pytest

from nncert_cli.bounds.crown import crown, ibp
from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.certificates.lemma1 import lemma1
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Limits, Problem
from nncert_cli.policy.activations import RELU
from nncert_cli.policy.network import Network, make_policy


def linear_relu_policy(k: float):
    """pi(y) = k y exactly for |k y| < 100: one always-active neuron, so CROWN is exact."""
    return make_policy([(np.array([[k]]), np.array([100.0])), (np.array([[1.0]]), np.array([-100.0]))])


@pytest.mark.parametrize("a, b, k", [(1.2, 1.0, -0.7), (0.3, 2.0, -0.4), (-1.1, 1.0, 1.5)])
def test_scalar_plant_linear_policy_closed_form(a, b, k):
    # x+ = a x + b u, y = x + w, u = k y: x+ = a_cl x + b k w with a_cl = a + b k, so
    # x_bar = |b k| w / (1 - |a_cl|), y_bar = x_bar + w, u_bar = |k| y_bar.
    a_cl = a + b * k
    assert abs(a_cl) < 1
    w = 0.3
    plant = make_plant([[a]], [[b]], D_w=[[1.0]])
    limits = Limits(np.array([10.0]), np.array([np.inf]), np.array([np.inf]))
    cert = algorithm1(Problem(plant, linear_relu_policy(k), limits, w))
    x_bar = abs(b * k) * w / (1 - abs(a_cl))
    assert cert.status == "certified"
    assert cert.x_bar[0] == pytest.approx(x_bar, rel=1e-7)
    assert cert.x_bar[0] >= x_bar  # rounded outward, never below the exact value
    assert cert.y_bar[0] == pytest.approx(x_bar + w, rel=1e-7)
    # u_bar is taken over the box y_ref = (1 + eps) y_bar the network was certified on.
    assert cert.u_bar[0] == pytest.approx(abs(k) * (x_bar + w), rel=3e-6)
    assert cert.K[0, 0] == pytest.approx(k)


def test_scalar_plant_limit_just_below_bound_is_not_certified():
    plant = make_plant([[1.2]], [[1.0]], D_w=[[1.0]])
    x_bar = 0.7 * 0.3 / 0.5
    limits = Limits(np.array([x_bar * (1 - 1e-6)]), np.array([np.inf]), np.array([np.inf]))
    cert = algorithm1(Problem(plant, linear_relu_policy(-0.7), limits, 0.3))
    assert cert.status == "not_certified"
    # bound / limit = 1 / (1 - 1e-6): the reason says by how much, in percent.
    assert cert.reason == "x[0] bound exceeds its limit by 0.0001%"


def test_lemma1_on_linear_policy_has_zero_residual_gain():
    plant = make_plant([[1.2]], [[1.0]], D_w=[[1.0]])
    cert = lemma1(
        Problem(plant, linear_relu_policy(-0.7), Limits(np.array([10.0]), np.array([np.inf]), np.array([np.inf])), 0.3)
    )
    assert cert.status == "certified"
    assert cert.extras["gamma_pi"] == pytest.approx(0.0, abs=1e-9)
    # With gamma_pi = 0, Lemma 1's x bound is the L1 norm of Phi_xw times w: the same closed form.
    assert cert.x_bar[0] == pytest.approx(0.7 * 0.3 / 0.5, rel=1e-7)


def test_two_neuron_abs_net_bounds():
    # f(y) = relu(y) + relu(-y) = |y| over [-1, 1]. Both neurons are unstable with l = -1, u = 1:
    # upper relaxation 0.5 y + 0.5 each (sum: 1), adaptive lower slope 1 each (sum: y - y = 0).
    layers = ((np.array([[1.0], [-1.0]]), np.zeros(2)), (np.array([[1.0, 1.0]]), np.zeros(1)))
    layers = Network(layers, (RELU,))
    lb = crown(layers, np.zeros((1, 1)), np.ones((1, 1)))
    assert lb.K_U[0, 0, 0] == pytest.approx(0.0) and lb.b_U[0, 0] == pytest.approx(1.0)
    assert lb.K_L[0, 0, 0] == pytest.approx(0.0) and lb.b_L[0, 0] == pytest.approx(0.0)
    lo, hi = ibp(layers, np.zeros((1, 1)), np.ones((1, 1)))
    assert (lo[0, 0], hi[0, 0]) == (0.0, 2.0)


def test_clip_is_exact_as_relu_layers():
    # clip(2 y, -1, 1) over |y| <= 0.25 never saturates: CROWN must return the line 2 y exactly.
    policy = make_policy([(np.array([[2.0]]), np.zeros(1))], clip=([-1.0], [1.0]))
    lb = crown(policy, np.zeros((1, 1)), np.full((1, 1), 0.25))
    assert lb.K_U[0, 0, 0] == pytest.approx(2.0) and lb.K_L[0, 0, 0] == pytest.approx(2.0)
    assert lb.upper[0, 0] == pytest.approx(0.5) and lb.lower[0, 0] == pytest.approx(-0.5)
    # Over |y| <= 10 it saturates: bounds stay inside the clip.
    lb = crown(policy, np.zeros((1, 1)), np.full((1, 1), 10.0))
    assert lb.upper[0, 0] <= 1.0 + 1e-12 and lb.lower[0, 0] >= -1.0 - 1e-12
