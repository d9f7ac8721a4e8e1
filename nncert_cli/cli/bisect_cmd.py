"""`nncert bisect`: the largest certified attack level per limit, for each method."""

from __future__ import annotations

from pathlib import Path

import click
from rich.table import Table

from nncert_cli import api
from nncert_cli.certificates.methods import parse_methods
from nncert_cli.cli.app import (
    CERTIFY_PLANT_HELP,
    LimitsType,
    Stopwatch,
    emit,
    output_options,
    plant_option,
    resolve_spec,
    spec_argument,
    status,
    stdout,
)
from nncert_cli.cli.render import fmt, fmt_against, titled_table
from nncert_cli.levels.per_limit import ALL_METHODS, BREAKING_METHODS, CERTIFY_METHODS, MC_STEPS


class MethodsType(click.ParamType):
    name = "methods"

    def convert(self, value, param, ctx):
        if isinstance(value, list):
            return value
        try:
            return parse_methods(str(value), ALL_METHODS)
        except ValueError as exc:
            self.fail(str(exc), param, ctx)


@click.command(name="bisect")
@spec_argument
@click.option(
    "--xlim",
    type=LimitsType(),
    default=None,
    help="Limit(s) on the watched component: 50, 10,20,50 or 10:100:10 (spec units); default the spec's own "
    "(an interval or a combination limit as written).",
)
@click.option(
    "--method",
    "methods",
    type=MethodsType(),
    default="alg1,lemma1",
    show_default=True,
    help=f"Comma-separated: certifiers {', '.join(CERTIFY_METHODS)}; breakers {', '.join(BREAKING_METHODS)}.",
)
@click.option(
    "--tol",
    type=click.FloatRange(min=0, max=1, min_open=True, max_open=True),
    default=1e-3,
    show_default=True,
    help="Relative tolerance of the bisection.",
)
@click.option(
    "--tune-k", is_flag=True, help="Search the linear part K per limit for alg1/support (slow; default: the fast rule)."
)
@click.option(
    "--mc-steps",
    type=click.IntRange(min=1),
    default=MC_STEPS,
    show_default=True,
    help="Monte Carlo steps per level tried (method montecarlo).",
)
@plant_option(help=CERTIFY_PLANT_HELP + " Attacks then run on it too.")
@output_options
@click.option(
    "--plot", type=click.Path(dir_okay=False, path_type=Path), default=None, help="Write the figure (PNG/PDF/SVG)."
)
def command(spec, xlim, methods, tol, tune_k, mc_steps, plant, as_json, output, plot):
    """For each limit, the largest attack level w* each method certifies (Figure 3a)."""
    spec = resolve_spec(spec)
    names = methods
    clock = Stopwatch()
    with status("bisect", total=(len(xlim) if xlim else 1) * len(names)) as bar:
        seen = set()

        def progress(name, x_lim, w):
            if (name.split(" ")[0], x_lim) not in seen:
                if seen:
                    bar.update(advance=1)
                seen.add((name.split(" ")[0], x_lim))
            level = "" if w is None else f" at w = {fmt(w)}"
            bar.update(f"{name}, limit {fmt(x_lim) if x_lim is not None else 'as in the spec'}{level}")

        doc = api.bisect(
            spec, xlim, methods=names, tol=tol, tune_k=tune_k, mc_steps=mc_steps, plant=plant, progress=progress
        ).to_dict()
    if plot is not None:
        bisect_plot(doc, names, spec, plot)

    def render():
        stdout.print(bisect_table(doc, names))
        for r in doc["results"]:
            if "binds" in r:  # far from what the attacks need: say what stops the certificates
                stdout.print(f"limit {fmt(r['x_lim'])}: gap {r['gap_ratio']:.3g}: {r['binds']['advice']}")
        stdout.print(
            f"units: {spec.unit if spec.uniform_units else f'limit in {spec.watch_unit}, level in {spec.level_name}'}; "
            f"relative tolerance {tol:g}"
            + (
                "; -: not certified even at w = 0"
                if any(r["methods"][n].get("w_star", 0) is None for r in doc["results"] for n in names)
                else ""
            )
            + "\n"
            f"[dim]{len(doc['results'])} limit(s) x {len(names)} method(s) in {clock.seconds:.2f} s[/]"
        )

    emit(doc, as_json=as_json, output=output, render=render)


def bisect_plot(doc: dict, names: list[str], spec, path: Path) -> None:
    from nncert_cli.cli.plot import level_plot

    curves = {}
    for n in names:
        key = "w_break" if n in BREAKING_METHODS else "w_star"
        pts = [
            (r["x_lim"], r["methods"][n][key])
            for r in doc["results"]
            if r["methods"][n][key] is not None and r["x_lim"] is not None
        ]
        curves[n] = ([p[0] for p in pts], [p[1] for p in pts])
    level_plot(
        curves,
        path,
        xlabel=f"limit on {spec.watch_label()} ({spec.watch_unit})",
        ylabel=f"attack level w_inf ({spec.level_name})",
        title=f"{spec.name}: certified (solid) and broken (dashed) attack levels"
        if any(n in BREAKING_METHODS for n in names)
        else f"{spec.name}: certified attack levels",
        unsafe=set(BREAKING_METHODS),
    )


def bisect_table(doc: dict, names: list[str]) -> Table:
    table = titled_table(f"{doc['spec']}: w* per limit on {doc['watch']}")
    table.add_column("limit", justify="right")
    for name in names:
        table.add_column(f"{name} {'breaks' if name in BREAKING_METHODS else 'w*'}", justify="right")
    if any("gap_ratio" in r for r in doc["results"]):
        table.add_column("gap", justify="right")
    for r in doc["results"]:
        cells = [fmt(r["methods"][n]["w_break" if n in BREAKING_METHODS else "w_star"]) for n in names]
        if "gap_ratio" in r:  # below 1 would mean an unsound certificate: the digits that say so
            cells.append(fmt_against(r["gap_ratio"], 1.0))
        table.add_row(fmt(r["x_lim"]) if r["x_lim"] is not None else "the spec's", *cells)
    return table
