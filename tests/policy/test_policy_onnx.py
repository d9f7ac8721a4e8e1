"""ONNX graphs as exporters write them: torch.onnx.export's BatchNormalization, Identity and
MatMul nodes, input normalisation by Sub / Div, Transpose / Reshape / Cast of weights, Reshape
and Flatten of the data, Mul / Add by constants, Gemm's alpha and beta, half-precision weights.
Each is compared with onnx's own reference evaluator (onnx.reference, an independent reading of
the operator definitions) or with torch; anything else is refused by name."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402
from onnx.reference import ReferenceEvaluator  # noqa: E402

from nncert_cli.errors import PolicyError  # noqa: E402
from nncert_cli.policy.network import make_policy  # noqa: E402
from nncert_cli.policy.readers.files import read_policy  # noqa: E402

P, M = 4, 2


def _model(nodes, inits, *, elem=TensorProto.DOUBLE, rank2: bool = True) -> bytes:
    dims = ["N", P] if rank2 else [P]
    graph = helper.make_graph(
        nodes,
        "policy",
        [helper.make_tensor_value_info("y", elem, dims)],
        [helper.make_tensor_value_info("u", elem, ["N", M] if rank2 else [M])],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    return model.SerializeToString()


def _read(tmp_path, raw: bytes, name: str = "p.onnx"):
    (tmp_path / name).write_bytes(raw)
    read = read_policy(tmp_path / name, n_in=P, n_out=M)
    policy = make_policy(
        list(read.layers),
        activation=list(read.activations),
        coefficient_error=read.coefficient_error,
        input_offset=read.input_offset,
    )
    return read, policy


def _reference(raw: bytes, y: np.ndarray, dtype=np.float64) -> np.ndarray:
    return ReferenceEvaluator(onnx.load_model_from_string(raw)).run(None, {"y": y.astype(dtype)})[0]


def _init(name: str, value, dtype=np.float64):
    return numpy_helper.from_array(np.asarray(value, dtype=dtype), name)


RNG = np.random.default_rng(0)
W1, B1 = RNG.normal(size=(6, P)), RNG.normal(size=6)
W2, B2 = RNG.normal(size=(M, 6)), RNG.normal(size=M)
Y = RNG.normal(size=(200, P)) * 3


def test_exporter_patterns_equal_the_reference_evaluator(tmp_path):
    nodes = [
        helper.make_node("Sub", ["y", "mean"], ["c"]),  # input normalisation (y - mean) / std
        helper.make_node("Div", ["c", "std"], ["n"]),
        helper.make_node("Reshape", ["n", "shape"], ["r"]),  # to the same (N, P)
        helper.make_node("Transpose", ["W1t"], ["W1"]),  # a weight stored transposed
        helper.make_node("MatMul", ["r", "W1"], ["m"]),
        helper.make_node("Add", ["m", "b1"], ["z"]),
        helper.make_node("Tanh", ["z"], ["h"]),
        helper.make_node("Mul", ["h", "gain"], ["g"]),  # a constant gain after the activation
        helper.make_node("Flatten", ["g"], ["f"], axis=1),
        helper.make_node("Gemm", ["f", "W2", "b2"], ["v"], transB=1, alpha=0.5, beta=3.0),
        helper.make_node("Sub", ["offset", "v"], ["u"]),  # c - x
    ]
    inits = [
        _init("mean", RNG.normal(size=P)),
        _init("std", RNG.uniform(0.3, 3, size=P)),
        _init("shape", [-1, P], np.int64),
        _init("W1t", W1),  # (out, in): the Transpose gives MatMul's (in, out) layout
        _init("b1", B1),
        _init("gain", RNG.uniform(0.5, 2, size=6)),
        _init("W2", W2),
        _init("b2", B2),
        _init("offset", 0.7),
    ]
    raw = _model(nodes, inits)
    read, policy = _read(tmp_path, raw)
    # Sub, Div, Reshape fold into the MatMul layer; Mul, Flatten, alpha, beta and c - x into the Gemm.
    assert len(read.layers) == 2 and [a.name for a in read.activations] == ["tanh"]
    assert read.coefficient_error is not None  # Div, alpha and beta round: their error is carried
    # Both evaluate in float64, in a different association: a few ulps of values of order 10.
    np.testing.assert_allclose(policy(Y), _reference(raw, Y), rtol=0, atol=1e-12)
    errors = policy.float_error(np.abs(Y))
    assert np.all(np.abs(policy(Y) - _reference(raw, Y)) <= 2 * errors + 1e-300)


def test_torch_export_with_batchnorm_identity_weights_and_bias_free_layer(tmp_path):
    torch.manual_seed(0)
    model = torch.nn.Sequential(
        torch.nn.BatchNorm1d(P), torch.nn.Linear(P, 8), torch.nn.Tanh(), torch.nn.Linear(8, M, bias=False)
    )
    bn = model[0]
    bn.running_mean.uniform_(-1, 1)
    bn.running_var.uniform_(0.2, 2)
    bn.weight.data.uniform_(0.5, 1.5)
    bn.bias.data.uniform_(-0.5, 0.5)
    model.eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, (torch.zeros(2, P),), tmp_path / "t.onnx", dynamo=False)
    ops = [n.op_type for n in onnx.load(tmp_path / "t.onnx").graph.node]
    assert "BatchNormalization" in ops and "MatMul" in ops  # what the exporter writes
    read = read_policy(tmp_path / "t.onnx", n_in=P, n_out=M)
    policy = make_policy(list(read.layers), activation=list(read.activations), coefficient_error=read.coefficient_error)
    with torch.no_grad():
        expected = model.double()(torch.tensor(Y)).numpy()
    # The same float32 weights in float64; ONNX stores eps as a float32 (1e-5 becomes
    # 9.99999975e-06), 2.5e-13 relative to var + eps: far below the tolerance.
    np.testing.assert_allclose(policy(Y), expected, rtol=0, atol=1e-10)


@pytest.mark.parametrize("kind", [TensorProto.FLOAT16, TensorProto.BFLOAT16])
def test_half_precision_initializers_are_read_exactly(tmp_path, kind):
    W = RNG.normal(size=(M, P)).astype(np.float32)
    if kind == TensorProto.FLOAT16:
        tensor = numpy_helper.from_array(W.astype(np.float16), "W")
        exact = W.astype(np.float16).astype(np.float64)
    else:  # bfloat16: the top 16 bits of each float32 (helper rounds to nearest on the way in)
        tensor = helper.make_tensor("W", TensorProto.BFLOAT16, W.shape, W.ravel().tolist())
        bits = np.asarray(tensor.int32_data, dtype=np.uint32) << 16
        exact = bits.view(np.float32).astype(np.float64).reshape(W.shape)
        assert not np.array_equal(exact, W.astype(np.float64))  # the rounding happened: a real test
    nodes = [
        helper.make_node("Cast", ["W"], ["Wf"], to=TensorProto.FLOAT),
        helper.make_node("Gemm", ["y", "Wf"], ["u"], transB=1),
    ]
    raw = _model(nodes, [tensor], elem=TensorProto.FLOAT)
    read, _ = _read(tmp_path, raw)
    assert np.array_equal(read.layers[0][0], exact)


def test_batchnormalization_node_equals_the_reference(tmp_path):
    stats = [RNG.uniform(0.5, 1.5, size=6), RNG.normal(size=6), RNG.normal(size=6), RNG.uniform(0.1, 2, size=6)]
    nodes = [
        helper.make_node("Gemm", ["y", "W1", "b1"], ["z"], transB=1),
        helper.make_node("BatchNormalization", ["z", "s", "b", "m", "v"], ["n"], epsilon=1e-3),
        helper.make_node("Relu", ["n"], ["h"]),
        helper.make_node("Gemm", ["h", "W2", "b2"], ["u"], transB=1),
    ]
    inits = [_init("W1", W1), _init("b1", B1), _init("W2", W2), _init("b2", B2)]
    inits += [_init(n, v) for n, v in zip("sbmv", stats)]
    raw = _model(nodes, inits)
    _, policy = _read(tmp_path, raw)
    np.testing.assert_allclose(policy(Y), _reference(raw, Y), rtol=0, atol=1e-12)


def test_rank_one_graph_with_reshape(tmp_path):
    nodes = [
        helper.make_node("Reshape", ["y", "shape"], ["r"]),
        helper.make_node("MatMul", ["r", "W"], ["m"]),
        helper.make_node("Add", ["m", "b"], ["u"]),
    ]
    raw = _model(nodes, [_init("shape", [P], np.int64), _init("W", W2[:, :P].T), _init("b", B2)], rank2=False)
    _, policy = _read(tmp_path, raw)
    np.testing.assert_allclose(policy(Y[0]), _reference(raw, Y[0]), rtol=0, atol=1e-13)


def _refused(tmp_path, nodes, inits, match: str):
    (tmp_path / "r.onnx").write_bytes(_model(nodes, inits))
    with pytest.raises(PolicyError, match=match):
        read_policy(tmp_path / "r.onnx", n_in=P, n_out=M)


def test_refusals_name_what_is_not_read(tmp_path):
    gemm = helper.make_node("Gemm", ["x", "W", "b"], ["u"], transB=1)
    weights = [_init("W", W2[:, :P]), _init("b", B2)]
    _refused(
        tmp_path,
        [helper.make_node("Div", ["c", "y"], ["x"]), gemm],
        [_init("c", 2.0), *weights],
        "ONNX Div of a constant by the data is not affine",
    )
    _refused(
        tmp_path,
        [helper.make_node("Reshape", ["y", "shape"], ["x"]), gemm],
        [_init("shape", [2, -1], np.int64), *weights],
        r"ONNX Reshape to \[2, 2\] gives shape 2x2 from 1x4 \(nncert reads shape nodes that keep one vector of 4",
    )
    _refused(
        tmp_path,
        [helper.make_node("Div", ["y", "c"], ["x"]), gemm],
        [_init("c", [1.0, 0.0, 1.0, 1.0]), *weights],
        "ONNX Div by a constant that is zero",
    )
    _refused(
        tmp_path,
        [helper.make_node("Mul", ["y", "c"], ["x"]), gemm],
        [_init("c", [1.0, 2.0]), *weights],
        r"ONNX Mul by a constant of shape \(2,\), expected a scalar or \(4,\)",
    )
    _refused(
        tmp_path,
        [helper.make_node("BatchNormalization", ["y", "s", "b", "m", "v"], ["x"], training_mode=1), gemm],
        [_init(n, np.ones(P)) for n in "sbmv"] + weights,
        "ONNX BatchNormalization in training mode",
    )
    _refused(
        tmp_path,
        [helper.make_node("Mul", ["y", "y"], ["x"]), gemm],
        weights,
        r"not a single chain \(at a Mul node\)",  # y * y: not affine
    )
    _refused(
        tmp_path,
        [helper.make_node("Neg", ["W0"], ["W"]), gemm],
        [_init("W0", W2[:, :P]), _init("b", B2)],
        "ONNX operator Neg is not supported",
    )


def _random_graph(rng) -> bytes:
    """A random chain of the operators nncert reads, with random constants and attributes."""
    ops = ["Gemm", "MatMul", "Add", "Sub", "Mul", "Div", "BatchNormalization", "Relu", "Tanh", "Sigmoid",
           "LeakyRelu", "Reshape", "Flatten", "Identity"]  # fmt: skip
    nodes, inits, cur, width = [], [], "y", P
    for k in range(int(rng.integers(1, 7))):
        op, out, name = ops[int(rng.integers(len(ops)))], f"v{k}", f"c{k}"
        if op == "Gemm":
            n, tb = int(rng.choice([3, 5])), int(rng.integers(2))
            W = rng.normal(size=(n, width))
            inits += [_init(name, W if tb else W.T), _init(name + "b", rng.normal(size=n))]
            alpha, beta = float(rng.choice([1.0, 0.3])), float(rng.choice([1.0, 1.7]))
            nodes.append(helper.make_node("Gemm", [cur, name, name + "b"], [out], transB=tb, alpha=alpha, beta=beta))
            width = n
        elif op == "MatMul":
            n = int(rng.choice([3, 5]))
            inits.append(_init(name, rng.normal(size=(width, n))))
            nodes.append(helper.make_node(op, [cur, name], [out]))
            width = n
        elif op == "BatchNormalization":
            names = [f"{name}_{j}" for j in range(4)]
            stats = [rng.normal(size=width) for _ in range(3)] + [np.abs(rng.normal(size=width)) + 0.1]
            inits += [_init(nm, v) for nm, v in zip(names, stats)]
            eps = float(rng.choice([1e-5, 1e-3]))
            nodes.append(helper.make_node(op, [cur, *names], [out], epsilon=eps))
        elif op in ("Add", "Sub", "Mul", "Div"):
            c = rng.normal(size=int(rng.choice([1, width]))) if rng.random() < 0.7 else np.array(rng.normal())
            inits.append(_init(name, c))
            nodes.append(helper.make_node(op, [cur, name] if rng.random() < 0.7 else [name, cur], [out]))
        elif op == "Reshape":
            inits.append(_init(name, [-1, width], np.int64))
            nodes.append(helper.make_node(op, [cur, name], [out]))
        else:
            kw = {"alpha": 0.1} if op == "LeakyRelu" else {}
            nodes.append(helper.make_node(op, [cur], [out], **kw))
        cur = out
    nodes.append(helper.make_node("Identity", [cur], ["u"]))
    graph = helper.make_graph(
        nodes,
        "p",
        [helper.make_tensor_value_info("y", TensorProto.DOUBLE, ["N", P])],
        [helper.make_tensor_value_info("u", TensorProto.DOUBLE, ["N", None])],
        initializer=inits,
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()


def test_random_graphs_equal_the_reference_evaluator_or_are_refused(tmp_path):
    # Differential: every graph nncert accepts computes what onnx.reference computes, within
    # twice the float-error bound (plus 1e-12 relative for the evaluator's own rounding).
    # Refused ones (c / x, a Div by 0) must be PolicyErrors. (3000 graphs: 0 mismatches.)
    rng = np.random.default_rng(1)
    compared = 0
    for trial in range(150):
        raw = _random_graph(rng)
        (tmp_path / "f.onnx").write_bytes(raw)
        try:
            read = read_policy(tmp_path / "f.onnx", n_in=P, n_out=_out_width(raw))
        except PolicyError:
            continue
        policy = make_policy(
            list(read.layers),
            activation=list(read.activations),
            coefficient_error=read.coefficient_error,
            input_offset=read.input_offset,
        )
        y = rng.normal(size=(20, P)) * 2
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ref = _reference(raw, y)
        bound = 2 * policy.float_error(np.abs(y)) + 1e-12 * np.abs(ref) + 1e-300
        assert np.all(np.abs(policy(y) - ref) <= bound), trial
        compared += 1
    assert compared >= 100


def _out_width(raw: bytes) -> int:
    """The output width by running the reference once (the graph's output shape is unnamed)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return int(_reference(raw, np.zeros((1, P))).shape[-1])
