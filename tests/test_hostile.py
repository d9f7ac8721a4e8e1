"""Hostile inputs: malformed specs and policy files.

Most cases are one mutation of the valid case from conftest.make_case, run through
`nncert certify` (with and without --json). Each must give exit code 2, a one-line message on
stderr that names the problem, no traceback, nothing on stdout, and no file written.
YAML text cases live in tests/hostile/*.yaml, each with an `# expect: <text>` header line; the
binary and structural cases are generated here.
"""

from __future__ import annotations

import base64
import io
import json
import os
import pickle
import random
import struct
import subprocess
import sys
import zipfile
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import DELETE, relu_policy, write_case
from policy_builders import onnx_bytes, safetensors_bytes, state_dict

from nncert_cli.policy.activations import Activation

HOSTILE_DIR = Path(__file__).parent / "hostile"
RELU = "<class 'torch.nn.modules.activation.ReLU'>"
TANH = "<class 'torch.nn.modules.activation.Tanh'>"


@dataclass(frozen=True)
class Case:
    """A hostile input: `build(tmp)` writes its files into tmp and returns the CLI arguments."""

    id: str
    build: Callable[[Path], list[str]]
    expect: tuple[str, ...]  # substrings the message must contain


CASES: list[Case] = []


def case(id: str, *expect: str):
    def register(build):
        CASES.append(Case(id, build, expect))
        return build

    return register


# ---------------------------------------------------------------------------------- builders
def spec_case(id: str, overrides: dict, *expect: str) -> None:
    """The valid case with `overrides` merged into its spec (conftest.merge)."""
    CASES.append(Case(id, lambda tmp: [str(write_case(tmp, spec=overrides))], expect))


def plant_case(id: str, plant: dict, *expect: str) -> None:
    spec_case(id, {"plant": plant}, *expect)


def policy_case(id: str, write: Callable[[Path], None], *expect: str) -> None:
    """The valid spec with its policy file replaced by what `write(path)` puts there."""

    def build(tmp: Path) -> list[str]:
        spec = write_case(tmp)
        policy = tmp / "case_policy.pt"
        policy.unlink()
        write(policy)
        return [str(spec)]

    CASES.append(Case(id, build, expect))


def file_case(id: str, name: str, write: Callable[[Path], None], *expect: str) -> None:
    """The valid spec pointing at policy file `name` (any suffix), holding what `write` puts there."""

    def build(tmp: Path) -> list[str]:
        spec = write_case(tmp, spec={"policy": {"file": name}})
        write(tmp / name)
        return [str(spec)]

    CASES.append(Case(id, build, expect))


def state_dict_case(id: str, state: object, *expect: str) -> None:
    """A policy file holding torch.save(state)."""
    policy_case(id, lambda path: torch.save(state, path), *expect)


def text_case(id: str, text: str | bytes, *expect: str) -> None:
    """A spec file with these exact contents, beside a valid policy.pt."""

    def build(tmp: Path) -> list[str]:
        torch.save(relu_policy(), tmp / "policy.pt")
        path = tmp / "spec.yaml"
        path.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8"))
        return [str(path)]

    CASES.append(Case(id, build, expect))


def edited(changes: dict) -> OrderedDict:
    """relu_policy() with entries replaced (a tensor) or removed (None)."""
    state = relu_policy()
    for key, value in changes.items():
        if value is None:
            del state[key]
        else:
            state[key] = value
    return state


def sequential(*modules: torch.nn.Module) -> OrderedDict:
    return torch.nn.Sequential(*modules).state_dict()


def sb3_global(name: str) -> str:
    """policy_class's ':serialized:' entry as SB3 writes it: a pickle naming one class (protocol 0
    GLOBAL opcode, base64), here built by hand so that the test needs no SB3."""
    module, _, cls = name.rpartition(".")
    return base64.b64encode(f"c{module}\n{cls}\n.".encode()).decode()


BOX = "<class 'gymnasium.spaces.box.Box'>"


def sb3_zip(
    *,
    activation: str | None = RELU,
    state: dict | None = None,
    data: bytes | None = None,
    with_policy: bool = True,
    policy_class: str = "stable_baselines3.common.policies.ActorCriticPolicy",
    action_space: dict | None = None,
    extra_kwargs: dict | None = None,
) -> Callable[[Path], None]:
    """Write a stable-baselines3-like checkpoint by hand: a 'data' JSON and a 'policy.pth'."""
    if state is None:
        net = relu_policy()
        state = {
            "mlp_extractor.policy_net.0.weight": net["0.weight"],
            "mlp_extractor.policy_net.0.bias": net["0.bias"],
            "action_net.weight": net["2.weight"],
            "action_net.bias": net["2.bias"],
            "value_net.weight": torch.zeros(1, 8),
            "value_net.bias": torch.zeros(1),
            "log_std": torch.zeros(1),
        }
    if data is None:
        kwargs = {":type:": "<class 'dict'>", ":serialized:": "gAWVAAAA", **(extra_kwargs or {})}
        if activation is not None:
            kwargs["activation_fn"] = activation
        space = action_space or {":type:": BOX, "_shape": "[1]", "low": "[-inf]", "high": "[inf]"}
        data = json.dumps(
            {
                "policy_class": {":type:": "<class 'abc.ABCMeta'>", ":serialized:": sb3_global(policy_class)},
                "policy_kwargs": kwargs,
                "action_space": space,
                "observation_space": {":type:": BOX, "_shape": "[4]", "low": "[-inf -inf -inf -inf]"},
                "n_envs": 1,
            }
        ).encode()

    def write(path: Path) -> None:
        buf = io.BytesIO()
        torch.save(state, buf)
        with zipfile.ZipFile(path, "w") as zf:
            zf.writestr("data", data)
            if with_policy:
                zf.writestr("policy.pth", buf.getvalue())
            zf.writestr("pytorch_variables.pth", b"")
            zf.writestr("_stable_baselines3_version", "2.2.1")

    return write


# ------------------------------------------------------------------------------- spec: text
def _corpus_files() -> list[Path]:
    return sorted(HOSTILE_DIR.glob("*.yaml"))


for _path in _corpus_files():
    _text = _path.read_text(encoding="utf-8")
    _expect = [line.split(":", 1)[1].strip() for line in _text.splitlines() if line.startswith("# expect:")]
    text_case(f"file:{_path.stem}", _text, *_expect)

text_case("empty spec file", "", "the spec is empty")
text_case("non-UTF-8 bytes", b"nncert: 1\nname: \xff\xfe\xfa caf\xe9\n", "cannot read the spec", "UnicodeDecodeError")
text_case("NUL bytes", b"nncert: 1\x00\x00\nplant: {}\n", "malformed YAML: special characters are not allowed")
text_case("deeply nested flow list", "plant: " + "[" * 5000 + "]" * 5000 + "\n", "nested too deeply")
text_case(
    "spec format version 2",
    "nncert: 2\nplant: {A: [[0.5]], B: [1]}\npolicy: {file: policy.pt}\n",
    "nncert: unsupported spec format version 2",
)
text_case(
    "spec format version true",
    "nncert: true\nplant: {A: [[0.5]], B: [1]}\npolicy: {file: policy.pt}\n",
    "nncert: unsupported spec format version True",
)


