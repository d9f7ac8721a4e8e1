"""Training checkpoints (policy.key) and torch files read without torch (readers.torch_zip).

The torch-free reader must give the arrays torch.load gives, bit for bit, for every dtype and
layout torch.save writes; it must not import torch for a state dict; and a checkpoint picked
with policy.key must certify exactly as the bare state dict does.
"""

from __future__ import annotations

import io
import json
import pickle
import subprocess
import sys
import zipfile
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import relu_policy, write_case

from nncert_cli.errors import PolicyError
from nncert_cli.policy.readers.files import _torch_load
from nncert_cli.policy.readers.torch_zip import NEEDS_TORCH, Foreign, clean, read_torch_zip

ROOT = Path(__file__).resolve().parents[2]


class HyperParameters(dict):
    """A dict subclass, as training frameworks keep their settings: pickled by reference to this
    class, a global that neither torch's weights_only loader nor nncert's resolves."""


def _saved(obj) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _tensors_of_every_kind() -> OrderedDict:
    g = torch.Generator().manual_seed(0)
    base = torch.randn(6, 5, generator=g, dtype=torch.float64)
    return OrderedDict(
        f64=base.clone(),
        f32=base.float(),
        f16=base.half(),
        bf16=base.bfloat16(),
        i64=torch.arange(7),
        i32=torch.arange(5, dtype=torch.int32),
        u8=torch.arange(4, dtype=torch.uint8),
        flag=torch.tensor([True, False]),
        transposed=base.float().t(),  # a non-contiguous view
        strided=base[1::2, ::3],  # an offset into a shared storage, steps in both axes
        scalar=torch.tensor(3.25),
        empty=torch.zeros(0, 3),
        parameter=torch.nn.Parameter(base[:2].float()),
        tiny=torch.tensor([5e-324, -0.0, float("inf")], dtype=torch.float64),
    )


def test_torch_free_reader_gives_torch_loads_arrays_bit_for_bit():
    state = _tensors_of_every_kind()
    raw = _saved(state)
    mine = read_torch_zip(Path("t.pt"), raw)
    theirs = torch.load(io.BytesIO(raw), weights_only=True)
    assert list(mine) == list(theirs)
    for key, value in theirs.items():
        expect = value.detach().double().numpy()
        assert mine[key].dtype == np.float64 and mine[key].shape == expect.shape, key
        assert mine[key].tobytes() == expect.tobytes(), key


def _big_endian(raw: bytes) -> bytes:
    """The same file as a big-endian machine writes it: each (float64) storage byte-swapped,
    byteorder 'big'."""
    src, out = zipfile.ZipFile(io.BytesIO(raw)), io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            data = src.read(info)
            if info.filename.endswith("byteorder"):
                data = b"big"
            elif "/data/" in info.filename:
                data = np.frombuffer(data, "<f8").byteswap().tobytes()
            dst.writestr(info.filename, data)
    return out.getvalue()


def test_big_endian_files_read_as_torch_reads_them():
    state = OrderedDict(w=torch.randn(3, 4, dtype=torch.float64), b=torch.randn(3, dtype=torch.float64))
    raw = _big_endian(_saved(state))
    mine = read_torch_zip(Path("t.pt"), raw)
    theirs = torch.load(io.BytesIO(raw), weights_only=True)
    for key in state:
        assert mine[key].tobytes() == theirs[key].numpy().astype(np.float64).tobytes()
        assert np.array_equal(mine[key], state[key].numpy())


def test_unknown_globals_become_inert_placeholders():
    checkpoint = {"state_dict": relu_policy(), "hyper_parameters": HyperParameters(lr=0.1)}
    raw = _saved(checkpoint)
    with pytest.raises(pickle.UnpicklingError):  # torch's own safe loader refuses the whole file
        torch.load(io.BytesIO(raw), weights_only=True)
    whole = read_torch_zip(Path("t.pt"), raw)
    assert isinstance(whole["hyper_parameters"], Foreign) and not clean(whole)
    assert whole["hyper_parameters"].name.endswith("HyperParameters")
    assert clean(whole["state_dict"])
    picked = _torch_load(Path("t.pt"), raw, "state_dict")  # read without asking torch
    for key, value in relu_policy().items():
        assert picked[key].tobytes() == value.double().numpy().tobytes()


def test_legacy_pickles_and_unusual_content_go_to_torch():
    buf = io.BytesIO()
    torch.save(relu_policy(), buf, _use_new_zipfile_serialization=False)
    assert read_torch_zip(Path("t.pt"), buf.getvalue()) is NEEDS_TORCH  # not a zip: torch reads it
    got = _torch_load(Path("t.pt"), buf.getvalue())
    assert got["0.weight"].tobytes() == relu_policy()["0.weight"].double().numpy().tobytes()
    sparse = read_torch_zip(Path("t.pt"), _saved({"w": torch.zeros(3, 3).to_sparse()}))
    assert not clean(sparse)  # torch's sparse rebuild is not resolved here: torch is asked


def _checkpoints() -> dict[str, tuple[object, str]]:
    sd = relu_policy()
    net = torch.nn.Linear(4, 8)
    optimiser = torch.optim.Adam(net.parameters())
    net(torch.zeros(1, 4)).sum().backward()
    optimiser.step()  # an optimiser state with tensors, ints and floats
    prefixed = OrderedDict((f"model.{k}", v) for k, v in sd.items())
    two = OrderedDict(prefixed, **{f"critic.{k}": v for k, v in sd.items()})
    return {
        "training loop": ({"model": sd, "epoch": 3, "optimizer": optimiser.state_dict()}, "model"),
        "lightning": (
            {
                "state_dict": prefixed,
                "epoch": 3,
                "global_step": 120,
                "optimizer_states": [optimiser.state_dict()],
                "hyper_parameters": HyperParameters(lr=1e-3),
                "pytorch-lightning_version": "2.4.0",
            },
            "state_dict",
        ),
        "nested": ({"agent": {"actor": sd, "steps": 10}}, "agent.actor"),
        "dotted name": ({"ema.model": sd, "ema": {"decay": 0.99}}, "ema.model"),
        "prefix of a flat dict": ({"state_dict": two}, "state_dict.model"),
    }


