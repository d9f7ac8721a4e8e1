"""ONNX files as exporters write them, built here (nothing downloaded): torch's legacy and
dynamo exporters, side files of external data, and MATLAB-style graphs (a 1x1x1xn input,
initializers also listed as graph inputs, a mean subtracted, Gemm with transB, 1x1 Conv layers
standing for Linear ones). Each is compared with onnx's reference evaluator on random inputs,
and each certifies byte-identically (`certify --json`) to the same network as a state dict."""

from __future__ import annotations

import json
import warnings
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import relu_policy, write_case

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402
from onnx.reference import ReferenceEvaluator  # noqa: E402

from nncert_cli.errors import PolicyError  # noqa: E402
from nncert_cli.policy.network import make_policy  # noqa: E402
from nncert_cli.policy.readers.files import read_policy  # noqa: E402

P, M, H = 4, 1, 8  # the conftest case: 4 measurements, 1 control, 8 hidden neurons
SD = relu_policy()  # a ReLU network that certifies on the conftest case
W1, B1, W2, B2 = (SD[k].numpy() for k in ("0.weight", "0.bias", "2.weight", "2.bias"))
MEAN = np.array([1e-3, -2e-3, 5e-4, 1e-3])  # small: the shifted loop still certifies


def _init(name: str, value, dtype=np.float64):
    return numpy_helper.from_array(np.asarray(value, dtype=dtype), name)


