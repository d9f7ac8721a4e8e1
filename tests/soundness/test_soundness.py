"""Soundness suite: random closed loops, every certificate checked against attacks.

Random plants (stable ones, and unstable ones stabilised by the network's linear part), random
ReLU MLPs (depth 1-4, width up to 64, optional saturation) and random attack levels; then the
same with Tanh, Sigmoid and LeakyReLU networks and per-layer mixes of them. Whenever a
method says `certified`, no simulated attack (sign and its negation on every state, pgd, best,
random i.i.d. and bang-bang) may leave the certified box, and CROWN and IBP contain every
sampled output. The default run is a quick sample; `pytest -m slow` runs the long version.
A summary line (instances, certified, attacked, worst attack/bound ratio) is printed.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg
from conftest import sampled_seeds

from nncert_cli.attacks.montecarlo import montecarlo
from nncert_cli.attacks.search import AttackSettings, attack
from nncert_cli.bounds.crown import crown, ibp
from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.certificates.support import support_certificate
from nncert_cli.certificates.tight import tight_certificate
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Limits, Problem
from nncert_cli.loop.simulate import closed_loop
from nncert_cli.policy.activations import Activation, parse_activation
from nncert_cli.policy.network import Quantiser, make_policy

SETTINGS = AttackSettings(pgd_steps=6, adjoint_steps=3, square_freqs=6, square_phases=2)
T = 300


def random_loop(seed: int) -> Problem:
    """A random plant and a random ReLU policy u = K y + residual(y) that stabilises it."""
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(1, 5)), int(rng.integers(1, 3))
    q = int(rng.integers(1, 3))
    A = rng.normal(size=(n, n))
    rho_target = rng.uniform(0.3, 1.5)  # about a third of the plants are open-loop unstable
    A *= rho_target / max(np.abs(np.linalg.eigvals(A)).max(), 1e-9)
    B = rng.normal(size=(n, m))
    P = scipy.linalg.solve_discrete_are(A, B, np.eye(n), np.eye(m))
    K = -np.linalg.solve(np.eye(m) + B.T @ P @ B, B.T @ P @ A)  # LQR: rho(A + B K) < 1
    depth, width = int(rng.integers(1, 5)), int(rng.integers(2, 65))
    layers = residual_mlp(rng, K, depth, width, scale=rng.uniform(0.05, 0.5))
    clip = ([-5.0] * m, [5.0] * m) if rng.random() < 0.3 else None
    plant = make_plant(A, B, B_w=rng.normal(size=(n, q)) * rng.uniform(0, 1), D_w=rng.normal(size=(n, q)))
    return Problem(plant, make_policy(layers, clip=clip), Limits.none(plant), float(rng.uniform(0.001, 0.3)))


def residual_mlp(rng, K, depth: int, width: int, scale: float, offset: float = 50.0):
    """K y carried by stably active pass-through neurons, plus a random ReLU residual."""
    m, p = K.shape
    layers, prev = [], p
    for k in range(depth):
        W = np.zeros((m + width, prev + (m if k else 0)))
        b = np.concatenate([np.full(m, offset) if k == 0 else np.zeros(m), rng.normal(size=width) * 0.1])
        if k == 0:
            W[:m, :p] = K
            W[m:, :p] = rng.normal(size=(width, p)) / np.sqrt(p)
        else:
            W = np.zeros((m + width, m + width))
            W[:m, :m] = np.eye(m)
            W[m:, m:] = rng.normal(size=(width, width)) / np.sqrt(width)
        layers.append((W, b))
        prev = m + width
    W_out = np.hstack([np.eye(m), rng.normal(size=(m, width)) * scale / np.sqrt(width)])
    layers.append((W_out, np.full(m, -offset)))
    return layers


def check_instance(seed: int, stats: dict, problem: Problem | None = None) -> None:
    problem = random_loop(seed) if problem is None else problem
    rng = np.random.default_rng(seed + 1)
    # Static bounds contain sampled outputs.
    p = problem.plant.p
    center, radius = rng.normal(size=(2, p)), np.abs(rng.normal(size=(2, p)))
    y = center[:, None] + radius[:, None] * rng.uniform(-1, 1, size=(2, 300, p))
    u = problem.policy(y)
    lb = crown(problem.policy, center, radius)
    lo, hi = ibp(problem.policy.network, center, radius)
    tol = 1e-9 * (1 + np.abs(u))
    assert np.all(u <= lb.upper[:, None] + tol) and np.all(u >= lb.lower[:, None] - tol)
    assert np.all(u <= hi[:, None] + tol) and np.all(u >= lo[:, None] - tol)
    stats["instances"] += 1
    for method in (algorithm1, support_certificate):
        cert = method(problem)
        if not cert.certified:
            continue
        stats["certified"] += 1
        worst = np.zeros(problem.plant.n)
        for i in range(problem.plant.n):
            for name in ("sign", "pgd", "best"):
                res = attack(problem, ("x", i), name, T=T, settings=SETTINGS)
                worst = np.maximum(worst, res.peaks["x"])
                stats["attacks"] += 1
                assert np.all(res.peaks["x"] <= cert.x_bar), (seed, cert.method, name, i)
                assert np.all(res.peaks["y"] <= cert.y_bar) and np.all(res.peaks["u"] <= cert.u_bar)
        for dist in ("uniform", "sign"):
            mc = montecarlo(problem, ("x", 0), steps=20_000, dist=dist, seed=seed, trajectories=20)
            stats["attacks"] += 1
            assert np.all(mc.peaks["x"] <= cert.x_bar) and np.all(mc.peaks["u"] <= cert.u_bar)
            worst = np.maximum(worst, mc.peaks["x"])
        ratio = float(np.max(worst / cert.x_bar))
        assert ratio <= 1.0
        stats["worst_ratio"] = max(stats["worst_ratio"], ratio)


def run_suite(seeds, make=None, label: str = "relu") -> dict:
    stats = {"instances": 0, "certified": 0, "attacks": 0, "worst_ratio": 0.0}
    for seed in seeds:
        check_instance(seed, stats, None if make is None else make(seed))
    print(
        f"\nsoundness ({label}): {stats['instances']} instances, {stats['certified']} certificates, "
        f"{stats['attacks']} attacks, worst attack/bound ratio {stats['worst_ratio']:.7f} "
        f"(1 - ratio = {1 - stats['worst_ratio']:.1e})"
    )
    return stats


def test_soundness_suite_quick():
    # A few fixed loops in the default run; the sampled and slow tiers attack hundreds more.
    stats = run_suite(range(8))
    # The suite must exercise certificates, or it proves nothing.
    assert stats["certified"] >= 3
    assert stats["worst_ratio"] > 0.2


@pytest.mark.slow
def test_soundness_suite_long():
    stats = run_suite(range(1000, 1300))
    assert stats["certified"] >= 100


@pytest.mark.sampled
def test_soundness_suite_sampled():
    stats = run_suite(sampled_seeds(range(1000, 1300), 24))
    assert stats["certified"] >= 2, stats  # a sample that certifies nothing attacks nothing


def test_unstable_plants_are_in_the_sample():
    unstable = sum(np.abs(np.linalg.eigvals(random_loop(s).plant.A)).max() > 1 for s in range(24))
    assert unstable >= 4


def test_random_loops_are_reproducible_varied_and_stabilised():
    # The same seed gives the same loop (so reports are reproducible), different seeds different
    # loops, and the network's linear part stabilises every plant, as the generator promises.
    a, b = random_loop(5), random_loop(5)
    assert np.array_equal(a.plant.A, b.plant.A) and a.w_inf == b.w_inf
    assert all(np.array_equal(Wa, Wb) for (Wa, _), (Wb, _) in zip(a.policy.layers, b.policy.layers))
    loops = [random_loop(s) for s in range(12)]
    assert len({lp.plant.A.tobytes() for lp in loops}) == 12 and len({lp.w_inf for lp in loops}) == 12
    for lp in loops:
        J = lp.policy.jacobian(np.zeros(lp.plant.p))
        assert np.abs(np.linalg.eigvals(lp.plant.A + lp.plant.B @ J @ lp.plant.C)).max() < 1
        assert 0.001 <= lp.w_inf <= 0.3


# ------------------------------------------------------------------ other activations
# Smooth activations have no exactly linear region, so the stabilising K y is carried through
# the network near an operating point z0 where sigma is nearly linear: a pass-through neuron
# holds z0 + v / s, its output sigma(z0) + sigma'(z0) v / s + O((v / s)^2), and the next layer
# undoes the affine part. The loop is then stabilised by about K, with a random residual.
OPERATING_POINT = {"tanh": 0.0, "sigmoid": 0.0, "leaky_relu": 1.0, "identity": 0.0}
ACTIVATION_SETS = {
    "tanh": ["tanh"],
    "sigmoid": ["sigmoid"],
    "leaky_relu": ["leaky_relu(0.1)", "leaky_relu(0.01)", "leaky_relu(0.5)"],
    "mixed": ["tanh", "sigmoid", "leaky_relu(0.2)", "relu", "identity"],
}


def activation_mlp(rng, K, acts: list[Activation], width: int, scale: float, carry: float = 20.0):
    """Layers for u = K y + residual(y) through hidden layers with activations `acts`."""
    m, p = K.shape
    layers, prev_act = [], None
    for k, act in enumerate(acts):
        z0 = 50.0 if act.name == "relu" else OPERATING_POINT[act.name]
        n_prev = p if k == 0 else m + width
        W = np.zeros((m + width, n_prev))
        b = np.concatenate([np.full(m, z0), rng.normal(size=width) * 0.1])
        if k == 0:
            W[:m, :p] = K / carry
            W[m:, :p] = rng.normal(size=(width, p)) / np.sqrt(p)
        else:
            # undo the previous pass-through's affine part: (h - sigma(z0')) / sigma'(z0')
            f0, d0 = _linear_part(prev_act)
            W[:m, :m] = np.eye(m) / d0
            b[:m] += -f0 / d0
            W[m:, m:] = rng.normal(size=(width, width)) / np.sqrt(width)
        layers.append((W, b))
        prev_act = act
    f0, d0 = _linear_part(prev_act)
    W_out = np.hstack([np.eye(m) * carry / d0, rng.normal(size=(m, width)) * scale / np.sqrt(width)])
    layers.append((W_out, np.full(m, -carry * f0 / d0)))
    return layers


def _linear_part(act: Activation) -> tuple[float, float]:
    """sigma(z0) and sigma'(z0) at the pass-through operating point (0 when carry is exact)."""
    z0 = 50.0 if act.name == "relu" else OPERATING_POINT[act.name]
    # relu / leaky_relu at z0 > 0 pass z - z0: remove the offset the layer added.
    if act.name in ("relu", "leaky_relu"):
        return z0, 1.0
    return float(act(np.array(z0))), float(act.derivative(np.array(z0)))


