"""Regenerate docs/gallery.md: every gallery system certified, attacked and timed.

    python examples/gallery.py [--only acc,lane-keeping] [--tol 0.01] [--out docs/gallery.md]

For each spec of GALLERY found in specs/ (at its own limit on the watched component): the
largest level each certifier proves (alg1, support, lemma1; bisection to --tol), the smallest
level the strongest attack (`best`) and the paper's sign attack break, their gap_ratio, the time
each took, and one figure (docs/figures/gallery-<name>.png): the watched signal under the
strongest attack at the best certified level, against the certified bound and the limit.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np

from nncert_cli.attacks.search import AttackSettings, attack
from nncert_cli.certificates.methods import METHODS
from nncert_cli.cli.plot import pyplot, save_figure
from nncert_cli.levels.bisection import gap_summary, largest_certified
from nncert_cli.levels.breaking import smallest_breaking_level
from nncert_cli.loop.initial import active
from nncert_cli.loop.setup import prepare
from nncert_cli.spec.loader import Spec, load_spec

ROOT = Path(__file__).resolve().parent.parent
# (spec files in specs/ (a glob), what they show). Patterns with no file are listed as missing.
GALLERY = (
    ("cartpole.yaml", "PPO policy (16-16 ReLU), saturated force; the paper's case study"),
    ("double-integrator*.yaml", "the double integrator of the closed-loop reachability literature"),
    ("quadrotor*.yaml", "the 6-state quadrotor of the same literature, 3 outputs"),
    ("acc.yaml", "LQR clone (32-32 ReLU), saturated at +-3 m/s^2; continuous-time, noise channel, initial set"),
    (
        "lane-keeping.yaml",
        "LQR clone (24-24 ReLU); matrices from a .mat file, continuous-time, own simulator, initial set",
    ),
    ("dc-motor-ppo.yaml", "SB3 PPO as a new user trains it (default Tanh 64-64), the action clipped at +-12 V"),
)
# The sound certifiers, in this order, with any further ones registered in nncert_cli.certificates.methods.
CERTIFIERS = tuple(dict.fromkeys(("alg1", "support", "lemma1", *(n for n in METHODS if n != "lemma1-sampled"))))
ATTACKS = {"attack": "best", "attack-sign": "sign"}


def run_system(spec: Spec, tol: float) -> dict:
    """One gallery row: certified and breaking levels (spec units) with their timings (s)."""
    setup = prepare(spec.problem)
    methods, seconds = {}, {}
    w_start = spec.w_inf if spec.w_inf > 0 else 1.0
    for name in CERTIFIERS:
        started = time.perf_counter()
        found = largest_certified(lambda w: METHODS[name](spec.with_w(w).problem, setup), w_start=w_start, rel_tol=tol)
        seconds[name] = time.perf_counter() - started
        reason = found.failure.reason if found.failure is not None else "certified up to the end of the search"
        methods[name] = {"w_star": found.w_star, "reason": reason, "certificate": found.certificate}
    for name, how in ATTACKS.items():
        started = time.perf_counter()
        found = smallest_breaking_level(spec, method=how, rel_tol=tol)
        seconds[name] = time.perf_counter() - started
        methods[name] = {"w_break": found.w_break}
    return {"methods": methods, "seconds": seconds, **gap_summary(methods)}


def figure(spec: Spec, row: dict, path: Path) -> None:
    """The watched signal under the strongest attack at the best certified level."""
    best = max(CERTIFIERS, key=lambda n: row["methods"][n]["w_star"])
    cert = row["methods"][best]["certificate"]
    if cert is None or row["methods"][best]["w_star"] <= 0:
        return
    signal, index = spec.watch
    at = spec.with_w(row["methods"][best]["w_star"])
    res = attack(at.problem, spec.watch, "best", T=600, settings=AttackSettings(pgd_steps=20))
    unit = spec.unit_of(signal, index)
    z = res.trajectory.signal(signal)[0, :, index] / unit
    bound = getattr(cert, f"{signal}_bar")[index] / unit
    limit = float(getattr(spec.problem.limits, signal)[index]) / unit
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    ax.plot(np.arange(z.size), z, lw=0.8, color="tab:red", label="strongest attack")
    for sgn in (1, -1):
        ax.axhline(sgn * bound, color="tab:green", lw=1.0, label=f"certified bound ({best})" if sgn > 0 else None)
        if np.isfinite(limit):
            ax.axhline(sgn * limit, color="k", ls="--", lw=0.8, label="limit" if sgn > 0 else None)
    ax.set_xlabel("step t")
    ax.set_ylabel(f"{spec.watch_label()} ({spec.watch_unit})")
    ax.set_title(f"{spec.name}: level {row['methods'][best]['w_star']:.3g} {spec.level_name}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    save_figure(fig, path)


def fmt(v) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{v:.3g}"


def system_line(spec: Spec) -> str:
    p = spec.plant
    feats = []
    if spec.continuous is not None:
        feats.append(f"continuous-time, dt = {spec.continuous['dt']:g} s")
    if active(spec.problem.initial):
        feats.append("initial set")
    if spec.noise_channels:
        feats.append(f"noise on w{list(spec.noise_channels)}")
    if spec.simulator:
        feats.append(f"simulator {Path(spec.simulator).name if ':' in spec.simulator else spec.simulator}")
    extra = f"; {', '.join(feats)}" if feats else ""
    return f"n = {p.n} states, m = {p.m} controls, p = {p.p} measurements, q = {p.q} attack channels{extra}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default=None, help="comma-separated spec names (file stems)")
    parser.add_argument("--tol", type=float, default=1e-2)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "gallery.md")
    args = parser.parse_args()
    only = None if args.only is None else {s.strip() for s in args.only.split(",")}
    rows, sections = [], []
    total = time.perf_counter()
    found = [(path, what) for pattern, what in GALLERY for path in sorted((ROOT / "specs").glob(pattern))]
    missing = [p for p, _ in GALLERY if not any((ROOT / "specs").glob(p))]
    for path, what in found:
        file = path.name
        if only is not None and path.stem not in only:
            continue
        spec = load_spec(path)
        row = run_system(spec, args.tol)
        fig_path = ROOT / "docs" / "figures" / f"gallery-{path.stem}.png"
        figure(spec, row, fig_path)
        signal, index = spec.watch
        limit = float(getattr(spec.problem.limits, signal)[index]) / spec.unit_of(signal, index)
        m, s = row["methods"], row["seconds"]
        rows.append(
            f"| [{spec.name}](#{spec.name}) | {spec.watch_label()} <= {limit:g} {spec.watch_unit} "
            f"| {spec.level_name} | "
            + " | ".join("n/a" if "initial set" in m[n]["reason"] else fmt(m[n]["w_star"]) for n in CERTIFIERS)
            + " | "
            + " | ".join(fmt(m[n]["w_break"]) for n in ATTACKS)
            + f" | {fmt(row.get('gap_ratio'))} | "
            + " / ".join(f"{s[n]:.1f}" for n in (*CERTIFIERS, *ATTACKS))
            + " |"
        )
        reasons = "; ".join(f"{n}: {m[n]['reason']}" for n in CERTIFIERS)
        sections.append(
            f"### {spec.name}\n\n`specs/{file}`: {what}.\n{system_line(spec)}.\n\n"
            f"What stops each certifier just above its level: {reasons}.\n\n"
            f"![{spec.name}](figures/{fig_path.name})\n"
        )
        print(f"{spec.name}: done in {sum(s.values()):.1f} s", flush=True)
    header = (
        "| system | limit | level in | " + " | ".join(CERTIFIERS) + " | best attack breaks | sign attack breaks | "
        f"gap_ratio | seconds ({' / '.join(CERTIFIERS)} / best / sign) |\n" + "| --- " * (len(CERTIFIERS) + 7) + "|"
    )
    note = f"\n\nNot in this run (spec not found): {', '.join(missing)}." if missing else ""
    text = (
        "# Gallery\n\n"
        "Closed loops to start from: each spec in `specs/` with its training script in `examples/<system>/`\n"
        "and its shipped policy. Per system, at the spec's limit on its watched component: the largest\n"
        "attack level each certifier proves, the smallest level the strongest attack (`best`) and the\n"
        "paper's sign attack break, and `gap_ratio` = smallest breaking / best certified level (1 settles\n"
        "the question). Levels are in each spec's attack unit; a level 0 means that not even w = 0\n"
        "certifies, n/a that the method does not apply (lemma1 takes no initial set). "
        "Bisection to a relative tolerance of "
        f"{args.tol:g}; timings on one core ({platform.machine()}, one BLAS thread).\n\n"
        "Regenerate with `python examples/gallery.py` (about "
        f"{(time.perf_counter() - total) / 60:.0f} minutes).\n\n"
        + header
        + "\n"
        + "\n".join(rows)
        + note
        + "\n\n## Systems\n\n"
        + "\n".join(sections)
    )
    if only is None:
        args.out.write_text(text, encoding="utf-8")
        print(f"wrote {args.out}")
    else:
        print(text)


if __name__ == "__main__":
    main()
