"""Reading policy files into a PolicyFile (policy_file.py), never running code from them.

  torch state dict (.pt, .pth: torch.save(model.state_dict()), loaded with weights_only=True):
      the Linear layers of any module, applied in the order they were registered (nn.Sequential
      keys '0.weight', '2.weight', ..., or names such as fc1, fc2, out under any wrapper prefix),
      accepted when their shapes chain. A state dict does not record activations. A Linear
      without bias (bias=False) is W x; float16 / bfloat16 tensors become float64 exactly.
      BatchNorm1d (running statistics) beside a Linear in an nn.Sequential is folded into it
      (_fold_groups, policy_fold.py), its eps from the spec (a state dict does not record it).
  .safetensors (read here from its header and raw bytes, no torch needed; F64, F32, F16, BF16):
      the same tensors; the file does not record their order, so it comes from Sequential
      indices or, for other names, from the one order in which the shapes chain.
  .onnx (policy_onnx.py, the optional onnx package): Gemm / MatMul + Add / activation chains.
  stable-baselines3 .zip (policy_sb3.py): the deterministic actor, with its recorded activation.
Refused, with a one-line reason: a pickled module (torch.save(model)), TorchScript, anything else.
"""

from __future__ import annotations

import io
import json
import re
import struct
import warnings
import zipfile
import zlib
from pathlib import Path

import numpy as np

from nncert_cli.errors import PolicyError, require_file
from nncert_cli.policy.network import Layer
from nncert_cli.policy.readers.contents import PolicyFile, check_chain

_SEQ = re.compile(r"^(?P<prefix>(?:.*\.)?)(?P<index>\d+)$")  # a module name ending in a Sequential index
# safetensors dtypes nncert reads (little-endian); BF16 is the top half of a float32.
_SAFETENSORS_DTYPES = {"F64": np.dtype("<f8"), "F32": np.dtype("<f4"), "F16": np.dtype("<f2"), "BF16": np.dtype("<u2")}
MAX_HEADER = 100_000_000  # bytes of a safetensors JSON header: far above any policy's


def read_policy(path: Path, *, n_in: int, n_out: int, batchnorm_eps: float | list[float] | None = None) -> PolicyFile:
    """The network in the policy file at `path`, checked to map n_in inputs to n_out outputs.

    batchnorm_eps: the eps of the file's BatchNorm layers (one number, or one per BatchNorm
    layer in order), which a state dict does not record; refused when the file has none.
    """
    path = Path(path)
    require_file(path, "policy file", PolicyError)
    if path.stat().st_size == 0:
        raise PolicyError(f"policy file is empty: {path}")
    suffix = path.suffix.lower()
    if suffix == ".onnx":
        from nncert_cli.policy.readers.onnx_graph import read_onnx

        result = read_onnx(path)
    elif suffix == ".safetensors":
        modules = _modules(_safetensors(path), path)
        result = _state_dict_file(modules, path, n_in, n_out, batchnorm_eps, ordered=False)
    else:
        result = _read_torch_or_zip(path, n_in, n_out, batchnorm_eps)
    if batchnorm_eps is not None and not result.batchnorm:
        raise PolicyError(f"policy.batchnorm_eps: {path.name} has no BatchNorm layers (remove the key)")
    check_chain(result.layers, path, n_in, n_out)
    return result


def read_layers(path: Path, *, n_in: int, n_out: int) -> list[Layer]:
    """The affine layers (W, b) of the policy file at `path` (see read_policy)."""
    return list(read_policy(path, n_in=n_in, n_out=n_out).layers)


def _read_torch_or_zip(path: Path, n_in: int, n_out: int, batchnorm_eps=None) -> PolicyFile:
    try:
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as zf:
                names = zf.namelist()
                if "policy.pth" in names or "data" in names:  # SB3; a torch.save file has '<name>/data.pkl'
                    from nncert_cli.policy.readers.sb3 import read_sb3

                    return read_sb3(path, zf, lambda raw: _torch_load(path, raw))
                if any(re.match(r"^[^/]+/(code/|constants\.pkl$)", n) for n in names):
                    raise PolicyError(
                        f"{path}: a TorchScript module (torch.jit.save), which holds code; "
                        "nncert reads weights only: save model.state_dict() instead"
                    )
    except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError) as exc:
        raise PolicyError(f"{path}: corrupt zip archive ({exc})") from None
    state = _torch_load(path, path.read_bytes())
    return _state_dict_file(_modules(state, path), path, n_in, n_out, batchnorm_eps, ordered=True)


