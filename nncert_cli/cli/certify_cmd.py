"""`nncert certify`: one certificate at one attack level."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from nncert_cli import api
from nncert_cli.certificates.methods import METHODS
from nncert_cli.cli.app import (
    CERTIFY_PLANT_HELP,
    LimitsType,
    emit,
    output_options,
    plant_option,
    resolve_spec,
    spec_argument,
    status,
    stdout,
    w_option,
)
from nncert_cli.cli.exits import EXIT_FAIL, EXIT_OK
from nncert_cli.cli.render import certificate_summary, certificate_table
from nncert_cli.errors import NNCertError


@click.command(name="certify")
@spec_argument
@w_option
@click.option(
    "--xlim", type=LimitsType(single=True), default=None, help="Limit on the watched component, in the spec's units."
)
@click.option(
    "--method",
    type=click.Choice(list(METHODS)),
    default="alg1",
    show_default=True,
    help="; ".join(f"{name}: {method.summary}" for name, method in METHODS.items()) + ".",
)
@plant_option(help=CERTIFY_PLANT_HELP)
@output_options
@click.option(
    "--plot",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Write the certified set projected on two states, with attack trajectories (PNG/PDF/SVG).",
)
@click.option(
    "--plot-states",
    default=None,
    help="The two states of --plot, e.g. theta,theta_dot or 2,3 (default: the watched state and the next).",
)
def command(spec, w, xlim, method, plant, as_json, output, plot, plot_states):
    """Certify SPEC (default: the shipped cart-pole) at one attack level.

    Exit code 0 when certified, 1 when not certified or inconclusive, 2 on bad input.
    """
    if plot_states is not None and plot is None:
        raise NNCertError("--plot-states: chooses the states of --plot FILE, which is missing")
    with status(f"{method} certificate"):  # a spinner and the time taken, on a terminal only
        result = api.certify(resolve_spec(spec, w), method=method, xlim=xlim, plant=plant)
    spec, doc = result.spec, result.to_dict()
    if plot is not None:
        from nncert_cli.cli.set_plot import certified_set_plot

        certified_set_plot(result.certificate, spec, plot, plot_states)

    def render():
        stdout.print(certificate_table(doc, spec))
        stdout.print(certificate_summary(doc, spec))
        for note in (doc.get("advice") or {}).values():
            stdout.print(note["line"])

    emit(doc, as_json=as_json, output=output, render=render)
    # A Lemma 1 "certificate" from a sampled gain is not a proof: it never exits 0.
    sys.exit(EXIT_OK if result.certified else EXIT_FAIL)
