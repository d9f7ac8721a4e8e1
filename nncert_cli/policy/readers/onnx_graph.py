"""ONNX policies (.onnx): a chain of affine layers and activations, read with the onnx package.

The graph is parsed as data (protobuf), never run: no ONNX runtime is needed. Accepted nodes,
in one chain from the single graph input to the single graph output:

  Gemm (transA = 0; alpha, beta, transB folded in), MatMul followed by an optional Add of a
  constant bias, Relu, Tanh, Sigmoid, LeakyRelu (its alpha, 0.01 when absent as the ONNX
  operator defines), Flatten and Reshape that keep the vector (on a batch of vectors: the
  identity), Identity, and Constant nodes holding weights;
  Add, Sub, Mul and Div of the data by a constant (a scalar or one value per element), and
  BatchNormalization (inference mode: its epsilon attribute, its four constant inputs): an
  elementwise affine map, folded into the layer before it or after it (policy_fold: the
  rounding of a fold is bounded, never ignored);
  Identity, Transpose, Reshape and Cast of constants only (an exporter's weight preparation),
  evaluated here.
Two matrix layers in a row are kept as two layers with an identity activation between (exact);
two activations in a row get an identity layer between them.

Anything else (another operator, another domain, an attribute nncert does not read, a branch,
a constant divided by the data, external tensor data, a tensor too large for a policy) is
refused with a one-line reason naming it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nncert_cli.errors import PolicyError
from nncert_cli.policy import folds as policy_fold
from nncert_cli.policy.activations import Activation
from nncert_cli.policy.readers.contents import PolicyFile

MAX_BYTES = 256 * 2**20  # a policy network is kilobytes to megabytes
MAX_ELEMENTS = 2**25  # per tensor
_ACTIVATIONS = {"Relu": "relu", "Tanh": "tanh", "Sigmoid": "sigmoid", "LeakyRelu": "leaky_relu"}
_ATTRIBUTES = {
    "Gemm": {"alpha", "beta", "transA", "transB"},
    "MatMul": set(),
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
    "Transpose": {"perm"},
    "Cast": {"to", "saturate"},
    "Identity": set(),
    "Constant": {"value"},
}
_CONSTANT_ONLY = {"Transpose", "Cast"}  # read on constants (weights), refused on the data
SUPPORTED = (
    "Gemm, MatMul, Add, Sub, Mul, Div, BatchNormalization, Relu, Tanh, Sigmoid, LeakyRelu, Flatten, Reshape, "
    "Identity; Transpose and Cast of constants"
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
        if not data and node.input and len(node.output) == 1:  # weight preparation: evaluated here
            inputs = [consts[i] for i in node.input if i]
            if op not in ("Identity", "Reshape"):
                _no_integers(path, op, inputs)
            consts[node.output[0]] = _fold_constant(path, op, inputs, attrs)
            continue
        if data != [current] or len(node.output) != 1:
            raise PolicyError(f"{path}: the ONNX graph is not a single chain (at a {op} node)")
        if op in _CONSTANT_ONLY:
            raise PolicyError(f"{path}: ONNX {op} of the data is not supported (nncert reads it on constant weights)")
        others = [consts[i] for i in node.input if i and i in consts]
        _no_integers(path, op, others)
        chain.apply(op, node.input, current, others, attrs, rank)
        current = node.output[0]
    if current != graph.output[0].name:
        raise PolicyError(f"{path}: the ONNX graph output is not the end of its chain of nodes")
    layers, acts, errors = chain.finish()
    coef = None if all(r == 0 and not np.any(e) for r, e in errors) else tuple(errors)
    return PolicyFile(tuple(layers), tuple(acts), None, "ONNX model", coefficient_error=coef)


def _no_integers(path: Path, op: str, values: list[np.ndarray]) -> None:
    """Integer tensors are read only as a Reshape's shape."""
    for k, v in enumerate(values):
        if v.dtype.kind == "i" and not (op == "Reshape" and k == len(values) - 1):
            raise PolicyError(
                f"{path}: ONNX {op} has an input of type INT64, expected FLOAT, DOUBLE, FLOAT16 or BFLOAT16 "
                "(integers are read only as a Reshape's shape)"
            )
        if op == "Reshape" and k == len(values) - 1 and v.dtype.kind != "i":
            raise PolicyError(f"{path}: ONNX Reshape with a shape that is not INT64")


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
    if op == "Cast" and len(inputs) == 1:
        kinds = {TensorProto.FLOAT: np.float32, TensorProto.DOUBLE: np.float64, TensorProto.FLOAT16: np.float16}
        to = attrs.get("to")
        if to not in kinds:
            raise PolicyError(f"{path}: ONNX Cast of a constant to type {to}, expected FLOAT, DOUBLE or FLOAT16")
        return inputs[0].astype(kinds[to]).astype(np.float64)  # IEEE round to nearest, as ONNX casts
    raise PolicyError(
        f"{path}: ONNX {op} of constants is not supported (nncert evaluates Identity, Transpose, Reshape, Cast)"
    )


def _array(path: Path, tensor, numpy_helper) -> np.ndarray:
    """An initializer or Constant as float64, its size and storage checked before conversion."""
    from onnx import TensorProto

    name = tensor.name or "constant"
    if tensor.data_location == TensorProto.EXTERNAL or tensor.external_data:
        raise PolicyError(f"{path}: ONNX tensor {name!r:.60} is stored in an external file (not read)")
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