def _save(path: Path, nodes, inits, shape, *, opset: int = 13, inputs_too: bool = False, elem=TensorProto.DOUBLE):
    """A model y (shape) -> u; inputs_too: every initializer also listed as a graph input (opsets < 9)."""
    inputs = [helper.make_tensor_value_info("y", elem, shape)]
    if inputs_too:
        inputs += [helper.make_tensor_value_info(t.name, t.data_type, list(t.dims)) for t in inits]
    graph = helper.make_graph(nodes, "policy", inputs, [helper.make_tensor_value_info("u", elem, None)], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    model.ir_version = 7
    onnx.save(model, path)
    return path


def matlab_gemm(path: Path) -> Path:
    """MATLAB's exportONNXNetwork of featureInputLayer('Normalization', 'zerocenter'), two
    fullyConnectedLayers: input 1x1x1x4, initializers as inputs, Sub of the mean, Flatten, Gemm transB."""
    nodes = [
        helper.make_node("Sub", ["y", "mean"], ["centred"]),
        helper.make_node("Flatten", ["centred"], ["flat"], axis=1),
        helper.make_node("Gemm", ["flat", "fc1_W", "fc1_B"], ["fc1"], transB=1),
        helper.make_node("Relu", ["fc1"], ["relu1"]),
        helper.make_node("Gemm", ["relu1", "fc2_W", "fc2_B"], ["u"], transB=1, alpha=1.0, beta=1.0),
    ]
    inits = [_init("mean", MEAN.reshape(1, 1, 1, P)), _init("fc1_W", W1), _init("fc1_B", B1)]
    inits += [_init("fc2_W", W2), _init("fc2_B", B2)]
    return _save(path, nodes, inits, [1, 1, 1, P], opset=8, inputs_too=True)


def matlab_opset6(path: Path, *, axis: bool = False) -> Path:
    """MATLAB's older converter (opset 6, as ARCH-COMP's ACC controller was exported): the legacy
    `broadcast` attribute on Sub and Gemm, the 1x1x1x4 input fed to Gemm unflattened; axis: the
    mean as a (1, 4) constant placed by the legacy `axis` (2) rather than by trailing axes."""
    mean = MEAN.reshape(1, P) if axis else MEAN.reshape(1, 1, 1, P)
    nodes = [
        helper.make_node("Sub", ["y", "mean"], ["centred"], broadcast=1, **({"axis": 2} if axis else {})),
        helper.make_node("Gemm", ["centred", "fc1_W", "fc1_B"], ["fc1"], transB=1, broadcast=1, alpha=1.0, beta=1.0),
        helper.make_node("Relu", ["fc1"], ["relu1"]),
        helper.make_node("Gemm", ["relu1", "fc2_W", "fc2_B"], ["u"], transB=1, broadcast=1),
    ]
    inits = [_init("mean", mean), _init("fc1_W", W1), _init("fc1_B", B1)]
    inits += [_init("fc2_W", W2), _init("fc2_B", B2)]
    return _save(path, nodes, inits, [1, 1, 1, P], opset=6, inputs_too=True)


def matlab_conv(path: Path) -> Path:
    """The same network with 1x1 Conv layers on an N x 4 x 1 x 1 image (an imageInputLayer of
    size 1x1x4), a mean of shape 1 x 4 x 1 x 1 subtracted, the 8 x 1 x 1 output squeezed."""
    nodes = [
        helper.make_node("Sub", ["y", "mean"], ["centred"]),
        helper.make_node("Conv", ["centred", "c1_W", "c1_B"], ["c1"], kernel_shape=[1, 1], pads=[0, 0, 0, 0]),
        helper.make_node("Relu", ["c1"], ["r1"]),
        helper.make_node("Conv", ["r1", "c2_W", "c2_B"], ["c2"], kernel_shape=[1, 1], strides=[1, 1]),
        helper.make_node("Squeeze", ["c2", "axes"], ["u"]),
    ]
    inits = [_init("mean", MEAN.reshape(1, P, 1, 1)), _init("c1_W", W1.reshape(H, P, 1, 1)), _init("c1_B", B1)]
    inits += [_init("c2_W", W2.reshape(M, H, 1, 1)), _init("c2_B", B2), _init("axes", [2, 3], np.int64)]
    return _save(path, nodes, inits, ["N", P, 1, 1])


def conv_3x3_padded(path: Path) -> Path:
    """A 3x3 Conv with pads 1 (or auto_pad SAME) over a 1x1 image: only the kernel's centre
    tap sees the pixel; the other taps see padding. Unsqueeze, Transpose and Reshape move the
    vector between shapes first."""
    rng = np.random.default_rng(3)
    K1 = rng.normal(size=(H, P, 3, 3))
    K1[:, :, 1, 1] = W1  # the centre: what the network computes
    K2 = rng.normal(size=(M, H, 3, 3))
    K2[:, :, 1, 1] = W2
    nodes = [
        helper.make_node("Unsqueeze", ["y", "ax"], ["y4"]),  # N x 4 -> N x 4 x 1 x 1
        helper.make_node("Transpose", ["y4"], ["t"], perm=[0, 2, 3, 1]),  # N x 1 x 1 x 4
        helper.make_node("Transpose", ["t"], ["img"], perm=[0, 3, 1, 2]),  # back to NCHW
        helper.make_node("Conv", ["img", "K1", "b1"], ["c1"], pads=[1, 1, 1, 1]),
        helper.make_node("Relu", ["c1"], ["r1"]),
        helper.make_node("Conv", ["r1", "K2", "b2"], ["c2"], auto_pad="SAME_UPPER"),
        helper.make_node("Reshape", ["c2", "shape"], ["u"]),
    ]
    inits = [_init("ax", [2, 3], np.int64), _init("K1", K1), _init("b1", B1), _init("K2", K2), _init("b2", B2)]
    inits.append(_init("shape", [-1, M], np.int64))
    return _save(path, nodes, inits, ["N", P])


def external_data(path: Path) -> Path:
    """Every weight in a side file beside the model, as onnx.save(save_as_external_data=True)
    and torch's dynamo exporter write it."""
    nodes = [
        helper.make_node("Gemm", ["y", "W1", "b1"], ["z"], transB=1),
        helper.make_node("Relu", ["z"], ["h"]),
        helper.make_node("MatMul", ["h", "W2t"], ["m"]),
        helper.make_node("Add", ["m", "b2"], ["u"]),
    ]
    inits = [_init("W1", W1), _init("b1", B1), _init("W2t", W2.T), _init("b2", B2)]
    graph = helper.make_graph(
        nodes, "policy", [helper.make_tensor_value_info("y", TensorProto.DOUBLE, ["N", P])],
        [helper.make_tensor_value_info("u", TensorProto.DOUBLE, ["N", M])], inits,
    )  # fmt: skip
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.save(model, path, save_as_external_data=True, location=path.name + ".data", size_threshold=0)
    assert not any(t.raw_data for t in onnx.load(path, load_external_data=False).graph.initializer)
    return path


class _Net(torch.nn.Module):
    """The conftest network as a torch module, the input normalised first: what a user exports."""

    def __init__(self, conv: bool = False):
        super().__init__()
        self.conv = conv
        self.register_buffer("mean", torch.tensor(MEAN))
        if conv:
            self.fc1, self.fc2 = torch.nn.Conv2d(P, H, 1), torch.nn.Conv2d(H, M, 1)
            weights = (W1.reshape(H, P, 1, 1), B1, W2.reshape(M, H, 1, 1), B2)
        else:
            self.fc1, self.fc2 = torch.nn.Linear(P, H), torch.nn.Linear(H, M)
            weights = (W1, B1, W2, B2)
        self.double().eval()  # before the copy: float64 weights, as the state dict holds them
        params = (self.fc1.weight, self.fc1.bias, self.fc2.weight, self.fc2.bias)
        with torch.no_grad():
            for param, value in zip(params, weights):
                param.copy_(torch.tensor(value))

    def forward(self, y):
        if self.conv:
            h = torch.relu(self.fc1((y - self.mean).reshape(-1, P, 1, 1)))
            out = self.fc2(h)
            return out.view(out.size(0), -1)  # with a dynamic batch: Shape, Gather, Unsqueeze, Concat, Reshape
        return self.fc2(torch.relu(self.fc1(y - self.mean)))


def torch_legacy(path: Path, *, conv: bool = False, dynamic: bool = True) -> Path:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            _Net(conv), (torch.zeros(1, P, dtype=torch.float64),), path, dynamo=False, input_names=["y"],
            output_names=["u"], dynamic_axes={"y": {0: "N"}} if dynamic else None,
        )  # fmt: skip
    return path


