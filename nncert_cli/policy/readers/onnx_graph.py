"""ONNX policies (.onnx): a chain of affine layers and activations, read with the onnx package.

The graph is parsed as data (protobuf), never run: no ONNX runtime is needed. Accepted nodes,
in one chain from the single graph input to the single graph output:

  Gemm (alpha, beta, transA, transB; the data as A, a row, or as B, a column), MatMul (the data
  on either side) followed by an optional Add of a constant bias, Conv over a 1x1 image (group
  1; pads, strides and dilations that keep it 1x1: a Linear layer, the one kernel tap that
  lands on the pixel), Relu, Tanh, Sigmoid, LeakyRelu (its alpha, 0.01 when absent as the ONNX
  operator defines), Identity, and Constant nodes holding weights;
  Flatten, Reshape, Squeeze, Unsqueeze and Transpose of the data that keep it one vector (the
  identity on its values), and Shape of the data (a constant at batch size 1);
  Add, Sub, Mul and Div of the data by a constant (a scalar or one value per element; in opsets
  before 7, as MATLAB's converter writes them, their legacy `broadcast` and `axis`), and
  BatchNormalization (inference mode: its epsilon attribute, its four constant inputs): an
  elementwise affine map, folded into the layer before it or after it (policy/folds.py: the
  rounding of a fold is bounded, never ignored); a Sub or Add of a constant before anything
  else is kept as the network's input offset (PolicyFile.input_offset);
  Identity, Transpose, Reshape, Squeeze, Unsqueeze, Gather, Concat and Cast of constants only
  (an exporter's weight and shape preparation), evaluated here.
The input may be a vector, a batch of them, 1 x ... x 1 x n or N x C x 1 x 1 (_input_shape);
weights may lie in a side file beside the model (_external: checked before it is read).
Two matrix layers in a row are kept as two layers with an identity activation between (exact);
two activations in a row get an identity layer between them.

Anything else (another operator, another domain, an attribute nncert does not read, a branch,
a constant divided by the data, a side file outside the model's folder, a tensor too large for
a policy) is refused with a one-line reason naming it and how to re-export. Gemm's legacy
`broadcast` (opsets before 7) is read too: with it, C broadcasts as it does in later opsets; and
there a Gemm may take a 1 x ... x 1 x n input as it comes (as MATLAB's converter writes it): the
row 1 x n of its values, the one reading whose shapes chain.
"""

from __future__ import annotations

from pathlib import Path
from typing import cast

import numpy as np

from nncert_cli.errors import PolicyError
from nncert_cli.policy import folds as policy_fold
from nncert_cli.policy.activations import Activation
from nncert_cli.policy.readers.contents import PolicyFile

_Pending = tuple[np.ndarray, np.ndarray | None]  # (W, b) of the layer not yet closed; b None: no bias yet
_Error = tuple[float, np.ndarray]  # (rel, bias), policy.folds.Inexact

MAX_BYTES = 256 * 2**20  # a policy network is kilobytes to megabytes
MAX_ELEMENTS = 2**25  # per tensor
_ACTIVATIONS = {"Relu": "relu", "Tanh": "tanh", "Sigmoid": "sigmoid", "LeakyRelu": "leaky_relu"}
_CONV = {"auto_pad", "dilations", "group", "kernel_shape", "pads", "strides"}
_ATTRIBUTES = {
    "Gemm": {"alpha", "beta", "transA", "transB"},
    "MatMul": set(),
    "Conv": _CONV,
    "Add": set(),
    "Sub": set(),
    "Mul": set(),
    "Div": set(),
    "BatchNormalization": {"epsilon", "momentum", "training_mode"},
    "Relu": set(),
    "Tanh": set(),
    "Sigmoid": set(),
    "LeakyRelu": {"alpha"},
    "Flatten": {"axis"},
    "Reshape": {"allowzero"},
    "Squeeze": {"axes"},
    "Unsqueeze": {"axes"},
    "Transpose": {"perm"},
    "Cast": {"to", "saturate"},
    "Shape": {"start", "end"},
    "Gather": {"axis"},
    "Concat": {"axis"},
    "Identity": set(),
    "Constant": {"value"},
}
_CONSTANT_ONLY = {"Cast", "Gather", "Concat"}  # read on constants (weights, shapes), refused on the data
_INTEGER_OPS = {"Gather", "Concat", "Identity"}  # may move integers (a shape) as well as weights
_SHAPE_ONLY = {"Flatten", "Reshape", "Squeeze", "Unsqueeze", "Transpose", "Identity"}  # move a vector's axes
# Opsets before 7 broadcast by attribute (`broadcast`, and `axis` where the constant's axes start),
# not by numpy's rules: these attributes are read there only (a later opset has no such attribute).
LEGACY_OPSET = 7
_LEGACY_ATTRIBUTES = {"Add": {"broadcast", "axis"}, "Sub": {"broadcast", "axis"}, "Mul": {"broadcast", "axis"}}
_LEGACY_ATTRIBUTES |= {"Div": {"broadcast", "axis"}, "Gemm": {"broadcast"}}
SUPPORTED = (
    "Gemm, MatMul, Conv over a 1x1 image, Add, Sub, Mul, Div, BatchNormalization, Relu, Tanh, Sigmoid, LeakyRelu, "
    "Flatten, Reshape, Squeeze, Unsqueeze, Transpose, Identity; Shape of the data; Cast, Gather and Concat of "
    "constants"
)