@case("spec file missing", "spec file not found", "nosuch.yaml")
def _(tmp):
    return [str(tmp / "nosuch.yaml")]


@case("spec is a directory", "spec file is not a regular file")
def _(tmp):
    (tmp / "specdir").mkdir()
    return [str(tmp / "specdir")]


@case("spec path too long", "cannot access the spec", "File name too long")
def _(tmp):
    return [str(tmp / ("s" * 5000 + ".yaml"))]


# ------------------------------------------------------------------------- spec: structure
spec_case("missing plant", {"plant": DELETE}, "spec: missing required key 'plant'")
spec_case("missing policy", {"policy": DELETE}, "spec: missing required key 'policy'")
spec_case("missing policy.file", {"policy": {"file": DELETE}}, "policy: missing required key 'file'")
plant_case("missing plant.A", {"A": DELETE}, "plant: missing required key 'A'")
plant_case("missing plant.B", {"B": DELETE}, "plant: missing required key 'B'")

spec_case("unknown key: top level", {"colour": "red"}, "spec: unknown key 'colour'")
spec_case("unknown key: units", {"units": {"colour": 1}}, "units: unknown key 'colour'")
plant_case("unknown key: plant", {"E": [[1.0]]}, "plant: unknown key 'E'")
spec_case("unknown key: uncertainty", {"uncertainty": {"Delta": 1}}, "uncertainty: unknown key 'Delta'")
spec_case("unknown key: limits", {"limits": {"w": {"theta": 1}}}, "limits: unknown key 'w'")
spec_case("unknown component: limits.x", {"limits": {"x": {"phi": 5}}}, "limits.x: unknown component 'phi'")
# Interval and combination limits, the plant's offset.
spec_case("interval lo > hi", {"limits": {"x": {"theta": [40, 10]}}}, "limits.x[2]: the interval is empty")
spec_case("interval lo = hi", {"limits": {"x": {"theta": [10, 10]}}}, "limits.x[2]: the interval is empty")
spec_case("interval nan", {"limits": {"x": {"theta": [float("nan"), 10]}}}, "limits.x[2].lo: expected a finite")
spec_case("interval of three", {"limits": {"x": {"theta": [1, 2, 3]}}}, "limits.x[2]: expected a limit")
spec_case("interval no side", {"limits": {"x": {"theta": [None, None]}}}, "limits.x[2]: an interval needs")
spec_case("interval text", {"limits": {"x": {"theta": ["a", 3]}}}, "limits.x[2].lo: expected a number")
spec_case(
    "combination unknown state",
    {"limits": {"z": [{"row": {"phi": 1}, "lo": 0}]}},
    "limits.z[0].row: unknown component 'phi'",
)
spec_case(
    "combination short row", {"limits": {"z": [{"row": [1, 2], "lo": 0}]}}, "limits.z[0].row: expected 4 coefficients"
)
spec_case(
    "combination lo > hi",
    {"limits": {"z": [{"row": [1, 0, 0, 0], "lo": 3, "hi": 1}]}},
    "limits.z[0]: the interval is empty",
)
spec_case("combination no side", {"limits": {"z": [{"row": [1, 0, 0, 0]}]}}, "limits.z[0]: give lo, hi or both")
spec_case("combination zero row", {"limits": {"z": [{"row": [0, 0, 0, 0], "lo": 1}]}}, "every coefficient is zero")
spec_case(
    "combination nan", {"limits": {"z": [{"row": [1, 0, 0, 0], "hi": float("nan")}]}}, "limits.z[0].hi: expected a"
)
spec_case("combination not a list", {"limits": {"z": {"row": [1, 0, 0, 0]}}}, "limits.z: expected a list")
spec_case(
    "combination name taken",
    {"limits": {"z": [{"row": [1, 0, 0, 0], "lo": -1, "name": "theta"}]}},
    "limits.z[0].name: 'theta' is already the name",
)
spec_case(
    "combination unknown key", {"limits": {"z": [{"row": [1, 0, 0, 0], "low": 1}]}}, "limits.z[0]: unknown key 'low'"
)
spec_case(
    "combination u_row long",
    {"limits": {"z": [{"u_row": [1, 2], "hi": 1}]}},
    "limits.z[0].u_row: expected a list of 1 coefficients (one per control), got 2",
)
spec_case("combination u_row text", {"limits": {"z": [{"u_row": "up", "hi": 1}]}}, "limits.z[0].u_row: expected a list")
spec_case(
    "combination u_row nan", {"limits": {"z": [{"u_row": [float("nan")], "hi": 1}]}}, "limits.z[0].u_row[0]: expected a"
)
spec_case(
    "combination zero u_row", {"limits": {"z": [{"u_row": [0], "row": [0, 0, 0, 0], "hi": 1}]}}, "every coefficient"
)
spec_case("combination without a row", {"limits": {"z": [{"lo": 1}]}}, "limits.z[0]: give row (over the states)")
plant_case("offset too short", {"offset": [1.0, 2.0]}, "offset: expected 4 entries (one per state), got 2x1")
plant_case("offset nan", {"offset": [float("nan")] * 4}, "offset: entries must be finite numbers")
plant_case("offset text", {"offset": "up"}, "offset: expected a matrix")
spec_case("equilibrium start short", {"certify": {"start": [1.0, 2.0]}}, "certify.start: expected a number or a list")
spec_case("unknown key: attack", {"attack": {"w_max": 1}}, "attack: unknown key 'w_max'")
spec_case("unknown key: certify", {"certify": {"iters": 3}}, "certify: unknown key 'iters'")
spec_case("unknown key: policy", {"policy": {"path": "p.pt"}}, "policy: unknown key 'path'")
spec_case("unknown key: policy.input", {"policy": {"input": {"shift": 0}}}, "policy.input: unknown key 'shift'")
spec_case("unknown key: policy.output", {"policy": {"output": {"gain": 2}}}, "policy.output: unknown key 'gain'")
spec_case(
    "unknown key: policy.output.quantise",
    {"policy": {"output": {"quantise": {"step": 0.1, "round": "up"}}}},
    "policy.output.quantise: unknown key 'round'",
)

