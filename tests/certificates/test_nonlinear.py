"""Certificates for the true nonlinear plant (`--plant nonlinear`, certificates/remainder.py).

Every certificate here is attacked on the true dynamics (the expressions, not the linear model):
no simulated state or control may leave the certified bounds. The remainder bound is checked
against the remainder evaluated at 60 digits (mpmath) at sampled points of its box.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import mpmath
import numpy as np
import pytest
import yaml

from nncert_cli import api
from nncert_cli.attacks.search import attack
from nncert_cli.bounds.interval import IntervalDomainError
from nncert_cli.certificates.methods import METHODS, certifier
from nncert_cli.certificates.remainder import certify_nonlinear, nonlinear_equilibrium, nonlinear_loop, remainder_bound
from nncert_cli.errors import ArgumentError
from nncert_cli.loop.dynamics import parse_dynamics
from nncert_cli.loop.simulate import closed_loop, simulate
from tests.loop.test_dynamics import MP
from tests.randomcases import random_mlp

ROOT = Path(__file__).resolve().parents[2]
mpmath.mp.dps = 60


def pendulum_raw() -> dict:
    raw = yaml.safe_load((ROOT / "specs/pendulum.yaml").read_text())
    raw["policy"]["file"] = str(ROOT / "examples/pendulum/lqr_clone.pt")
    return raw


def attacked_peaks(spec, w: float, T: int = 600, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """max_t |x| and |u| over the sign attack on every state and random sign sequences, all
    simulated on the spec's nonlinear dynamics."""
    problem = spec.with_w(w).problem
    loop = closed_loop(problem, plant="nonlinear", dynamics=spec.dynamics)
    assert loop.name == "nonlinear"
    x_peak = np.zeros(spec.plant.n)
    u_peak = np.zeros(spec.plant.m)
    for i in range(spec.plant.n):
        res = attack(problem, ("x", i), "sign", T=T, loop=loop)
        x_peak = np.maximum(x_peak, res.peaks["x"])
        u_peak = np.maximum(u_peak, res.peaks["u"])
    rng = np.random.default_rng(seed)
    w_seq = problem.w_bar * rng.choice([-1.0, 1.0], size=(32, T, spec.plant.q))
    traj = simulate(loop, w_seq)
    peaks = traj.peaks()
    return np.maximum(x_peak, peaks["x"].max(axis=0)), np.maximum(u_peak, peaks["u"].max(axis=0))


# ----------------------------------------------------------------------------- the cart-pole
@pytest.mark.parametrize("method", ["alg1", "support"])
def test_cartpole_certified_on_its_nonlinear_dynamics_at_w_1(method):
    nl = api.certify(ROOT / "specs/cartpole.yaml", w=1.0, method=method, plant="nonlinear")
    lin = api.certify(ROOT / "specs/cartpole.yaml", w=1.0, method=method)
    assert nl.certified and lin.certified
    theta_nl, theta_lin = nl.bounds["x"][2], lin.bounds["x"][2]
    assert theta_nl <= 1.05 * theta_lin, (theta_nl, theta_lin)
    doc = nl.to_dict()
    assert doc["plant"] == "nonlinear" and doc["remainder_rounds"] >= 2
    # The remainder bound that closed covers what the final set needs.
    assert np.all(np.asarray(doc["remainder_needed"]) <= np.asarray(doc["remainder_bar"]))


# ----------------------------------------------------------------------------- the pendulum
def test_pendulum_equilibrium_newton_against_the_linear_one():
    spec = api.load(pendulum_raw())
    x_nl, converged = nonlinear_equilibrium(spec.dynamics, spec.problem)
    assert converged
    u = spec.policy(spec.plant.C @ x_nl)
    np.testing.assert_allclose(spec.dynamics(x_nl[None], u[None])[0], x_nl, atol=1e-14)
    loop = nonlinear_loop(spec.dynamics, spec.problem)
    # pi(0) != 0 moves the rest angle off 0; sin bends a little there, so the two differ slightly.
    assert abs(x_nl[0]) > 1e-3
    assert abs(x_nl[0] - loop.x_star_linear[0]) < 1e-3 * abs(x_nl[0])


