"""Shared test fixtures: a small, valid spec + policy pair written into a temporary directory.

`make_case(tmp_path)` writes `case.yaml` (the linearised cart-pole of Appendix B, attack on the
pole-angle measurement, limit on the angle) and `case_policy.pt` (a plain torch state dict of
nn.Sequential(Linear(4, h), ReLU, Linear(h, 1))) and returns the spec path. The network is
pi(y) = K y on its first neuron (stably active: relu(K y + c) - c, K a discrete LQR gain, so
the loop is stabilised) plus `hidden - 1` random neurons with small output weights, so it is a
genuine ReLU network that still certifies at the default attack level.

Keyword arguments change either half, so other test modules can build variants:
    make_case(tmp_path, spec={"attack": {"w_inf": 3.0}})          # deep-merged into base_spec()
    make_case(tmp_path, spec={"limits": DELETE})                  # DELETE removes a key
    make_case(tmp_path, state_dict=zero_policy())                 # any tensors for the policy file
    make_case(tmp_path, K=np.zeros((1, 4)))                       # another linear part
"""

from __future__ import annotations

import copy
import os
from collections import OrderedDict
from pathlib import Path

# One BLAS thread per test process, set before numpy loads (xdist's workers inherit it): the
# suite runs one process per core, and BLAS threads on top of them oversubscribe the cores (the
# default tier's tight soundness test: 12 s with one thread per worker, 87 s with two).
for _threads in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_threads, "1")

import numpy as np
import pytest
import scipy.linalg
import torch
import yaml

from nncert_cli.loop.cartpole import ANGLE_UNIT, STATE_NAMES, linearised

DELETE = object()  # a spec override that removes the key


def cartpole_gain() -> np.ndarray:
    """A stabilising 1x4 gain for the linearised cart-pole: discrete LQR with Q = I, R = 1."""
    A, B = linearised()
    P = scipy.linalg.solve_discrete_are(A, B, np.eye(4), np.eye(1))
    return -np.linalg.solve(np.eye(1) + B.T @ P @ B, B.T @ P @ A)


def relu_policy(
    K: np.ndarray | None = None, *, hidden: int = 8, seed: int = 0, spread: float = 1e-3, offset: float = 10.0
) -> OrderedDict:
    """State dict of Sequential(Linear(p, hidden), ReLU, Linear(hidden, m)) with Jacobian ~K at 0.

    K: m x p (default cartpole_gain()). The first m neurons carry K: relu(K y + offset) - offset
    = K y wherever |K y| < offset, so they are stably active and CROWN is exact on them. The
    other hidden - m neurons are random, with output weights of size `spread`.
    """
    K = cartpole_gain() if K is None else np.atleast_2d(np.asarray(K, dtype=np.float64))
    m, p = K.shape
    if hidden < m:
        raise ValueError(f"hidden must be at least {m} to carry K")
    rng = np.random.default_rng(seed)
    W1 = np.vstack([K, rng.standard_normal((hidden - m, p))])
    b1 = np.concatenate([np.full(m, offset), 0.1 * rng.standard_normal(hidden - m)])
    W2 = np.hstack([np.eye(m), spread * rng.standard_normal((m, hidden - m))])
    b2 = np.full(m, -offset)
    return OrderedDict(
        (key, torch.tensor(value, dtype=torch.float64))
        for key, value in (("0.weight", W1), ("0.bias", b1), ("2.weight", W2), ("2.bias", b2))
    )


def zero_policy(p: int = 4, m: int = 1, hidden: int = 4) -> OrderedDict:
    """A ReLU network that is identically zero: its Jacobian leaves an unstable plant unstable."""
    return OrderedDict(
        [
            ("0.weight", torch.zeros(hidden, p)),
            ("0.bias", torch.zeros(hidden)),
            ("2.weight", torch.zeros(m, hidden)),
            ("2.bias", torch.zeros(m)),
        ]
    )


def base_spec(policy_file: str = "case_policy.pt") -> dict:
    """A valid spec (as parsed YAML) for the linearised cart-pole, in units of 0.014 degrees."""
    A, B = linearised()
    return {
        "nncert": 1,
        "name": "case",
        "units": {"scale": float(ANGLE_UNIT), "name": "0.014 deg"},
        "plant": {
            "state_names": list(STATE_NAMES),
            "A": A.tolist(),
            "B": B.ravel().tolist(),
            "D_w": [0.0, 0.0, 1.0, 0.0],
        },
        "limits": {"x": {"theta": 50}},
        "attack": {"w_inf": 1.0},
        "watch": "theta",
        "policy": {"file": policy_file, "activation": "relu"},
    }


def merge(base: dict, overrides: dict) -> dict:
    """A copy of base with overrides merged in (nested dicts recursively; DELETE removes a key)."""
    out = copy.deepcopy(base)
    for key, value in overrides.items():
        if value is DELETE:
            out.pop(key, None)
        elif isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def write_case(
    tmp_path: Path,
    *,
    spec: dict | None = None,
    state_dict: dict | None = None,
    K: np.ndarray | None = None,
    hidden: int = 8,
    seed: int = 0,
    name: str = "case",
) -> Path:
    """Write <name>.yaml and <name>_policy.pt into tmp_path; return the spec's path.

    spec: overrides merged into base_spec() (see `merge`); state_dict: the policy's tensors
    (default relu_policy(K, hidden=hidden, seed=seed)).
    """
    tmp_path = Path(tmp_path)
    tmp_path.mkdir(parents=True, exist_ok=True)
    policy_file = f"{name}_policy.pt"
    doc = merge(base_spec(policy_file), spec or {})
    state = state_dict if state_dict is not None else relu_policy(K, hidden=hidden, seed=seed)
    torch.save(state, tmp_path / policy_file)
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    return path


@pytest.fixture
def make_case():
    """The `write_case` function: `make_case(tmp_path, spec=..., state_dict=...)` -> spec path."""
    return write_case


@pytest.fixture
def case(tmp_path) -> Path:
    """Path of a valid spec (with its policy beside it) in tmp_path."""
    return write_case(tmp_path)


@pytest.fixture
def cli():
    """Run `nncert ARGS...` in-process; returns click's Result (.exit_code, .stdout, .stderr)."""
    from click.testing import CliRunner

    from nncert_cli.cli.main import main

    def invoke(*args):
        return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=True)

    return invoke


def sampled_seeds(seeds: range, k: int) -> list[int]:
    """k seeds drawn from the long suite's range, the draw set by NNCERT_SAMPLE (CI passes the
    commit, so every landing attacks a different sample of the slow soundness tier)."""
    import os
    import zlib

    draw = np.random.default_rng(zlib.crc32(os.environ.get("NNCERT_SAMPLE", "0").encode()))
    return sorted(int(s) for s in draw.choice(np.asarray(seeds), size=min(k, len(seeds)), replace=False))