# Wrong types.
plant_case("string where matrix", {"A": "identity"}, "A: expected a matrix (a list of rows), got 'identity'")
plant_case("mapping where matrix", {"A": {"row0": [1, 0]}}, "A:", "expected a matrix")
plant_case("null matrix", {"A": None}, "A: expected a matrix (a list of rows), got None")
plant_case("empty matrix", {"A": []}, "A: expected a non-empty matrix, got an empty list")
plant_case("ragged matrix", {"A": [[1, 0, 0, 0], [0, 1]]}, "A: row 1 has 2 entries, row 0 has 4")
plant_case("rows and numbers mixed", {"A": [[1, 0, 0, 0], 5]}, "A: row 1 is 5, expected a list")
plant_case("3-D matrix", {"A": [[[1.0]]]}, "A: expected a matrix (a list of rows), got more than 2 levels")
plant_case("bool where matrix", {"A": True}, "A: expected a matrix (a list of rows), got True")
plant_case("bool where number in B", {"B": [False, True, False, True]}, "B[0]: expected a number, got False")
plant_case("quoted number in D_w", {"D_w": ["0", "0", "1", "0"]}, "D_w[0]: expected a number, got '0'")
spec_case("bool where number: w_inf", {"attack": {"w_inf": True}}, "attack.w_inf: expected a number, got True")
spec_case("string where number: units.scale", {"units": {"scale": "big"}}, "units.scale: expected a number")
spec_case("list where mapping: plant", {"plant": [[1.0]]}, "plant: expected a mapping, got list")
spec_case("list where mapping: limits", {"limits": [50]}, "limits: expected a mapping, got list")
spec_case("string where mapping: policy", {"policy": "case_policy.pt"}, "policy: expected a mapping, got str")
spec_case("number where path: policy.file", {"policy": {"file": 3}}, "policy.file: expected a file path")
spec_case("float max_iter", {"certify": {"max_iter": 1.5}}, "certify.max_iter: expected a positive integer, got 1.5")
spec_case("bool max_iter", {"certify": {"max_iter": True}}, "certify.max_iter: expected a positive integer, got True")
spec_case("bad equilibrium mode", {"certify": {"equilibrium": "yes"}}, "certify.equilibrium: expected 'auto' or 'zero'")
plant_case("state_names too short", {"state_names": ["a", "b"]}, "plant.state_names: expected a list of 4 strings")
spec_case("unknown watch", {"watch": "phi"}, "watch: expected a state name", "'phi'")
spec_case("watch out of range", {"watch": "x[7]"}, "watch: x[7] is out of range (x has 4 components)")
spec_case("unknown simulator", {"simulator": "pendulum"}, "simulator: expected one of cartpole", "got 'pendulum'")

# Wrong shapes.
plant_case("A not square", {"A": [[1.0, 0.0, 0.0]] * 4}, "A: expected 4x4, got 4x3")
plant_case("B wrong rows", {"B": [0.0, 0.1, 0.0]}, "B: expected 4x?, got 3x1")
plant_case(
    "B 4x2 for a 1-output policy",
    {"B": [[0.0, 0.0], [0.02, 0.0], [0.0, 0.0], [-0.03, 0.0]]},
    "the last layer gives 1 outputs, the spec's control u has 2",
)
plant_case("C wrong columns", {"C": [[1.0, 0.0, 0.0]]}, "C: expected ?x4, got 1x3")
plant_case("D_w wrong rows", {"D_w": [0.0, 0.0, 1.0]}, "D_w: expected 4x1, got 3x1")
plant_case("B_w wrong rows", {"B_w": [[0.0]] * 5}, "B_w: expected 4x1, got 5x1")
plant_case("C_a wrong columns", {"C_a": [[1.0, 0.0]]}, "C_a: expected 1x4, got 1x2")
spec_case(
    "Gamma wrong shape",
    {"plant": {"B_d": [[1.0]] * 4, "C_a": [[0.0, 0.0, 1.0, 0.0]]}, "uncertainty": {"Gamma": [[0.1, 0.1], [0.1, 0.1]]}},
    "Gamma: expected 1x1, got 2x2",
)
spec_case(
    "negative Gamma",
    {"plant": {"B_d": [[1.0]] * 4, "C_a": [[0.0, 0.0, 1.0, 0.0]]}, "uncertainty": {"Gamma": [[-0.1]]}},
    "Gamma: entries must be nonnegative",
)
spec_case("K_d wrong shape", {"policy": {"K_d": [[1.0, 2.0]]}}, "policy.K_d: expected 1x4, got 1x2")
spec_case("K_d as a column", {"policy": {"K_d": [1.0, 2.0, 3.0, 4.0]}}, "policy.K_d: expected 1x4, got 4x1")
spec_case("limits.x list wrong length", {"limits": {"x": [None, 5]}}, "limits.x: expected 4 entries", "got 2")
spec_case(
    "input scale wrong length",
    {"policy": {"input": {"scale": [1.0, 2.0]}}},
    "policy.input.scale: expected a number or a list of 4 numbers, got a list of 2",
)
spec_case("output clip not a pair", {"policy": {"output": {"clip": [1.0]}}}, "policy.output.clip: expected [lo, hi]")
spec_case("output clip reversed", {"policy": {"output": {"clip": [1.0, -1.0]}}}, "policy.output.clip: expected lo < hi")
spec_case(
    "measurement dim 2 vs policy input 4",
    {"plant": {"C": [[1, 0, 0, 0], [0, 0, 1, 0]], "D_w": [0, 1]}, "watch": "x[2]"},
    "the first layer takes 4 inputs, the spec's measurement y has 2",
)

# Huge, NaN and out-of-range entries.
text_case(
    "1e400 in A (inf)",
    "nncert: 1\nplant: {A: [[1e400]], B: [1.0]}\npolicy: {file: policy.pt}\n",
    "A: entries must be finite numbers (found inf at row 0, column 0)",
)
text_case(
    "-1.0e+400 in B (-inf)",
    "nncert: 1\nplant: {A: [[0.5]], B: [-1.0e+400]}\npolicy: {file: policy.pt}\n",
    "B: entries must be finite numbers (found -inf at row 0, column 0)",
)
plant_case(
    ".nan in A", {"A": [[float("nan")] * 4] * 4}, "A: entries must be finite numbers (found nan at row 0, column 0)"
)
plant_case("400-digit integer in A", {"A": [[10**400, 0, 0, 0]] * 4}, "A[0][0]: expected a finite number", "too large")
spec_case(
    "400-digit integer w_inf", {"attack": {"w_inf": 10**400}}, "attack.w_inf: expected a finite number", "too large"
)
spec_case("inf w_inf", {"attack": {"w_inf": float("inf")}}, "attack.w_inf: expected a finite number, got inf")
spec_case("nan w_inf", {"attack": {"w_inf": float("nan")}}, "attack.w_inf: expected a finite number, got nan")
spec_case("negative w_inf", {"attack": {"w_inf": -1.0}}, "attack.w_inf: expected a nonnegative number, got -1")
spec_case("zero limit", {"limits": {"x": {"theta": 0}}}, "limits.x[2]: expected a positive number, got 0")
spec_case("zero units.scale", {"units": {"scale": 0.0}}, "units.scale: expected a positive number, got 0")
spec_case("nan eps", {"certify": {"eps": float("nan")}}, "certify.eps: expected a finite number, got nan")
spec_case("2-D matrix bomb", {"plant": {"A": [[0.0] * 2000] * 2000}}, "A: 2000x2000 is too large")

