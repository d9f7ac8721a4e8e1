"""The plant's constant term: x+ = A x + B u + offset (or x' = A x + B u + offset before the
zero-order hold). It moves the equilibrium only; deviations from x* follow the same dynamics, so
every method certifies them unchanged; the simulator, the search engine and the attacks run it."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from nncert_cli.attacks.affine_piece import simulate_search
from nncert_cli.attacks.search import attack
from nncert_cli.certificates.methods import METHODS
from nncert_cli.errors import SpecError
from nncert_cli.loop.equilibrium import find_equilibrium
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Limits, Problem
from nncert_cli.loop.setup import prepare
from nncert_cli.loop.simulate import closed_loop, simulate
from nncert_cli.policy.network import make_policy
from nncert_cli.spec.matrices import discretise

INF = np.array([np.inf])


def affine_policy(K, u0=0.0):
    K = np.atleast_2d(np.asarray(K, dtype=np.float64))
    return make_policy([(K, np.array([100.0])), (np.array([[1.0]]), np.array([-100.0 + u0]))])


def relu_policy(seed: int = 0):
    """A small ReLU network with kinks near x* (so the attacks leave the base piece)."""
    rng = np.random.default_rng(seed)
    return make_policy(
        [(rng.normal(size=(8, 2)), rng.normal(scale=0.3, size=8)), (0.05 * rng.normal(size=(1, 8)), np.zeros(1))]
    )


def test_equilibrium_solves_with_the_offset():
    # x+ = 0.5 x + u + 2, u = -0.2 x + 0.1: x* = 0.3 x* + 2.1 -> x* = 3.
    plant = make_plant([[0.5]], [[1.0]], offset=[2.0])
    eq = find_equilibrium(plant, affine_policy([[-0.2]], 0.1))
    assert eq.converged and eq.x_star[0] == pytest.approx(3.0, rel=1e-12)
    assert abs(eq.residual[0]) <= eq.r_bound[0] < 1e-12


def test_offset_only_moves_x_star_every_method():
    """The certified deviation bounds equal those of the same loop without the offset."""
    kw = dict(B_w=[[1.0], [0.5]], C=np.eye(2))
    A = np.array([[0.9, 0.2], [0.0, 0.7]])
    limits = Limits(np.full(2, 50.0), np.full(2, np.inf), INF)
    policy = affine_policy([[-0.1, -0.3]])
    plain = Problem(make_plant(A, [[0.0], [1.0]], **kw), policy, limits, 0.2)
    moved = Problem(make_plant(A, [[0.0], [1.0]], **kw, offset=[0.3, -0.2]), policy, limits, 0.2)
    for method in ("alg1", "support", "tight", "lemma1"):
        a, b = METHODS[method](plain, prepare(plain)), METHODS[method](moved, prepare(moved))
        assert a.certified and b.certified, (method, a.reason, b.reason)
        x_star = b.equilibrium.x_star
        assert np.linalg.norm(x_star) > 1.0
        # x* solves x* = A x* + B pi(x*) + c exactly (to rounding)
        assert np.allclose(x_star, A @ x_star + moved.plant.B @ policy(x_star[None])[0] + [0.3, -0.2])
        lo, hi = b.sides["x"]
        assert hi - x_star == pytest.approx(a.x_bar, rel=1e-6)
        assert x_star - lo == pytest.approx(a.x_bar, rel=1e-6)


def test_simulation_is_the_direct_recursion():
    """simulate (and the attack's search engine) against x+ = A x + B pi(C x + D_w w) + B_w w + c."""
    A = np.array([[0.95, 0.1], [-0.1, 0.9]])
    plant = make_plant(A, [[0.0], [1.0]], B_w=[[0.2], [0.0]], D_w=[[1.0], [0.0]], offset=[0.05, -0.02])
    policy = relu_policy()
    problem = Problem(plant, policy, Limits(np.full(2, np.inf), np.full(2, np.inf), INF), 0.5)
    loop = closed_loop(problem)
    rng = np.random.default_rng(1)
    w = rng.uniform(-0.5, 0.5, (3, 300, 1))
    traj = simulate(loop, w)
    x = np.broadcast_to(loop.x0, (3, 2)).copy()
    for t in range(300):
        y = x @ plant.C.T + w[:, t] @ plant.D_w.T
        u = policy(y)
        np.testing.assert_allclose(traj.u[:, t], u, rtol=0, atol=1e-12)
        x = x @ A.T + u @ plant.B.T + w[:, t] @ plant.B_w.T + plant.offset
        np.testing.assert_allclose(traj.x[:, t + 1], x, rtol=0, atol=1e-12)
    # At w = 0 the loop rests at x*: the offset is balanced there, not drifting away.
    rest = simulate(loop, np.zeros((200, 1)))
    np.testing.assert_allclose(rest.x[0, -1], loop.x0, atol=1e-10)
    # The search engine (the base affine piece by convolution) agrees to rounding.
    fast = simulate_search(loop, w)
    np.testing.assert_allclose(fast.x, traj.x, rtol=0, atol=1e-9)


def test_attack_on_an_offset_plant_reports_the_real_loop():
    A = np.array([[0.95, 0.1], [-0.1, 0.9]])
    plant = make_plant(A, [[0.0], [1.0]], D_w=[[1.0], [0.0]], offset=[0.05, -0.02])
    problem = Problem(plant, relu_policy(), Limits(np.full(2, np.inf), np.full(2, np.inf), INF), 0.3)
    res = attack(problem, ("x", 0), "pgd", T=300)
    again = simulate(closed_loop(problem), res.w)
    assert float(np.abs(again.x[0, :, 0]).max()) == res.max_deviation
    assert res.equilibrium_value == pytest.approx(prepare(problem).equilibrium.x_star[0])


def test_continuous_offset_is_held_like_the_input():
    """x' = A x + B u + c sampled with a zero-order hold: c_d = int_0^dt e^(A s) ds c, the column
    a constant input 1 gets (the block-exponential identity)."""
    A = np.array([[0.0, 1.0], [-2.0, -0.5]])
    c = np.array([0.3, -1.0])
    plant = make_plant(A, [[0.0], [1.0]], offset=c)
    dt = 0.1
    d = discretise(plant, dt)
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2] = A, c
    expected = scipy.linalg.expm(M * dt)[:2, 2]
    np.testing.assert_allclose(d["offset"], expected, rtol=1e-10, atol=1e-14)
    # A pure integrator: dt c.
    d = discretise(make_plant([[0.0]], [[1.0]], offset=[2.0]), 0.25)
    assert d["offset"][0] == pytest.approx(0.5, rel=1e-12)


def test_offset_of_the_wrong_length_is_refused():
    with pytest.raises(SpecError, match=r"offset: expected 2 entries \(one per state\), got 3x1"):
        make_plant(np.eye(2), [[0.0], [1.0]], offset=[1.0, 2.0, 3.0])