def read_onnx(path: Path) -> PolicyFile:
    """The network of the ONNX model at `path` (see the module doc)."""
    try:
        import onnx
        from onnx import numpy_helper
    except ImportError:
        raise PolicyError(
            f"{path}: reading .onnx policies needs the onnx package: pip install 'nncert[onnx]'"
        ) from None
    size = path.stat().st_size
    if size > MAX_BYTES:
        raise PolicyError(f"{path}: the ONNX file is {size} bytes, more than a policy network needs ({MAX_BYTES})")
    try:
        model = onnx.load_model(str(path), load_external_data=False)  # side files are read here, checked
    except Exception as exc:  # protobuf's DecodeError and onnx's own errors share no base class
        raise PolicyError(f"{path}: not a readable ONNX model ({type(exc).__name__})") from None
    graph = model.graph
    opset = max((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), default=LEGACY_OPSET)
    consts: dict[str, np.ndarray] = {}
    for tensor in graph.initializer:
        consts[tensor.name] = _array(path, tensor, numpy_helper)
    inputs = [i for i in graph.input if i.name not in consts]  # old opsets list initializers as inputs too
    if len(inputs) != 1 or len(graph.output) != 1:
        raise PolicyError(
            f"{path}: the ONNX graph has {len(inputs)} inputs and {len(graph.output)} outputs, expected one of each"
        )
    chain = _Chain(path)
    chain.legacy = opset < LEGACY_OPSET
    chain.start(_input_shape(path, inputs[0]))
    current = inputs[0].name
    for node in graph.node:
        op = node.op_type
        if node.domain not in ("", "ai.onnx") or op not in _ATTRIBUTES:
            name = f"{node.domain}.{op}" if node.domain not in ("", "ai.onnx") else op
            raise PolicyError(f"{path}: ONNX operator {name} is not supported ({_advice(op)})")
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        known = _ATTRIBUTES[op] | (_LEGACY_ATTRIBUTES.get(op, set()) if opset < LEGACY_OPSET else set())
        unknown = sorted(set(attrs) - known)
        if unknown:
            raise PolicyError(f"{path}: ONNX {op} node with attribute {unknown[0]!r}, which nncert does not read")
        if op == "Constant":
            if "value" not in attrs or len(node.output) != 1:
                raise PolicyError(f"{path}: ONNX Constant node without a tensor value")
            consts[node.output[0]] = _array(path, attrs["value"], numpy_helper)
            continue
        data = [i for i in node.input if i and i not in consts]
        if op == "Shape" and data == [current] and len(node.output) == 1:  # at batch size 1, a constant
            consts[node.output[0]] = chain.shape_of(attrs)
            continue
        if not data and node.input and len(node.output) == 1:  # weight preparation: evaluated here
            inputs = [consts[i] for i in node.input if i]
            if op not in ("Reshape", "Squeeze", "Unsqueeze", *_INTEGER_OPS):
                _no_integers(path, op, inputs)
            consts[node.output[0]] = _fold_constant(path, op, inputs, attrs)
            continue
        if data != [current] or len(node.output) != 1:
            raise PolicyError(
                f"{path}: the ONNX graph is not a single chain (at a {op} node); nncert reads one path from the "
                f"input to the output ({REEXPORT})"
            )
        if op in _CONSTANT_ONLY:
            raise PolicyError(f"{path}: ONNX {op} of the data is not supported (nncert reads it on constant weights)")
        others = [consts[i] for i in node.input if i and i in consts]
        _no_integers(path, op, others)
        chain.apply(op, node.input, current, others, attrs)
        current = node.output[0]
    if current != graph.output[0].name:
        raise PolicyError(f"{path}: the ONNX graph output is not the end of its chain of nodes")
    layers, acts, errors = chain.finish()
    coef = None if all(r == 0 and not np.any(e) for r, e in errors) else tuple(errors)
    return PolicyFile(
        tuple(layers), tuple(acts), None, "ONNX model", coefficient_error=coef, input_offset=chain.input_offset
    )


REEXPORT = (
    "re-export the policy as Linear layers and activations, e.g. "
    "torch.onnx.export(model.eval(), torch.zeros(1, n), 'policy.onnx', dynamo=False), or save its state_dict()"
)
_HINTS = {
    "Shape": "the graph computes a shape from the data: export with a fixed input size (no dynamic axes), "
    "and flatten with torch.flatten or nn.Flatten",
    "Dropout": "export the model in eval mode: model.eval() before torch.onnx.export",
}
for _op in ("ConstantOfShape", "Expand", "Slice", "Range"):
    _HINTS.setdefault(_op, _HINTS["Shape"])


def _advice(op: str) -> str:
    hint = _HINTS.get(op)
    return f"nncert reads {SUPPORTED}; {hint + '; ' if hint else ''}{REEXPORT}"


def _input_shape(path: Path, value) -> tuple[int, int, int | None]:
    """(rank, feature axis, n) of the graph input: a vector (n), a batch of them (N x n), or any
    shape whose other axes are 1 (1 x 1 x 1 x n as MATLAB writes; N x C x 1 x 1, NCHW with a
    1x1 image). The batch axis (0), symbolic or of the size the exporter's example had, is read
    at batch size 1: a policy maps one measurement to one control, and every node read here maps
    each batch row on its own (a constant that differs between rows is refused). n is None where
    the file leaves it symbolic."""
    dims = [
        d.dim_value if d.HasField("dim_value") and d.dim_value > 0 else None for d in value.type.tensor_type.shape.dim
    ]
    shape = "x".join("?" if d is None else str(d) for d in dims) or "a scalar"
    if not dims:
        raise PolicyError(f"{path}: the ONNX input is {shape}, expected a vector")
    if len(dims) == 1:
        return 1, 0, dims[0]
    wide = [k for k in range(1, len(dims)) if dims[k] != 1]
    if not wide:  # every axis 1: a vector of one
        return len(dims), len(dims) - 1, 1
    if len(wide) > 1:
        raise PolicyError(
            f"{path}: the ONNX input has shape {shape}, expected a vector (N x n, 1 x ... x 1 x n, or N x C x 1 x 1: "
            "one axis of more than 1 besides the batch)"
        )
    return len(dims), wide[0], dims[wide[0]]