# Control characters in names would split the one-line message.
spec_case("newline in an unknown key", {"a\nb": 1}, "spec: unknown key 'a\\nb'")
spec_case(
    "newline in policy.file",
    {"policy": {"file": "a\nb.pt"}},
    "policy.file: expected a file path, got 'a\\nb.pt' (control characters)",
)
state_dict_case(
    "newline in a tensor name",
    OrderedDict(relu_policy(), **{"bad\nname": torch.zeros(1)}),
    "unexpected tensor 'bad\\nname'",
)

# Policy path problems.
spec_case("missing policy file", {"policy": {"file": "nosuch.pt"}}, "policy file not found", "nosuch.pt")
spec_case(
    "policy path too long",
    {"policy": {"file": "p" * 5000 + ".pt"}},
    "cannot access the policy file",
    "File name too long",
)


@case("policy is a directory", "policy file is not a regular file")
def _(tmp):
    (tmp / "policydir").mkdir()
    return [str(write_case(tmp, spec={"policy": {"file": "policydir"}}))]


# ------------------------------------------------------------------------------ policy files
policy_case("empty policy file", lambda p: p.write_bytes(b""), "policy file is empty")
policy_case("random bytes", lambda p: p.write_bytes(random.Random(0).randbytes(2048)), "not a torch file")
policy_case("text file", lambda p: p.write_text("0.weight: [[1, 2, 3, 4]]\n"), "not a torch file")
policy_case(
    "pickle of unsupported content",
    lambda p: p.write_bytes(b"\x80\x02\xff\xff\xff"),
    "refused to load: not a torch state dict of plain tensors",
)


def _truncated(path: Path) -> None:
    buf = io.BytesIO()
    torch.save(relu_policy(), buf)
    path.write_bytes(buf.getvalue()[: len(buf.getvalue()) // 2])


policy_case("truncated torch file", _truncated, "not a readable torch file")
state_dict_case("extra tensor", edited({"0.running_mean": torch.zeros(8)}), "unexpected tensor '0.running_mean'")
state_dict_case("extra named tensor", OrderedDict(relu_policy(), log_std=torch.zeros(1)), "unexpected tensor 'log_std'")
state_dict_case("bias without weight", edited({"2.weight": None}), "layer '2' has no weight tensor")
state_dict_case("missing weight", edited({"0.weight": None}), "layer '0' has no weight tensor")
state_dict_case(
    "wrong inner shapes", edited({"2.weight": torch.zeros(1, 5)}), "layer 1 takes 5 inputs but layer 0 gives 8"
)
state_dict_case("bias wrong shape", edited({"0.bias": torch.zeros(7)}), "'0.bias' has shape (7,), expected (8,)")
state_dict_case("1-D weight", edited({"2.weight": torch.zeros(8)}), "'2.weight' has shape (8,), expected a 2-D")
state_dict_case("NaN weight", edited({"0.weight": torch.full((8, 4), float("nan"))}), "layer '0' has NaN or infinite")
state_dict_case(
    "BatchNorm layer",
    sequential(torch.nn.Linear(4, 8), torch.nn.BatchNorm1d(8), torch.nn.ReLU(), torch.nn.Linear(8, 1)),
    "policy.batchnorm_eps: case_policy.pt has BatchNorm layers (1), whose eps a state dict does not record",
)
state_dict_case(
    "LayerNorm layer",
    sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.LayerNorm(8), torch.nn.ReLU(), torch.nn.Linear(8, 1)),
    "'2.weight' has shape (8,), expected a 2-D Linear weight",
)
state_dict_case(
    "layers 0 and 1 adjacent",
    sequential(torch.nn.Linear(4, 8), torch.nn.Linear(8, 1)),
    "layers 0 and 1 are not separated by exactly one activation",
)
state_dict_case(
    "input dim mismatch",
    sequential(torch.nn.Linear(3, 8), torch.nn.ReLU(), torch.nn.Linear(8, 1)),
    "the first layer takes 3 inputs, the spec's measurement y has 4",
)
state_dict_case(
    "output dim mismatch",
    sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2)),
    "the last layer gives 2 outputs, the spec's control u has 1",
)
state_dict_case(
    "two module prefixes",
    OrderedDict(
        [
            ("a.0.weight", torch.zeros(8, 4)),
            ("a.0.bias", torch.zeros(8)),
            ("b.2.weight", torch.zeros(1, 8)),
            ("b.2.bias", torch.zeros(1)),
        ]
    ),
    "tensors come from more than one module",
)
state_dict_case(
    "sparse weight", edited({"0.weight": torch.zeros(8, 4).to_sparse()}), "'0.weight' is a sparse or quantised tensor"
)
state_dict_case(
    "complex weight",
    edited({"0.weight": torch.zeros(8, 4, dtype=torch.complex64)}),
    "'0.weight' has dtype complex64",
    "expected real numbers",
)
state_dict_case("empty state dict", {}, "the state dict is empty")
state_dict_case("dict of ints", {"0.weight": 1, "0.bias": 2}, "entry '0.weight' is a int, not a tensor")
state_dict_case("list of tensors", [torch.zeros(8, 4), torch.zeros(8)], "expected a state dict", "got list")
state_dict_case("a string", "0.weight", "expected a state dict", "got str")
state_dict_case("integer keys", {0: torch.zeros(8, 4)}, "expected a state dict", "keys must be strings")
state_dict_case(
    "a whole nn.Module",
    torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 1)),
    "refused to load: the file asks to import torch.nn.modules.container.Sequential",
    "save model.state_dict() instead",
)


# Training checkpoints (policy.key) and the torch-free reader's checks of the zip's storages.
def checkpoint_case(id: str, key: str | None, *expect: str, checkpoint: object = None) -> None:
    """A training checkpoint {'model': state dict, 'epoch': 3, ...} with `policy.key: key`."""

    def build(tmp: Path) -> list[str]:
        held = checkpoint if checkpoint is not None else {"model": relu_policy(), "epoch": 3, "optimizer": {}}
        spec = {"policy": {"key": key}} if key is not None else None
        return [str(write_case(tmp, state_dict=held, spec=spec))]

    CASES.append(Case(id, build, expect))


checkpoint_case(
    "checkpoint without policy.key", None, "a checkpoint, not a state dict", "'model' (OrderedDict)", "`key: model`"
)
checkpoint_case("policy.key missing", "weights", "policy.key: case_policy.pt has no entry 'weights'", "model, epoch")
checkpoint_case("policy.key below a number", "epoch.model", "policy.key: case_policy.pt's entry 'epoch' is a int")
checkpoint_case("policy.key of a number", "epoch", "expected a state dict", "got int")
checkpoint_case("policy.key of a list", "steps", "got list", checkpoint={"steps": [relu_policy()], "epoch": 3})
checkpoint_case(
    "checkpoint keys with control characters",
    "absent",
    "has no entry 'absent' (its keys: 'bad\\nkey', epoch)",
    checkpoint={"bad\nkey": relu_policy(), "epoch": 3},
)
spec_case("policy.key empty", {"policy": {"key": ""}}, "policy.key: expected the name of a checkpoint entry")
spec_case("policy.key with an empty part", {"policy": {"key": "a..b"}}, "policy.key: expected the name")
spec_case("policy.key a number", {"policy": {"key": 3}}, "policy.key: expected the name of a checkpoint entry")


