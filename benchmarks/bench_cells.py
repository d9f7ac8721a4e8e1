"""Benchmark: one `cells` certificate (certificates/cells.py): wall time, peak memory, cells.

    python benchmarks/bench_cells.py [--repeat 1]

Each case runs in a fresh process (its peak RSS is the certificate's, the tiles included), one
BLAS thread. Printed: the status, the bound on the watched state against its limit, the cells
the closure reached, the finest spacing, the median wall time and the peak RSS.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import resource
import statistics
import time

CASES = (
    ("specs/acc.yaml", None, 2.5),  # 5 m, 2.5 m of radar spoofing (qc: 1.594; the attack breaks at 4.98)
    ("specs/acc.yaml", None, 3.96875),  # the bisection's w*
    ("specs/dc-motor-ppo.yaml", None, 0.15),  # 0.2 rad (qc 0.0908; the attack breaks at 0.1984)
    ("specs/double-integrator.yaml", None, 1.6),  # 2 (cells w* 1.67, tight 1.79; the attack breaks at 1.93)
)


def _one(path: str, x_lim, w: float, repeat: int, out) -> None:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from nncert_cli.certificates.cells import cells_certificate
    from nncert_cli.loop.setup import prepare
    from nncert_cli.spec.loader import load_spec

    spec = load_spec(path)
    spec = (spec if x_lim is None else spec.with_limit(x_lim)).with_w(w)
    setup = prepare(spec.problem)
    times, cert = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        cert = cells_certificate(spec.problem, setup=setup)
        times.append(time.perf_counter() - t)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    i = spec.watch[1]
    out.put((cert.status, cert.reason, float(cert.x_bar[i]), cert.extras, statistics.median(times), rss))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeat", type=int, default=1)
    args = parser.parse_args()
    ctx = mp.get_context("spawn")
    for path, x_lim, w in CASES:
        q = ctx.Queue()
        p = ctx.Process(target=_one, args=(path, x_lim, w, args.repeat, q))
        p.start()
        status, reason, bound, extras, wall, rss = q.get()
        p.join()
        print(
            f"{path} level {w:g}: {status} ({reason}); watched state's bound {bound:.4g} (physical); "
            f"{extras.get('cells')} cells, spacing {extras.get('spacing')}; {wall:.1f} s, peak RSS {rss:.0f} MB",
            flush=True,
        )


if __name__ == "__main__":
    main()
