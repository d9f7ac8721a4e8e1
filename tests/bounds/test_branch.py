"""bounds/branch.py: the optimised, neuron-split bound is never below the maximum over dense samples
of the set and never above plain CROWN over the same set, on random ReLU networks."""

from __future__ import annotations

import numpy as np
import pytest

from nncert_cli.bounds.branch import ConvexSet, branch_and_bound, relu_network
from nncert_cli.bounds.crown import SupportSet, crown_over
from nncert_cli.policy.activations import RELU
from nncert_cli.policy.network import Network


def zonotope(G: np.ndarray) -> ConvexSet:
    """{G t : |t| <= 1}: h(L) = |L G| 1, rounded up by far more than its float error."""

    def support(L: np.ndarray) -> np.ndarray:
        return np.abs(L @ G).sum(axis=1) * (1.0 + 1e-12) + 1e-300

    return ConvexSet(support, np.abs(G).sum(axis=1), G, np.zeros(G.shape[0]))


def random_case(seed: int):
    rng = np.random.default_rng(seed)
    p, m = int(rng.integers(2, 5)), int(rng.integers(1, 3))
    widths = [p] + [int(rng.integers(4, 12)) for _ in range(int(rng.integers(1, 3)))] + [m]
    layers = tuple((rng.normal(size=(o, i)), rng.normal(size=o) * 0.5) for i, o in zip(widths, widths[1:]))
    net = Network(layers, (RELU,) * (len(layers) - 1))
    G = rng.normal(size=(p, p + 2)) * 0.7
    K = rng.normal(size=(m, p))
    eye = np.eye(m)
    C, d = np.vstack([eye, -eye]), np.vstack([-K, K])  # |f(s) - K s|, both signs
    return net, G, C, d


def sampled_max(net: Network, G: np.ndarray, C: np.ndarray, d: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed + 1000)
    t = rng.uniform(-1.0, 1.0, size=(20_000, G.shape[1]))
    t[:4000] = np.sign(t[:4000])  # vertices, where the extremes of the affine pieces lie
    s = t @ G.T
    return np.max(net(s) @ C.T + s @ d.T, axis=0)


def plain_crown(net: Network, S: ConvexSet, C: np.ndarray, d: np.ndarray) -> np.ndarray:
    lb = crown_over(net, SupportSet(S.support, S.magnitude.size))
    # Row r of C is +e_j or -e_j: the upper line serves +e_j, the lower one -e_j.
    up = S.support(C @ lb.K_U[0] + d) + C @ lb.b_U[0]
    down = S.support(C @ lb.K_L[0] + d) + C @ lb.b_L[0]
    return np.where(C.sum(axis=1) > 0, up, down)


@pytest.mark.parametrize("seed", range(6))
def test_branch_bound_lies_between_the_samples_and_crown(seed):
    net, G, C, d = random_case(seed)
    S = zonotope(G)
    assert relu_network(net)
    box = S.magnitude
    low = sampled_max(net, G, C, d, seed)
    crown = plain_crown(net, S, C, d)
    # No threshold: the root's optimised bound only. A zero threshold: split until the budget.
    for threshold, budget in ((np.full(C.shape[0], np.inf), 10), (np.zeros(C.shape[0]), 60)):
        res = branch_and_bound(net, S, C, d, threshold, budget, box)
        assert np.all(res.upper >= low), (seed, res.upper, low)
        assert np.all(res.upper <= crown + 1e-9 * (1.0 + np.abs(crown))), (seed, res.upper, crown)


def test_splits_tighten_the_bound():
    # A case where CROWN over the set is loose: refining must bring the bound down towards the
    # sampled maximum (it would stay at CROWN's if splitting did nothing).
    net, G, C, d = random_case(3)
    S = zonotope(G)
    low = sampled_max(net, G, C, d, 3)
    root = branch_and_bound(net, S, C, d, np.full(C.shape[0], np.inf), 10, S.magnitude)
    split = branch_and_bound(net, S, C, d, np.zeros(C.shape[0]), 400, S.magnitude)
    assert np.all(split.upper <= root.upper + 1e-12)
    assert np.max((split.upper - low) / (root.upper - low + 1e-12)) < 0.9, (split.upper, root.upper, low)