@case("policy.key on an ONNX file", "policy.key: p.onnx is not a torch checkpoint")
def _(tmp):
    (tmp / "p.onnx").write_bytes(onnx_bytes(_ONNX_LAYERS, _RELU))
    return [str(write_case(tmp, spec={"policy": {"file": "p.onnx", "key": "model"}}))]


def _rezipped(change: Callable[[str, bytes], bytes | None]) -> Callable[[Path], None]:
    """torch.save(relu_policy()) with each member's bytes replaced by change(name, data) (None drops it)."""

    def write(path: Path) -> None:
        buf = io.BytesIO()
        torch.save(relu_policy(), buf)
        out = io.BytesIO()
        with zipfile.ZipFile(buf) as src, zipfile.ZipFile(out, "w") as dst:
            for info in src.infolist():
                data = change(info.filename, src.read(info))
                if data is not None:
                    dst.writestr(info.filename, data)
        path.write_bytes(out.getvalue())

    return write


policy_case(
    "torch storage shorter than its record",
    _rezipped(lambda name, data: data[:16] if name.endswith("/data/0") else data),
    "torch storage data/'0' holds 16 bytes, its record says 32 DoubleStorage elements (256 bytes)",
)
policy_case(
    "torch storage longer than its record",
    _rezipped(lambda name, data: data + bytes(8) if name.endswith("/data/1") else data),
    "torch storage data/'1' holds 72 bytes",
)
policy_case(
    "torch storage missing",
    _rezipped(lambda name, data: None if name.endswith("/data/2") else data),
    "torch file without the storage data/'2' that its pickle names",
)


class _StorageRecord:
    """A storage as torch.save's pickle names it: ('storage', torch.FloatStorage, key, 'cpu', numel)."""

    def __init__(self, key: str, numel: int):
        self.key, self.numel = key, numel


class _TensorRecord:
    """A tensor as torch.save pickles it (torch._utils._rebuild_tensor_v2 of a storage), its size
    and stride whatever the test says."""

    def __init__(self, storage: _StorageRecord, size: tuple, stride: tuple):
        self.storage, self.size, self.stride = storage, size, stride

    def __reduce__(self):
        return torch._utils._rebuild_tensor_v2, (self.storage, 0, self.size, self.stride, False, OrderedDict())


def _hand_saved(tensors: dict[str, _TensorRecord]) -> Callable[[Path], None]:
    """A torch zip written by hand around `tensors` (float32 storages of zeros)."""

    class _Pickler(pickle.Pickler):
        def persistent_id(self, obj):
            if isinstance(obj, _StorageRecord):
                return ("storage", torch.FloatStorage, obj.key, "cpu", obj.numel)
            return None

    def write(path: Path) -> None:
        buf = io.BytesIO()
        _Pickler(buf, protocol=2).dump(OrderedDict(tensors))
        with zipfile.ZipFile(path, "w") as zf:
            zf.writestr("archive/data.pkl", buf.getvalue())
            zf.writestr("archive/byteorder", "little")
            zf.writestr("archive/version", "3\n")
            for record in {t.storage.key: t.storage for t in tensors.values()}.values():
                zf.writestr(f"archive/data/{record.key}", bytes(4 * record.numel))

    return write


_S16 = _StorageRecord("0", 16)
policy_case(
    "torch tensor larger than its storage",
    _hand_saved({"0.weight": _TensorRecord(_S16, (8, 4), (4, 1))}),
    "a tensor of size [8, 4] reaches element 31 of a storage of 16",
)
policy_case(
    "torch tensor of stride 0 claiming 2^40 elements",
    _hand_saved({"0.weight": _TensorRecord(_S16, (2**20, 2**20), (0, 0))}),
    "the torch file's tensors claim over 67108864 elements",
)
policy_case(
    "torch tensor with a negative stride",
    _hand_saved({"0.weight": _TensorRecord(_S16, (4, 4), (-1, 1))}),
    "not a readable torch file",
)
policy_case(
    "torch file with an unknown byte order",
    _rezipped(lambda name, data: b"middle" if name.endswith("/byteorder") else data),
    "unknown byte order 'middle'",
)


def _torchscript(path: Path) -> None:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch.jit is deprecated, and still what users have
        module = torch.jit.script(torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 1)))
        torch.jit.save(module, path)


policy_case("TorchScript module", _torchscript, "a TorchScript module (torch.jit.save)", "save model.state_dict()")
state_dict_case(
    "named layers that do not chain",
    OrderedDict(
        [
            ("fc1.weight", torch.zeros(8, 4)),
            ("fc1.bias", torch.zeros(8)),
            ("out.weight", torch.zeros(1, 6)),
            ("out.bias", torch.zeros(1)),
        ]
    ),
    "in the order saved, do not chain from 4 inputs to 1 outputs",
    "fc1.weight (8, 4)",
    "out.weight (1, 6)",
)

# safetensors files: the header is checked before any data is read.
_ST_GOOD = safetensors_bytes(state_dict([(np.zeros((8, 4)), np.zeros(8)), (np.zeros((1, 8)), np.zeros(1))]))
_ST_SIZE = struct.unpack("<Q", _ST_GOOD[:8])[0]
_ST_HEADER = json.loads(_ST_GOOD[8 : 8 + _ST_SIZE])


def _st_with(header: dict | bytes, *, length: int | None = None) -> Callable[[Path], None]:
    text = header if isinstance(header, bytes) else json.dumps(header).encode()
    raw = struct.pack("<Q", len(text) if length is None else length) + text + _ST_GOOD[8 + _ST_SIZE :]
    return lambda path: path.write_bytes(raw)


def _st_entry(**change) -> dict:
    return {**_ST_HEADER, "0.weight": {**_ST_HEADER["0.weight"], **change}}


file_case(
    "safetensors shorter than its header length",
    "p.safetensors",
    lambda p: p.write_bytes(b"\x05\x00"),
    "not a safetensors file",
)
file_case(
    "safetensors header length beyond the file",
    "p.safetensors",
    _st_with(_ST_HEADER, length=2**62),
    "malformed safetensors header (it claims",
)
file_case(
    "safetensors header not JSON",
    "p.safetensors",
    _st_with(b"{not json at all"),
    "malformed safetensors header (not JSON)",
)
file_case("safetensors header a list", "p.safetensors", _st_with(b"[1, 2, 3]"), "not a JSON object")
file_case("safetensors header not UTF-8", "p.safetensors", _st_with(b'{"\xff\xfe": 1}'), "not JSON")
file_case(
    "safetensors entry without offsets",
    "p.safetensors",
    _st_with({**_ST_HEADER, "0.weight": {"dtype": "F64", "shape": [8, 4]}}),
    "malformed safetensors header entry",
)
file_case(
    "safetensors offsets outside the file",
    "p.safetensors",
    _st_with(_st_entry(data_offsets=[0, 2**40])),
    "outside the file's",
)
file_case("safetensors shape overflowing", "p.safetensors", _st_with(_st_entry(shape=[2**62, 2**62])), "claims")
file_case("safetensors negative shape", "p.safetensors", _st_with(_st_entry(shape=[-8, 4])), "malformed shape")
file_case(
    "safetensors integer tensor",
    "p.safetensors",
    _st_with(_st_entry(dtype="I64")),
    "has dtype I64, expected F64, F32, F16 or BF16",
)
file_case("safetensors bool tensor", "p.safetensors", _st_with(_st_entry(dtype="BOOL")), "has dtype BOOL")
file_case(
    "safetensors with no tensors",
    "p.safetensors",
    lambda p: p.write_bytes(struct.pack("<Q", 2) + b"{}"),
    "holds no tensors",
)
file_case(
    "safetensors data not covered by the header",
    "p.safetensors",
    _st_with({"__metadata__": {}}),
    "malformed safetensors file",
)


