"""Quantised and saturated policies: the same output pipeline in bounds, simulation and attacks."""

import numpy as np
import pytest

from nncert_cli.attacks.montecarlo import montecarlo
from nncert_cli.attacks.search import attack
from nncert_cli.bounds.crown import crown
from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.certificates.lemma1 import lemma1
from nncert_cli.loop.simulate import closed_loop, simulate
from nncert_cli.policy.network import Quantiser, make_policy
from nncert_cli.spec.loader import load_spec

QUANTISED = "specs/cartpole-quantised.yaml"


def test_quantised_spec_loads_with_its_quantiser():
    spec = load_spec(QUANTISED)
    assert spec.policy.quantiser == Quantiser(step=0.01, rule="nearest")
    assert not spec.policy.is_lipschitz


def test_lemma1_refuses_a_quantised_policy():
    cert = lemma1(load_spec(QUANTISED).with_w(0.1).problem)
    assert cert.status == "inconclusive" and cert.reason == "policy not Lipschitz"


def test_quantised_certificate_holds_in_simulation_with_the_same_pipeline():
    spec = load_spec(QUANTISED).with_w(1.0)
    cert = algorithm1(spec.problem)
    assert cert.certified
    rng = np.random.default_rng(0)
    loop = closed_loop(spec.problem, x0=cert.equilibrium.x_star)
    w = spec.problem.w_inf * rng.choice([-1.0, 1.0], size=(32, 2000, 1))
    traj = simulate(loop, w)
    u = traj.signal("u")
    # The simulated control is on the 0.01 N grid: the simulator applies the spec's quantiser.
    assert np.allclose(u / 0.01, np.round(u / 0.01), atol=1e-9)
    assert np.abs(u).max() <= cert.u_bar[0]
    assert np.abs(traj.signal("x")).max(axis=(0, 1))[2] <= cert.x_bar[2]
    for method in ("sign", "pgd"):
        res = attack(spec.problem, ("x", 2), method, T=2500)
        assert res.max_deviation <= cert.x_bar[2]
    mc = montecarlo(spec.problem, ("x", 2), steps=100_000, seed=1)
    assert mc.max_abs <= cert.x_bar[2]


def test_quantisation_costs_certified_level_but_never_soundness():
    continuous = load_spec("specs/cartpole.yaml").with_w(2.0)
    quantised = load_spec(QUANTISED).with_w(2.0)
    a, b = algorithm1(continuous.problem), algorithm1(quantised.problem)
    assert a.certified
    # The rounding error is a persistent extra input: the quantised box is never smaller.
    if b.certified:
        assert b.x_bar[2] >= a.x_bar[2]


@pytest.mark.parametrize("rule", ["nearest", "floor", "ceil"])
def test_quantised_bounds_contain_every_sampled_output(rule):
    rng = np.random.default_rng(3)
    layers = [(rng.normal(size=(8, 2)), rng.normal(size=8)), (rng.normal(size=(1, 8)), rng.normal(size=1))]
    policy = make_policy(layers, quantiser=Quantiser(step=0.25, rule=rule), clip=([-1.0], [1.5]))
    center, radius = np.zeros((1, 2)), np.ones((1, 2))
    lb = crown(policy, center, radius)
    y = rng.uniform(-1, 1, size=(5000, 2))
    u = policy(y)
    assert np.all(u >= lb.lower[0] - 1e-12) and np.all(u <= lb.upper[0] + 1e-12)
    assert np.all(u <= y @ lb.K_U[0].T + lb.b_U[0] + 1e-12) and np.all(u >= y @ lb.K_L[0].T + lb.b_L[0] - 1e-12)


def test_clipped_policy_bounds_never_exceed_the_clip():
    rng = np.random.default_rng(4)
    layers = [(rng.normal(size=(16, 3)) * 5, rng.normal(size=16)), (rng.normal(size=(2, 16)) * 5, rng.normal(size=2))]
    policy = make_policy(layers, clip=([-1.0, -2.0], [1.0, 0.5]))
    lb = crown(policy, np.zeros((4, 3)), np.full((4, 3), 10.0))
    assert np.all(lb.upper <= np.array([1.0, 0.5])) and np.all(lb.lower >= np.array([-1.0, -2.0]))


def test_explicit_levels_round_to_nearest_and_bound_soundly():
    policy = make_policy([(np.array([[3.0]]), np.zeros(1))], quantiser=Quantiser(levels=(-1.0, 0.0, 0.5, 2.0)))
    y = np.linspace(-2, 2, 4001)[:, None]
    u = policy(y)
    assert set(np.unique(u)) <= {-1.0, 0.0, 0.5, 2.0}
    lb = crown(policy, np.zeros((1, 1)), np.full((1, 1), 2.0))
    assert lb.lower[0, 0] == -1.0 and lb.upper[0, 0] == 2.0
    assert np.all(u <= y @ lb.K_U[0].T + lb.b_U[0] + 1e-12) and np.all(u >= y @ lb.K_L[0].T + lb.b_L[0] - 1e-12)
