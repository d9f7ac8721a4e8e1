"""Plants as engineers keep them: continuous-time models (zero-order hold) and matrices in files."""

from __future__ import annotations

import json

import control
import numpy as np
import pytest
import scipy.io

from nncert_cli.loop.cartpole import CartPoleParams
from nncert_cli.spec.loader import load_spec


def continuous_cartpole(p: CartPoleParams = CartPoleParams()):
    """x' = A x + B u of the cart-pole linearised upright (the continuous model behind Appendix B)."""
    g, M, m, l = p.g, p.M, p.m, p.l
    A = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, -3.0 * m * g / (4.0 * M + m), 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, 0.0, 3.0 * (M + m) * g / ((4.0 * M + m) * l), 0.0],
        ]
    )
    B = np.array([[0.0], [4.0 / (4.0 * M + m)], [0.0], [-3.0 / ((4.0 * M + m) * l)]])
    return A, B


def test_continuous_spec_certifies_exactly_like_its_c2d(tmp_path, make_case, cli):
    A, B = continuous_cartpole()
    B_w = np.array([[0.0], [0.1], [0.0], [0.0]])  # an attack on the state, held over a sample too
    dt = 0.02
    cont = make_case(
        tmp_path / "c",
        spec={
            "plant": {
                "A": A.tolist(),
                "B": B.ravel().tolist(),
                "B_w": B_w.ravel().tolist(),
                "continuous": True,
                "dt": dt,
            }
        },
    )
    sysd = control.c2d(control.ss(A, np.hstack([B, B_w]), np.eye(4), np.zeros((4, 2))), dt, method="zoh")
    Ad, Bd = np.asarray(sysd.A), np.asarray(sysd.B)
    disc = make_case(
        tmp_path / "d",
        spec={"plant": {"A": Ad.tolist(), "B": Bd[:, :1].ravel().tolist(), "B_w": Bd[:, 1:].ravel().tolist()}},
    )
    # ZOH of the cart-pole: A_d = I + A dt + A^2 dt^2 / 2 + ... is close to the Euler model of Appendix B.
    assert np.abs(Ad - (np.eye(4) + A * dt)).max() < 1e-2
    for method in ("alg1", "support", "lemma1"):
        a = json.loads(cli("certify", cont, "--method", method, "--json").stdout)
        b = json.loads(cli("certify", disc, "--method", method, "--json").stdout)
        shown = a.pop("plant")
        assert shown["continuous"] is True and shown["dt"] == dt
        np.testing.assert_array_equal(np.array(shown["A"]), Ad)
        np.testing.assert_array_equal(np.array(shown["B_w"]), Bd[:, 1:])
        assert a == b  # the same certificate, bit for bit
    assert "plant" not in b


@pytest.mark.parametrize(
    "plant, message",
    [
        ({"continuous": True, "dt": 0.0}, "plant.dt: expected a positive number, got 0"),
        ({"continuous": True, "dt": -0.1}, "plant.dt: expected a positive number, got -0.1"),
        ({"continuous": True}, "plant.dt: a continuous-time plant needs the sample time dt"),
        ({"dt": 0.1}, "plant.dt: only a continuous-time plant"),
        ({"continuous": "yes", "dt": 0.1}, "plant.continuous: expected true or false"),
        ({"continuous": True, "dt": 1e300}, "is not finite"),
    ],
)
def test_bad_continuous_plants_exit_2(tmp_path, make_case, cli, plant, message):
    result = cli("certify", make_case(tmp_path, spec={"plant": plant}), "--json")
    assert result.exit_code == 2
    assert "\n" not in result.stderr.strip() and message in result.stderr, result.stderr


def test_matrices_from_npz_npy_and_mat_certify_like_inline_lists(tmp_path, make_case, cli):
    inline = make_case(tmp_path / "inline")
    spec = load_spec(inline)
    A, B, D_w = spec.plant.A, spec.plant.B, spec.plant.D_w
    files = tmp_path / "files"
    files.mkdir()
    np.savez(files / "plant.npz", A=A, B=B)
    np.save(files / "D_w.npy", D_w.ravel())  # a 1-D array is a column, like a flat list
    scipy.io.savemat(files / "model.mat", {"B": B, "A": A})
    for spelled in (
        {"A": {"file": "plant.npz", "key": "A"}, "B": {"file": "plant.npz", "key": "B"}, "D_w": {"file": "D_w.npy"}},
        {"A": {"file": "model.mat", "key": "A"}, "B": {"file": "model.mat", "key": "B"}},
    ):
        path = make_case(files, spec={"plant": spelled}, name="fromfile")
        a = cli("certify", inline, "--json")
        b = cli("certify", path, "--json")
        assert a.exit_code == b.exit_code == 0
        assert json.loads(a.stdout) == json.loads(b.stdout)


@pytest.mark.parametrize(
    "entry, make, message",
    [
        ({"file": "missing.npz", "key": "A"}, None, "matrix file of plant.A not found"),
        ({"file": "m.npz"}, "npz2", "holds 2 arrays (A, B): say which with `key`"),
        ({"file": "m.npz", "key": "Q"}, "npz2", "has no array 'Q' (found: A, B)"),
        ({"file": "m.npy", "key": "A"}, "npy", "holds one array: drop `key`"),
        ({"file": "m.npy"}, "npy3", "expected a matrix, got an array of shape (2, 2, 2)"),
        ({"file": "m.npy"}, "npyc", "expected real numbers"),
        ({"file": "m.npy"}, "npyobj", "need unpickling"),
        ({"file": "m.npy"}, "npyshape", "A: expected 4x4, got 4x3"),
        ({"file": "m.txt"}, None, "unknown matrix file type '.txt'"),
        ({"file": "m.mat", "key": "A"}, "junk", "is not a readable .mat file"),
        ({"file": "m.npz", "key": "A"}, "junknpz", "is not a readable .npz archive"),
        ({"file": "m.npy", "rows": 2}, None, "unknown key 'rows'"),
        ({"key": "A"}, None, "expected a matrix (a list of rows) or {file: ..., key: ...}"),
        ({"file": "m.npy"}, "npynan", "A: entries must be finite numbers"),
    ],
)
def test_bad_matrix_files_exit_2_with_one_line(tmp_path, make_case, cli, entry, make, message):
    d = tmp_path
    if make == "npz2":
        np.savez(d / "m.npz", A=np.eye(4), B=np.ones((4, 1)))
    elif make == "npy":
        np.save(d / "m.npy", np.eye(4))
    elif make == "npy3":
        np.save(d / "m.npy", np.zeros((2, 2, 2)))
    elif make == "npyc":
        np.save(d / "m.npy", np.eye(4) * (1 + 1j))
    elif make == "npyobj":
        np.save(d / "m.npy", np.array([object()] * 4), allow_pickle=True)
    elif make == "npyshape":
        np.save(d / "m.npy", np.ones((4, 3)))
    elif make == "npynan":
        np.save(d / "m.npy", np.full((4, 4), np.nan))
    elif make == "junk":
        (d / "m.mat").write_bytes(b"not a mat file at all")
    elif make == "junknpz":
        (d / "m.npz").write_bytes(b"PK\x03\x04 truncated")
    result = cli("certify", make_case(d, spec={"plant": {"A": entry}}), "--json")
    assert result.exit_code == 2, result.output
    line = result.stderr.strip()
    assert "\n" not in line and message in line, line
