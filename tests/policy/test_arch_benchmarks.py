"""The ARCH-COMP benchmark controllers shipped in examples/ (arch_acc, arch_docking), read as their
public files are: the structure each README describes, the same function as onnx's reference
evaluator computes, and the loops their specs close (specs/arch-acc.yaml, arch-docking.yaml)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx.reference import ReferenceEvaluator  # noqa: E402

from nncert_cli.certificates.methods import METHODS  # noqa: E402
from nncert_cli.loop.setup import prepare  # noqa: E402
from nncert_cli.policy.network import make_policy  # noqa: E402
from nncert_cli.policy.readers.files import read_policy  # noqa: E402
from nncert_cli.spec.loader import load_spec  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
ACC = ROOT / "examples" / "arch_acc" / "controller_5_20.onnx"
DOCKING = ROOT / "examples" / "arch_docking" / "model.onnx"


def _against_reference(path: Path, n_in: int, n_out: int, ys: np.ndarray, name: str, shape) -> None:
    read = read_policy(path, n_in=n_in, n_out=n_out)
    policy = make_policy(
        list(read.layers), activation=list(read.activations), coefficient_error=read.coefficient_error,
        input_offset=read.input_offset,
    )  # fmt: skip
    reference = ReferenceEvaluator(str(path))
    ys = ys.astype(np.float32).astype(np.float64)  # inputs the float32 graph takes exactly
    for y, got in zip(ys, policy(ys)):
        expect = reference.run(None, {name: y.reshape(shape).astype(np.float32)})[0].reshape(-1)
        np.testing.assert_allclose(got, expect, rtol=1e-5, atol=1e-5)  # the evaluator computes in float32


def test_acc_controller_is_the_5x20_relu_network_behind_matlabs_mean():
    read = read_policy(ACC, n_in=5, n_out=1)
    assert [W.shape for W, _ in read.layers] == [(20, 5)] + [(20, 20)] * 4 + [(1, 20)]
    assert [a.name for a in read.activations] == ["relu"] * 5
    assert np.array_equal(read.input_offset, np.ones(5))  # MATLAB's AverageImage, undone by the spec
    assert read.coefficient_error is None  # float32 weights, read exactly
    rng = np.random.default_rng(0)
    ys = np.column_stack([np.full(40, 30.0), np.full(40, 1.4), rng.uniform(15, 35, (40, 3)) * [1, 3, 0.2]])
    _against_reference(ACC, 5, 1, ys, "input", (1, 1, 1, 5))


def test_docking_controller_is_the_tanh_network_with_its_output_squashed():
    read = read_policy(DOCKING, n_in=4, n_out=2)
    shapes = [W.shape for W, _ in read.layers]
    assert shapes == [(4, 4), (256, 4), (256, 256), (4, 256), (2, 4), (2, 2)]
    assert [a.name for a in read.activations] == ["identity", "tanh", "tanh", "identity", "tanh"]
    assert np.array_equal(read.layers[0][0], np.diag([0.01, 0.01, 2.0, 2.0]).astype(np.float32))
    assert np.array_equal(read.layers[-1][0], np.eye(2))  # the final tanh, then the identity
    rng = np.random.default_rng(1)
    ys = rng.uniform(-1, 1, (40, 4)) * [100, 100, 0.3, 0.3]
    _against_reference(DOCKING, 4, 2, ys, "input_1", (1, 4))


@pytest.mark.slow
def test_acc_spec_undoes_the_files_mean_and_supplies_the_constant_inputs():
    """The spec's network sees (v_set, T_gap, v_ego, D_rel, v_rel) = (30, 1.4, ...), as the
    benchmark's .mat network does: the file's mean of ones is cancelled by the spec's offset."""
    spec = load_spec(ROOT / "specs" / "arch-acc.yaml")
    read = read_policy(ACC, n_in=5, n_out=1)
    plain = make_policy(list(read.layers), activation=list(read.activations))  # no offset at all
    x = np.array([[43.3, 20.0, 0.0, 20.0, 0.0], [38.0, 21.0, 0.1, 19.5, -0.2]])
    y = x @ spec.plant.C.T
    truth = plain(np.column_stack([np.full(2, 30.0), np.full(2, 1.4), x[:, 3], x[:, 0], x[:, 1] - x[:, 3]]))
    np.testing.assert_allclose(spec.problem.policy(y), truth, rtol=0, atol=1e-12)


@pytest.mark.slow
def test_docking_loop_is_unstable_at_its_rest_point():
    spec = load_spec(ROOT / "specs" / "arch-docking.yaml")
    problem = spec.problem
    cert = METHODS["alg1"](problem, prepare(problem))
    assert cert.status == "inconclusive"
    assert "the policy's linearisation at x* is unstable (rho 1.17)" in cert.reason
