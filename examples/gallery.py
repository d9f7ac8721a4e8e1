"""Regenerate docs/gallery.md: every gallery system certified, attacked and timed.

    python examples/gallery.py [--only acc,lane-keeping] [--tol 0.01] [--budget 900] [--jobs 2]

For each spec of GALLERY found in specs/ (at its own limit on the watched component): the
largest level each certifier proves (alg1, support, lemma1; bisection to --tol), the smallest
level the strongest attack (`best`) and the paper's sign attack break, their gap_ratio, the time
each took, and one figure (docs/figures/gallery-<name>.png): the watched signal under the
strongest attack at the best certified level, against the certified bound and the limit.
Each certifier's search has a time budget (--budget); --jobs runs systems side by side.
"""

from __future__ import annotations

import argparse
import multiprocessing
import platform
import time
from pathlib import Path

import numpy as np

from nncert_cli.attacks.search import AttackSettings, attack, make_probe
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
    ("double-integrator.yaml", "the double integrator of the closed-loop reachability literature"),
    ("quadrotor*.yaml", "the 6-state quadrotor of the same literature, 3 outputs"),
    ("acc.yaml", "LQR clone (32-32 ReLU), saturated at +-3 m/s^2; continuous-time, noise channel, initial set"),
    (
        "lane-keeping.yaml",
        "LQR clone (24-24 ReLU); matrices from a .mat file, continuous-time, own simulator, initial set",
    ),
    (
        "acc-following.yaml",
        "acc's loop in absolute coordinates (gap, speed), the lead's speed as plant.offset; an interval limit "
        "37 m <= D <= 45 m, not symmetric about D* = 40 m",
    ),
    (
        "acc-safe-gap.yaml",
        "the same loop with a limit on a combination of the states, the safe distance D - 1.4 v >= 10",
    ),
    (
        "double-integrator-gravity.yaml",
        "the double integrator on a slope: a constant push as plant.offset, held by the same LQR clone off the origin",
    ),
    ("dc-motor-ppo.yaml", "SB3 PPO as a new user trains it (default Tanh 64-64), the action clipped at +-12 V"),
    (
        "arch-acc.yaml",
        "ARCH-COMP's adaptive cruise control: the benchmark's 5x20 ReLU controller from its public MATLAB ONNX "
        "file, the two cars' dynamics linearised behind a 20 m/s lead, the safe distance D >= 10 + 1.4 v_ego",
    ),
    (
        "arch-docking.yaml",
        "ARCH-COMP's spacecraft docking: the benchmark's tanh 256-256 network from its public ONNX file, the "
        "Clohessy-Wiltshire dynamics (linear); the network does not stabilise its rest point",
    ),
)
# The sound certifiers, in this order, with any further ones registered in nncert_cli.certificates.methods.
CERTIFIERS = tuple(dict.fromkeys(("alg1", "support", "lemma1", *(n for n in METHODS if n != "lemma1-sampled"))))
ATTACKS = {"attack": "best", "attack-sign": "sign"}


class _OutOfTime(Exception):
    """The search of one certifier ran past its time budget."""


def run_system(spec: Spec, tol: float, budget: float = float("inf")) -> dict:
    """One gallery row: certified and breaking levels (spec units) with their timings (s).

    Each certifier's search starts at the best level an earlier one certified (fewer bracketing
    steps) and stops after `budget` seconds: the largest level certified by then is still proved
    (a lower bound of that certifier's w*) and the row marks it ">=".
    """
    setup = prepare(spec.problem)
    methods, seconds = {}, {}
    w_spec = spec.w_inf if spec.w_inf > 0 else 1.0
    best_w = 0.0
    for name in CERTIFIERS:
        w_start = best_w if best_w > 0 else w_spec
        started = time.perf_counter()
        best: dict = {"w": 0.0, "certificate": None}

        def certify_at(w: float, name: str = name, started: float = started, best: dict = best):
            if time.perf_counter() - started > budget:
                raise _OutOfTime
            cert = METHODS[name](spec.with_w(w).problem, setup)
            if cert.claims and w >= best["w"]:
                best.update(w=w, certificate=cert)
            return cert

        try:
            found = largest_certified(certify_at, w_start=w_start, rel_tol=tol)
            reason = found.failure.reason if found.failure is not None else "certified up to the end of the search"
            methods[name] = {"w_star": found.w_star, "reason": reason, "certificate": found.certificate}
        except _OutOfTime:
            reason = f"search stopped at its time budget ({budget:g} s); the level shown is certified, w* may be larger"
            methods[name] = {"w_star": best["w"], "reason": reason, "certificate": best["certificate"], "partial": True}
        seconds[name] = time.perf_counter() - started
        best_w = max(best_w, methods[name]["w_star"])
    for name, how in ATTACKS.items():
        started = time.perf_counter()
        found = smallest_breaking_level(spec, method=how, rel_tol=tol)
        seconds[name] = time.perf_counter() - started
        methods[name] = {"w_break": found.w_break}
    return {"methods": methods, "seconds": seconds, **gap_summary(methods)}


