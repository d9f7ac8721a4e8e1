"""Units per state and signal, and sensor-noise channels beside the attack level."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import DELETE

from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.levels.bisection import largest_certified
from nncert_cli.loop.cartpole import ANGLE_UNIT
from nncert_cli.spec.loader import load_spec
from nncert_cli.spec.units import parse_unit


@pytest.mark.parametrize(
    "text, scale",
    [
        ("m", 1.0),
        ("cm", 0.01),
        ("deg", math.pi / 180),
        ("0.014 deg", 0.014 * math.pi / 180),
        ("  2  cm ", 0.02),
        ("deg/s", math.pi / 180),
        ("km/h", 1 / 3.6),
        ("1e-3 rad", 1e-3),
        (2.5, 2.5),
    ],
)
def test_units_parse_to_their_si_value(text, scale):
    assert parse_unit("u", text).scale == pytest.approx(scale, rel=1e-15)


PER_STATE = {"x": ["m", "m/s", "0.014 deg", "deg/s"]}


def test_per_state_units_certify_like_the_single_scale(tmp_path, make_case, cli):
    """theta in '0.014 deg' is the single scale of the cart-pole spec; the other states in SI."""
    old = make_case(tmp_path / "a")
    new = make_case(tmp_path / "b", spec={"units": {"scale": DELETE, "name": DELETE, **PER_STATE}})
    a, b = load_spec(old), load_spec(new)
    assert b.unit_of("w", 0) == pytest.approx(ANGLE_UNIT, rel=1e-15)  # D_w = e3: w is in theta's unit
    assert b.unit_names("y") == ["m", "m/s", "0.014 deg", "deg/s"]  # C = I: y_i measures x_i
    ca, cb = algorithm1(a.problem), algorithm1(b.problem)
    # The same physical limit and level (to the last bits of 0.014 pi / 180).
    assert cb.x_bar == pytest.approx(ca.x_bar, rel=1e-12)
    doc = json.loads(cli("certify", new, "--json").stdout)
    old_doc = json.loads(cli("certify", old, "--json").stdout)
    assert doc["bounds"]["x"][2] == pytest.approx(old_doc["bounds"]["x"][2], rel=1e-12)
    # The cart position is in metres now, not in 0.014 degrees.
    assert doc["bounds"]["x"][0] == pytest.approx(old_doc["bounds"]["x"][0] * ANGLE_UNIT, rel=1e-12)
    assert doc["units"]["per_component"]["x"] == PER_STATE["x"]
    table = cli("certify", new).stdout  # the table is the result: stdout
    assert "eta (m)" in table and "theta (0.014 deg)" in table


def test_limits_are_in_each_components_unit(tmp_path, make_case):
    spec = load_spec(
        make_case(tmp_path, spec={"units": {"x": {"theta": "deg", "eta": "cm"}}, "limits": {"x": {"eta": 30}}})
    )
    assert spec.problem.limits.x[2] == pytest.approx(50 * math.pi / 180, rel=1e-15)
    assert spec.problem.limits.x[0] == pytest.approx(0.30, rel=1e-15)
    # States not listed keep the single scale's unit (units.scale of the base case).
    assert spec.unit_of("x", 1) == pytest.approx(ANGLE_UNIT)


@pytest.mark.parametrize(
    "units, message",
    [
        ({"x": {"theta": "0.014 dgr"}}, "units.x.theta: cannot read '0.014 dgr' as a unit"),
        ({"x": {"theta": "furlong"}}, "cannot read 'furlong' as a unit"),
        ({"x": {"theta": -1}}, "must be positive"),
        ({"x": {"theta": "-2 deg"}}, "must be a positive multiple"),
        ({"x": ["m", "m"]}, "units.x: expected 4 units"),
        ({"x": {"phi": "m"}}, "units.x: unknown component 'phi'"),
        ({"x": {"theta": True}}, "expected a unit"),
        ({"w": {"3": "m"}}, "units.w: unknown component"),
        ({"z": ["m"]}, "units: unknown key 'z'"),
    ],
)
def test_units_that_do_not_parse_exit_2(tmp_path, make_case, cli, units, message):
    result = cli("certify", make_case(tmp_path, spec={"units": units}), "--json")
    assert result.exit_code == 2
    line = result.stderr.strip()
    assert "\n" not in line and message in line, line


TWO_CHANNELS = {"plant": {"D_w": [[0, 0], [0, 0], [1, 0], [0, 1]]}}  # theta and theta_dot measurements


def test_noise_stays_fixed_while_the_attack_level_scales(tmp_path, make_case, cli):
    both = load_spec(make_case(tmp_path / "a", spec=TWO_CHANNELS))
    noisy = load_spec(make_case(tmp_path / "b", spec={**TWO_CHANNELS, "attack": {"w_inf": 1.0, "noise": {1: 1.0}}}))
    # At level 1, noise 1 on channel 1 is the same bound as attacking it at level 1.
    np.testing.assert_array_equal(noisy.problem.w_bar, both.problem.w_bar)
    from nncert_cli.certificates.methods import METHODS
    from nncert_cli.loop.setup import prepare

    assert algorithm1(noisy.problem).x_bar.tolist() == algorithm1(both.problem).x_bar.tolist()
    # The same bounds |w| <= [s, s/2] spelled as noise and as per-channel units: every method
    # must see them alike (one that read w_inf alone would see [s, s] and [1, 1]).
    s = noisy.scale
    half = load_spec(make_case(tmp_path / "h", spec={**TWO_CHANNELS, "attack": {"w_inf": 1.0, "noise": {1: 0.5}}}))
    units = load_spec(make_case(tmp_path / "u", spec={**TWO_CHANNELS, "units": {"w": [s, s / 2]}}))
    np.testing.assert_array_equal(half.problem.w_bar, units.problem.w_bar)
    for name, fn in METHODS.items():
        a, b = fn(half.problem, prepare(half.problem)), fn(units.problem, prepare(units.problem))
        assert (a.status, np.nan_to_num(a.x_bar).tolist()) == (b.status, np.nan_to_num(b.x_bar).tolist()), name
    # At level 0 the noise remains, and with --w 3 only channel 0 grows.
    assert noisy.with_w(0.0).problem.w_bar.tolist() == [0.0, noisy.scale]
    assert noisy.with_w(3.0).problem.w_bar.tolist() == [3.0 * noisy.scale, noisy.scale]
    assert algorithm1(noisy.with_w(0.0).problem).x_bar[2] > algorithm1(both.with_w(0.0).problem).x_bar[2]
    # bisect scales the attack only: more certified level than when both channels scale.
    w_noisy = largest_certified(lambda w: algorithm1(noisy.with_w(w).problem), rel_tol=1e-3).w_star
    w_both = largest_certified(lambda w: algorithm1(both.with_w(w).problem), rel_tol=1e-3).w_star
    assert w_noisy > w_both
    doc = json.loads(cli("certify", noisy.path, "--w", 2, "--json").stdout)
    assert doc["w_inf"] == 2.0
    assert doc["noise"] == {"channels": [1], "bounds": [1.0], "attack_level": 2.0, "attacked_channels": [0]}


def test_attacks_use_the_noise_bound_on_its_channel(tmp_path, make_case, cli):
    noisy = make_case(tmp_path, spec={**TWO_CHANNELS, "attack": {"w_inf": 2.0, "noise": [None, 0.5]}})
    for how in ("sign", "best"):
        seq = tmp_path / f"{how}.npy"
        result = cli("attack", noisy, "--method", how, "--T", 300, "--save-sequence", seq)
        assert result.exit_code in (0, 1), result.output
        w = np.load(seq)  # in spec units
        assert np.abs(w[:, 0]).max() == pytest.approx(2.0) and np.abs(w[:, 1]).max() <= 0.5 * (1 + 1e-12)
    seq_mc = cli("montecarlo", noisy, "--steps", 2000, "--json")
    assert seq_mc.exit_code in (0, 1)


@pytest.mark.parametrize(
    "attack, message",
    [
        ({"noise": {5: 1.0}}, "attack.noise: unknown component 5"),
        ({"noise": {1: -1.0}}, "attack.noise[1]: expected a nonnegative number"),
        ({"noise": [1.0]}, "attack.noise: expected 2 entries"),
        ({"noise": "loud"}, "attack.noise: expected a mapping"),
    ],
)
def test_bad_noise_exits_2(tmp_path, make_case, cli, attack, message):
    result = cli("certify", make_case(tmp_path, spec={**TWO_CHANNELS, "attack": attack}))
    assert result.exit_code == 2 and message in result.stderr, result.stderr