def _no_integers(path: Path, op: str, values: list[np.ndarray]) -> None:
    """Integer tensors are read only as a Reshape's shape or a Squeeze / Unsqueeze's axes."""
    takes_ints = op in ("Reshape", "Squeeze", "Unsqueeze")
    for k, v in enumerate(values):
        last = k == len(values) - 1
        if v.dtype.kind == "i" and not (takes_ints and last):
            raise PolicyError(
                f"{path}: ONNX {op} has an input of type INT64, expected FLOAT, DOUBLE, FLOAT16 or BFLOAT16 "
                "(integers are read only as a Reshape's shape or a Squeeze's axes)"
            )
        if takes_ints and last and v.dtype.kind != "i":
            raise PolicyError(f"{path}: ONNX {op} with a shape or axes that are not INT64")


def _fold_constant(path: Path, op: str, inputs: list[np.ndarray], attrs: dict) -> np.ndarray:
    """Identity, Transpose, Reshape or Cast of constant tensors (exact: they move values)."""
    from onnx import TensorProto

    if op == "Identity" and len(inputs) == 1:
        return inputs[0]
    if op == "Transpose" and len(inputs) == 1:
        perm = attrs.get("perm")
        try:
            return np.transpose(inputs[0], None if perm is None else [int(d) for d in perm]).copy()
        except (ValueError, TypeError):
            raise PolicyError(f"{path}: ONNX Transpose of a constant with an impossible perm {perm}") from None
    if op == "Reshape" and len(inputs) == 2:
        shape = [int(d) for d in inputs[1].reshape(-1)]
        if not attrs.get("allowzero", 0):  # 0 copies the input's dimension
            shape = [inputs[0].shape[k] if d == 0 and k < inputs[0].ndim else d for k, d in enumerate(shape)]
        try:
            return inputs[0].reshape(shape).copy()
        except ValueError:
            raise PolicyError(f"{path}: ONNX Reshape of a constant to an impossible shape {shape}") from None
    if op in ("Squeeze", "Unsqueeze") and len(inputs) in (1, 2):
        axes = attrs.get("axes") if len(inputs) == 1 else inputs[1].reshape(-1)
        x = inputs[0]
        try:
            if op == "Squeeze":
                return np.squeeze(x, None if axes is None else tuple(int(a) for a in axes)).copy()
            if axes is None:
                raise ValueError
            return np.expand_dims(x, tuple(int(a) for a in axes)).copy()
        except (ValueError, TypeError, np.exceptions.AxisError):
            raise PolicyError(f"{path}: ONNX {op} of a constant with impossible axes") from None
    if op == "Gather" and len(inputs) == 2:
        x, index = inputs
        axis = int(attrs.get("axis", 0))
        if index.dtype.kind != "i" or x.ndim == 0 or not -x.ndim <= axis < x.ndim:
            raise PolicyError(f"{path}: ONNX Gather of a constant with an impossible axis or indices")
        size = x.shape[axis]
        if np.any(index < -size) or np.any(index >= size):
            raise PolicyError(f"{path}: ONNX Gather of a constant with an index out of range")
        return np.take(x, np.where(index < 0, index + size, index), axis=axis).copy()
    if op == "Concat" and inputs:
        axis = int(attrs.get("axis", 0))
        kinds = {v.dtype.kind for v in inputs}
        try:
            if len(kinds) != 1:
                raise ValueError
            return np.concatenate(inputs, axis=axis)
        except (ValueError, np.exceptions.AxisError):
            raise PolicyError(f"{path}: ONNX Concat of constants of mismatched shapes or types") from None
    if op == "Cast" and len(inputs) == 1:
        floats = {TensorProto.FLOAT: np.float32, TensorProto.DOUBLE: np.float64, TensorProto.FLOAT16: np.float16}
        to = attrs.get("to")
        if to not in floats:
            raise PolicyError(f"{path}: ONNX Cast of a constant to type {to}, expected FLOAT, DOUBLE or FLOAT16")
        return inputs[0].astype(floats[to]).astype(np.float64)  # IEEE round to nearest, as ONNX casts
    raise PolicyError(
        f"{path}: ONNX {op} of constants is not supported (nncert evaluates Identity, Transpose, Reshape, Squeeze, "
        "Unsqueeze and Cast of weights)"
    )


