"""Hypothesis fuzz of the spec and policy loaders.

Whatever the input (random YAML-like structures, one-edit mutations of a valid spec, random
text, random state dicts), loading either succeeds or raises NNCertError (SpecError /
PolicyError); never another exception type, which the CLI would report as an internal error.
"""

from __future__ import annotations

import copy
import math
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from conftest import base_spec, write_case
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nncert_cli.errors import NNCertError
from nncert_cli.policy.readers.files import read_layers
from nncert_cli.spec.loader import TOP_KEYS, Spec, load_spec, spec_from_dict

FUZZ = settings(max_examples=150, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])

# Names the loader knows, at any level, so random mappings often reach deep checks.
KEYS = sorted(
    {
        *TOP_KEYS,
        "scale",
        "state_names",
        "A",
        "B",
        "B_w",
        "B_d",
        "C",
        "D_w",
        "C_a",
        "D_au",
        "D_aw",
        "Gamma",
        "file",
        "input",
        "output",
        "K_d",
        "offset",
        "clip",
        "quantise",
        "step",
        "levels",
        "rule",
        "x",
        "y",
        "u",
        "w_inf",
        "max_iter",
        "eps",
        "equilibrium",
        "theta",
        "eta",
        "initial",
        "box",
        "lower",
        "upper",
        "noise",
        "continuous",
        "dt",
        "key",
        "w",
    }
)

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(10**20), max_value=10**20),
    st.integers(min_value=-3, max_value=8),
    st.sampled_from([10**400, -(10**400)]),  # beyond float64: must not overflow unchecked
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-300, 1e300, 2.5, -1.0]),
    st.text(max_size=12),
    st.sampled_from(
        [
            "case_policy.pt",
            "theta",
            "x[2]",
            "auto",
            "zero",
            "nearest",
            "cartpole",
            "deg",
            "0.014 deg",
            "m/s",
            "m.npy",
            "x.py:f",
            "1e-3",
            ".nan",
            "p" * 300,
            "a\x00b",
            "/",
            ".",
        ]
    ),  # file names the OS refuses or that are directories
)
keys = st.one_of(st.sampled_from(KEYS), st.text(max_size=6), st.integers(-2, 5), st.booleans(), st.none())
structures = st.recursive(
    scalars,
    lambda inner: st.one_of(st.lists(inner, max_size=5), st.dictionaries(keys, inner, max_size=5)),
    max_leaves=30,
)


@pytest.fixture(scope="module")
def case_dir(tmp_path_factory) -> Path:
    """A directory with a valid case (case.yaml + case_policy.pt) shared by all examples."""
    directory = tmp_path_factory.mktemp("fuzz")
    write_case(directory)
    return directory


def _load(raw, base_dir: Path) -> Spec | None:
    try:
        return spec_from_dict(raw, base_dir=base_dir)
    except NNCertError as exc:
        message = str(exc)
        assert message and "\n" not in message, message
        return None


def _at(tree, path):
    for step in path:
        tree = tree[step]
    return tree


def _paths(tree, prefix=()):
    """Every key path into nested dicts and lists of a parsed spec."""
    yield prefix
    if isinstance(tree, dict):
        for key, value in tree.items():
            yield from _paths(value, (*prefix, key))
    elif isinstance(tree, list):
        for index, value in enumerate(tree):
            yield from _paths(value, (*prefix, index))


BASE = base_spec()
PATHS = [p for p in _paths(BASE) if p]
LEAVES = [p for p in PATHS if not isinstance(_at(BASE, p), (dict, list))]


@st.composite
def mutated_specs(draw):
    """The valid spec with one to three edits: a number or name replaced by a scalar, a subtree
    replaced, a key removed or an unknown key added."""
    spec = copy.deepcopy(BASE)
    for _ in range(draw(st.integers(1, 3))):
        edit = draw(st.sampled_from(["leaf", "leaf", "replace", "delete", "add"]))
        path = draw(st.sampled_from(LEAVES if edit == "leaf" else PATHS))
        try:
            parent = _at(spec, path[:-1])
            leaf = path[-1]
            parent[leaf]  # the path may have been cut by an earlier edit
        except (KeyError, IndexError, TypeError):
            continue
        if not isinstance(parent, (dict, list)):  # an earlier edit replaced it by a scalar (a str indexes)
            continue
        if edit == "leaf":
            parent[leaf] = draw(scalars)
        elif edit == "replace":
            parent[leaf] = draw(structures)
        elif edit == "delete":
            del parent[leaf]
        elif isinstance(parent[leaf], dict):
            parent[leaf][draw(keys)] = draw(structures)
        elif isinstance(parent[leaf], list):
            parent[leaf].append(draw(structures))
    return spec


