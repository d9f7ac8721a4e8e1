"""The closed-loop simulator: hand-computed loops, the real network in the loop, the numpy and
torch engines agreeing, the nonlinear cart-pole, model-error realisations, and its errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nncert_cli.errors import ArgumentError, SpecError
from nncert_cli.loop import cartpole
from nncert_cli.loop.equilibrium import find_equilibrium
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Limits, Problem
from nncert_cli.loop.simulate import (
    broken_limits,
    closed_loop,
    policy_forward,
    rest_value,
    simulate,
    simulate_torch,
)
from nncert_cli.policy.network import Quantiser, make_policy
from nncert_cli.spec.loader import load_spec


def linear_policy(K, offset: float = 10.0, **kw):
    """relu(K y + offset) - offset = K y for |K y| < offset: a ReLU net that is linear near 0."""
    K = np.atleast_2d(np.asarray(K, dtype=np.float64))
    m = K.shape[0]
    return make_policy([(K, np.full(m, offset)), (np.eye(m), np.full(m, -offset))], **kw)


def random_net(rng, p, m, hidden=6, scale=0.3, **kw):
    layers = [
        (scale * rng.standard_normal((hidden, p)), 0.1 * rng.standard_normal(hidden)),
        (scale * rng.standard_normal((hidden, hidden)), 0.1 * rng.standard_normal(hidden)),
        (scale * rng.standard_normal((m, hidden)), 0.1 * rng.standard_normal(m)),
    ]
    return make_policy(layers, **kw)


def problem_of(plant, policy, w_inf=0.0):
    return Problem(plant=plant, policy=policy, limits=Limits.none(plant), w_inf=w_inf)


def test_one_state_loop_by_hand():
    # x+ = 0.9 x + 0.5 u + w, u = -0.6 x: x+ = 0.6 x + w; under w = 1 from 0: x[t] = (1 - 0.6^t) / 0.4.
    plant = make_plant([[0.9]], [[0.5]], B_w=[[1.0]])
    loop = closed_loop(problem_of(plant, linear_policy([[-0.6]])))
    traj = simulate(loop, np.ones((30, 1)))
    t = np.arange(31)
    np.testing.assert_allclose(traj.x[0, :, 0], (1 - 0.6**t) / 0.4, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(traj.u[0, :, 0], -0.6 * traj.x[0, :-1, 0], rtol=1e-13, atol=1e-14)
    assert traj.x.shape == (1, 31, 1) and traj.y.shape == (1, 30, 1) and traj.u.shape == (1, 30, 1)


def test_measurement_attack_enters_through_the_policy():
    # y = x + w, u = -0.5 y, x+ = x + u: with w = 1 and x0 = 0, x[1] = -0.5, x[2] = -0.75, ...
    plant = make_plant([[1.0]], [[1.0]], D_w=[[1.0]])
    traj = simulate(closed_loop(problem_of(plant, linear_policy([[-0.5]]))), np.ones((3, 1)))
    np.testing.assert_allclose(traj.y[0, :, 0], [1.0, 0.5, 0.25])
    np.testing.assert_allclose(traj.x[0, :, 0], [0.0, -0.5, -0.75, -0.875])


def test_the_real_network_saturates_and_quantises():
    plant = make_plant([[0.5]], [[1.0]], B_w=[[1.0]])
    sat = linear_policy([[-2.0]], clip=(-0.3, 0.3))
    traj = simulate(closed_loop(problem_of(plant, sat)), np.full((50, 1), 5.0))
    assert np.all(np.abs(traj.u) <= 0.3 + 1e-15)
    assert np.isclose(traj.u[0, -1, 0], -0.3)  # the linear part would ask for far more
    q = linear_policy([[-0.7]])
    quant = make_policy([(W, b) for W, b in q.layers], quantiser=Quantiser(step=0.25))
    traj = simulate(closed_loop(problem_of(plant, quant)), np.random.default_rng(1).uniform(-1, 1, (40, 1)))
    np.testing.assert_allclose(traj.u / 0.25, np.round(traj.u / 0.25), atol=1e-12)


def test_starts_and_rests_at_the_equilibrium():
    # pi(0) != 0: the loop rests at x* != 0, and w = 0 keeps it there.
    plant = make_plant([[0.8, 0.1], [0.0, 0.7]], [[0.0], [1.0]], B_w=[[1.0], [0.0]])
    policy = random_net(np.random.default_rng(3), 2, 1)
    eq = find_equilibrium(plant, policy)
    assert eq.converged and np.abs(eq.x_star).max() > 1e-3
    loop = closed_loop(problem_of(plant, policy))
    np.testing.assert_array_equal(loop.x0, eq.x_star)
    traj = simulate(loop, np.zeros((100, 1)))
    np.testing.assert_allclose(traj.x[0], np.broadcast_to(eq.x_star, (101, 2)), atol=1e-12)
    assert rest_value(loop, "u", 0) == pytest.approx(float(eq.u_star[0]), abs=1e-12)


def test_batch_equals_one_at_a_time():
    rng = np.random.default_rng(0)
    plant = make_plant(
        0.5 * np.eye(3) + 0.1 * rng.standard_normal((3, 3)),
        rng.standard_normal((3, 2)),
        B_w=rng.standard_normal((3, 1)),
        C=rng.standard_normal((2, 3)),
        D_w=rng.standard_normal((2, 1)),
    )
    loop = closed_loop(problem_of(plant, random_net(rng, 2, 2)))
    w = rng.uniform(-1, 1, (4, 60, 1))
    batch = simulate(loop, w)
    for i in range(4):
        one = simulate(loop, w[i])
        np.testing.assert_allclose(one.x[0], batch.x[i], rtol=0, atol=1e-13)  # BLAS may round a batch differently


@pytest.mark.parametrize("quantised", [False, True])
def test_torch_engine_matches_numpy(quantised):
    rng = np.random.default_rng(5)
    plant = make_plant(
        0.6 * np.eye(3) + 0.1 * rng.standard_normal((3, 3)),
        rng.standard_normal((3, 1)),
        B_w=rng.standard_normal((3, 2)),
        D_w=rng.standard_normal((3, 2)),
    )
    policy = random_net(rng, 3, 1, clip=(-0.4, 0.4), quantiser=Quantiser(step=0.05) if quantised else None)
    loop = closed_loop(problem_of(plant, policy))
    w = rng.uniform(-1, 1, (3, 80, 2))
    ref = simulate(loop, w)
    x, y, u = simulate_torch(loop, torch.tensor(w))
    np.testing.assert_allclose(x.numpy(), ref.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(y.numpy(), ref.y, rtol=0, atol=1e-12)
    np.testing.assert_allclose(u.numpy(), ref.u, rtol=0, atol=1e-12)
    # The torch forward is the numpy policy: the same operations in the same order, so equal to
    # rounding (1e-14 allows for a BLAS kernel summing in another order).
    ys = rng.standard_normal((50, 3))
    np.testing.assert_allclose(policy.torch_forward(torch.tensor(ys)).numpy(), policy(ys), rtol=0, atol=1e-14)


def test_nonlinear_cartpole(case):
    spec = load_spec(case)
    with pytest.raises(ArgumentError, match="simulator"):
        closed_loop(spec.problem, plant="nonlinear", simulator=None)
    loop = closed_loop(spec.problem, plant="nonlinear", simulator="cartpole")
    lin = closed_loop(spec.problem)
    assert loop.name == "nonlinear"
    # One step is the Appendix B Euler model with u = pi(y).
    rng = np.random.default_rng(2)
    w = 1e-3 * rng.uniform(-1, 1, (5, 1, 1))
    traj = simulate(loop, w)
    u = spec.policy(loop.x0 + w[:, 0] @ spec.plant.D_w.T)
    np.testing.assert_allclose(traj.x[:, 1], cartpole.step(np.broadcast_to(loop.x0, (5, 4)), u[:, 0]), atol=1e-15)
    # Small angles: the nonlinear loop stays close to the linearised one.
    w = 20 * spec.scale * rng.uniform(-1, 1, (2, 400, 1))
    a, b = simulate(loop, w), simulate(lin, w)
    theta = np.abs(b.x[..., 2]).max()
    assert np.abs(a.x[..., 2] - b.x[..., 2]).max() < 1e-2 * theta
    x, _, _ = simulate_torch(loop, torch.tensor(w))
    np.testing.assert_allclose(x.numpy(), a.x, atol=1e-13)


def test_model_error_realisation_and_true_plant():
    rng = np.random.default_rng(7)
    A, B = 0.7 * np.eye(2), np.array([[0.0], [1.0]])
    plant = make_plant(A, B, B_w=[[1.0], [0.0]], B_d=np.eye(2), C_a=np.eye(2), Gamma=0.05 * np.ones((2, 2)))
    policy = linear_policy([[-0.2, -0.3]])
    prob = problem_of(plant, policy)
    w = rng.uniform(-1, 1, (60, 1))
    nominal = simulate(closed_loop(prob), w)
    np.testing.assert_array_equal(simulate(closed_loop(prob, Delta=np.zeros((2, 2))), w).x, nominal.x)
    Delta = 0.05 * np.array([[1.0, -1.0], [0.5, 1.0]])
    perturbed = simulate(closed_loop(prob, Delta=Delta), w)
    # d = Delta a, a = C_a x = x: the same as a true plant with A + Delta.
    true = make_plant(A + Delta, B, B_w=[[1.0], [0.0]])
    np.testing.assert_allclose(simulate(closed_loop(prob, true_plant=true), w).x, perturbed.x, atol=1e-14)
    # and as a hand-written step function
    step = lambda x, u, ww: x @ (A + Delta).T + u @ B.T + ww @ np.array([[1.0, 0.0]])  # noqa: E731
    np.testing.assert_allclose(simulate(closed_loop(prob, step=step), w).x, perturbed.x, atol=1e-14)
    assert not np.allclose(perturbed.x, nominal.x)
    with pytest.raises(SpecError, match="Delta: expected 2x2"):
        closed_loop(prob, Delta=np.zeros((1, 2)))
    with pytest.raises(SpecError, match="true plant"):
        closed_loop(prob, true_plant=make_plant(np.eye(3), np.ones((3, 1))))


def test_bad_inputs():
    plant = make_plant([[0.5]], [[1.0]], B_w=[[1.0]])
    prob = problem_of(plant, linear_policy([[-0.1]]))
    with pytest.raises(ArgumentError, match="^plant: "):
        closed_loop(prob, plant="analog")
    with pytest.raises(SpecError, match="attack sequence"):
        simulate(closed_loop(prob), np.zeros((10, 2)))
    with pytest.raises(SpecError, match="x0"):
        closed_loop(prob, x0=np.zeros(3))


def test_broken_limits_names_each_and_counts_divergence():
    limits = Limits(x=np.array([1.0, np.inf]), y=np.array([np.inf]), u=np.array([2.0]))
    assert broken_limits(limits, {"x": np.array([0.5, 9.0]), "y": np.array([1e9]), "u": np.array([2.0])}) == ()
    assert broken_limits(limits, {"x": np.array([[1.5, 0.0]]), "y": np.array([[0.0]]), "u": np.array([[3.0]])}) == (
        "x[0]",
        "u[0]",
    )
    assert broken_limits(limits, {"x": np.array([np.nan, 0.0]), "y": np.array([0.0]), "u": np.array([0.0])}) == (
        "x[0]",
    )


# --- the fast engine is the reference arithmetic ---------------------------------------------------


def _variants():
    rng = np.random.default_rng(3)
    layers = [
        (rng.standard_normal((6, 3)), rng.standard_normal(6)),
        (rng.standard_normal((2, 6)), rng.standard_normal(2)),
    ]
    plain = make_policy(layers)
    yield "plain", plain
    yield "clip", make_policy(layers, clip=(-0.5, 0.4))
    yield "quantised", make_policy(layers, clip=(-0.5, 0.4), quantiser=Quantiser(step=0.05))
    yield "floor", make_policy(layers, quantiser=Quantiser(step=0.1, rule="floor"))
    yield "ceil", make_policy(layers, clip=(-0.5, 0.4), quantiser=Quantiser(step=0.1, rule="ceil"))
    yield "levels", make_policy(layers, quantiser=Quantiser(levels=(-0.3, 0.0, 0.2)))
    yield "shifted", make_policy(layers, clip=(-0.5, 0.4)).shifted(np.array([0.1, -0.2, 0.3]))
    for act in ("tanh", "sigmoid", "leaky_relu"):
        yield act, make_policy(layers, activation=act if act != "leaky_relu" else "leaky_relu(0.1)", clip=(-0.5, 0.4))


def test_rint_is_numpys_round_on_ties():
    # policy_forward rounds with np.rint where Quantiser.apply calls np.round: equal, ties to even
    # included (exact halves, and halves of the step grid computed as v / step).
    halves = np.arange(-20, 20) + 0.5
    np.testing.assert_array_equal(np.rint(halves), np.round(halves))
    v = np.arange(-40, 40) * 0.005
    np.testing.assert_array_equal(np.rint(v / 0.01), np.round(v / 0.01))
    assert np.rint(2.5) == 2.0 and np.rint(-0.5) == 0.0


@pytest.mark.parametrize(
    "name", ["plain", "clip", "quantised", "floor", "ceil", "levels", "shifted", "tanh", "sigmoid", "leaky_relu"]
)
def test_policy_forward_is_bit_identical_to_the_policy(name):
    policy = dict(_variants())[name]
    y = np.random.default_rng(5).standard_normal((200, 3)) * 2
    y[0] = np.nan  # a diverged loop: nan must stay nan
    fast, ref = policy_forward(policy)(y), policy(y)
    assert fast is not ref
    np.testing.assert_array_equal(fast, ref)  # exact: the same operations in the same order
    assert not np.all(fast[1:] == fast[1])  # not a constant map


@pytest.mark.parametrize("q", [1, 2])
def test_simulate_equals_the_plain_step_loop(q):
    # simulate() against loop.output / policy / loop.advance one step at a time. With one attack
    # channel the input terms are single products, so the results are bit-identical; with two,
    # the batched input product may round its two-term sums differently: 1e-14 relative.
    rng = np.random.default_rng(q)
    plant = make_plant(
        0.7 * np.eye(3) + 0.1 * rng.standard_normal((3, 3)),
        rng.standard_normal((3, 2)),
        B_w=rng.standard_normal((3, q)),
        D_w=rng.standard_normal((3, q)),
    )
    policy = dict(_variants())["quantised"]
    problem = Problem(plant=plant, policy=policy, limits=Limits.none(plant), w_inf=0.3)
    loop = closed_loop(problem, x0=np.zeros(3))
    w = rng.uniform(-0.3, 0.3, (4, 50, q))
    traj = simulate(loop, w)
    x = np.zeros((4, 3))
    for t in range(50):
        y = loop.output(x, w[:, t])
        u = policy(y)
        if q == 1:
            np.testing.assert_array_equal(traj.y[:, t], y)
            np.testing.assert_array_equal(traj.u[:, t], u)
        else:
            np.testing.assert_allclose(traj.y[:, t], y, rtol=1e-14, atol=1e-14)
        x = loop.advance(x, u, w[:, t])
        if q == 2:  # keep the two runs on the same rounding path
            x = traj.x[:, t + 1].copy()
    assert np.abs(traj.x).max() > 0