@case(
    "safetensors without policy.activation",
    "p.safetensors is a torch state dict, which does not record",
    "add `activation: relu`",
)
def _st_without_activation(tmp: Path) -> list[str]:
    spec = write_case(tmp, spec={"policy": {"file": "p.safetensors", "activation": DELETE}})
    (tmp / "p.safetensors").write_bytes(_ST_GOOD)
    return [str(spec)]


# ONNX models: only the operators of a Linear / activation chain; sizes checked before data.
_ONNX_LAYERS = [(np.zeros((8, 4)), np.zeros(8)), (np.zeros((1, 8)), np.zeros(1))]
_RELU = (Activation("relu"),)


def _onnx(**kw) -> Callable[[Path], None]:
    return lambda path: path.write_bytes(onnx_bytes(_ONNX_LAYERS, _RELU, **kw))


def _onnx_edit(edit: Callable) -> Callable[[Path], None]:
    def write(path: Path) -> None:
        import onnx

        model = onnx.load_model_from_string(onnx_bytes(_ONNX_LAYERS, _RELU))
        edit(model)
        path.write_bytes(model.SerializeToString())

    return write


def _oversized(model) -> None:
    w = model.graph.initializer[0]
    del w.dims[:]
    w.dims.extend([2**20, 2**20])  # claims 2^40 elements, holds 32


def _short_tensor(model) -> None:
    w = model.graph.initializer[0]
    w.raw_data = w.raw_data[:16]


def _external(model) -> None:
    from onnx import TensorProto

    w = model.graph.initializer[0]
    w.data_location = TensorProto.EXTERNAL
    entry = w.external_data.add()
    entry.key, entry.value = "location", "/etc/passwd"


def _int_weights(model) -> None:
    from onnx import numpy_helper

    model.graph.initializer[0].CopyFrom(numpy_helper.from_array(np.zeros((8, 4), dtype=np.int64), "W0"))


def _custom_domain(model) -> None:
    model.graph.node[1].domain = "com.example"


def _branch(model) -> None:
    from onnx import helper

    model.graph.node.insert(2, helper.make_node("Relu", ["z0"], ["side"]))


for _op in ("Softmax", "Elu", "Clip", "Dropout", "Expand"):
    file_case(f"ONNX with {_op}", "p.onnx", _onnx(extra_nodes=[(_op, {})]), f"ONNX operator {_op} is not supported")
file_case("ONNX Conv without weights", "p.onnx", _onnx(extra_nodes=[("Conv", {})]), "ONNX Conv must take the data")
file_case("ONNX Mul without a constant", "p.onnx", _onnx(extra_nodes=[("Mul", {})]), "ONNX Mul must take the data")
file_case(
    "ONNX BatchNormalization without statistics",
    "p.onnx",
    _onnx(extra_nodes=[("BatchNormalization", {})]),
    "ONNX BatchNormalization needs the data and constant scale, B, mean and var",
)
file_case(
    "ONNX Transpose of the data with a bad perm",
    "p.onnx",
    _onnx(extra_nodes=[("Transpose", {"perm": [0, 0]})]),
    "ONNX Transpose with perm [0, 0] on a tensor of rank 2",
)
file_case(
    "ONNX not protobuf", "p.onnx", lambda p: p.write_bytes(b"\x08\x07garbage\xff" * 20), "not a readable ONNX model"
)
file_case("ONNX oversized tensor", "p.onnx", _onnx_edit(_oversized), "claims 1099511627776 elements")
file_case("ONNX tensor shorter than its shape", "p.onnx", _onnx_edit(_short_tensor), "holds 16 values or bytes")
file_case("ONNX external data at an absolute path", "p.onnx", _onnx_edit(_external), "'/etc/passwd', outside")
file_case("ONNX integer weights", "p.onnx", _onnx_edit(_int_weights), "ONNX Gemm has an input of type INT64")
file_case("ONNX custom-domain operator", "p.onnx", _onnx_edit(_custom_domain), "ONNX operator com.example.Relu")
file_case("ONNX branching graph", "p.onnx", _onnx_edit(_branch), "not a single chain")
file_case(
    "ONNX Gemm with transA",
    "p.onnx",
    _onnx_edit(lambda m: m.graph.node[0].attribute.append(__import__("onnx").helper.make_attribute("transA", 1))),
    "ONNX Gemm takes the data of shape 1x4, expected n x 1 (a column)",
)


def onnx_external_case(id: str, edit: Callable[[Path, dict], None], *expect: str) -> None:
    """A policy whose first weight lives in a side file `p.onnx.data` (as torch.onnx.export writes
    it), with `edit(tmp, entries)` changing the record {location, offset, length} or the files."""

    def build(tmp: Path) -> list[str]:
        import onnx
        from onnx import TensorProto

        model = onnx.load_model_from_string(onnx_bytes(_ONNX_LAYERS, _RELU))
        w = model.graph.initializer[0]
        (tmp / "p.onnx.data").write_bytes(w.raw_data)
        entries = {"location": "p.onnx.data", "offset": "0", "length": str(len(w.raw_data))}
        edit(tmp, entries)
        w.ClearField("raw_data")
        w.data_location = TensorProto.EXTERNAL
        for key, value in entries.items():
            entry = w.external_data.add()
            entry.key, entry.value = key, value
        (tmp / "p.onnx").write_bytes(model.SerializeToString())
        return [str(write_case(tmp, spec={"policy": {"file": "p.onnx"}}))]

    CASES.append(Case(id, build, expect))


def _outside(tmp: Path, entries: dict) -> None:
    """The side file moved to the folder above, where the record points: a real file, refused."""
    outside = tmp.parent / f"{tmp.name}-outside.data"
    (tmp / "p.onnx.data").rename(outside)
    entries["location"] = f"../{outside.name}"


def _symlink_out(tmp: Path, entries: dict) -> None:
    outside = tmp.parent / f"{tmp.name}-outside.data"
    (tmp / "p.onnx.data").rename(outside)
    (tmp / "p.onnx.data").symlink_to(outside)