def figure(spec: Spec, row: dict, path: Path) -> None:
    """The watched signal under the strongest attack at the best certified level, against the
    certified bound and the limit (each side of an interval or combination limit, each side
    attacked on its own); time in seconds for a continuous-time spec."""
    best = max(CERTIFIERS, key=lambda n: row["methods"][n]["w_star"])
    cert = row["methods"][best]["certificate"]
    if cert is None or row["methods"][best]["w_star"] <= 0:
        return
    signal, index = spec.watch
    at = spec.with_w(row["methods"][best]["w_star"])
    limits = spec.problem.limits
    sided = signal == "z" or not limits.symmetric(signal)[index]
    unit = spec.unit_of(signal, index)
    dt = spec.continuous["dt"] if spec.continuous is not None else None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    settings = AttackSettings(pgd_steps=20)
    for side in (1, -1) if sided else (0,):
        target = (signal, index, side) if side else spec.watch
        res = attack(at.problem, target, "best", T=600, settings=settings)
        if signal == "z":
            z = make_probe(at.problem, target).values(res.trajectory)[0]
        else:
            z = res.trajectory.signal(signal)[0, :, index] / unit
        t = np.arange(z.size) * (dt or 1.0)
        name = "strongest attack" + {1: " (up)", -1: " (down)", 0: ""}[side]
        ax.plot(t, z, lw=0.8, color="tab:red" if side >= 0 else "tab:purple", label=name)
    if sided:
        lo, hi = (v[index] for v in cert.sides[signal])
        bounds = (hi / unit, lo / unit)
        if signal == "z":
            lim = (limits.z[index].hi, limits.z[index].lo)
        else:
            lim = (limits.upper(signal)[index] / unit, limits.lower(signal)[index] / unit)
    else:
        b = getattr(cert, f"{signal}_bar")[index] / unit
        lim_v = float(limits.upper(signal)[index]) / unit
        bounds, lim = (b, -b), (lim_v, -lim_v)
    for k in range(2):
        ax.axhline(bounds[k], color="tab:green", lw=1.0, label=f"certified bound ({best})" if k == 0 else None)
        if np.isfinite(lim[k]):
            first = k == 0 or not np.isfinite(lim[0])
            ax.axhline(lim[k], color="k", ls="--", lw=0.8, label="limit" if first else None)
    ax.set_xlabel("time (s)" if dt else "step t")
    ax.set_ylabel(f"{spec.watch_label()} ({spec.watch_unit})")
    ax.set_title(f"{spec.name}: level {row['methods'][best]['w_star']:.3g} ({spec.level_name})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    save_figure(fig, path)


def limit_text(spec: Spec) -> str:
    """The watched component's limit as the table shows it: 'theta <= 50 0.014 deg',
    '37 <= D <= 45 m', 'D - 1.4 v >= 10'."""
    signal, index = spec.watch
    limits = spec.problem.limits
    if signal == "z":
        comb = limits.z[index]
        coefficients = [*(comb.row * spec.scales("x"))]
        names = [*spec.state_names]
        if comb.over_u:
            coefficients += [*(comb.u_row * spec.scales("u"))]
            names += [f"u[{i}]" for i in range(spec.plant.m)]
        terms = " ".join(
            f"{'-' if c < 0 else '+'} {'' if abs(c) == 1 else f'{abs(c):g} '}{n}"
            for c, n in zip(coefficients, names)
            if c
        ).removeprefix("+ ")
        sides = [
            f"{comb.lo:g} <=" if np.isfinite(comb.lo) else "",
            terms,
            f"<= {comb.hi:g}" if np.isfinite(comb.hi) else "",
        ]
        return " ".join(p for p in sides if p)
    unit = spec.unit_of(signal, index)
    hi, lo = float(limits.upper(signal)[index]) / unit, float(limits.lower(signal)[index]) / unit
    if lo == -hi:
        return f"{spec.watch_label()} <= {hi:g} {spec.watch_unit}"
    parts = [f"{lo:g} <=" if np.isfinite(lo) else "", spec.watch_label(), f"<= {hi:g}" if np.isfinite(hi) else ""]
    return " ".join(p for p in parts if p) + f" {spec.watch_unit}"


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


def cell(method: dict) -> str:
    """A certified level; '>=' where the search stopped at its time budget."""
    if "initial set" in method["reason"]:
        return "n/a"
    if method.get("partial"):
        return f">= {fmt(method['w_star'])}" if method["w_star"] > 0 else "- (budget)"
    return fmt(method["w_star"])


def system_entry(path: Path, what: str, tol: float, budget: float) -> tuple[str, str]:
    """The table row and the section of one gallery system (its figure saved on the way)."""
    file = path.name
    spec = load_spec(path)
    row = run_system(spec, tol, budget)
    fig_path = ROOT / "docs" / "figures" / f"gallery-{path.stem}.png"
    figure(spec, row, fig_path)
    m, s = row["methods"], row["seconds"]
    line = (
        f"| [{spec.name}](#{spec.name}) | {limit_text(spec)} "
        f"| {spec.level_name} | "
        + " | ".join(cell(m[n]) for n in CERTIFIERS)
        + " | "
        + " | ".join(fmt(m[n]["w_break"]) for n in ATTACKS)
        + f" | {fmt(row.get('gap_ratio'))} | "
        + " / ".join(f"{s[n]:.1f}" for n in (*CERTIFIERS, *ATTACKS))
        + " |"
    )
    reasons = "; ".join(f"{n}: {m[n]['reason']}" for n in CERTIFIERS)
    section = (
        f"### {spec.name}\n\n`specs/{file}`: {what}.\n{system_line(spec)}.\n\n"
        f"What stops each certifier just above its level: {reasons}.\n\n"
        f"![{spec.name}](figures/{fig_path.name})\n"
    )
    print(f"{spec.name}: done in {sum(s.values()):.1f} s", flush=True)
    return line, section


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default=None, help="comma-separated spec names (file stems)")
    parser.add_argument("--tol", type=float, default=1e-2)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "gallery.md")
    parser.add_argument("--budget", type=float, default=900.0, help="seconds per certifier's search (default 900)")
    parser.add_argument("--jobs", type=int, default=1, help="systems run side by side, one process each")
    args = parser.parse_args()
    only = None if args.only is None else {s.strip() for s in args.only.split(",")}
    total = time.perf_counter()
    found = [(path, what) for pattern, what in GALLERY for path in sorted((ROOT / "specs").glob(pattern))]
    missing = [p for p, _ in GALLERY if not any((ROOT / "specs").glob(p))]
    todo = [(path, what, args.tol, args.budget) for path, what in found if only is None or path.stem in only]
    if args.jobs > 1:
        with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
            entries = pool.starmap(system_entry, todo)
    else:
        entries = [system_entry(*job) for job in todo]
    rows = [row for row, _ in entries]
    sections = [section for _, section in entries]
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
        f"{args.tol:g}, at most {args.budget:g} s per certifier's search (a level marked >= is certified, the search "
        "stopped there); timings one process per system, each on one BLAS thread "
        f"({platform.machine()}, {args.jobs} side by side).\n\n"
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