def torch_dynamo(path: Path) -> Path:
    pytest.importorskip("onnxscript")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            _Net(), (torch.zeros(1, P, dtype=torch.float64),), path, dynamo=True, external_data=True,
            input_names=["y"], output_names=["u"], verbose=False,
        )  # fmt: skip
    return path


CORPUS = {
    "matlab gemm": (matlab_gemm, True),
    "matlab conv": (matlab_conv, True),
    "matlab opset 6": (matlab_opset6, True),
    "matlab opset 6, legacy axis": (lambda p: matlab_opset6(p, axis=True), True),
    "3x3 conv over a 1x1 image": (conv_3x3_padded, False),
    "external data": (external_data, False),
    "torch legacy": (torch_legacy, True),
    "torch legacy conv, dynamic batch": (lambda p: torch_legacy(p, conv=True), True),
    "torch legacy conv, fixed batch": (lambda p: torch_legacy(p, conv=True, dynamic=False), True),
}


def _input(path: Path) -> tuple[list[int], type]:
    """The graph input's shape at batch size 1 and its element type."""
    model = onnx.load(path, load_external_data=False)
    names = {t.name for t in model.graph.initializer}
    kind = [i for i in model.graph.input if i.name not in names][0].type.tensor_type
    dtype = np.float32 if kind.elem_type == TensorProto.FLOAT else np.float64
    return [d.dim_value if d.dim_value > 0 else 1 for d in kind.shape.dim], dtype


def _check_against_reference(path: Path) -> None:
    read = read_policy(path, n_in=P, n_out=M)
    policy = make_policy(
        list(read.layers), activation=list(read.activations), coefficient_error=read.coefficient_error,
        input_offset=read.input_offset,
    )  # fmt: skip
    reference = ReferenceEvaluator(str(path))  # loads the side files itself
    name = reference.input_names[0]
    shape, dtype = _input(path)
    rng = np.random.default_rng(7)
    ys = rng.normal(size=(40, P)) * 5
    ys = ys.astype(dtype).astype(np.float64)  # inputs the float32 graph takes exactly
    mine = policy(ys)
    for y, got in zip(ys, mine):
        expect = reference.run(None, {name: y.reshape(shape).astype(dtype)})[0].reshape(-1).astype(np.float64)
        if dtype == np.float32:  # the evaluator computes in float32: compare within its rounding
            np.testing.assert_allclose(got, expect, rtol=1e-5, atol=1e-4)
        else:
            bound = 2 * policy.float_error(np.abs(y)) + 1e-12 * np.abs(expect) + 1e-300
            assert np.all(np.abs(got - expect) <= bound), (path.name, got, expect)


