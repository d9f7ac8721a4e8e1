"""`nncert bisect`: the largest certified attack level per limit, for each method."""

from __future__ import annotations

import time
from pathlib import Path

import click
from rich.progress import Progress
from rich.table import Table

from nncert_cli.bisect import gap_summary, largest_certified, parse_levels
from nncert_cli.breaking import smallest_breaking_level
from nncert_cli.certify import algorithm1, prepare
from nncert_cli.cli.main import emit_json, main, resolve_spec, spec_argument, stderr
from nncert_cli.cli.render import fmt
from nncert_cli.errors import NNCertError
from nncert_cli.ksearch import tune_k
from nncert_cli.methods import METHODS, parse_methods
from nncert_cli.report import named_reason, schema, units
from nncert_cli.support import support_certificate
from nncert_cli.tight import tight_certificate

CERTIFY_METHODS = tuple(METHODS)
# Breaking methods: the smallest level an attack (or random search) finds that breaks the limit.
BREAKING_METHODS = {"attack": "best", "attack-sign": "sign", "montecarlo": "montecarlo"}
ALL_METHODS = CERTIFY_METHODS + tuple(BREAKING_METHODS)


@main.command()
@spec_argument
@click.option(
    "--xlim", required=True, help="Limit(s) on the watched component: 50, 10,20,50 or 10:100:10 (spec units)."
)
@click.option(
    "--method",
    "methods",
    default="alg1,lemma1",
    show_default=True,
    help=f"Comma-separated: certifiers {', '.join(CERTIFY_METHODS)}; breakers {', '.join(BREAKING_METHODS)}.",
)
@click.option("--tol", type=float, default=1e-3, show_default=True, help="Relative tolerance of the bisection.")
@click.option(
    "--tune-k", is_flag=True, help="Search the linear part K per limit for alg1/support (slow; default: the fast rule)."
)
@click.option(
    "--mc-steps",
    type=click.IntRange(min=1),
    default=200_000,
    show_default=True,
    help="Monte Carlo steps per level tried (method montecarlo).",
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout.")
@click.option(
    "--plot", type=click.Path(dir_okay=False, path_type=Path), default=None, help="Write the figure (PNG/PDF/SVG)."
)
def bisect(spec, xlim, methods, tol, tune_k, mc_steps, as_json, plot):
    """For each limit, the largest attack level w* each method certifies (Figure 3a)."""
    spec = resolve_spec(spec)
    try:
        limits = parse_levels(xlim)
    except ValueError as exc:
        raise NNCertError(f"--xlim: {exc}") from None
    try:
        names = parse_methods(methods, ALL_METHODS)
    except ValueError as exc:
        raise NNCertError(f"--method: {exc}") from None
    if not (0 < tol < 1):
        raise NNCertError(f"--tol: expected a number in (0, 1), got {tol:g}")
    setup = prepare(spec.problem)
    results, started = [], time.perf_counter()
    with Progress(console=stderr, transient=True, disable=not stderr.is_terminal) as progress:
        task = progress.add_task("bisect", total=len(limits) * len(names))
        for x_lim in limits:
            limited = spec.with_limit(x_lim)
            entry = {"x_lim": x_lim, "methods": {}}
            for name in names:
                if name in BREAKING_METHODS:
                    entry["methods"][name] = breaking_entry(name, limited, x_lim, tol, mc_steps)
                elif tune_k and name in TUNABLE:
                    entry["methods"][name] = tuned_entry(name, limited, setup, tol)
                else:
                    fn = METHODS[name]
                    found = largest_certified(lambda w: fn(limited.with_w(w).problem, setup), rel_tol=tol)
                    entry["methods"][name] = method_entry(found, limited)
                progress.advance(task)
            entry.update(gap_summary(entry["methods"]))
            results.append(entry)
    elapsed = time.perf_counter() - started
    doc = {
        "schema": schema("bisect"),
        "spec": spec.name,
        "watch": spec.watch_label(),
        "units": units(spec),
        "rel_tol": tol,
        "results": results,
    }
    if plot is not None:
        from nncert_cli.plot import level_plot

        curves = {}
        for n in names:
            key = "w_break" if n in BREAKING_METHODS else "w_star"
            pts = [(r["x_lim"], r["methods"][n][key]) for r in results if r["methods"][n][key] is not None]
            curves[n] = ([p[0] for p in pts], [p[1] for p in pts])
        level_plot(
            curves,
            plot,
            xlabel=f"limit on {spec.watch_label()} ({spec.watch_unit})",
            ylabel=f"attack level w_inf ({spec.level_name})",
            title=f"{spec.name}: certified (solid) and broken (dashed) attack levels"
            if any(n in BREAKING_METHODS for n in names)
            else f"{spec.name}: certified attack levels",
            unsafe=set(BREAKING_METHODS),
        )
    if as_json:
        emit_json(doc)
    else:
        stderr.print(bisect_table(doc, names))
    stderr.print(
        f"units: {spec.unit if spec.uniform_units else f'limit in {spec.watch_unit}, level in {spec.level_name}'}; "
        f"relative tolerance {tol:g}\n"
        f"[dim]{len(limits)} limit(s) x {len(names)} method(s) in {elapsed:.2f} s[/]"
    )


TUNABLE = {
    "alg1": lambda problem, setup, K: algorithm1(problem, K=K, setup=setup),
    "support": lambda problem, setup, K: support_certificate(problem, K=K, setup=setup),
    "tight": lambda problem, setup, K: tight_certificate(problem, K=K, setup=setup),
}


def tuned_entry(name: str, spec, setup, tol: float) -> dict:
    """w* at the K found by the search, re-bisected to the requested tolerance."""
    fn = TUNABLE[name]
    search = tune_k(lambda K, w: fn(spec.with_w(w).problem, setup, K), spec.plant, setup.K_d)
    found = largest_certified(lambda w: fn(spec.with_w(w).problem, setup, search.K), rel_tol=tol)
    entry = method_entry(found, spec)
    entry.update(
        {
            "K": search.K,
            "w_star_default_K": search.w_start,
            "tune_evaluations": search.evaluations,
            "tune_seconds": round(search.seconds, 1),
        }
    )
    return entry


def breaking_entry(name: str, spec, x_lim: float, tol: float, mc_steps: int) -> dict:
    """The smallest level found to break the limit on the watched component."""
    method = BREAKING_METHODS[name]
    # Monte Carlo maxima are noisy in w: a percent is as fine as its bisection can honestly go.
    rel_tol = max(tol, 1e-2) if method == "montecarlo" else tol
    found = smallest_breaking_level(spec, x_lim, method=method, rel_tol=rel_tol, mc_steps=mc_steps)
    return {"w_break": found.w_break, "w_hold": found.w_hold, "evaluations": found.evaluations, "attack": method}


def method_entry(found, spec) -> dict:
    entry = {"w_star": found.w_star, "w_fail": found.w_fail, "evaluations": found.evaluations}
    if found.failure is not None:
        entry["reason_at_w_fail"] = named_reason(found.failure.reason, spec)
    cert = found.certificate
    if cert is not None:
        signal, index = spec.watch
        entry["bound_at_w_star"] = getattr(cert, f"{signal}_bar")[index] / spec.unit_of(signal, index)
        entry["iterations"] = cert.iterations
        for key in ("gamma_kind", "sound", "gamma_pi"):
            if key in cert.extras:
                entry[key] = cert.extras[key]
    return entry


def bisect_table(doc: dict, names: list[str]) -> Table:
    table = Table(
        title=f"{doc['spec']}: w* per limit on {doc['watch']}", title_justify="left"
    )
    table.add_column("limit", justify="right")
    for name in names:
        table.add_column(f"{name} {'breaks' if name in BREAKING_METHODS else 'w*'}", justify="right")
    if any("gap_ratio" in r for r in doc["results"]):
        table.add_column("gap", justify="right")
    for r in doc["results"]:
        cells = [fmt(r["methods"][n]["w_break" if n in BREAKING_METHODS else "w_star"]) for n in names]
        if "gap_ratio" in r:
            cells.append(fmt(r["gap_ratio"]))
        table.add_row(fmt(r["x_lim"]), *cells)
    return table
