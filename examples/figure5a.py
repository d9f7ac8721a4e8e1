"""Figure 5a: certified attack level against the limit, for models learned from N episodes of the
nonlinear cart-pole (Appendix B: least squares + 100 bootstrap resamples -> Gamma) and for the
true linearised model without uncertainty. The paper's claim: at N = 100 the learned-model
curve is close to the true-model one.

    python examples/figure5a.py [SPEC] [--episodes 10,30,100,300] [--xlim 10:100:10] [--seeds 5]
                                [--out docs/figures/figure5a.png]

SPEC (default: the shipped cart-pole spec) is the true model and the template of the learned
specs (limits, attack, policy). With --seeds S each N is learned S times (seeds 0..S-1) and the
table and figure show the mean certified level (the table also the min and max).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.cli.plot import level_plot
from nncert_cli.learn import cartpole_episodes, learn_model, learned_spec_dict
from nncert_cli.levels.bisection import largest_certified, parse_levels
from nncert_cli.loop.setup import prepare
from nncert_cli.spec.loader import Spec, default_spec_path, load_spec, spec_from_dict

# The figures of docs/, wherever the script is run from.
FIGURES = Path(__file__).resolve().parent.parent / "docs" / "figures"


def certified_levels(spec: Spec, limits: list[float], rel_tol: float) -> list[float]:
    setup = prepare(spec.problem)  # the equilibrium and K_d do not depend on the limit or w
    return [
        largest_certified(
            lambda w: algorithm1(spec.with_limit(x).with_w(w).problem, setup=setup), rel_tol=rel_tol
        ).w_star
        for x in limits
    ]


def learned_spec(template: Path, episodes: int, seed: int) -> tuple[Spec, float]:
    model = learn_model(cartpole_episodes(episodes, seed=seed), seed=seed)
    out_dir = Path(tempfile.gettempdir())  # where the spec would be written; only the policy path uses it
    spec = spec_from_dict(learned_spec_dict(model, out_dir, template), base_dir=out_dir)
    return spec, float(model.Gamma.max())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("spec", nargs="?", default=str(default_spec_path()))
    parser.add_argument("--episodes", default="10,30,100,300", help="N of the learned models")
    parser.add_argument("--xlim", default="10:100:10")
    parser.add_argument("--seeds", type=int, default=5, help="learned models per N (seeds 0..S-1), averaged")
    parser.add_argument("--tol", type=float, default=1e-3)
    parser.add_argument("--out", default=str(FIGURES / "figure5a.png"))
    args = parser.parse_args()
    started = time.perf_counter()
    template = Path(args.spec)
    true_spec = load_spec(template)
    limits = parse_levels(args.xlim)
    rows: dict[str, tuple[list[float], list[float], list[float]]] = {}
    for N in (int(v) for v in parse_levels(args.episodes)):
        runs, gammas = [], []
        for seed in range(args.seeds):
            spec, gamma = learned_spec(template, N, seed)
            runs.append(certified_levels(spec, limits, args.tol))
            gammas.append(gamma)
        runs = np.array(runs)
        rows[f"learned N = {N} (max Gamma {np.mean(gammas):.1e})"] = (runs.mean(0), runs.min(0), runs.max(0))
    true_levels = certified_levels(true_spec, limits, args.tol)
    rows["true linearised model"] = (true_levels, true_levels, true_levels)

    width = max(len(k) for k in rows)
    print(f"certified w* (Algorithm 1, {true_spec.unit}) against the limit on {true_spec.watch_label()}")
    print(f"{'model':>{width}s} " + " ".join(f"{x:>7g}" for x in limits) + "   ratio to true (mean)")
    for label, (mean, lo, hi) in rows.items():
        ratio = np.divide(mean, true_levels, out=np.full(len(limits), np.nan), where=np.array(true_levels) > 0)
        print(f"{label:>{width}s} " + " ".join(f"{v:7.3f}" for v in mean) + f"   {np.nanmean(ratio):.2f}")
        if args.seeds > 1 and label != "true linearised model":
            print(f"{'min..max':>{width}s} " + " ".join(f"{a:7.2f}" for a in lo))
            print(f"{'':>{width}s} " + " ".join(f"{b:7.2f}" for b in hi))
    curves = {label: (limits, list(mean)) for label, (mean, _, _) in rows.items()}  # default colour cycle
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    level_plot(
        curves,
        Path(args.out),
        xlabel=f"limit on {true_spec.watch_label()} ({true_spec.unit})",
        ylabel=f"certified attack level ({true_spec.unit})",
        title=f"Algorithm 1 on learned models (Fig. 5a), mean of {args.seeds} seed(s)",
    )
    print(f"wrote {args.out} in {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
