"""Benchmark: the wall time of one qc certificate (certificates/qc.py) on the cart-pole, ACC and
the SB3 PPO DC motor (a Tanh 64-64 network: the tiled form, qc_tiles.py).

    python benchmarks/bench_qc.py [--repeat 3]

For each case: the level tried (spec units, just below the level qc certifies), the status, the
median wall time of the whole certificate (SDP solves, fixed point, exact proof; where one
ellipsoid fails, its try and then the intersection's) and the share
spent in the solver and in the exact check. The target is under 30 s per certificate. The first
call also pays cvxpy's import (about 3 s), reported apart.
"""

from __future__ import annotations

import argparse
import statistics
import time

from nncert_cli.certificates.quadratic import qc_certificate
from nncert_cli.loop.setup import prepare
from nncert_cli.spec.loader import load_spec

CASES = (
    ("specs/cartpole.yaml", 50.0, 3.9),  # x_lim 50, level 3.9 x 0.014 deg
    ("specs/acc.yaml", 5.0, 1.5),  # 5 m, 1.5 m of radar spoofing
    ("specs/acc.yaml", 5.0, 1.56),  # one ellipsoid fails here (5.9 m), then two ellipsoids certify (qc_shapes.py)
    ("specs/dc-motor-ppo.yaml", 0.2, 0.09),  # 0.2 rad, 0.09 rad of encoder spoofing (tiled)
)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    t = time.perf_counter()
    import cvxpy  # noqa: F401

    print(f"import cvxpy: {time.perf_counter() - t:.1f} s")
    for path, x_lim, w in CASES:
        spec = load_spec(path).with_limit(x_lim).with_w(w)
        setup = prepare(spec.problem)
        times, cert = [], None
        for _ in range(args.repeat):
            t = time.perf_counter()
            cert = qc_certificate(spec.problem, setup=setup)
            times.append(time.perf_counter() - t)
        ex = cert.extras
        print(
            f"{path} limit {x_lim:g} level {w:g}: {cert.status}; median {statistics.median(times):.1f} s "
            f"(solver {ex.get('solve_s')} s, exact check {ex.get('exact_s')} s, "
            f"{ex.get('switching')} switching neurons, {ex.get('ellipsoids', 1)} ellipsoids, {cert.iterations} rounds, "
            f"form {ex.get('form', 'neurons')})"
        )


if __name__ == "__main__":
    main()