def activation_loop(seed: int, family: str) -> Problem:
    """random_loop's plant with a network whose hidden activations come from `family`."""
    base = random_loop(seed)
    rng = np.random.default_rng(seed + 7)
    plant = base.plant
    P = scipy.linalg.solve_discrete_are(plant.A, plant.B, np.eye(plant.n), np.eye(plant.m))
    K = -np.linalg.solve(np.eye(plant.m) + plant.B.T @ P @ plant.B, plant.B.T @ P @ plant.A)
    depth, width = int(rng.integers(1, 4)), int(rng.integers(2, 33))
    names = ACTIVATION_SETS[family]
    acts = [parse_activation(names[int(rng.integers(len(names)))]) for _ in range(depth)]
    layers = activation_mlp(rng, K, acts, width, scale=rng.uniform(0.05, 0.5))
    clip = ([-5.0] * plant.m, [5.0] * plant.m) if rng.random() < 0.3 else None
    policy = make_policy(layers, activation=acts, clip=clip)
    return replace(base, policy=policy)


@pytest.mark.parametrize("family", list(ACTIVATION_SETS))
def test_soundness_suite_activations(family):
    stats = run_suite(range(3), lambda seed: activation_loop(seed, family), label=family)
    assert stats["certified"] >= 2, stats
    assert stats["worst_ratio"] > 0.2


