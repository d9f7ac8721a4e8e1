"""Initial-state sets (`initial:` in the spec; docs/method.md, "Initial set").

The free-response bound against hand-derived values and long truncated maxima, certificates
that hold for every start in the set (attacked from the worst start, and from random starts),
byte-identical results with a zero-size set, and the spec errors.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.linalg
from conftest import DELETE
from hypothesis import given, settings
from hypothesis import strategies as st

from nncert_cli.attacks.montecarlo import montecarlo
from nncert_cli.attacks.search import attack
from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.certificates.support import support_certificate
from nncert_cli.loop.initial import InitialSet, free_response
from nncert_cli.loop.simulate import closed_loop, simulate
from nncert_cli.loop.transfer import TailBoundError
from nncert_cli.report import certificate_dict, dumps
from nncert_cli.spec.loader import load_spec


# --------------------------------------------------------------------------- the free response
def test_free_response_one_state_by_hand():
    # x+ = a x from x0 in c +/- r: |a^t x0| peaks at t = 0 when |a| < 1, so F = |c| + r.
    fr = free_response(np.array([[0.9]]), np.array([[1.0], [2.0]]), np.array([0.3]), np.array([0.5]))
    assert fr.bound() == pytest.approx([0.8, 1.6], rel=1e-8)
    assert np.all(fr.bound() >= [0.8, 1.6])


def test_free_response_peaks_late_on_a_non_normal_loop():
    # A = [[0.5, 4], [0, 0.5]], x0 = (0, 1): x_0[t] = 4 t 0.5^(t-1), which peaks at t = 1, 2 (value 4);
    # a bound that stopped at t = 0 would say 0.
    A = np.array([[0.5, 4.0], [0.0, 0.5]])
    fr = free_response(A, np.eye(2), np.array([0.0, 1.0]), np.zeros(2))
    assert fr.bound()[0] == pytest.approx(4.0, rel=1e-8)
    assert fr.bound()[0] >= 4.0


def test_free_response_refuses_an_unstable_loop():
    with pytest.raises(TailBoundError):
        free_response(np.array([[1.01]]), np.eye(1), np.zeros(1), np.ones(1))


@settings(max_examples=40, deadline=None, database=None)
@given(seed=st.integers(0, 10_000), radius=st.floats(0.0, 2.0), rho=st.floats(0.5, 0.97))
def test_free_response_is_never_below_a_long_truncated_maximum(seed, radius, rho):
    """Every vertex start, simulated for 4000 steps, stays within the bound (which is also no
    looser than 1e-6 relative to the maximum over the vertices, the worst starts of a box)."""
    rng = np.random.default_rng(seed)
    n = 3
    M = rng.standard_normal((n, n))
    A = rho * M / max(np.abs(np.linalg.eigvals(M)))
    C = rng.standard_normal((2, n))
    c = rng.standard_normal(n)
    r = np.full(n, radius)
    fr = free_response(A, C, c, r)
    bound = fr.bound()
    vertices = np.array(np.meshgrid(*[[-1.0, 1.0]] * n)).reshape(n, -1).T
    x = c + vertices * r
    peak = np.abs(x @ C.T).max(axis=0)
    for _ in range(4000):
        x = x @ A.T
        peak = np.maximum(peak, np.abs(x @ C.T).max(axis=0))
    assert np.all(peak <= bound)
    # The head is exact over t < T; the vertices attain |C A^t c| + |C A^t| r.
    assert np.all(bound <= peak * (1 + 1e-6) + 1e-12)


# --------------------------------------------------------------------------- certificates
@pytest.fixture
def boxed(tmp_path, make_case):
    return load_spec(make_case(tmp_path, spec={"initial": {"box": {"theta": 8, "theta_dot": 8, "eta": 40}}}))


@pytest.mark.parametrize("method", ["alg1", "support", "tight"])
def test_attacks_from_the_set_never_exceed_the_certified_bound(boxed, method):
    from nncert_cli.certificates.tight import tight_certificate

    spec = boxed.with_w(1.0)
    fn = {"alg1": algorithm1, "support": support_certificate, "tight": tight_certificate}[method]
    cert = fn(spec.problem)
    assert cert.certified
    watch = spec.watch
    bound = cert.x_bar[watch[1]]
    for how in ("sign", "best"):
        res = attack(spec.problem, watch, how, T=800)
        assert res.max_deviation <= bound
        lo, hi = spec.problem.initial.bounds(cert.equilibrium.x_star)
        assert np.all(res.x0 >= lo - 1e-15) and np.all(res.x0 <= hi + 1e-15)
    # Random starts in the set under the sign attack's sequence, on every state.
    loop = closed_loop(spec.problem)
    rng = np.random.default_rng(1)
    lo, hi = spec.problem.initial.bounds(cert.equilibrium.x_star)
    x0 = rng.uniform(lo, hi, (64, spec.plant.n))
    w = attack(spec.problem, watch, "sign", T=800).w
    traj = simulate(loop, np.broadcast_to(w, (64, *w.shape)), x0=x0)
    assert np.all(np.abs(traj.x).max(axis=(0, 1)) <= cert.x_bar)
    mc = montecarlo(spec.problem, watch, steps=20_000, trajectories=20)
    assert mc.max_abs <= bound


def test_the_set_costs_what_its_free_response_adds(tmp_path, make_case):
    """The bound grows with the set and the worst start reaches beyond the no-set attack."""
    base = load_spec(make_case(tmp_path / "a"))
    boxed = load_spec(make_case(tmp_path / "b", spec={"initial": {"box": {"theta": 20}}}))
    c0, c1 = algorithm1(base.problem), algorithm1(boxed.problem)
    assert c1.x_bar[2] > c0.x_bar[2] + 19.0 * base.scale  # at least the box itself, at t = 0
    a0 = attack(base.problem, base.watch, "best", T=600)
    a1 = attack(boxed.problem, boxed.watch, "best", T=600)
    assert a1.max_deviation > a0.max_deviation
    assert a1.max_deviation <= c1.x_bar[2]


def test_tight_takes_the_initial_set(boxed):
    # tight adds the start's free response like support does: never below support's own
    # initial-set term, and at least the bound without the set.
    from dataclasses import replace

    from nncert_cli.certificates.tight import tight_certificate

    with_set = tight_certificate(boxed.problem)
    without = tight_certificate(replace(boxed.problem, initial=None))
    assert with_set.status == "certified"
    assert np.all(with_set.x_bar >= without.x_bar)
    assert with_set.x_bar[2] > without.x_bar[2]


def test_an_absolute_box_is_its_centre_plus_radius(tmp_path, make_case):
    rel = load_spec(make_case(tmp_path / "a", spec={"initial": {"box": [0, 0, 5, 0]}}))
    x_star = algorithm1(rel.problem).equilibrium.x_star / rel.scale  # 0 for this policy
    lower = (x_star + [0, 0, -5, 0]).tolist()
    upper = (x_star + [0, 0, 5, 0]).tolist()
    absolute = load_spec(make_case(tmp_path / "b", spec={"initial": {"lower": lower, "upper": upper}}))
    a, b = algorithm1(rel.problem), algorithm1(absolute.problem)
    assert b.x_bar == pytest.approx(a.x_bar, rel=1e-9, abs=1e-15)  # the same set, two spellings


@pytest.mark.parametrize("method", ["lemma1", "lemma1-sampled"])
def test_methods_without_the_set_answer_inconclusive(boxed, method):
    from nncert_cli.certificates.methods import METHODS
    from nncert_cli.loop.setup import prepare

    if method not in METHODS:
        pytest.skip(f"{method} is not registered")
    cert = METHODS[method](boxed.problem, prepare(boxed.problem))
    assert cert.status == "inconclusive" and "initial set" in cert.reason


def test_a_zero_size_set_gives_byte_identical_results(tmp_path, make_case, cli):
    plain = make_case(tmp_path / "a")
    zero = make_case(tmp_path / "b", spec={"initial": {"box": {"theta": 0}}})
    for method in ("alg1", "support", "lemma1", "lemma1-sampled"):
        a = cli("certify", plain, "--method", method, "--json")
        b = cli("certify", zero, "--method", method, "--json")
        assert a.exit_code == b.exit_code
        assert a.stdout == b.stdout
    for how in ("sign", "best"):
        a = cli("attack", plain, "--method", how, "--T", 300, "--json")
        b = cli("attack", zero, "--method", how, "--T", 300, "--json")
        assert a.stdout == b.stdout
    a = cli("montecarlo", plain, "--steps", 5000, "--json")
    b = cli("montecarlo", zero, "--steps", 5000, "--json")
    assert a.stdout == b.stdout


def test_a_zero_size_set_built_in_the_library_changes_nothing(tmp_path, make_case):
    from dataclasses import replace

    spec = load_spec(make_case(tmp_path))
    zero = replace(spec, problem=replace(spec.problem, initial=InitialSet(np.zeros(4), np.zeros(4))))
    for fn in (algorithm1, support_certificate):
        assert dumps(certificate_dict(fn(spec.problem), spec)) == dumps(certificate_dict(fn(zero.problem), zero))


def test_certify_json_states_the_set(boxed, cli):
    doc = json.loads(cli("certify", boxed.path, "--json").stdout)
    x_star = doc["equilibrium"]["x"]
    assert doc["initial"]["lower"][2] == pytest.approx(x_star[2] - 8.0, rel=1e-12)
    assert doc["initial"]["upper"][0] == pytest.approx(x_star[0] + 40.0, rel=1e-12)


# --------------------------------------------------------------------------- a double integrator
def test_double_integrator_worst_start_stays_inside_the_bound(tmp_path, make_case):
    """The double integrator of the reachability literature, an LQR-like ReLU policy, a box of
    starts: the best attack from its worst start never passes the certified bound."""
    A = np.array([[1.0, 1.0], [0.0, 1.0]])
    B = np.array([[0.5], [1.0]])
    P = scipy.linalg.solve_discrete_are(A, B, np.eye(2), np.eye(1))
    K = -np.linalg.solve(np.eye(1) + B.T @ P @ B, B.T @ P @ A)
    spec_path = make_case(
        tmp_path,
        K=K,
        spec={
            "units": {"scale": 1.0, "name": "1"},
            "plant": {"state_names": ["p", "v"], "A": A.tolist(), "B": B.ravel().tolist(), "D_w": [1.0, 0.0]},
            "limits": {"x": {"theta": DELETE, "p": 2.0}},
            "watch": "p",
            "attack": {"w_inf": 0.05},
            "initial": {"box": {"p": 0.3, "v": 0.2}},
        },
    )
    spec = load_spec(spec_path)
    cert = algorithm1(spec.problem)
    assert cert.certified
    for how in ("sign", "best"):
        res = attack(spec.problem, spec.watch, how, T=300)
        assert res.max_deviation <= cert.x_bar[0]
        assert res.max_deviation >= 0.3  # it does start at the far edge of the set


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "initial, message",
    [
        ({"box": {"theta": 60}}, "initial.box: theta is outside its limit"),
        ({"lower": [0, 0, -51, 0], "upper": [0, 0, 1, 0]}, "initial: theta is outside its limit"),
        ({"lower": [0, 0, 1, 0], "upper": [0, 0, -1, 0]}, "initial: lower[2] is above upper[2]"),
        ({"box": {"theta": -1}}, "initial.box[2]: expected a nonnegative"),
        ({"box": {"phi": 1}}, "initial.box: unknown component 'phi'"),
        ({"box": {"theta": 1}, "lower": [0, 0, 0, 0]}, "initial: give either box"),
        ({"lower": [0, 0, 0, 0]}, "initial: an absolute box needs both"),
        ({"lower": {"theta": 1}, "upper": [0, 0, 2, 0]}, "initial.lower: expected a list of numbers"),
        ({"size": 1}, "initial: unknown key 'size'"),
        ([1, 2], "initial: expected a mapping"),
    ],
)
def test_bad_initial_sets_exit_2_with_one_line(tmp_path, make_case, cli, initial, message):
    result = cli("certify", make_case(tmp_path, spec={"initial": initial}), "--json")
    assert result.exit_code == 2
    line = result.stderr.strip()
    assert "\n" not in line and message in line, line


def test_shipped_cartpole_with_a_set_is_never_attacked_past_its_bound():
    """The paper's cart-pole policy (PPO, saturated), starting up to 10 units of angle and 20 of
    angular rate off its equilibrium: the strongest attack from the worst start stays inside."""
    from nncert_cli.spec.loader import default_spec_path, read_spec_yaml, spec_from_dict

    path = default_spec_path()
    raw = read_spec_yaml(path)
    raw["initial"] = {"box": {"theta": 10, "theta_dot": 20}}
    spec = spec_from_dict(raw, base_dir=path.parent, path=path).with_w(1.0)
    best = attack(spec.problem, spec.watch, "best", T=1000)
    assert best.max_deviation > 10.0 * spec.scale  # the start alone is 10 units off
    for fn in (algorithm1, support_certificate):
        cert = fn(spec.problem)
        assert cert.certified
        assert best.max_deviation <= cert.x_bar[2]
