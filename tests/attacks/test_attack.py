"""Attacks: hand-computed sign attacks, tightness against Algorithm 1 on a linear policy, the
gradient (adjoint = autograd = finite differences), pgd/best never weaker than sign and
stronger where the network saturates, the breaking-level search, the consistency test (no
attack leaves a certified box), and the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nncert_cli.attacks.candidates import evaluate
from nncert_cli.attacks.loop_gradient import loop_gradient
from nncert_cli.attacks.montecarlo import montecarlo
from nncert_cli.attacks.optimisers import objective
from nncert_cli.attacks.search import (
    AttackSettings,
    attack,
    resonance,
    sign_pattern,
    square_waves,
)
from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.errors import ArgumentError
from nncert_cli.levels.breaking import smallest_breaking_level
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Limits, Problem
from nncert_cli.loop.setup import prepare
from nncert_cli.loop.simulate import closed_loop
from nncert_cli.loop.transfer import spectral_radius
from nncert_cli.policy.jacobians import policy_jacobians
from nncert_cli.policy.network import Quantiser, make_policy
from nncert_cli.spec.loader import default_spec_path, load_spec
from nncert_cli.spec.targets import resolve_target

FAST = AttackSettings(pgd_steps=6, adjoint_steps=3, square_freqs=5, square_phases=2)
DEV_SPEC = Path("/tmp/dev/cartpole.yaml")


def linear_policy(K, offset: float = 10.0, **kw):
    """relu(K y + offset) - offset = K y for |K y| < offset: stably active, CROWN-exact."""
    K = np.atleast_2d(np.asarray(K, dtype=np.float64))
    m = K.shape[0]
    return make_policy([(K, np.full(m, offset)), (np.eye(m), np.full(m, -offset))], **kw)


def problem_of(plant, policy, w_inf, limits=None):
    return Problem(plant=plant, policy=policy, limits=limits or Limits.none(plant), w_inf=w_inf)


def saturating_oscillator(w_inf: float) -> Problem:
    """A lightly damped oscillator under a saturating linear policy: at large w the loop runs
    open (u pinned at +-0.2), its resonance moves, and the sign attack (designed on K_d) is off."""
    r, th = 0.97, 0.3
    A = r * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    plant = make_plant(A, [[0.0], [1.0]], B_w=[[1.0], [0.0]])
    return problem_of(plant, linear_policy([[0.3, -0.4]], offset=1.0, clip=(-0.2, 0.2)), w_inf)


# --- the sign attack, by hand ------------------------------------------------------------------


@pytest.mark.parametrize("lam", [0.6, -0.6])
def test_sign_attack_one_state_by_hand(lam):
    # x+ = 0.9 x + u + w, u = (lam - 0.9) x: Phi_xw[k] = lam^(k-1); the sign attack makes
    # x[T] = w (1 - |lam|^T) / (1 - |lam|), the largest |x[T]| any |w| <= w_inf can reach.
    T, w_inf = 40, 0.5
    plant = make_plant([[0.9]], [[1.0]], B_w=[[1.0]])
    problem = problem_of(plant, linear_policy([[lam - 0.9]]), w_inf)
    pattern = sign_pattern(plant, np.array([[lam - 0.9]]), ("x", 0), T)
    k = T - np.arange(T + 1)  # w[t] pairs with Phi[T - t]
    expected = np.where(k == 0, 0.0, np.sign(lam) ** np.maximum(k - 1, 0))
    np.testing.assert_array_equal(pattern[:, 0], expected)
    res = attack(problem, ("x", 0), "sign", T=T)
    assert res.t_max == T
    assert res.max_deviation == pytest.approx(w_inf * (1 - abs(lam) ** T) / (1 - abs(lam)), rel=1e-12)
    np.testing.assert_array_equal(res.w[:, 0], w_inf * expected)


def test_sign_attack_reaches_the_certified_bound_of_a_linear_policy(make_case, tmp_path):
    # A purely linear ReLU policy: CROWN is exact, u0_bar ~ 0, so Algorithm 1's bound is
    # abs(Phi_xw) w_inf, and the sign attack with a long horizon attains it.
    spec = load_spec(make_case(tmp_path, hidden=1)).with_w(5.0)
    cert = algorithm1(spec.problem)
    assert cert.certified
    res = attack(spec.problem, spec.watch, "sign")
    bound = cert.x_bar[2]
    assert res.max_deviation <= bound
    assert res.max_deviation >= (1 - 1e-6) * bound


def test_targets_y_and_u(make_case, tmp_path):
    spec = load_spec(make_case(tmp_path, hidden=1)).with_w(2.0)
    cert = algorithm1(spec.problem)
    for target, bound in ((("y", 2), cert.y_bar[2]), (("x", 0), cert.x_bar[0])):
        res = attack(spec.problem, target, "sign")
        assert res.max_deviation <= bound
        assert res.max_deviation >= (1 - 1e-3) * bound, target
    # u_bar bounds the network over the whole y box (corners the loop never reaches together):
    # the attack stays below it, and reaches the linear loop's own L1 bound sum_t |K Phi_yw[t]| w.
    res = attack(spec.problem, ("u", 0), "sign")
    assert res.max_deviation <= cert.u_bar[0]
    from nncert_cli.loop.transfer import loop_response

    K = prepare(spec.problem).K_d
    resp = loop_response(spec.plant, K)
    o, i = resp.out_slices["y"], resp.in_slices["w"]
    l1 = (np.abs(K @ resp.D[o, i]) + np.abs(np.einsum("mp,tpq->tmq", K, resp.impulse("y")[:, :, i])).sum(axis=0))[0, 0]
    assert res.max_deviation == pytest.approx(l1 * spec.problem.w_inf, rel=1e-3)


# --- gradients -----------------------------------------------------------------------------------


def _gradients(loop, target, scored, T):
    """The loop gradient at each candidate's peak, by the adjoint and by torch autograd."""
    t, s = objective(scored, T)
    adj = loop_gradient(loop, scored.w, scored.traj, target, t, s, "adjoint")
    tor = loop_gradient(loop, scored.w, scored.traj, target, t, s, "torch")
    # d / d x[0] as well (what an initial set's start adds), same tolerance
    np.testing.assert_allclose(adj.x0, tor.x0, rtol=0, atol=1e-12 * np.abs(tor.x0).max())
    return t, s, adj.w, tor.w


