"""Reading policy files: a plain torch state dict of an nn.Sequential of Linear/ReLU layers, or a
stable-baselines3 PPO checkpoint (.zip), always with `weights_only=True`.
"""

from __future__ import annotations

import io
import json
import re
import warnings
import zipfile
import zlib
from pathlib import Path

import numpy as np

from nncert_cli.errors import PolicyError, require_file
from nncert_cli.policy import Layer

_KEY = re.compile(r"^(?P<prefix>(?:.*\.)?)(?P<index>\d+)\.(?P<kind>weight|bias)$")
_SB3_ACTOR = ("mlp_extractor.policy_net.", "action_net.")


def read_layers(path: Path, *, n_in: int, n_out: int) -> list[Layer]:
    """The affine layers (W, b) of the policy file at `path`, checked against (n_in, n_out)."""
    path = Path(path)
    require_file(path, "policy file", PolicyError)
    if path.stat().st_size == 0:
        raise PolicyError(f"policy file is empty: {path}")
    try:
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as zf:
                names = zf.namelist()
                if "policy.pth" in names:
                    layers = _sb3_layers(path, zf)
                    return _checked(layers, path, n_in, n_out)
                if "data" in names:  # SB3's other entries; a torch.save file has '<name>/data.pkl'
                    raise PolicyError(f"{path}: SB3 checkpoint without policy.pth (nothing to certify)")
    except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError) as exc:
        raise PolicyError(f"{path}: corrupt zip archive ({exc})") from None
    state = _torch_load(path, path.read_bytes())
    return _checked(_sequential_layers(state, path), path, n_in, n_out)


def _torch_load(path: Path, raw: bytes) -> dict:
    import pickle

    import torch

    if not (raw[:2] == b"PK" or raw[:1] == b"\x80"):  # neither torch's zip format nor a pickle
        raise PolicyError(f"{path}: not a torch file (expected a state dict saved with torch.save)")
    try:
        with warnings.catch_warnings():  # torch warns about pickle protocols on stderr
            warnings.simplefilter("ignore")
            obj = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # torch's message advises weights_only=False; say instead what the file wanted.
        text = str(exc)
        wanted = re.search(r"GLOBAL ([\w.]+)", text)
        if wanted:
            raise PolicyError(
                f"{path}: refused to load: the file asks to import {wanted[1]} "
                "(a policy file must hold only tensors, never code)"
            ) from None
        detail = re.search(r"Unsupported operand \d+", text)
        raise PolicyError(
            f"{path}: refused to load: not a torch state dict of plain tensors "
            f"({detail[0] if detail else 'unsupported pickle content'})"
        ) from None
    except Exception as exc:  # torch raises RuntimeError, EOFError, ... on corrupt files
        raise PolicyError(f"{path}: not a readable torch file ({type(exc).__name__})") from None
    if not isinstance(obj, dict):
        raise PolicyError(f"{path}: expected a state dict (a mapping of names to tensors), got {type(obj).__name__}")
    for key, value in obj.items():
        if not isinstance(key, str):
            raise PolicyError(f"{path}: expected a state dict, but its keys must be strings (found {key!r:.40})")
        if not isinstance(value, torch.Tensor):
            raise PolicyError(f"{path}: entry {key!r} is a {type(value).__name__}, not a tensor")
        if value.layout != torch.strided or value.is_quantized:
            raise PolicyError(f"{path}: entry {key!r} is a sparse or quantised tensor, expected a plain dense one")
        if value.is_complex():
            raise PolicyError(
                f"{path}: entry {key!r} has dtype {str(value.dtype).removeprefix('torch.')}, expected real numbers"
            )
    return obj