onnx_external_case("ONNX external data in the folder above", _outside, "outside the model's folder")
onnx_external_case(
    "ONNX external data that leaves the folder",
    lambda tmp, e: e.update(location="../" + tmp.name + "/../x.data"),
    "outside the model's folder",
)
onnx_external_case("ONNX external data through a link outside", _symlink_out, "outside the model's folder")
onnx_external_case("ONNX external data whose length lies", lambda tmp, e: e.update(length="16"), "claims 16 bytes")
onnx_external_case(
    "ONNX external data past the end of its file",
    lambda tmp, e: e.update(offset="200"),
    "claims bytes 200 to 456 of 'p.onnx.data', which has 256",
)
onnx_external_case(
    "ONNX external data file missing",
    lambda tmp, e: (tmp / "p.onnx.data").unlink(),
    "external data file 'p.onnx.data' is not there",
)
onnx_external_case(
    "ONNX external data offset not a number", lambda tmp, e: e.update(offset="-8"), "offset '-8', not a number"
)
onnx_external_case("ONNX external data unknown key", lambda tmp, e: e.update(basepath="/"), "external data key")
onnx_external_case("ONNX external data at the folder itself", lambda tmp, e: e.update(location="."), "is not there")


def _conv_model(**attrs) -> Callable[[Path], None]:
    """Input N x 4 x 1 x 1, a Conv with a 3x3 kernel (attributes as given), Relu, Flatten, Gemm."""

    def write(path: Path) -> None:
        from onnx import TensorProto, helper, numpy_helper

        nodes = [
            helper.make_node("Conv", ["y", "K", "kb"], ["c"], **attrs),
            helper.make_node("Relu", ["c"], ["h"]),
            helper.make_node("Flatten", ["h"], ["f"]),
            helper.make_node("Gemm", ["f", "W", "b"], ["u"], transB=1),
        ]
        inits = [
            numpy_helper.from_array(np.zeros((8, 4, 3, 3)), "K"),
            numpy_helper.from_array(np.zeros(8), "kb"),
            numpy_helper.from_array(np.zeros((1, 8)), "W"),
            numpy_helper.from_array(np.zeros(1), "b"),
        ]
        graph = helper.make_graph(
            nodes,
            "p",
            [helper.make_tensor_value_info("y", TensorProto.DOUBLE, ["N", 4, 1, 1])],
            [helper.make_tensor_value_info("u", TensorProto.DOUBLE, ["N", 1])],
            initializer=inits,
        )
        path.write_bytes(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString())

    return write


file_case("ONNX Conv with groups", "p.onnx", _conv_model(pads=[1, 1, 1, 1], group=2), "ONNX Conv with group 2")
file_case(
    "ONNX Conv whose pads grow the image",
    "p.onnx",
    _conv_model(pads=[2, 2, 2, 2]),
    "gives an output of size 3 along axis 2",
    "keep the image 1x1",
)
file_case("ONNX Conv kernel_shape that lies", "p.onnx", _conv_model(kernel_shape=[1, 1]), "kernel_shape [1, 1] is not")
file_case("ONNX Conv with auto_pad nonsense", "p.onnx", _conv_model(auto_pad="ODD"), "auto_pad 'ODD'")


def _leaky_alpha(model) -> None:
    from onnx import helper

    node = model.graph.node[1]
    node.op_type = "LeakyRelu"
    node.attribute.append(helper.make_attribute("alpha", 1.5))


file_case("ONNX LeakyRelu slope above 1", "p.onnx", _onnx_edit(_leaky_alpha), "slope must lie in [0, 1]")
file_case(
    "ONNX wrong input size",
    "p.onnx",
    lambda p: p.write_bytes(onnx_bytes([(np.zeros((8, 3)), np.zeros(8)), (np.zeros((1, 8)), np.zeros(1))], _RELU)),
    "the first layer takes 3 inputs",
)

# SB3-like checkpoints, built by hand.
spec_case(
    "state dict without policy.activation",
    {"policy": {"activation": DELETE}},
    "policy.activation: case_policy.pt is a torch state dict, which does not record its activation",
    "add `activation: relu` under `policy:`",
)
spec_case("unknown activation", {"policy": {"activation": "gelu"}}, "policy.activation: unknown activation 'gelu'")
spec_case(
    "leaky_relu without its slope", {"policy": {"activation": "leaky_relu"}}, "leaky_relu needs its negative slope"
)
spec_case("leaky_relu slope above 1", {"policy": {"activation": "leaky_relu(1.5)"}}, "slope must lie in [0, 1]")
spec_case(
    "activation list too long",
    {"policy": {"activation": ["relu", "tanh"]}},
    "the network has 1 hidden layers, the list gives 2",
)
spec_case("activation not a name", {"policy": {"activation": 3}}, "policy.activation: expected an activation name")
policy_case("SB3 zip without policy.pth", sb3_zip(with_policy=False), "SB3 checkpoint without policy.pth")
policy_case(
    "SB3 zip with Tanh, spec says relu", sb3_zip(activation=TANH), "the spec says relu, but case_policy.pt records tanh"
)
policy_case("SB3 zip with the default (Tanh), spec says relu", sb3_zip(activation=None), "records tanh")
policy_case(
    "SB3 zip with ELU",
    sb3_zip(activation="<class 'torch.nn.modules.activation.ELU'>"),
    "uses activation ELU",
    "nncert relaxes ReLU, Tanh",
)
policy_case(
    "SB3 zip of an unknown policy class",
    sb3_zip(policy_class="sb3_contrib.tqc.policies.TQCPolicy"),
    "the SB3 policy class is sb3_contrib.tqc.policies.TQCPolicy",
)
policy_case(
    "SB3 zip of a CNN policy",
    sb3_zip(policy_class="stable_baselines3.common.policies.ActorCriticCnnPolicy"),
    "policy class is stable_baselines3.common.policies.ActorCriticCnnPolicy",
)
policy_case(
    "SB3 zip with a Discrete action space",
    sb3_zip(action_space={":type:": "<class 'gymnasium.spaces.discrete.Discrete'>", "n": "2"}),
    "action space is gymnasium.spaces.discrete.Discrete",
    "continuous (Box)",
)
policy_case(
    "SB3 zip with an unreadable action bound",
    sb3_zip(action_space={":type:": BOX, "_shape": "[1]", "low": "[-1. ...]", "high": "[1.]"}),
    "SB3 action_space.low is not readable",
)
policy_case(
    "SB3 zip with an unknown policy_kwargs entry",
    sb3_zip(extra_kwargs={"features_extractor_class": "X"}),
    "policy_kwargs has 'features_extractor_class'",
)
policy_case("SB3 zip without policy_class", sb3_zip(data=b'{"policy_kwargs": {}}'), "without a readable policy_class")
policy_case(
    "SB3 zip with a squashing PPO without gSDE",
    sb3_zip(extra_kwargs={"squash_output": "True"}),
    "squash_output=True without gSDE",
)
policy_case(
    "SB3 SAC zip without actor.mu",
    sb3_zip(
        policy_class="stable_baselines3.sac.policies.SACPolicy",
        action_space={":type:": BOX, "low": "[-2.]", "high": "[2.]"},
    ),
    "no 'actor.mu' tensors",
)
policy_case(
    "SB3 SAC zip with an unbounded action space",
    sb3_zip(policy_class="stable_baselines3.sac.policies.SACPolicy"),
    "action space is unbounded",
)
policy_case("SB3 zip with broken data", sb3_zip(data=b"{not json"), "without a readable 'data' entry")
policy_case(
    "SB3 zip without action_net",
    sb3_zip(
        state={
            "mlp_extractor.policy_net.0.weight": torch.zeros(8, 4),
            "mlp_extractor.policy_net.0.bias": torch.zeros(8),
        }
    ),
    "no 'action_net' tensors",
)