@pytest.mark.parametrize("target", [("x", 0), ("y", 1), ("u", 0)])
def test_adjoint_gradient_equals_autograd(target):
    rng = np.random.default_rng(11)
    plant = make_plant(
        0.5 * np.eye(3) + 0.15 * rng.standard_normal((3, 3)),
        rng.standard_normal((3, 1)),
        B_w=rng.standard_normal((3, 1)),
        D_w=rng.standard_normal((3, 1)),
    )
    layers = [(rng.standard_normal((6, 3)), 0.2 * rng.standard_normal(6)), (0.1 * rng.standard_normal((1, 6)), [0.0])]
    problem = problem_of(plant, make_policy(layers, clip=(-0.3, 0.3), quantiser=Quantiser(step=1e-3)), 0.3)
    loop = closed_loop(problem)
    assert prepare(problem).equilibrium.converged
    # Three candidates with their peaks at different steps: the batched sweep seeds each at its own.
    w = rng.uniform(-0.3, 0.3, (3, 61, 1))
    w[2, 40:] = 0.0
    x0 = loop.x0 + rng.uniform(-0.05, 0.05, (3, 3))  # three different starts
    scored = evaluate(loop, target, ["a", "b", "c"], w, x0)
    t, s, g_adj, g_torch = _gradients(loop, target, scored, 60)
    np.testing.assert_allclose(g_adj, g_torch, rtol=0, atol=1e-12 * np.abs(g_torch).max())
    assert np.abs(g_adj).max() > 0
    # Each candidate's gradient is that of a batch of one (no leak between the sweeps).
    for i in range(3):
        one = evaluate(loop, target, ["one"], w[i : i + 1], x0[i : i + 1])
        g_one = loop_gradient(loop, one.w, one.traj, target, t[i : i + 1], s[i : i + 1], "adjoint").w
        np.testing.assert_allclose(g_one[0], g_adj[i], rtol=0, atol=1e-13 * np.abs(g_adj[i]).max())
    assert len(set(t.tolist())) > 1


