"""A policy that is one affine layer (u = clip(K y + b)), the controller many users start from:
it certifies like any network, and no attack leaves its certified box."""

from __future__ import annotations

import numpy as np
import pytest

from nncert_cli.api import load
from nncert_cli.attacks.search import attack
from nncert_cli.certificates.methods import METHODS
from nncert_cli.loop.setup import prepare

LAYERS = [(np.array([[-2.0, -1.5]]), np.array([0.05]))]


def linear_spec(clip: bool) -> dict:
    policy = {"output": {"clip": [-1.0, 1.0]}} if clip else {}
    return {
        "nncert": 1,
        "name": "one-layer",
        "plant": {"A": [[1.0, 0.1], [0.0, 1.0]], "B": [[0.0], [0.1]]},
        "policy": policy,
        "attack": {"w_inf": 0.02},
        "limits": {"x": [1.0, 1.0]},
    }


@pytest.mark.parametrize("clip", [False, True])
@pytest.mark.parametrize("method", ["alg1", "support", "tight"])
def test_one_affine_layer_certifies_and_holds_against_attacks(method, clip):
    spec = load(linear_spec(clip), policy=LAYERS)
    cert = METHODS[method](spec.problem, prepare(spec.problem))
    assert cert.certified, cert.reason
    for how in ("sign", "best"):
        res = attack(spec.problem, ("x", 0), how, T=300)
        assert res.max_deviation <= cert.x_bar[0]
    assert np.all(np.isfinite(cert.u_bar))