def test_the_corpus_holds_what_exporters_write(tmp_path):
    """The graphs above hold the patterns this file is about (so the tests below test them)."""
    ops = {}
    for label, (build, _) in CORPUS.items():
        model = onnx.load(build(tmp_path / f"{len(ops)}.onnx"), load_external_data=False)
        ops[label] = {n.op_type for n in model.graph.node}
        if label == "matlab gemm":
            assert {t.name for t in model.graph.initializer} <= {i.name for i in model.graph.input}
    assert {"Shape", "Gather", "Concat", "Reshape", "Conv"} <= ops["torch legacy conv, dynamic batch"]
    assert "Shape" not in ops["torch legacy conv, fixed batch"]
    assert {"Conv", "Squeeze", "Sub"} <= ops["matlab conv"] and {"Sub", "Gemm", "Flatten"} <= ops["matlab gemm"]


@pytest.mark.parametrize("label", list(CORPUS))
def test_exported_graph_equals_the_reference_evaluator(label, tmp_path):
    build, _ = CORPUS[label]
    _check_against_reference(build(tmp_path / "policy.onnx"))


def _certify_json(cli, tmp_path: Path, name: str, policy: dict, state_dict=None) -> str:
    spec = write_case(tmp_path, name=name, spec={"policy": policy}, state_dict=state_dict)
    if "activation" in policy and policy["activation"] is None:  # the ONNX file records its activations
        spec.write_text(spec.read_text().replace("  activation: null\n", ""))
    result = cli("certify", spec, "--json")
    assert result.exit_code == 0, (name, result.stderr)
    return result.stdout


@pytest.mark.parametrize("label", list(CORPUS))
def test_exported_graph_certifies_as_its_state_dict(label, tmp_path, cli):
    build, centred = CORPUS[label]
    build(tmp_path / "net.onnx")
    onnx_out = _certify_json(cli, tmp_path, "onnx", {"file": "net.onnx", "activation": None})
    # The same network as torch.save(state_dict()), the mean as the spec's policy.input.offset.
    plain = {"input": {"offset": MEAN.tolist()}} if centred else {}
    sd_out = _certify_json(cli, tmp_path, "sd", plain, state_dict=OrderedDict(SD))
    assert json.loads(sd_out)["status"] == "certified"
    assert onnx_out == sd_out


@pytest.mark.slow
def test_dynamo_export_with_its_side_file(tmp_path, cli):
    path = torch_dynamo(tmp_path / "net.onnx")
    model = onnx.load(path, load_external_data=False)
    if not any(t.data_location == TensorProto.EXTERNAL for t in model.graph.initializer):
        pytest.fail("the dynamo exporter wrote every weight inline: this test no longer tests side files")
    _check_against_reference(path)
    onnx_out = _certify_json(cli, tmp_path, "onnx", {"file": "net.onnx", "activation": None})
    sd_out = _certify_json(cli, tmp_path, "sd", {"input": {"offset": MEAN.tolist()}}, state_dict=OrderedDict(SD))
    assert onnx_out == sd_out


def test_a_spec_input_map_before_the_files_mean_folds_it(tmp_path):
    """policy.input.scale applies before the file's own Sub: the file's mean goes into the layer
    (policy_fold, its rounding bounded) and the map is still (y * s - mean) into the network."""
    path = matlab_gemm(tmp_path / "net.onnx")
    read = read_policy(path, n_in=P, n_out=M)
    assert np.array_equal(read.input_offset, MEAN)
    folded = read.folded()
    assert folded.input_offset is None and folded.coefficient_error is not None
    scale = np.array([2.0, 0.5, 1.0, 4.0])
    policy = make_policy(
        list(folded.layers), activation=list(folded.activations), coefficient_error=folded.coefficient_error,
        input_scale=scale,
    )  # fmt: skip
    y = np.random.default_rng(0).normal(size=(30, P))
    reference = ReferenceEvaluator(str(path))
    for row, got in zip(y, policy(y)):
        expect = reference.run(None, {"y": (row * scale).reshape(1, 1, 1, P)})[0].reshape(-1)
        assert np.all(np.abs(got - expect) <= 2 * policy.float_error(np.abs(row)) + 1e-12 * np.abs(expect))


