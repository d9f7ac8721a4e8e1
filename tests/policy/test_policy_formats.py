"""Policy file formats: one network read the same from a Sequential state dict, custom key
names, safetensors and ONNX (byte-identical certify JSON); orders, refusals and their messages."""

from __future__ import annotations

import io
import json
import struct
from collections import OrderedDict

import numpy as np
import pytest
import torch
from conftest import write_case
from policy_builders import onnx_bytes, safetensors_bytes, state_dict, tanh_layers

from nncert_cli.errors import PolicyError
from nncert_cli.policy.activations import Activation
from nncert_cli.policy.readers.files import read_policy

TANH = (Activation("tanh"),)


def _write(tmp_path, name: str, content) -> str:
    path = tmp_path / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        torch.save(content, path)
    return name


def every_format(tmp_path, layers, acts=TANH) -> dict[str, tuple[str, dict]]:
    """{label: (policy file name, spec policy overrides)} for the same network in each format."""
    names = ["fc1", "out"] if len(layers) == 2 else [f"fc{k}" for k in range(len(layers))]
    act = acts[0].name
    return {
        "sequential": (_write(tmp_path, "seq.pt", state_dict(layers)), {"activation": act}),
        "custom names": (
            _write(tmp_path, "named.pt", state_dict(layers, names, prefix="policy.")),
            {"activation": act},
        ),
        "safetensors": (
            _write(tmp_path, "seq.safetensors", safetensors_bytes(state_dict(layers))),
            {"activation": act},
        ),
        "safetensors named": (
            _write(tmp_path, "named.safetensors", safetensors_bytes(state_dict(layers, names, prefix="net."))),
            {"activation": act},
        ),
        "onnx gemm": (_write(tmp_path, "gemm.onnx", onnx_bytes(layers, acts)), {}),
        "onnx float32 matmul": (
            _write(tmp_path, "mm.onnx", onnx_bytes(layers, acts, matmul=True, dtype=np.float32)),
            {},
        ),
    }


@pytest.mark.parametrize("method", ["alg1", "support", "lemma1"])
def test_same_network_in_every_format_gives_identical_certify_json(tmp_path, cli, method):
    layers = tanh_layers()
    outputs = {}
    for label, (file, policy) in every_format(tmp_path, layers).items():
        spec = write_case(
            tmp_path,
            spec={"policy": {"file": file, **policy, "activation": policy.get("activation")}},
            name=f"case_{label.replace(' ', '_')}",
        )
        if "activation" not in policy:  # ONNX records its activations: the spec need not say
            spec.write_text(spec.read_text().replace("  activation: null\n", ""))
        result = cli("certify", spec, "--json", "--method", method)
        assert result.exit_code == 0, (label, result.stderr)
        outputs[label] = result.stdout
    assert json.loads(outputs["sequential"])["status"] == "certified"
    assert len(set(outputs.values())) == 1, {k: v[:300] for k, v in outputs.items()}


def test_formats_read_the_same_layers_and_activations(tmp_path):
    layers = tanh_layers()
    for label, (file, _) in every_format(tmp_path, layers).items():
        read = read_policy(tmp_path / file, n_in=4, n_out=1)
        assert len(read.layers) == 2, label
        for (W, b), (W0, b0) in zip(read.layers, layers):
            assert np.array_equal(W, W0) and np.array_equal(b, b0), label
        assert read.activations == (TANH if "onnx" in label else None), label


def test_onnx_records_each_activation_and_leaky_slope(tmp_path):
    rng = np.random.default_rng(0)
    layers = [
        (rng.normal(size=(5, 4)), rng.normal(size=5)),
        (rng.normal(size=(3, 5)), rng.normal(size=3)),
        (rng.normal(size=(1, 3)), rng.normal(size=1)),
    ]
    acts = (Activation("leaky_relu", 0.2), Activation("sigmoid"))
    (tmp_path / "p.onnx").write_bytes(onnx_bytes(layers, acts))
    # ONNX stores float attributes as float32: the slope read is float32(0.2), what runtimes use.
    expected = (Activation("leaky_relu", float(np.float32(0.2))), Activation("sigmoid"))
    assert read_policy(tmp_path / "p.onnx", n_in=4, n_out=1).activations == expected


def test_onnx_final_activation_becomes_an_identity_output_layer(tmp_path):
    # TD3-style actors end in tanh: the graph's last node is an activation.
    rng = np.random.default_rng(1)
    layers = [(rng.normal(size=(5, 4)), rng.normal(size=5)), (rng.normal(size=(1, 5)), rng.normal(size=1))]
    (tmp_path / "p.onnx").write_bytes(onnx_bytes(layers, TANH, extra_nodes=[("Tanh", {})]))
    read = read_policy(tmp_path / "p.onnx", n_in=4, n_out=1)
    assert read.activations == (Activation("tanh"), Activation("tanh"))
    W, b = read.layers[-1]
    assert np.array_equal(W, np.eye(1)) and np.array_equal(b, np.zeros(1))


