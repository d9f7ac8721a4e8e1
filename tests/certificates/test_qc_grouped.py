"""The wide-network forms of the qc certificate: tiles (qc_tiles.py) and sectors (qc_grouped.py).

The sound bounds they rest on (the tiles' cover and CROWN bounds, the Jacobian interval and the
remainder over a box) against exact sums and sampled points; a wide network certified in each
form, and its proof failing where a tile, the remainder bound, a sector radius or the box is
corrupted; random wide loops attacked at their certified level (the slow tier).
"""

from __future__ import annotations

from dataclasses import replace
from fractions import Fraction

import numpy as np
import pytest

from nncert_cli.certificates import qc, qc_grouped, qc_tiles
from nncert_cli.certificates.quadratic import qc_certificate
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Limits, Problem
from nncert_cli.loop.setup import prepare
from nncert_cli.policy.network import make_policy

pytest.importorskip("cvxpy")


@pytest.fixture(autouse=True)
def few_tiles(monkeypatch):
    """8 tiles instead of 32: the small loops here need no more, and each tile is an LMI."""
    monkeypatch.setattr(qc_tiles, "TILES", 8)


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
    cert = qc_certificate(problem, form="grouped")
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
    cert = qc_certificate(wide_loop(0), form="grouped")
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
@pytest.mark.parametrize("form", ["tiles", "grouped"])
def test_wide_random_loops_attacked_at_their_certified_level(form):
    """Each wide loop at the largest of w, 2w, 4w, 8w the form certifies (where the Tanh / ReLU
    neurons leave their linear piece and the clip acts), attacked there."""
    certified = 0
    for seed in range(4):
        for activation in ("tanh", "relu"):
            problem = wide_loop(seed, activation=activation)
            if not prepare(problem).rho_d < 1.0:
                continue
            best = None
            for factor in (1.0, 2.0, 4.0, 8.0):
                level = replace(problem, w_inf=problem.w_inf * factor)
                cert = qc_certificate(level, form=form)
                if not cert.certified:
                    break
                best = (level, cert)
            if best is not None:
                certified += 1
                _attacked_inside(*best)
    assert certified >= 4


def test_tiles_cover_the_box_and_bound_the_network():
    problem = wide_loop(1)
    pi = prepare(problem).pi_tilde
    box = np.full(pi.n_in, 2.0)
    tiles = qc_tiles.tiles_of(pi, box, count=24)
    assert len(tiles) == 24
    # Inside the box, and (bisection: disjoint interiors) of total volume the box's, exactly.
    assert all(np.all(t.lo >= -box) and np.all(t.hi <= box) for t in tiles)
    volume = sum(np.prod([Fraction(h) - Fraction(lo) for lo, h in zip(t.lo, t.hi)]) for t in tiles)
    assert volume == np.prod([2 * Fraction(b) for b in box])
    # Deterministic: the proof regenerates them.
    again = qc_tiles.tiles_of(pi, box, count=24)
    assert all(qc_tiles._same(a, b) for a, b in zip(tiles, again))
    pre = qc_grouped.pre_clip(pi, np.zeros(1))
    rng = np.random.default_rng(2)
    for t in tiles:
        e = rng.uniform(t.lo, t.hi, size=(200, t.lo.size))
        v = pre(e)
        assert np.all(v <= e @ t.K_U.T + t.b_U) and np.all(e @ t.K_L.T + t.b_L <= v)
        assert np.all(t.v_lo <= v) and np.all(v - t.v_hi <= 0.0)
        d_lo, d_hi = t.d_range()
        d = v - t.v0 - e @ t.K.T
        assert np.all(d_lo <= d) and np.all(d - d_hi <= 0.0)


@pytest.mark.slow
def test_wide_network_certifies_with_tiles_and_a_corrupted_tile_fails(monkeypatch):
    seen = {}
    original = qc_tiles.verify_tiled

    def spy(ctx, sol, pieces, box):
        out = original(ctx, sol, pieces, box)
        if out[0] is None:
            seen.update(ctx=ctx, sol=sol, pieces=pieces, box=box)
        return out

    monkeypatch.setattr(qc_tiles, "verify_tiled", spy)
    cert = qc_certificate(wide_loop(0))
    assert cert.certified, cert.reason
    assert cert.extras["form"] == "tiles"
    ctx, sol, pieces, box = seen["ctx"], seen["sol"], seen["pieces"], seen["box"]
    assert qc_tiles.verify_tiled(ctx, sol, pieces, box)[0] is None
    # One tile's upper line lowered by a tenth of its gap: the LMI may still hold, the tiles do not.
    t = pieces[0].tile
    bad = replace(t, b_U=t.b_U - 0.1 * qc_tiles._gap(t, None))
    forged = [qc_tiles._Piece(bad, *qc_tiles.tile_net(ctx.setup.pi_tilde, bad)), *pieces[1:]]
    failed = qc_tiles.verify_tiled(ctx, sol, forged, box)[0]
    assert failed is not None and "not the tiles of the box" in failed, failed
    # A box too small for the ellipsoid: its tiles are other tiles, or E leaves the box.
    assert qc_tiles.verify_tiled(ctx, sol, pieces, box * 0.5)[0] is not None


@pytest.mark.slow
def test_tiles_fed_tighter_lines_fail_the_proof(monkeypatch):
    """The fixed point fed tiles whose CROWN lines are pulled in by 30% of their gap (a bound
    that is not sound): the SDP and the exact LMI agree with them, the regenerated tiles refuse."""
    original = qc_tiles._pieces

    def forged(pi, box):
        out = []
        for pc in original(pi, box):
            t = pc.tile
            g = 0.3 * qc_tiles._gap(t, None)
            bad = replace(t, b_U=t.b_U - g / 2, b_L=t.b_L + g / 2)
            out.append(qc_tiles._Piece(bad, *qc_tiles.tile_net(pi, bad)))
        return out

    monkeypatch.setattr(qc_tiles, "_pieces", forged)
    cert = qc_certificate(wide_loop(0), form="tiles")
    assert not cert.certified
    assert "not the tiles of the box" in cert.reason, cert.reason


def test_unknown_form_is_refused():
    with pytest.raises(ValueError, match="form"):
        qc_certificate(wide_loop(0), form="both")
    assert qc.MAX_NONLINEAR < 32
