"""Which nonlinearity binds: the neuron or clip that first leaves its linear piece, and where."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from nncert_cli.certificates.methods import METHODS
from nncert_cli.levels.binding import advice, first_to_leave
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Limits, Problem
from nncert_cli.loop.setup import prepare
from nncert_cli.policy.network import make_policy


def loop(bias: float) -> Problem:
    # x+ = 0.5 x + w (the control does not feed back), y = x + w: |e| <= 3 w. pi(y) = clip(2 relu(y + bias)
    # - 2 bias, -1, 1) = 2 y near 0: its neuron leaves its piece at e = -bias (w = bias / 3), the
    # clip at 2 e = 1 (w = 1/6).
    plant = make_plant([[0.5]], [[0.0]], B_w=[[1.0]], D_w=[[1.0]])
    layers = [(np.array([[1.0]]), np.array([bias])), (np.array([[2.0]]), np.array([-2.0 * bias]))]
    policy = make_policy(layers, clip=(np.array([-1.0]), np.array([1.0])))
    return Problem(plant, policy, Limits.none(plant), 0.1)


@pytest.mark.parametrize(
    ("bias", "what", "level"), [(0.3, "neuron 0 of hidden layer 1 (relu)", 0.1), (1.0, "the output clip", 1 / 6)]
)
def test_the_first_piece_left_and_its_level_are_the_hand_derived_ones(bias, what, level):
    problem = loop(bias)
    found = first_to_leave(lambda w: replace(problem, w_inf=w), prepare(problem))
    assert found["what"].startswith(what)
    assert found["level"] == pytest.approx(level, rel=1e-6)


def test_the_shipped_acc_is_bound_by_its_clip_where_its_certificates_stop():
    from nncert_cli.spec.loader import load_spec

    spec = load_spec("specs/acc.yaml")
    found = first_to_leave(lambda w: spec.with_w(w).problem, prepare(spec.problem))
    assert found["what"].startswith("the output clip")
    assert 0.40 < found["level"] < 0.50  # alg1/support/tight stop at 0.444 (docs/gallery.md)


DC_MOTOR = "specs/dc-motor-ppo.yaml"


def test_tight_past_its_edge_on_the_dc_motor_keeps_the_jacobian_and_says_why():
    # Past w = 0.026 the reachable set reaches the +-12 V clip and the free residual grows with
    # the set. A K fitted over the set the estimate ran to (ten times the limit, the network
    # saturated over most of it) was a gain of -12 against the network's -119 near x*, and the
    # answer read "bound exceeds its limit by 361%" from an iterate that bounds nothing.
    from nncert_cli import api

    res = api.certify(DC_MOTOR, w=0.03, method="tight")
    assert res.status == "not_certified"
    assert res.certificate.K[0, 0] < -100.0  # the Jacobian, -119
    assert res.reason.startswith("no invariant set inside the limits")
    assert res.to_dict()["advice"]["binds"]["what"].startswith("the output clip")


def test_a_useless_certificate_names_the_method_whose_bounds_are_far_tighter(monkeypatch):
    # A certificate whose bounds are 1e20 times too big is still sound, and useless: certify must
    # say which method to use instead.
    from dataclasses import replace as dc_replace

    from nncert_cli import api
    from nncert_cli.certificates import methods

    real = methods.METHODS["alg1"]

    def useless(problem, setup, K=None):
        cert = real(problem, setup)
        return dc_replace(cert, x_bar=cert.x_bar * 1e20, y_bar=cert.y_bar * 1e20)

    monkeypatch.setitem(api.METHODS, "alg1", useless)
    res = api.certify("specs/acc.yaml", method="alg1")
    assert res.certified
    use = res.to_dict()["advice"]["use"]
    assert use["method"] == "support" and use["factor"] > 1e19
    plain = api.certify("specs/acc.yaml", method="support")
    assert "advice" not in plain.to_dict()


@pytest.mark.slow
def test_bisect_says_what_binds_where_the_gap_is_large():
    from nncert_cli import api

    doc = api.bisect("specs/acc.yaml", 5.0, methods=["support", "attack"]).to_dict()
    (entry,) = doc["results"]
    assert entry["gap_ratio"] > 2.0
    assert entry["binds"]["what"].startswith("the output clip") and "advice" in entry["binds"]


def test_advice_names_cells_on_few_states_and_qc_past_them():
    binding = {"what": "the output clip", "level": 0.45}
    few = advice(binding, ["alg1"], list(METHODS), 3)
    assert "--method cells" in few and "the output clip" in few
    assert "--method qc" in advice(binding, ["alg1"], list(METHODS), 6)
    assert "--method qc" in advice(binding, ["alg1", "cells"], list(METHODS), 3)  # cells already run
