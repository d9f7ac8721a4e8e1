"""Fuzz of the plant sections (initial, units, noise, continuous, matrix files, simulator):
one to three random edits of a spec that uses all of them load or raise NNCertError, never
another exception (which the CLI would report as an internal error)."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
from conftest import base_spec, merge, write_case
from hypothesis import given
from hypothesis import strategies as st
from test_fuzz_spec import FUZZ, _at, _load, _paths, scalars, structures

RICH = merge(
    base_spec(),
    {
        "units": {"x": ["m", "m/s", "0.014 deg", "deg/s"], "w": ["0.014 deg", "deg/s"]},
        "plant": {"A": {"file": "A.npy"}, "D_w": [[0, 0], [0, 0], [1, 0], [0, 1]], "continuous": False},
        "attack": {"w_inf": 1.0, "noise": {1: 0.5}},
        "initial": {"box": {"theta": 2, "eta": 0.1}},
        "simulator": "model.py:step",
    },
)
PATHS = [p for p in _paths(RICH) if p]
LEAVES = [p for p in PATHS if not isinstance(_at(RICH, p), (dict, list))]


@pytest.fixture(scope="module")
def rich_dir(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("plantfuzz")
    write_case(directory)
    from nncert_cli.loop.cartpole import linearised

    np.save(directory / "A.npy", linearised()[0])
    return directory


def test_rich_spec_loads(rich_dir):
    spec = _load(copy.deepcopy(RICH), rich_dir)
    assert spec is not None and spec.noise_channels == (1,) and spec.problem.initial is not None


@st.composite
def edited(draw):
    spec = copy.deepcopy(RICH)
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(LEAVES if draw(st.booleans()) else PATHS))
        try:
            parent = _at(spec, path[:-1])
            parent[path[-1]]
        except (KeyError, IndexError, TypeError):
            continue
        if not isinstance(parent, (dict, list)):  # an earlier edit replaced it by a scalar (a str indexes)
            continue
        parent[path[-1]] = draw(scalars if draw(st.booleans()) else structures)
    if isinstance(spec.get("plant"), dict) and draw(st.booleans()):  # a continuous-time reading too
        spec["plant"]["continuous"], spec["plant"]["dt"] = True, draw(st.sampled_from([0.02, 1e300, -1, 0, "x"]))
    return spec


@FUZZ
@given(raw=edited())
def test_edited_rich_spec_loads_or_raises_nncert_error(raw, rich_dir):
    _load(raw, rich_dir)
