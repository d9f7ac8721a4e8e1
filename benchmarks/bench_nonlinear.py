"""Benchmark: one certificate on the linear model against one on the true nonlinear plant.

    python benchmarks/bench_nonlinear.py [SPEC ...] [--w W] [--repeat 5]

For each spec with `plant.dynamics` and each of alg1 and support: the median wall time of one
certificate on the linear model and of one with `--plant nonlinear` (the remainder's fixed
point: a certificate per round plus the interval remainder bound), the rounds it took and the
watched component's bound of both.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from nncert_cli.certificates.methods import certifier
from nncert_cli.spec.loader import load_spec

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = [ROOT / "specs/cartpole.yaml", ROOT / "specs/pendulum.yaml", ROOT / "specs/pendulum-continuous.yaml"]


def median_s(fn, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("specs", nargs="*", default=[str(p) for p in DEFAULT])
    parser.add_argument("--w", type=float, default=None, help="attack level (default: each spec's own)")
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    for path in args.specs:
        spec = load_spec(path)
        if args.w is not None:
            spec = spec.with_w(args.w)
        signal, index = spec.watch
        unit = spec.unit_of(signal, index)
        print(f"{spec.name} at w = {spec.w_inf:g} ({spec.level_name})")
        for method in ("alg1", "support"):
            lin_s, lin = median_s(lambda m=method: certifier(spec, m, "linear")(spec.problem), args.repeat)
            nl_s, nl = median_s(lambda m=method: certifier(spec, m, "nonlinear")(spec.problem), args.repeat)
            lb = getattr(lin, f"{signal}_bar")[index] / unit
            nb = getattr(nl, f"{signal}_bar")[index] / unit
            print(
                f"  {method:8s} linear {lin.status:13s} {lin_s * 1e3:8.1f} ms bound {lb:.5g}   "
                f"nonlinear {nl.status:13s} {nl_s * 1e3:8.1f} ms bound {nb:.5g} "
                f"({nl.extras.get('remainder_rounds')} rounds)"
            )


if __name__ == "__main__":
    main()
