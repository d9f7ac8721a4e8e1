"""The README's test command (`python -m pytest -q`) timed in each tree, back to back.

    python benchmarks/bench_test_suite.py --tree /tmp/before --tree .

Each tree runs its own suite with its own settings (workers, tiers), one BLAS thread per process,
the tree first on the import path; the line per tree gives the wall time and pytest's summary.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tree", type=Path, action="append", required=True)
    args = parser.parse_args()
    for tree in args.tree:
        env = dict(os.environ, PYTHONPATH=str(tree.resolve()), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
        start = time.perf_counter()
        done = subprocess.run(
            [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider"],
            cwd=tree,
            env=env,
            capture_output=True,
            text=True,
        )
        wall = time.perf_counter() - start
        summary = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else done.stderr.strip()[-200:]
        print(f"{tree}: exit {done.returncode}, {wall:.1f} s wall; {summary}", flush=True)


if __name__ == "__main__":
    main()
