"""`nncert batch`: many specs or policies, one JSON line per result, a summary table at the end."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from nncert_cli.attacks.search import METHODS as ATTACKS
from nncert_cli.certificates.methods import METHODS as CERTIFIERS
from nncert_cli.cli.app import stderr, stdout
from nncert_cli.cli.exits import EXIT_FAIL, EXIT_INPUT, EXIT_OK

OK_STATUS = {"certified", "holds"}


@click.command(name="batch")
@click.argument("paths", nargs=-1, required=True)
@click.option(
    "--spec",
    "base",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="The spec whose loop every policy file is certified in (its policy.file is replaced).",
)
@click.option(
    "--command",
    type=click.Choice(["certify", "attack"]),
    default="certify",
    show_default=True,
    help="What to run on each entry (a manifest entry may name its own).",
)
@click.option(
    "--method",
    default=None,
    help=f"certify: {', '.join(CERTIFIERS)} (default alg1); attack: {', '.join(ATTACKS)} (default sign).",
)
@click.option("--w", "w", type=float, default=None, help="Attack level for every entry, in its spec's units.")
@click.option(
    "--workers",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="Local worker processes (one BLAS thread each), started once, each taking chunks of entries.",
)
@click.option(
    "--scheduler",
    default=None,
    metavar="ADDRESS",
    help="Run on a Dask distributed cluster (tcp://host:8786) instead of local workers.",
)
@click.option(
    "--results",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Append every result to this JSON-lines file; a rerun skips the entries already in it.",
)
@click.option(
    "--plant",
    type=click.Choice(["linear", "nonlinear"]),
    default=None,
    help="linear (default) or nonlinear: each spec's plant.dynamics (a manifest entry may name its own).",
)
@click.option("--json", "as_json", is_flag=True, help="One JSON line per result on stdout.")
def command(paths, base, command, method, w, plant, workers, scheduler, results, as_json):
    """Certify (or attack) many specs or policies: PATHS are specs, policy files (with --spec),
    folders, glob patterns or manifests ({batch: [{spec:, policy:, command:, method:, w:}]}).

    One line per result and a summary table on stdout; with --json, one JSON line per result on
    stdout and the summary table on stderr. Exit code 0 when
    every entry is certified (attack: holds), 1 when some is not, 2 when some entry's input is bad,
    4 when a worker process was killed (the answers before it are kept: rerun with --results).
    """
    from nncert_cli.batch import collect, json_line, run_batch, summary

    entries = collect(paths, base=base, command=command, method=method, w=w, plant=plant)

    def show(answer: dict) -> None:
        if as_json:
            click.echo(json_line(answer))
        else:
            what = Path(answer.get("policy") or answer["spec"]).name
            tail = f"({answer.get('reason', '')})" if answer.get("reason") else ""
            stdout.print(f"{what}: {answer.get('status')} {tail}".rstrip())

    answers = run_batch(entries, workers=workers, scheduler=scheduler, results=results, on_result=show)
    (stderr if as_json else stdout).print(_summary_table(answers, summary(answers), workers, scheduler))
    statuses = {a.get("status") for a in answers}
    if "error" in statuses:
        sys.exit(EXIT_INPUT)
    sys.exit(EXIT_OK if statuses <= OK_STATUS else EXIT_FAIL)


def _summary_table(answers, summ, workers, scheduler):
    from nncert_cli.cli.render import titled_table

    table = titled_table(
        f"nncert batch: {summ['entries']} entries on "
        + (f"the cluster at {scheduler}" if scheduler else f"{workers} worker(s)")
    )
    table.add_column("status")
    table.add_column("entries", justify="right")
    table.add_column("example")
    for status, count in sorted(summ["by_status"].items()):
        first = next(a for a in answers if a.get("status") == status)
        table.add_row(status, str(count), Path(first.get("policy") or first["spec"]).name)
    table.caption = f"compute {summ['seconds_sum']:.2f} s summed over the entries run now"
    return table
