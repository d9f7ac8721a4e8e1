"""bounds.crown (stacked upper / lower passes, closed-form first step, CROWN only for the neurons
an interval step leaves unstable) against plain CROWN (tests/crown_reference.py) on random
networks, boxes and symmetric sets: sound at sampled inputs, and never looser than the reference.

Tolerance: the two compute the same sums in other orders and associations ((W a) W' against
W (a W'), lam a_L + max(lam, 0) d against max(lam, 0) a_U + min(lam, 0) a_L), so they differ by
float rounding, a few ulps of the terms summed: 1e-11 relative to the bound's size and the
coefficients' is far above that (observed: below 1e-14) and far below any change of a
relaxation line, which moves a bound by more than 1e-6 here.
"""

from __future__ import annotations

import numpy as np
import pytest

from nncert_cli.bounds import crown as bounds_mod
from nncert_cli.bounds.crown import BoxSet, SupportSet, crown, crown_over, preactivation_bounds
from nncert_cli.policy.activations import parse_activation
from nncert_cli.policy.network import Network
from tests.crown_reference import reference_crown

ACTIVATIONS = ("relu", "relu", "relu", "leaky_relu(0.1)", "tanh", "sigmoid", "identity")


def random_network(rng: np.random.Generator, *, wide: bool = False) -> Network:
    depth = int(rng.integers(1, 5))
    p = int(rng.integers(1, 6))
    hi = 140 if wide else 24
    sizes = [p] + [int(rng.integers(1, hi)) for _ in range(depth)] + [int(rng.integers(1, 4))]
    acts = tuple(parse_activation(str(rng.choice(ACTIVATIONS))) for _ in range(depth))
    bias = float(rng.choice([0.1, 1.0, 3.0]))  # large biases make many neurons stable
    layers = tuple(
        (rng.normal(size=(b, a)) * rng.uniform(0.3, 2.0) / np.sqrt(a), rng.normal(size=b) * bias)
        for a, b in zip(sizes[:-1], sizes[1:])
    )
    return Network(layers, acts)


def random_boxes(rng: np.random.Generator, p: int):
    batch = int(rng.integers(1, 9))
    center = rng.normal(size=(batch, p))
    radius = rng.uniform(0.0, 1.0, size=(batch, p)) * float(rng.choice([0.01, 0.1, 1.0]))
    return center, radius


def preactivations(net: Network, y: np.ndarray) -> list[np.ndarray]:
    out, h = [], y
    for (W, b), act in zip(net.layers, net.activations):
        z = h @ W.T + b
        out.append(z)
        h = act(z)
    return out


def assert_no_looser(new, ref) -> None:
    scale = 1.0 + np.abs(ref.upper) + np.abs(ref.lower) + np.abs(ref.K_U).sum(-1) + np.abs(ref.K_L).sum(-1)
    assert np.all(new.upper <= ref.upper + 1e-11 * scale)
    assert np.all(new.lower >= ref.lower - 1e-11 * scale)


@pytest.mark.parametrize("seed", range(12))
def test_boxes_sound_and_no_looser(seed):
    rng = np.random.default_rng(seed)
    for trial in range(25):
        net = random_network(rng, wide=trial % 8 == 0)  # wide ones take the elementwise form too
        center, radius = random_boxes(rng, net.n_in)
        new = crown(net, center, radius)
        ref, ref_pre = reference_crown(net, BoxSet(center, radius))
        assert_no_looser(new, ref)
        # sound: every sampled output lies in the bounds, and between the two linear bounds
        y = center[:, None, :] + radius[:, None, :] * rng.uniform(-1.0, 1.0, size=(center.shape[0], 300, net.n_in))
        y[:, :2] = center[:, None, :] + radius[:, None, :] * np.array([-1.0, 1.0])[:, None]  # two corners
        f = net(y)
        slack = 1e-9 * (1.0 + np.abs(f))
        assert np.all(f <= new.upper[:, None, :] + slack) and np.all(f >= new.lower[:, None, :] - slack)
        lin_U = np.einsum("bmp,bsp->bsm", new.K_U, y) + new.b_U[:, None, :]
        lin_L = np.einsum("bmp,bsp->bsm", new.K_L, y) + new.b_L[:, None, :]
        assert np.all(f <= lin_U + slack) and np.all(f >= lin_L - slack)
        # the pre-activation bounds contain every sampled pre-activation
        pre = preactivation_bounds(net, center, radius)
        assert len(pre) == len(ref_pre)
        for (lo, hi), z in zip(pre, preactivations(net, y)):
            zs = 1e-9 * (1.0 + np.abs(z))
            assert np.all(z <= hi[:, None, :] + zs) and np.all(z >= lo[:, None, :] - zs)


def test_support_set_sound_and_no_looser():
    """An ellipsoid {y : y' P^-1 y <= 1}: h(L) = sqrt(L P L'), symmetric about 0."""
    rng = np.random.default_rng(99)
    for _ in range(40):
        net = random_network(rng)
        p = net.n_in
        C = rng.normal(size=(p, p)) * rng.uniform(0.05, 1.0)
        P = C @ C.T + 1e-3 * np.eye(p)

        def support(L, P=P):
            return np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", L, P, L), 0.0))

        Y = SupportSet(support, p)
        new = crown_over(net, Y)
        ref, _ = reference_crown(net, Y)
        assert_no_looser(new, ref)
        u = rng.normal(size=(400, p))
        u *= rng.uniform(0, 1, size=(400, 1)) ** (1 / p) / np.linalg.norm(u, axis=1, keepdims=True)
        f = net(u @ np.linalg.cholesky(P).T)
        slack = 1e-9 * (1.0 + np.abs(f))
        assert np.all(f <= new.upper + slack) and np.all(f >= new.lower - slack)


