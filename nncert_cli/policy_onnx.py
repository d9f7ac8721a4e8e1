"""ONNX policies (.onnx): a chain of affine layers and activations, read with the onnx package.

The graph is parsed as data (protobuf), never run: no ONNX runtime is needed. Accepted nodes,
in one chain from the single graph input to the single graph output:

  Gemm (transA = 0; alpha, beta, transB folded in), MatMul followed by an optional Add of a
  constant bias, Relu, Tanh, Sigmoid, LeakyRelu (its alpha, 0.01 when absent as the ONNX
  operator defines), Flatten (on a batch of vectors: the identity), Identity, and Constant
  nodes holding weights. Two affine layers in a row are kept as two layers with an identity
  activation between (exact); two activations in a row get an identity layer between them.

Anything else (another operator, another domain, an attribute nncert does not read, a branch,
external tensor data, a tensor too large for a policy) is refused with a one-line reason.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nncert_cli.activations import Activation
from nncert_cli.errors import PolicyError
from nncert_cli.policy_file import PolicyFile

MAX_BYTES = 256 * 2**20  # a policy network is kilobytes to megabytes
MAX_ELEMENTS = 2**25  # per tensor
_ACTIVATIONS = {"Relu": "relu", "Tanh": "tanh", "Sigmoid": "sigmoid", "LeakyRelu": "leaky_relu"}
_ATTRIBUTES = {
    "Gemm": {"alpha", "beta", "transA", "transB"},
    "MatMul": set(),
    "Add": set(),
    "Relu": set(),
    "Tanh": set(),
    "Sigmoid": set(),
    "LeakyRelu": {"alpha"},
    "Flatten": {"axis"},
    "Identity": set(),
    "Constant": {"value"},
}
SUPPORTED = "Gemm, MatMul, Add, Relu, Tanh, Sigmoid, LeakyRelu, Flatten, Identity"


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
        model = onnx.load_model(str(path), load_external_data=False)
    except Exception as exc:  # protobuf's DecodeError and onnx's own errors share no base class
        raise PolicyError(f"{path}: not a readable ONNX model ({type(exc).__name__})") from None
    graph = model.graph
    consts: dict[str, np.ndarray] = {}
    for tensor in graph.initializer:
        consts[tensor.name] = _array(path, tensor, numpy_helper)
    inputs = [i for i in graph.input if i.name not in consts]
    if len(inputs) != 1 or len(graph.output) != 1:
        raise PolicyError(
            f"{path}: the ONNX graph has {len(inputs)} inputs and {len(graph.output)} outputs, expected one of each"
        )
    rank = len(inputs[0].type.tensor_type.shape.dim)
    if rank not in (1, 2):
        raise PolicyError(f"{path}: the ONNX input has rank {rank}, expected a vector or a batch of vectors")
    chain = _Chain(path)
    last = inputs[0].type.tensor_type.shape.dim[-1] if rank else None
    chain.width = int(last.dim_value) if last is not None and last.dim_value > 0 else None
    current = inputs[0].name
    for node in graph.node:
        op = node.op_type
        if node.domain not in ("", "ai.onnx") or op not in _ATTRIBUTES:
            name = f"{node.domain}.{op}" if node.domain not in ("", "ai.onnx") else op
            raise PolicyError(f"{path}: ONNX operator {name} is not supported (nncert reads {SUPPORTED})")
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        unknown = sorted(set(attrs) - _ATTRIBUTES[op])
        if unknown:
            raise PolicyError(f"{path}: ONNX {op} node with attribute {unknown[0]!r}, which nncert does not read")
        if op == "Constant":
            if "value" not in attrs or len(node.output) != 1:
                raise PolicyError(f"{path}: ONNX Constant node without a tensor value")
            consts[node.output[0]] = _array(path, attrs["value"], numpy_helper)
            continue
        data = [i for i in node.input if i and i not in consts]
        if data != [current] or len(node.output) != 1:
            raise PolicyError(f"{path}: the ONNX graph is not a single chain (at a {op} node)")
        others = [consts[i] for i in node.input if i and i in consts]
        chain.apply(op, node.input, current, others, attrs, rank)
        current = node.output[0]
    if current != graph.output[0].name:
        raise PolicyError(f"{path}: the ONNX graph output is not the end of its chain of nodes")
    layers, acts = chain.finish()
    return PolicyFile(tuple(layers), tuple(acts), None, "ONNX model")


def _array(path: Path, tensor, numpy_helper) -> np.ndarray:
    """An initializer or Constant as float64, its size and storage checked before conversion."""
    from onnx import TensorProto

    name = tensor.name or "constant"
    if tensor.data_location == TensorProto.EXTERNAL or tensor.external_data:
        raise PolicyError(f"{path}: ONNX tensor {name!r:.60} is stored in an external file (not read)")
    kinds = {TensorProto.FLOAT: 4, TensorProto.DOUBLE: 8, TensorProto.FLOAT16: 2}
    if tensor.data_type not in kinds:
        kind = TensorProto.DataType.Name(tensor.data_type) if tensor.data_type in TensorProto.DataType.values() else "?"
        raise PolicyError(f"{path}: ONNX tensor {name!r:.60} has type {kind}, expected FLOAT, DOUBLE or FLOAT16")
    dims = list(tensor.dims)
    count = 1
    for d in dims:
        if d < 0:
            raise PolicyError(f"{path}: ONNX tensor {name!r:.60} has a negative dimension")
        count *= d
    if count > MAX_ELEMENTS:
        raise PolicyError(f"{path}: ONNX tensor {name!r:.60} claims {count} elements, more than a policy has")
    if tensor.raw_data:
        have, need = len(tensor.raw_data), count * kinds[tensor.data_type]
    else:
        field = {TensorProto.FLOAT: tensor.float_data, TensorProto.DOUBLE: tensor.double_data}.get(
            tensor.data_type, tensor.int32_data
        )  # FLOAT16 values are stored one per int32
        have, need = len(field), count
    if have != need:
        raise PolicyError(
            f"{path}: ONNX tensor {name!r:.60} holds {have} values or bytes, its shape {dims} needs {need}"
        )
    try:
        values = numpy_helper.to_array(tensor).astype(np.float64)
    except Exception as exc:
        raise PolicyError(f"{path}: ONNX tensor {name!r:.60} cannot be read ({type(exc).__name__})") from None
    if not np.all(np.isfinite(values)):
        raise PolicyError(f"{path}: ONNX tensor {name!r:.60} has NaN or infinite entries")
    return values


class _Chain:
    """Affine layers and activations gathered node by node."""

    def __init__(self, path: Path):
        self.path = path
        self.layers: list[tuple[np.ndarray, np.ndarray]] = []
        self.acts: list[Activation] = []
        self.pending: tuple[np.ndarray, np.ndarray | None] | None = None  # (W, b) not yet closed
        self.width: int | None = None  # size of the current value, when known

    def _close(self, act: Activation) -> None:
        if self.pending is None:  # an activation with no layer before it: an identity layer
            n = self._need_width("an activation")
            self.pending = (np.eye(n), np.zeros(n))
        W, b = self.pending
        self.layers.append((W, np.zeros(W.shape[0]) if b is None else b))
        self.acts.append(act)
        self.pending = None

    def _need_width(self, what: str) -> int:
        if self.width is None:
            raise PolicyError(f"{self.path}: the ONNX graph starts with {what}; its input size is not known")
        return self.width

    def _affine(self, W: np.ndarray, b: np.ndarray | None) -> None:
        if self.pending is not None:  # two affine layers in a row: identity activation between
            self._close(Activation("identity"))
        if self.width is not None and W.shape[1] != self.width:
            raise PolicyError(
                f"{self.path}: an ONNX layer takes {W.shape[1]} inputs but the one before gives {self.width}"
            )
        self.pending = (W, b)
        self.width = W.shape[0]

    def apply(self, op: str, names, current: str, others: list[np.ndarray], attrs: dict, rank: int) -> None:
        path = self.path
        if op in ("Identity",):
            return
        if op == "Flatten":
            if attrs.get("axis", 1) != 1 or rank != 2:
                raise PolicyError(f"{path}: ONNX Flatten is read only on a batch of vectors with axis 1")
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
            if attrs.get("transA", 0) != 0:
                raise PolicyError(f"{path}: ONNX Gemm with transA = 1 is not a layer on a batch of vectors")
            if names[0] != current or len(others) not in (1, 2):
                raise PolicyError(f"{path}: ONNX Gemm must take the data first and constant weights")
            B = others[0]
            if B.ndim != 2:
                raise PolicyError(f"{path}: ONNX Gemm weight has shape {B.shape}, expected 2-D")
            Bp = B.T if attrs.get("transB", 0) else B  # (in, out)
            W = float(attrs.get("alpha", 1.0)) * Bp.T
            b = None
            if len(others) == 2:
                b = self._bias(others[1], W.shape[0], "Gemm") * float(attrs.get("beta", 1.0))
            self._affine(np.ascontiguousarray(W), b)
            return
        if op == "MatMul":
            if names[0] != current or len(others) != 1 or others[0].ndim != 2:
                raise PolicyError(f"{path}: ONNX MatMul must multiply the data by a constant 2-D weight on the right")
            self._affine(np.ascontiguousarray(others[0].T), None)
            return
        if op == "Add":
            if self.pending is None or self.pending[1] is not None or len(others) != 1:
                raise PolicyError(f"{path}: ONNX Add is read only as the bias of a MatMul layer")
            W, _ = self.pending
            self.pending = (W, self._bias(others[0], W.shape[0], "Add"))
            return
        raise PolicyError(f"{path}: ONNX operator {op} is not supported (nncert reads {SUPPORTED})")  # unreachable

    def _bias(self, c: np.ndarray, n: int, op: str) -> np.ndarray:
        if c.shape in ((n,), (1, n)):
            return c.reshape(n).copy()
        if c.size == 1:
            return np.full(n, float(c.reshape(-1)[0]))
        raise PolicyError(f"{self.path}: ONNX {op} bias has shape {c.shape}, expected ({n},)")

    def finish(self):
        if self.pending is None:
            if not self.layers:
                raise PolicyError(f"{self.path}: the ONNX graph has no layers")
            n = self._need_width("nothing")
            self.pending = (np.eye(n), np.zeros(n))  # ends in an activation: an identity output layer
        W, b = self.pending
        self.layers.append((W, np.zeros(W.shape[0]) if b is None else b))
        return self.layers, self.acts