def test_adjoint_gradient_finite_differences_nonlinear(case):
    spec = load_spec(case).with_w(5.0)
    loop = closed_loop(spec.problem, plant="nonlinear", simulator="cartpole")
    target = ("x", 2)
    w0 = spec.problem.w_inf * np.random.default_rng(0).uniform(-1, 1, (1, 201, 1))
    scored = evaluate(loop, target, ["w"], w0)
    t, s, g_all, g_torch = _gradients(loop, target, scored, 200)
    g = g_all[0]
    np.testing.assert_allclose(g, g_torch[0], atol=1e-12 * np.abs(g).max())
    h = 1e-3 * spec.problem.w_inf
    for j in (0, 50, int(t[0]) - 1):
        wp, wm = w0.copy(), w0.copy()
        wp[0, j] += h
        wm[0, j] -= h
        zp = evaluate(loop, target, ["p"], wp).traj.x[0, t[0], 2]
        zm = evaluate(loop, target, ["m"], wm).traj.x[0, t[0], 2]
        assert s[0] * (zp - zm) / (2 * h) == pytest.approx(g[j, 0], rel=1e-5, abs=1e-9 * np.abs(g).max())


@pytest.mark.parametrize(
    "sizes, clip, act",
    [
        ((3, 5, 2), (-0.3, 0.3), "relu"),
        ((2, 6, 6, 4), None, "relu"),
        ((4, 7, 4, 3), (-1.0, 1.0), "relu"),
        ((3, 5, 5, 2), (-0.3, 0.3), "tanh"),
        ((2, 5, 3), None, "leaky_relu(0.2)"),
    ],
)
def test_policy_jacobians_match_policy_jacobian(sizes, clip, act):
    # Both directions of the batched product (m <= p from the output end, m > p from the input
    # end), against Policy.jacobian point by point; kinks and saturation are hit (biases O(1)).
    rng = np.random.default_rng(4)
    layers = [(rng.standard_normal((b, a)), rng.standard_normal(b)) for a, b in zip(sizes[:-1], sizes[1:])]
    policy = make_policy(layers, clip=clip, activation=act)
    y = rng.standard_normal((4, 7, sizes[0]))
    J = policy_jacobians(policy, y)
    assert J.shape == (4, 7, sizes[-1], sizes[0])
    for idx in np.ndindex(4, 7):
        np.testing.assert_allclose(J[idx], policy.jacobian(y[idx]), rtol=0, atol=1e-13)
    assert np.ptp(J.reshape(28, -1), axis=0).max() > 0.1  # different linear pieces were visited


# --- pgd and best ----------------------------------------------------------------------------------


