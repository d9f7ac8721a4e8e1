"""Random small closed loops for property tests: stable or stabilised plants and ReLU MLPs."""

from __future__ import annotations

import numpy as np

from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Limits, Problem
from nncert_cli.policy.network import make_policy


def random_mlp(rng: np.random.Generator, n_in: int, n_out: int, depth: int, width: int, scale: float = 1.0):
    sizes = [n_in] + [width] * depth + [n_out]
    return [
        (
            rng.normal(size=(sizes[i + 1], sizes[i])) * scale / np.sqrt(sizes[i]),
            rng.normal(size=sizes[i + 1]) * 0.1 * scale,
        )
        for i in range(len(sizes) - 1)
    ]


def random_problem(
    seed: int, *, n: int = 3, depth: int = 2, width: int = 8, w_inf: float = 0.05, clip: bool = False
) -> Problem:
    """A stable plant (rho(A) about 0.6) with a small-gain ReLU policy and attacks on y."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= 0.6 / max(np.abs(np.linalg.eigvals(A)).max(), 1e-9)
    B = rng.normal(size=(n, 1))
    D_w = rng.normal(size=(n, 1)) * 0.5
    B_w = rng.normal(size=(n, 1)) * 0.5
    layers = random_mlp(rng, n, 1, depth, width, scale=0.3)
    policy = make_policy(layers, clip=([-1.0], [1.0]) if clip else None)
    plant = make_plant(A, B, B_w=B_w, D_w=D_w)
    return Problem(plant=plant, policy=policy, limits=Limits.none(plant), w_inf=w_inf)
