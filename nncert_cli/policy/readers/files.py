"""Reading policy files into a PolicyFile (contents.py), never running code from them.

  torch state dict (.pt, .pth: torch.save(model.state_dict())): read by torch_zip.py without
      torch where it can, else by torch.load(weights_only=True): the Linear layers of any
      module, applied in the order they were registered (nn.Sequential keys '0.weight',
      '2.weight', ..., or names such as fc1, fc2, out under any wrapper prefix), accepted when
      their shapes chain. A state dict does not record activations. A Linear without bias
      (bias=False) is W x; float16 / bfloat16 tensors become float64 exactly. BatchNorm1d
      (running statistics) beside a Linear in an nn.Sequential is folded into it (fold_groups,
      policy/folds.py), its eps from the spec (a state dict does not record it).
  training checkpoint ({'model': state dict, 'epoch': 3, ...}): the entry `key` (policy.key,
      see checkpoint_entry); without it, refused with its entries listed and the key to add.
  .safetensors (read here from its header and raw bytes, no torch needed; F64, F32, F16, BF16):
      the same tensors; the file does not record their order, so it comes from Sequential
      indices or, for other names, from the one order in which the shapes chain.
  .onnx (onnx_graph.py, the optional onnx package): Gemm / MatMul / Conv / activation chains.
  stable-baselines3 .zip (sb3.py): the deterministic actor, with its recorded activation.
Refused, with a one-line reason: a pickled module (torch.save(model)), TorchScript, anything else.
"""

from __future__ import annotations

import io
import json
import re
import struct
import sys
import warnings
import zipfile
import zlib
from pathlib import Path

import numpy as np

from nncert_cli.errors import PolicyError, require_file
from nncert_cli.policy.network import Layer
from nncert_cli.policy.readers.contents import PolicyFile, check_chain
from nncert_cli.policy.readers.state_dict import module_layers, named_modules

__all__ = ["read_policy"]

# safetensors dtypes nncert reads (little-endian); BF16 is the top half of a float32.
_SAFETENSORS_DTYPES: dict[str, np.dtype] = {
    "F64": np.dtype("<f8"),
    "F32": np.dtype("<f4"),
    "F16": np.dtype("<f2"),
    "BF16": np.dtype("<u2"),
}
MAX_HEADER = 100_000_000  # bytes of a safetensors JSON header: far above any policy's


def read_policy(
    path: Path,
    *,
    n_in: int,
    n_out: int,
    batchnorm_eps: float | list[float] | None = None,
    key: str | None = None,
) -> PolicyFile:
    """The network in the policy file at `path`, checked to map n_in inputs to n_out outputs.

    batchnorm_eps: the eps of the file's BatchNorm layers (one number, or one per BatchNorm
    layer in order), which a state dict does not record; refused when the file has none.
    """
    path = Path(path)
    require_file(path, "policy file", PolicyError)
    if path.stat().st_size == 0:
        raise PolicyError(f"policy file is empty: {path}")
    suffix = path.suffix.lower()
    if key is not None and (suffix in (".onnx", ".safetensors") or _is_sb3(path)):
        raise PolicyError(f"policy.key: {path.name} is not a torch checkpoint (the key picks a state dict in a .pt)")
    if suffix == ".onnx":
        from nncert_cli.policy.readers.onnx_graph import read_onnx

        result = read_onnx(path)
    elif suffix == ".safetensors":
        modules = named_modules(_safetensors(path), path)
        result = _state_dict_file(modules, path, n_in, n_out, batchnorm_eps, ordered=False)
    else:
        result = _read_torch_or_zip(path, n_in, n_out, batchnorm_eps, key)
    if batchnorm_eps is not None and not result.batchnorm:
        raise PolicyError(f"policy.batchnorm_eps: {path.name} has no BatchNorm layers (remove the key)")
    check_chain(result.layers, path, n_in, n_out)
    return result


def read_layers(path: Path, *, n_in: int, n_out: int) -> list[Layer]:
    """The affine layers (W, b) of the policy file at `path` (see read_policy)."""
    return list(read_policy(path, n_in=n_in, n_out=n_out).folded().layers)


def _is_sb3(path: Path) -> bool:
    try:
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as zf:
                names = zf.namelist()
                return "policy.pth" in names or "data" in names
    except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError):
        pass
    return False


def _read_torch_or_zip(path: Path, n_in: int, n_out: int, batchnorm_eps=None, key: str | None = None) -> PolicyFile:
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
    state = _torch_load(path, path.read_bytes(), key)
    return _state_dict_file(named_modules(state, path), path, n_in, n_out, batchnorm_eps, ordered=True)


def _state_dict_file(modules, path: Path, n_in: int, n_out: int, batchnorm_eps, *, ordered: bool) -> PolicyFile:
    layers, coef, bn = module_layers(modules, path, n_in, n_out, ordered=ordered, batchnorm_eps=batchnorm_eps)
    return PolicyFile(tuple(layers), None, coefficient_error=coef, batchnorm=bn)


