"""tight on the edges of its use: a loop with no limits at a large scale, and never below support."""

from __future__ import annotations

import numpy as np

from nncert_cli.plant import make_plant
from nncert_cli.policy import make_policy
from nncert_cli.problem import CERTIFIED, Limits, Problem
from nncert_cli.support import support_certificate
from nncert_cli.tight import tight_certificate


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
