"""Guard rails: nothing is certified unless the invariance check passes with finite, outward-
rounded bounds; each failure has its own reason."""

from dataclasses import replace

import numpy as np
import pytest

from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.certificates.support import support_certificate
from nncert_cli.loop import transfer
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Limits, Problem
from tests.bounds.test_reference import linear_relu_policy
from tests.randomcases import random_problem


def scalar_problem(limit: float, w: float = 1.0) -> Problem:
    # x+ = 1.5 x + u, y = x + w, u = -1 * y: x+ = 0.5 x - w, so x_bar = 1 / (1 - 0.5) * w = 2 w exactly.
    plant = make_plant([[1.5]], [[1.0]], D_w=[[1.0]])
    return Problem(
        plant, linear_relu_policy(-1.0), Limits(np.array([limit]), np.array([np.inf]), np.array([np.inf])), w
    )


@pytest.mark.parametrize("method", [algorithm1, support_certificate])
def test_limit_on_the_exact_bound_boundary(method):
    exact = 2.0
    # Just below the exact bound, by less than a float64 ulp of the sum: exact arithmetic rejects
    # it, and so must nncert, whatever the rounding of the sum.
    for limit in (np.nextafter(exact, 0.0), exact * (1 - 1e-12), exact * (1 - 1e-10)):
        assert method(scalar_problem(limit)).status == "not_certified"
    # Comfortably above it, the certificate holds and its bound is never below the exact one.
    cert = method(scalar_problem(exact * (1 + 1e-6)))
    assert cert.certified and cert.x_bar[0] >= exact


@pytest.mark.parametrize("method", [algorithm1, support_certificate])
def test_outward_rounding_widens_every_bound(method, monkeypatch):
    # The computed sums land within float error of the exact x_bar = 2; on top of them every bound
    # is rounded outward by ROUND_REL, the margin that float error in the sums cannot cross.
    rounded = method(scalar_problem(4.0))
    monkeypatch.setattr(transfer, "ROUND_REL", 0.0)
    bare = method(scalar_problem(4.0))
    assert rounded.certified and bare.certified
    assert abs(bare.x_bar[0] - 2.0) < 1e-12
    for name in ("x_bar", "y_bar", "u_bar"):
        # far above the float error of the sums (1e-16 relative), so it is the margin that shows
        assert np.all(getattr(rounded, name) >= getattr(bare, name) * (1 + 1e-10)), name


def test_iteration_limit_is_inconclusive():
    problem = replace(random_problem(3, w_inf=0.5), max_iter=1)
    cert = algorithm1(problem)
    assert cert.status == "inconclusive" and cert.reason == "iteration limit (1) reached"


def test_tail_bound_not_established_is_inconclusive(monkeypatch):
    # A slowly decaying rotation, rho(A) = 0.9999 < 1, but rho(|A^T|) >= 1 for every T up to a
    # small T_MAX (|A^T| of a rotation has row sums |cos| + |sin| > 1): no tail bound, no certificate.
    from nncert_cli.policy.network import make_policy

    monkeypatch.setattr(transfer, "T_MAX", 128)
    c, s = np.cos(0.3), np.sin(0.3)
    plant = make_plant(0.9999 * np.array([[c, -s], [s, c]]), [[1.0], [0.0]], D_w=[[1.0], [0.0]])
    zero = make_policy([(np.zeros((1, 2)), np.array([100.0])), (np.array([[1.0]]), np.array([-100.0]))])
    cert = algorithm1(Problem(plant, zero, Limits.none(plant), 0.1))
    assert cert.status == "inconclusive" and cert.reason.startswith("tail bound could not be established")


def test_non_finite_bound_is_inconclusive():
    plant = make_plant([[0.5]], [[1.0]], B_w=[[1e300]])
    cert = algorithm1(Problem(plant, linear_relu_policy(-0.1), Limits.none(plant), 1e300))
    assert cert.status == "inconclusive" and cert.reason == "bound not finite"


def test_unstabilisable_loop_is_never_certified_by_any_method():
    from nncert_cli.certificates.lemma1 import lemma1

    plant = make_plant([[1.5]], [[1.0]], D_w=[[1.0]])
    problem = Problem(plant, linear_relu_policy(0.0), Limits.none(plant), 0.0)
    for method in (algorithm1, support_certificate, lemma1):
        cert = method(problem)
        assert cert.status == "inconclusive" and cert.reason.startswith("no stabilising K")
