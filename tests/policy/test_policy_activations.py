"""Activations: the relaxations, intervals and derivative bounds hold for the exact function;
policies with them compute what torch computes; a Tanh state dict is never read as ReLU."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import torch
from conftest import cartpole_gain, write_case

from nncert_cli.attacks.search import attack
from nncert_cli.bounds.crown import crown, ibp, jacobian_bounds
from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.certificates.lemma1 import lemma1
from nncert_cli.certificates.support import support_certificate
from nncert_cli.errors import SpecError
from nncert_cli.policy.activations import EVAL_REL, Activation, parse_activation
from nncert_cli.policy.network import Network, make_policy
from nncert_cli.spec.loader import load_spec

SMOOTH = [Activation("tanh"), Activation("sigmoid")]
ALL = [
    *SMOOTH,
    Activation("relu"),
    Activation("leaky_relu", 0.1),
    Activation("leaky_relu", 0.01),
    Activation("identity"),
]


def exact(act: Activation, z: float) -> float:
    """sigma(z) correctly rounded to float64: exact rationals for the piecewise-linear ones,
    40-digit decimal exp for tanh and sigmoid (independent of numpy's and torch's kernels)."""
    q = Fraction(z)
    if act.name == "identity" or (act.name in ("relu", "leaky_relu") and q > 0):
        return float(q)
    if act.name == "relu":
        return 0.0
    if act.name == "leaky_relu":
        return float(q * Fraction(act.slope))
    return float(_smooth_exact(act.name, z))


def _smooth_exact(name: str, z: float):
    from decimal import Decimal, getcontext

    getcontext().prec = 40
    e = (Decimal(-z) if name == "sigmoid" else Decimal(2 * z)).exp()
    return 1 / (1 + e) if name == "sigmoid" else (e - 1) / (e + 1)


def intervals(rng, n=400):
    """Intervals [l, u] of every kind: convex side, concave side, straddling, tiny, wide, huge."""
    centers = np.concatenate(
        [rng.normal(size=n // 2) * 3, rng.normal(size=n // 4) * 0.01, rng.normal(size=n // 4) * 30]
    )
    radii = np.abs(rng.normal(size=n)) * np.where(rng.random(n) < 0.2, 1e-10, 2.0)
    return centers - radii, centers + radii


@pytest.mark.parametrize("act", ALL, ids=str)
def test_relaxation_lines_bound_the_exact_function(act):
    rng = np.random.default_rng(0)
    lo, hi = intervals(rng)
    a_L, c_L, a_U, c_U = act.relaxation(lo, hi)
    assert np.all(np.isfinite(a_L)) and np.all(np.isfinite(c_U))
    for t in (0.0, 1.0, *rng.uniform(size=6)):
        z = np.clip(lo + t * (hi - lo), lo, hi)  # inside [l, u] despite rounding
        f = np.array([exact(act, float(v)) for v in z])
        # The lines are compared in float64 with a margin far below LINE_SLACK's widening.
        assert np.all(a_L * z + c_L <= f + 1e-15 * (1 + np.abs(f))), act
        assert np.all(a_U * z + c_U >= f - 1e-15 * (1 + np.abs(f))), act


@pytest.mark.parametrize("act", SMOOTH, ids=str)
def test_straddling_tangent_is_tight_at_the_far_end(act):
    # CROWN's upper line on [l, u] with l < 0 < u passes through (l, sigma(l)) and touches sigma at
    # some d in (0, u): tight at l, and at most the chord above sigma anywhere.
    lo, hi = np.array([-2.0]), np.array([3.0])
    a_L, c_L, a_U, c_U = act.relaxation(lo, hi)
    assert a_U[0] * lo[0] + c_U[0] == pytest.approx(float(act(lo[0])), abs=1e-9)
    assert a_L[0] * hi[0] + c_L[0] == pytest.approx(float(act(hi[0])), abs=1e-9)
    z = np.linspace(-2, 3, 2001)
    gap = a_U[0] * z + c_U[0] - act(z)
    assert gap.min() > -1e-12 and gap.min() < 1e-6  # touches sigma (at the tangent point)


def test_concave_side_uses_tangent_above_and_chord_below():
    act = Activation("tanh")
    lo, hi = np.array([0.5]), np.array([1.5])
    a_L, c_L, a_U, c_U = act.relaxation(lo, hi)
    chord = (math.tanh(1.5) - math.tanh(0.5)) / 1.0
    assert a_L[0] == pytest.approx(chord, rel=1e-12)
    assert a_U[0] == pytest.approx(1 - math.tanh(1.0) ** 2, rel=1e-12)  # tangent at the midpoint


@pytest.mark.parametrize("act", ALL, ids=str)
def test_interval_and_derivative_interval_contain_samples(act):
    rng = np.random.default_rng(1)
    lo, hi = intervals(rng)
    f_lo, f_hi = act.interval(lo, hi)
    d_lo, d_hi = act.derivative_interval(lo, hi)
    for t in (0.0, 1.0, *rng.uniform(size=6)):
        z = np.clip(lo + t * (hi - lo), lo, hi)  # inside [l, u] despite rounding
        f = np.array([exact(act, float(v)) for v in z])
        assert np.all(f_lo <= f) and np.all(f <= f_hi)
        d = act.derivative(z)
        assert np.all(d_lo <= d) and np.all(d <= d_hi)


def test_derivative_interval_of_tanh_by_hand():
    act = Activation("tanh")
    d_lo, d_hi = act.derivative_interval(np.array([-1.0, 0.5]), np.array([2.0, 1.0]))
    assert d_hi[0] == 1.0 and d_lo[0] == pytest.approx(1 - math.tanh(2.0) ** 2, abs=1e-12)
    assert d_hi[1] == pytest.approx(1 - math.tanh(0.5) ** 2, abs=1e-12)
    assert d_lo[1] == pytest.approx(1 - math.tanh(1.0) ** 2, abs=1e-12)


def test_parse_activation_names():
    assert parse_activation("Tanh") == Activation("tanh")
    assert parse_activation("leaky_relu(0.2)") == Activation("leaky_relu", 0.2)
    assert parse_activation("linear") == Activation("identity")
    for bad in ("gelu", "leaky_relu", "leaky_relu(x)", "leaky_relu(-1)", 3):
        with pytest.raises(ValueError):
            parse_activation(bad)


def random_net(rng, acts, p=3, m=2, width=7):
    sizes = [p] + [width] * len(acts) + [m]
    layers = [
        (rng.normal(size=(sizes[i + 1], sizes[i])) * 1.5, rng.normal(size=sizes[i + 1])) for i in range(len(sizes) - 1)
    ]
    return layers


MIXES = [
    ["tanh"],
    ["sigmoid", "sigmoid"],
    ["leaky_relu(0.1)", "tanh"],
    ["tanh", "relu", "sigmoid"],
    ["identity", "tanh"],
]


@pytest.mark.parametrize("names", MIXES, ids=lambda n: "-".join(n))
def test_crown_ibp_jacobian_bounds_contain_samples(names):
    rng = np.random.default_rng(len(names))
    acts = [parse_activation(n) for n in names]
    policy = make_policy(random_net(rng, acts), activation=acts, clip=([-1.0, -2.0], [1.0, 0.5]))
    center, radius = rng.normal(size=(4, 3)), np.abs(rng.normal(size=(4, 3)))
    y = center[:, None] + radius[:, None] * rng.uniform(-1, 1, size=(4, 500, 3))
    y[:, :8] = center[:, None] + radius[:, None] * rng.choice([-1.0, 1.0], size=(4, 8, 3))  # corners
    u = policy(y)
    lb = crown(policy, center, radius)
    assert np.all(u <= lb.upper[:, None]) and np.all(u >= lb.lower[:, None])
    lin_U = np.einsum("bmp,bnp->bnm", lb.K_U, y) + lb.b_U[:, None]
    lin_L = np.einsum("bmp,bnp->bnm", lb.K_L, y) + lb.b_L[:, None]
    assert np.all(u <= lin_U + 1e-12) and np.all(u >= lin_L - 1e-12)
    lo, hi = ibp(policy.network, center, radius)
    assert np.all(u <= hi[:, None] + 1e-12) and np.all(u >= lo[:, None] - 1e-12)
    # The Jacobian of the unclipped network (Lemma 1 bounds it over the box).
    net = Network(policy.layers, policy.activations)
    J_lo, J_hi = jacobian_bounds(net, center, radius)
    bare = make_policy(list(policy.layers), activation=acts)
    for b in range(4):
        J = bare.jacobian(y[b])
        assert np.all(J_lo[b] - 1e-12 <= J) and np.all(J_hi[b] + 1e-12 >= J)


@pytest.mark.parametrize("names", MIXES, ids=lambda n: "-".join(n))
def test_numpy_torch_and_jacobian_agree(names):
    rng = np.random.default_rng(7)
    acts = [parse_activation(n) for n in names]
    policy = make_policy(random_net(rng, acts), activation=acts)
    y = rng.normal(size=(50, 3))
    yt = torch.tensor(y, requires_grad=True)
    ut = policy.torch_forward(yt)
    # numpy and torch use different tanh / exp kernels: a few ulps apart, well inside the
    # float-error bound that the certificates are widened by.
    err = policy.float_error(np.abs(y))
    assert np.all(np.abs(ut.detach().numpy() - policy(y)) <= 2 * err)
    J = policy.jacobian(y)
    for i in range(2):
        (g,) = torch.autograd.grad(ut[:, i].sum(), yt, retain_graph=True)
        np.testing.assert_allclose(J[:, i], g.numpy(), rtol=1e-10, atol=1e-12)


def test_float_error_covers_the_exact_network():
    rng = np.random.default_rng(3)
    acts = [Activation("tanh"), Activation("sigmoid")]
    layers = random_net(rng, acts, p=2, m=1, width=4)
    policy = make_policy(layers, activation=acts)
    y = rng.normal(size=(20, 2))
    err = policy.float_error(np.abs(y))
    for k in range(20):
        h = [Fraction(v) for v in y[k]]
        for (W, b), act in zip(policy.layers, (*acts, None)):
            z = [sum(Fraction(w) * x for w, x in zip(row, h)) + Fraction(bb) for row, bb in zip(W, b)]
            h = z if act is None else [Fraction(exact(act, float(v))) for v in z]
        # exact(...) is itself rounded once to float64: allow that half ulp on top.
        assert abs(float(h[0]) - policy(y[k])[0]) <= err[k, 0] + 1e-16


def test_eval_allowance_is_far_above_the_observed_error():
    # EVAL_REL must exceed what numpy's and torch's kernels actually do (a few ulps).
    z = np.linspace(-20, 20, 20001)
    for act in SMOOTH:
        ref = np.array([exact(act, float(v)) for v in z[::50]])
        for got in (act(z[::50]), act.torch(torch.tensor(z[::50])).numpy()):
            rel = np.abs(got - ref) / np.maximum(np.abs(ref), 1e-300)
            assert rel.max() < EVAL_REL / 16


# ------------------------------------- a Tanh state dict, once misread as ReLU
def tanh_state_dict(seed: int = 0, carry: float = 50.0):
    """Sequential(Linear(4, 32), Tanh, Linear(32, 1)) stabilising the cart-pole: its first neuron
    carries K y as carry * tanh(K y / carry) (near-linear for |K y| << carry), the others are
    random with small output weights. Returns the module (float64)."""
    K = cartpole_gain()
    rng = np.random.default_rng(seed)
    net = torch.nn.Sequential(torch.nn.Linear(4, 32), torch.nn.Tanh(), torch.nn.Linear(32, 1)).double()
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor(np.vstack([K / carry, rng.normal(size=(31, 4))])))
        net[0].bias.copy_(torch.tensor(np.concatenate([[0.0], 0.1 * rng.normal(size=31)])))
        net[2].weight.copy_(torch.tensor(np.hstack([[[carry]], 1e-3 * rng.normal(size=(1, 31))])))
        net[2].bias.zero_()
    return net


def test_tanh_state_dict_is_refused_without_a_declared_activation(tmp_path):
    net = tanh_state_dict()
    spec = write_case(tmp_path, spec={"policy": {"activation": None}}, state_dict=net.state_dict())
    text = spec.read_text().replace("activation: null\n", "")
    spec.write_text(text)
    with pytest.raises(SpecError, match=r"policy\.activation: .* does not record its activation functions: add"):
        load_spec(spec)


def test_tanh_state_dict_with_activation_is_the_torch_network_and_certifies_soundly(tmp_path):
    net = tanh_state_dict()
    spec = load_spec(write_case(tmp_path, spec={"policy": {"activation": "tanh"}}, state_dict=net.state_dict()))
    y = np.random.default_rng(0).normal(size=(100, 4))
    with torch.no_grad():
        ref = net(torch.tensor(y)).numpy()
    np.testing.assert_allclose(spec.policy(y), ref, rtol=1e-12, atol=1e-14)
    relu = load_spec(write_case(tmp_path / "r", spec={"policy": {"activation": "relu"}}, state_dict=net.state_dict()))
    assert np.abs(relu.policy(y) - ref).max() > 1e-3  # reading it as ReLU would not be harmless
    problem = spec.problem
    for method in (algorithm1, support_certificate, lemma1):
        cert = method(problem)
        assert cert.status == "certified", (method.__name__, cert.reason)
        for name in ("sign", "pgd", "best"):
            res = attack(problem, ("x", 2), name, T=400)
            assert np.all(res.peaks["x"] <= cert.x_bar) and np.all(res.peaks["u"] <= cert.u_bar), (method, name)


def test_gradient_attacks_and_equilibrium_use_the_true_smooth_network(tmp_path):
    # The adjoint gradient (numpy, Policy.jacobian) and autograd (torch_forward) are two
    # computations of the same loop gradient: pgd driven by either reaches the same peak, to
    # rounding. The equilibrium Newton step, with the Tanh Jacobian, converges quadratically.
    from nncert_cli.attacks.search import AttackSettings
    from nncert_cli.loop.setup import prepare

    layers = [(np.array(W), np.array(b)) for W, b in zip(*_sigmoid_parts())]
    spec = load_spec(write_case(tmp_path, spec={"policy": {"activation": "sigmoid"}}, state_dict=_torch_sd(layers)))
    problem = spec.with_w(3.0).problem
    eq = prepare(problem).equilibrium
    assert eq.converged and np.abs(eq.residual).max() < 1e-12
    settings = {g: AttackSettings(pgd_steps=4, gradient=g) for g in ("adjoint", "torch")}
    peaks = [attack(problem, ("x", 2), "pgd", T=150, settings=s).max_deviation for s in settings.values()]
    assert peaks[0] == pytest.approx(peaks[1], rel=1e-9)
    sign = attack(problem, ("x", 2), "sign", T=150).max_deviation
    assert peaks[0] >= sign


def _sigmoid_parts():
    """A sigmoid-hidden network whose bias makes pi(0) != 0 (so x* != 0 and Newton has work)."""
    K = cartpole_gain()
    rng = np.random.default_rng(4)
    W1 = np.vstack([4 * K / 50.0, rng.normal(size=(7, 4))])
    b1 = np.concatenate([[0.3], 0.1 * rng.normal(size=7)])
    W2 = np.hstack([[[50.0]], 1e-3 * rng.normal(size=(1, 7))])
    b2 = np.array([-50.0 * 0.5])
    return (W1, W2), (b1, b2)


def _torch_sd(layers):
    from collections import OrderedDict

    return OrderedDict(
        (f"{2 * k}.{kind}", torch.tensor(v))
        for k, (W, b) in enumerate(layers)
        for kind, v in (("weight", W), ("bias", b))
    )
