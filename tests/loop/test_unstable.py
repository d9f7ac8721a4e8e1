"""A loop whose policy does not stabilise its own equilibrium: said in so many words, and what
a sign attack and a Monte Carlo run reach instead shown beside the (absent) bounds."""

from __future__ import annotations

import json
from collections import OrderedDict

import pytest
import torch

from nncert_cli import api


def write_spec(tmp_path, gain: float):
    """x+ = 1.1 x + u, u = clip(gain x, -1, 1) (a ReLU pair, affine around 0): for gain -2.5 the
    linearisation at x* = 0 has a_cl = -1.4, and the saturation keeps a bounded oscillation."""
    sd = OrderedDict(
        [
            ("0.weight", torch.tensor([[1.0], [-1.0]], dtype=torch.float64)),
            ("0.bias", torch.ones(2, dtype=torch.float64)),
            ("2.weight", torch.tensor([[gain / 2, -gain / 2]], dtype=torch.float64)),
            ("2.bias", torch.zeros(1, dtype=torch.float64)),
        ]
    )
    torch.save(sd, tmp_path / "p.pt")
    (tmp_path / "s.yaml").write_text(
        "plant: {A: [[1.1]], B: [[1.0]], D_w: [[1.0]]}\nlimits: {x: [3.0]}\nattack: {w_inf: 0.05}\n"
        "policy: {file: p.pt, activation: relu, output: {clip: [-1.0, 1.0]}}\n"
    )
    return tmp_path / "s.yaml"


@pytest.mark.parametrize("method", ["alg1", "support", "tight"])
def test_unstable_linearisation_is_named_and_observed(tmp_path, method):
    result = api.certify(write_spec(tmp_path, -2.5), method=method)
    doc = result.to_dict()
    assert doc["status"] == "inconclusive"
    assert doc["reason"] == (
        "no stabilising K: the policy's linearisation at x* is unstable (rho 1.4); no certificate around x*"
    )
    obs = doc["observed"]
    for run in ("sign_attack", "montecarlo"):
        lo, hi = obs[run]["range"]["x"]["lower"][0], obs[run]["range"]["x"]["upper"][0]
        # a bounded oscillation about x* = 0 (the saturation holds it), wider than the attack level
        assert -1.0 < lo < -0.3 and 0.3 < hi < 1.0, (run, lo, hi)
        assert obs[run]["range"]["u"]["upper"][0] == pytest.approx(1.0)  # the control saturates
        assert obs[run]["violations"] == []


def test_a_stabilising_policy_has_no_observations(tmp_path):
    doc = api.certify(write_spec(tmp_path, -0.5)).to_dict()
    assert doc["status"] == "certified" and "observed" not in doc


def test_certify_table_shows_the_observations(cli, tmp_path):
    result = cli("certify", str(write_spec(tmp_path, -2.5)))
    assert result.exit_code == 1
    assert "sign attack reaches" in result.stdout and "Monte Carlo reaches" in result.stdout
    assert "observations, not bounds" in result.stdout
    doc = json.loads(cli("certify", str(write_spec(tmp_path, -2.5)), "--json").stdout)
    assert "observed" in doc


def test_front_door_results_have_a_short_repr(tmp_path):
    spec = write_spec(tmp_path, -0.5)
    text = repr(api.certify(spec))
    assert text == "<CertifyResult s: alg1 at w_inf = 0.05 physical units, certified (invariant box found)>"
    sweep = repr(api.attack(spec, horizon=50))
    assert sweep.startswith("<SweepResult s attack: 1 target(s), worst x0 (peak ") and sweep.endswith(
        "no limit broken>"
    )
    assert len(repr(api.bisect(spec, 3.0, methods="alg1", tol=0.1))) < 100
