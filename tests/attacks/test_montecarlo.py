"""Monte Carlo: stationary statistics of a loop computed by hand, seeds, exact step counts,
progress, the consistency of its peaks with the certificate and the sign attack, and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nncert_cli.attacks.montecarlo import montecarlo
from nncert_cli.attacks.search import attack
from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.errors import ArgumentError
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Limits, Problem
from nncert_cli.loop.simulate import closed_loop
from nncert_cli.policy.network import make_policy
from nncert_cli.spec.loader import load_spec


def linear_policy(K, offset: float = 10.0):
    K = np.atleast_2d(np.asarray(K, dtype=np.float64))
    m = K.shape[0]
    return make_policy([(K, np.full(m, offset)), (np.eye(m), np.full(m, -offset))])


def one_state(lam: float, w_inf: float, limit: float = np.inf) -> Problem:
    """x+ = 0.9 x + u + w, u = (lam - 0.9) x: x+ = lam x + w."""
    plant = make_plant([[0.9]], [[1.0]], B_w=[[1.0]])
    limits = Limits(x=np.array([limit]), y=np.array([np.inf]), u=np.array([np.inf]))
    return Problem(plant=plant, policy=linear_policy([[lam - 0.9]]), limits=limits, w_inf=w_inf)


@pytest.mark.parametrize("dist, var_w", [("uniform", 1.0 / 3.0), ("sign", 1.0)])
def test_stationary_std_of_a_one_state_loop(dist, var_w):
    # x+ = lam x + w, w i.i.d. with variance var_w w_inf^2: stationary std w_inf sqrt(var_w / (1 - lam^2)).
    lam, w_inf = 0.8, 2.0
    res = montecarlo(one_state(lam, w_inf), ("x", 0), steps=400_000, dist=dist, seed=3, trajectories=400)
    expected = w_inf * np.sqrt(var_w / (1 - lam**2))
    assert res.std == pytest.approx(expected, rel=0.02)
    assert abs(res.mean) < 0.03 * expected
    assert res.max_abs <= w_inf / (1 - lam)  # the worst case, reached only by w = +-w_inf for ever
    assert res.max_abs > 2.5 * expected
    assert res.steps == 400_000 and res.trajectories == 400 and res.horizon == 1000


def test_same_seed_same_numbers_and_exact_step_count():
    problem = one_state(0.5, 1.0)
    a = montecarlo(problem, ("x", 0), steps=12_345, seed=7, trajectories=4)
    b = montecarlo(problem, ("x", 0), steps=12_345, seed=7, trajectories=4)
    c = montecarlo(problem, ("x", 0), steps=12_345, seed=8, trajectories=4)
    assert (a.mean, a.std, a.max_abs, a.t_max) == (b.mean, b.std, b.max_abs, b.t_max)
    assert (a.mean, a.std) != (c.mean, c.std)
    assert a.steps == 12_345 and a.trajectories == 4 and a.horizon == 3087  # 3086 * 4 + 1 = 12,345


def test_trajectories_are_spread_over_long_horizons():
    res = montecarlo(one_state(0.5, 1.0), ("x", 0), steps=5_000, trajectories=1000)
    assert res.trajectories == 5 and res.horizon == 1000
    assert montecarlo(one_state(0.5, 1.0), ("x", 0), steps=10).trajectories == 1


def test_progress_is_reported_to_the_end():
    calls = []
    montecarlo(one_state(0.5, 1.0), ("x", 0), steps=300_000, progress=lambda done, total: calls.append((done, total)))
    assert len(calls) > 1
    assert [d for d, _ in calls] == sorted(d for d, _ in calls)
    assert calls[-1] == (300_000, 300_000)


def test_violation_is_reported():
    res = montecarlo(one_state(0.9, 1.0, limit=2.0), ("x", 0), steps=50_000)
    assert res.violates and res.violations == ("x[0]",)
    assert not montecarlo(one_state(0.9, 1.0, limit=10.0), ("x", 0), steps=50_000).violates  # 10 = w / (1 - lam)


def test_random_attacks_stay_below_the_sign_attack_and_the_certificate(case):
    # On a certified cart-pole loop: Monte Carlo's peak <= the sign attack's <= the certified bound,
    # and at level 5 the sign attack is several times Monte Carlo's max (the paper: 31.4 vs 5.2).
    spec = load_spec(case).with_w(5.0)
    cert = algorithm1(spec.problem)
    assert cert.certified
    sign = attack(spec.problem, spec.watch, "sign")
    for dist in ("uniform", "sign"):
        mc = montecarlo(spec.problem, spec.watch, steps=200_000, dist=dist, seed=0)
        assert mc.max_abs < sign.max_deviation <= cert.x_bar[2]
        assert np.all(mc.peaks["x"] <= cert.x_bar) and np.all(mc.peaks["u"] <= cert.u_bar)
    uniform = montecarlo(spec.problem, spec.watch, steps=200_000, seed=0)
    assert sign.max_deviation > 3 * uniform.max_abs


def test_nonlinear_plant_close_to_linear_at_small_levels(case):
    spec = load_spec(case).with_w(2.0)
    lin = montecarlo(spec.problem, spec.watch, steps=20_000, seed=1)
    nonlin = montecarlo(
        spec.problem,
        spec.watch,
        steps=20_000,
        seed=1,
        loop=closed_loop(spec.problem, plant="nonlinear", simulator="cartpole"),
    )
    assert nonlin.plant == "nonlinear"
    assert nonlin.std == pytest.approx(lin.std, rel=1e-2)


def test_errors():
    problem = one_state(0.5, 1.0)
    for kwargs, msg in (
        (dict(dist="gauss"), "^dist: "),
        (dict(steps=0), "^steps: "),
        (dict(trajectories=0), "^trajectories: "),
        (dict(seed=-1), "^seed: "),
    ):
        with pytest.raises(ArgumentError, match=msg):
            montecarlo(problem, ("x", 0), **kwargs)
    with pytest.raises(ArgumentError, match="^target: "):
        montecarlo(problem, ("u", 3))


def test_cli_montecarlo(cli, case):
    args = ("montecarlo", case, "--w", "5", "--steps", "50000", "--seed", "4", "--json")
    first, second = cli(*args), cli(*args)
    assert first.exit_code == 0, first.output
    assert first.stdout == second.stdout  # same seed, same JSON
    doc = json.loads(first.stdout)
    for key in ("schema", "dist", "w_inf", "seed", "steps", "mean", "std", "max_abs", "violates"):
        assert key in doc
    assert doc["schema"] == "nncert/montecarlo/v1" and doc["steps"] == 50_000
    spec = load_spec(case).with_w(5.0)
    lib = montecarlo(spec.problem, spec.watch, steps=50_000, seed=4)
    assert doc["std"] == pytest.approx(lib.std / spec.scale, rel=1e-12)
    assert doc["max_abs"] == pytest.approx(lib.max_abs / spec.scale, rel=1e-12)
    other = json.loads(cli("montecarlo", case, "--w", "5", "--steps", "50000", "--seed", "5", "--json").stdout)
    assert other["std"] != doc["std"]
    broken = cli("montecarlo", case, "--w", "60", "--steps", "50000", "--dist", "sign", "--json")
    assert broken.exit_code == 1 and json.loads(broken.stdout)["violations"] == ["x[2]"]
    table = cli("montecarlo", case, "--w", "5", "--steps", "20000")
    assert table.exit_code == 0 and table.stderr == "" and "theta" in table.stdout
    for extra, msg in (
        (("--steps", "0"), "--steps"),
        (("--dist", "gauss"), "--dist"),
        (("--plant", "nonlinear"), "simulator"),
        (("--target", "u[4]"), "--target"),
    ):
        bad = cli("montecarlo", case, *extra)
        assert bad.exit_code == 2, extra
        assert msg in bad.stderr, (extra, bad.stderr)
