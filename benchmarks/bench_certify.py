"""Benchmark: in-process time of one `certify` (each method) and of a bisect sweep on a spec.

    python benchmarks/bench_certify.py [SPEC] [--w 1.0] [--repeat 30]

Reports the median wall time of one certificate per method, and the wall time of
`nncert bisect --xlim 10:100:5 --method alg1,lemma1` run from the command line.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

from nncert_cli.certificates.methods import METHODS
from nncert_cli.loop.setup import prepare
from nncert_cli.spec.loader import default_spec_path, load_spec


def median_ms(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("spec", nargs="?", default=str(default_spec_path()))
    parser.add_argument("--w", type=float, default=1.0)
    parser.add_argument("--repeat", type=int, default=30)
    parser.add_argument("--no-cli", action="store_true", help="skip the command-line bisect sweep")
    args = parser.parse_args()
    spec = load_spec(args.spec).with_w(args.w)
    print(f"spec {args.spec}, w = {args.w} ({spec.unit})")
    total = median_ms(lambda: METHODS["alg1"](spec.problem, prepare(spec.problem)), args.repeat)
    print(f"certify alg1 (with equilibrium search)   median {total:8.2f} ms")
    setup = prepare(spec.problem)
    for name in METHODS:
        cert = METHODS[name](spec.problem, setup)
        ms = median_ms(lambda: METHODS[name](spec.problem, setup), args.repeat)
        print(f"certify {name:15s} {cert.status:14s} iterations {cert.iterations:3d}  median {ms:8.2f} ms")
    if not args.no_cli:
        cmd = [
            sys.executable,
            "-m",
            "nncert_cli",
            "bisect",
            args.spec,
            "--xlim",
            "10:100:5",
            "--method",
            "alg1,lemma1",
            "--json",
        ]
        t = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        print(f"nncert bisect --xlim 10:100:5 --method alg1,lemma1 (19 limits, CLI)  {time.perf_counter() - t:6.2f} s")


if __name__ == "__main__":
    main()
