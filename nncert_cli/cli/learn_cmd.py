"""`nncert learn`: a spec with model uncertainty, learned from trajectories (Appendix B)."""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np
from click.core import ParameterSource
from rich.table import Table

from nncert_cli.cli.app import AliasedOption, emit, status, stdout
from nncert_cli.cli.render import fmt, titled_table
from nncert_cli.errors import NNCertError
from nncert_cli.learn import (
    BOOTSTRAP,
    CONTROL_SCALE,
    CONTROLS,
    EPISODES,
    STEPS,
    X0_RANGE,
    learn_model,
    read_trajectories,
    simulator_episodes,
    write_learned_spec,
)
from nncert_cli.report import schema
from nncert_cli.spec.loader import default_spec_path, load_spec

SIMULATION_OPTIONS = ("episodes", "steps", "control", "control_scale", "x0_range")
SHOWN = {"steps": "horizon"}  # parameter -> its option, where they differ


@click.command(name="learn")
@click.option(
    "--episodes",
    "-N",
    type=int,
    default=EPISODES,
    show_default=True,
    help="Episodes of the template's simulator (`simulator:`, the shipped cart-pole by default).",
)
@click.option(
    "--horizon",
    "steps",
    cls=AliasedOption,
    hidden_aliases=("--steps", "-T"),
    type=int,
    default=STEPS,
    show_default=True,
    help="Steps per episode (the horizon of each simulated trajectory).",
)
@click.option(
    "--control",
    type=click.Choice(CONTROLS),
    default="uniform",
    show_default=True,
    help="Distribution of the random force.",
)
@click.option(
    "--control-scale",
    type=float,
    default=CONTROL_SCALE,
    show_default=True,
    help="Random force in N: uniform in [-F, F], or the standard deviation (gaussian).",
)
@click.option(
    "--x0-range",
    default=None,
    help="Initial states uniform in [-r, r]: one number or one per state (comma-separated); default "
    + ",".join(f"{v:g}" for v in np.broadcast_to(X0_RANGE, 4))
    + " for the cart-pole, else the template's initial box (0 without one).",
)
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the simulation and of the bootstrap.")
@click.option(
    "--bootstrap",
    "-B",
    type=int,
    default=BOOTSTRAP,
    show_default=True,
    help="Bootstrap resamples of the episodes for Gamma.",
)
@click.option(
    "--data",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Your trajectories instead of the simulator: .npz with states (N, T+1, n) and inputs (N, T, m), "
    "or .csv with columns episode,t,x0..x{n-1},u0..u{m-1}.",
)
@click.option(
    "--template",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Spec to take the limits, attack, policy and units from (default: the shipped cart-pole).",
)
@click.option(
    "--output",
    "-o",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="The learned spec to write (YAML).",
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document (a summary) on stdout, nothing else.")
@click.pass_context
def command(ctx, episodes, steps, control, control_scale, x0_range, seed, bootstrap, data, template, output, as_json):
    """Learn (A0, B0) and Gamma = [Delta_A Delta_B] from data and write a spec (Figure 5a).

    The spec certifies the policy against x+ = A0 x + B0 u + d, |d| <= Gamma |[x; u]|, with
    every other command (`nncert bisect OUT.yaml`). Exit code 0, or 2 on bad input.
    """
    if data is not None:
        given = [
            f"--{SHOWN.get(name, name).replace('_', '-')}"
            for name in SIMULATION_OPTIONS
            if ctx.get_parameter_source(name) is not ParameterSource.DEFAULT
        ]
        if given:
            raise NNCertError(f"{given[0]} is for the simulator: with --data the file fixes the episodes")
        traj = read_trajectories(data)
    else:
        source = load_spec(template if template is not None else default_spec_path())
        traj = simulator_episodes(
            source,
            episodes,
            steps,
            control=control,
            control_scale=control_scale,
            x0_range=None if x0_range is None else _ranges(x0_range, source.plant.n),
            seed=seed,
        )
    with status(f"learn: least squares and {bootstrap} bootstrap resamples"):
        model = learn_model(traj, bootstrap=bootstrap, seed=seed)
    doc = write_learned_spec(model, output, template)
    summary = {
        "schema": schema("learn"),
        "output": str(output),
        "spec": doc["name"],
        "policy_file": doc["policy"]["file"],
        **doc["data"],
        "A0": model.A0,
        "B0": model.B0,
        "Delta_A": model.Delta_A,
        "Delta_B": model.Delta_B,
    }
    # -o is the learned spec here (this command's result), so the summary has no file of its own.
    emit(summary, as_json=as_json, output=None, render=lambda: stdout.print(learn_table(summary)))


def learn_table(doc: dict) -> Table:
    table = titled_table(f"nncert learn: {doc['spec']} -> {doc['output']}")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    rows = [
        ("data", doc["source"]),
        ("episodes N x steps T", f"{doc['episodes']} x {doc['steps']} ({doc['transitions']} transitions)"),
        ("bootstrap resamples (seed)", f"{doc['bootstrap']} ({doc['seed']})"),
        ("residual rms per state", ", ".join(fmt(v) for v in doc["residual_rms"])),
        ("residual max", fmt(max(doc["residual_max"]))),
        ("max Delta_A", fmt(doc["max_Delta_A"])),
        ("max Delta_B", fmt(doc["max_Delta_B"])),
        ("rho(A0)", fmt(doc["rho_A0"])),
    ]
    if "control" in doc:
        rows.insert(2, ("random control", f"{doc['control']}, scale {fmt(doc['control_scale'])}"))
    for name, value in rows:
        table.add_row(name, value)
    table.caption = f"policy: {doc['policy_file']}"
    table.caption_justify = "left"
    return table


def _ranges(text: str, n: int = 4) -> list[float] | float:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        values = []
    if len(values) not in (1, n) or not all(np.isfinite(v) and v >= 0 for v in values):
        raise NNCertError(f"--x0-range: expected one nonnegative number or {n} (one per state), got {text!r}")
    return values[0] if len(values) == 1 else values
