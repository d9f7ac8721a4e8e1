"""stable-baselines3's observation normalisation (VecNormalize) in front of a policy network.

SB3 trains on  clip((obs - mean) / sqrt(var + epsilon), -clip_obs, clip_obs)  (VecNormalize.
normalize_obs), so the network the user deploys sees that, not obs. nncert reads the statistics
from the spec (`policy.vec_normalize: {mean, var, epsilon, clip_obs}`) or from the file that
VecNormalize.save writes. That file is a pickle of the whole wrapper; it is read here by an
unpickler that imports nothing: numpy arrays are rebuilt by numpy's own reconstructors (only
those, with their arguments checked), every other class the pickle names becomes an inert
record of its state, and nothing the pickle names is ever called.

The map becomes layers in front of the network (exact in real arithmetic):
    z = s y + t                        (s = 1 / sqrt(var + epsilon), its rounding bounded: policy_fold)
    clip(z, -c, c) = -c + relu(z + c) - relu(z - c)
so the first layer is (diag s; diag s) with biases t + c, t - c, a ReLU, and the network's first
layer W1 takes [W1, -W1] and b1 - c W1 1. CROWN is exact on neurons that stay on one side over
the input set, so the clip costs nothing where the reachable measurements never reach it, and is
bounded soundly where they do. An infinite clip_obs is no clip: the affine map is folded into W1.
"""

from __future__ import annotations

import io
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nncert_cli.errors import PolicyError, require_file
from nncert_cli.policy import folds as policy_fold
from nncert_cli.policy.folds import Inexact, Layer, U

__all__ = ["VecNormalize", "in_front", "read_vec_normalize"]

MAX_BYTES = 16 * 2**20  # a VecNormalize pickle holds a few vectors: kilobytes
VEC_NORMALIZE = "stable_baselines3.common.vec_env.vec_normalize.VecNormalize"
RUNNING_MEAN_STD = "stable_baselines3.common.running_mean_std.RunningMeanStd"


@dataclass(frozen=True)
class VecNormalize:
    """The observation statistics: y -> clip((y - mean) / sqrt(var + epsilon), -clip_obs, clip_obs)."""

    mean: np.ndarray
    var: np.ndarray
    epsilon: float
    clip_obs: float

    def __post_init__(self):
        if self.mean.shape != self.var.shape or self.mean.ndim != 1:
            raise PolicyError("policy.vec_normalize: mean and var must be vectors of the same length")
        for name, v in (("mean", self.mean), ("var", self.var)):
            if not np.all(np.isfinite(v)):
                raise PolicyError(f"policy.vec_normalize.{name}: NaN or infinite entries")
        if np.any(self.var < 0):
            raise PolicyError("policy.vec_normalize.var: expected variances >= 0")
        if not (np.isfinite(self.epsilon) and self.epsilon >= 0) or np.any(self.var + self.epsilon <= 0):
            raise PolicyError("policy.vec_normalize.epsilon: expected a number >= 0 with var + epsilon > 0")
        if not (self.clip_obs > 0):  # inf is allowed: no clip
            raise PolicyError("policy.vec_normalize.clip_obs: expected a number > 0")

    def __call__(self, y: np.ndarray) -> np.ndarray:
        """SB3's own arithmetic (normalize_obs, in float64, before its float32 cast)."""
        return np.clip((y - self.mean) / np.sqrt(self.var + self.epsilon), -self.clip_obs, self.clip_obs)


def in_front(
    vn: VecNormalize, layers: list[Layer], errors: list[Inexact] | None, activations: tuple
) -> tuple[list[Layer], list[Inexact], tuple]:
    """The network with vn applied to its input: (layers, coefficient errors, activations)."""
    from nncert_cli.policy.activations import Activation

    W1, b1 = layers[0]
    if W1.shape[1] != vn.mean.shape[0]:
        raise PolicyError(
            f"policy.vec_normalize: {vn.mean.shape[0]} statistics, the network takes {W1.shape[1]} inputs"
        )
    errors = list(errors) if errors is not None else [policy_fold.exact(L) for L in layers]
    aff = policy_fold.normalise(vn.mean, vn.var, vn.epsilon)
    if not np.isfinite(vn.clip_obs):
        first, err = policy_fold.before(aff, layers[0], errors[0])
        return [first, *layers[1:]], [err, *errors[1:]], tuple(activations)
    c = float(vn.clip_obs)
    p = W1.shape[1]
    biases = np.concatenate([aff.t + c, aff.t - c])
    stacked = (np.vstack([np.diag(aff.s), np.diag(aff.s)]), biases)
    t_err = np.concatenate([aff.t_error, aff.t_error])
    stacked_err = (aff.rel, (t_err + 2.0 * U * np.abs(biases)) * (1.0 + 8.0 * U))
    # W1 clip(z) + b1 = W1 relu(z + c) - W1 relu(z - c) + (b1 - c W1 1): a sum of p + 1 terms.
    rel, bias = errors[0]
    row = np.abs(W1).sum(axis=1)
    merged = (np.hstack([W1, -W1]), b1 - c * W1.sum(axis=1))
    merged_err = (rel, (bias + rel * c * row + 2.0 * (p + 3) * U * (np.abs(b1) + c * row)) * (1.0 + 8.0 * U))
    if not all(np.all(np.isfinite(a)) for a in (*stacked, *merged, stacked_err[1], merged_err[1])):
        raise PolicyError("policy.vec_normalize: the normalisation overflows float64 (a variance near zero?)")
    return (
        [stacked, merged, *layers[1:]],
        [stacked_err, merged_err, *errors[1:]],
        (Activation("relu"), *activations),
    )


