"""Section 5.1's attack claims on the shipped cart-pole: a designed persistent attack is far
stronger than random search, and the stronger attacks are never weaker than the sign attack."""

import numpy as np

from nncert_cli.attacks.montecarlo import montecarlo
from nncert_cli.attacks.search import attack
from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.spec.loader import default_spec_path, load_spec


def test_sign_attack_is_several_times_monte_carlo_and_pgd_is_not_weaker():
    spec = load_spec(default_spec_path()).with_w(5.0)
    target = spec.watch
    sign = attack(spec.problem, target, "sign")
    pgd = attack(spec.problem, target, "pgd")
    mc = montecarlo(spec.problem, target, steps=200_000, seed=0)
    assert sign.max_deviation >= 3.0 * mc.max_abs
    assert pgd.max_deviation >= sign.max_deviation
    assert abs(mc.mean) < 0.1 * mc.std


def test_no_attack_leaves_the_shipped_certificate():
    spec = load_spec(default_spec_path()).with_w(2.0)
    cert = algorithm1(spec.problem)
    assert cert.certified
    for method in ("sign", "pgd"):
        for i in range(spec.plant.n):
            res = attack(spec.problem, ("x", i), method)
            assert np.all(res.peaks["x"] <= cert.x_bar) and np.all(res.peaks["u"] <= cert.u_bar)
