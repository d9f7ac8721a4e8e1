"""The `cells` method: the forward closure of grid cells (certificates/cells.py).

Its pieces against brute force, a scalar loop against its exact reachable set, what it refuses,
and random loops (saturated, C != I, offsets, quantised, interval and combination limits)
attacked at every certified level: no attack may leave the certified bounds.
"""

from __future__ import annotations

from itertools import product

import numpy as np
import pytest

from nncert_cli.attacks.montecarlo import montecarlo
from nncert_cli.attacks.search import AttackSettings, attack
from nncert_cli.certificates import cells
from nncert_cli.certificates.cells import cells_certificate
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Combination, Limits, Problem
from nncert_cli.loop.setup import prepare
from nncert_cli.policy.network import Quantiser, make_policy

INF = np.array([np.inf])
SETTINGS = AttackSettings(pgd_steps=6, adjoint_steps=3, square_freqs=6, square_phases=2)


def test_boxes_enumerate_every_index_once():
    rng = np.random.default_rng(0)
    lo = rng.integers(-3, 3, size=(5, 3))
    hi = lo + rng.integers(0, 3, size=(5, 3))
    got = cells._in_boxes(lo, hi)
    want = [k for a, b in zip(lo, hi) for k in product(*(range(x, y + 1) for x, y in zip(a, b)))]
    assert [tuple(v) for v in got] == want


class _FakeTiles:
    """Tiles with given ranges (for the windows' min / max against brute force)."""

    def __init__(self, lo, hi):
        self.g, self.lo_all, self.hi_all = np.ones(lo.ndim - 1), lo, hi

    def ranges(self, first, shape):
        sl = tuple(slice(int(f), int(f) + s) for f, s in zip(first + 10, shape))  # tile t at t + 10
        return self.lo_all[sl], self.hi_all[sl]


def test_windows_take_the_min_and_max_over_each_window():
    rng = np.random.default_rng(1)
    lo = rng.normal(size=(40, 30, 1))
    hi = lo + rng.uniform(0, 1, size=lo.shape)
    win = cells._Windows(_FakeTiles(lo, hi))
    t_lo = rng.integers(-5, 8, size=(50, 2))
    span = np.column_stack([rng.integers(1, 9, size=50), rng.integers(1, 4, size=50)])
    cap = (np.array([-10, -10]), np.array([20, 15]))
    u_lo, u_hi = win.lookup(t_lo, span, cap)
    L = span.max(axis=0)  # one window length per axis: at least each cell's own span
    for c in range(50):
        sl = tuple(slice(t + 10, t + 10 + n) for t, n in zip(t_lo[c], L))
        assert u_lo[c, 0] == lo[sl].min() and u_hi[c, 0] == hi[sl].max()


def affine(k: float, u0: float = 0.0, clip=None):
    """pi(y) = k y + u0 while |k y| < 100 (one always-active neuron), optionally clipped."""
    return make_policy([(np.array([[k]]), np.array([100.0])), (np.array([[1.0]]), np.array([-100.0 + u0]))], clip=clip)


def scalar(w: float, lo: float = -np.inf, hi: float = np.inf, clip=None) -> Problem:
    """x+ = 0.9 x + 0.5 u, y = x + w, u = -0.8 y: a_cl = 0.5 and sup |x| = 0.4 w / 0.5."""
    plant = make_plant([[0.9]], [[0.5]], D_w=[[1.0]])
    return Problem(plant, affine(-0.8, clip=clip), Limits(np.array([hi]), INF, INF, x_lo=np.array([lo])), w)


def test_scalar_loop_is_bounded_by_its_exact_reachable_set_and_close_to_it():
    problem = scalar(1.0, -1.0, 1.0)
    cert = cells_certificate(problem)
    assert cert.certified, cert.reason
    exact = 0.4 * 1.0 / 0.5  # |x| <= 0.8, reached by the constant attack -+1
    lo, hi = cert.sides["x"]
    assert lo[0] <= -exact and hi[0] >= exact
    assert hi[0] <= 1.0 and hi[0] <= exact * 1.2  # the grid refined until the closure fits
    u_lo, u_hi = cert.sides["u"]  # |u| <= 0.8 (|x| + w) = 1.44
    assert u_hi[0] >= 0.8 * 1.8 and u_lo[0] <= -0.8 * 1.8 and u_hi[0] <= 0.8 * 1.8 * 1.2