def _conv_graph(rng) -> tuple[bytes, dict]:
    """One Conv over an N x 4 x 1 x 1 image with random kernel size, pads, strides, dilations
    and auto_pad, then Flatten: what nncert reads must be what the reference evaluator computes."""
    k = [int(rng.integers(1, 4)), int(rng.integers(1, 4))]
    attrs = {"strides": [int(v) for v in rng.integers(1, 3, 2)], "dilations": [int(v) for v in rng.integers(1, 3, 2)]}
    if rng.random() < 0.3:
        attrs["auto_pad"] = str(rng.choice(["SAME_UPPER", "SAME_LOWER", "VALID"]))
    else:
        attrs["pads"] = [int(v) for v in rng.integers(0, 3, 4)]
    nodes = [
        helper.make_node("Conv", ["y", "K", "b"], ["c"], **attrs),
        helper.make_node("Flatten", ["c"], ["u"]),
    ]
    inits = [_init("K", rng.normal(size=(3, P, *k))), _init("b", rng.normal(size=3))]
    graph = helper.make_graph(
        nodes, "conv", [helper.make_tensor_value_info("y", TensorProto.DOUBLE, ["N", P, 1, 1])],
        [helper.make_tensor_value_info("u", TensorProto.DOUBLE, None)], inits,
    )  # fmt: skip
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString(), attrs


def test_conv_attributes_against_the_reference_evaluator(tmp_path):
    from nncert_cli.errors import PolicyError

    rng = np.random.default_rng(5)
    read_count = refused = 0
    for trial in range(120):
        raw, attrs = _conv_graph(rng)
        (tmp_path / "c.onnx").write_bytes(raw)
        y = rng.normal(size=P)
        try:  # an output of size 0 or less is no graph at all: the evaluator raises
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                expect = ReferenceEvaluator(onnx.load_model_from_string(raw)).run(None, {"y": y.reshape(1, P, 1, 1)})[0]
        except ValueError:
            expect = np.zeros(0)
        try:
            read = read_policy(tmp_path / "c.onnx", n_in=P, n_out=3)
        except PolicyError as exc:
            assert expect.size != 3, (trial, attrs, str(exc))  # refused only where the output is not 1x1
            refused += 1
            continue
        ((W, b),) = read.layers
        assert expect.shape == (1, 3), (trial, attrs)
        np.testing.assert_allclose(W @ y + b, expect.reshape(-1), rtol=1e-12, atol=1e-12, err_msg=str(attrs))
        read_count += 1
    assert read_count >= 30 and refused >= 10, (read_count, refused)


def test_a_files_mean_with_the_specs_input_map_certifies(tmp_path, cli):
    matlab_gemm(tmp_path / "net.onnx")
    policy = {"file": "net.onnx", "activation": None, "input": {"scale": [1.0, 1.0, 1.0, 1.0]}}
    out = _certify_json(cli, tmp_path, "scaled", policy)
    assert json.loads(out)["status"] == "certified"


def _gemm_graph(path: Path, variant: str) -> Path:
    """The first layer as Gemm with the data as a column: A' = y^T from an n x 1 value with
    transA, or W y with the data as Gemm's second input (its bias broadcast down the column)."""
    if variant == "transA":
        nodes = [
            helper.make_node("Transpose", ["y"], ["col"], perm=[1, 0]),  # 1 x 4 -> 4 x 1
            helper.make_node("Gemm", ["col", "W1t", "b1"], ["z"], transA=1, alpha=0.5, beta=2.0),
        ]
        inits = [_init("W1t", 2.0 * W1.T), _init("b1", B1 / 2.0)]  # exact halvings: the same layer
    else:
        nodes = [
            helper.make_node("Reshape", ["y", "col_shape"], ["col"]),  # 4 x 1
            helper.make_node("Gemm", ["W1", "col", "b1"], ["zc"]),  # W1 (8 x 4) @ y (4 x 1) + b1 (8 x 1)
            helper.make_node("Flatten", ["zc"], ["z"], axis=0),  # 1 x 8
        ]
        inits = [_init("col_shape", [P, 1], np.int64), _init("W1", W1), _init("b1", B1.reshape(H, 1))]
    nodes += [
        helper.make_node("Relu", ["z"], ["h"]),
        helper.make_node("Gemm", ["h", "W2", "b2"], ["u"], transB=1),
    ]
    return _save(path, nodes, [*inits, _init("W2", W2), _init("b2", B2)], [1, P])


