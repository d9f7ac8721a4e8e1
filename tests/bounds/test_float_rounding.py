"""Floating-point soundness: the certificate speaks of the float64 policy that actually runs.

Each case sits on a rounding boundary: an exactly saturated output under a quantiser, a very
high-gain clip, a network whose activations are huge. The simulated loop must never leave the
certified bounds."""

import numpy as np
import pytest

from nncert_cli.bounds.crown import crown
from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.certificates.lemma1 import lemma1
from nncert_cli.certificates.support import support_certificate
from nncert_cli.errors import PolicyError
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Limits, Problem
from nncert_cli.loop.simulate import closed_loop, simulate
from nncert_cli.policy.network import Quantiser, make_policy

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


# --- The equilibrium shift: what runs is pi(y) at y = y* + e, with y* = fl(C x*) ---------------


def _exact_relu_net(layers, y):
    """The network in exact rational arithmetic at a rational input y."""
    from fractions import Fraction

    h = list(y)
    for k, (W, b) in enumerate(layers):
        z = [sum((Fraction(w) * v for w, v in zip(row, h)), Fraction(bi)) for row, bi in zip(W.tolist(), b.tolist())]
        h = [max(v, Fraction(0)) for v in z] if k < len(layers) - 1 else z
    return h


def _cancelling_policy(rng, y_star):
    """A ReLU policy whose first bias nearly cancels W1 y*: the shifted bias b1 + W1 y* is tiny,
    while the policy that runs adds terms of size |W1| |y*| and rounds at that scale."""
    W1 = rng.normal(size=(6, y_star.size))
    b1 = -(W1 @ y_star) + rng.normal(scale=1e-3, size=6)
    W2, b2 = rng.normal(size=(1, 6)), rng.normal(size=1)
    return make_policy([(W1, b1), (W2, b2)])


@pytest.mark.parametrize("seed", range(6))
def test_shifted_float_error_bounds_the_policy_that_runs(seed):
    """|pi(y) in float - pi~(e) exact| <= pi~.float_error(|e|), with e = y - y* exactly. Without
    the shift's own error (the bound of the shifted network alone) this fails: the cancelling
    bias leaves it about eps |b1 + W1 y*|, while pi(y) rounds at eps |W1| |y*| (about 1e6 x more)."""
    from fractions import Fraction

    rng = np.random.default_rng(seed)
    y_star = rng.normal(scale=1e6, size=3)
    pi = _cancelling_policy(rng, y_star)
    pi_tilde = pi.shifted(y_star)
    u_star = Fraction(float(pi(y_star)[0]))
    worst_gap = 0.0
    for _ in range(40):
        y = y_star + rng.normal(scale=1e-3, size=3)
        e_exact = [Fraction(a) - Fraction(b) for a, b in zip(y.tolist(), y_star.tolist())]
        exact = _exact_relu_net(pi_tilde.layers, e_exact)[0] - u_star  # pi~'s offset is -u*
        ran = Fraction(float(pi(y)[0])) - u_star
        bound = pi_tilde.float_error(np.abs(np.array([float(v) for v in e_exact]))[None, :] * (1 + 1e-15))[0, 0]
        alone = pi_tilde.network.float_error(np.abs(np.array([float(v) for v in e_exact]))[None, :])[0, 0]
        gap = abs(float(ran - exact))
        assert gap <= bound
        worst_gap = max(worst_gap, gap / alone)
    assert worst_gap > 1.0  # the case needs the shift's error: the shifted network's own bound misses it


def test_equilibrium_bounds_hold_in_exact_arithmetic():
    """y_error >= |C x* - fl(C x*)|, r_bound >= |A x* + B u* - x*| and a_bound >= |C_a x* + D_au u*|,
    each checked in rationals on a loop whose equilibrium is far from 0."""
    from fractions import Fraction

    from nncert_cli.loop.equilibrium import find_equilibrium

    rng = np.random.default_rng(3)
    n, m = 4, 1
    A = 0.5 * np.eye(n) + 0.1 * rng.normal(size=(n, n))
    B = rng.normal(size=(n, m))
    C = rng.normal(size=(2, n))
    pi = make_policy(
        [(0.1 * rng.normal(size=(5, 2)), 1e3 * rng.normal(size=5)), (0.1 * rng.normal(size=(m, 5)), np.ones(m))]
    )
    plant = make_plant(A, B, C=C, C_a=rng.normal(size=(2, n)), D_au=rng.normal(size=(2, m)))
    eq = find_equilibrium(plant, pi)
    assert np.abs(eq.x_star).max() > 1.0  # an equilibrium away from 0, where rounding shows

    def exact(M, v):
        return [sum((Fraction(a) * Fraction(b) for a, b in zip(row, v)), Fraction(0)) for row in M.tolist()]

    x, u = eq.x_star.tolist(), eq.u_star.tolist()
    y_exact = exact(C, x)
    assert all(abs(float(ye - Fraction(yf))) <= err for ye, yf, err in zip(y_exact, eq.y_star.tolist(), eq.y_error))
    r_exact = [a + b - Fraction(xi) for a, b, xi in zip(exact(A, x), exact(B, u), x)]
    assert all(abs(r) <= Fraction(bound) for r, bound in zip(r_exact, eq.r_bound.tolist()))
    a_exact = [p + q for p, q in zip(exact(plant.C_a, x), exact(plant.D_au, u))]
    assert all(abs(a) <= Fraction(bound) for a, bound in zip(a_exact, eq.a_bound.tolist()))