def test_a_limit_inside_the_reachable_set_is_never_certified():
    # The constant attack w = 1 drives x to -0.8: a lower side at -0.7 cannot be met.
    cert = cells_certificate(scalar(1.0, -0.7, 1.0), max_cells=2**12)
    assert cert.status == "not_certified" and "x[0]" in cert.reason


def test_a_saturated_loop_is_certified_where_the_clip_binds():
    # clip at +-0.5: the attack w = 1 asks u = -0.8 (x + w) past it, the loop still settles
    # (x+ = 0.9 x + 0.5 u with |u| <= 0.5 while x is large: |x| <= 0.25 / 0.1 = 2.5 at worst).
    problem = scalar(1.0, -3.0, 3.0, clip=([-0.5], [0.5]))
    cert = cells_certificate(problem)
    assert cert.certified, cert.reason
    assert cert.u_bar[0] <= 0.5 + 1e-9
    for name in ("sign", "pgd", "best"):
        res = attack(problem, ("x", 0), name, T=300, settings=SETTINGS)
        assert res.peaks["x"][0] <= cert.x_bar[0]


def test_what_it_does_not_cover_is_inconclusive_with_the_reason():
    n = 4
    plant = make_plant(0.5 * np.eye(n), np.ones((n, 1)))
    policy = make_policy([(np.full((1, n), -0.1), np.zeros(1))])
    cert = cells_certificate(Problem(plant, policy, Limits.none(plant), 0.1))
    assert cert.status == "inconclusive" and "4 states" in cert.reason
    plant = make_plant([[0.5]], [[1.0]], D_w=[[1.0]], B_d=[[1.0]], C_a=[[1.0]], D_au=[[0.0]], Gamma=[[0.01]])
    cert = cells_certificate(Problem(plant, affine(-0.2), Limits.none(plant), 0.1))
    assert cert.status == "inconclusive" and "Gamma" in cert.reason


def random_small_loop(seed: int) -> Problem:
    """1 to 3 states, C != I, one or two attack channels, a ReLU network around a stabilising
    output feedback, often saturated, sometimes quantised, with an offset (x* != 0) and pi(0) != 0."""
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(1, 4)), 1
    p = int(rng.integers(1, n + 1))
    q = int(rng.integers(1, 3))
    M = rng.normal(size=(n, n))
    M *= rng.uniform(0.3, 0.8) / max(np.abs(np.linalg.eigvals(M)).max(), 1e-9)
    B, C = rng.normal(size=(n, m)), rng.normal(size=(p, n))
    K = rng.normal(size=(m, p)) * 0.5
    A = M - B @ K @ C
    plant = make_plant(
        A,
        B,
        C=C,
        B_w=rng.normal(size=(n, q)) * rng.uniform(0, 0.5),
        D_w=rng.normal(size=(p, q)),
        offset=rng.normal(size=n) * 0.1,
    )
    width = int(rng.integers(4, 17))
    W1 = np.vstack([K, rng.normal(size=(width, p))])
    b1 = np.concatenate([np.full(m, 50.0), rng.normal(size=width) * 0.2])
    W2 = np.hstack([np.eye(m), rng.normal(size=(m, width)) * rng.uniform(0.05, 0.4) / np.sqrt(width)])
    layers = [(W1, b1), (W2, np.full(m, -50.0) + rng.normal(size=m) * 0.05)]
    clip = ([-1.0], [1.0]) if rng.random() < 0.6 else None
    quantiser = Quantiser(step=0.01) if rng.random() < 0.25 else None
    policy = make_policy(layers, clip=clip, quantiser=quantiser)
    w = float(rng.uniform(0.05, 1.0))
    if rng.random() < 0.3:  # a combination limit over a state and the control (always met: wide)
        limits = Limits(
            np.full(n, np.inf),
            np.full(p, np.inf),
            np.full(m, np.inf),
            z=(Combination(np.eye(n)[0], -1e6, 1e6, "z", np.ones(m)),),
        )
    else:
        limits = Limits.none(plant)
    return Problem(plant, policy, limits, w)


