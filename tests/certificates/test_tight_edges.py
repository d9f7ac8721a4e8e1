"""tight on the edges of its use: a loop with no limits at a large scale, and never below support."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nncert_cli.certificates.support import support_certificate
from nncert_cli.certificates.tight import tight_certificate
from nncert_cli.levels.bisection import find_edge
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import CERTIFIED, Limits, Problem
from nncert_cli.policy.network import make_policy
from nncert_cli.spec.loader import load_spec


def test_no_limit_loop_far_from_zero_is_certified_where_support_is():
    # x+ = 0.5 x + 0.25 u + w, pi(y) = 4.1e6 - y (a ReLU that never switches): linear, so the
    # residual is exactly 0 and the set is what w drives; |x*| = 3.3e6 and the deviation bounds
    # sum past 1e7, which no absolute threshold may read as "grows without bound".
    plant = make_plant([[0.5]], [[0.25]], B_w=[[1.0]], D_w=[[1.0]])
    policy = make_policy([(np.array([[1.0]]), np.array([1e9])), (np.array([[-1.0]]), np.array([1e9 + 4.1e6]))])
    problem = Problem(plant, policy, Limits.none(plant), 1e7)
    support = support_certificate(problem)
    tight = tight_certificate(problem)
    assert support.status == CERTIFIED
    assert tight.status == CERTIFIED, tight.reason
    assert tight.x_bar[0] <= support.x_bar[0] * (1 + 1e-9)


SPECS = sorted((Path(__file__).resolve().parents[2] / "specs").glob("*.yaml"))


@pytest.mark.slow
@pytest.mark.parametrize("path", SPECS, ids=[p.stem for p in SPECS])
def test_tight_certifies_at_supports_edge_on_every_shipped_spec(path):
    # support's w* by a fine bisection at the spec's own limits; tight is "support, then better".
    spec = load_spec(path)

    def support_holds(w):
        cert = support_certificate(spec.with_w(w).problem)
        return cert.certified, cert

    edge = find_edge(support_holds, spec.problem.w_inf, rel_tol=1e-4)
    if edge.good == 0.0:
        pytest.skip("support certifies no level here")
    problem = spec.with_w(edge.good).problem
    tight = tight_certificate(problem)
    assert tight.certified, (edge.good, tight.reason)
    assert np.all(tight.x_bar <= edge.good_result.x_bar * (1 + 1e-12))  # and its bounds are no looser


def test_an_invariant_candidate_far_above_the_least_is_brought_down(monkeypatch):
    # Near tight's edge the iteration converges slowly and an extrapolated candidate can land far
    # above the least invariant one and still be invariant: the bound then jumps up at the edge.
    # Forced here by an estimate 3x too high: the answer must still be the least set's bound.
    import nncert_cli.certificates.tight as tight

    plant = make_plant([[0.5]], [[-0.5]], B_w=[[1.0]], D_w=[[1.0]])
    policy = make_policy([(np.array([[1.0]]), np.zeros(1)), (np.array([[1.0]]), np.zeros(1))])  # relu
    problem = Problem(plant, policy, Limits.none(plant), 0.2)
    K = np.array([[0.5]])
    plain = tight_certificate(problem, K=K, fit=False, with_support=False)
    estimate = tight._Loop.estimate

    def too_high(self, *args, **kwargs):
        u, a, settled = estimate(self, *args, **kwargs)
        return 3.0 * u, 3.0 * a, settled

    monkeypatch.setattr(tight._Loop, "estimate", too_high)
    high = tight_certificate(problem, K=K, fit=False, with_support=False)
    assert plain.status == CERTIFIED and high.status == CERTIFIED
    assert high.x_bar[0] <= 1.02 * plain.x_bar[0], (high.x_bar, plain.x_bar)
