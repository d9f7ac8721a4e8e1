"""`nncert attack`: a designed persistent attack, run through the real closed loop."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import click
import numpy as np
from rich.table import Table

from nncert_cli.attack import METHODS, T_DEFAULT, AttackResult, AttackSettings, attack, resolve_target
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
from nncert_cli.initial import active
from nncert_cli.plot import pyplot, save_figure
from nncert_cli.report import limits_dict, schema, units
from nncert_cli.simulate import closed_loop
from nncert_cli.spec import Spec


@main.command(name="attack")
@spec_argument
@click.option(
    "--w", "w", type=float, default=None, help="Attack level w_inf, in the spec's units (overrides attack.w_inf)."
)
@click.option("--T", "T", type=int, default=T_DEFAULT, show_default=True, help="Horizon: the sequence is w[0..T].")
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
    type=int,
    default=AttackSettings.pgd_steps,
    show_default=True,
    help="Gradient steps of pgd (and of best's final stage).",
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout.")
@click.option(
    "--plot",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Write the attack and the target over time (PNG/PDF/SVG).",
)
@click.option(
    "--save-sequence",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Write the sequence w[t] in spec units: .npy, or CSV (t, w[0], ...) otherwise.",
)
def attack_cmd(spec, w, T, method, target, plant, pgd_steps, as_json, plot, save_sequence):
    """Attack SPEC (default: the shipped cart-pole) at one level and report the target's peak.

    Exit code 1 when the attack breaks a limit, 0 when it does not, 2 on bad input.
    """
    spec = resolve_spec(spec, w)
    if T < 1:
        raise NNCertError(f"--T: expected a positive integer, got {T}")
    if pgd_steps < 0:
        raise NNCertError(f"--pgd-steps: expected a nonnegative integer, got {pgd_steps}")
    tgt = resolve_target(spec, target)
    loop = closed_loop(spec.problem, plant=plant, simulator=spec.simulator)
    started = time.perf_counter()
    result = attack(spec.problem, tgt, method, T=T, loop=loop, settings=AttackSettings(pgd_steps=pgd_steps))
    elapsed = time.perf_counter() - started
    doc = {"schema": schema("attack"), "spec": spec.name, **attack_dict(result, spec)}
    if save_sequence is not None:
        write_sequence(save_sequence, spec.to_units("w", result.w))
    if plot is not None:
        attack_plot(result, spec, plot)
    if as_json:
        emit_json(doc)
    else:
        stderr.print(attack_table(doc))
        stderr.print(attack_summary(doc))
    stderr.print(f"[dim]{method} attack, T = {T}, in {elapsed:.2f} s[/]")
    sys.exit(EXIT_FAIL if result.violates else EXIT_OK)


def target_label(spec: Spec, target: tuple[str, int]) -> str:
    signal, index = target
    if signal == "x" and index < len(spec.state_names):
        return spec.state_names[index]
    return f"{signal}[{index}]"


def attack_dict(result: AttackResult, spec: Spec) -> dict:
    """The attack in spec units (u in policy units)."""
    signal, index = result.target
    unit = spec.unit_of(signal, index)
    limit = limits_dict(spec)[signal][index]
    doc = {
        "method": result.method,
        "plant": result.plant,
        "w_inf": result.w_inf / spec.level_unit,
        "T": result.T,
        "target": {
            "signal": signal,
            "index": index,
            "name": target_label(spec, result.target),
            "limit": limit,
            "equilibrium": result.equilibrium_value / unit,
        },
        "max_deviation": result.max_deviation / unit,
        "max_from_equilibrium": result.max_from_equilibrium / unit,
        "t_max": result.t_max,
        "violates": result.violates,
        "violations": list(result.violations),
        "peaks": {s: spec.to_units(s, result.peaks[s]) for s in ("x", "y", "u")},
        "limits": limits_dict(spec),
        "candidates": [{"name": n, "max_deviation": v / unit} for n, v in result.candidates],
        "K": result.K,
        "units": units(spec),
    }
    if active(spec.problem.initial) and result.x0 is not None:  # the start the attack chose
        doc["start"] = spec.to_units("x", result.x0)
    return doc


def attack_table(doc: dict) -> Table:
    """Key/value summary; for `best` (and pgd) one row per attack tried."""
    tgt = doc["target"]
    table = Table(title=f"nncert attack [{doc['method']}] {doc['spec']}", title_justify="left")
    table.add_column("attack")
    table.add_column(f"max |{tgt['name']}|", justify="right")
    for cand in [c for c in doc["candidates"] if c["name"] != doc["method"]]:
        table.add_row(cand["name"], fmt(cand["max_deviation"]))
    style = "bold red" if doc["violates"] else "bold green"
    table.add_row(f"[bold]{doc['method']}[/]", f"[{style}]{fmt(doc['max_deviation'])}[/]")
    return table


def attack_summary(doc: dict) -> str:
    tgt = doc["target"]
    style = "bold red" if doc["violates"] else "bold green"
    verdict = "limit broken: " + ", ".join(doc["violations"]) if doc["violates"] else "no limit broken"
    return (
        f"w_inf {fmt(doc['w_inf'])} ({doc['units']['name']}), T {doc['T']}, {doc['plant']} plant; "
        f"peak of |{tgt['name']}| {fmt(doc['max_deviation'])} at step {doc['t_max']}, limit {fmt(tgt['limit'])}, "
        f"equilibrium {fmt(tgt['equilibrium'])}: [{style}]{verdict}[/]"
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
        raise NNCertError(f"--save-sequence: cannot write {path} ({exc.strerror or exc})") from None


def attack_plot(result: AttackResult, spec: Spec, path: Path) -> None:
    """Two panels over time: the attack sequence and the target, with its limit."""
    plt = pyplot()
    signal, index = result.target
    unit = spec.unit_of(signal, index)
    z = result.trajectory.signal(signal)[0, :, index] / unit
    limit = float(getattr(spec.problem.limits, signal)[index]) / unit
    fig, (ax_w, ax_z) = plt.subplots(2, 1, figsize=(7.0, 5.0), sharex=True)
    ax_w.plot(np.arange(result.w.shape[0]), spec.to_units("w", result.w), lw=0.6)
    ax_w.set_ylabel(f"w ({', '.join(dict.fromkeys(spec.unit_names('w')))})")
    ax_w.set_title(f"{spec.name}: {result.method} attack at w_inf = {result.w_inf / spec.level_unit:g}")
    ax_z.plot(np.arange(z.size), z, lw=0.8, color="tab:red")
    if np.isfinite(limit):
        for sgn in (1, -1):
            ax_z.axhline(sgn * limit, color="k", ls="--", lw=0.8)
    ax_z.set_ylabel(f"{target_label(spec, result.target)} ({spec.unit_names(signal)[index]})")
    ax_z.set_xlabel("step t")
    for ax in (ax_w, ax_z):
        ax.grid(alpha=0.3)
    save_figure(fig, path)
