"""torch.save files read without torch: the zip's pickle and raw storages, never running code.

torch.save (since torch 1.6) writes a zip archive `<name>/data.pkl`, `<name>/byteorder`,
`<name>/data/<key>`: the pickle describes the object (dicts, lists, numbers, strings) and each
tensor as `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)`, its storage a
persistent id ('storage', torch.FloatStorage, key, location, numel) naming a raw little- or
big-endian file `data/<key>`. A state dict needs nothing else, and importing torch costs
seconds, so this module reads exactly that much.

The unpickler resolves only the globals below (collections.OrderedDict, the two rebuild
functions, the storage types as dtype markers). Any other global becomes an inert `Foreign`
stand-in made here: the global is never imported and nothing of it is called, the stand-in
only records its arguments, so a hostile pickle runs no code. A stand-in in the part of the
file the policy is read from (policy.key) means this reader cannot tell what it is: the caller
then asks torch.load(weights_only=True), whose own restricted unpickler accepts or refuses it.
A file that is not torch's zip format (a legacy pickle) also goes to torch.

Tensors come back as float64 numpy arrays, converted exactly (float16, bfloat16 and float32 to
float64 are exact; integer tensors, such as a BatchNorm's num_batches_tracked, are small).
"""

from __future__ import annotations

import io
import math
import pickle
import zipfile
from collections import OrderedDict
from pathlib import Path
from typing import Literal

import numpy as np

from nncert_cli.errors import PolicyError

MAX_PICKLE = 64 * 2**20  # bytes of data.pkl: a policy checkpoint's is kilobytes
MAX_STORAGES = 512 * 2**20  # bytes of all storages together
MAX_ELEMENTS = 2**26  # elements of all tensors together (a view may repeat a storage's elements)
NEEDS_TORCH = object()  # read_torch_zip's answer when the file needs torch.load to be read

# torch's legacy storage types: the element type of the raw bytes (torch.serialization writes
# these names for a typed storage of each dtype).
_STORAGE_DTYPES = {
    "DoubleStorage": "f8",
    "FloatStorage": "f4",
    "HalfStorage": "f2",
    "BFloat16Storage": "bf16",
    "LongStorage": "i8",
    "IntStorage": "i4",
    "ShortStorage": "i2",
    "CharStorage": "i1",
    "ByteStorage": "u1",
    "BoolStorage": "?",
}


class Foreign:
    """What a global the pickle names, and this reader does not resolve, stands for: a class
    made here (find_class) whose instances only record how they were built. Never run."""

    name = "?"  # the global's dotted name

    def __new__(cls, *args, **kwargs):  # the pickle's REDUCE or NEWOBJ of the global
        obj = object.__new__(cls)
        obj.args = args
        return obj

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state) -> None:  # BUILD
        self.state = state

    def __setitem__(self, key, value) -> None:  # SETITEMS on a dict subclass
        pass

    def append(self, value) -> None:  # APPENDS on a list subclass
        pass

    def extend(self, values) -> None:
        pass


def foreign(name: str) -> type[Foreign]:
    """The stand-in class for the global `name`."""
    return type("Foreign", (Foreign,), {"name": name})


class _StorageType:
    """torch.FloatStorage and the like, as the pickle names them: a dtype marker."""

    def __init__(self, name: str):
        self.name = name


class _Storage:
    """One storage's raw bytes as a 1-D numpy array of its element type."""

    def __init__(self, values: np.ndarray):
        self.values = values


class _Unpickler(pickle.Unpickler):
    def __init__(self, path: Path, data: bytes, storages):
        super().__init__(io.BytesIO(data))
        self._path, self._storages, self._elements = path, storages, 0

    def find_class(self, module: str, name: str):
        if (module, name) == ("collections", "OrderedDict"):
            return OrderedDict
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return self._rebuild_tensor_v2
        if (module, name) == ("torch._utils", "_rebuild_parameter"):
            return _rebuild_parameter
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        return foreign(f"{module}.{name}")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise _Unreadable("a persistent id that is not a storage")
        _, kind, key, _location, numel = pid
        if not isinstance(kind, _StorageType):
            return foreign("storage")()
        if not isinstance(key, str) or not isinstance(numel, int) or numel < 0:
            raise _Unreadable("a malformed storage record")
        return self._storages(key, kind.name, numel)

    def _rebuild_tensor_v2(self, storage, offset, size, stride, requires_grad=False, hooks=None, metadata=None):
        """The tensor torch would rebuild, as a float64 array (a Foreign one for anything unusual)."""
        if not isinstance(storage, _Storage) or hooks or metadata:
            return foreign("torch._utils._rebuild_tensor_v2")()
        ints = (offset, *size, *stride) if isinstance(size, tuple) and isinstance(stride, tuple) else None
        if ints is None or not all(isinstance(v, int) and not isinstance(v, bool) for v in ints):
            return foreign("torch._utils._rebuild_tensor_v2")()
        values = storage.values
        if len(size) != len(stride) or offset < 0 or any(d < 0 for d in size) or any(s < 0 for s in stride):
            raise _Unreadable("a tensor with a malformed size or stride")
        count = math.prod(size)
        self._elements += count
        if self._elements > MAX_ELEMENTS:  # a stride of 0 makes a large tensor of a small storage
            raise PolicyError(f"{self._path}: the torch file's tensors claim over {MAX_ELEMENTS} elements")
        if count == 0:
            return np.zeros(size, dtype=np.float64)
        last = offset + sum((d - 1) * s for d, s in zip(size, stride))
        if last >= values.size:
            raise PolicyError(
                f"{self._path}: a tensor of size {list(size)} reaches element {last} of a storage of {values.size}"
            )
        view = np.lib.stride_tricks.as_strided(
            values[offset:], shape=size, strides=[s * values.itemsize for s in stride], writeable=False
        )
        return _as_float64(view)