@pytest.mark.parametrize("label", list(_checkpoints()))
def test_policy_key_certifies_exactly_as_the_bare_state_dict(label, tmp_path, cli):
    checkpoint, key = _checkpoints()[label]
    bare = write_case(tmp_path, name="bare")
    picked = write_case(tmp_path, name="ckpt", state_dict=checkpoint, spec={"policy": {"key": key}})
    outputs = []
    for spec in (bare, picked):
        result = cli("certify", spec, "--json")
        assert result.exit_code == 0, result.stderr
        outputs.append(result.stdout)
    assert json.loads(outputs[0])["status"] == "certified"
    assert outputs[0] == outputs[1]


def test_a_checkpoint_without_a_key_names_what_it_holds(tmp_path, cli):
    checkpoint, _ = _checkpoints()["training loop"]
    spec = write_case(tmp_path, state_dict=checkpoint)
    result = cli("certify", spec)
    assert result.exit_code == 2
    message = result.stderr.strip()
    assert "\n" not in message
    assert "a checkpoint, not a state dict" in message
    assert "'model' (OrderedDict), 'epoch' (int), 'optimizer' (dict)" in message
    assert "`key: model` under `policy:`" in message


def test_the_suggested_key_is_the_one_that_works(tmp_path):
    for label, (checkpoint, key) in _checkpoints().items():
        if label == "prefix of a flat dict":  # a flat dict: nothing to suggest, the state dict is the file
            continue
        with pytest.raises(PolicyError, match="a checkpoint, not a state dict") as err:
            _torch_load(Path("c.pt"), _saved(checkpoint))
        assert f"`key: {key}`" in str(err.value), (label, str(err.value))


@pytest.mark.parametrize(
    "key, expect",
    [
        ("weights", "has no entry 'weights' (its keys: model, epoch, optimizer)"),
        ("model.fc9", "has no entry 'fc9' in 'model'"),
        ("epoch.x", "entry 'epoch' is a int, not a dict"),
        ("epoch", "expected a state dict (a mapping of names to tensors), got int"),
        ("optimizer", "a checkpoint, not a state dict: it holds 'state' (dict), 'param_groups' (list)"),
    ],
)
def test_a_key_that_is_wrong_is_refused_by_name(key, expect):
    checkpoint, _ = _checkpoints()["training loop"]
    with pytest.raises(PolicyError) as err:
        _torch_load(Path("c.pt"), _saved(checkpoint), key)
    assert expect in str(err.value), str(err.value)


def _imports_torch(spec: Path) -> tuple[int, bool, str]:
    code = (
        "import sys\n"
        f"sys.argv = ['nncert', 'certify', '--json', {str(spec)!r}]\n"
        "from nncert_cli.cli.main import main\n"
        "try:\n    main()\nexcept SystemExit as exc:\n    code = exc.code\n"
        "print('TORCH', 'torch' in sys.modules, code, file=sys.stderr)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    last = proc.stderr.strip().splitlines()[-1].split()
    return int(last[2] or 0), last[1] == "True", proc.stdout


def test_certify_of_a_state_dict_does_not_import_torch(tmp_path):
    code, imported, out = _imports_torch(write_case(tmp_path, name="plain"))
    assert code == 0 and json.loads(out)["status"] == "certified"
    assert not imported


@pytest.mark.slow
def test_certify_of_a_checkpoint_does_not_import_torch_and_the_check_can_see_it(tmp_path):
    checkpoint, key = _checkpoints()["lightning"]
    picked = write_case(tmp_path, name="ckpt", state_dict=checkpoint, spec={"policy": {"key": key}})
    code, imported, out = _imports_torch(picked)
    assert code == 0 and json.loads(out)["status"] == "certified"
    assert not imported
    # The control: a legacy (non-zip) torch file needs torch, and the check sees it.
    plain = write_case(tmp_path, name="plain")
    torch.save(relu_policy(), tmp_path / "plain_policy.pt", _use_new_zipfile_serialization=False)
    code, imported, _ = _imports_torch(plain)
    assert code == 0 and imported


class _Payload:
    """Unpickling this runs `func(*args)`: the classic pickle code-execution payload."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def test_a_payload_beside_the_picked_state_dict_never_runs(tmp_path, cli):
    import os

    marker = tmp_path / "MARKER"
    checkpoint = {"model": relu_policy(), "evil": _Payload(os.system, f"touch {marker}")}
    spec = write_case(tmp_path, state_dict=checkpoint, spec={"policy": {"key": "model"}})
    result = cli("certify", spec, "--json")  # the state dict is read; the payload is a stand-in
    assert result.exit_code == 0, result.stderr
    assert not marker.exists()
    spec = write_case(tmp_path, name="whole", state_dict=checkpoint, spec={"policy": {"key": "evil"}})
    result = cli("certify", spec, "--json")  # picked: torch's safe loader is asked, and refuses
    assert result.exit_code == 2 and "refused to load: the file asks to import" in result.stderr
    assert not marker.exists()
    pickle.loads(pickle.dumps(checkpoint["evil"]))  # the control: the payload is real
    assert marker.exists()
