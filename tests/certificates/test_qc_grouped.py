"""The grouped form of the qc certificate for wide networks (certificates/qc_grouped.py).

The sound bounds it rests on (the Jacobian interval and the CROWN remainder over a box) against
sampled points; a wide network certified in the grouped form, and its proof failing where the
remainder bound, a sector radius or the box is corrupted; random wide loops attacked at their
certified level (the slow tier).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from nncert_cli.certificates import qc, qc_grouped
from nncert_cli.certificates.qc import qc_certificate
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Limits, Problem
from nncert_cli.loop.setup import prepare
from nncert_cli.policy.network import make_policy

pytest.importorskip("cvxpy")


def wide_loop(seed: int, width: int = 32, activation: str = "tanh", clip: float | None = 0.4) -> Problem:
    """A stable random plant, a one-hidden-layer network of `width` neurons (more than qc's
    per-neuron limit of 24) near a small stabilising gain, often clipped, pi(0) != 0."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 3))
    A = rng.normal(size=(n, n))
    A *= rng.uniform(0.4, 0.9) / max(np.abs(np.linalg.eigvals(A)).max(), 1e-9)
    B = rng.normal(size=(n, 1))
    W1 = rng.normal(size=(width, n))
    b1 = rng.normal(size=width) * 0.3
    W2 = rng.normal(size=(1, width)) * 0.3 / np.sqrt(width)
    b2 = rng.normal(size=1) * 0.02
    policy = make_policy([(W1, b1), (W2, b2)], activation=activation, clip=None if clip is None else ([-clip], [clip]))
    plant = make_plant(A, B, B_w=rng.normal(size=(n, 1)) * 0.5, D_w=rng.normal(size=(n, 1)) * 0.5)
    return Problem(plant, policy, Limits.none(plant), float(rng.uniform(0.2, 1.0)))


def test_jacobian_interval_and_remainder_contain_sampled_values():
    problem = wide_loop(0)
    pi = prepare(problem).pi_tilde
    box = np.full(pi.n_in, 1.5)
    J_lo, J_hi = qc_grouped.jacobian_interval(pi, box)
    g = qc_grouped.relaxation(pi, box)
    e = np.random.default_rng(1).uniform(-1.0, 1.0, size=(4000, pi.n_in)) * box
    pre = qc_grouped.pre_clip(pi, g.v0)
    J = pre.jacobian(e)
    assert np.all(J_lo <= J)
    assert np.all(J - J_hi <= 0.0)
    d = pre(e) - e @ g.K.T
    assert np.all(np.abs(d) <= g.delta)
    # mean value theorem: v(e) - v(0) = G e with |G - K| <= r elementwise
    slack = g.r @ np.abs(e).T + g.eps0[:, None]
    moved = np.abs(pre(e) - pre(np.zeros((1, pi.n_in))) - e @ g.K.T).T
    assert np.all(moved <= slack)
    # not vacuous: the remainder is attained to within a few times
    assert np.max(np.abs(d)) >= 0.2 * g.delta.max()


def _captured(problem: Problem, monkeypatch):
    """(ctx, sol, state) of the grouped certificate's passing exact check."""
    seen = {}
    original = qc_grouped.verify_grouped

    def spy(ctx, sol, state):
        out = original(ctx, sol, state)
        if out[0] is None:
            seen.update(ctx=ctx, sol=sol, state=state)
        return out

    monkeypatch.setattr(qc_grouped, "verify_grouped", spy)
    cert = qc_certificate(problem)
    assert cert.certified, cert.reason
    assert cert.extras["form"] == "grouped"
    return seen["ctx"], seen["sol"], seen["state"]


@pytest.mark.slow
def test_wide_network_certifies_grouped_and_corruptions_fail(monkeypatch):
    ctx, sol, state = _captured(wide_loop(0), monkeypatch)
    assert qc_grouped.verify_grouped(ctx, sol, state)[0] is None
    g = state.grouped
    # A smaller box is a different relaxation (its lines): some claim must fail.
    bad = replace(g, box=g.box * 0.5)
    ctx.net = qc_grouped.grouped_net(ctx.setup.pi_tilde, bad)
    assert qc_grouped.verify_grouped(ctx, sol, replace(state, grouped=bad))[0] is not None
    # The LMI's own remainder differing from the one claimed is refused.
    ctx.net = qc_grouped.grouped_net(ctx.setup.pi_tilde, g)
    failed = qc_grouped.verify_grouped(ctx, sol, replace(state, grouped=replace(g, delta=g.delta * 2.0)))[0]
    assert failed is not None and "not the one in the LMI" in failed


@pytest.mark.slow
@pytest.mark.parametrize("field, name", [("delta", "delta"), ("r", "sector radius")])
def test_a_corrupted_relaxation_fails_the_proof(monkeypatch, field, name):
    """The fixed point fed a remainder bound or sector radius 30% below the sound one: the SDP
    and the exact LMI agree with it, and the recomputed bound over the box refuses it."""
    original = qc_grouped.relaxation

    def corrupted(pi, box):
        g = original(pi, box)
        return replace(g, **{field: getattr(g, field) * 0.7})

    monkeypatch.setattr(qc_grouped, "relaxation", corrupted)
    cert = qc_certificate(wide_loop(0))
    assert not cert.certified
    assert f"grouped {name} is below its bound" in cert.reason, cert.reason


@pytest.mark.slow
def test_narrow_network_keeps_the_neuron_form():
    problem = wide_loop(0, width=6)
    cert = qc_certificate(problem)
    assert "form" not in cert.extras
    assert qc_certificate(problem, form="neurons").status == cert.status


def _attacked_inside(problem: Problem, cert) -> None:
    from nncert_cli.attacks.search import AttackSettings, attack

    settings = AttackSettings(pgd_steps=6, adjoint_steps=3, square_freqs=6, square_phases=2)
    for i in range(problem.plant.n):
        for name in ("sign", "best"):
            res = attack(problem, ("x", i), name, T=200, settings=settings)
            assert res.max_deviation <= cert.x_bar[i], (name, i, res.max_deviation, cert.x_bar[i])


@pytest.mark.slow
def test_wide_random_loops_attacked_at_their_certified_level():
    """Each wide loop at the largest of w, 2w, 4w, 8w the grouped form certifies (where the
    Tanh / ReLU neurons leave their linear piece and the clip acts), attacked there."""
    certified = 0
    for seed in range(6):
        for activation in ("tanh", "relu"):
            problem = wide_loop(seed, activation=activation)
            if not prepare(problem).rho_d < 1.0:
                continue
            best = None
            for factor in (1.0, 2.0, 4.0, 8.0):
                level = replace(problem, w_inf=problem.w_inf * factor)
                cert = qc_certificate(level, form="grouped")
                if not cert.certified:
                    break
                best = (level, cert)
            if best is not None:
                certified += 1
                _attacked_inside(*best)
    assert certified >= 6


def test_unknown_form_is_refused():
    with pytest.raises(ValueError, match="form"):
        qc_certificate(wide_loop(0), form="both")
    assert qc.MAX_NONLINEAR < 32
