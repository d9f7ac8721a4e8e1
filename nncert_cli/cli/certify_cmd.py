"""`nncert certify`: one certificate at one attack level."""

from __future__ import annotations

import sys

import click

from nncert_cli.certify import prepare
from nncert_cli.cli.main import EXIT_FAIL, EXIT_OK, emit_json, main, resolve_spec, spec_argument, stderr
from nncert_cli.cli.render import certificate_summary, certificate_table
from nncert_cli.methods import METHODS
from nncert_cli.report import certificate_dict, schema


@main.command()
@spec_argument
@click.option(
    "--w", "w", type=float, default=None, help="Attack level w_inf, in the spec's units (overrides attack.w_inf)."
)
@click.option("--xlim", type=float, default=None, help="Limit on the watched component, in the spec's units.")
@click.option(
    "--method",
    type=click.Choice(list(METHODS)),
    default="alg1",
    show_default=True,
    help="alg1: Algorithm 1 (box); support: support-function set; lemma1: Lipschitz baseline.",
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout.")
def certify(spec, w, xlim, method, as_json):
    """Certify SPEC (default: the shipped cart-pole) at one attack level.

    Exit code 0 when certified, 1 when not certified or inconclusive, 2 on bad input.
    """
    spec = resolve_spec(spec, w)
    if xlim is not None:
        spec = spec.with_limit(xlim)
    cert = METHODS[method](spec.problem, prepare(spec.problem))
    # A Lemma 1 "certificate" from a sampled gain is not a proof: it never exits 0.
    proved = cert.certified
    doc = {"schema": schema("certify"), "spec": spec.name, **certificate_dict(cert, spec)}
    if as_json:
        emit_json(doc)
    else:
        stderr.print(certificate_table(doc, spec))
        stderr.print(certificate_summary(doc, spec))
    sys.exit(EXIT_OK if proved else EXIT_FAIL)