def _sequential_layers(state: dict, path: Path) -> list[Layer]:
    """Linear layers of an nn.Sequential, from keys like '0.weight', '2.bias' (any common prefix)."""
    if not state:
        raise PolicyError(f"{path}: the state dict is empty")
    entries: dict[int, dict[str, object]] = {}
    prefixes = set()
    for key, tensor in state.items():
        match = _KEY.match(key)
        if match is None:
            raise PolicyError(
                f"{path}: unexpected tensor {key!r} (expected '<index>.weight' / '<index>.bias' of Linear layers)"
            )
        prefixes.add(match["prefix"])
        entries.setdefault(int(match["index"]), {})[match["kind"]] = tensor
    if len(prefixes) > 1:
        raise PolicyError(f"{path}: tensors come from more than one module ({', '.join(sorted(prefixes))})")
    indices = sorted(entries)
    for a, b in zip(indices, indices[1:]):
        if b - a != 2:
            raise PolicyError(
                f"{path}: layers {a} and {b} are not separated by exactly one activation "
                "(expected nn.Sequential(Linear, ReLU, Linear, ...))"
            )
    prefix = prefixes.pop()
    return [_layer(entries[i], f"{prefix}{i}", path) for i in indices]


def _sb3_layers(path: Path, zf: zipfile.ZipFile) -> list[Layer]:
    """The deterministic actor of a stable-baselines3 ActorCriticPolicy: policy_net then action_net."""
    _check_sb3_activation(path, zf)
    state = _torch_load(path, zf.read("policy.pth"))
    hidden = {k[len(_SB3_ACTOR[0]) :]: v for k, v in state.items() if k.startswith(_SB3_ACTOR[0])}
    head = {k[len(_SB3_ACTOR[1]) :]: v for k, v in state.items() if k.startswith(_SB3_ACTOR[1])}
    if not head:
        raise PolicyError(f"{path}: no 'action_net' tensors in policy.pth (not an SB3 actor-critic checkpoint)")
    layers = _sequential_layers(hidden, path) if hidden else []
    return layers + [_layer(head, "action_net", path)]


def _check_sb3_activation(path: Path, zf: zipfile.ZipFile) -> None:
    try:
        data = json.loads(zf.read("data"))
    except (KeyError, ValueError):
        raise PolicyError(f"{path}: SB3 checkpoint without a readable 'data' entry") from None
    kwargs = data.get("policy_kwargs", {}) if isinstance(data, dict) else {}
    activation = kwargs.get("activation_fn") if isinstance(kwargs, dict) else None
    # SB3's ActorCriticPolicy defaults to Tanh; only an explicit ReLU is certifiable here.
    if not (isinstance(activation, str) and activation.endswith(".ReLU'>")):
        found = activation if isinstance(activation, str) else "Tanh (SB3's default)"
        raise PolicyError(f"{path}: the SB3 policy uses activation {found}; nncert certifies ReLU networks")


def _layer(entry: dict, name: str, path: Path) -> Layer:
    if "weight" not in entry or "bias" not in entry:
        missing = "weight" if "weight" not in entry else "bias"
        raise PolicyError(f"{path}: layer '{name}' has no {missing} tensor")
    W = entry["weight"].detach().to("cpu").double().numpy()
    b = entry["bias"].detach().to("cpu").double().numpy()
    if W.ndim != 2:
        raise PolicyError(
            f"{path}: '{name}.weight' has shape {tuple(W.shape)}, expected a 2-D Linear weight (not a Linear layer)"
        )
    if b.shape != (W.shape[0],):
        raise PolicyError(
            f"{path}: '{name}.bias' has shape {tuple(b.shape)}, expected ({W.shape[0]},) to match '{name}.weight'"
        )
    if not (np.all(np.isfinite(W)) and np.all(np.isfinite(b))):
        raise PolicyError(f"{path}: layer '{name}' has NaN or infinite entries")
    return W.copy(), b.copy()


def _checked(layers: list[Layer], path: Path, n_in: int, n_out: int) -> list[Layer]:
    if layers[0][0].shape[1] != n_in:
        raise PolicyError(
            f"{path}: the first layer takes {layers[0][0].shape[1]} inputs, the spec's measurement y has {n_in}"
        )
    for k in range(1, len(layers)):
        takes, gives = layers[k][0].shape[1], layers[k - 1][0].shape[0]
        if takes != gives:
            raise PolicyError(f"{path}: layer {k} takes {takes} inputs but layer {k - 1} gives {gives}")
    if layers[-1][0].shape[0] != n_out:
        raise PolicyError(
            f"{path}: the last layer gives {layers[-1][0].shape[0]} outputs, the spec's control u has {n_out}"
        )
    return layers
