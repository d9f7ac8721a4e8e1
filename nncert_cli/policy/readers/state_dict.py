"""State dicts into layers: tensors named like torch modules ('0.weight', 'actor.2.bias') turned
into the network's affine layers, in order, with BatchNorm and other affine modules folded into
the Linear layers beside them (their rounding bounded, policy/folds.py). Shared by every reader
whose file holds a state dict (torch files, safetensors, stable-baselines3 zips).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import cast

import numpy as np

from nncert_cli.errors import PolicyError
from nncert_cli.policy.network import Layer

__all__ = ["fold_groups", "module_layers", "named_modules", "sequential_layers", "to_layer"]

_SEQ = re.compile(r"^(?P<prefix>(?:.*\.)?)(?P<index>\d+)$")  # a module name ending in a Sequential index

_KINDS = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


def named_modules(state: dict[str, np.ndarray], path: Path) -> dict[str, dict[str, np.ndarray]]:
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
    modules = named_modules(state, path)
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
    """The layers of an nn.Sequential (see fold_groups), from the gaps between its indices:
    a gap of 2 between two modules with parameters is one parameterless module (the activation)."""
    by_index, prefixes = {}, set()
    for name, entry in modules.items():
        match = cast("re.Match[str]", _SEQ.match(name))  # (every name matched: see the caller)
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
    return fold_groups(groups, path, batchnorm_eps)


def fold_groups(groups: list[list[tuple[str, dict]]], path: Path, batchnorm_eps):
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
            a, b = (cast("re.Match[str]", _SEQ.match(group[k][0]))["index"] for k in linear[:2])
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


def module_layers(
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
