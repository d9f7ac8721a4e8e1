"""Progress: every long run reports what it does now (attack stages, each bisection
evaluation, the library's stages: nncert_cli.progress) on stderr when that is a terminal, and
nothing anywhere when it is not."""

from __future__ import annotations

import io
from contextlib import contextmanager

import pytest
from rich.console import Console

import nncert
from nncert_cli import progress
from nncert_cli.attacks.search import AttackSettings, attack
from nncert_cli.cli import app, attack_cmd, bisect_cmd
from nncert_cli.spec.loader import load_spec

FAST = AttackSettings(pgd_steps=3, adjoint_steps=2, square_freqs=3, square_phases=2)


def test_attack_reports_each_stage(case):
    spec = load_spec(case).with_w(5.0)
    stages = []
    attack(spec.problem, spec.watch, "best", T=300, settings=FAST, progress=stages.append)
    # The sign attack, the designed batch (sign-, square waves), the adjoint steps, the pgd steps.
    assert stages[:2] == ["sign", "sign-"]
    assert 1 <= stages.count("adjoint") <= FAST.adjoint_steps
    assert stages.count("pgd") == FAST.pgd_steps and stages[-1] == "pgd"
    stages.clear()
    attack(spec.problem, spec.watch, "sign", T=300, progress=stages.append)
    assert stages == ["sign"]


def test_bisect_reports_every_evaluation(case):
    seen = []
    result = nncert.bisect(
        case,
        "40,50",
        methods=["alg1", "attack-sign"],
        tol=0.05,
        progress=lambda name, x_lim, w: seen.append((name, x_lim, w)),
    )
    doc = result.to_dict()
    for entry in doc["results"]:
        for name, found in entry["methods"].items():
            calls = [s for s in seen if s[0] == name and s[1] == entry["x_lim"]]
            assert len(calls) == found["evaluations"], (name, entry["x_lim"])
    assert all(w is not None and w >= 0 for _, _, w in seen)


@contextmanager
def recording(log):
    class Recorder:
        def update(self, description=None, **kwargs):
            if description is not None:
                log.append(description)

    yield Recorder()


@pytest.mark.parametrize(
    "module,args,expect",
    [
        # best, not pgd: pgd from the sign attack stops at once on this loop (no step moves it)
        (attack_cmd, ["attack", "--w", "5", "--horizon", "300", "--method", "best", "--pgd-steps", "2"], "pgd step 2"),
        (bisect_cmd, ["bisect", "--xlim", "50", "--method", "alg1", "--tol", "0.05"], "alg1, limit 50 at w = "),
    ],
)
def test_commands_describe_what_runs(module, args, expect, cli, case, monkeypatch):
    log = []
    monkeypatch.setattr(module, "status", lambda *a, **k: recording(log))
    result = cli(args[0], case, *args[1:])
    assert result.exit_code in (0, 1), result.output
    assert any(expect in line for line in log), log


def test_progress_is_drawn_on_a_terminal_and_kept_off_stdout(cli, case, monkeypatch):
    screen = io.StringIO()
    monkeypatch.setattr(app, "stderr", Console(file=screen, force_terminal=True, width=100))
    result = cli("attack", case, "--w", "5", "--horizon", "300", "--method", "pgd", "--pgd-steps", "2", "--json")
    assert result.exit_code == 0
    assert "pgd attack on theta" in screen.getvalue()
    assert result.stdout.lstrip().startswith("{") and "pgd attack on" not in result.stdout


def test_no_progress_off_a_terminal(cli, case):
    result = cli("attack", case, "--w", "5", "--horizon", "300", "--method", "pgd", "--pgd-steps", "2")
    assert result.stderr == ""


def test_the_status_line_shows_the_librarys_stage_after_the_description(monkeypatch):
    monkeypatch.setattr(app, "stderr", Console(file=io.StringIO(), force_terminal=True, width=200))
    outer = []
    with progress.reporting(outer.append), app.status("bisect") as line:
        line.update("tight, limit 50 at w = 3.8")
        progress.report("iteration 3: bounding the residual, 1234 tiles")
        assert line.shown == "tight, limit 50 at w = 3.8 — iteration 3: bounding the residual, 1234 tiles"
        line.update(advance=1)  # the bar moves: the stage stays
        assert line.shown.endswith("— iteration 3: bounding the residual, 1234 tiles")
        line.update("support, limit 50 at w = 3.9")  # a new description: the old stage goes
        assert line.shown == "support, limit 50 at w = 3.9"
    assert outer == []  # the line took them; after it, the caller's own callback is back
    progress.report("after")
    assert outer == []


def test_off_a_terminal_the_status_line_installs_nothing(monkeypatch):
    monkeypatch.setattr(app, "stderr", Console(file=io.StringIO(), force_terminal=False))
    outer = []
    with progress.reporting(outer.append), app.status("tight certificate") as line:
        progress.report("iteration 1")
        assert line.shown is None
    assert outer == ["iteration 1"]


def test_tight_certificate_names_its_stage_on_a_terminal(cli, case, monkeypatch):
    screen = io.StringIO()
    monkeypatch.setattr(app, "stderr", Console(file=screen, force_terminal=True, width=200))
    result = cli("certify", case, "--method", "tight", "--json")
    assert result.exit_code == 0, result.output
    # The line is drawn a few times a second and once at the end, with the latest stage then.
    assert "tight certificate — " in screen.getvalue()
    assert result.stdout.lstrip().startswith("{") and "tight certificate" not in result.stdout


@pytest.mark.parametrize(
    "args",
    [["certify", "--method", "tight"], ["bisect", "--xlim", "50", "--method", "tight,support", "--tol", "0.05"]],
)
def test_tight_off_a_terminal_prints_one_json_document_and_nothing_on_stderr(args, cli, case):
    import json

    result = cli(args[0], case, *args[1:], "--json")
    assert result.exit_code == 0, result.output
    assert result.stderr == ""
    assert json.loads(result.stdout)["schema"].startswith(f"nncert/{args[0]}/")