@pytest.mark.slow
def test_pendulum_certified_at_a_large_fraction_of_the_linear_level_and_attacked():
    spec = api.load(pendulum_raw())
    lin = api.bisect(spec, 0.3, methods=["support"]).w_star("support")[0]
    nl = api.bisect(spec, 0.3, methods=["support"], plant="nonlinear").w_star("support")[0]
    assert nl >= 0.85 * lin, (nl, lin)
    cert = api.certify(spec, w=nl, method="support", plant="nonlinear")
    assert cert.certified
    x_peak, u_peak = attacked_peaks(spec, nl * spec.level_unit)
    assert np.all(x_peak <= cert.certificate.x_bar) and np.all(u_peak <= cert.certificate.u_bar)


def test_pendulum_certificate_holds_under_attack_on_the_true_dynamics():
    spec = api.load(pendulum_raw())
    cert = api.certify(spec, w=0.05, method="support", plant="nonlinear")
    assert cert.certified
    x_peak, u_peak = attacked_peaks(spec, 0.05, T=300)
    assert np.all(x_peak <= cert.certificate.x_bar) and np.all(u_peak <= cert.certificate.u_bar)
    # The attack reaches far enough for the bound to be a real claim, not a trivial one.
    assert x_peak[0] > 0.2 * cert.certificate.x_bar[0]


# ----------------------------------------------------------------------------- random plants
TERMS = [
    "{c}*sin({a})*{b}",
    "{c}*{a}**2",
    "{c}*{a}**3",
    "{c}*(cos({a}) - 1)",
    "{c}*tanh({a})*u0",
    "{c}*{a}*u0",
    "{c}*({a} - sin({a}))",
    "{c}*exp({a})*{b}",
]


