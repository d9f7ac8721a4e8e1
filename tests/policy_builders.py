"""Policy files of every supported format, built from (W, b) layers for tests.

onnx_bytes: a Gemm / activation chain (or MatMul + Add), built with onnx.helper (no exporter,
so the graph is exactly what the test says). safetensors_bytes: safetensors.numpy.save.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
import torch

ONNX_OPS = {"relu": "Relu", "tanh": "Tanh", "sigmoid": "Sigmoid", "leaky_relu": "LeakyRelu", "identity": "Identity"}


def state_dict(layers, names=None, prefix: str = "") -> OrderedDict:
    """A torch state dict of the layers: Sequential keys 0, 2, 4, ... or the given names."""
    names = names or [str(2 * k) for k in range(len(layers))]
    out = OrderedDict()
    for name, (W, b) in zip(names, layers):
        out[f"{prefix}{name}.weight"] = torch.tensor(W)
        out[f"{prefix}{name}.bias"] = torch.tensor(b)
    return out


def safetensors_bytes(tensors: dict) -> bytes:
    from safetensors.numpy import save

    return save({k: np.ascontiguousarray(v.numpy() if hasattr(v, "numpy") else v) for k, v in tensors.items()})


def onnx_bytes(layers, acts, *, matmul: bool = False, dtype=np.float64, extra_nodes=(), leaky_alpha=None) -> bytes:
    """An ONNX model: input y (N, p) -> Gemm(transB) [-> activation] -> ... -> output u."""
    from onnx import TensorProto, helper, numpy_helper

    elem = TensorProto.DOUBLE if dtype == np.float64 else TensorProto.FLOAT
    nodes, inits = [], []
    cur = "y"
    for k, (W, b) in enumerate(layers):
        Wn, bn = f"W{k}", f"b{k}"
        if matmul:
            inits += [
                numpy_helper.from_array(np.asarray(W.T, dtype=dtype), Wn),
                numpy_helper.from_array(np.asarray(b, dtype=dtype), bn),
            ]
            nodes += [
                helper.make_node("MatMul", [cur, Wn], [f"m{k}"]),
                helper.make_node("Add", [f"m{k}", bn], [f"z{k}"]),
            ]
        else:
            inits += [
                numpy_helper.from_array(np.asarray(W, dtype=dtype), Wn),
                numpy_helper.from_array(np.asarray(b, dtype=dtype), bn),
            ]
            nodes.append(helper.make_node("Gemm", [cur, Wn, bn], [f"z{k}"], transB=1))
        cur = f"z{k}"
        if k < len(acts):
            act = acts[k]
            kw = {"alpha": act.slope} if act.name == "leaky_relu" else {}
            nodes.append(helper.make_node(ONNX_OPS[act.name], [cur], [f"h{k}"], **kw))
            cur = f"h{k}"
    for node in extra_nodes:  # appended nodes: (op_type, kwargs), each taking the current value
        op, kw = node
        nodes.append(helper.make_node(op, [cur], [f"x_{op}"], **kw))
        cur = f"x_{op}"
    nodes.append(helper.make_node("Identity", [cur], ["u"]))
    p, m = layers[0][0].shape[1], layers[-1][0].shape[0]
    graph = helper.make_graph(
        nodes,
        "policy",
        [helper.make_tensor_value_info("y", elem, ["N", p])],
        [helper.make_tensor_value_info("u", elem, ["N", m])],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    return model.SerializeToString()


def tanh_layers(seed: int = 0, carry: float = 50.0):
    """The stabilising Tanh cart-pole network (4 -> 32 -> 1) of the tests, as float32-exact
    float64 layers (so every format, float32 or float64, holds the same numbers)."""
    from conftest import cartpole_gain

    K = cartpole_gain()
    rng = np.random.default_rng(seed)
    W1 = np.vstack([K / carry, rng.normal(size=(31, 4))])
    b1 = np.concatenate([[0.0], 0.1 * rng.normal(size=31)])
    W2 = np.hstack([[[carry]], 1e-3 * rng.normal(size=(1, 31))])
    b2 = np.zeros(1)
    return [
        (np.float32(W1).astype(np.float64), np.float32(b1).astype(np.float64)),
        (np.float32(W2).astype(np.float64), np.float32(b2).astype(np.float64)),
    ]
