"""The front door, `import nncert`: one call per command, in spec units, taking a path, a Spec or
a dict and an in-memory policy; `.to_dict()` equals what the CLI prints with --json."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

import nncert
from nncert_cli.spec.loader import load_spec

REPO = Path(__file__).resolve().parents[2]


def cli_json(cli, *args) -> dict:
    result = cli(*args, "--json")
    assert result.exit_code in (0, 1), result.output
    return json.loads(result.stdout)


def test_certify_to_dict_is_the_cli_json(cli, case):
    result = nncert.certify(case, w=1.0)
    assert result.to_dict() == cli_json(cli, "certify", case, "--w", "1")
    assert result.status == "certified" and result.certified
    spec = load_spec(case)
    # Spec units: the library's physical bound divided by the spec's scale.
    assert result.bounds["x"][2] == pytest.approx(result.certificate.x_bar[2] / spec.scale, rel=1e-15)
    assert result.w_inf == pytest.approx(1.0)


def test_certify_through_a_real_process_equals_the_library(case):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    code = f"import json, nncert; print(json.dumps(nncert.certify({str(case)!r}, w=2.0, method='support').to_dict()))"
    lib = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    cli = subprocess.run(
        [sys.executable, "-m", "nncert_cli", "certify", str(case), "--w", "2", "--method", "support", "--json"],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert lib.returncode == 0, lib.stderr
    assert json.loads(lib.stdout) == json.loads(cli.stdout)


def test_bisect_attack_montecarlo_to_dict_are_the_cli_json(cli, case):
    assert nncert.bisect(case, "40,50", methods="alg1", tol=0.05).to_dict() == cli_json(
        cli, "bisect", case, "--xlim", "40,50", "--method", "alg1", "--tol", "0.05"
    )
    assert nncert.attack(case, w=3.0, horizon=300).to_dict() == cli_json(
        cli, "attack", case, "--w", "3", "--horizon", "300"
    )
    assert nncert.montecarlo(case, w=3.0, steps=3000, seed=2).to_dict() == cli_json(
        cli, "montecarlo", case, "--w", "3", "--steps", "3000", "--seed", "2"
    )


def test_spec_as_dict_and_as_spec_give_the_same_answer(case):
    raw = yaml.safe_load(case.read_text())
    raw["policy"]["file"] = str(case.parent / raw["policy"]["file"])  # a dict resolves against the cwd
    by_path = nncert.certify(case, w=2.0).to_dict()
    assert nncert.certify(raw, w=2.0).to_dict() == by_path
    assert nncert.certify(load_spec(case), w=2.0).to_dict() == by_path


def file_layers(case: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    state = torch.load(case.parent / "case_policy.pt", weights_only=True)
    return [(state["0.weight"].numpy(), state["0.bias"].numpy()), (state["2.weight"].numpy(), state["2.bias"].numpy())]


def test_in_memory_policy_as_arrays_or_module_equals_the_file(case):
    expect = nncert.certify(case, w=2.0).to_dict()
    layers = file_layers(case)
    raw = yaml.safe_load(case.read_text())
    raw["policy"] = {"activation": "relu"}  # no file at all: the policy comes from memory
    assert nncert.certify(raw, w=2.0, policy=layers).to_dict()["bounds"] == expect["bounds"]
    del raw["policy"]  # activation names between the pairs say it instead
    assert nncert.certify(raw, w=2.0, policy=[layers[0], "relu", layers[1]]).to_dict()["bounds"] == expect["bounds"]
    module = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 1)).double()
    with torch.no_grad():
        for lin, (W, b) in zip((module[0], module[2]), layers):
            lin.weight.copy_(torch.from_numpy(W))
            lin.bias.copy_(torch.from_numpy(b))
    assert nncert.certify(case, w=2.0, policy=module).to_dict()["bounds"] == expect["bounds"]
    assert (
        nncert.attack(case, w=3.0, horizon=200, policy=layers).to_dict()
        == nncert.attack(case, w=3.0, horizon=200).to_dict()
    )


def test_module_activations_are_read_from_the_module(case):
    """A Tanh network in memory is a Tanh network: not the same certificate as its ReLU twin."""
    layers = file_layers(case)

    def net(act):
        module = torch.nn.Sequential(torch.nn.Linear(4, 8), act, torch.nn.Linear(8, 1)).double()
        with torch.no_grad():
            for lin, (W, b) in zip((module[0], module[2]), layers):
                lin.weight.copy_(torch.from_numpy(W))
                lin.bias.copy_(torch.from_numpy(b))
        return module

    relu = nncert.certify(case, w=1.0, policy=net(torch.nn.ReLU())).to_dict()
    tanh = nncert.certify(case, w=1.0, policy=net(torch.nn.Tanh())).to_dict()
    pairs = nncert.certify(case, w=1.0, policy=[layers[0], "tanh", layers[1]]).to_dict()
    assert tanh["bounds"] == pairs["bounds"] and tanh["K"] == pairs["K"]
    assert relu["K"] != tanh["K"]


def test_a_different_in_memory_policy_changes_the_answer(case):
    layers = file_layers(case)
    weaker = [(W * (0.5 if k == 0 else 1.0), b) for k, (W, b) in enumerate(layers)]
    assert nncert.certify(case, w=2.0, policy=weaker).to_dict()["K"] != nncert.certify(case, w=2.0).to_dict()["K"]


@pytest.mark.parametrize(
    "policy,match",
    [
        (torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.GELU(), torch.nn.Linear(8, 1)), "got GELU"),
        (torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU()), "ending with a Linear"),
        ([(np.ones((8, 3)), np.zeros(8)), "relu", (np.ones((1, 8)), np.zeros(1))], "takes 3 inputs"),
        ([(np.ones((8, 4)), np.zeros(8)), "swish", (np.ones((1, 8)), np.zeros(1))], "unknown activation"),
        ([(np.ones((8, 4)), np.zeros(8)), (np.ones((1, 8)), np.zeros(1)), "relu"], "between two"),
        ([(np.ones((8, 4)), np.zeros(7))], "expected \\(8,\\)"),
        ([(np.full((1, 4), np.nan), np.zeros(1))], "NaN"),
        ("weights.pt", "expected an nn.Sequential"),
    ],
)
def test_bad_in_memory_policy_is_a_policy_error(policy, match, case):
    with pytest.raises(nncert.PolicyError, match=match):
        nncert.certify(case, policy=policy)


def test_library_errors_are_value_errors(case):
    with pytest.raises(ValueError, match="^method: "):
        nncert.certify(case, method="magic")
    with pytest.raises(ValueError, match="^target: "):
        nncert.attack(case, target="omega")
    with pytest.raises(ValueError, match="^w_inf: "):
        nncert.certify(case, w=-1.0)
    with pytest.raises(nncert.SpecError):
        nncert.certify({"plant": {"A": [[1.0]]}})


def test_a_spec_with_another_policy_keeps_its_level_and_limits(case):
    spec = load_spec(case).with_w(2.0).with_limit(40.0)
    layers = file_layers(case)
    doc = nncert.certify(spec, policy=[layers[0], "relu", layers[1]]).to_dict()
    assert doc["w_inf"] == pytest.approx(2.0) and doc["watch"]["limit"] == pytest.approx(40.0)
    assert doc["bounds"] == nncert.certify(spec).to_dict()["bounds"]


def test_a_spec_that_is_not_a_mapping_is_a_spec_error(tmp_path):
    bad = tmp_path / "list.yaml"
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(nncert.SpecError):
        nncert.certify(bad, policy=torch.nn.Sequential(torch.nn.Linear(4, 1)))