@pytest.mark.slow
@pytest.mark.parametrize("family", list(ACTIVATION_SETS))
def test_soundness_suite_activations_long(family):
    stats = run_suite(range(2000, 2100), lambda seed: activation_loop(seed, family), label=family)
    assert stats["certified"] >= 40


@pytest.mark.sampled
@pytest.mark.parametrize("family", list(ACTIVATION_SETS))
def test_soundness_suite_activations_sampled(family):
    # Every certificate in the sample is attacked inside run_suite; how many certify varies by
    # sample (the fixed default run and the slow tier assert that the suites certify enough).
    run_suite(sampled_seeds(range(2000, 2100), 8), lambda seed: activation_loop(seed, family), label=family)


def test_activation_loops_use_their_activations():
    # The suite must exercise the activations it names, not relu in disguise.
    seen = {a.name for s in range(10) for a in activation_loop(s, "mixed").policy.activations}
    assert {"tanh", "sigmoid", "leaky_relu"} <= seen
    assert all(a.name == "tanh" for s in range(5) for a in activation_loop(s, "tanh").policy.activations)


# ---------------------------------------------------------------------------------------------
# The tight-residual certificate (tight.py) on loops with every feature at once.


def random_general_loop(seed: int) -> Problem:
    """A random loop with C != I, one to three attack channels (on the state and on the
    measurement), optional model uncertainty (|d| <= Gamma |a|, a = [x; u]), saturation and
    quantisation, and pi(0) != 0. A is built as M - B K C from a stable M, so the output
    feedback K (carried by the network) stabilises it whatever C is."""
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(2, 5)), int(rng.integers(1, 3))
    p = int(rng.integers(max(1, n - 1), n + 2))
    q = int(rng.integers(1, 4))
    M = rng.normal(size=(n, n))
    M *= rng.uniform(0.3, 0.85) / max(np.abs(np.linalg.eigvals(M)).max(), 1e-9)
    B = rng.normal(size=(n, m))
    C = rng.normal(size=(p, n))
    K = rng.normal(size=(m, p)) * 0.5
    A = M - B @ K @ C
    blocks = dict(B_w=rng.normal(size=(n, q)) * rng.uniform(0, 1), D_w=rng.normal(size=(p, q)), C=C)
    if rng.random() < 0.4:
        blocks.update(
            B_d=np.eye(n),
            C_a=np.vstack([np.eye(n), np.zeros((m, n))]),
            D_au=np.vstack([np.zeros((n, m)), np.eye(m)]),
            Gamma=rng.uniform(0, 0.02, size=(n, n + m)),
        )
    plant = make_plant(A, B, **blocks)
    depth, width = int(rng.integers(1, 4)), int(rng.integers(4, 33))
    layers = residual_mlp(rng, K, depth, width, scale=rng.uniform(0.05, 0.5))
    layers[-1] = (layers[-1][0], layers[-1][1] + rng.normal(size=m) * 0.05)  # pi(0) != 0
    clip = ([-3.0] * m, [3.0] * m) if rng.random() < 0.3 else None
    quantiser = Quantiser(step=float(rng.choice([0.002, 0.01]))) if rng.random() < 0.3 else None
    policy = make_policy(layers, clip=clip, quantiser=quantiser)
    return Problem(plant, policy, Limits.none(plant), float(rng.uniform(0.001, 0.2)))