def _array(path: Path, tensor, numpy_helper) -> np.ndarray:
    """An initializer or Constant as float64, its size and storage checked before conversion."""
    from onnx import TensorProto

    name = tensor.name or "constant"
    kinds = {TensorProto.FLOAT: 4, TensorProto.DOUBLE: 8, TensorProto.FLOAT16: 2, TensorProto.BFLOAT16: 2}
    ints = {TensorProto.INT64: 8}  # Reshape's shape input
    if tensor.data_type not in kinds and tensor.data_type not in ints:
        kind = TensorProto.DataType.Name(tensor.data_type) if tensor.data_type in TensorProto.DataType.values() else "?"
        raise PolicyError(
            f"{path}: ONNX tensor {name!r:.60} has type {kind}, expected FLOAT, DOUBLE, FLOAT16 or BFLOAT16"
        )
    kinds = {**kinds, **ints}
    dims = list(tensor.dims)
    count = 1
    for d in dims:
        if d < 0:
            raise PolicyError(f"{path}: ONNX tensor {name!r:.60} has a negative dimension")
        count *= d
    if count > MAX_ELEMENTS:
        raise PolicyError(f"{path}: ONNX tensor {name!r:.60} claims {count} elements, more than a policy has")
    if tensor.data_location == TensorProto.EXTERNAL or tensor.external_data:
        inline = TensorProto()
        inline.CopyFrom(tensor)
        inline.raw_data = _external(path, tensor, count * kinds[tensor.data_type])
        del inline.external_data[:]
        inline.data_location = TensorProto.DEFAULT
        tensor = inline
    if tensor.raw_data:
        have, need = len(tensor.raw_data), count * kinds[tensor.data_type]
    else:
        field = {
            TensorProto.FLOAT: tensor.float_data,
            TensorProto.DOUBLE: tensor.double_data,
            TensorProto.INT64: tensor.int64_data,
        }.get(tensor.data_type, tensor.int32_data)  # FLOAT16 and BFLOAT16 values are stored one per int32
        have, need = len(field), count
    if have != need:
        raise PolicyError(
            f"{path}: ONNX tensor {name!r:.60} holds {have} values or bytes, its shape {dims} needs {need}"
        )
    try:
        if tensor.data_type == TensorProto.BFLOAT16:  # the top 16 bits of a float32: exact
            bits = (
                np.frombuffer(tensor.raw_data, dtype="<u2")
                if tensor.raw_data
                else np.asarray(tensor.int32_data, dtype=np.uint32).astype(np.uint16)
            )
            values = (bits.astype(np.uint32) << 16).view(np.float32).astype(np.float64).reshape(dims)
        elif tensor.data_type in ints:  # kept as integers: only a Reshape's shape may be one
            return numpy_helper.to_array(tensor).astype(np.int64)
        else:
            values = numpy_helper.to_array(tensor).astype(np.float64)
    except Exception as exc:
        raise PolicyError(f"{path}: ONNX tensor {name!r:.60} cannot be read ({type(exc).__name__})") from None
    if not np.all(np.isfinite(values)):
        raise PolicyError(f"{path}: ONNX tensor {name!r:.60} has NaN or infinite entries")
    return values


def _external(path: Path, tensor, need: int) -> bytes:
    """The `need` bytes of a tensor stored in a side file (torch.onnx.export's model.onnx.data),
    read only from a regular file inside the model's folder, at an offset and length checked
    against that file's size and the tensor's declared shape before anything is read."""
    name = tensor.name or "constant"
    info = {entry.key: entry.value for entry in tensor.external_data}
    unknown = sorted(set(info) - {"location", "offset", "length", "checksum"})
    if unknown:
        raise PolicyError(f"{path}: ONNX tensor {name!r:.60} has external data key {unknown[0]!r:.40}, not read")
    location = info.get("location", "")
    if not location or not location.isprintable():
        raise PolicyError(f"{path}: ONNX tensor {name!r:.60} is stored in an external file with no usable name")
    folder = path.resolve().parent
    target = (folder / location).resolve()  # symbolic links followed: where the bytes really are
    if Path(location).is_absolute() or not target.is_relative_to(folder):
        raise PolicyError(
            f"{path}: ONNX tensor {name!r:.60} names the external data file {location!r:.80}, outside the model's "
            "folder (nncert reads side files only beside the model)"
        )
    if not target.is_file():
        raise PolicyError(f"{path}: ONNX tensor {name!r:.60}'s external data file {location!r:.80} is not there")
    numbers = {}
    for key in ("offset", "length"):
        text = info.get(key)
        if text is not None and not (text.isascii() and text.isdigit()):
            raise PolicyError(f"{path}: ONNX tensor {name!r:.60} has external data {key} {text!r:.30}, not a number")
        numbers[key] = None if text is None else int(text)
    size = target.stat().st_size
    offset = numbers["offset"] or 0
    length = size - offset if numbers["length"] is None else numbers["length"]
    if offset > size or length > size - offset:
        raise PolicyError(
            f"{path}: ONNX tensor {name!r:.60} claims bytes {offset} to {offset + length} of {location!r:.80}, "
            f"which has {size}"
        )
    if length != need:
        raise PolicyError(
            f"{path}: ONNX tensor {name!r:.60} claims {length} bytes of {location!r:.80}, its shape needs {need}"
        )
    with open(target, "rb") as f:
        f.seek(offset)
        raw = f.read(length)
    if len(raw) != length:  # the file changed under us
        raise PolicyError(f"{path}: ONNX external data file {location!r:.80} is shorter than its header said")
    return raw