class _Chain:
    """Affine layers and activations gathered node by node.

    `pending` is the affine layer not yet closed by an activation: (W, b or None), its
    coefficient error (policy_fold), and whether it is diagonal (built from elementwise nodes
    only, so that a Gemm / MatMul after it can absorb it).
    """

    def __init__(self, path: Path):
        self.path = path
        self.layers: list[tuple[np.ndarray, np.ndarray]] = []
        self.acts: list[Activation] = []
        self.errors: list[tuple[float, np.ndarray]] = []
        self.pending: tuple[np.ndarray, np.ndarray | None] | None = None  # (W, b) not yet closed
        self.pending_error: tuple[float, np.ndarray] | None = None
        self.pending_diagonal = False
        self.width: int | None = None  # size of the current value, when known

    def _close(self, act: Activation) -> None:
        if self.pending is None:  # an activation with no layer before it: an identity layer
            n = self._need_width("an activation")
            self._set_pending((np.eye(n), np.zeros(n)))
        W, b = self.pending
        self.layers.append((W, np.zeros(W.shape[0]) if b is None else b))
        self.errors.append(self.pending_error)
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

    def _affine(self, W: np.ndarray, b: np.ndarray | None) -> None:
        if self.width is not None and W.shape[1] != self.width:
            raise PolicyError(
                f"{self.path}: an ONNX layer takes {W.shape[1]} inputs but the one before gives {self.width}"
            )
        if self.pending is not None and self.pending_diagonal:
            # x -> s x + t from elementwise nodes, then this layer: W (s x + t) + b, folded.
            (D, t), (rel, bias) = self.pending, self.pending_error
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
        layer, err = policy_fold.after((W, b), self.pending_error, aff)
        self._set_pending(layer, err, diagonal=self.pending_diagonal)

    def _constant_vector(self, c: np.ndarray, op: str) -> np.ndarray:
        n = self._need_width(f"an elementwise {op}")
        if c.size == 1:
            return np.full(n, float(c.reshape(-1)[0]))
        if c.shape in ((n,), (1, n)):
            return c.reshape(n).copy()
        raise PolicyError(f"{self.path}: ONNX {op} by a constant of shape {c.shape}, expected a scalar or ({n},)")

    def apply(self, op: str, names, current: str, others: list[np.ndarray], attrs: dict, rank: int) -> None:
        path = self.path
        if op in ("Identity",):
            return
        if op == "Flatten":
            if attrs.get("axis", 1) != 1 or rank != 2:
                raise PolicyError(f"{path}: ONNX Flatten is read only on a batch of vectors with axis 1")
            return
        if op == "Reshape":
            self._reshape(others, attrs, rank)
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
            alpha, beta = float(attrs.get("alpha", 1.0)), float(attrs.get("beta", 1.0))
            self._affine(np.ascontiguousarray(Bp.T), None)
            if alpha != 1.0:  # alpha (A B) + beta C: the product scaled, then the bias
                self._scale_pending(alpha)
            if len(others) == 2:
                C = self._bias(others[1], Bp.shape[1], "Gemm")
                t = C if beta == 1.0 else beta * C
                self._shift(t, np.zeros_like(t) if beta == 1.0 else 2.0 * policy_fold.U * np.abs(t))
            return
        if op == "MatMul":
            if names[0] != current or len(others) != 1 or others[0].ndim != 2:
                raise PolicyError(f"{path}: ONNX MatMul must multiply the data by a constant 2-D weight on the right")
            self._affine(np.ascontiguousarray(others[0].T), None)
            return
        if op == "BatchNormalization":
            if attrs.get("training_mode", 0) != 0:
                raise PolicyError(f"{path}: ONNX BatchNormalization in training mode (its output depends on the batch)")
            if len(others) != 4 or names[0] != current:
                raise PolicyError(f"{path}: ONNX BatchNormalization needs the data and constant scale, B, mean and var")
            scale, bias, mean, var = (self._constant_vector(c, "BatchNormalization") for c in others)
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
            c = self._constant_vector(others[0], op)
            data_first = names[0] == current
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
        raise PolicyError(f"{path}: ONNX operator {op} is not supported (nncert reads {SUPPORTED})")  # unreachable

    def _scale_pending(self, alpha: float) -> None:
        W, b = self.pending
        n = W.shape[0]
        layer, err = policy_fold.after(
            (W, np.zeros(n) if b is None else b), self.pending_error, policy_fold.scale_by(np.full(n, alpha))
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

    def _reshape(self, others: list[np.ndarray], attrs: dict, rank: int) -> None:
        """A Reshape that keeps one vector per batch row (or the vector itself): the identity."""
        n = self._need_width("a Reshape")
        if len(others) != 1:
            raise PolicyError(f"{self.path}: ONNX Reshape needs a constant shape")
        shape = [int(d) for d in others[0].reshape(-1)]
        keeps = shape in ([n], [-1]) if rank == 1 else (len(shape) == 2 and shape[1] == n and shape[0] in (-1, 0, 1))
        if attrs.get("allowzero", 0) and 0 in shape:
            keeps = False
        if not keeps:
            raise PolicyError(
                f"{self.path}: ONNX Reshape to shape {shape} (nncert reads a Reshape that keeps each vector of {n})"
            )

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
            self._set_pending((np.eye(n), np.zeros(n)))  # ends in an activation: an identity output layer
        W, b = self.pending
        self.layers.append((W, np.zeros(W.shape[0]) if b is None else b))
        self.errors.append(self.pending_error)
        return self.layers, self.acts, self.errors