def check_tight_instance(
    seed: int, stats: dict, attacks=("sign", "pgd", "best"), all_deltas: bool = True, certify=tight_certificate
) -> None:
    problem = random_general_loop(seed)
    stats["instances"] += 1
    cert = certify(problem)
    if not cert.certified:
        return
    assert np.all(np.isfinite(cert.x_bar)) and cert.rho < 1.0
    stats["certified"] += 1
    plant = problem.plant
    # The nominal plant and the extreme model errors d = Delta a, |Delta| <= Gamma.
    deltas = [None]
    if plant.has_uncertainty:
        rng = np.random.default_rng(seed)
        mixed = plant.Gamma * rng.choice([-1.0, 1.0], size=plant.Gamma.shape)
        deltas += [mixed, plant.Gamma, -plant.Gamma] if all_deltas else [mixed]
    worst = np.zeros(plant.n)
    for Delta in deltas:
        loop = closed_loop(problem, Delta=Delta)
        for i in range(plant.n):
            # The full set of attacks on the nominal plant, sign and pgd under each model error.
            for name in attacks if Delta is None else [a for a in attacks if a != "best"]:
                res = attack(problem, ("x", i), name, T=T, settings=SETTINGS, loop=loop)
                stats["attacks"] += 1
                assert np.all(res.peaks["x"] <= cert.x_bar), (seed, name, i)
                assert np.all(res.peaks["y"] <= cert.y_bar) and np.all(res.peaks["u"] <= cert.u_bar), (seed, name)
                worst = np.maximum(worst, res.peaks["x"])
        mc = montecarlo(problem, ("x", 0), loop=loop, steps=10_000, dist="sign", seed=seed, trajectories=10)
        stats["attacks"] += 1
        assert np.all(mc.peaks["x"] <= cert.x_bar) and np.all(mc.peaks["u"] <= cert.u_bar)
    stats["worst_ratio"] = max(stats["worst_ratio"], float(np.max(worst / cert.x_bar)))