def random_nonlinear_spec(seed: int) -> dict:
    """A 2- or 3-state plant: a stable linear part plus random polynomial and trigonometric terms."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 4))
    names = [f"s{i}" for i in range(n)]
    A = rng.normal(size=(n, n))
    A *= 0.7 / max(np.abs(np.linalg.eigvals(A)).max(), 1e-9)
    B = rng.normal(size=n) * 0.5
    exprs = []
    for i in range(n):
        lin = " + ".join(f"({float(A[i, j])!r})*{names[j]}" for j in range(n)) + f" + ({float(B[i])!r})*u0"
        extra = []
        for _ in range(int(rng.integers(1, 3))):
            term = TERMS[rng.integers(len(TERMS))]
            a, b = rng.choice(names, size=2)
            extra.append(term.format(c=repr(round(float(rng.normal() * 0.3), 3)), a=a, b=b))
        exprs.append(lin + " + " + " + ".join(extra))
    layers = random_mlp(rng, n, 1, 2, 8, scale=0.3)
    raw = {
        "nncert": 1,
        "name": f"random-{seed}",
        "plant": {
            "state_names": names,
            "dynamics": {"x_next": exprs},
            "B_w": (rng.normal(size=n) * 0.5).tolist(),
            "D_w": (rng.normal(size=n) * 0.5).tolist(),
        },
        "attack": {"w_inf": float(rng.uniform(0.05, 0.4))},
        "policy": {"activation": "relu"},
    }
    return raw, layers


@pytest.mark.parametrize("seed", range(8))
def test_random_nonlinear_certificates_survive_attacks_on_the_true_dynamics(seed):
    raw, layers = random_nonlinear_spec(seed)
    spec = api.load(raw, policy=layers)
    for method in ("alg1", "support"):
        certify = certifier(spec, method, "nonlinear")
        w = spec.problem.w_inf
        for _ in range(8):  # halve the level until it certifies: each loop is checked where it holds
            cert = certify(spec.with_w(w).problem)
            if cert.certified:
                break
            assert cert.status in ("not_certified", "inconclusive")
            w /= 2.0
        assert cert.certified, (method, cert.reason)
        x_peak, u_peak = attacked_peaks(spec, w, T=200, seed=seed)
        assert np.all(x_peak <= cert.x_bar), (method, x_peak, cert.x_bar)
        assert np.all(u_peak <= cert.u_bar), (method, u_peak, cert.u_bar)


def test_a_runaway_remainder_is_inconclusive_not_an_overflow():
    raw, layers = random_nonlinear_spec(1)
    spec = api.load(raw, policy=layers)
    cert = certifier(spec, "alg1", "nonlinear")(spec.with_w(0.15).problem)
    assert cert.status == "inconclusive" and "diverges" in cert.reason


@pytest.mark.parametrize("seed", range(10))
def test_remainder_bound_covers_the_exact_remainder(seed):
    raw, _ = random_nonlinear_spec(100 + seed)
    names = raw["plant"]["state_names"]
    n = len(names)
    dyn = parse_dynamics(raw["plant"]["dynamics"], tuple(names), 1, continuous=False, dt=None)
    rng = np.random.default_rng(seed)
    z_star = rng.normal(size=n + 1) * 0.3
    A, B = dyn.jacobian(z_star[:n], z_star[n:])
    M = np.hstack([A, B])
    for radius in (1e-3, 1e-2, 0.1, 0.5):
        lo, hi = z_star - radius * rng.uniform(0.2, 1, n + 1), z_star + radius * rng.uniform(0.2, 1, n + 1)
        bound = remainder_bound(dyn, M, z_star, lo, hi)
        f_star = [e.eval([mpmath.mpf(float(v)) for v in z_star], MP) for e in dyn.exprs]
        for _ in range(40):
            z = rng.uniform(lo, hi)
            z[rng.random(n + 1) < 0.3] = lo[0]  # corners too
            z = np.clip(z, lo, hi)
            zm = [mpmath.mpf(float(v)) for v in z]
            for i, e in enumerate(dyn.exprs):
                lin = sum(mpmath.mpf(float(M[i, k])) * (zm[k] - mpmath.mpf(float(z_star[k]))) for k in range(n + 1))
                r = e.eval(zm, MP) - f_star[i] - lin
                assert mpmath.fabs(r) <= mpmath.mpf(float(bound[i])), (seed, radius, i)
    # Quadratic in the radius: ten times smaller, about a hundred times smaller.
    small = remainder_bound(dyn, M, z_star, z_star - 1e-3, z_star + 1e-3)
    smaller = remainder_bound(dyn, M, z_star, z_star - 1e-4, z_star + 1e-4)
    assert np.all(smaller <= small / 30 + 1e-15)


# ----------------------------------------------------------------------------- refusals
def test_set_leaving_the_domain_is_inconclusive_with_the_reason():
    raw, layers = random_nonlinear_spec(0)
    names = raw["plant"]["state_names"]
    raw["plant"]["dynamics"]["x_next"][0] += f" + 0.01*log(1.02 + {names[0]})"
    raw["attack"]["w_inf"] = 0.1
    spec = api.load(raw, policy=layers)
    found = None
    for w in (0.1, 0.3, 1.0, 3.0, 10.0):
        cert = certifier(spec, "alg1", "nonlinear")(spec.with_w(w).problem)
        if "domain" in cert.reason:
            found = cert
            break
    assert found is not None and found.status == "inconclusive"
    assert "plant.dynamics.x_next[0]" in found.reason and names[0] in found.reason


def test_remainder_over_a_pole_raises():
    dyn = parse_dynamics({"x_next": ["a/(b - 1)", "b"]}, ("a", "b"), 1, continuous=False, dt=None)
    with pytest.raises(IntervalDomainError):
        remainder_bound(dyn, np.zeros((2, 3)), np.zeros(3), -2 * np.ones(3), 2 * np.ones(3))


def continuous_pendulum_raw() -> dict:
    raw = yaml.safe_load((ROOT / "specs/pendulum-continuous.yaml").read_text())
    raw["policy"]["file"] = str(ROOT / "examples/pendulum/lqr_clone.pt")
    return raw


def _flow(z: np.ndarray, dt: float = 0.05) -> np.ndarray:
    """The pendulum's sampled map by scipy's adaptive integrator at tight tolerances (a reference)."""
    from scipy.integrate import solve_ivp

    sol = solve_ivp(
        lambda t, x: [x[1], 9.81 * np.sin(x[0]) - 0.1 * x[1] + z[2]], (0.0, dt), z[:2], rtol=1e-12, atol=1e-14
    )
    return sol.y[:, -1]


PENDULUM_DX = {"dx": ["omega", "9.81*sin(theta) - 0.1*omega + u0"]}


def test_flow_enclosure_contains_the_sampled_map_quick():
    from nncert_cli.bounds.flow import flow_enclosure
    from nncert_cli.bounds.interval import Interval

    dyn = parse_dynamics(PENDULUM_DX, ("theta", "omega"), 1, continuous=True, dt=0.05)
    c, r = np.array([0.2, -0.3, 0.5]), np.array([0.05, 0.1, 0.2])
    X, W = flow_enclosure(dyn, [Interval(np.float64(a - b), np.float64(a + b)) for a, b in zip(c, r)], 0.05, 8)
    for z in np.random.default_rng(1).uniform(c - r, c + r, size=(4, 3)):
        x = _flow(z)
        assert all(X[i].lo <= x[i] <= X[i].hi for i in range(2))
        dk = (_flow(z + [0, 0, 1e-6]) - _flow(z - [0, 0, 1e-6])) / 2e-6
        assert all(W[i][2].lo - 1e-7 <= dk[i] <= W[i][2].hi + 1e-7 for i in range(2))
    # From a single start the enclosure is narrow, and must still hold the exact flow (an Euler
    # step without its a priori box would miss it by O(h^2) per step).
    z = np.array([0.3, -0.2, 0.4])
    X, W = flow_enclosure(dyn, [Interval(np.float64(v), np.float64(v)) for v in z], 0.05, 8)
    x = _flow(z)
    assert all(X[i].lo <= x[i] <= X[i].hi for i in range(2)) and max(float(v.hi - v.lo) for v in X) < 1e-2
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1e-5
        dk = (_flow(z + e) - _flow(z - e)) / 2e-5
        assert all(W[i][k].lo - 1e-8 <= dk[i] <= W[i][k].hi + 1e-8 for i in range(2)), k


@pytest.mark.slow
def test_flow_enclosure_contains_the_sampled_map_and_its_jacobian():
    from nncert_cli.bounds.flow import flow_enclosure
    from nncert_cli.bounds.interval import Interval

    dyn = parse_dynamics(PENDULUM_DX, ("theta", "omega"), 1, continuous=True, dt=0.05)
    rng = np.random.default_rng(0)
    for c, r in (([0.2, -0.3, 0.5], [0.05, 0.1, 0.2]), ([0.0, 0.0, 0.0], [0.3, 0.5, 1.0])):
        c, r = np.array(c), np.array(r)
        X, W = flow_enclosure(dyn, [Interval(np.float64(a - b), np.float64(a + b)) for a, b in zip(c, r)], 0.05)
        for _ in range(15):
            z = rng.uniform(c - r, c + r)
            x = _flow(z)
            assert all(X[i].lo <= x[i] <= X[i].hi for i in range(2))
            for k in range(3):
                e = np.zeros(3)
                e[k] = 1e-6
                dk = (_flow(z + e) - _flow(z - e)) / 2e-6  # central difference: error ~1e-9
                assert all(W[i][k].lo - 1e-7 <= dk[i] <= W[i][k].hi + 1e-7 for i in range(2)), k
    # Shrinks with the box: a point start gives a Jacobian enclosure 1e-3 wide at most.
    _, W = flow_enclosure(dyn, [Interval(np.float64(v), np.float64(v)) for v in (0.1, 0.0, 0.0)], 0.05)
    assert max(float(w.hi - w.lo) for row in W for w in row) < 1e-3


@pytest.mark.slow
def test_continuous_time_pendulum_certified_and_attacked_on_its_flow():
    spec = api.load(continuous_pendulum_raw())
    nl = api.certify(spec, w=0.03, method="support", plant="nonlinear")
    lin = api.certify(spec, w=0.03, method="support")
    assert nl.certified and lin.certified
    assert lin.bounds["x"][0] <= nl.bounds["x"][0] <= 1.2 * lin.bounds["x"][0]
    x_peak, u_peak = attacked_peaks(spec, 0.03, T=200)  # RK4 with 10 steps per sample: a simulation
    assert np.all(x_peak <= nl.certificate.x_bar) and np.all(u_peak <= nl.certificate.u_bar)


def test_continuous_time_refusals_say_why():
    spec = api.load(pendulum_raw())
    with_abs = parse_dynamics(
        {"dx": ["omega", "9.81*sin(theta) - abs(omega) + u0"]}, spec.state_names, 1, continuous=True, dt=0.05
    )
    cert = certify_nonlinear(spec.problem, nonlinear_loop(with_abs, spec.problem), METHODS["alg1"], "alg1")
    assert cert.status == "inconclusive" and "abs()" in cert.reason and not cert.certified
    problem = replace(spec.problem, plant=replace(spec.problem.plant, B_w=np.ones((2, 1))))
    plain = parse_dynamics({"dx": ["omega", "9.81*sin(theta) + u0"]}, spec.state_names, 1, continuous=True, dt=0.05)
    cert = certify_nonlinear(problem, nonlinear_loop(plain, problem), METHODS["alg1"], "alg1")
    assert cert.status == "inconclusive" and "B_w" in cert.reason


def linear_pendulum_raw() -> dict:
    raw = pendulum_raw()
    spec = api.load(raw)
    del raw["plant"]["dynamics"]
    raw["plant"].update(A=spec.plant.A.tolist(), B=spec.plant.B.tolist())
    return raw


def test_nonlinear_without_expressions_is_an_argument_error():
    with pytest.raises(ArgumentError, match="plant.dynamics"):
        api.certify(linear_pendulum_raw(), plant="nonlinear")


@pytest.mark.slow
def test_cli_nonlinear_without_expressions_exits_2(tmp_path):
    raw = linear_pendulum_raw()
    path = tmp_path / "linear.yaml"
    path.write_text(yaml.safe_dump(raw))
    out = subprocess.run(
        [sys.executable, "-m", "nncert_cli", "certify", str(path), "--plant", "nonlinear"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr


def test_cartpole_simulations_agree_on_expressions_and_simulator():
    spec = api.load(ROOT / "specs/cartpole.yaml")
    problem = spec.with_w(2.0).problem
    by_expr = closed_loop(problem, plant="nonlinear", dynamics=spec.dynamics)
    by_sim = closed_loop(problem, plant="nonlinear", simulator="cartpole", x0=by_expr.x0)
    w = problem.w_bar * np.random.default_rng(1).choice([-1.0, 1.0], size=(4, 400, 1))
    np.testing.assert_allclose(simulate(by_expr, w).x, simulate(by_sim, w).x, rtol=1e-9, atol=1e-12)


def test_batch_runs_the_nonlinear_plant(tmp_path):
    from nncert_cli.batch import collect, run_entry

    entries = collect([str(ROOT / "specs/cartpole.yaml")], command="certify", plant="nonlinear")
    answer = run_entry(entries[0])
    assert answer["status"] == "certified" and answer["plant"] == "nonlinear" and "plant=nonlinear" in answer["key"]
