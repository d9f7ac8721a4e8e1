"""`nncert certify` and `nncert bisect` on the shipped cart-pole: JSON keys, exit codes, units."""

import json
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.cli.main import main
from nncert_cli.spec.loader import default_spec_path, load_spec

REQUIRED = {"schema", "status", "reason", "w_inf", "iterations", "bounds", "limits", "K", "equilibrium"}


def run(*args):
    result = CliRunner().invoke(main, list(args))
    return result.exit_code, result.stdout, result.stderr


def certify_json(*args):
    code, out, _ = run("certify", "--json", *args)
    return code, json.loads(out)


def test_certify_json_has_the_documented_keys_and_agrees_with_the_library():
    code, doc = certify_json("--w", "0.5")
    assert doc.keys() >= REQUIRED
    assert doc["schema"] == "nncert/certify/v1"
    assert doc["status"] == "certified" and code == 0
    assert set(doc["bounds"]) == {"x", "y", "u"}
    spec = load_spec(default_spec_path()).with_w(0.5)
    cert = algorithm1(spec.problem)
    assert doc["bounds"]["x"] == pytest.approx(list(cert.x_bar / spec.scale), rel=1e-12)
    assert doc["limits"]["x"][2] == 50.0 and doc["limits"]["x"][0] is None


def test_angle_bound_grows_with_the_attack_level():
    angles = [certify_json("--w", str(w))[1]["bounds"]["x"][2] for w in (0.1, 0.3, 0.6)]
    assert angles[0] < angles[1] < angles[2]


def test_not_certified_exits_one_and_names_the_limit():
    code, doc = certify_json("--w", "1000")
    assert code == 1 and doc["status"] == "not_certified"
    assert doc["reason"].startswith("x[2] (theta) bound exceeds its limit by ")
    bound, limit = doc["watch"]["bound"], doc["watch"]["limit"]
    assert doc["reason"].endswith(f"by {100 * (bound / limit - 1):.3g}%")


def test_table_goes_to_stdout_and_stderr_stays_empty():
    code, out, err = run("certify", "--w", "0.5")
    assert code == 0 and err == "" and "certified" in out and "bound" in out


def test_shipped_spec_file_matches_the_packaged_one():
    a, b = load_spec("specs/cartpole.yaml"), load_spec(default_spec_path())
    assert a.policy_file.resolve() == b.policy_file.resolve()
    assert np.array_equal(a.plant.A, b.plant.A) and a.scale == b.scale and a.watch == b.watch
    assert np.array_equal(a.problem.limits.x, b.problem.limits.x)


def test_equilibrium_of_the_shipped_policy_is_found():
    doc = certify_json("--w", "0.5")[1]
    assert doc["equilibrium"]["converged"] is True
    assert doc["rho"] < 1


def test_bisect_json_lemma1_never_beats_alg1_on_the_shipped_policy():
    code, out, _ = run("bisect", "--xlim", "50", "--method", "alg1,lemma1,lemma1-sampled", "--json")
    assert code == 0
    doc = json.loads(out)
    (entry,) = doc["results"]
    assert entry["x_lim"] == 50.0
    methods = entry["methods"]
    assert methods["alg1"]["w_star"] >= methods["lemma1"]["w_star"] > 0
    assert methods["alg1"]["w_star"] >= methods["lemma1-sampled"]["w_star"]
    assert methods["lemma1"]["gamma_kind"] == "certified" and methods["lemma1-sampled"]["gamma_kind"] == "sampled"
    # The returned level re-certifies.
    code, doc = certify_json("--w", repr(methods["alg1"]["w_star"]), "--xlim", "50")
    assert doc["status"] == "certified"


def test_module_entry_point_runs():
    proc = subprocess.run(
        [sys.executable, "-m", "nncert_cli", "certify", "--w", "0.5", "--json"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0 and json.loads(proc.stdout)["status"] == "certified"


def test_shipped_sb3_zip_is_the_same_actor_as_the_state_dict():
    from nncert_cli.policy.readers.files import read_layers

    data = default_spec_path().parent
    from_zip = read_layers(data / "cartpole_ppo.zip", n_in=4, n_out=1)
    from_pt = read_layers(data / "cartpole_policy.pt", n_in=4, n_out=1)
    assert [W.shape for W, _ in from_zip] == [(16, 4), (16, 16), (1, 16)]
    for (Wz, bz), (Wp, bp) in zip(from_zip, from_pt):
        # The exported state dict is the float64 copy of SB3's float32 actor.
        assert np.allclose(Wz, Wp, rtol=1e-6, atol=1e-7) and np.allclose(bz, bp, rtol=1e-6, atol=1e-7)