@pytest.mark.parametrize("variant", ["transA", "data as B"])
def test_gemm_with_the_data_as_a_column(variant, tmp_path, cli):
    path = _gemm_graph(tmp_path / "net.onnx", variant)
    _check_against_reference(path)
    onnx_out = _certify_json(cli, tmp_path, "onnx", {"file": "net.onnx", "activation": None})
    if variant == "data as B":  # exact: the same layers as the state dict
        assert onnx_out == _certify_json(cli, tmp_path, "sd", {}, state_dict=OrderedDict(SD))
    assert json.loads(onnx_out)["status"] == "certified"


_OPENED: list[str] | None = None


def _audit(event: str, args) -> None:
    if event == "open" and _OPENED is not None and isinstance(args[0], (str, Path)):
        _OPENED.append(str(Path(args[0]).resolve()))


def test_reading_external_data_opens_the_model_and_its_side_file_only(tmp_path):
    global _OPENED
    import sys

    path = external_data(tmp_path / "net.onnx")
    (tmp_path / "other.data").write_bytes(b"\0" * 64)  # a file it must not touch
    sys.addaudithook(_audit)  # records what the process opens while _OPENED is a list
    _OPENED = []
    try:
        read_policy(path, n_in=P, n_out=M)
        opened = set(_OPENED)
    finally:
        _OPENED = None
    inside = {p for p in opened if p.startswith(str(tmp_path.resolve()))}
    assert inside == {str(path.resolve()), str((tmp_path / "net.onnx.data").resolve())}, opened


def _shape_chain(rng) -> bytes:
    """A random input layout, then random Unsqueeze / Squeeze / Transpose / Flatten / Reshape and
    broadcast Mul / Add nodes that move the vector between shapes, then Reshape [1, -1] and a
    Gemm. The reference evaluator runs it at batch size 1."""
    layout = [[P], ["N", P], [1, 1, 1, P], ["N", P, 1, 1], [1, P, 1]][int(rng.integers(5))]
    dims = [1 if d == "N" else d for d in layout]
    nodes, inits, cur = [], [], "y"
    for k in range(int(rng.integers(1, 6))):
        op, out, name = (
            str(rng.choice(["Unsqueeze", "Squeeze", "Transpose", "Flatten", "Reshape", "Mul", "Add"])),
            f"v{k}",
            f"c{k}",
        )
        if op == "Unsqueeze":
            axis = int(rng.integers(0, len(dims) + 1))
            inits.append(_init(name, [axis], np.int64))
            dims.insert(axis, 1)
            nodes.append(helper.make_node(op, [cur, name], [out]))
        elif op == "Squeeze":
            ones = [a for a, d in enumerate(dims) if d == 1]
            if not ones or len(dims) == 1:
                continue
            axis = int(rng.choice(ones))
            inits.append(_init(name, [axis], np.int64))
            del dims[axis]
            nodes.append(helper.make_node(op, [cur, name], [out]))
        elif op == "Transpose":
            perm = [int(a) for a in rng.permutation(len(dims))]
            dims = [dims[a] for a in perm]
            nodes.append(helper.make_node(op, [cur], [out], perm=perm))
        elif op == "Flatten":
            axis = int(rng.integers(0, len(dims) + 1))
            dims = [int(np.prod(dims[:axis])), int(np.prod(dims[axis:]))]
            nodes.append(helper.make_node(op, [cur], [out], axis=axis))
        elif op == "Reshape":
            rank = int(rng.integers(1, 5))
            dims = [1] * rank
            dims[int(rng.integers(rank))] = P
            target = [-1 if d == P and rng.random() < 0.5 else d for d in dims]
            inits.append(_init(name, target, np.int64))
            nodes.append(helper.make_node(op, [cur, name], [out]))
        else:  # a constant along the vector's axis, with a random number of leading 1s
            shape = [1] * int(rng.integers(0, 2)) + [d if d == P else 1 for d in dims]
            inits.append(_init(name, rng.normal(size=shape)))
            nodes.append(helper.make_node(op, [cur, name], [out]))
            dims = [1] * (len(shape) - len(dims)) + dims
        cur = out
    inits += [_init("flat", [1, -1], np.int64), _init("W", rng.normal(size=(3, P))), _init("b", rng.normal(size=3))]
    nodes += [
        helper.make_node("Reshape", [cur, "flat"], ["r"]),
        helper.make_node("Gemm", ["r", "W", "b"], ["u"], transB=1),
    ]
    graph = helper.make_graph(
        nodes, "shapes", [helper.make_tensor_value_info("y", TensorProto.DOUBLE, layout)],
        [helper.make_tensor_value_info("u", TensorProto.DOUBLE, None)], inits,
    )  # fmt: skip
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()


