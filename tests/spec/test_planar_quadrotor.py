"""The planar-quadrotor specs (specs/planar-quadrotor*.yaml): they load as the model says and
certify at a small attack level."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from nncert_cli.certificates.support import support_certificate
from nncert_cli.spec.loader import load_spec

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "examples" / "planar_quadrotor"))
import model  # noqa: E402

SPECS = ("planar-quadrotor.yaml", "planar-quadrotor-trained.yaml")


@pytest.mark.parametrize("name", SPECS)
def test_the_spec_is_the_model(name):
    spec = load_spec(ROOT / "specs" / name)
    A, B = model.discrete()
    # The spec's continuous model through its zero-order hold equals model.py's.
    np.testing.assert_allclose(spec.plant.A, A, rtol=0, atol=1e-12)
    np.testing.assert_allclose(spec.plant.B, B, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(spec.plant.D_w, model.D_W)
    assert spec.plant.q == 2 and spec.plant.n == 6 and spec.plant.m == 2
    assert spec.policy.n_in == 6 and spec.policy.n_out == 2
    np.testing.assert_allclose(spec.problem.limits.u, [5.0, 0.5])


@pytest.mark.parametrize("name", SPECS)
def test_the_spec_certifies_a_small_attack(name):
    spec = load_spec(ROOT / "specs" / name)
    cert = support_certificate(spec.with_w(0.01).problem)
    assert cert.certified, cert.reason
    # The spoofing moves px by about the attack level (|x| bounds scale with w, not beyond).
    assert 0.01 <= cert.x_bar[0] <= 0.1, cert.x_bar
    assert not support_certificate(spec.with_w(1.0).problem).certified  # the attack breaks 0.5 m at ~0.45