def run_tight_suite(seeds, **kw) -> dict:
    stats = {"instances": 0, "certified": 0, "attacks": 0, "worst_ratio": 0.0}
    for seed in seeds:
        check_tight_instance(seed, stats, **kw)
    print(
        f"\ntight soundness: {stats['instances']} instances, {stats['certified']} certificates, "
        f"{stats['attacks']} attacks, worst attack/bound ratio {stats['worst_ratio']:.7f}"
    )
    return stats


def test_general_loops_have_every_feature():
    loops = [random_general_loop(s) for s in range(12)]
    assert any(lp.plant.has_uncertainty for lp in loops)
    assert any(lp.policy.quantiser is not None for lp in loops)
    assert any(lp.policy.clip_range is not None for lp in loops)
    assert any(lp.plant.q > 1 for lp in loops) and any(lp.plant.p != lp.plant.n for lp in loops)
    assert all(np.any(lp.policy(np.zeros(lp.plant.p)) != 0) for lp in loops)


@pytest.fixture
def few_domains(monkeypatch):
    """The default tier keeps the neuron splits (they run and are attacked) on a budget of 40
    domains; the slow tier runs the full budget."""
    import nncert_cli.certificates.residual as residual

    real = residual._neuron_splits

    def capped(frame, Y, target, floor, rel_tol, lower, max_domains, whole):
        return real(frame, Y, target, floor, rel_tol, lower, min(max_domains, 40), whole)

    monkeypatch.setattr(residual, "_neuron_splits", capped)


def test_tight_soundness_quick(few_domains):
    # The quick run: sign attacks on the nominal plant and one mixed-sign model error.
    stats = run_tight_suite(range(4), attacks=("sign", "pgd"), all_deltas=False)
    assert stats["certified"] >= 2
    assert stats["worst_ratio"] > 0.2


@pytest.mark.slow
def test_tight_soundness_long():
    stats = run_tight_suite(range(2000, 2080))
    assert stats["certified"] >= 30


@pytest.mark.sampled
def test_tight_soundness_sampled():
    run_tight_suite(sampled_seeds(range(2000, 2080), 8))  # each certificate attacked inside


@pytest.mark.slow
def test_tight_soundness_neuron_splits(monkeypatch):
    """tight with a tile budget of 64, so that the neuron-split bound (bounds.branch) does the
    work on every loop of three or more measurements: each certificate attacked."""
    import nncert_cli.certificates.residual as residual

    used = []
    real = residual._neuron_splits
    monkeypatch.setattr(residual, "_neuron_splits", lambda *a, **k: used.append(1) or real(*a, **k))
    stats = {"instances": 0, "certified": 0, "attacks": 0, "worst_ratio": 0.0}
    seeds = [0, 18, 25, 29, 30, 45]  # p >= 3, no quantiser: the neuron splits apply
    for seed in seeds:
        assert random_general_loop(seed).plant.p >= 3
        check_tight_instance(seed, stats, certify=lambda problem: tight_certificate(problem, max_tiles=64))
    print(f"\nneuron splits: {stats}, {len(used)} bounds by neuron splits")
    assert len(used) >= len(seeds) and stats["certified"] >= 4


def test_tight_covers_the_initial_set(few_domains):
    """With an initial box around x*, trajectories started anywhere in it, under attack, stay in
    the certified bounds (the free response of the start is part of the reachable set)."""
    from nncert_cli.loop.initial import InitialSet

    checked = 0
    for seed in range(6):
        base = random_general_loop(seed)
        rng = np.random.default_rng(seed + 100)
        radius = rng.uniform(0.0, 0.5, size=base.plant.n)
        problem = replace(base, initial=InitialSet(np.zeros(base.plant.n), radius))
        cert = tight_certificate(problem)
        if not cert.certified:
            continue
        plain = tight_certificate(base)
        assert np.all(cert.x_bar >= plain.x_bar * (1 - 1e-9))  # a larger start cannot bound less
        x_star = cert.equilibrium.x_star
        for _ in range(6):
            x0 = x_star + radius * rng.choice([-1.0, 1.0], size=radius.size)
            loop = closed_loop(problem, x0=x0)
            for i in range(problem.plant.n):
                res = attack(problem, ("x", i), "sign", T=T, settings=SETTINGS, loop=loop)
                assert np.all(res.peaks["x"] <= cert.x_bar), (seed, i)
                assert np.all(res.peaks["u"] <= cert.u_bar), (seed, i)
        checked += 1
    assert checked >= 2