# ------------------------------------------------------------------------------ the pickle file
def read_vec_normalize(path: Path) -> VecNormalize | None:
    """The statistics in a file written by VecNormalize.save (None when norm_obs is off)."""
    require_file(path, "policy.vec_normalize.file", PolicyError)
    size = path.stat().st_size
    if size > MAX_BYTES:
        raise PolicyError(f"{path}: {size} bytes, more than a VecNormalize file holds ({MAX_BYTES})")
    raw = path.read_bytes()
    try:
        top = _Reader(io.BytesIO(raw)).load()
    except PolicyError:
        raise
    except Exception as exc:  # any malformed pickle: the unpickler raises many kinds
        raise PolicyError(f"{path}: not a readable VecNormalize file ({type(exc).__name__})") from None
    if not isinstance(top, _Record) or top._name != VEC_NORMALIZE:
        found = top._name if isinstance(top, _Record) else type(top).__name__
        raise PolicyError(f"{path}: expected a VecNormalize saved by stable-baselines3, found {found}")
    state = top._state
    if not isinstance(state, dict):
        raise PolicyError(f"{path}: the VecNormalize state is not readable")
    if state.get("norm_obs") is False:
        return None
    if state.get("norm_obs") is not True:
        raise PolicyError(f"{path}: the VecNormalize norm_obs setting is not readable")
    rms = state.get("obs_rms")
    if isinstance(rms, dict) or state.get("norm_obs_keys"):
        raise PolicyError(f"{path}: VecNormalize of a Dict observation space: nncert reads flat Box observations")
    if not isinstance(rms, _Record) or rms._name != RUNNING_MEAN_STD or not isinstance(rms._state, dict):
        raise PolicyError(f"{path}: the VecNormalize obs_rms is not a RunningMeanStd")
    mean, var = (
        _vector(path, rms._state.get("mean"), "obs_rms.mean"),
        _vector(path, rms._state.get("var"), "obs_rms.var"),
    )
    return VecNormalize(
        mean, var, _scalar(path, state.get("epsilon"), "epsilon"), _scalar(path, state.get("clip_obs"), "clip_obs")
    )


def _vector(path: Path, v, name: str) -> np.ndarray:
    if not isinstance(v, np.ndarray) or v.dtype.kind != "f" or v.ndim != 1:
        raise PolicyError(f"{path}: VecNormalize {name} is not a vector of floats")
    return v.astype(np.float64)


def _scalar(path: Path, v, name: str) -> float:
    if isinstance(v, np.ndarray) and v.shape == () and v.dtype.kind == "f":
        v = float(v)
    if isinstance(v, (np.floating, np.integer)):
        v = float(v)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise PolicyError(f"{path}: VecNormalize {name} is not a number")
    return float(v)


class _Record:
    """Any class the pickle names: its constructor arguments and state, kept as data."""

    _name = "?"

    def __new__(cls, *args, **kwargs):
        return object.__new__(cls)

    def __init__(self, *args, **kwargs):
        self._args = args
        self._state = None
        self._items: dict = {}

    def __setstate__(self, state):
        if isinstance(state, tuple) and len(state) == 2:  # (state, slotstate)
            state = state[0] if state[0] is not None else state[1]
        self._state = state

    def __setitem__(self, key, value):
        self._items[key] = value

    def append(self, value):
        self._items[len(self._items)] = value

    def extend(self, values):
        for v in values:
            self.append(v)


_NDARRAY = object()  # what the pickle's reference to numpy.ndarray becomes (not callable)


def _reconstruct(cls, shape, dtype):
    """numpy's ndarray reconstructor for an empty array, its data set afterwards by BUILD."""
    if cls is not _NDARRAY or tuple(shape) != (0,):
        raise PolicyError("VecNormalize file: an array reconstructor with unexpected arguments")
    return np.ndarray.__new__(np.ndarray, (0,), dtype)


def _dtype(spec, align=False, copy=False):
    if not isinstance(spec, str) or spec[:1] not in ("f", "i", "u", "b", "<", ">", "|"):
        raise PolicyError("VecNormalize file: an array of objects (not statistics)")
    out = np.dtype(spec)
    if out.kind not in "fiub":
        raise PolicyError("VecNormalize file: an array of objects (not statistics)")
    return out


def _scalar_ctor(dtype, data=None):
    if not isinstance(dtype, np.dtype) or dtype.kind not in "fiub" or not isinstance(data, bytes):
        raise PolicyError("VecNormalize file: a numpy scalar nncert does not read")
    return np.frombuffer(data, dtype=dtype, count=1)[0]


def _frombuffer(buf, dtype, shape, order):
    if not isinstance(dtype, np.dtype) or dtype.kind not in "fiub":
        raise PolicyError("VecNormalize file: an array of objects (not statistics)")
    return np.frombuffer(bytes(buf), dtype=dtype).reshape(shape, order=order).copy()


_NUMPY = {
    "_reconstruct": _reconstruct,
    "ndarray": _NDARRAY,
    "dtype": _dtype,
    "scalar": _scalar_ctor,
    "_frombuffer": _frombuffer,
}
_NUMPY_MODULES = (
    "numpy",
    "numpy.core.multiarray",
    "numpy._core.multiarray",
    "numpy.core.numeric",
    "numpy._core.numeric",
)


class _Reader(pickle.Unpickler):
    """Resolves no global: numpy's array pieces become the checked functions above, anything else
    an inert _Record subclass named after it."""

    def find_class(self, module: str, name: str):
        if module in _NUMPY_MODULES and name in _NUMPY:
            return _NUMPY[name]
        return type(name, (_Record,), {"_name": f"{module}.{name}"})

    def persistent_load(self, pid):
        raise PolicyError("VecNormalize file: a persistent reference (not a VecNormalize pickle)")
