"""The attacks' search engine (affine_piece.py): the loop on its base affine piece by convolution,
the piecewise adjoint sweep, the replay of what the search finds through the real loop, and pgd's
stop at a fixed point.

Tolerances: the engine sums the convolution by FFT and crosses runs of steps with powers of A_cl,
so it rounds differently from the step-by-step loop; measured differences are below 1e-14 of the
largest state on the cart-pole (T = 2500), and the tests allow 1e-11 (relative to the largest
value), far below any difference a wrong formula would make (the response of one step, ~1e-3).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nncert_cli.attacks import affine_piece
from nncert_cli.attacks.affine_piece import MAX_STATES, base_piece, simulate_search
from nncert_cli.attacks.candidates import evaluate, square_grid
from nncert_cli.attacks.loop_gradient import loop_gradient
from nncert_cli.attacks.optimisers import objective, pgd
from nncert_cli.attacks.search import AttackSettings, attack, sign_pattern, square_waves
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Limits, Problem
from nncert_cli.loop.setup import prepare
from nncert_cli.loop.simulate import closed_loop, simulate
from nncert_cli.policy.network import make_policy
from nncert_cli.spec.loader import default_spec_path, load_spec

TOL = 1e-11


def _close(a, b, what):
    scale = max(np.abs(b).max(), 1e-300)
    assert np.abs(a - b).max() <= TOL * scale, (what, np.abs(a - b).max() / scale)


def _cartpole(w_inf: float):
    spec = load_spec(default_spec_path()).with_w(w_inf)
    return spec, closed_loop(spec.problem)


def _candidates(spec, T: int, rng) -> np.ndarray:
    """The sign attack, square waves at several frequencies and random sequences: (N, T+1, 1)."""
    K = prepare(spec.problem).K_d
    w_bar = spec.problem.w_bar
    sign = w_bar * sign_pattern(spec.plant, K, spec.watch, T)[None]
    omegas, _ = square_grid(spec.plant, K, spec.watch, T, 3, 1)  # about the resonance
    waves = w_bar * square_waves(omegas, np.array([0.0, 1.0]), T, 1)
    noise = rng.uniform(-1, 1, (3, T + 1, 1)) * w_bar
    return np.concatenate([sign, -sign, waves, noise])


@pytest.mark.parametrize("w_inf", [1.0, 5.0, 25.0])
def test_search_simulation_equals_the_real_loop(w_inf):
    # w = 1: every trajectory stays on the base piece (pure convolution); w = 5: the sign attack
    # leaves it at its last step; w = 25: every trajectory leaves it within 200 steps (the force
    # saturates) and is stepped through the real loop from there.
    spec, loop = _cartpole(w_inf)
    rng = np.random.default_rng(1)
    w = _candidates(spec, 2500, rng)
    x0 = loop.x0 + rng.uniform(-1e-3, 1e-3, (len(w), 4))  # starts off x* too
    x0[0] = loop.x0
    fast, ref = simulate_search(loop, w, x0), simulate(loop, w, x0=x0)
    for s in ("x", "y", "u"):
        _close(fast.signal(s), ref.signal(s), s)
    piece = base_piece(loop)
    on = piece.on_piece(ref.y)
    if w_inf == 1.0:
        assert on.all()
    left = [int(np.argmin(row)) if not row.all() else None for row in on]
    if w_inf == 5.0:
        assert left[0] == 2499 and left[1:] == [None] * (len(w) - 1)
    if w_inf == 25.0:
        assert all(t is not None and t < 200 for t in left) and 0.05 < on.mean() < 0.95


def test_the_region_test_agrees_with_the_activation_pattern():
    # on_piece(y) says "on the piece" exactly where every neuron and the saturation are on the
    # side they are at y_ref (points at an exact kink aside): checked against the layer values.
    spec, loop = _cartpole(1.0)
    piece = base_piece(loop)
    policy = spec.problem.policy
    rng = np.random.default_rng(2)
    y_ref = loop.x0 @ loop._np["C"]
    y = y_ref + rng.standard_normal((4000, 4)) * np.array([0.5, 0.5, 0.05, 0.5]) * rng.uniform(0, 1, (4000, 1))
    on = piece.on_piece(y[None])[0]
    (W1, b1), (W2, b2), (W3, b3) = policy.layers
    z1 = y @ W1.T + b1
    z2 = np.maximum(z1, 0) @ W2.T + b2
    v = np.maximum(z2, 0) @ W3.T + b3
    r1 = y_ref @ W1.T + b1
    r2 = np.maximum(r1, 0) @ W2.T + b2
    same = ((z1 > 0) == (r1 > 0)).all(axis=1) & ((z2 > 0) == (r2 > 0)).all(axis=1) & (np.abs(v[:, 0]) < 10)
    np.testing.assert_array_equal(on, same)
    assert 0.1 < on.mean() < 0.9  # both sides were sampled
    KT, k = piece.affine
    _close(y[on] @ KT + k + piece.offset, policy(y[on]), "u on the piece")


def test_search_falls_back_to_the_real_loop_bit_for_bit(monkeypatch):
    # No affine pieces (tanh), a nonlinear update, too long a horizon for the stored powers, or
    # too many states: the engine is `simulate`.
    rng = np.random.default_rng(3)
    plant = make_plant(0.6 * np.eye(2), [[1.0], [0.5]], B_w=[[1.0], [0.0]])
    layers = [(rng.standard_normal((5, 2)), rng.standard_normal(5)), (0.2 * rng.standard_normal((1, 5)), [0.0])]
    w = rng.uniform(-0.2, 0.2, (3, 80, 1))
    loop = closed_loop(Problem(plant, make_policy(layers, activation="tanh"), Limits.none(plant), 0.2), x0=np.zeros(2))
    assert base_piece(loop) is None
    np.testing.assert_array_equal(simulate_search(loop, w).x, simulate(loop, w).x)
    spec = load_spec(default_spec_path())
    nonlinear = closed_loop(spec.problem, plant="nonlinear", simulator="cartpole")
    assert base_piece(nonlinear) is None
    spec, cartpole = _cartpole(1.0)  # a horizon whose powers would take too much memory
    monkeypatch.setattr(affine_piece, "MAX_POWER_FLOATS", 16 * 1000)
    w = _candidates(spec, 1000, rng)
    np.testing.assert_array_equal(simulate_search(cartpole, w).x, simulate(cartpole, w).x)
    assert base_piece(cartpole).powers(998) is not None and base_piece(cartpole).powers(1000) is None
    big = make_plant(0.5 * np.eye(MAX_STATES + 1), np.ones((MAX_STATES + 1, 1)))
    policy = make_policy([(np.ones((1, MAX_STATES + 1)) * 0.01, [0.0])])
    assert base_piece(closed_loop(Problem(big, policy, Limits.none(big), 0.1), x0=np.zeros(MAX_STATES + 1))) is None


def test_quantised_loop_is_left_to_the_real_loop():
    # A quantised loop runs open between level changes: rounding differences grow at the
    # open-loop rate (1.08 a step on the cart-pole), so the engine leaves it to `simulate`
    # (bit for bit) and only its gradient uses the piece. What the engine would give instead,
    # the same LTI loop driven by the quantisation error, drifts away within a few hundred steps.
    spec = load_spec(Path(default_spec_path()).resolve().parents[2] / "specs" / "cartpole-quantised.yaml")
    loop = closed_loop(spec.problem)
    piece = base_piece(loop)
    assert piece.quantiser is not None
    w = _candidates(spec, 2500, np.random.default_rng(5))
    ref = simulate(loop, w)
    np.testing.assert_array_equal(simulate_search(loop, w).x, ref.x)
    KT, k = piece.affine
    M = loop._np
    x = np.empty_like(ref.x)
    x[:, 0] = loop.x0
    for t in range(w.shape[1]):  # the same loop (x A_cl^T - y K^T B^T = x A^T - w D_w^T K^T B^T), other sums
        y = x[:, t] @ M["C"] + w[:, t] @ M["D_w"]
        u = piece.quantiser.apply(y @ KT + k)
        x[:, t + 1] = x[:, t] @ piece.A_cl.T + (u - y @ KT) @ M["B"] + w[:, t] @ (M["B_w"] + M["D_w"] @ KT @ M["B"])
    drift = np.abs(x - ref.x).max(axis=(0, 2)) / np.abs(ref.x).max()
    assert drift[100] < 1e-9 and drift[-1] > 1e-3


@pytest.mark.parametrize("w_inf, pick", [(1.0, [0, 2, 4, 6]), (25.0, [8, 9, 10]), (25.0, [0, 2, 4, 6])])
def test_piecewise_adjoint_equals_autograd(w_inf, pick, monkeypatch):
    # Against torch autograd through the real loop, peaks at different steps: w = 1, every step
    # on the piece (runs crossed by powers of A_cl); w = 25, random sequences that leave it at a
    # few steps (runs and single steps mixed), then the square waves, mostly off it (the batched
    # sweep: stepping them one by one would take more calls).
    import nncert_cli.attacks.loop_gradient as lg

    taken = []
    original = lg._piecewise_adjoint
    monkeypatch.setattr(lg, "_piecewise_adjoint", lambda *a: taken.append(original(*a)) or taken[-1])
    spec, loop = _cartpole(w_inf)
    T = 400
    rng = np.random.default_rng(4)
    w = _candidates(spec, T, rng)[pick]
    x0 = loop.x0 + rng.uniform(-1e-3, 1e-3, (len(pick), 4))
    scored = evaluate(loop, spec.watch, [str(i) for i in pick], w, x0)
    t, s = objective(scored, T)
    t[1] = 150
    adj = loop_gradient(loop, scored.w, scored.traj, spec.watch, t, s, "adjoint")
    tor = loop_gradient(loop, scored.w, scored.traj, spec.watch, t, s, "torch")
    _close(adj.w, tor.w, "d/dw")
    _close(adj.x0, tor.x0, "d/dx0")
    assert np.all(adj.w[1, 151:] == 0) and np.abs(adj.w[1, :150]).max() > 0
    on = base_piece(loop).on_piece(scored.traj.y)
    fast = taken[-1] is not None
    if w_inf == 1.0:
        assert on.all() and fast
    elif pick[0] == 8:
        assert 0.9 < on.mean() < 1 and fast
    else:
        assert on.mean() < 0.5 and not fast


@pytest.mark.parametrize("w_inf", [1.0, 5.0])
def test_reported_peak_is_the_real_simulation_of_the_returned_attack(w_inf):
    # The search ranks on the engine; what attack() reports (the peak, its step, the trajectory,
    # the logged candidates) comes from `simulate`, and is never below the sign attack.
    spec, loop = _cartpole(w_inf)
    sign = attack(spec.problem, spec.watch, "sign", loop=loop)
    for method in ("pgd", "best"):
        res = attack(spec.problem, spec.watch, method, loop=loop)
        traj = simulate(loop, res.w)
        z = np.abs(traj.x[0, :, 2])
        assert res.max_deviation == pytest.approx(z.max(), rel=1e-13, abs=0)
        assert res.t_max == int(np.argmax(z))
        assert res.max_deviation >= sign.max_deviation
        np.testing.assert_allclose(res.trajectory.x[0], traj.x[0], rtol=0, atol=1e-13 * z.max())
        logged = dict(res.candidates)
        assert logged["pgd"] <= res.max_deviation
        assert res.max_deviation in logged.values()


def saturating_oscillator(w_inf: float) -> Problem:
    r, th = 0.97, 0.3
    A = r * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    plant = make_plant(A, [[0.0], [1.0]], B_w=[[1.0], [0.0]])
    K = np.array([[0.3, -0.4]])
    policy = make_policy([(K, [1.0]), (np.eye(1), [-1.0])], clip=(-0.2, 0.2))
    return Problem(plant=plant, policy=policy, limits=Limits.none(plant), w_inf=w_inf)


@pytest.mark.parametrize("w_inf", [0.05, 0.5])
def test_search_engine_is_as_strong_as_the_real_loop_search(w_inf):
    # The same attack with every candidate through `simulate` (search=False) against the engine:
    # same strength up to rounding (the paths differ by rounding only). The replayed result is
    # what both report.
    problem = saturating_oscillator(w_inf)
    on = attack(problem, ("x", 0), "best", T=300)
    off = attack(problem, ("x", 0), "best", T=300, settings=AttackSettings(search=False))
    assert on.max_deviation >= off.max_deviation * (1 - 1e-12)
    traj = simulate(closed_loop(problem), on.w)
    assert on.max_deviation == pytest.approx(np.abs(traj.x[0, :, 0]).max(), rel=1e-13, abs=0)


def test_pgd_stops_at_a_fixed_point_and_keeps_it():
    # On the cart-pole the sign attack is a fixed point of pgd: every step clips back to it. pgd
    # then runs no simulation at all and returns the start itself.
    spec, loop = _cartpole(1.0)
    sign = attack(spec.problem, spec.watch, "sign", loop=loop)
    start = evaluate(loop, spec.watch, ["sign"], sign.w[None])
    calls = []

    def counting(names, w, x0):
        calls.append(len(names))
        return evaluate(loop, spec.watch, names, w, x0)

    def gradient(scored, t, s):
        return loop_gradient(loop, scored.w, scored.traj, spec.watch, t, s)

    out = pgd(counting, gradient, start, spec.problem.w_bar, 30, 0.5)
    assert calls == []
    assert out.score[0] == start.score[0] and np.array_equal(out.w, start.w)
    # A start off the fixed point moves (pgd is not switched off): half the sign attack.
    half = evaluate(loop, spec.watch, ["half"], 0.5 * sign.w[None])
    out = pgd(counting, gradient, half, spec.problem.w_bar, 5, 0.5)
    assert calls and out.score[0] > half.score[0]


def test_initial_set_starts_are_replayed_from_the_set_itself(tmp_path, make_case):
    # With an initial set the search moves the start too (on the engine: x = x_ref + A_cl^t e0
    # + ...); the start returned is inside the set exactly, and the peak is the real loop's
    # from it, at least the sign attack's from its own worst vertex.
    spec = load_spec(make_case(tmp_path, spec={"initial": {"box": {"theta": 8, "theta_dot": 8, "eta": 40}}}))
    problem = spec.with_w(1.0).problem
    loop = closed_loop(problem)
    lo, hi = problem.initial.bounds(prepare(problem).equilibrium.x_star)
    sign = attack(problem, spec.watch, "sign", T=800)
    for method in ("pgd", "best"):
        res = attack(problem, spec.watch, method, T=800)
        assert np.all(res.x0 >= lo) and np.all(res.x0 <= hi)
        traj = simulate(loop, res.w, x0=res.x0)
        assert res.max_deviation == pytest.approx(np.abs(traj.x[0, :, 2]).max(), rel=1e-13, abs=0)
        assert res.max_deviation >= sign.max_deviation
