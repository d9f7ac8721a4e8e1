"""Run one benchmark in several source trees, in one run, and print the numbers side by side.

A benchmark script calls `compare(measure, args)`: with no --tree it measures the tree it is
imported from; with `--tree OLD --tree NEW` it re-runs itself once per tree (PYTHONPATH set to that
tree, so only the public API both trees share may be used) and prints a table with one column
per tree. A reference tree is any checkout, e.g. `git archive REV | tar -x -C /tmp/base`.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path


def median_s(fn: Callable[[], object], repeat: int) -> tuple[float, object]:
    """(median seconds over `repeat` runs, the last result)."""
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


# Subprocesses run from a neutral folder: `python -c` and `-m` put the working directory first on
# sys.path, which would shadow the tree being measured.
NEUTRAL_CWD = tempfile.gettempdir()


def env_for(tree: str | None) -> dict[str, str]:
    env = dict(os.environ)
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env[name] = "1"  # one BLAS thread, as docs/performance.md reports every number
    if tree is not None:
        env["PYTHONPATH"] = str(Path(tree).resolve())
    return env


def compare(script: str, argv: list[str], measure: Callable[[], list[tuple[str, float, str]]]) -> None:
    """Rows (what, value, unit/note) from `measure`, for this tree or for every --tree."""
    trees = [argv[i + 1] for i, a in enumerate(argv) if a == "--tree"]
    if "--worker" in argv or not trees:
        rows = measure()
        if "--worker" in argv:
            print("ROWS " + json.dumps(rows))
        else:
            _table(["this tree"], {r[0]: ([r[1]], r[2]) for r in rows})
        return
    rest = []
    skip = False
    for a in argv:
        if skip:
            skip = False
            continue
        if a == "--tree":
            skip = True
            continue
        rest.append(a)
    table: dict[str, tuple[list, str]] = {}
    for k, tree in enumerate(trees):
        out = subprocess.run(
            [sys.executable, script, *rest, "--worker"],
            env=env_for(tree),
            capture_output=True,
            text=True,
            cwd=NEUTRAL_CWD,
        )
        if out.returncode != 0:
            sys.exit(f"{tree}: benchmark failed\n{out.stderr[-2000:]}")
        line = [ln for ln in out.stdout.splitlines() if ln.startswith("ROWS ")][-1]
        for what, value, note in json.loads(line[5:]):
            vals, _ = table.setdefault(what, ([None] * len(trees), note))
            vals[k] = value
            table[what] = (vals, note if k == len(trees) - 1 else table[what][1])
    _table(trees, table)


def _table(columns: list[str], table: dict[str, tuple[list, str]]) -> None:
    """One row per measurement; with two trees also new / old (peaks: >= 1 means no weaker)."""
    width = max(len(w) for w in table)
    cols = [Path(c).name or c for c in columns]
    ratio = len(columns) == 2
    head = "  ".join(f"{c:>14s}" for c in cols) + (f"  {'new/old':>10s}" if ratio else "")
    print(f"{'what':{width}s}  {head}  unit / note")
    for what, (vals, note) in table.items():
        cells = "  ".join(f"{'-':>14s}" if v is None else f"{v:14.7g}" for v in vals)
        if ratio:
            old, new = vals
            r = new / old if old not in (None, 0) and new is not None else float("nan")
            cells += f"  {r:10.6f}"
        print(f"{what:{width}s}  {cells}  {note}")
    if ratio:  # the strength check: the weakest new peak against the old one, to the last digit
        peaks = [v for v, note in table.values() if note == "peak" and None not in v and v[0] > 0]
        if peaks:
            worst = min(new / old for old, new in peaks)
            print(f"peaks: min new/old = {worst:.17g} over {len(peaks)} rows (>= 1: never weaker)")