def test_random_shape_chains_equal_the_reference_evaluator(tmp_path):
    rng = np.random.default_rng(11)
    for trial in range(150):
        raw = _shape_chain(rng)
        (tmp_path / "s.onnx").write_bytes(raw)
        read = read_policy(tmp_path / "s.onnx", n_in=P, n_out=3)  # every such chain keeps one vector
        policy = make_policy(
            list(read.layers), activation=list(read.activations), coefficient_error=read.coefficient_error,
            input_offset=read.input_offset,
        )  # fmt: skip
        model = onnx.load_model_from_string(raw)
        shape = [d.dim_value if d.dim_value > 0 else 1 for d in model.graph.input[0].type.tensor_type.shape.dim]
        y = rng.normal(size=P)
        expect = ReferenceEvaluator(model).run(None, {"y": y.reshape(shape)})[0].reshape(-1)
        got = policy(y[None, :])[0]
        bound = 2 * policy.float_error(np.abs(y)) + 1e-12 * np.abs(expect) + 1e-300
        assert np.all(np.abs(got - expect) <= bound), (trial, [n.op_type for n in model.graph.node])


def test_legacy_broadcast_is_read_in_old_opsets_only(tmp_path):
    """`broadcast` and `axis` on Sub are opset-6 attributes: read there (B's axes placed from
    `axis`, or B of A's own shape without broadcast), refused by name in a later opset."""
    fc = [helper.make_node("Flatten", ["c"], ["f"], axis=1), helper.make_node("Gemm", ["f", "W", "B"], ["u"], transB=1)]
    inits = [_init("W", W1[:1]), _init("B", B1[:1])]

    def sub(path, opset, mean, **attrs):
        nodes = [helper.make_node("Sub", ["y", "mean"], ["c"], **attrs), *fc]
        return _save(path, nodes, [_init("mean", mean), *inits], [1, 1, 1, P], opset=opset)

    later = sub(tmp_path / "later.onnx", 13, MEAN.reshape(1, P), broadcast=1)
    with pytest.raises(PolicyError, match="ONNX Sub node with attribute 'broadcast'"):
        read_policy(later, n_in=P, n_out=1)
    same = read_policy(sub(tmp_path / "same.onnx", 6, MEAN.reshape(1, 1, 1, P)), n_in=P, n_out=1)
    assert np.array_equal(same.input_offset, MEAN)  # without broadcast: B of A's shape
    with pytest.raises(PolicyError, match=r"without broadcast by a constant of shape \(1, 4\)"):
        read_policy(sub(tmp_path / "short.onnx", 6, MEAN.reshape(1, P)), n_in=P, n_out=1)
    with pytest.raises(PolicyError, match="broadcast at axis 3 of a constant of shape"):
        read_policy(sub(tmp_path / "axis.onnx", 6, MEAN.reshape(1, P), broadcast=1, axis=3), n_in=P, n_out=1)
    # A legacy axis that places the constant's 4 values across the data's axes of 1 does not fit.
    with pytest.raises(PolicyError, match="ONNX Sub by a constant of shape"):
        read_policy(sub(tmp_path / "across.onnx", 6, MEAN.reshape(P, 1), broadcast=1, axis=2), n_in=P, n_out=1)