def test_equal_where_nothing_is_stable():
    """With every neuron unstable the relaxations are those of plain CROWN: the same bounds up
    to rounding (the tolerance of the module doc, here 1e-12 relative)."""
    rng = np.random.default_rng(5)
    sizes = [6, 40, 40, 40, 2]
    layers = tuple((rng.normal(size=(b, a)) / np.sqrt(a), np.zeros(b)) for a, b in zip(sizes[:-1], sizes[1:]))
    net = Network(layers, (parse_activation("relu"),) * 3)
    center, radius = np.zeros((3, 6)), np.full((3, 6), 1.0)
    new = crown(net, center, radius)
    ref, _ = reference_crown(net, BoxSet(center, radius))
    scale = 1.0 + np.abs(ref.upper)
    assert np.all(np.abs(new.upper - ref.upper) <= 1e-12 * scale)
    assert np.all(np.abs(new.lower - ref.lower) <= 1e-12 * scale)
    assert np.allclose(new.K_U, ref.K_U, rtol=0, atol=1e-12) and np.allclose(new.K_L, ref.K_L, rtol=0, atol=1e-12)


def test_stable_neurons_skip_crown(monkeypatch):
    """Neurons the interval step proves stable are not back-substituted: with large positive
    biases everything below the output is stably active, so no hidden layer needs a pass."""
    rng = np.random.default_rng(3)
    sizes = [3, 10, 10, 1]
    layers = tuple((rng.normal(size=(b, a)) * 0.1, np.full(b, 5.0)) for a, b in zip(sizes[:-1], sizes[1:]))
    net = Network(layers, (parse_activation("relu"),) * 2)
    calls = []
    real = bounds_mod.back_substitute
    monkeypatch.setattr(bounds_mod, "back_substitute", lambda *a, **k: calls.append(a[1]) or real(*a, **k))
    c, r = np.zeros((2, 3)), np.full((2, 3), 0.5)
    lb = crown(net, c, r)
    assert calls == [3]  # only the output's pass
    # all stably active: the network is affine on the box, and CROWN is exact
    f = net(c)
    K = layers[2][0] @ layers[1][0] @ layers[0][0]
    assert np.allclose(lb.upper, f + np.abs(K) @ r[0], atol=1e-12)
    assert np.allclose(lb.lower, f - np.abs(K) @ r[0], atol=1e-12)


def test_threads_and_nested_calls_do_not_share_work_arrays():
    """The work arrays (backsub._Scratch) are per thread, and a CROWN call made inside another
    (here from a support function) gets its own: results equal those of one call alone."""
    import threading

    rng = np.random.default_rng(11)
    nets = [random_network(rng, wide=True) for _ in range(6)]
    boxes = [random_boxes(rng, net.n_in) for net in nets]
    alone = [crown(net, c, r) for net, (c, r) in zip(nets, boxes)]
    results: dict[int, list] = {}

    def work(i: int) -> None:
        results[i] = [crown(net, c, r) for _ in range(3) for net, (c, r) in zip(nets, boxes)]

    threads = [threading.Thread(target=work, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i in range(3):
        for got, want in zip(results[i], alone * 3):
            assert np.array_equal(got.upper, want.upper) and np.array_equal(got.lower, want.lower)

    inner_net, (c_in, r_in) = nets[0], boxes[0]
    p = nets[1].n_in

    def support(L):  # a box's support, after running CROWN on another network in between
        crown(inner_net, c_in, r_in)
        return np.abs(L) @ np.full(p, 0.3)

    nested = crown_over(nets[1], SupportSet(support, p))
    plain = crown(nets[1], np.zeros((1, p)), np.full((1, p), 0.3))
    assert np.allclose(nested.upper, plain.upper, rtol=1e-12, atol=1e-12)
    assert np.allclose(nested.lower, plain.lower, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("scaled_below", [0, 96, 10**6])
def test_blocks_and_both_step_forms(monkeypatch, scaled_below):
    """Tiny work-array budgets split every pass into many blocks of boxes and rows, and the step
    threshold forces the elementwise form (0), the scaled one (10**6) or the default: the bounds
    stay those of plain CROWN and sound."""
    from nncert_cli.bounds import backsub

    monkeypatch.setattr(backsub, "_BLOCK_BYTES", 4096)
    monkeypatch.setattr(backsub, "_SCALED_BELOW", scaled_below)
    backsub.release_scratch()
    rng = np.random.default_rng(100 + scaled_below % 7)
    for trial in range(30):
        net = random_network(rng, wide=trial % 3 == 0)
        center, radius = random_boxes(rng, net.n_in)
        center = np.vstack([center] * 3)  # more boxes than one block holds
        radius = np.vstack([radius] * 3)
        new = crown(net, center, radius)
        ref, _ = reference_crown(net, BoxSet(center, radius))
        assert_no_looser(new, ref)
        y = center[:, None, :] + radius[:, None, :] * rng.uniform(-1.0, 1.0, size=(center.shape[0], 100, net.n_in))
        f = net(y)
        slack = 1e-9 * (1.0 + np.abs(f))
        assert np.all(f <= new.upper[:, None, :] + slack) and np.all(f >= new.lower[:, None, :] - slack)
    backsub.release_scratch()
