"""`nncert montecarlo`: i.i.d. random attacks over many steps, many trajectories in parallel."""

from __future__ import annotations

import sys
import time

import click
import numpy as np
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from nncert_cli.attack import resolve_target
from nncert_cli.cli.attack_cmd import target_label
from nncert_cli.cli.main import (
    EXIT_FAIL,
    EXIT_OK,
    emit_json,
    main,
    plant_option,
    resolve_spec,
    spec_argument,
    stderr,
    target_option,
)
from nncert_cli.cli.render import fmt
from nncert_cli.errors import NNCertError
from nncert_cli.montecarlo import DISTS, STEPS_DEFAULT, TRAJECTORIES_DEFAULT, MonteCarloResult, montecarlo
from nncert_cli.report import limits_dict, schema, units
from nncert_cli.simulate import closed_loop
from nncert_cli.spec import Spec

PROGRESS_MIN_STEPS = 200_000  # below this a run takes a fraction of a second: no bar


@main.command(name="montecarlo")
@spec_argument
@click.option(
    "--w", "w", type=float, default=None, help="Attack level w_inf, in the spec's units (overrides attack.w_inf)."
)
@click.option("--steps", type=int, default=STEPS_DEFAULT, show_default=True, help="Total steps, over all trajectories.")
@click.option(
    "--dist",
    type=click.Choice(DISTS),
    default="uniform",
    show_default=True,
    help="uniform in [-w, w], or random signs (+-w).",
)
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the numpy generator.")
@click.option(
    "--trajectories",
    type=int,
    default=TRAJECTORIES_DEFAULT,
    show_default=True,
    help="At most this many trajectories side by side (each runs at least 1000 steps when --steps allows).",
)
@target_option("watch")
@plant_option
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout.")
def montecarlo_cmd(spec, w, steps, dist, seed, trajectories, target, plant, as_json):
    """Random attacks on SPEC (default: the shipped cart-pole): mean, std and max of the target.

    Exit code 1 when some step breaks a limit, 0 when none does, 2 on bad input.
    """
    spec = resolve_spec(spec, w)
    for name, value, low in (("--steps", steps, 1), ("--trajectories", trajectories, 1), ("--seed", seed, 0)):
        if value < low:
            raise NNCertError(f"{name}: expected an integer >= {low}, got {value}")
    tgt = resolve_target(spec, target)
    loop = closed_loop(spec.problem, plant=plant, simulator=spec.simulator)
    started = time.perf_counter()
    columns = (
        TextColumn("montecarlo"),
        BarColumn(),
        TextColumn("{task.completed:,}/{task.total:,} steps"),
        TimeRemainingColumn(),
    )
    show = stderr.is_terminal and steps >= PROGRESS_MIN_STEPS
    with Progress(*columns, console=stderr, transient=True, disable=not show) as bar:
        task = bar.add_task("montecarlo", total=steps)
        result = montecarlo(
            spec.problem,
            tgt,
            loop=loop,
            steps=steps,
            dist=dist,
            seed=seed,
            trajectories=trajectories,
            progress=lambda done, total: bar.update(task, completed=done),
        )
    elapsed = time.perf_counter() - started
    doc = {"schema": schema("montecarlo"), "spec": spec.name, **montecarlo_dict(result, spec)}
    if as_json:
        emit_json(doc)
    else:
        stderr.print(montecarlo_table(doc))
        stderr.print(montecarlo_summary(doc))
    stderr.print(
        f"[dim]{result.steps:,} steps ({result.trajectories} trajectories x {result.horizon}) in {elapsed:.2f} s[/]"
    )
    sys.exit(EXIT_FAIL if result.violates else EXIT_OK)


def montecarlo_dict(result: MonteCarloResult, spec: Spec) -> dict:
    """The run in spec units (u in policy units); no timings, so the same seed gives the same JSON."""
    signal, index = result.target
    unit = spec.unit_of(signal, index)
    return {
        "dist": result.dist,
        "plant": result.plant,
        "w_inf": result.w_inf / spec.level_unit,
        "seed": result.seed,
        "steps": result.steps,
        "trajectories": result.trajectories,
        "horizon": result.horizon,
        "target": {
            "signal": signal,
            "index": index,
            "name": target_label(spec, result.target),
            "limit": limits_dict(spec)[signal][index],
            "equilibrium": result.equilibrium_value / unit,
        },
        "mean": result.mean / unit,
        "std": result.std / unit,
        "max_abs": result.max_abs / unit,
        "t_max": result.t_max,
        "violates": result.violates,
        "violations": list(result.violations),
        "peaks": {s: spec.to_units(s, result.peaks[s]) for s in ("x", "y", "u")},
        "limits": limits_dict(spec),
        "units": units(spec),
    }


def montecarlo_table(doc: dict) -> Table:
    tgt = doc["target"]
    table = Table(title=f"nncert montecarlo [{doc['dist']}] {doc['spec']}", title_justify="left")
    for col in ("signal", "mean", "std", "max |.|", "limit", "steps"):
        table.add_column(col, justify="right")
    table.add_row(
        tgt["name"], fmt(doc["mean"]), fmt(doc["std"]), fmt(doc["max_abs"]), fmt(tgt["limit"]), f"{doc['steps']:,}"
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
        f"{doc['seed']}, equilibrium {fmt(doc['target']['equilibrium'])}: {verdict}"
    )