@pytest.mark.parametrize("w_inf", [0.05, 0.5])
def test_pgd_and_best_never_weaker_than_sign_and_stronger_where_it_saturates(w_inf):
    problem = saturating_oscillator(w_inf)
    res = {m: attack(problem, ("x", 0), m, T=300) for m in ("sign", "pgd", "best")}
    assert res["pgd"].max_deviation >= res["sign"].max_deviation
    assert res["best"].max_deviation >= res["sign"].max_deviation
    names = [n for n, _ in res["best"].candidates]
    assert names[0].startswith("square(omega=") and names[1:3] == ["sign", "sign-"] and names[-1] == "pgd"
    if w_inf == 0.05:  # u stays inside the clip: a linear loop, where the sign attack is optimal
        assert res["best"].max_deviation == pytest.approx(res["sign"].max_deviation, rel=1e-9)
    else:  # measured: sign 3.74, pgd 7.84, best 8.06
        assert res["pgd"].max_deviation > 1.5 * res["sign"].max_deviation
        assert res["best"].max_deviation > 1.5 * res["sign"].max_deviation
    # The reported peak is that of the returned sequence, replayed.
    replay = closed_loop(problem)
    from nncert_cli.loop.simulate import simulate

    traj = simulate(replay, res["best"].w)
    assert np.abs(traj.x[0, :, 0]).max() == pytest.approx(res["best"].max_deviation, rel=1e-12)
    assert np.abs(res["best"].w).max() <= w_inf


def test_square_waves_and_resonance():
    r, th = 0.995, 0.2
    A = r * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    plant = make_plant(A, [[0.0], [1.0]], B_w=[[1.0], [0.0]])
    assert resonance(plant, np.zeros((1, 2)), ("x", 0)) == pytest.approx(th, rel=0.02)
    waves = square_waves(np.array([np.pi / 2]), np.array([0.0]), 8, 2)
    assert waves.shape == (1, 9, 2)
    np.testing.assert_array_equal(waves[0, :, 0], [1, -1, -1, 1, 1, -1, -1, 1, 1])  # cos(pi/2 (t - 8)) >= 0


# --- consistency: no attack leaves a certified box -------------------------------------------------


def random_case(seed: int):
    rng = np.random.default_rng(seed)
    n, m, q = int(rng.integers(1, 4)), int(rng.integers(1, 3)), int(rng.integers(1, 3))
    A = rng.standard_normal((n, n))
    A *= rng.uniform(0.2, 0.9) / max(spectral_radius(A), 1e-9)
    p = n if rng.random() < 0.5 else int(rng.integers(1, n + 1))
    C = np.eye(n) if p == n else rng.standard_normal((p, n))
    plant = make_plant(
        A,
        rng.standard_normal((n, m)),
        B_w=rng.standard_normal((n, q)),
        C=C,
        D_w=rng.standard_normal((p, q)) * (rng.random() < 0.5),
    )
    hidden = int(rng.integers(2, 8))
    # Small gains (so most loops stay stable and certify), biases of the size of the reachable
    # box (so the attacks cross the network's kinks).
    layers = [
        (rng.standard_normal((hidden, p)), 0.3 * rng.standard_normal(hidden)),
        (0.2 * rng.standard_normal((m, hidden)), 0.1 * rng.standard_normal(m)),
    ]
    if rng.random() < 0.5:
        layers.insert(1, (0.5 * rng.standard_normal((hidden, hidden)), 0.3 * rng.standard_normal(hidden)))
    clip = (-0.3, 0.3) if rng.random() < 0.3 else None
    policy = make_policy(layers, clip=clip)
    return problem_of(plant, policy, float(rng.uniform(0.05, 0.6)))


def assert_inside(cert, peaks, what):
    for s, bound in (("x", cert.x_bar), ("y", cert.y_bar), ("u", cert.u_bar)):
        peak = np.asarray(peaks[s])
        assert np.all(peak <= bound), f"{what}: max |{s}| {peak} outside the certified {bound}"


def check_consistency(problem, loop, T: int, settings: AttackSettings, mc_steps: int):
    """Every attack (sign and its negation on every x and u component, pgd and best on x[0] / the
    watched one, Monte Carlo uniform and sign) stays inside the box Algorithm 1 certified."""
    cert = algorithm1(problem)
    if not cert.certified:
        return False
    plant = problem.plant
    targets = [("x", i) for i in range(plant.n)] + [("u", j) for j in range(plant.m)]
    for target in targets:
        res = attack(problem, target, "sign", T=T, loop=loop)
        assert_inside(cert, res.peaks, f"sign on {target}")
    for method in ("pgd", "best"):
        res = attack(problem, targets[0], method, T=T, loop=loop, settings=settings)
        assert_inside(cert, res.peaks, f"{method} on {targets[0]}")
    for dist in ("uniform", "sign"):
        mc = montecarlo(problem, targets[0], loop=loop, steps=mc_steps, dist=dist, seed=1, trajectories=50)
        assert_inside(cert, mc.peaks, f"montecarlo {dist}")
    return True