def _torch_load(path: Path, raw: bytes, key: str | None = None) -> dict[str, np.ndarray]:
    """A torch state dict of plain tensors (the entry `key` of a checkpoint, policy.key), as
    float64 numpy arrays in the saved order: read without torch where torch_zip.py can,
    else by torch.load(weights_only=True)."""
    from nncert_cli.policy.readers.torch_zip import NEEDS_TORCH, clean, read_torch_zip

    if not (raw[:2] == b"PK" or raw[:1] == b"\x80"):  # neither torch's zip format nor a pickle
        raise PolicyError(f"{path}: not a torch file (expected a state dict saved with torch.save)")
    whole = read_torch_zip(path, raw) if raw[:2] == b"PK" else NEEDS_TORCH
    obj = NEEDS_TORCH
    if whole is not NEEDS_TORCH:
        try:
            obj = checkpoint_entry(whole, key, path)
        except PolicyError:
            if clean(whole):
                raise
        if isinstance(obj, dict) and any(isinstance(v, dict) for v in obj.values()):
            _refuse_checkpoint(obj, path)  # whatever else it holds: say which entry to pick
        if not clean(obj):  # something only torch can tell: it accepts or refuses the whole file
            obj = NEEDS_TORCH
    if obj is NEEDS_TORCH:
        obj = checkpoint_entry(_torch_object(path, raw), key, path)
    return _tensors(obj, path)


def _torch_object(path: Path, raw: bytes):
    """torch.load(weights_only=True) of the file, its refusals in nncert's words."""
    import pickle

    import torch

    try:
        with warnings.catch_warnings():  # torch warns about pickle protocols on stderr
            warnings.simplefilter("ignore")
            return torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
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


def _is_tensor(value) -> bool:
    """A tensor as either reader gives it: a numpy array (torch_zip.py) or a torch.Tensor."""
    torch = sys.modules.get("torch")
    return isinstance(value, np.ndarray) or (torch is not None and isinstance(value, torch.Tensor))


def _kind(value) -> str:
    from nncert_cli.policy.readers.torch_zip import Foreign

    if isinstance(value, Foreign):  # a class the file names and nncert did not import
        return type(value).name.rpartition(".")[2]
    return "Tensor" if _is_tensor(value) else type(value).__name__


def checkpoint_entry(obj, key: str | None, path: Path):
    """The entry `key` of a checkpoint (policy.key): dotted for nested dicts ('model',
    'agent.actor'), a key with dots in it read whole where it exists. A last part that is no
    key but a prefix of the chosen dict's keys ('state_dict.actor' for 'actor.0.weight', ...)
    picks those entries with the prefix removed."""
    if key is None:
        return obj
    at: list[str]
    parts, at, node = key.split("."), [], obj
    while parts:
        if not isinstance(node, dict):
            what = f"entry {'.'.join(at)!r}" if at else "content"
            raise PolicyError(f"policy.key: {path.name}'s {what} is a {_kind(node)}, not a dict (key {key!r})")
        for k in range(len(parts), 0, -1):  # the longest run of parts that is one key
            name = ".".join(parts[:k])
            if name in node:
                node, at, parts = node[name], [*at, name], parts[k:]
                break
        else:
            prefix = ".".join(parts) + "."
            picked = {k[len(prefix) :]: v for k, v in node.items() if isinstance(k, str) and k.startswith(prefix)}
            if picked:
                return picked
            where = f" in {'.'.join(at)!r}" if at else ""
            raise PolicyError(
                f"policy.key: {path.name} has no entry {'.'.join(parts)!r}{where} (its keys: {_keys(node)})"
            )
    return node


def _name(key) -> str:
    """A checkpoint key for a one-line message: as written when printable, else its repr."""
    return key if isinstance(key, str) and key.isprintable() else repr(key)[:60]


def _keys(d: dict, limit: int = 8) -> str:
    names = [_name(k) for k in d]
    return ", ".join(names[:limit]) + (f", ... ({len(names) - limit} more)" if len(names) > limit else "")


def _state_dicts(obj, at: str = "", depth: int = 0) -> list[str]:
    """The dotted keys of the dicts of tensors inside a checkpoint (a candidate policy.key)."""
    if not isinstance(obj, dict) or depth > 4:
        return []
    if obj and all(isinstance(k, str) for k in obj) and all(_is_tensor(v) for v in obj.values()):
        return [at] if at else []
    found = []
    for k, v in obj.items():
        if isinstance(k, str):
            found += _state_dicts(v, f"{at}.{k}" if at else k, depth + 1)
    return found


def _refuse_checkpoint(obj: dict, path: Path) -> None:
    """A training checkpoint ({'model': state dict, 'epoch': 3, ...}): name what it holds and the
    policy.key that picks its state dict."""
    found = [k for k in _state_dicts(obj) if k.isprintable()]
    hint = (
        f"; pick the state dict with `key: {found[0]}` under `policy:`"
        if found
        else "; pick the state dict with `key: NAME` under `policy:` (dotted for nested dicts)"
    )
    items = list(obj.items())
    listing = ", ".join(f"{k!r:.40} ({_kind(v)})" for k, v in items[:8]) + (", ..." if len(items) > 8 else "")
    raise PolicyError(f"{path}: a checkpoint, not a state dict: it holds {listing}{hint}")


def _tensors(obj, path: Path) -> dict[str, np.ndarray]:
    """The state dict `obj` checked to be a mapping of names to plain real tensors, as float64."""
    if not isinstance(obj, dict):
        raise PolicyError(f"{path}: expected a state dict (a mapping of names to tensors), got {_kind(obj)}")
    if any(isinstance(v, dict) for v in obj.values()):
        _refuse_checkpoint(obj, path)
    out = {}
    for key, value in obj.items():
        if not isinstance(key, str):
            raise PolicyError(f"{path}: expected a state dict, but its keys must be strings (found {key!r:.40})")
        if isinstance(value, np.ndarray):
            out[key] = value
            continue
        if not _is_tensor(value):
            raise PolicyError(f"{path}: entry {key!r} is a {type(value).__name__}, not a tensor")
        torch = sys.modules["torch"]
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
