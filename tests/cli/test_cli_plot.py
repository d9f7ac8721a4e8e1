"""`certify --plot`: the certified set projected on two states, with attack trajectories that a
certified box must contain (a soundness check the figure makes visible)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("matplotlib")

import nncert  # noqa: E402
from nncert_cli.attacks.projection import plot_states, projection  # noqa: E402
from nncert_cli.errors import ArgumentError  # noqa: E402
from nncert_cli.spec.loader import load_spec  # noqa: E402


def test_plot_states_grammar(case):
    spec = load_spec(case)
    assert plot_states(spec, None) == (2, 3)  # the watched theta and the next state
    assert plot_states(spec, "theta,theta_dot") == (2, 3)
    assert plot_states(spec, "0, x[1]") == (0, 1)
    for bad in ("theta", "theta,theta", "u[0],theta", "theta,omega", "1,2,3", "theta:upper,x[1]"):
        with pytest.raises(ArgumentError, match="^plot_states: "):
            plot_states(spec, bad)


@pytest.mark.parametrize("method", ["alg1", "support"])
def test_certified_box_contains_the_attack_trajectories(method, case):
    result = nncert.certify(case, w=3.0, method=method)
    assert result.certified
    view = projection(result.certificate, result.spec, "theta,theta_dot", horizon=600)
    lo, hi = view.box
    assert view.proved and len(view.trajectories) == 2
    for name, x in view.trajectories:
        assert np.all(x >= lo - 1e-9 * np.abs(lo)) and np.all(x <= hi + 1e-9 * np.abs(hi)), name
    # The box is the certificate's: |x| <= x_bar holds on its corners.
    assert np.all(np.maximum(np.abs(lo), np.abs(hi)) <= np.asarray(result.bounds["x"]) * (1 + 1e-12))


def test_attack_leaves_a_box_that_is_not_a_certificate(case):
    """At a level that breaks the limit, the attack leaves the last iterate: it bounds nothing."""
    result = nncert.certify(case, w=40.0)
    assert not result.certified
    view = projection(result.certificate, result.spec, "theta,theta_dot", horizon=2500)
    assert not view.proved
    theta = np.concatenate([x[:, 2] for _, x in view.trajectories])
    assert np.abs(theta).max() > 50.0  # the sign attack breaks the limit the last iterate violated


def test_cli_writes_the_figure_and_refuses_bad_states(cli, case, tmp_path):
    out = tmp_path / "set.png"
    result = cli("certify", case, "--w", "2", "--plot", out, "--plot-states", "theta,theta_dot")
    assert result.exit_code == 0, result.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = cli("certify", case, "--plot", tmp_path / "x.png", "--plot-states", "theta")
    assert bad.exit_code == 2 and "Invalid value for '--plot-states'" in bad.stderr
    assert not (tmp_path / "x.png").exists()
    alone = cli("certify", case, "--plot-states", "theta,theta_dot")
    assert alone.exit_code == 2 and "--plot-states" in alone.stderr and "--plot FILE" in alone.stderr