@settings(max_examples=30, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**32 - 1))
def test_consistency_random_small_cases(seed):
    problem = random_case(seed)
    check_consistency(problem, closed_loop(problem), T=120, settings=FAST, mc_steps=6000)


def test_consistency_random_cases_are_not_vacuous():
    # The property above would pass trivially if nothing certified: about half of these do.
    certified = sum(algorithm1(random_case(seed)).certified for seed in range(20))
    assert certified >= 8


def _cartpole_specs(make_case, tmp_path):
    specs = [load_spec(make_case(tmp_path))]
    for path in (default_spec_path(), DEV_SPEC):
        try:
            specs.append(load_spec(path))
        except Exception:  # the shipped policy lands later; the dev one lives outside the repo
            continue
    return specs


def test_consistency_cartpole(make_case, tmp_path):
    checked = 0
    for spec in _cartpole_specs(make_case, tmp_path):
        problem = spec.with_w(0.5).problem
        loop = closed_loop(problem)
        assert check_consistency(problem, loop, T=2500, settings=FAST, mc_steps=100_000), spec.path
        checked += 1
    assert checked >= 1


def test_attack_breaks_what_certify_cannot_certify(make_case, tmp_path):
    # The attack at level w_break pushes the angle past x_lim, so no sound method may certify it.
    spec = load_spec(make_case(tmp_path))
    found = smallest_breaking_level(spec, 50.0, method="sign")
    assert found.w_break is not None and found.w_hold < found.w_break <= found.w_hold * (1 + 2e-3)
    assert found.result.max_deviation > 50.0 * spec.scale
    assert not algorithm1(spec.with_w(found.w_break).problem).certified
    hold = attack(spec.with_w(found.w_hold).problem, spec.watch, "sign")
    assert hold.max_deviation <= 50.0 * spec.scale


# --- the breaking level -----------------------------------------------------------------------------


def test_smallest_breaking_level_of_a_linear_loop(make_case, tmp_path):
    # Linear policy: max |theta| = gain * w exactly, so the breaking level is x_lim / gain.
    spec = load_spec(make_case(tmp_path, hidden=1))
    gain = attack(spec.with_w(1.0).problem, spec.watch, "sign").max_deviation / spec.scale
    for x_lim in (10.0, 50.0):
        found = smallest_breaking_level(spec, x_lim, rel_tol=1e-4)
        assert found.w_break == pytest.approx(x_lim / gain, rel=2e-4)
    assert smallest_breaking_level(spec).x_lim == 50.0  # the spec's limit on the watch
    pgd = smallest_breaking_level(spec, 50.0, method="pgd", T=400, settings=FAST, rel_tol=1e-2)
    sign = smallest_breaking_level(spec, 50.0, method="sign", T=400, rel_tol=1e-2)
    assert pgd.w_break <= sign.w_break * (1 + 1e-2)
    # Monte Carlo needs a much larger level to break the same limit (Figure 3b's brown curve).
    mc = smallest_breaking_level(spec, 50.0, method="montecarlo", mc_steps=20_000, rel_tol=1e-2)
    assert mc.w_break > 2 * sign.w_break
    assert mc.result.max_abs > 50.0 * spec.scale


def test_smallest_breaking_level_errors(make_case, tmp_path):
    spec = load_spec(make_case(tmp_path))
    with pytest.raises(ArgumentError, match="x_lim"):
        smallest_breaking_level(spec, target=("x", 0))  # no limit on the cart position
    with pytest.raises(ArgumentError, match="rel_tol"):
        smallest_breaking_level(spec, 50.0, rel_tol=2.0)
    with pytest.raises(ArgumentError, match="^method"):
        smallest_breaking_level(spec, 50.0, method="lemma1")


