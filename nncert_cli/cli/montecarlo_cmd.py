"""`nncert montecarlo`: i.i.d. random attacks over many steps, many trajectories in parallel, on
every limited component (or the one --target names); the worst one decides."""

from __future__ import annotations

import sys

import click
from rich.table import Table

from nncert_cli import api
from nncert_cli.attacks.montecarlo import DISTS, STEPS_DEFAULT, TRAJECTORIES_DEFAULT
from nncert_cli.cli.app import (
    Stopwatch,
    emit,
    output_options,
    plant_option,
    resolve_spec,
    spec_argument,
    status,
    stdout,
    target_option,
    w_option,
)
from nncert_cli.cli.exits import EXIT_FAIL, EXIT_OK
from nncert_cli.cli.render import fmt, fmt_against, fmt_limit, titled_table


@click.command(name="montecarlo")
@spec_argument
@w_option
@click.option(
    "--steps",
    type=click.IntRange(min=1),
    default=STEPS_DEFAULT,
    show_default=True,
    help="Total steps, over all trajectories.",
)
@click.option(
    "--dist",
    type=click.Choice(DISTS),
    default="uniform",
    show_default=True,
    help="uniform in [-w, w], or random signs (+-w).",
)
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Seed of the numpy generator.")
@click.option(
    "--trajectories",
    type=click.IntRange(min=1),
    default=TRAJECTORIES_DEFAULT,
    show_default=True,
    help="At most this many trajectories side by side (each runs at least 1000 steps when --steps allows).",
)
@target_option("watch")
@plant_option
@output_options
def command(spec, w, steps, dist, seed, trajectories, target, plant, as_json, output):
    """Random attacks on SPEC (default: the shipped cart-pole): mean, std and max of each target.

    Exit code 1 when some step breaks a limit, 0 when none does, 2 on bad input.
    """
    spec = resolve_spec(spec, w)
    clock = Stopwatch()
    with status("montecarlo", total=steps) as bar:

        def on_target(tgt, k, count):
            bar.update(f"montecarlo on {spec.label(tgt)} ({k + 1}/{count})", total=steps, completed=0)

        def on_steps(n, total):
            bar.update(completed=n)

        result = api.montecarlo(
            spec,
            steps=steps,
            dist=dist,
            seed=seed,
            trajectories=trajectories,
            target=target,
            plant=plant,
            progress=on_target,
            step_progress=on_steps,
        )
    doc = result.to_dict()
    targets, worst = result.sweep.targets, result.sweep.worst_result

    def render():
        stdout.print(montecarlo_table(doc))
        stdout.print(montecarlo_summary(doc))
        stdout.print(
            f"[dim]{worst.steps:,} steps ({worst.trajectories} trajectories x {worst.horizon}) "
            f"x {len(targets)} target(s) in {clock.seconds:.2f} s[/]"
        )

    emit(doc, as_json=as_json, output=output, render=render)
    sys.exit(EXIT_FAIL if result.violates else EXIT_OK)


def montecarlo_table(doc: dict) -> Table:
    table = titled_table(f"nncert montecarlo [{doc['dist']}] {doc['spec']}")
    for col in ("signal", "mean", "std", "peak", "limit", "steps"):
        table.add_column(col, justify="right")
    for entry in doc["targets"]:
        tgt = entry["target"]
        name = f"[bold]{tgt['name']}[/]" if len(doc["targets"]) > 1 and tgt["name"] == doc["worst"] else tgt["name"]
        peak = fmt_against(entry["max_abs"], tgt["limit"])
        table.add_row(
            name,
            fmt(entry["mean"]),
            fmt(entry["std"]),
            f"[bold red]{peak}[/]" if entry["violates"] else peak,
            fmt_limit(tgt["limit"]),
            f"{doc['steps']:,}",
        )
    return table


def montecarlo_summary(doc: dict) -> str:
    verdict = (
        "[bold red]limit broken: " + ", ".join(doc["violations"]) + "[/]"
        if doc["violates"]
        else "[bold green]no limit broken[/]"
    )
    return (
        f"w_inf {fmt(doc['w_inf'])} ({doc['units']['name']}), {doc['dist']}, {doc['plant']} plant, seed "
        f"{doc['seed']}, equilibrium of {doc['target']['name']} {fmt(doc['target']['equilibrium'])}: {verdict}"
    )
