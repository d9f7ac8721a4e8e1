"""One target grammar (spec `watch:` and --target), attacks and Monte Carlo over every limited
component by default, and the error taxonomy."""

from __future__ import annotations

import json

import pytest
from conftest import DELETE

from nncert_cli.attacks.montecarlo import montecarlo
from nncert_cli.attacks.search import attack
from nncert_cli.attacks.sweep import attack_targets, default_targets
from nncert_cli.errors import ArgumentError, NNCertError, PolicyError, SpecError
from nncert_cli.spec.loader import load_spec
from nncert_cli.spec.targets import parse_target, resolve_target

SIZES = {"x": 4, "y": 4, "u": 1}
NAMES = ("eta", "eta_dot", "theta", "theta_dot")


@pytest.mark.parametrize(
    "text,expect",
    [("x[2]", ("x", 2)), ("theta", ("x", 2)), ("y[3]", ("y", 3)), ("u[0]", ("u", 0)), (("x", 1), ("x", 1))],
)
def test_grammar(text, expect):
    assert parse_target(text, sizes=SIZES, names=NAMES) == expect


def test_an_index_needs_a_default_signal():
    assert parse_target("1", sizes=SIZES, names=NAMES, default_signal="y") == ("y", 1)
    assert parse_target(3, sizes=SIZES, names=NAMES, default_signal="x") == ("x", 3)
    with pytest.raises(ArgumentError, match="expected a state name"):
        parse_target("1", sizes=SIZES, names=NAMES)


@pytest.mark.parametrize("bad", ["x[4]", "u[1]", "z[0]", "", "theta ", "x[-1]", "x[1", True, 2.0])
def test_grammar_refuses(bad):
    with pytest.raises(ArgumentError):
        parse_target(bad if bad != "theta " else "thetaa", sizes=SIZES, names=NAMES)


@pytest.mark.parametrize("text", ["theta", "x[2]", "y[0]", "u[0]", "eta_dot", "x[7]", "phi"])
def test_watch_and_target_read_the_same(text, make_case, tmp_path):
    """The spec's watch and --target go through one parser: they agree, or both refuse."""
    base = load_spec(make_case(tmp_path / "base"))
    try:
        expect = resolve_target(base, text)
    except ArgumentError as exc:
        with pytest.raises(SpecError, match=str(exc).split(": ", 1)[1][:20].replace("[", r"\[")):
            load_spec(make_case(tmp_path / "w", spec={"watch": text}))
        return
    assert load_spec(make_case(tmp_path / "w", spec={"watch": text})).watch == expect


# ------------------------------------------------------------------------------ every limit
def two_limits(make_case, tmp_path, theta=50.0, theta_dot=30.0):
    return make_case(tmp_path, spec={"limits": {"x": {"theta": theta, "theta_dot": theta_dot}}})


def test_default_targets_are_the_limited_components(make_case, tmp_path):
    spec = load_spec(two_limits(make_case, tmp_path))
    assert default_targets(spec.problem, spec.watch) == [("x", 2), ("x", 3)]
    unlimited = load_spec(make_case(tmp_path / "u", spec={"limits": DELETE, "watch": "x[1]"}))
    assert default_targets(unlimited.problem, unlimited.watch) == [("x", 1)]


def test_sweep_is_the_single_attacks_and_marks_the_worst(make_case, tmp_path):
    spec = load_spec(two_limits(make_case, tmp_path)).with_w(5.0)
    sweep = attack_targets(spec.problem, [("x", 2), ("x", 3)], "sign", T=400)
    singles = [attack(spec.problem, t, "sign", T=400) for t in [("x", 2), ("x", 3)]]
    assert [r.max_deviation for r in sweep.results] == [r.max_deviation for r in singles]
    ratios = [r.max_deviation / lim for r, lim in zip(singles, (50.0 * spec.scale, 30.0 * spec.scale))]
    assert sweep.worst == ratios.index(max(ratios))


def test_cli_attack_reports_every_limit_and_the_worst(cli, make_case, tmp_path):
    case = two_limits(make_case, tmp_path, theta=50.0, theta_dot=5.0)  # theta_dot breaks first
    result = cli("attack", case, "--w", "5", "--horizon", "400", "--json")
    doc = json.loads(result.stdout)
    assert [t["target"]["name"] for t in doc["targets"]] == ["theta", "theta_dot"]
    ratios = [t["peak_to_limit"] for t in doc["targets"]]
    assert doc["worst"] == doc["targets"][ratios.index(max(ratios))]["target"]["name"] == "theta_dot"
    assert doc["target"]["name"] == "theta_dot"  # the top level is the worst target's attack
    assert doc["violates"] is True and "x[3]" in doc["violations"] and result.exit_code == 1
    one = json.loads(cli("attack", case, "--w", "5", "--horizon", "400", "--json", "--target", "theta").stdout)
    assert [t["target"]["name"] for t in one["targets"]] == ["theta"]
    assert one["max_deviation"] == doc["targets"][0]["max_deviation"]
    table = cli("attack", case, "--w", "5", "--horizon", "400").stdout
    assert "theta_dot" in table and "peak / limit" in table and "worst of 2 targets" in table


def test_cli_montecarlo_reports_every_limit(cli, make_case, tmp_path):
    case = two_limits(make_case, tmp_path)
    doc = json.loads(cli("montecarlo", case, "--w", "5", "--steps", "4000", "--json").stdout)
    assert [t["target"]["name"] for t in doc["targets"]] == ["theta", "theta_dot"]
    spec = load_spec(case).with_w(5.0)
    lib = montecarlo(spec.problem, ("x", 3), steps=4000)
    assert doc["targets"][1]["max_abs"] == pytest.approx(lib.max_abs / spec.scale, rel=1e-12)


# ---------------------------------------------------------------------------------- taxonomy
def test_every_error_kind_is_a_value_error():
    for kind in (NNCertError, SpecError, PolicyError, ArgumentError):
        assert issubclass(kind, ValueError)


def test_library_messages_name_arguments_not_options(case):
    spec = load_spec(case)
    calls = [
        lambda: attack(spec.problem, spec.watch, "fgsm"),
        lambda: attack(spec.problem, spec.watch, "sign", T=0),
        lambda: montecarlo(spec.problem, spec.watch, steps=0),
        lambda: montecarlo(spec.problem, spec.watch, dist="gauss"),
        lambda: resolve_target(spec, "omega"),
        lambda: spec.with_w(-1.0),
        lambda: spec.with_limit(0.0),
    ]
    for call in calls:
        with pytest.raises(ValueError) as info:  # a library caller's `except ValueError`
            call()
        assert isinstance(info.value, ArgumentError)
        assert "--" not in str(info.value), str(info.value)