# --- targets and errors ------------------------------------------------------------------------------


def test_resolve_target(case):
    spec = load_spec(case)
    assert resolve_target(spec, None) == ("x", 2)
    assert resolve_target(spec, "1") == ("x", 1)
    assert resolve_target(spec, "theta_dot") == ("x", 3)
    assert resolve_target(spec, "u[0]") == ("u", 0)
    assert resolve_target(spec, "y[3]") == ("y", 3)
    for bad, msg in (("u[1]", "out of range"), ("7", "out of range"), ("z[0]", "expected"), ("", "expected")):
        with pytest.raises(ArgumentError, match=msg):
            resolve_target(spec, bad)


def test_attack_errors(case):
    spec = load_spec(case)
    with pytest.raises(ArgumentError, match="^method: "):
        attack(spec.problem, spec.watch, "fgsm")
    with pytest.raises(ArgumentError, match="^target: "):
        attack(spec.problem, ("x", 9), "sign")
    with pytest.raises(ArgumentError, match="^T: "):
        attack(spec.problem, spec.watch, "sign", T=0)
    with pytest.raises(ArgumentError, match="^gradient: "):
        attack(spec.problem, spec.watch, "pgd", settings=AttackSettings(gradient="fd"))


# --- CLI ---------------------------------------------------------------------------------------------


def test_cli_attack_json_equals_library(cli, case):
    result = cli("attack", case, "--w", "5", "--T", "800", "--method", "pgd", "--pgd-steps", "3", "--json")
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    for key in ("schema", "method", "w_inf", "max_deviation", "t_max", "violates"):
        assert key in doc
    assert doc["schema"] == "nncert/attack/v1" and doc["method"] == "pgd" and doc["violates"] is False
    spec = load_spec(case).with_w(5.0)
    lib = attack(spec.problem, spec.watch, "pgd", T=800, settings=AttackSettings(pgd_steps=3))
    assert doc["w_inf"] == pytest.approx(5.0)
    assert doc["max_deviation"] == pytest.approx(lib.max_deviation / spec.scale, rel=1e-12)
    assert doc["t_max"] == lib.t_max
    assert doc["target"]["name"] == "theta" and doc["target"]["limit"] == 50.0


def test_cli_attack_exit_codes_and_outputs(cli, case, tmp_path):
    broken = cli(
        "attack", case, "--w", "30", "--json", "--save-sequence", tmp_path / "w.csv", "--plot", tmp_path / "a.png"
    )
    assert broken.exit_code == 1, broken.output
    doc = json.loads(broken.stdout)
    assert doc["violates"] is True and doc["violations"] == ["x[2]"] and doc["max_deviation"] > 50
    data = np.loadtxt(tmp_path / "w.csv", delimiter=",", skiprows=1)
    assert data.shape == (2501, 2) and np.abs(data[:, 1]).max() == pytest.approx(30.0)
    assert (tmp_path / "a.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    npy = cli("attack", case, "--w", "2", "--T", "100", "--save-sequence", tmp_path / "w.npy")
    assert npy.exit_code == 0
    assert np.load(tmp_path / "w.npy").shape == (101, 1)
    nonlinear = cli("attack", case, "--w", "2", "--T", "100", "--plant", "nonlinear")
    assert nonlinear.exit_code == 2 and "simulator" in nonlinear.stderr
    for args, msg in (
        (("--target", "omega"), "--target"),
        (("--T", "0"), "'--horizon'"),
        (("--horizon", "0"), "'--horizon'"),
        (("--w", "-1"), "'--w'"),
        (("--method", "fgsm"), "--method"),
    ):
        bad = cli("attack", case, *args)
        assert bad.exit_code == 2, args
        assert msg in bad.stderr, (args, bad.stderr)