def _corrupt_member(path: Path) -> None:
    """A valid SB3 zip whose policy.pth bytes are flipped after writing (CRC mismatch)."""
    sb3_zip()(path)
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("policy.pth")
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    for k in range(start + 100, start + 140):
        raw[k] ^= 0xFF
    path.write_bytes(bytes(raw))


policy_case("SB3 zip with a corrupt member", _corrupt_member, "corrupt zip archive")


# ------------------------------------------------------------------------ code execution (4)
class _Payload:
    """Unpickling this object runs `func(*args)`: the classic pickle code-execution payload."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _payloads(marker: Path) -> dict[str, object]:
    import builtins

    return {
        "os.system": _Payload(os.system, f"touch {marker}"),
        "builtins.exec": _Payload(builtins.exec, f"open({str(marker)!r}, 'w').write('pwned')"),
        "nested in a state dict": OrderedDict(relu_policy(), evil=_Payload(os.system, f"touch {marker}")),
    }


def _write_payload(kind: str, how: str) -> Callable[[Path], list[str]]:
    def build(tmp: Path) -> list[str]:
        spec = write_case(tmp)
        policy = tmp / "case_policy.pt"
        payload = _payloads(tmp / "MARKER")[kind]
        if how == "torch.save":
            torch.save(payload, policy)
        elif how == "legacy torch.save":
            torch.save(payload, policy, _use_new_zipfile_serialization=False)
        elif how == "raw pickle":
            policy.write_bytes(pickle.dumps(payload))
        else:  # inside an SB3 zip, as its policy.pth
            sb3_zip(state=payload)(policy)
        return [str(spec)]

    return build


PAYLOADS = [
    (kind, how)
    for kind in ("os.system", "builtins.exec", "nested in a state dict")
    for how in ("torch.save", "legacy torch.save", "raw pickle", "SB3 policy.pth")
]


# ------------------------------------------------------------------------------------ checks
def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*")}


def _check_refused(cli, tmp_path, monkeypatch, args: list[str], expect, as_json: bool):
    monkeypatch.chdir(tmp_path)  # anything written to the working directory shows up in the snapshot
    before = _snapshot(tmp_path)
    result = cli("certify", *args, *(["--json"] if as_json else []))
    message = result.stderr.strip()
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    assert result.exit_code == 2, (result.exit_code, message)
    assert result.stdout == ""
    assert "Traceback" not in result.stderr
    assert "\n" not in message, message
    assert message.startswith("Error: "), message
    assert "internal error" not in message
    for text in expect:
        assert text in message, (text, message)
    assert _snapshot(tmp_path) == before
    return message


def test_corpus_is_large():
    assert len(CASES) >= 100, len(CASES)
    assert len({c.id for c in CASES}) == len(CASES), "duplicate case ids"


def test_corpus_files_have_expectations():
    for path in _corpus_files():
        assert "# expect:" in path.read_text(encoding="utf-8"), path.name


@pytest.mark.parametrize("as_json", [False, True], ids=["table", "json"])
@pytest.mark.parametrize("hostile", CASES, ids=[c.id for c in CASES])
def test_hostile_input_is_refused(hostile: Case, as_json, cli, tmp_path, monkeypatch):
    args = hostile.build(tmp_path)
    _check_refused(cli, tmp_path, monkeypatch, args, hostile.expect, as_json)
    assert not (tmp_path / "MARKER").exists()


def test_base_case_and_sb3_zip_are_valid(cli, tmp_path, make_case):
    """The positive controls: the unmutated case and a hand-built ReLU SB3 zip both certify."""
    spec = make_case(tmp_path)
    assert cli("certify", spec).exit_code == 0
    sb3_zip()(tmp_path / "case_policy.pt")
    result = cli("certify", spec, "--json")
    assert result.exit_code == 0, result.stderr
    assert json.loads(result.stdout)["status"] == "certified"


@pytest.mark.parametrize("kind,how", PAYLOADS, ids=[f"{k} via {h}" for k, h in PAYLOADS])
def test_pickle_payload_is_refused_without_running(kind, how, cli, tmp_path, monkeypatch):
    args = _write_payload(kind, how)(tmp_path)
    message = _check_refused(cli, tmp_path, monkeypatch, args, ("refused to load",), as_json=True)
    assert not (tmp_path / "MARKER").exists(), "the payload ran"
    assert "weights_only" not in message  # no advice to disable the safe loader


def test_payload_would_run_if_unpickled(tmp_path):
    """The control: the payload is real (plain pickle runs it), so the refusal above means something."""
    marker = tmp_path / "MARKER"
    pickle.loads(pickle.dumps(_payloads(marker)["os.system"]))
    assert marker.exists()


def test_payload_refused_by_the_installed_command(tmp_path):
    """The same refusal through a real `nncert` process (no click test runner in between)."""
    spec = write_case(tmp_path)
    torch.save(_payloads(tmp_path / "MARKER")["os.system"], tmp_path / "case_policy.pt")
    proc = subprocess.run(
        [sys.executable, "-m", "nncert_cli", "certify", str(spec), "--json"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert "refused to load" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "MARKER").exists()


def test_yaml_python_tag_does_not_run(cli, tmp_path, monkeypatch):
    torch.save(relu_policy(), tmp_path / "policy.pt")
    marker = tmp_path / "MARKER"
    spec = tmp_path / "spec.yaml"
    spec.write_text(
        f'nncert: 1\nplant: !!python/object/apply:os.system ["touch {marker}"]\npolicy: {{file: policy.pt}}\n'
    )
    _check_refused(cli, tmp_path, monkeypatch, [str(spec)], ("malformed YAML",), as_json=True)
    assert not marker.exists()


def test_hand_saved_torch_files_are_real_ones(tmp_path):
    """The control for the hand-written torch zips above: with honest sizes torch.load reads one,
    and so does nncert, to the same arrays (so the refusals above are of the lies alone)."""
    from nncert_cli.policy.readers.torch_zip import read_torch_zip

    path = tmp_path / "hand.pt"
    _hand_saved({"w": _TensorRecord(_S16, (4, 4), (1, 4)), "v": _TensorRecord(_S16, (3,), (5,))})(path)
    theirs = torch.load(path, weights_only=True)
    mine = read_torch_zip(path, path.read_bytes())
    assert set(theirs) == set(mine) == {"w", "v"}
    for key in theirs:
        assert theirs[key].shape == mine[key].shape and np.array_equal(theirs[key].double().numpy(), mine[key])