def test_named_layers_under_a_wrapper_apply_in_registration_order(tmp_path):
    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.fc1, self.fc2, self.out = torch.nn.Linear(4, 6), torch.nn.Linear(6, 6), torch.nn.Linear(6, 1)
            self.act = torch.nn.Tanh()

    class Wrapper(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.policy = Net()

    model = Wrapper().double()
    torch.save(model.state_dict(), tmp_path / "w.pt")
    read = read_policy(tmp_path / "w.pt", n_in=4, n_out=1)
    assert [W.shape for W, _ in read.layers] == [(6, 4), (6, 6), (1, 6)]
    assert np.array_equal(read.layers[1][0], model.policy.fc2.weight.detach().numpy())


def test_named_layers_that_do_not_chain_list_keys_and_shapes(tmp_path):
    state = OrderedDict(
        [
            ("enc.weight", torch.zeros(8, 4)),
            ("enc.bias", torch.zeros(8)),
            ("head.weight", torch.zeros(1, 6)),
            ("head.bias", torch.zeros(1)),
        ]
    )
    torch.save(state, tmp_path / "p.pt")
    with pytest.raises(PolicyError) as err:
        read_policy(tmp_path / "p.pt", n_in=4, n_out=1)
    text = str(err.value)
    assert "do not chain" in text and "enc.weight (8, 4)" in text and "head.weight (1, 6)" in text


def test_safetensors_order_from_shapes_or_refused_when_ambiguous(tmp_path):
    rng = np.random.default_rng(2)
    unique = OrderedDict(
        [
            ("z_first.weight", rng.normal(size=(6, 4))),
            ("z_first.bias", rng.normal(size=6)),
            ("a_last.weight", rng.normal(size=(1, 6))),
            ("a_last.bias", rng.normal(size=1)),
        ]
    )
    (tmp_path / "u.safetensors").write_bytes(safetensors_bytes(unique))
    read = read_policy(tmp_path / "u.safetensors", n_in=4, n_out=1)
    assert np.array_equal(read.layers[0][0], unique["z_first.weight"])
    square = OrderedDict(unique)
    square.update(
        {
            "mid_a.weight": rng.normal(size=(6, 6)),
            "mid_a.bias": rng.normal(size=6),
            "mid_b.weight": rng.normal(size=(6, 6)),
            "mid_b.bias": rng.normal(size=6),
        }
    )
    (tmp_path / "a.safetensors").write_bytes(safetensors_bytes(square))
    with pytest.raises(PolicyError, match="does not record the order of its layers"):
        read_policy(tmp_path / "a.safetensors", n_in=4, n_out=1)


def test_safetensors_reads_without_torch(tmp_path, monkeypatch):
    import sys

    (tmp_path / "p.safetensors").write_bytes(safetensors_bytes(state_dict(tanh_layers())))
    monkeypatch.setitem(sys.modules, "torch", None)  # any import of torch now fails
    read = read_policy(tmp_path / "p.safetensors", n_in=4, n_out=1)
    assert read.layers[0][0].shape == (32, 4)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torch.jit is deprecated, still what users have
def test_pickled_module_and_torchscript_are_refused_with_advice(tmp_path):
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    torch.save(model, tmp_path / "m.pt")
    with pytest.raises(PolicyError, match=r"save model\.state_dict\(\) instead"):
        read_policy(tmp_path / "m.pt", n_in=4, n_out=1)
    torch.jit.save(torch.jit.script(model), tmp_path / "s.pt")
    with pytest.raises(PolicyError, match=r"TorchScript module .*save model\.state_dict\(\) instead"):
        read_policy(tmp_path / "s.pt", n_in=4, n_out=1)


def test_safetensors_header_checks(tmp_path):
    good = safetensors_bytes(state_dict(tanh_layers()))
    (size,) = struct.unpack("<Q", good[:8])
    header = json.loads(good[8 : 8 + size])
    key = next(k for k in header if k != "__metadata__")

    def with_header(h: dict) -> bytes:
        text = json.dumps(h).encode()
        return struct.pack("<Q", len(text)) + text + good[8 + size :]

    bad = dict(header)
    bad[key] = dict(header[key], data_offsets=[0, 10**12])
    cases = {
        "huge length": struct.pack("<Q", 2**60) + good[8:],
        "not json": struct.pack("<Q", 5) + b"{{{{{" + good[8 + size :],
        "offsets outside": with_header(bad),
        "integer dtype": with_header(dict(header, **{key: dict(header[key], dtype="I64")})),
        "short": good[:5],
    }
    for label, raw in cases.items():
        (tmp_path / "p.safetensors").write_bytes(raw)
        with pytest.raises(PolicyError, match="safetensors|dtype"):
            read_policy(tmp_path / "p.safetensors", n_in=4, n_out=1)
        assert label


def test_torch_state_dict_bytes_roundtrip_is_unchanged(tmp_path):
    # The reader converts each tensor once to float64: a float32 file gives the float32 values.
    layers = tanh_layers()
    buf = io.BytesIO()
    torch.save(OrderedDict((k, v.float()) for k, v in state_dict(layers).items()), buf)
    (tmp_path / "f.pt").write_bytes(buf.getvalue())
    read = read_policy(tmp_path / "f.pt", n_in=4, n_out=1)
    assert all(np.array_equal(W, W0) for (W, _), (W0, _) in zip(read.layers, layers))