def test_base_spec_loads(case_dir):
    spec = spec_from_dict(copy.deepcopy(BASE), base_dir=case_dir)
    assert spec.plant.n == 4 and spec.plant.p == 4 and spec.plant.m == 1


@FUZZ
@given(raw=structures)
def test_random_structure_loads_or_raises_nncert_error(raw, case_dir):
    _load(raw, case_dir)


@FUZZ
@given(
    raw=st.fixed_dictionaries(
        {"plant": structures, "policy": st.just({"file": "case_policy.pt"})},
        optional={
            "limits": structures,
            "uncertainty": structures,
            "units": structures,
            "attack": structures,
            "watch": structures,
        },
    )
)
def test_random_plant_loads_or_raises_nncert_error(raw, case_dir):
    _load(raw, case_dir)


@FUZZ
@given(raw=mutated_specs())
def test_mutated_spec_loads_or_raises_nncert_error(raw, case_dir):
    spec = _load(raw, case_dir)
    if spec is not None:  # what loads is checked: finite matrices, positive limits
        for name in ("A", "B", "B_w", "B_d", "C", "D_w", "C_a", "D_au", "D_aw", "Gamma"):
            block = getattr(spec.plant, name)
            assert block.dtype == np.float64 and np.all(np.isfinite(block)), name
        assert np.all(spec.plant.Gamma >= 0)
        assert math.isfinite(spec.problem.w_inf) and spec.problem.w_inf >= 0
        for signal in ("x", "y", "u"):
            assert np.all(getattr(spec.problem.limits, signal) > 0)


@FUZZ
@given(raw=mutated_specs())
def test_mutated_spec_text_loads_or_raises_nncert_error(raw, case_dir):
    """The same mutations through the YAML text path (load_spec), as the CLI reads them."""
    try:
        text = yaml.safe_dump(raw, sort_keys=False)
    except yaml.YAMLError:
        return
    path = case_dir / "fuzz.yaml"
    path.write_text(text, encoding="utf-8")
    try:
        load_spec(path)
    except NNCertError:
        pass


@FUZZ
@given(
    text=st.one_of(
        st.text(max_size=200),
        st.builds(lambda base, cut: base[:cut], st.just(yaml.safe_dump(BASE)), st.integers(0, 900)),
    )
)
def test_random_text_loads_or_raises_nncert_error(text, case_dir):
    """Random text and truncations of the valid spec's YAML."""
    path = case_dir / "fuzz_text.yaml"
    path.write_bytes(text.encode("utf-8", errors="surrogatepass"))
    try:
        load_spec(path)
    except NNCertError:
        pass


tensor_keys = st.one_of(
    st.sampled_from(
        [
            "0.weight",
            "0.bias",
            "1.weight",
            "2.weight",
            "2.bias",
            "4.weight",
            "4.bias",
            "net.0.weight",
            "1.running_mean",
            "log_std",
        ]
    ),
    st.text(max_size=8),
)
tensors = st.one_of(
    st.builds(
        lambda shape, value: torch.full(tuple(shape), value, dtype=torch.float64),
        st.lists(st.integers(0, 9), max_size=3),
        st.floats(-2.0, 2.0),
    ),
    st.sampled_from(
        [
            torch.full((8, 4), float("nan")),
            torch.zeros(8, 4, dtype=torch.int64),
            torch.zeros(1, 8, dtype=torch.bool),
            torch.zeros(8, 4).to_sparse(),
            torch.zeros(8, 4, dtype=torch.complex64),
        ]
    ),
)


@FUZZ
@given(state=st.dictionaries(tensor_keys, tensors, max_size=6))
def test_random_state_dict_loads_or_raises_policy_error(state, case_dir):
    path = case_dir / "fuzz_policy.pt"
    torch.save(OrderedDict(state), path)
    try:
        layers = read_layers(path, n_in=4, n_out=1)
    except NNCertError:
        return
    assert layers[0][0].shape[1] == 4 and layers[-1][0].shape[0] == 1
    for W, b in layers:
        assert W.ndim == 2 and b.shape == (W.shape[0],) and np.all(np.isfinite(W)) and np.all(np.isfinite(b))
