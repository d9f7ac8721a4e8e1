"""The soundness suite (tests/test_soundness.py: sampled outputs inside CROWN / IBP bounds,
attacks and Monte Carlo never above a certified bound) on policies whose layers were folded:
a BatchNorm between the layers, SB3's VecNormalize clip in front, a tanh squashing and an
inexact action rescaling behind (pi(0) != 0, so the equilibrium shift is exercised too)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import sampled_seeds
from test_soundness import check_instance, random_loop

from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.loop.problem import Problem
from nncert_cli.policy import folds as policy_fold
from nncert_cli.policy.network import make_policy
from nncert_cli.policy.readers.vecnormalize import VecNormalize, in_front


def _exact_errors(layers):
    return [policy_fold.exact(L) for L in layers]


def batchnorm_loop(seed: int) -> Problem:
    """random_loop's network with a BatchNorm1d (random statistics, eps 1e-5) after its first
    Linear, whose weight and bias undo most of it (so the loop stays stabilised)."""
    base = random_loop(seed)
    rng = np.random.default_rng(seed + 100)
    layers = list(base.policy.layers)
    W, b = layers[0]
    h = W.shape[0]
    mean, var = rng.normal(size=h), rng.uniform(0.2, 3.0, size=h)
    gain = rng.uniform(0.9, 1.1, size=h)
    weight = gain * np.sqrt(var + 1e-5)  # BN(z) ~ gain (z - mean) + bias
    bias = gain * mean + rng.normal(size=h) * 1e-3
    bn = policy_fold.batch_norm(mean, var, 1e-5, weight, bias)
    first, err = policy_fold.after((W, b), policy_fold.exact((W, b)), bn)
    layers[0] = first
    errors = [err, *_exact_errors(layers[1:])]
    policy = make_policy(
        layers,
        activation=list(base.policy.activations),
        clip=None if base.policy.clip_lo is None else (base.policy.clip_lo, base.policy.clip_hi),
        coefficient_error=errors,
    )
    return Problem(base.plant, policy, base.limits, base.w_inf)


def vecnormalize_loop(seed: int) -> Problem:
    """random_loop's network behind SB3's normalisation clip((y - mean) / sqrt(var + eps), +-c),
    its first layer rescaled to undo the normalisation, with c small enough that attacks reach it."""
    base = random_loop(seed)
    rng = np.random.default_rng(seed + 200)
    layers = list(base.policy.layers)
    p = base.plant.p
    var = rng.uniform(0.2, 3.0, size=p)
    std = np.sqrt(var + 1e-8)
    mean = rng.normal(size=p) * 0.01
    # The clip level near the normalised size of the base loop's certified measurement bound
    # (0.6 to 1.5 times it), so that it lies inside the certified set about half the time.
    cert = algorithm1(base)
    scale = float(np.max((cert.y_bar + np.abs(mean)) / std)) if cert.certified else 1.0
    vn = VecNormalize(mean, var, 1e-8, scale * float(rng.uniform(0.6, 1.5)))
    W, b = layers[0]
    layers[0] = (W * std, b + W @ vn.mean)  # W (std z + mean) + b = W y + b inside the clip
    layers, errors, acts = in_front(vn, layers, None, base.policy.activations)
    clip = None if base.policy.clip_lo is None else (base.policy.clip_lo, base.policy.clip_hi)
    policy = make_policy(layers, activation=list(acts), clip=clip, coefficient_error=errors)
    return Problem(base.plant, policy, base.limits, base.w_inf)


def squashed_loop(seed: int) -> Problem:
    """random_loop's network v, then low + (high - low) (tanh(v / a) + 1) / 2 with a = (high - low) / 2:
    u ~ v + o near 0 (a stabilising slope 1), saturating at low and high; o != 0 shifts pi(0)."""
    base = random_loop(seed)
    rng = np.random.default_rng(seed + 300)
    m = base.plant.m
    a, o = rng.uniform(0.5, 3.0, size=m), rng.uniform(-0.3, 0.3, size=m)
    low, high = o - a, o + a  # generally not exact in binary: the rescaling's error is carried
    layers = list(base.policy.layers)
    W, b = layers[-1]
    layers[-1] = (W / a[:, None], b / a)
    rescale = policy_fold.rescale(low, high)
    last, err = rescale.as_layer()
    acts = [*base.policy.activations, "tanh"]
    errors = [*_exact_errors(layers), err]
    # W / a is one rounding per coefficient: part of the network as given (not a fold to account for)
    policy = make_policy([*layers, last], activation=acts, coefficient_error=errors)
    return Problem(base.plant, policy, base.limits, base.w_inf)


def _suite(make, seeds) -> dict:
    stats = {"instances": 0, "certified": 0, "attacks": 0, "worst_ratio": 0.0}
    for seed in seeds:
        check_instance(seed, stats, make(seed))
    print(f"\n{make.__name__}: {stats}")
    return stats


@pytest.mark.parametrize("make", [batchnorm_loop, vecnormalize_loop, squashed_loop])
def test_soundness_with_folded_layers(make):
    stats = _suite(make, range(2))
    assert stats["certified"] >= 1  # the suite certifies (and attacks) some, not none


@pytest.mark.slow
@pytest.mark.parametrize("make", [batchnorm_loop, vecnormalize_loop, squashed_loop])
def test_soundness_with_folded_layers_long(make):
    stats = _suite(make, range(5, 45))
    assert stats["certified"] >= 10


@pytest.mark.sampled
@pytest.mark.parametrize("make", [batchnorm_loop, vecnormalize_loop, squashed_loop])
def test_soundness_with_folded_layers_sampled(make):
    _suite(make, sampled_seeds(range(5, 45), 6))  # each certificate attacked inside; counts vary by sample


def test_the_folded_loops_carry_coefficient_errors_and_the_clip_is_inside_some_certificates():
    assert batchnorm_loop(0).policy.coefficient_error[0][0] > 0
    assert any(squashed_loop(s).policy.coefficient_error[-1][0] > 0 for s in range(4))
    # Some certified VecNormalize loops have the clip inside their certified measurement set:
    # there the certificate rests on the clip's ReLU relaxation, not only on its linear part.
    inside = 0
    for seed in range(5):
        problem = vecnormalize_loop(seed)
        cert = algorithm1(problem)
        if not cert.certified:
            continue
        W0, b0 = problem.policy.layers[0]  # rows s_i (y_i) + t_i + c: the clip at -c
        p = problem.plant.p
        s, c_plus = np.diag(W0[:p]), b0[:p]
        reach = np.abs(s) * cert.y_bar  # |s y| over the certified box, against t + c and c - t
        inside += bool(np.any(reach > np.minimum(c_plus, -b0[p:])))
    assert inside >= 1
