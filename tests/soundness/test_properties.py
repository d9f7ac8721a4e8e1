"""Property tests: bounds contain sampled outputs, tail bounds dominate long truncated sums,
certified boxes are never left by simulated attacks."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from nncert_cli.bounds.crown import crown, ibp, jacobian_bounds
from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.transfer import closed_loop_matrix, loop_response, spectral_radius
from nncert_cli.policy.network import Quantiser, make_policy
from tests.randomcases import random_mlp, random_problem

SETTINGS = settings(max_examples=40, deadline=None)


@SETTINGS
@given(
    seed=st.integers(0, 2**31 - 1),
    depth=st.integers(1, 4),
    width=st.integers(1, 32),
    clip=st.booleans(),
    quant=st.sampled_from([None, 0.05, 0.5]),
)
def test_crown_and_ibp_contain_sampled_outputs(seed, depth, width, clip, quant):
    rng = np.random.default_rng(seed)
    policy = make_policy(
        random_mlp(rng, 3, 2, depth, width),
        clip=([-0.5, -1.0], [0.5, 2.0]) if clip else None,
        quantiser=Quantiser(step=quant) if quant else None,
    )
    center = rng.normal(size=(3, 3))
    radius = np.abs(rng.normal(size=(3, 3)))
    y = center[:, None] + radius[:, None] * rng.uniform(-1, 1, size=(3, 500, 3))
    u = policy(y)
    lb = crown(policy, center, radius)
    tol = 1e-9 * (1 + np.abs(u))
    assert np.all(u <= lb.upper[:, None] + tol) and np.all(u >= lb.lower[:, None] - tol)
    upper_lin = np.einsum("bij,bsj->bsi", lb.K_U, y) + lb.b_U[:, None]
    lower_lin = np.einsum("bij,bsj->bsi", lb.K_L, y) + lb.b_L[:, None]
    assert np.all(u <= upper_lin + tol) and np.all(u >= lower_lin - tol)
    lo, hi = ibp(policy.network, center, radius)
    v = policy.continuous(y)
    assert np.all(v <= hi[:, None] + tol) and np.all(v >= lo[:, None] - tol)


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), depth=st.integers(1, 3), width=st.integers(1, 16))
def test_jacobian_bounds_contain_sampled_jacobians(seed, depth, width):
    rng = np.random.default_rng(seed)
    policy = make_policy(random_mlp(rng, 3, 2, depth, width))
    center, radius = rng.normal(size=(1, 3)), np.abs(rng.normal(size=(1, 3)))
    J_lo, J_hi = jacobian_bounds(policy.network, center, radius)
    for y in center + radius * rng.uniform(-1, 1, size=(50, 3)):
        J = policy.jacobian(y)
        assert np.all(J_lo[0] - 1e-9 <= J) and np.all(J_hi[0] + 1e-9 >= J)


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), rho=st.floats(0.3, 0.97), n=st.integers(1, 4))
def test_tail_bounded_sum_is_never_below_a_ten_times_longer_truncated_sum(seed, rho, n):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= rho / max(np.abs(np.linalg.eigvals(A)).max(), 1e-12)
    plant = make_plant(A, rng.normal(size=(n, 1)), B_w=rng.normal(size=(n, 1)), D_w=rng.normal(size=(n, 1)))
    K = np.zeros((1, n))
    resp = loop_response(plant, K)
    long_T = 10 * resp.T
    A_cl = closed_loop_matrix(plant, K)
    B_all = np.hstack([plant.B_w, plant.B, plant.B_d, np.eye(n)])
    acc, power = np.abs(resp.D).copy(), np.eye(n)
    for _ in range(long_T):
        acc += np.abs(resp.C_all @ power @ B_all)
        power = power @ A_cl
    assert np.all(resp.abs_sum >= acc)


def simulate_worst(problem, cert, steps, rng, n_random=64):
    """Max |x|, |y|, |u| of the real loop from x*, under random, sign-pattern and bang-bang attacks."""
    plant, policy, w = problem.plant, problem.policy, problem.w_inf
    x = np.tile(cert.equilibrium.x_star, (n_random + 2, 1))
    worst = np.zeros(plant.n), np.zeros(plant.p), np.zeros(plant.m)
    # Sign-pattern attack of Section 4.2 for each state, built from the certificate's K.
    resp = loop_response(plant, cert.K)
    phi_xw = np.concatenate([resp.D[None, : plant.n, : plant.q], resp.impulse("x", steps)[:, :, : plant.q]])
    sign_seq = w * np.sign(phi_xw[::-1, 0, :])  # drives x_0 at time `steps`
    for t in range(steps):
        ws = (
            rng.choice([-w, w], size=(n_random + 2, plant.q))
            if t % 2
            else rng.uniform(-w, w, size=(n_random + 2, plant.q))
        )
        ws[-1] = sign_seq[t] if t < len(sign_seq) else w
        ws[-2] = w * (1 if (t // 7) % 2 else -1)
        y = x @ plant.C.T + ws @ plant.D_w.T
        u = policy(y)
        worst = tuple(np.maximum(wv, np.abs(v).max(axis=0)) for wv, v in zip(worst, (x, y, u)))
        x = x @ plant.A.T + u @ plant.B.T + ws @ plant.B_w.T
    return worst


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), w=st.floats(0.01, 1.0), clip=st.booleans())
def test_certified_box_is_never_left(seed, w, clip):
    problem = random_problem(seed, w_inf=w, clip=clip)
    cert = algorithm1(problem)
    if not cert.certified:
        return
    x_max, y_max, u_max = simulate_worst(problem, cert, 300, np.random.default_rng(seed))
    assert np.all(x_max <= cert.x_bar) and np.all(y_max <= cert.y_bar) and np.all(u_max <= cert.u_bar)


def test_random_cases_are_mostly_certified_at_small_attack():
    # Guards the property test above against passing vacuously.
    certified = sum(algorithm1(random_problem(s, w_inf=0.05)).certified for s in range(20))
    assert certified >= 10


def test_unstable_loop_is_never_certified():
    # Open-loop unstable plant, zero network: rho(A + B K C) = rho(A) > 1 for every K the net offers.
    plant = make_plant([[1.5, 0.0], [0.0, 0.5]], [[0.0], [1.0]], D_w=[[1.0], [0.0]])
    layers = [(np.zeros((4, 2)), np.zeros(4)), (np.zeros((1, 4)), np.zeros(1))]
    from nncert_cli.loop.problem import Limits, Problem

    cert = algorithm1(Problem(plant, make_policy(layers), Limits.none(plant), 0.1))
    assert cert.status == "inconclusive" and cert.reason.startswith("no stabilising K")
    assert spectral_radius(plant.A) > 1