def _state_dict_file(modules, path: Path, n_in: int, n_out: int, batchnorm_eps, *, ordered: bool) -> PolicyFile:
    layers, coef, bn = _module_layers(modules, path, n_in, n_out, ordered=ordered, batchnorm_eps=batchnorm_eps)
    return PolicyFile(tuple(layers), None, coefficient_error=coef, batchnorm=bn)


def _torch_load(path: Path, raw: bytes) -> dict[str, np.ndarray]:
    """A torch state dict of plain tensors, as float64 numpy arrays in the saved order."""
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
                f"{path}: refused to load: the file asks to import {wanted[1]} (a policy file must hold only "
                "tensors, never code; for a whole module saved with torch.save(model), save model.state_dict() instead)"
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
    out = {}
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
        out[key] = value.detach().to("cpu").double().numpy().copy()
    return out


def _safetensors(path: Path) -> dict[str, np.ndarray]:
    """The tensors of a .safetensors file as float64 arrays, the header checked before any data."""
    raw = path.read_bytes()
    if len(raw) < 8:
        raise PolicyError(f"{path}: not a safetensors file (shorter than its 8-byte header length)")
    (size,) = struct.unpack("<Q", raw[:8])
    if size > min(MAX_HEADER, len(raw) - 8):
        raise PolicyError(f"{path}: malformed safetensors header (it claims {size} bytes; the file has {len(raw) - 8})")
    try:
        header = json.loads(raw[8 : 8 + size].decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        raise PolicyError(f"{path}: malformed safetensors header (not JSON)") from None
    if not isinstance(header, dict):
        raise PolicyError(f"{path}: malformed safetensors header (not a JSON object)")
    data_len = len(raw) - 8 - size
    for key, info in header.items():
        if key == "__metadata__":
            continue
        if not (isinstance(info, dict) and {"dtype", "shape", "data_offsets"} <= set(info)):
            raise PolicyError(f"{path}: malformed safetensors header entry {key!r:.60}")
        dtype = info["dtype"]
        if dtype not in _SAFETENSORS_DTYPES:
            raise PolicyError(f"{path}: tensor {key!r:.60} has dtype {str(dtype):.12}, expected F64, F32, F16 or BF16")
        shape, offsets = info["shape"], info["data_offsets"]
        if not (isinstance(shape, list) and all(isinstance(d, int) and d >= 0 for d in shape)):
            raise PolicyError(f"{path}: tensor {key!r:.60} has a malformed shape in the header")
        if not (isinstance(offsets, list) and len(offsets) == 2 and all(isinstance(o, int) for o in offsets)):
            raise PolicyError(f"{path}: tensor {key!r:.60} has malformed data offsets in the header")
        need = int(np.prod(shape, dtype=object)) * np.dtype(_SAFETENSORS_DTYPES[dtype]).itemsize
        if not (0 <= offsets[0] <= offsets[1] <= data_len) or offsets[1] - offsets[0] != need:
            raise PolicyError(
                f"{path}: tensor {key!r:.60} claims {need} bytes at offsets {offsets}, outside the file's {data_len}"
            )
    entries = sorted((info["data_offsets"], key) for key, info in header.items() if key != "__metadata__")
    if not entries:
        raise PolicyError(f"{path}: malformed safetensors file (it holds no tensors)")
    end = 0
    for (lo, hi), key in entries:  # the format's rule: the tensors tile the data buffer
        if lo != end:
            raise PolicyError(f"{path}: malformed safetensors file (tensor {key!r:.60} overlaps or leaves a gap)")
        end = hi
    if end != data_len:
        raise PolicyError(f"{path}: malformed safetensors file (data after the last tensor)")
    data = memoryview(raw)[8 + size :]
    out = {}
    for key, info in header.items():  # the header's order
        if key == "__metadata__":
            continue
        lo, hi = info["data_offsets"]
        values = np.frombuffer(data[lo:hi], dtype=_SAFETENSORS_DTYPES[info["dtype"]])
        if info["dtype"] == "BF16":  # exactly the float32 with these top 16 bits
            values = (values.astype(np.uint32) << 16).view(np.float32)
        out[key] = values.astype(np.float64).reshape(info["shape"])
    return out


_KINDS = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


def _modules(state: dict[str, np.ndarray], path: Path) -> dict[str, dict[str, np.ndarray]]:
    """Tensors grouped by module name ('fc1', 'net.0'), in the order first seen."""
    if not state:
        raise PolicyError(f"{path}: the state dict is empty")
    modules: dict[str, dict[str, np.ndarray]] = {}
    for key, tensor in state.items():
        name, _, kind = key.rpartition(".")
        if kind not in _KINDS or (not name and not kind):
            raise PolicyError(
                f"{path}: unexpected tensor {key!r} (expected the weight and bias of Linear layers, "
                "e.g. '0.weight' / '0.bias' or 'fc1.weight' / 'fc1.bias', and BatchNorm1d statistics)"
            )
        modules.setdefault(name, {})[kind] = tensor
    return modules


def _is_batchnorm(entry: dict) -> bool:
    """A BatchNorm's tensors: running statistics, and a 1-D weight if any (a Linear's is 2-D)."""
    stats = "running_mean" in entry or "running_var" in entry or "num_batches_tracked" in entry
    return stats and ("weight" not in entry or np.ndim(entry["weight"]) == 1)


def sequential_layers(state: dict[str, np.ndarray], path: Path) -> list[Layer]:
    """Linear layers of an nn.Sequential, from keys like '0.weight', '2.bias' (any common prefix):
    each two consecutive Linear layers must have exactly one module (the activation) between."""
    modules = _modules(state, path)
    for name, entry in modules.items():
        if _SEQ.match(name) is None:
            raise PolicyError(
                f"{path}: unexpected tensor {name + '.weight'!r} (expected '<index>.weight' of Linear layers)"
            )
        if _is_batchnorm(entry):
            raise PolicyError(f"{path}: unexpected BatchNorm layer '{name}' in this network (not read here)")
    layers, _, _ = _sequential(modules, path, None)
    return layers


def _sequential(modules: dict[str, dict], path: Path, batchnorm_eps):
    """The layers of an nn.Sequential (see _fold_groups), from the gaps between its indices:
    a gap of 2 between two modules with parameters is one parameterless module (the activation)."""
    by_index, prefixes = {}, set()
    for name, entry in modules.items():
        match = _SEQ.match(name)
        prefixes.add(match["prefix"])
        by_index[int(match["index"])] = (name, entry)
    if len(prefixes) > 1:
        raise PolicyError(f"{path}: tensors come from more than one module ({', '.join(sorted(prefixes))})")
    indices = sorted(by_index)
    groups: list[list[tuple[str, dict]]] = [[by_index[indices[0]]]]
    for a, b in zip(indices, indices[1:]):
        if b - a == 1:
            groups[-1].append(by_index[b])
        elif b - a == 2:
            groups.append([by_index[b]])
        else:
            raise PolicyError(
                f"{path}: layers {a} and {b} are not separated by exactly one activation "
                "(expected nn.Sequential(Linear, activation, Linear, ...))"
            )
    return _fold_groups(groups, path, batchnorm_eps)


def _fold_groups(groups: list[list[tuple[str, dict]]], path: Path, batchnorm_eps):
    """One affine layer per group of adjacent modules (one Linear, BatchNorm layers directly
    before or after it), folded by policy_fold with its rounding bounded; an activation between
    groups. Returns (layers, coefficient errors or None when nothing was folded, BatchNorm names)."""
    from nncert_cli.policy.folds import after, before, exact

    for group in groups:  # a module that is neither says why first (a 1-D weight: LayerNorm, ...)
        for name, entry in group:
            if not _is_batchnorm(entry):
                to_layer(entry, name, path)
    bn_names = [name for group in groups for name, entry in group if _is_batchnorm(entry)]
    eps = _batchnorm_eps(bn_names, path, batchnorm_eps)
    layers, errors = [], []
    for group in groups:
        linear = [k for k, (_, entry) in enumerate(group) if not _is_batchnorm(entry)]
        names = ", ".join(name for name, _ in group)
        if len(linear) > 1:
            a, b = (_SEQ.match(group[k][0])["index"] for k in linear[:2])
            raise PolicyError(
                f"{path}: layers {a} and {b} are not separated by exactly one activation "
                "(expected nn.Sequential(Linear, activation, Linear, ...))"
            )
        if len(linear) != 1:
            what = "no Linear layer" if not linear else "two Linear layers"
            raise PolicyError(
                f"{path}: modules {names} apply with no activation between them and hold {what} "
                "(expected nn.Sequential(Linear, activation, Linear, ...), a BatchNorm1d beside a Linear)"
            )
        k = linear[0]
        name, entry = group[k]
        layer = to_layer(entry, name, path)
        err = exact(layer)
        for bn_name, bn_entry in reversed(group[:k]):  # applied before the Linear: into its columns
            layer, err = before(_batchnorm(bn_entry, bn_name, path, eps[bn_name], layer[0].shape[1]), layer, err)
        for bn_name, bn_entry in group[k + 1 :]:  # after it: into its rows
            layer, err = after(layer, err, _batchnorm(bn_entry, bn_name, path, eps[bn_name], layer[0].shape[0]))
        layers.append(layer)
        errors.append(err)
    return layers, (tuple(errors) if bn_names else None), tuple(bn_names)


def _batchnorm_eps(names: list[str], path: Path, given) -> dict[str, float]:
    """The eps of each BatchNorm layer: a state dict does not record it, the spec must say."""
    if not names:
        return {}
    if given is None:
        raise PolicyError(
            f"policy.batchnorm_eps: {path.name} has BatchNorm layers ({', '.join(names)}), whose eps a "
            "state dict does not record: add `batchnorm_eps: 1.0e-5` under `policy:` (torch's default; "
            "give the eps the modules were built with, or a list with one per BatchNorm layer)"
        )
    values = given if isinstance(given, (list, tuple)) else [given] * len(names)
    if len(values) != len(names):
        raise PolicyError(
            f"policy.batchnorm_eps: {path.name} has {len(names)} BatchNorm layers, the list gives {len(values)}"
        )
    out = {}
    for name, v in zip(names, values):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
            raise PolicyError(f"policy.batchnorm_eps: expected a number >= 0 for '{name}', got {v!r:.40}")
        out[name] = float(v)
    return out


def _batchnorm(entry: dict, name: str, path: Path, eps: float, width: int):
    """A BatchNorm1d's eval-mode map from its state-dict tensors (affine or not)."""
    from nncert_cli.policy.folds import batch_norm

    if "running_mean" not in entry or "running_var" not in entry:
        raise PolicyError(
            f"{path}: BatchNorm layer '{name}' without running_mean and running_var "
            "(built with track_running_stats=False: its output depends on the batch, not a policy)"
        )
    if ("weight" in entry) != ("bias" in entry):
        raise PolicyError(f"{path}: BatchNorm layer '{name}' has a weight without a bias or a bias without a weight")
    parts = {
        k: np.asarray(entry[k], np.float64) for k in ("running_mean", "running_var", "weight", "bias") if k in entry
    }
    for k, v in parts.items():
        if v.shape != (width,):
            raise PolicyError(
                f"{path}: '{name}.{k}' has shape {tuple(v.shape)}, expected ({width},) to match its Linear"
            )
        if not np.all(np.isfinite(v)):
            raise PolicyError(f"{path}: BatchNorm layer '{name}' has NaN or infinite entries")
    try:
        return batch_norm(parts["running_mean"], parts["running_var"], eps, parts.get("weight"), parts.get("bias"))
    except PolicyError as exc:
        raise PolicyError(f"{path}: BatchNorm layer '{name}': {exc}") from None


def _module_layers(
    modules: dict[str, dict[str, np.ndarray]], path: Path, n_in: int, n_out: int, *, ordered: bool, batchnorm_eps=None
):
    """The Linear layers of a state dict in the order they apply (see the module doc), with
    BatchNorm layers folded in: (layers, coefficient errors or None, BatchNorm names).

    ordered: the container kept the registration order (torch); a safetensors file does not.
    """
    if all(_SEQ.match(name) for name in modules):
        return _sequential(modules, path, batchnorm_eps)
    names = list(modules)
    for name in names:
        if _is_batchnorm(modules[name]):
            raise PolicyError(
                f"{path}: BatchNorm layer '{name}' in a module whose forward() is not recorded: it may apply "
                "before or after the activation; save the state dict of an nn.Sequential (keys 0, 1, 2, ...)"
            )
    layers = {name: to_layer(modules[name], name, path) for name in names}
    if ordered:
        order = names
        if not _chains([layers[n] for n in order], n_in, n_out):
            raise PolicyError(
                f"{path}: the Linear layers, in the order saved, do not chain from {n_in} inputs to {n_out} "
                f"outputs: {_listing(modules)}"
            )
        return [layers[n] for n in order], None, ()
    orders = _chain_orders(layers, n_in, n_out)
    if not orders:
        raise PolicyError(
            f"{path}: the Linear layers do not chain from {n_in} inputs to {n_out} outputs in any order: "
            f"{_listing(modules)}"
        )
    if len(orders) > 1:
        raise PolicyError(
            f"{path}: the file does not record the order of its layers and their shapes allow more than one "
            f"({_listing(modules)}): name them 0, 2, 4, ... as nn.Sequential does, or save a torch state dict"
        )
    return [layers[n] for n in orders[0]], None, ()


def _chains(layers: list[Layer], n_in: int, n_out: int) -> bool:
    sizes = [n_in] + [W.shape[0] for W, _ in layers]
    takes = [W.shape[1] for W, _ in layers]
    return takes == sizes[:-1] and sizes[-1] == n_out


def _chain_orders(layers: dict[str, Layer], n_in: int, n_out: int) -> list[list[str]]:
    """Up to two orders of all the layers in which the shapes chain from n_in to n_out."""
    found: list[list[str]] = []

    def extend(order: list[str], size: int) -> None:
        if len(found) > 1:
            return
        if len(order) == len(layers):
            if size == n_out:
                found.append(order)
            return
        for name, (W, _) in layers.items():
            if name not in order and W.shape[1] == size:
                extend([*order, name], W.shape[0])

    extend([], n_in)
    return found


def _listing(modules: dict[str, dict[str, np.ndarray]], limit: int = 12) -> str:
    items = [f"{name}.{kind} {tuple(t.shape)}" for name, entry in modules.items() for kind, t in entry.items()]
    more = f", ... ({len(items) - limit} more)" if len(items) > limit else ""
    return ", ".join(items[:limit]) + more


def to_layer(entry: dict, name: str, path: Path) -> Layer:
    """(W, b) float64 from a module's 'weight' (out x in) and 'bias' (out,) arrays. A Linear built
    with bias=False saves no bias: its map is W x exactly, so b = 0."""
    if "weight" not in entry:
        raise PolicyError(f"{path}: layer '{name}' has no weight tensor")
    extra = sorted(set(entry) - {"weight", "bias"})
    if extra:
        raise PolicyError(
            f"{path}: unexpected tensor '{name}.{extra[0]}' (a Linear layer holds a weight and a bias only)"
        )
    W = np.asarray(entry["weight"], dtype=np.float64)
    if W.ndim != 2:
        raise PolicyError(
            f"{path}: '{name}.weight' has shape {tuple(W.shape)}, expected a 2-D Linear weight (not a Linear layer; "
            "a normalisation layer without running statistics, such as LayerNorm, is not read)"
        )
    b = np.asarray(entry["bias"], dtype=np.float64) if "bias" in entry else np.zeros(W.shape[0])
    if b.shape != (W.shape[0],):
        raise PolicyError(
            f"{path}: '{name}.bias' has shape {tuple(b.shape)}, expected ({W.shape[0]},) to match '{name}.weight'"
        )
    if not (np.all(np.isfinite(W)) and np.all(np.isfinite(b))):
        raise PolicyError(f"{path}: layer '{name}' has NaN or infinite entries")
    return W.copy(), b.copy()
