"""Plants as control engineers keep them: matrices in files, continuous-time models.

A matrix entry of the spec may be a file instead of a list of rows, relative to the spec:
    A: {file: plant.npz, key: A}      numpy archive (key needed when it holds more than one array)
    A: {file: A.npy}                  one numpy array
    A: {file: plant.mat, key: A}      MATLAB .mat (scipy.io.loadmat; key as for .npz)
Files are read without unpickling; the array then meets the same shape checks as a list.

A continuous-time plant (`plant.continuous: true`, `dt`) x' = A x + B u + B_w w + B_d d is
discretised by python-control with a zero-order hold: u, w and d are held over each sample, as
a sampled controller applies them (the attack on a sensor is constant between samples too).
"""

from __future__ import annotations

import warnings
import zipfile
from pathlib import Path

import numpy as np

from nncert_cli.errors import SpecError, require_file
from nncert_cli.loop.plant import Plant
from nncert_cli.types import Matrix

SUFFIXES = (".npz", ".npy", ".mat")


def read_matrix(field: str, value, base_dir: Path):
    """The value itself (a list, checked later by make_plant), or the array its {file, key} names."""
    if not isinstance(value, dict):
        return value
    unknown = sorted(str(k) for k in value if k not in ("file", "key"))
    if unknown or "file" not in value:
        raise SpecError(
            f"{field}: expected a matrix (a list of rows) or {{file: ..., key: ...}}"
            + (f" (unknown key {unknown[0]!r})" if unknown else "")
        )
    name = value["file"]
    if not isinstance(name, str) or not name or not name.isprintable():
        raise SpecError(f"{field}.file: expected a file path (string)")
    key = value.get("key")
    if key is not None and (not isinstance(key, str) or not key):
        raise SpecError(f"{field}.key: expected the name of an array (string)")
    path = Path(base_dir) / name
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise SpecError(
            f"{field}: {name}: unknown matrix file type {suffix or '(none)'!r} (expected .npz, .npy or .mat)"
        )
    require_file(path, f"matrix file of {field}", SpecError)
    if suffix == ".npy":
        if key is not None:
            raise SpecError(f"{field}: {name} holds one array: drop `key`")
        arr = _read_npy(field, path)
    elif suffix == ".npz":
        arr = _pick(field, path, _read_npz(field, path), key)
    else:
        arr = _pick(field, path, _read_mat(field, path), key)
    if arr.dtype.kind not in "iuf":
        raise SpecError(f"{field}: {path.name}: expected real numbers, got an array of {arr.dtype}")
    if arr.ndim not in (1, 2):
        raise SpecError(f"{field}: {path.name}: expected a matrix, got an array of shape {arr.shape}")
    return np.array(arr, dtype=np.float64)


def _read_npy(field: str, path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except ValueError:
        raise SpecError(f"{field}: {path.name} holds objects that need unpickling (save a plain float array)") from None
    except Exception as exc:
        raise SpecError(f"{field}: {path.name} is not a readable .npy file ({type(exc).__name__})") from None


def _read_npz(field: str, path: Path) -> dict[str, np.ndarray]:
    if not zipfile.is_zipfile(path):  # np.load would try to unpickle anything else
        raise SpecError(f"{field}: {path.name} is not a readable .npz archive (not a zip file)")
    try:
        with np.load(path, allow_pickle=False) as archive:
            return {k: archive[k] for k in archive.files}
    except ValueError:
        raise SpecError(f"{field}: {path.name} holds objects that need unpickling (save plain float arrays)") from None
    except Exception as exc:
        raise SpecError(f"{field}: {path.name} is not a readable .npz archive ({type(exc).__name__})") from None


def _read_mat(field: str, path: Path) -> dict[str, np.ndarray]:
    import scipy.io

    try:
        data = scipy.io.loadmat(path)
    except NotImplementedError:  # MATLAB v7.3 files are HDF5
        raise SpecError(f"{field}: {path.name} is a MATLAB v7.3 (HDF5) file: save it with -v7") from None
    except Exception as exc:
        raise SpecError(f"{field}: {path.name} is not a readable .mat file ({type(exc).__name__})") from None
    return {k: v for k, v in data.items() if not k.startswith("__") and isinstance(v, np.ndarray)}


def _pick(field: str, path: Path, arrays: dict[str, np.ndarray], key: str | None) -> np.ndarray:
    found = ", ".join(sorted(arrays)) or "none"
    if key is None:
        if len(arrays) != 1:
            raise SpecError(f"{field}: {path.name} holds {len(arrays)} arrays ({found}): say which with `key`")
        return next(iter(arrays.values()))
    if key not in arrays:
        raise SpecError(f"{field}: {path.name} has no array {key!r} (found: {found})")
    return arrays[key]


def discretise(plant: Plant, dt: float) -> dict[str, Matrix]:
    """Zero-order-hold discretisation of (A, [B B_w B_d offset]) by python-control's c2d: the
    discrete A, B, B_w, B_d and offset (output maps C, D_w, C_a, D_au, D_aw are unchanged by
    sampling). The offset c of x' = A x + B u + c is a constant input, held like u: its discrete
    term is int_0^dt e^(A s) ds c, the column of a constant 1."""
    import control

    n = plant.n
    widths = (plant.m, plant.q, plant.nd, 1)
    B_all = np.hstack([plant.B, plant.B_w, plant.B_d, plant.offset[:, None]])
    try:
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # overflow in expm is reported below, in one line
            sysc = control.ss(plant.A, B_all, np.eye(n), np.zeros((n, B_all.shape[1])))
            sysd = control.c2d(sysc, dt, method="zoh")
            A_d, B_d_all = np.asarray(sysd.A, dtype=np.float64), np.asarray(sysd.B, dtype=np.float64)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
        raise SpecError(f"plant: cannot discretise at dt = {dt:g} ({type(exc).__name__}: {exc})") from None
    if not (np.all(np.isfinite(A_d)) and np.all(np.isfinite(B_d_all))):
        raise SpecError(f"plant: the zero-order-hold model at dt = {dt:g} is not finite (dt too large for A)")
    cols = np.cumsum((0, *widths))
    out = {"A": A_d, "B": B_d_all[:, cols[0] : cols[1]]}
    if plant.q and np.any(plant.B_w):
        out["B_w"] = B_d_all[:, cols[1] : cols[2]]
    if plant.nd and np.any(plant.B_d):
        out["B_d"] = B_d_all[:, cols[2] : cols[3]]
    if plant.has_offset:
        out["offset"] = B_d_all[:, cols[3]]
    return out
