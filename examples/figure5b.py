"""Figure 5b: certified attack level against the limit, for the shipped policy with and without
output quantisation (a discontinuous, non-Lipschitz policy: Lemma 1 refuses it, Algorithm 1 and
the support-function certificate do not).

    python examples/figure5b.py [--steps 0.05,0.1,0.2] [--xlim 10:100:10] [--out docs/figures/figure5b.png]
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from nncert_cli.certificates.methods import METHODS
from nncert_cli.cli.plot import level_plot
from nncert_cli.levels.bisection import largest_certified, parse_levels
from nncert_cli.loop.setup import prepare
from nncert_cli.policy.network import Quantiser
from nncert_cli.spec.loader import default_spec_path, load_spec

# The figures of docs/, wherever the script is run from.
FIGURES = Path(__file__).resolve().parent.parent / "docs" / "figures"


def quantised(spec, step):
    policy = replace(spec.policy, quantiser=Quantiser(step=step))
    return replace(spec, problem=replace(spec.problem, policy=policy))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("spec", nargs="?", default=str(default_spec_path()))
    parser.add_argument("--steps", default="0.05,0.1,0.2", help="quantisation steps, in newtons")
    parser.add_argument("--xlim", default="10:100:10")
    parser.add_argument("--method", default="alg1")
    parser.add_argument("--out", default=str(FIGURES / "figure5b.png"))
    args = parser.parse_args()
    base = load_spec(args.spec)
    limits = parse_levels(args.xlim)
    variants = {"continuous": base} | {f"step {s:g} N": quantised(base, s) for s in parse_levels(args.steps)}
    curves = {}
    print(f"{'policy':>14s} " + " ".join(f"{x:>8g}" for x in limits))
    for label, spec in variants.items():
        setup = prepare(spec.problem)
        fn = METHODS[args.method]
        levels = [
            largest_certified(lambda w: fn(spec.with_limit(x).with_w(w).problem, setup), rel_tol=1e-3).w_star
            for x in limits
        ]
        curves[f"{args.method}: {label}"] = (limits, levels)
        print(f"{label:>14s} " + " ".join(f"{v:8.3f}" for v in levels))
    lemma = METHODS["lemma1"](quantised(base, 0.1).with_w(0.1).problem, prepare(quantised(base, 0.1).problem))
    print(f"lemma1 on the quantised policy: {lemma.status} ({lemma.reason})")
    level_plot(
        curves,
        args.out,
        xlabel=f"limit on {base.watch_label()} ({base.unit})",
        ylabel=f"certified attack level ({base.unit})",
        title="Certified level, quantised policies",
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
