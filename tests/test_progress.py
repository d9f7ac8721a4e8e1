"""nncert_cli.progress: the library names its stages to an installed callback, and to no one
without one; tight reports its stages with their tile counts, branch and bound its domains."""

from __future__ import annotations

import re

import numpy as np
import pytest

from nncert_cli import progress
from nncert_cli.bounds.branch import branch_and_bound
from nncert_cli.certificates.tight import tight_certificate
from tests.bounds.test_branch import random_case, zonotope
from tests.certificates.test_tight_cost import kinked_problem


@pytest.fixture
def every_report(monkeypatch):
    """No throttling: every report reaches the callback."""
    monkeypatch.setattr(progress, "INTERVAL", 0.0)


def test_report_without_a_callback_reaches_no_one():
    log = []
    progress.report("before")
    with progress.reporting(log.append):
        progress.report("inside")
    progress.report("after")
    with progress.stage("a stage"):
        progress.report("after, in a stage")
    assert log == ["inside"]


def test_stages_nest_and_loop_reports_are_throttled(monkeypatch):
    now = [100.0]
    monkeypatch.setattr(progress.time, "monotonic", lambda: now[0])
    log = []
    with progress.reporting(log.append):
        with progress.stage("iteration 3"):
            progress.report("tiles 1", often=True)  # 0 s after the stage's own report: dropped
            now[0] += progress.INTERVAL
            progress.report("tiles 2", often=True)
            now[0] += progress.INTERVAL / 2
            progress.report("tiles 3", often=True)  # dropped
            progress.report("done")  # not from a loop: never dropped
            with progress.stage("descent 1"):
                progress.report("tiles 4")
        progress.report("outside")
    assert log == [
        "iteration 3",
        "iteration 3: tiles 2",
        "iteration 3: done",
        "iteration 3: descent 1",
        "iteration 3: descent 1: tiles 4",
        "outside",
    ]


def counts(log: list[str], pattern: str) -> list[int]:
    return [int(m.group(1)) for line in log if (m := re.search(pattern, line))]


def test_tight_reports_its_stages_with_tile_counts(every_report):
    log = []
    with progress.reporting(log.append):
        cert = tight_certificate(kinked_problem(0.05))
    assert cert.certified and cert.extras["tiles"] > 0
    assert log[0] == "support's certificate first"
    assert "fitting K over Y" in log and "estimating u0_bar at points of Y" in log
    assert any(line.startswith("fitting K over Y: least squares, round 1") for line in log)
    # Each bound's tile count grows while it refines, and the iterations' bounds spend the tiles
    # the certificate counts (its extras), every one of them reported (no throttling here).
    iteration = [line for line in log if line.startswith("iteration ")]
    assert iteration[0] == "iteration 1"
    first = counts([line for line in iteration if line.startswith("iteration 1: ")], r"residual, (\d+) tiles$")
    assert len(first) >= 2 and first == sorted(first) and len(set(first)) == len(first)
    finals = []
    for name in dict.fromkeys(line.split(": ")[0] for line in iteration):
        spent = counts([line for line in iteration if line.startswith(f"{name}: ")], r"residual, (\d+) tiles$")
        finals.append(max(spent, default=1))  # a bound settled by the CROWN pass over Y costs 1
    assert sum(finals) == cert.extras["tiles"]


def test_branch_and_bound_reports_its_domains(every_report):
    net, G, C, d = random_case(0)
    S = zonotope(G)
    log = []
    with progress.reporting(log.append):
        result = branch_and_bound(net, S, C, d, np.zeros(C.shape[0]), 30, S.magnitude)
    assert log[0] == "neuron splits, the root's pre-activation bounds"
    domains = counts(log, r"^neuron splits, (\d+) domains?$")
    assert domains[0] == 1 and domains == sorted(domains) and domains[-1] == result.domains > 1
