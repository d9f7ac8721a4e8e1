"""Interval limits (lo <= x_i <= hi, absolute) and limits on combinations (lo <= row . x <= hi):
hand-derived bounds, every certifier's per-side check, the support function's exact bound of a
combination, attacks and Monte Carlo runs on each side, and the attacks' soundness against the
certified sides."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from nncert_cli.attacks.montecarlo import montecarlo
from nncert_cli.attacks.search import AttackSettings, attack
from nncert_cli.attacks.sweep import attack_targets, default_targets, limit_ratio
from nncert_cli.certificates.methods import METHODS
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Combination, Limits, Problem, first_violation
from nncert_cli.loop.setup import prepare
from nncert_cli.loop.simulate import Trajectory, broken_limits, closed_loop, simulate
from nncert_cli.policy.network import make_policy
from nncert_cli.spec.loader import load_spec, spec_from_dict
from nncert_cli.spec.targets import label, limited_targets, parse_target

ROOT = Path(__file__).resolve().parents[2]
INF = np.array([np.inf])


def affine_policy(K, u0=0.0):
    """pi(y) = K y + u0 exactly while |K y| < 100: one always-active neuron, so CROWN is exact."""
    K = np.atleast_2d(np.asarray(K, dtype=np.float64))
    return make_policy([(K, np.array([100.0])), (np.array([[1.0]]), np.array([-100.0 + u0]))])


def scalar_problem(lo: float, hi: float, w: float = 0.35) -> Problem:
    """x+ = 0.5 x + u + 2, y = x + w, u = -0.2 y + 0.1: a_cl = 0.3, x* = 2.1 / 0.7 = 3 and
    |x - x*| <= 0.2 w / 0.7 (0.1 at w = 0.35): x stays in [2.9, 3.1]."""
    plant = make_plant([[0.5]], [[1.0]], D_w=[[1.0]], offset=[2.0])
    limits = Limits(np.array([hi]), INF, INF, x_lo=np.array([lo]))
    return Problem(plant, affine_policy([[-0.2]], 0.1), limits, w)


SOUND = ("alg1", "support", "tight", "lemma1", "qc")


@pytest.mark.parametrize("method", SOUND)
def test_interval_is_checked_side_by_side_in_absolute_coordinates(method):
    problem = scalar_problem(2.85, 3.2)
    cert = METHODS[method](problem, prepare(problem))
    assert cert.status == "certified", cert.reason
    lo, hi = cert.sides["x"]
    assert cert.equilibrium.x_star[0] == pytest.approx(3.0)
    assert lo[0] == pytest.approx(2.9, rel=1e-6) and lo[0] <= 2.9  # outward: never inside the exact set
    assert hi[0] == pytest.approx(3.1, rel=1e-6) and hi[0] >= 3.1
    # The lower side inside the reachable set: refused on that side, whatever |x| does (3.1 < 3.2).
    tight = scalar_problem(2.95, 3.2)
    cert = METHODS[method](tight, prepare(tight))
    assert cert.status == "not_certified"
    assert "x[0] lower bound 2.9" in cert.reason and "below its limit 2.95" in cert.reason


def test_interval_upper_side_and_a_one_sided_interval():
    cert = METHODS["alg1"](problem := scalar_problem(2.0, 3.05), prepare(problem))
    assert cert.status == "not_certified" and "x[0] upper bound 3.1" in cert.reason
    cert = METHODS["alg1"](problem := scalar_problem(-np.inf, 3.15), prepare(problem))
    assert cert.certified  # no lower side at all


def test_symmetric_limit_keeps_its_message():
    limits = Limits(np.array([3.0]), INF, INF)
    assert first_violation(limits, np.array([3.3]), np.zeros(1), np.zeros(1)) == "x[0] bound exceeds its limit by 10%"


# ------------------------------------------------------------------------------ combinations
def two_state(row, lo=-np.inf, hi=np.inf, w=0.2):
    """A 2-state loop with a linear policy and an offset (x* != 0); the attack on the state."""
    A = np.array([[0.9, 0.2], [0.0, 0.7]])
    plant = make_plant(A, [[0.0], [1.0]], B_w=[[1.0], [0.5]], offset=[0.1, 0.05])
    comb = Combination(row=np.asarray(row, dtype=np.float64), lo=lo, hi=hi, name="gap")
    limits = Limits(np.full(2, np.inf), np.full(2, np.inf), INF, z=(comb,))
    return Problem(plant, affine_policy([[-0.1, -0.3]]), limits, w)


def exact_support(problem: Problem, row: np.ndarray, K: np.ndarray, steps: int = 4000) -> float:
    """sum_t |row A_cl^t B_w| w: the exact sup of row . (x - x*) over every attack (long sum; the
    loop's rho is 0.8, so the tail past 4000 steps is below 1e-300)."""
    P = problem.plant
    A_cl = P.A + P.B @ K @ P.C
    v, total = np.asarray(row, dtype=np.float64), 0.0
    for _ in range(steps):
        total += float(np.abs(v @ P.B_w).sum())
        v = v @ A_cl
    return total * problem.w_inf


def test_combination_from_the_exact_support_function():
    row = np.array([1.0, -1.4])
    problem = two_state(row)
    setup = prepare(problem)
    exact = exact_support(problem, row, setup.K_d)
    centre = float(row @ setup.equilibrium.x_star)
    support = METHODS["support"](problem, setup)
    lo, hi = support.sides["z"]
    assert hi[0] - centre >= exact and centre - lo[0] >= exact  # sound on both sides
    assert hi[0] - centre == pytest.approx(exact, rel=1e-6)  # and exact: the set is kept, not its box
    box = METHODS["alg1"](problem, setup).sides["z"]
    assert box[1][0] - centre >= hi[0] - centre  # the box's |row| xi_bar is never tighter
    assert box[1][0] - centre > 1.05 * exact  # and here strictly looser (the states move together)


def test_combination_limit_certified_by_support_refused_by_the_box():
    row = np.array([1.0, -1.4])
    probe = two_state(row)
    setup = prepare(probe)
    centre, exact = float(row @ setup.equilibrium.x_star), exact_support(probe, row, setup.K_d)
    box = METHODS["alg1"](probe, setup).sides["z"][1][0] - centre
    problem = two_state(row, lo=centre - (exact + box) / 2.0)  # between the two bounds
    assert METHODS["support"](problem, prepare(problem)).certified
    cert = METHODS["alg1"](problem, prepare(problem))
    assert cert.status == "not_certified" and cert.reason.startswith("gap lower bound")


def test_attacks_on_each_side_of_a_combination_stay_inside_its_certified_sides():
    """Soundness at the certified level: the sign attack (and pgd from it) on each side of the
    combination reaches close to the exact bound and never past the certified side."""
    row = np.array([1.0, -1.4])
    problem = two_state(row, lo=-5.0, hi=5.0)
    cert = METHODS["support"](problem, prepare(problem))
    assert cert.certified
    lo, hi = cert.sides["z"]
    centre = float(row @ cert.equilibrium.x_star)
    settings = AttackSettings(pgd_steps=5)
    up = attack(problem, ("z", 0, 1), "pgd", T=400, settings=settings)
    down = attack(problem, ("z", 0, -1), "pgd", T=400, settings=settings)
    assert up.max_deviation <= hi[0] and down.max_deviation >= lo[0]
    assert up.max_deviation - centre >= 0.95 * (hi[0] - centre)  # the bound is nearly reached
    assert centre - down.max_deviation >= 0.95 * (centre - lo[0])
    # The trajectory the attack returns is the real loop's: its z is row . x.
    z = up.trajectory.x[0] @ row
    assert float(z.max()) == pytest.approx(up.max_deviation)


def test_sided_attacks_push_opposite_ways_and_monte_carlo_reports_the_side():
    problem = scalar_problem(2.5, 3.5, w=0.35)
    up = attack(problem, ("x", 0, 1), "sign", T=200)
    down = attack(problem, ("x", 0, -1), "sign", T=200)
    assert up.max_deviation == pytest.approx(3.1, rel=1e-6)  # the linear loop: the bound is reached
    assert down.max_deviation == pytest.approx(2.9, rel=1e-6)
    assert up.target == ("x", 0, 1) and down.target == ("x", 0, -1)
    mc_up = montecarlo(problem, ("x", 0, 1), steps=4000, trajectories=4)
    mc_down = montecarlo(problem, ("x", 0, -1), steps=4000, trajectories=4)
    assert 3.0 < mc_up.max_abs <= 3.1 + 1e-9 and 2.9 - 1e-9 <= mc_down.max_abs < 3.0
    assert not mc_up.violates


def test_runs_break_an_interval_on_its_lower_side():
    problem = scalar_problem(2.95, 3.5, w=0.35)  # |x| <= 3.1 < 3.5: only the lower side breaks
    res = attack(problem, ("x", 0, -1), "sign", T=200)
    assert res.violates and res.violations == ("x[0]",)
    mc = montecarlo(problem, ("x", 0, -1), steps=20000, trajectories=10, dist="sign")
    assert mc.violates and mc.violations == ("x[0]",)
    assert limit_ratio(problem, ("x", 0, -1), res.max_deviation, 3.0) > 1.0


def test_broken_limits_checks_sides_and_combinations():
    x = np.array([[[3.0, 0.0], [2.0, 1.0], [4.0, 0.5]]])  # (1, 3, 2)
    traj = Trajectory(x, np.zeros((1, 2, 2)), np.zeros((1, 2, 1)))
    comb = Combination(row=np.array([1.0, -1.0]), lo=1.5, hi=np.inf, name="gap")
    limits = Limits(np.array([4.5, np.inf]), np.full(2, np.inf), INF, x_lo=np.array([2.5, -np.inf]), z=(comb,))
    # x[0] reaches 2.0 < 2.5 (its |x| peak 4 is inside 4.5); row . x reaches 1.0 < 1.5.
    assert broken_limits(limits, {k: v[0] for k, v in traj.peaks().items()}, traj.extremes(limits)) == (
        "x[0]",
        "gap",
    )


def test_every_side_is_a_target():
    comb = Combination(row=np.array([1.0, 0.0]), lo=-1.0, hi=np.inf, name="gap")
    limits = Limits(np.array([3.0, 2.0]), np.full(2, np.inf), np.array([1.0]), x_lo=np.array([-3.0, 0.5]), z=(comb,))
    assert limited_targets(limits) == [("x", 0), ("x", 1, 1), ("x", 1, -1), ("u", 0), ("z", 0, -1)]
    assert label(("x", 1, -1), ("p", "v")) == "v:lower" and label(("z", 0, -1), (), ["gap"]) == "gap:lower"
    sizes = {"x": 2, "y": 2, "u": 1, "z": 1}
    assert parse_target("v:upper", sizes=sizes, names=("p", "v")) == ("x", 1, 1)
    assert parse_target("gap", sizes=sizes, combinations=["gap"]) == ("z", 0)


# ------------------------------------------------------------------------------ the spec
def spec_dict(limits: dict) -> dict:
    return {
        "plant": {"state_names": ["D", "v"], "A": [[0.9, 0.0], [0.0, 0.5]], "B": [1.0, 0.0]},
        "units": {"x": ["m", "km"]},  # km: one spec unit of v is 1000 physical
        "limits": limits,
        "policy": {"file": "unused.pt"},
    }


def test_spec_reads_intervals_in_each_components_unit_and_combinations_over_spec_units():
    from nncert_cli.policy.readers.contents import PolicyFile

    network = PolicyFile(layers=[(np.zeros((1, 2)), np.zeros(1))], activations=(), kind="state dict")
    raw = spec_dict({"x": {"D": [400, 440], "v": 2}, "z": [{"row": {"D": 1, "v": -1.4}, "lo": 10, "name": "safe"}]})
    spec = spec_from_dict(raw, base_dir=Path("."), network=network)
    lim = spec.problem.limits
    assert (lim.x_lo[0], lim.x[0]) == (400.0, 440.0) and (lim.x_lo[1], lim.x[1]) == (-2000.0, 2000.0)
    assert lim.symmetric("x").tolist() == [False, True]
    (comb,) = lim.z
    # row . x in spec units: D (m) - 1.4 v (km); v physical is in units of 1/1000 km.
    assert comb.row.tolist() == pytest.approx([1.0, -1.4e-3]) and comb.lo == 10.0 and comb.hi == np.inf
    assert spec.label(("z", 0, -1)) == "safe:lower"


@pytest.mark.slow
def test_gallery_specs_certify_and_report_sides(cli):
    result = cli("certify", str(ROOT / "specs" / "acc-following.yaml"), "--method", "support", "--json")
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["limits"]["x"][0] == [37.0, 45.0] and doc["watch"]["limit"] == [37.0, 45.0]
    lower, upper = doc["sides"]["x"]["lower"][0], doc["sides"]["x"]["upper"][0]
    assert 37.0 < lower < 40.0 < upper < 45.0
    result = cli("certify", str(ROOT / "specs" / "acc-safe-gap.yaml"), "--json")
    doc = json.loads(result.stdout)
    assert result.exit_code == 0 and doc["limits"]["z"][0]["name"] == "safe_gap"
    assert doc["watch"]["name"] == "safe_gap" and doc["watch"]["bound"][0] > 10.0
    table = cli("certify", str(ROOT / "specs" / "acc-safe-gap.yaml")).stdout
    assert "safe_gap = D - 1.4 v" in table and ">= 10" in table


def test_attack_cli_targets_each_side(cli):
    result = cli("attack", str(ROOT / "specs" / "acc-following.yaml"), "--w", "1", "--horizon", "300", "--json")
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    names = [t["target"]["name"] for t in doc["targets"]]
    assert names == ["D:upper", "D:lower"]
    up, down = (t["max_deviation"] for t in doc["targets"])
    assert up > 40.0 > down


@pytest.mark.slow
@pytest.mark.parametrize("name, w", [("acc-following", 0.7), ("acc-safe-gap", 0.7)])
def test_gallery_attacks_at_a_certified_level_stay_inside_the_certified_sides(name, w):
    """Soundness on the gallery's loops: at a level `support` certifies, the strongest attack on
    each side of the interval or combination never passes the certified side."""
    spec = load_spec(ROOT / "specs" / f"{name}.yaml").with_w(w)
    problem = spec.problem
    cert = METHODS["support"](problem, prepare(problem))
    assert cert.certified, cert.reason
    sweep = attack_targets(problem, default_targets(problem, spec.watch), "best", T=600)
    for target, res in zip(sweep.targets, sweep.results):
        signal, index, side = target
        lo, hi = cert.sides[signal]
        assert (res.max_deviation <= hi[index]) if side > 0 else (res.max_deviation >= lo[index]), target
    assert not sweep.violates
    traj = simulate(closed_loop(problem), sweep.worst_result.w)  # the reported peak is the real loop's
    assert np.allclose(traj.x, sweep.worst_result.trajectory.x)


@pytest.mark.slow
def test_bisect_keeps_an_interval_or_combination_limit_as_written():
    """Without --xlim, bisect certifies against the spec's own combination limit (a number would
    replace it by a symmetric one); the bound at w* lies inside it, the level above breaks it."""
    from nncert_cli import api

    doc = api.bisect(str(ROOT / "specs" / "acc-safe-gap.yaml"), methods="alg1", tol=0.1).to_dict()
    (entry,) = doc["results"]
    assert entry["x_lim"] is None
    alg1 = entry["methods"]["alg1"]
    lo, hi = alg1["bound_at_w_star"]
    assert 10.0 <= lo < 12.0 < hi
    assert alg1["reason_at_w_fail"].startswith("safe_gap lower bound")


@pytest.mark.parametrize("seed", range(6))
def test_random_loops_combination_sides_are_sound_and_exact(seed):
    """Random stable 3-state loops (linear policy, offset, attack on the state and the
    measurement): every method's combination side holds the exact sup of row . x over all attacks
    (a long sum), support's equals it, and sign attacks on each side stay inside."""
    rng = np.random.default_rng(seed)
    n = 3
    A = rng.normal(size=(n, n))
    A *= 0.8 / max(abs(np.linalg.eigvals(A)))
    B = rng.normal(size=(n, 1))
    K = 0.05 * rng.normal(size=(1, n))
    while max(abs(np.linalg.eigvals(A + B @ K))) >= 0.95:
        K *= 0.5
    plant = make_plant(A, B, B_w=rng.normal(size=(n, 1)), D_w=rng.normal(size=(n, 1)), offset=rng.normal(size=n))
    row = rng.normal(size=n)
    limits = Limits(np.full(n, np.inf), np.full(n, np.inf), INF, z=(Combination(row, -50.0, 50.0, "c"),))
    problem = Problem(plant, affine_policy(K), limits, 0.1)
    setup = prepare(problem)
    centre = float(row @ setup.equilibrium.x_star)
    A_cl, B_cl = A + B @ K, plant.B_w + B @ K @ plant.D_w
    v, exact = row.copy(), 0.0
    for _ in range(3000):
        exact += float(np.abs(v @ B_cl).sum()) * problem.w_inf
        v = v @ A_cl
    for method in ("alg1", "support", "tight", "lemma1"):
        cert = METHODS[method](problem, setup)
        lo, hi = cert.sides["z"]
        assert hi[0] - centre >= exact and centre - lo[0] >= exact, method
    lo, hi = METHODS["support"](problem, setup).sides["z"]
    assert hi[0] - centre == pytest.approx(exact, rel=1e-6)
    for side, reach in ((1, hi[0]), (-1, lo[0])):
        res = attack(problem, ("z", 0, side), "sign", T=300)
        assert side * (res.max_deviation - reach) <= 0.0
        assert abs(res.max_deviation - centre) >= 0.9 * exact  # the linear loop's sign attack nearly reaches it


# ---------------------------------------------------------------- combinations over the controls


def _u_row_loop(seed: int, m: int = 2):
    """A random stable 3-state loop with m controls, a linear policy u = K y, an offset, the attack on
    the state and the measurement, and one combination lo <= row . x + u_row . u <= hi."""
    rng = np.random.default_rng(seed)
    n = 3
    A = rng.normal(size=(n, n))
    A *= 0.8 / max(abs(np.linalg.eigvals(A)))
    B = rng.normal(size=(n, m))
    K = 0.05 * rng.normal(size=(m, n))
    while max(abs(np.linalg.eigvals(A + B @ K))) >= 0.95:
        K *= 0.5
    plant = make_plant(A, B, B_w=rng.normal(size=(n, 1)), D_w=rng.normal(size=(n, 1)), offset=rng.normal(size=n))
    row, u_row = rng.normal(size=n) * (seed % 2), rng.normal(size=m)  # odd seeds: states and controls
    comb = Combination(row, -50.0, 50.0, "c", u_row=u_row)
    limits = Limits(np.full(n, np.inf), np.full(n, np.inf), np.full(m, np.inf), z=(comb,))
    # One always-active neuron per control: pi(y) = K y exactly while |K y| < 100.
    policy = make_policy([(K, np.full(m, 100.0)), (np.eye(m), np.full(m, -100.0))])
    return Problem(plant, policy, limits, 0.1), K, row, u_row


def _u_row_exact(problem: Problem, K, row, u_row, steps: int = 3000) -> float:
    """The exact sup over attacks of z - z*, z = row . x + u_row . u at the same step: with
    u - u* = K (C xi + D_w w), z - z* = (row + u_row K C) xi + u_row K D_w w (a long sum)."""
    P = problem.plant
    A_cl, B_cl = P.A + P.B @ K @ P.C, P.B_w + P.B @ K @ P.D_w
    c, d = row + u_row @ K @ P.C, u_row @ K @ P.D_w
    exact, v = float(np.abs(d).sum()), c
    for _ in range(steps):
        exact += float(np.abs(v @ B_cl).sum())
        v = v @ A_cl
    return exact * problem.w_inf


@pytest.mark.parametrize(
    "seed", [0, 1, pytest.param(2, marks=pytest.mark.slow), pytest.param(3, marks=pytest.mark.slow)]
)
def test_combinations_over_the_controls_are_sound(seed):
    """Every method's side of a combination with a control part holds the exact sup of row . x +
    u_row . u over all attacks; the sign attack and Monte Carlo on each side stay inside the
    certified sides, and the sign attack reaches most of the way (the loop is linear)."""
    problem, K, row, u_row = _u_row_loop(seed)
    setup = prepare(problem)
    eq = setup.equilibrium
    centre = float(row @ eq.x_star + u_row @ eq.u_star)
    exact = _u_row_exact(problem, K, row, u_row)
    sides = {}
    for method in ("alg1", "support", "tight", "lemma1"):
        cert = METHODS[method](problem, setup)
        assert cert.certified, (method, cert.reason)
        lo, hi = cert.sides["z"]
        assert hi[0] - centre >= exact and centre - lo[0] >= exact, method
        sides[method] = (lo[0], hi[0])
    lo, hi = max(s[0] for s in sides.values()), min(s[1] for s in sides.values())  # the tightest sides
    for side, reach in ((1, hi), (-1, lo)):
        res = attack(problem, ("z", 0, side), "sign", T=300)
        assert side * (res.max_deviation - reach) <= 0.0
        assert abs(res.max_deviation - centre) >= 0.9 * exact
        # The attack's reported peak is row . x + u_row . u of the real loop at the same steps.
        z = res.trajectory.x[0, :-1] @ row + res.trajectory.u[0] @ u_row
        assert (z.max() if side > 0 else z.min()) == pytest.approx(res.max_deviation)
    mc = montecarlo(problem, ("z", 0, 1), steps=5_000, trajectories=10, seed=seed)
    low, high = mc.extremes["z"]
    assert lo <= low[0] and high[0] <= hi and mc.max_abs <= hi
    assert mc.equilibrium_value == pytest.approx(centre)


def test_a_combination_over_the_controls_alone_is_the_box_of_u():
    """A row over the controls alone: its certified sides are u_row . u over the certified box of
    u (interval arithmetic), and the limit is checked against them."""
    problem, K, row, u_row = _u_row_loop(0)
    assert not np.any(row)
    setup = prepare(problem)
    cert = METHODS["alg1"](problem, setup)
    u_lo, u_hi = cert.sides["u"]
    lo, hi = cert.sides["z"]
    box_lo = np.minimum(u_row * u_lo, u_row * u_hi).sum()
    box_hi = np.maximum(u_row * u_lo, u_row * u_hi).sum()
    assert lo[0] <= box_lo and hi[0] >= box_hi
    assert lo[0] == pytest.approx(box_lo, rel=1e-6) and hi[0] == pytest.approx(box_hi, rel=1e-6)
    # A limit between the rest value and the certified side is refused on that side.
    centre = float(u_row @ setup.equilibrium.u_star)
    tight = replace(problem.limits.z[0], hi=(centre + hi[0]) / 2.0)
    refused = METHODS["alg1"](replace(problem, limits=replace(problem.limits, z=(tight,))), setup)
    assert refused.status == "not_certified" and refused.reason.startswith("c upper bound")


def test_trajectories_and_runs_check_a_combination_over_the_controls_at_the_steps_of_u():
    comb = Combination(np.array([1.0, 0.0]), -np.inf, 1.0, "push", u_row=np.array([2.0]))
    limits = Limits(np.full(2, np.inf), np.full(2, np.inf), INF, z=(comb,))
    x = np.array([[[0.0, 0.0], [0.5, 0.0], [0.9, 0.0]]])  # x[2] = 0.9 alone would pass; there is no u[2]
    u = np.array([[[0.1], [0.3]]])  # z = x[t] + 2 u[t]: 0.2, 1.1 (t = 0, 1)
    traj = Trajectory(x=x, y=np.zeros((1, 2, 2)), u=u)
    low, high = traj.extremes(limits)["z"]
    assert low[0, 0] == pytest.approx(0.2) and high[0, 0] == pytest.approx(1.1)
    assert broken_limits(limits, traj.peaks(), traj.extremes(limits)) == ("push",)


def test_spec_reads_a_combination_over_the_controls_in_their_units():
    from nncert_cli.policy.readers.contents import PolicyFile

    network = PolicyFile(layers=[(np.zeros((1, 2)), np.zeros(1))], activations=(), kind="state dict")
    raw = spec_dict({"z": [{"row": {"D": 1}, "u_row": [2.0], "hi": 3, "name": "push"}, {"u_row": 1.5, "lo": -1}]})
    raw["units"]["u"] = ["kN"]  # one spec unit of u is 1000 physical
    spec = spec_from_dict(raw, base_dir=Path("."), network=network)
    first, second = spec.problem.limits.z
    assert first.row.tolist() == [1.0, 0.0] and first.u_row.tolist() == pytest.approx([2e-3]) and first.over_u
    assert not np.any(second.row) and second.u_row.tolist() == pytest.approx([1.5e-3]) and second.name == "z[1]"


def test_cli_reports_and_attacks_a_combination_over_the_controls(cli, tmp_path):
    from conftest import write_case

    z = [{"row": {"theta": 1.0}, "u_row": [0.5], "lo": -400.0, "hi": 400.0, "name": "push"}]
    spec = write_case(tmp_path, spec={"limits": {"x": {"theta": 500}, "z": z}, "watch": "push"})
    result = cli("certify", spec, "--method", "support", "--json")
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["limits"]["z"][0]["u_row"] == [0.5] and doc["watch"]["name"] == "push"
    assert doc["status"] == "certified", doc["reason"]
    lower, upper = doc["watch"]["bound"]
    table = cli("certify", spec, "--method", "support").stdout
    assert "push = theta + 0.5 u[0]" in table
    for side, bound in (("upper", upper), ("lower", lower)):
        run = cli("attack", spec, "--target", f"push:{side}", "--horizon", "300", "--json")
        assert run.exit_code == 0, run.output
        (target,) = json.loads(run.stdout)["targets"]
        reached = target["max_deviation"]
        assert reached <= upper if side == "upper" else reached >= lower
        assert abs(reached) >= 0.5 * abs(bound)  # the attack pushes the combination, not nothing
