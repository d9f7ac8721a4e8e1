"""`nncert attack`: designed persistent attacks, run through the real closed loop, on every
limited component (or the one --target names); the worst one decides."""

from __future__ import annotations

import sys
from pathlib import Path

import click
import numpy as np
from rich.table import Table

from nncert_cli import api
from nncert_cli.attacks.search import METHODS, T_DEFAULT, AttackResult, AttackSettings, make_probe
from nncert_cli.cli.app import (
    AliasedOption,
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
from nncert_cli.cli.plot import pyplot, save_figure
from nncert_cli.cli.render import fmt, fmt_against, fmt_limit, peak_name, titled_table
from nncert_cli.errors import NNCertError
from nncert_cli.spec.loader import Spec
from nncert_cli.spec.targets import parts

# attack.py's progress names its batches by their first candidate.
STAGES = {"sign": "sign attack", "sign-": "both signs and square waves", "adjoint": "adjoint iteration"}


@click.command(name="attack")
@spec_argument
@w_option
@click.option(
    "--horizon",
    "horizon",
    cls=AliasedOption,
    hidden_aliases=("--T",),
    type=click.IntRange(min=1),
    default=T_DEFAULT,
    show_default=True,
    help="Horizon T: the sequence is w[0..T].",
)
@click.option(
    "--method",
    type=click.Choice(METHODS),
    default="sign",
    show_default=True,
    help="sign: the paper's attack; pgd: gradient ascent from it; "
    "best: both signs, square waves at the resonance, the adjoint iteration, then pgd.",
)
@target_option("push")
@plant_option
@click.option(
    "--pgd-steps",
    type=click.IntRange(min=0),
    default=AttackSettings.pgd_steps,
    show_default=True,
    help="Gradient steps of pgd (and of best's final stage).",
)
@output_options
@click.option(
    "--plot",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Write the worst attack and its target over time (PNG/PDF/SVG).",
)
@click.option(
    "--save-sequence",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Write the worst attack's sequence w[t] in spec units: .npy, or CSV (t, w[0], ...) otherwise.",
)
def command(spec, w, horizon, method, target, plant, pgd_steps, as_json, output, plot, save_sequence):
    """Attack SPEC (default: the shipped cart-pole) at one level and report each target's peak.

    Exit code 1 when an attack breaks a limit, 0 when none does, 2 on bad input.
    """
    spec = resolve_spec(spec, w)
    clock = Stopwatch()
    with status(f"{method} attack") as bar:
        where = {"target": "", "stage": "", "count": 0}

        def progress(tgt, k, count):
            where["target"] = f"{spec.label(tgt)}" + (f" ({k + 1}/{count})" if count > 1 else "")

        def stage(name):
            # One call per batch of simulations: pgd and the adjoint iteration call once a step.
            where["count"] = where["count"] + 1 if name == where["stage"] else 1
            where["stage"] = name
            step = f" step {where['count']}" if name in ("pgd", "adjoint") else ""
            bar.update(f"{method} attack on {where['target']}: {STAGES.get(name, name)}{step}")

        result = api.attack(
            spec,
            method=method,
            target=target,
            horizon=horizon,
            plant=plant,
            pgd_steps=pgd_steps,
            progress=progress,
            stage=stage,
        )
    doc, sweep = result.to_dict(), result.sweep
    targets = sweep.targets
    worst = sweep.worst_result
    if save_sequence is not None:
        write_sequence(save_sequence, spec.to_units("w", worst.w))
    if plot is not None:
        attack_plot(worst, spec, plot)

    def render():
        stdout.print(attack_table(doc))
        stdout.print(attack_summary(doc))
        stdout.print(f"[dim]{method} attack, T = {horizon}, {len(targets)} target(s) in {clock.seconds:.2f} s[/]")

    emit(doc, as_json=as_json, output=output, render=render)
    sys.exit(EXIT_FAIL if sweep.violates else EXIT_OK)


def attack_table(doc: dict) -> Table:
    """One row per target (the strongest attack on it); for one target, one row per attack tried."""
    table = titled_table(f"nncert attack [{doc['method']}] {doc['spec']}")
    if len(doc["targets"]) == 1:
        tgt = doc["target"]
        table.add_column("attack")
        table.add_column(peak_name(tgt), justify="right")
        table.add_column("limit", justify="right")
        for cand in [c for c in doc["candidates"] if c["name"] != doc["method"]]:
            table.add_row(cand["name"], fmt_against(cand["max_deviation"], tgt["limit"]), "")
        style = "bold red" if doc["violates"] else "bold green"
        peak = fmt_against(doc["max_deviation"], tgt["limit"])
        table.add_row(f"[bold]{doc['method']}[/]", f"[{style}]{peak}[/]", fmt_limit(tgt["limit"]))
        return table
    for col in ("target", "peak", "limit", "peak / limit", "at step", "breaks"):
        table.add_column(col, justify="left" if col in ("target", "breaks") else "right")
    for entry in doc["targets"]:
        tgt = entry["target"]
        style = "bold red" if entry["violates"] else ""
        name = f"[bold]{tgt['name']}[/]" if tgt["name"] == doc["worst"] else tgt["name"]
        table.add_row(
            name,
            fmt_against(entry["max_deviation"], tgt["limit"]),
            fmt_limit(tgt["limit"]),
            fmt_against(entry["peak_to_limit"], 1.0),
            str(entry["t_max"]),
            f"[{style}]{', '.join(entry['violations']) or '-'}[/]" if style else "-",
        )
    return table


def attack_summary(doc: dict) -> str:
    tgt = doc["target"]
    style = "bold red" if doc["violates"] else "bold green"
    verdict = "limit broken: " + ", ".join(doc["violations"]) if doc["violates"] else "no limit broken"
    worst = f"worst of {len(doc['targets'])} targets: " if len(doc["targets"]) > 1 else ""
    what = peak_name(tgt) if "side" in tgt else f"peak of |{tgt['name']}|"
    return (
        f"w_inf {fmt(doc['w_inf'])} ({doc['units']['name']}), T {doc['T']}, {doc['plant']} plant; {worst}"
        f"{what} {fmt_against(doc['max_deviation'], tgt['limit'])} at step {doc['t_max']}, "
        f"limit {fmt_limit(tgt['limit'])}, equilibrium {fmt(tgt['equilibrium'])}: [{style}]{verdict}[/]"
    )


def write_sequence(path: Path, w: np.ndarray) -> None:
    try:
        if path.suffix == ".npy":
            np.save(path, w)
        else:
            header = "t," + ",".join(f"w[{j}]" for j in range(w.shape[1]))
            data = np.column_stack([np.arange(w.shape[0]), w])
            np.savetxt(path, data, delimiter=",", header=header, comments="", fmt=["%d"] + ["%.17g"] * w.shape[1])
    except OSError as exc:
        raise NNCertError(f"Invalid value for '--save-sequence': cannot write {path} ({exc.strerror or exc})") from None


def attack_plot(result: AttackResult, spec: Spec, path: Path) -> None:
    """Two panels over time (seconds for a continuous-time spec): the attack sequence and the
    target against its limit (each side of an interval or combination limit), units in the
    labels and the title."""
    plt = pyplot()
    signal, index, _ = parts(result.target)
    limits = spec.problem.limits
    unit = spec.unit_of(signal, index)
    if signal == "z":
        z = make_probe(spec.problem, result.target).values(result.trajectory)[0]
        sides = (limits.z[index].lo, limits.z[index].hi)
    else:
        z = result.trajectory.signal(signal)[0, :, index] / unit
        sides = (float(limits.lower(signal)[index]) / unit, float(limits.upper(signal)[index]) / unit)
    dt = spec.continuous["dt"] if spec.continuous is not None else None
    step = dt or 1.0
    z_unit = spec.unit_names(signal)[index]
    fig, (ax_w, ax_z) = plt.subplots(2, 1, figsize=(7.0, 5.0), sharex=True)
    ax_w.plot(np.arange(result.w.shape[0]) * step, spec.to_units("w", result.w), lw=0.6)
    ax_w.set_ylabel(f"w ({', '.join(dict.fromkeys(spec.unit_names('w')))})")
    ax_w.set_title(
        f"{spec.name}: {result.method} attack at w_inf = {result.w_inf / spec.level_unit:g} ({spec.level_name})"
    )
    ax_z.plot(np.arange(z.size) * step, z, lw=0.8, color="tab:red", label=spec.label(result.target))
    named = False
    for bound in sides:
        if np.isfinite(bound):
            ax_z.axhline(bound, color="k", ls="--", lw=0.8, label=None if named else f"limit ({z_unit})")
            named = True
    ax_z.set_ylabel(f"{spec.label(result.target[:2])} ({z_unit})")
    ax_z.set_xlabel("time (s)" if dt else "step t")
    ax_z.legend(fontsize=8, loc="best")
    for ax in (ax_w, ax_z):
        ax.grid(alpha=0.3)
    save_figure(fig, path)