def check_cells_instance(seed: int, stats: dict) -> None:
    problem = random_small_loop(seed)
    stats["instances"] += 1
    cert = cells_certificate(problem, max_cells=2**13)
    if not cert.certified:
        return
    stats["certified"] += 1
    lo, hi = cert.sides["x"]
    for i in range(problem.plant.n):
        for name in ("sign", "pgd", "best"):
            res = attack(problem, ("x", i), name, T=200, settings=SETTINGS)
            stats["attacks"] += 1
            assert np.all(res.peaks["x"] <= cert.x_bar), (seed, name, i, res.peaks["x"], cert.x_bar)
            assert np.all(res.peaks["y"] <= cert.y_bar) and np.all(res.peaks["u"] <= cert.u_bar), (seed, name)
            stats["worst"] = max(stats["worst"], float(np.max(res.peaks["x"] / cert.x_bar)))
    mc = montecarlo(problem, ("x", 0), steps=5_000, dist="sign", seed=seed, trajectories=10)
    stats["attacks"] += 1
    assert np.all(mc.peaks["x"] <= cert.x_bar) and np.all(mc.peaks["u"] <= cert.u_bar), seed


def run_cells_suite(seeds) -> dict:
    stats = {"instances": 0, "certified": 0, "attacks": 0, "worst": 0.0}
    for seed in seeds:
        check_cells_instance(seed, stats)
    print(
        f"\ncells soundness: {stats['instances']} loops, {stats['certified']} certificates, "
        f"{stats['attacks']} attacks, worst attack/bound {stats['worst']:.4f}"
    )
    return stats


def test_random_loops_attacked_at_their_cells_certificates():
    stats = run_cells_suite(range(12))
    assert stats["certified"] >= 4  # the suite must exercise the method


@pytest.mark.slow
def test_random_loops_attacked_at_their_cells_certificates_long():
    stats = run_cells_suite(range(100, 160))
    assert stats["certified"] >= 20


def test_the_initial_set_is_covered():
    plant = make_plant([[0.9]], [[0.5]], D_w=[[1.0]])
    from nncert_cli.loop.initial import InitialSet

    problem = Problem(
        plant,
        affine(-0.8),
        Limits(np.array([2.0]), INF, INF),
        0.1,
        initial=InitialSet(np.array([1.5]), np.array([0.2])),
    )
    cert = cells_certificate(problem)
    assert cert.certified, cert.reason
    assert cert.x_bar[0] >= 1.7  # x[0] may be 1.7
    setup = prepare(problem)
    assert setup.x0_dev is not None


def test_tiles_asked_for_in_any_order_are_the_tiles_asked_for():
    """The tiles grow to hold every block asked for; each answer is the block asked, whatever
    was held before (a block starting below the one asked, one reaching past it)."""
    policy = make_policy(
        [(np.array([[1.0, -2.0], [0.5, 1.0]]), np.array([0.1, -0.2])), (np.array([[1.0, -1.0]]), np.zeros(1))]
    )
    g = np.array([0.25, 0.5])
    held = cells._Tiles(policy, g)
    for first, shape in (((-4, -2), (6, 5)), ((0, -1), (7, 6)), ((-6, 1), (3, 2)), ((-1, -3), (2, 2))):
        first = np.array(first)
        got_lo, got_hi = held.ranges(first, shape)
        fresh_lo, fresh_hi = cells._Tiles(policy, g).ranges(first, shape)
        np.testing.assert_array_equal(got_lo, fresh_lo)
        np.testing.assert_array_equal(got_hi, fresh_hi)
        t0 = (first + 0.5) * g  # the first tile's centre: its range holds the network there
        v = policy(t0[None])[0]
        assert got_lo[0, 0, 0] <= v[0] <= got_hi[0, 0, 0]
