"""Overflow on valid input: a stable plant with entries of 1e200, and a policy with
weights of 1e200. Each is `inconclusive` with a reason (or exit 2 where nothing can be built on
it, as the sign attack on an infinite K), never exit 3, and never a numpy warning."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import relu_policy, write_case

from nncert_cli.attacks.search import attack
from nncert_cli.certificates.methods import METHODS
from nncert_cli.errors import NumericError
from nncert_cli.loop.transfer import TailBoundError, loop_response, spectral_radius
from nncert_cli.spec.loader import load_spec

REPO = Path(__file__).resolve().parents[2]


def huge_plant_case(tmp_path: Path) -> Path:
    """x0 <- 1e200 x1 <- 1e200 x2: triangular, so stable (rho 0.5), but A^2 holds 1e400."""
    A = 0.5 * np.eye(4)
    A[0, 1] = A[1, 2] = 1e200
    return write_case(
        tmp_path / "plant", spec={"plant": {"A": A.tolist(), "B": [0.0, 0.0, 0.0, 1.0]}}, K=np.zeros((1, 4))
    )


def huge_policy_case(tmp_path: Path) -> Path:
    """Both layers scaled by 1e200: the network's Jacobian (and so K_d) is 1e400 = inf."""
    state = relu_policy()
    state["0.weight"] *= 1e200
    state["2.weight"] *= 1e200
    return write_case(tmp_path / "policy", state_dict=state)


def test_overflowing_powers_raise_the_tail_bound_error_not_linalg(tmp_path):
    plant = load_spec(huge_plant_case(tmp_path)).plant
    assert spectral_radius(plant.A) == pytest.approx(0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(TailBoundError, match="overflow float64"):
            loop_response(plant, np.zeros((1, 4)))


def test_spectral_radius_of_an_overflowed_matrix_is_inf():
    assert spectral_radius(np.array([[np.inf, 0.0], [0.0, 0.5]])) == np.inf
    assert spectral_radius(np.array([[np.nan]])) == np.inf


@pytest.mark.parametrize("method", sorted(METHODS))
@pytest.mark.parametrize("which", ["plant", "policy"])
def test_library_gives_inconclusive_with_a_reason_and_no_warning(which, method, tmp_path):
    spec = load_spec((huge_plant_case if which == "plant" else huge_policy_case)(tmp_path))
    from nncert_cli.loop.setup import prepare

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a numpy RuntimeWarning fails the test
        cert = METHODS[method](spec.problem, prepare(spec.problem))
    assert cert.status == "inconclusive" and not cert.certified
    assert "overflow" in cert.reason, cert.reason


def test_sign_attack_on_an_infinite_k_is_an_input_error(tmp_path):
    spec = load_spec(huge_policy_case(tmp_path))
    with pytest.raises(NumericError, match="overflows float64"):
        attack(spec.problem, spec.watch, "sign")


@pytest.mark.parametrize("method", sorted(METHODS))
@pytest.mark.parametrize("which", ["plant", "policy"])
def test_cli_certify_json_is_inconclusive_without_a_warning(which, method, tmp_path, cli):
    """Every method, in-process with every RuntimeWarning an error (numpy's overflow warnings are)."""
    case = (huge_plant_case if which == "plant" else huge_policy_case)(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        result = cli("certify", case, "--json", "--method", method)
    assert result.exit_code == 1, result.output
    assert result.stderr == ""
    doc = json.loads(result.stdout)
    assert doc["status"] == "inconclusive" and "overflow" in doc["reason"]


@pytest.mark.parametrize("which", ["plant", "policy"])
def test_cli_certify_json_is_inconclusive_with_nothing_on_stderr(which, tmp_path):
    """The same through a real process, where -W error reaches every warning from the start."""
    method = "alg1"
    case = (huge_plant_case if which == "plant" else huge_policy_case)(tmp_path)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run(
        [
            sys.executable,
            "-W",
            "error::RuntimeWarning",
            "-m",
            "nncert_cli",
            "certify",
            str(case),
            "--json",
            "--method",
            method,
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr == ""
    doc = json.loads(proc.stdout)
    assert doc["status"] == "inconclusive" and "overflow" in doc["reason"]


def test_cli_attack_on_an_infinite_k_exits_2_in_one_line(cli, tmp_path):
    result = cli("attack", huge_policy_case(tmp_path), "--json")
    assert result.exit_code == 2 and result.stdout == ""
    message = result.stderr.strip()
    assert "\n" not in message and message.startswith("Error: ") and "float64" in message


def test_a_level_or_limit_that_overflows_in_physical_units_is_refused(make_case, tmp_path, cli):
    """1e300 units of 1e10 is 1e310: no float64; a limit would silently become no limit at all."""
    from nncert_cli.errors import SpecError

    big_unit = {"units": {"scale": 1e10, "name": "big"}}
    with pytest.raises(SpecError, match="attack.w_inf: .* overflow float64"):
        load_spec(make_case(tmp_path / "w", spec={**big_unit, "attack": {"w_inf": 1e300}}))
    with pytest.raises(SpecError, match=r"limits.x\[2\]: .* overflow float64"):
        load_spec(make_case(tmp_path / "l", spec={**big_unit, "limits": {"x": {"theta": 1e300}}}))
    case = make_case(tmp_path / "ok", spec=big_unit)
    for option in ("--w", "--xlim"):
        result = cli("certify", case, option, "1e300", "--json")
        assert result.exit_code == 2 and result.stdout == ""
        assert f"Invalid value for '{option}': 1e+300 spec units of 1e+10 overflow float64" in result.stderr