class _Unreadable(Exception):
    """The pickle is not what torch.save writes: torch.load is asked instead."""


def _rebuild_parameter(data, requires_grad=False, hooks=None):
    """An nn.Parameter saved as such: its data."""
    if not isinstance(data, np.ndarray) or hooks:
        return foreign("torch._utils._rebuild_parameter")()
    return data


def _as_float64(view: np.ndarray) -> np.ndarray:
    if view.dtype == np.uint16:  # bfloat16: the top half of the float32 with the same value
        return (view.astype(np.uint32) << 16).view(np.float32).astype(np.float64)
    return view.astype(np.float64)


def read_torch_zip(path: Path, raw: bytes):
    """The object torch.save wrote to `raw`, tensors as float64 arrays, or NEEDS_TORCH.

    Foreign placeholders may remain where the file holds what this reader does not resolve
    (see the module doc); `clean` tells whether a part of the object holds none.
    """
    try:
        zf = zipfile.ZipFile(io.BytesIO(raw))
    except zipfile.BadZipFile:
        return NEEDS_TORCH
    with zf:
        infos = zf.infolist()
        pickles = [i for i in infos if i.filename.endswith("/data.pkl") and i.filename.count("/") == 1]
        if len(pickles) != 1:
            return NEEDS_TORCH
        root = pickles[0].filename[: -len("data.pkl")]
        by_name = {i.filename: i for i in infos}
        if pickles[0].file_size > MAX_PICKLE:
            raise PolicyError(f"{path}: its data.pkl claims {pickles[0].file_size} bytes, more than a policy has")
        order = by_name.get(root + "byteorder")
        try:
            byteorder = zf.read(order).decode("ascii", "replace") if order and order.file_size < 16 else None
        except Exception:  # a corrupt member (CRC, zlib): torch says what is wrong
            return NEEDS_TORCH
        if byteorder not in (None, "little", "big"):
            raise PolicyError(f"{path}: torch file with an unknown byte order {byteorder!r:.20}")
        endian: Literal[">", "<"] = ">" if byteorder == "big" else "<"
        read: dict[str, _Storage] = {}
        total = [0]

        def storage(key: str, kind: str, numel: int) -> _Storage:
            if key in read:
                return read[key]
            info = by_name.get(f"{root}data/{key}")
            if info is None:
                raise PolicyError(f"{path}: torch file without the storage data/{key!r:.40} that its pickle names")
            code = _STORAGE_DTYPES[kind]
            dtype = np.dtype("u2" if code == "bf16" else code).newbyteorder(endian)
            need = numel * dtype.itemsize
            if info.file_size != need:
                raise PolicyError(
                    f"{path}: torch storage data/{key!r:.40} holds {info.file_size} bytes, "
                    f"its record says {numel} {kind} elements ({need} bytes)"
                )
            total[0] += need
            if total[0] > MAX_STORAGES:
                raise PolicyError(f"{path}: the torch file's tensors exceed {MAX_STORAGES} bytes, more than a policy")
            data = zf.read(info)
            if len(data) != need:  # a zip entry whose header lies about its size
                raise PolicyError(f"{path}: torch storage data/{key!r:.40} holds {len(data)} bytes, not {need}")
            read[key] = _Storage(np.frombuffer(data, dtype=dtype))
            return read[key]

        try:
            text = zf.read(pickles[0])
            return _Unpickler(path, text, storage).load()
        except PolicyError:
            raise
        except (_Unreadable, pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError):
            return NEEDS_TORCH
        except (zipfile.BadZipFile, OSError, NotImplementedError, RecursionError, MemoryError):
            return NEEDS_TORCH
        except Exception:  # zlib.error and the like from a corrupt archive: torch says what it is
            return NEEDS_TORCH


def clean(obj, depth: int = 0) -> bool:
    """Whether obj holds no Foreign placeholder (containers searched to a sane depth)."""
    if isinstance(obj, Foreign) or (isinstance(obj, type) and issubclass(obj, Foreign)) or depth > 50:
        return False
    if isinstance(obj, dict):
        return all(clean(k, depth + 1) and clean(v, depth + 1) for k, v in obj.items())
    if isinstance(obj, (list, tuple)):
        return all(clean(v, depth + 1) for v in obj)
    return True