class _Chain:
    """Affine layers and activations gathered node by node.

    The data is one vector of n values held in a tensor whose other axes are all 1: `rank` and
    `axis` say where (axis None for a scalar, n = 1); `width` is n, None until a layer fixes it.
    A Reshape, Flatten, Squeeze, Unsqueeze or Transpose moves the vector between such shapes and
    is the identity on its values; anything that would spread it over two axes is refused.

    `pending` is the affine layer not yet closed by an activation: (W, b or None), its
    coefficient error (policy_fold), and whether it is diagonal (built from elementwise nodes
    only, so that a Gemm / MatMul after it can absorb it). `input_offset` is a constant that
    the graph subtracts (or adds) before anything else (PolicyFile.input_offset).
    """

    def __init__(self, path: Path):
        self.path = path
        self.layers: list[tuple[np.ndarray, np.ndarray]] = []
        self.acts: list[Activation] = []
        self.errors: list[tuple[float, np.ndarray]] = []
        self.pending: _Pending | None = None  # (W, b) not yet closed
        self.pending_error: _Error | None = None  # set with pending
        self.pending_diagonal = False
        self.width: int | None = None  # size of the current value, when known
        self.rank: int = 1
        self.axis: int | None = 0
        self.input_offset: np.ndarray | None = None
        self.legacy = False  # opset < 7: elementwise ops broadcast by attribute (_legacy_broadcast)

    def start(self, shape: tuple[int, int, int | None]) -> None:
        self.rank, self.axis, self.width = shape

    # ------------------------------------------------------------------ the vector's shape
    def _dims(self) -> list[int | None]:
        dims: list[int | None] = [1] * self.rank
        if self.axis is not None:
            dims[self.axis] = self.width
        return dims

    def _shape_text(self) -> str:
        return "x".join("n" if d is None else str(d) for d in self._dims()) or "a scalar"

    def _place(self, dims: list[int], what: str) -> None:
        """The value now has shape `dims` (the vector's n values along one axis)."""
        wide = [k for k, d in enumerate(dims) if d != 1]
        n = 1 if not wide else dims[wide[0]]
        if len(wide) > 1 or (self.width is not None and n != self.width):
            raise PolicyError(
                f"{self.path}: ONNX {what} gives shape {'x'.join(map(str, dims))} from {self._shape_text()} "
                f"(nncert reads shape nodes that keep one vector of {self.width or 'n'} values)"
            )
        self.width = n if self.width is None else self.width
        self.rank = len(dims)
        self.axis = wide[0] if wide else (len(dims) - 1 if dims else None)

    def shape_of(self, attrs: dict) -> np.ndarray:
        """What a Shape node of the data gives at batch size 1 (its start and end attributes)."""
        self._need_width("a Shape")
        dims = self._dims()
        start, end = int(attrs.get("start", 0)), attrs.get("end")
        return np.asarray(dims[start : None if end is None else int(end)], dtype=np.int64)

    def _axes(self, raw, rank: int, op: str) -> list[int]:
        axes = [int(a) + rank if int(a) < 0 else int(a) for a in raw]
        if any(not 0 <= a < rank for a in axes) or len(set(axes)) != len(axes):
            raise PolicyError(f"{self.path}: ONNX {op} with axes {list(raw)} on a tensor of rank {rank}")
        return axes

    def _shape_node(self, op: str, others: list[np.ndarray], attrs: dict) -> None:
        if op == "Identity":
            return
        n = self._need_width(f"a {op}")
        dims = cast(list[int], self._dims())  # (the width is known)
        if op == "Flatten":
            a = int(attrs.get("axis", 1))
            a = a + self.rank if a < 0 else a
            if not 0 <= a <= self.rank:
                raise PolicyError(
                    f"{self.path}: ONNX Flatten with axis {attrs.get('axis')} on a tensor of rank {self.rank}"
                )
            self._place([int(np.prod(dims[:a])), int(np.prod(dims[a:]))], op)
        elif op == "Reshape":
            if len(others) != 1:
                raise PolicyError(f"{self.path}: ONNX Reshape needs a constant shape")
            shape = [int(d) for d in others[0].reshape(-1)]
            if attrs.get("allowzero", 0) and 0 in shape:
                raise PolicyError(f"{self.path}: ONNX Reshape to shape {shape} with allowzero (an empty tensor)")
            shape = [dims[k] if d == 0 and k < len(dims) else d for k, d in enumerate(shape)]  # 0: copy the axis
            if shape.count(-1) > 1 or any(d < -1 or d == 0 for d in shape):
                raise PolicyError(f"{self.path}: ONNX Reshape to an impossible shape {shape}")
            known = int(np.prod([d for d in shape if d != -1]))
            if -1 in shape:
                if known == 0 or n % known:
                    raise PolicyError(f"{self.path}: ONNX Reshape of {n} values to shape {shape}")
                shape[shape.index(-1)] = n // known
            if int(np.prod(shape)) != n:
                raise PolicyError(f"{self.path}: ONNX Reshape of {n} values to shape {shape}")
            self._place(shape, f"Reshape to {shape}")
        elif op == "Squeeze":
            raw = attrs.get("axes") if not others else others[0].reshape(-1)
            axes = [k for k, d in enumerate(dims) if d == 1] if raw is None else self._axes(raw, self.rank, op)
            if any(dims[a] != 1 for a in axes):
                raise PolicyError(f"{self.path}: ONNX Squeeze of an axis of size {n} (only axes of size 1 go)")
            self._place([d for k, d in enumerate(dims) if k not in axes], op)
        elif op == "Unsqueeze":
            raw = attrs.get("axes") if not others else others[0].reshape(-1)
            if raw is None:
                raise PolicyError(f"{self.path}: ONNX Unsqueeze without axes")
            out_rank = self.rank + len(raw)
            axes = self._axes(raw, out_rank, op)
            rest = iter(dims)
            self._place([1 if k in axes else next(rest) for k in range(out_rank)], op)
        elif op == "Transpose":
            perm = attrs.get("perm")
            perm = list(range(self.rank))[::-1] if perm is None else [int(a) for a in perm]
            if sorted(perm) != list(range(self.rank)):
                raise PolicyError(f"{self.path}: ONNX Transpose with perm {perm} on a tensor of rank {self.rank}")
            self._place([dims[a] for a in perm], op)

    def _row(self, op: str, axis: int) -> None:
        """The data must be the rank-2 tensor with its n values along `axis` (1: a row)."""
        if self.rank != 2 or (self.axis != axis and self.width != 1):
            want = "1 x n (a row)" if axis == 1 else "n x 1 (a column)"
            raise PolicyError(
                f"{self.path}: ONNX {op} takes the data of shape {self._shape_text()}, expected {want} "
                "(Flatten or Reshape it first)"
            )

    # ---------------------------------------------------------------------- affine layers
    def _close(self, act: Activation) -> None:
        if self.pending is None:  # an activation with no layer before it: an identity layer
            n = self._need_width("an activation")
            self._set_pending((np.eye(n), np.zeros(n)))
        W, b = cast(_Pending, self.pending)
        self.layers.append((W, np.zeros(W.shape[0]) if b is None else b))
        self.errors.append(cast(_Error, self.pending_error))
        self.acts.append(act)
        self.pending = None

    def _set_pending(self, layer, error=None, diagonal: bool = False) -> None:
        self.pending = layer
        self.pending_error = error if error is not None else (0.0, np.zeros(layer[0].shape[0]))
        self.pending_diagonal = diagonal
        self.width = layer[0].shape[0]

    def _need_width(self, what: str) -> int:
        if self.width is None:
            raise PolicyError(f"{self.path}: the ONNX graph starts with {what}; its input size is not known")
        return self.width

    def _started(self) -> bool:
        return bool(self.layers) or self.pending is not None

    def _affine(self, W: np.ndarray, b: np.ndarray | None) -> None:
        if self.width is not None and W.shape[1] != self.width:
            raise PolicyError(
                f"{self.path}: an ONNX layer takes {W.shape[1]} inputs but the one before gives {self.width}"
            )
        if self.pending is not None and self.pending_diagonal:
            # x -> s x + t from elementwise nodes, then this layer: W (s x + t) + b, folded.
            (D, t), (rel, bias) = self.pending, cast(_Error, self.pending_error)
            t = np.zeros(D.shape[0]) if t is None else t
            aff = policy_fold.Affine(np.diag(D).copy(), t, rel, bias)
            layer, err = policy_fold.before(
                aff, (W, np.zeros(W.shape[0]) if b is None else b), policy_fold.exact((W, b))
            )
            self._set_pending(layer, err)
            return
        if self.pending is not None:  # two matrix layers in a row: identity activation between
            self._close(Activation("identity"))
        self._set_pending((W, b))

    def _elementwise(self, aff: policy_fold.Affine, op: str) -> None:
        """x -> s x + t after the current value: into the pending layer, or a diagonal layer."""
        n = self._need_width(f"an elementwise {op}")
        s = np.broadcast_to(aff.s, (n,)).copy()
        t = np.broadcast_to(aff.t, (n,)).copy()
        t_err = np.broadcast_to(aff.t_error, (n,)).copy()
        aff = policy_fold.Affine(s, t, aff.rel, t_err)
        if self.pending is None:
            layer, err = aff.as_layer()
            self._set_pending(layer, err, diagonal=True)
            return
        W, b = self.pending
        b = np.zeros(W.shape[0]) if b is None else b
        layer, err = policy_fold.after((W, b), cast(_Error, self.pending_error), aff)
        self._set_pending(layer, err, diagonal=self.pending_diagonal)

    def _constant_vector(self, c: np.ndarray, op: str) -> np.ndarray:
        """A constant broadcast against the data, as one value per element of the vector; the
        data's shape becomes the broadcast one (a constant of higher rank adds axes of 1)."""
        n = self._need_width(f"an elementwise {op}")
        dims = self._dims()
        rank = max(len(dims), c.ndim)
        data = [1] * (rank - len(dims)) + dims
        const = [1] * (rank - c.ndim) + list(c.shape)
        fits = all(k == 1 or k == d for k, d in zip(const, data))
        if not fits:
            raise PolicyError(
                f"{self.path}: ONNX {op} by a constant of shape {c.shape}, expected a scalar or ({n},) "
                f"along the data's {n} values (shape {self._shape_text()})"
            )
        axis = None if self.axis is None else self.axis + rank - len(dims)
        self.rank, self.axis = rank, (rank - 1 if axis is None and rank else axis)
        # Every other axis of the constant is 1: it holds one value, or one per element.
        return c.reshape(-1).astype(np.float64) if c.size == n else np.full(n, float(c.reshape(-1)[0]))

    def _legacy_broadcast(self, c: np.ndarray, op: str, data_first: bool, attrs: dict) -> np.ndarray:
        """The constant of an opset-6 Add, Sub, Mul or Div with its axes placed as the legacy
        rule places them: with `broadcast` 1, B's axes are a run of A's starting at `axis`
        (the trailing ones when absent); without it, B has A's shape. Later opsets (no such
        attributes) pass through unchanged, to numpy-style broadcasting."""
        if not self.legacy:
            return c
        if not data_first:  # the legacy rule broadcasts B onto A: the data must be A
            raise PolicyError(f"{self.path}: ONNX {op} (opset < 7) with the constant first and the data second")
        if int(attrs.get("broadcast", 0)) != 1:
            if "axis" in attrs or list(c.shape) != [1 if d is None else d for d in self._dims()]:
                raise PolicyError(
                    f"{self.path}: ONNX {op} (opset < 7) without broadcast by a constant of shape {c.shape}, "
                    f"expected the data's shape {self._shape_text()}"
                )
            return c
        if "axis" not in attrs:  # the trailing axes: numpy's rule, for B of A's rank or less
            return c
        axis = int(attrs["axis"])
        if not 0 <= axis <= self.rank - c.ndim:
            raise PolicyError(
                f"{self.path}: ONNX {op} broadcast at axis {axis} of a constant of shape {c.shape} onto data of "
                f"shape {self._shape_text()}"
            )
        return c.reshape((1,) * axis + c.shape + (1,) * (self.rank - axis - c.ndim))

    def apply(self, op: str, names, current: str, others: list[np.ndarray], attrs: dict) -> None:
        path = self.path
        if op in _SHAPE_ONLY:
            self._shape_node(op, others, attrs)
            return
        if op in _ACTIVATIONS:
            slope = float(attrs.get("alpha", 0.01)) if op == "LeakyRelu" else 0.0
            try:
                act = Activation(_ACTIVATIONS[op], slope)
            except ValueError as exc:
                raise PolicyError(f"{path}: ONNX {op}: {exc}") from None
            self._close(act)
            return
        if op == "Gemm":
            self._gemm(names, current, others, attrs)
            return
        if op == "MatMul":
            self._matmul(names, current, others)
            return
        if op == "Conv":
            self._conv(names, current, others, attrs)
            return
        if op == "BatchNormalization":
            if attrs.get("training_mode", 0) != 0:
                raise PolicyError(f"{path}: ONNX BatchNormalization in training mode (its output depends on the batch)")
            if len(others) != 4 or names[0] != current:
                raise PolicyError(f"{path}: ONNX BatchNormalization needs the data and constant scale, B, mean and var")
            n = self._need_width("a BatchNormalization")
            if self.axis != 1 and any(c.size != 1 for c in others):  # its channels are axis 1
                raise PolicyError(
                    f"{path}: ONNX BatchNormalization over axis 1 of shape {self._shape_text()}, where the data's "
                    f"{n} values are not"
                )
            scale, bias, mean, var = (
                np.full(n, float(c.reshape(-1)[0])) if c.size == 1 else self._bias(c, n, op) for c in others
            )
            eps = float(attrs.get("epsilon", 1e-5))  # the operator's default; a float32 attribute
            try:
                aff = policy_fold.batch_norm(mean, var, eps, scale, bias)
            except PolicyError as exc:
                raise PolicyError(f"{path}: ONNX BatchNormalization: {exc}") from None
            self._elementwise(aff, op)
            return
        if op in ("Add", "Sub", "Mul", "Div"):
            if len(others) != 1 or len(names) != 2:
                raise PolicyError(f"{path}: ONNX {op} must take the data and one constant")
            c = self._constant_vector(self._legacy_broadcast(others[0], op, names[0] == current, attrs), op)
            data_first = names[0] == current
            if (
                op in ("Add", "Sub")
                and (data_first or op == "Add")
                and not self._started()
                and self.input_offset is None
            ):
                self.input_offset = -c if op == "Add" else c  # y - o: kept for make_policy (exact negation)
                return
            if op == "Add":
                self._shift(c, np.zeros_like(c))
                return
            if op == "Sub":  # x - c, or c - x
                aff = policy_fold.shift_by(-c) if data_first else policy_fold.Affine(-np.ones_like(c), c)
            elif op == "Mul":
                aff = policy_fold.scale_by(c)
            else:
                if not data_first:
                    raise PolicyError(f"{path}: ONNX Div of a constant by the data is not affine (not supported)")
                try:
                    aff = policy_fold.scale_by(c, divide=True)
                except PolicyError:
                    raise PolicyError(f"{path}: ONNX Div by a constant that is zero") from None
            self._elementwise(aff, op)
            return
        raise PolicyError(f"{path}: ONNX operator {op} is not supported ({_advice(op)})")  # unreachable

    def _gemm(self, names, current: str, others: list[np.ndarray], attrs: dict) -> None:
        """alpha A' B' + beta C, the data as A (a row: y W^T) or as B (a column: W y)."""
        path = self.path
        if len(names) not in (2, 3) or len(others) != len(names) - 1 or current not in names[:2]:
            raise PolicyError(f"{path}: ONNX Gemm must take the data and constant weights")
        transA, transB = int(attrs.get("transA", 0)), int(attrs.get("transB", 0))
        K = others[0]
        if K.ndim != 2:
            raise PolicyError(f"{path}: ONNX Gemm weight has shape {K.shape}, expected 2-D")
        if names[0] == current:  # Y = A' B': the data is the row A' = y^T
            if self.legacy and not transA and self.rank > 2 and self.axis == self.rank - 1:
                # MATLAB's converter (opset 6) feeds its 1 x 1 x 1 x n input to Gemm unflattened:
                # the one reading whose shapes chain is the row 1 x n of its values.
                self.rank, self.axis = 2, 1
            self._row("Gemm", 0 if transA else 1)
            W = (K.T if transB else K).T  # B' is (n, out)
            out_axis = 1
        else:  # Y = A' B': the data is the column B' = y
            self._row("Gemm", 1 if transB else 0)
            W = K.T if transA else K  # A' is (out, n)
            out_axis = 0
        alpha, beta = float(attrs.get("alpha", 1.0)), float(attrs.get("beta", 1.0))
        legacy_full = "broadcast" in attrs and int(attrs["broadcast"]) != 1  # opset < 7: C must be full
        self._affine(np.ascontiguousarray(W), None)
        self.rank, self.axis = 2, out_axis
        if alpha != 1.0:  # alpha (A B) + beta C: the product scaled, then the bias
            self._scale_pending(alpha)
        if len(others) == 2:
            out = W.shape[0]
            if legacy_full and others[1].shape != ((1, out) if out_axis == 1 else (out, 1)):
                raise PolicyError(
                    f"{path}: ONNX Gemm (opset < 7) without broadcast has a bias of shape {others[1].shape}, "
                    f"expected {(1, out) if out_axis == 1 else (out, 1)}"
                )
            try:
                full = np.broadcast_to(others[1], (1, out) if out_axis == 1 else (out, 1))  # C, unidirectionally
            except ValueError:
                raise PolicyError(
                    f"{path}: ONNX Gemm bias has shape {others[1].shape}, expected one broadcasting to "
                    f"{(1, out) if out_axis == 1 else (out, 1)}"
                ) from None
            C = np.asarray(full, np.float64).reshape(-1).copy()
            t = C if beta == 1.0 else beta * C
            self._shift(t, np.zeros_like(t) if beta == 1.0 else 2.0 * policy_fold.U * np.abs(t))

    def _matmul(self, names, current: str, others: list[np.ndarray]) -> None:
        """y^T W (the data on the left) or W y (on the right), W a constant matrix."""
        path = self.path
        if len(others) != 1 or others[0].ndim != 2 or len(names) != 2:
            raise PolicyError(f"{path}: ONNX MatMul must multiply the data by a constant 2-D weight")
        K = others[0]
        if names[0] == current:
            if self.axis != self.rank - 1 and self.width != 1:
                raise PolicyError(
                    f"{path}: ONNX MatMul of data of shape {self._shape_text()} (its values along the last axis "
                    "are what a weight on the right multiplies)"
                )
            axis = self.rank - 1
            self._affine(np.ascontiguousarray(K.T), None)
        else:
            if self.rank == 1:
                axis = 0
            elif self.axis == self.rank - 2 or self.width == 1:
                axis = self.rank - 2
            else:
                raise PolicyError(
                    f"{path}: ONNX MatMul of a weight by data of shape {self._shape_text()} (expected a column n x 1)"
                )
            self._affine(np.ascontiguousarray(K), None)
        self.axis = axis

    def _conv(self, names, current: str, others: list[np.ndarray], attrs: dict) -> None:
        """A Conv over a 1x1 image is a Linear layer: each output channel is the one kernel tap
        that lands on the image's one pixel (the rest see zero padding), so W = K[:, :, tap]."""
        path = self.path
        if names[0] != current or len(others) not in (1, 2):
            raise PolicyError(f"{path}: ONNX Conv must take the data and constant weights")
        K = others[0]
        spatial = K.ndim - 2
        n = self._need_width("a Conv")
        if spatial < 1 or self.rank != K.ndim or (self.axis != 1 and n != 1):
            raise PolicyError(
                f"{path}: ONNX Conv with weight {K.shape} over data of shape {self._shape_text()}; nncert reads a Conv "
                f"over a 1x1 image (N x C x 1 x 1), as a Linear layer ({REEXPORT})"
            )
        group = int(attrs.get("group", 1))
        if group != 1:
            raise PolicyError(f"{path}: ONNX Conv with group {group}; nncert reads group 1 ({REEXPORT})")
        if K.shape[1] != n:
            raise PolicyError(f"{path}: ONNX Conv weight has {K.shape[1]} input channels, the data has {n}")
        kernel = list(K.shape[2:])
        if "kernel_shape" in attrs and [int(k) for k in attrs["kernel_shape"]] != kernel:
            raise PolicyError(
                f"{path}: ONNX Conv kernel_shape {list(attrs['kernel_shape'])} is not its weight's {kernel}"
            )
        strides = [int(v) for v in attrs.get("strides", [1] * spatial)]
        dilations = [int(v) for v in attrs.get("dilations", [1] * spatial)]
        pads = [int(v) for v in attrs.get("pads", [0] * 2 * spatial)]
        if len(strides) != spatial or len(dilations) != spatial or len(pads) != 2 * spatial:
            raise PolicyError(f"{path}: ONNX Conv with strides, dilations or pads of the wrong length")
        if any(v < 1 for v in strides + dilations) or any(v < 0 for v in pads):
            raise PolicyError(f"{path}: ONNX Conv with strides or dilations below 1, or negative pads")
        auto = attrs.get("auto_pad", b"NOTSET")
        auto = auto.decode() if isinstance(auto, bytes) else str(auto)
        taps = []
        for i, (k, s, d) in enumerate(zip(kernel, strides, dilations)):
            begin, end = pads[i], pads[i + spatial]
            if auto == "VALID":
                begin = end = 0
            elif auto in ("SAME_UPPER", "SAME_LOWER"):  # output size ceil(1 / s) = 1
                total = (k - 1) * d
                begin = total // 2 if auto == "SAME_UPPER" else total - total // 2
                end = total - begin
            elif auto != "NOTSET":
                raise PolicyError(f"{path}: ONNX Conv with auto_pad {auto!r:.20}")
            size = (1 + begin + end - d * (k - 1) - 1) // s + 1
            if size != 1:
                raise PolicyError(
                    f"{path}: ONNX Conv over a 1x1 image gives an output of size {size} along axis {i + 2} "
                    "(nncert reads a Conv whose pads, strides and dilations keep the image 1x1)"
                )
            # Output pixel 0 reads padded positions t d, t < k; the image's pixel is at `begin`.
            taps.append(begin // d if begin % d == 0 and begin // d < k else None)
        W = np.zeros(K.shape[:2]) if None in taps else K[(slice(None), slice(None)) + tuple(taps)].astype(np.float64)
        self._affine(np.ascontiguousarray(W), None)
        self.axis = 1
        if len(others) == 2:
            b = self._bias(others[1], K.shape[0], "Conv")
            self._shift(b, np.zeros_like(b))

    def _scale_pending(self, alpha: float) -> None:
        W, b = cast(_Pending, self.pending)
        n = W.shape[0]
        layer, err = policy_fold.after(
            (W, np.zeros(n) if b is None else b),
            cast(_Error, self.pending_error),
            policy_fold.scale_by(np.full(n, alpha)),
        )
        self._set_pending((layer[0], None if b is None else layer[1]), err, diagonal=self.pending_diagonal)

    def _shift(self, t: np.ndarray, t_err: np.ndarray) -> None:
        """+ t (known to within t_err): the bias of a MatMul layer that has none (exact), else an
        elementwise map folded in."""
        if self.pending is not None and self.pending[1] is None and not self.pending_diagonal and not np.any(t_err):
            W, _ = self.pending
            self._set_pending((W, t.copy()), self.pending_error)
            return
        n = t.shape[0]
        self._elementwise(policy_fold.Affine(np.ones(n), t, 0.0, t_err), "Add")

    def _bias(self, c: np.ndarray, n: int, op: str) -> np.ndarray:
        if c.shape in ((n,), (1, n)):
            return c.reshape(n).astype(np.float64)
        if c.size == 1:
            return np.full(n, float(c.reshape(-1)[0]))
        raise PolicyError(f"{self.path}: ONNX {op} bias has shape {c.shape}, expected ({n},)")

    def finish(self):
        if self.pending is None:
            if not self.layers:
                raise PolicyError(f"{self.path}: the ONNX graph has no layers")
            n = self._need_width("nothing")
            self._set_pending((np.eye(n), np.zeros(n)))  # ends in an activation: an identity output layer
        W, b = self.pending
        self.layers.append((W, np.zeros(W.shape[0]) if b is None else b))
        self.errors.append(self.pending_error)
        return self.layers, self.acts, self.errors
