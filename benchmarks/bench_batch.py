"""Benchmark: `nncert batch` over many policies with 1 and 2 local workers and a Dask cluster.

    python benchmarks/bench_batch.py [--policies 100] [--heavy-policies 40] [--rel 0.05]
        [--cases alg1,support,tight] [--repeat 3] [--cluster-workers 2] [--spawn]

Targets (issue 15): the same answers whichever way they run, and the throughput ratio. The
policies are random perturbations of the shipped cart-pole policy (each weight times
1 + rel N(0, 1), seeds 0..N-1), written as .safetensors files and certified in the shipped
spec's loop, one case per method:
    alg1     ~10 ms an entry: start-up and per-task costs weigh most;
    support  ~40 ms an entry;
    tight    ~0.2 s an entry (branch and bound): the work dominates (--heavy-policies of them);
    cli      alg1 through the command line, `nncert batch FOLDER --spec BASE --workers N` (and
             `--scheduler ADDRESS` of a LocalCluster started here), a fresh process per run: what
             a user waits for, the imports and the workers' start included.
Runs per case: 1 worker (in this process, warm: imports done before timing), 2 local worker
processes (a fresh pool per run; forked after the imports where safe, see batch.py), with
--spawn 2 spawned workers too (each imports nncert itself), and a Dask LocalCluster of
--cluster-workers processes (started once per case, outside the timing; its first run imports
nncert on the workers, later runs find them warm). Each run is repeated --repeat times,
interleaved; the table shows the median wall time, policies per second, the ratio to one worker,
whether the answers (status and bounds of every entry) are identical to the 1-worker run, and
"cores": the CPU seconds of this process and all its descendants (psutil) over the wall time,
i.e. how many cores the run actually got, and "CPU s", those CPU seconds (the work plus every
overhead: on free cores, wall ~ CPU s / workers). The machine's load average is printed before and
after each case: on a shared machine a ratio below the worker count with cores well below it
means the cores were busy with other work, not that the batch could not use them.

The same script measures an older tree: `PYTHONPATH=/tmp/before python benchmarks/bench_batch.py`
(run it right after this tree's run, the load changes by the minute).
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _arg(name: str, default: str) -> str:
    return sys.argv[sys.argv.index(name) + 1] if name in sys.argv else default


def write_policies(folder: Path, count: int, rel: float) -> None:
    import torch
    from safetensors.numpy import save_file

    from nncert_cli.spec.loader import default_spec_path

    sd = torch.load(default_spec_path().parent / "cartpole_policy.pt", weights_only=True)
    base = {k: v.numpy().astype(np.float64) for k, v in sd.items()}
    for i in range(count):
        rng = np.random.default_rng(i)
        save_file(
            {k: v * (1.0 + rel * rng.standard_normal(v.shape)) for k, v in base.items()},
            str(folder / f"policy_{i:03d}.safetensors"),
        )


def _cpu_seconds() -> float:
    """CPU seconds (user + system) of this process and every live descendant, plus the reaped
    children of this process (a finished pool's workers)."""
    import psutil

    me = psutil.Process()
    total = sum(me.cpu_times()[:4])  # user, system, children_user, children_system
    for child in me.children(recursive=True):
        try:
            total += sum(child.cpu_times()[:2])
        except psutil.Error:
            pass  # it ended in between: its time is in children_* once reaped
    return total


def _timed(fn) -> tuple[list[dict], float, float]:
    cpu, t = _cpu_seconds(), time.perf_counter()
    answers = fn()
    wall = time.perf_counter() - t
    return answers, wall, (_cpu_seconds() - cpu) / wall


def run_case(method: str, folder: Path, count: int, repeat: int, cw: int, spawn: bool) -> None:
    from distributed import Client, LocalCluster

    from nncert_cli import batch
    from nncert_cli.batch import collect, run_batch, run_entry
    from nncert_cli.spec.loader import default_spec_path

    entries = collect([folder], base=default_spec_path(), method=method)[:count]
    run_entry(entries[0])  # this process warm: the 1-worker run times the work, not imports
    plans = {"1 worker": {"workers": 1}, "2 local workers": {"workers": 2}}
    if spawn and hasattr(batch, "start_method"):
        plans["2 local workers (spawn)"] = {"workers": 2, "start_method": "spawn"}
    times: dict[str, list[tuple[float, float]]] = {label: [] for label in plans}
    answers: dict[str, list[dict]] = {}
    load_before = os.getloadavg()
    # Before any Dask client (its threads would rule out fork). A tree from before chunks and
    # warm workers (run with its PYTHONPATH to compare) had the multiprocessing default.
    method_used = batch.start_method() if hasattr(batch, "start_method") else "the default, one entry per task"
    for _ in range(repeat):  # the local runs first, interleaved (no Dask threads in this process yet)
        for label, kw in plans.items():
            answers[label], wall, cores = _timed(lambda kw=kw: run_batch(entries, **kw))
            times[label].append((wall, cores))
    cluster_label = f"Dask LocalCluster ({cw} processes)"
    times[cluster_label] = []
    with LocalCluster(n_workers=cw, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with Client(cluster) as client:
            for _ in range(repeat):
                answers[cluster_label], wall, cores = _timed(lambda: run_batch(entries, scheduler=client))
                times[cluster_label].append((wall, cores))
    title = (
        f"{method}: {count} policies (perturbations of the shipped cart-pole policy); local workers by {method_used}"
    )
    _table(title, answers, times, load_before)


def run_cli_case(folder: Path, count: int, repeat: int, cw: int) -> None:
    import json

    from distributed import LocalCluster

    from nncert_cli.spec.loader import default_spec_path

    files = sorted(folder.glob("*.safetensors"))[:count]
    sub = folder / "cli"
    sub.mkdir(exist_ok=True)
    for f in files:
        if not (sub / f.name).exists():
            (sub / f.name).symlink_to(f)
    base = [sys.executable, "-m", "nncert_cli", "batch", str(sub), "--spec", str(default_spec_path()), "--json"]

    def run(extra: list[str]) -> list[dict]:
        out = subprocess.run(base + extra, capture_output=True, text=True, cwd=tempfile.gettempdir())
        if out.returncode not in (0, 1):
            sys.exit(f"nncert batch failed ({out.returncode}): {out.stderr[-2000:]}")
        return [json.loads(line) for line in out.stdout.splitlines()]

    load_before = os.getloadavg()
    plans = {"nncert batch --workers 1": ["--workers", "1"], "nncert batch --workers 2": ["--workers", "2"]}
    times: dict[str, list[tuple[float, float]]] = {label: [] for label in plans}
    answers: dict[str, list[dict]] = {}
    for _ in range(repeat):
        for label, extra in plans.items():
            answers[label], wall, cores = _timed(lambda extra=extra: run(extra))
            times[label].append((wall, cores))
    label = f"nncert batch --scheduler ({cw} proc.)"
    times[label] = []
    with LocalCluster(n_workers=cw, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        for _ in range(repeat):
            answers[label], wall, cores = _timed(lambda: run(["--scheduler", cluster.scheduler_address]))
            times[label].append((wall, cores))
    _table(f"cli: {len(files)} policies, alg1, a fresh `nncert batch` process per run", answers, times, load_before)


def _table(title: str, answers: dict, times: dict, load_before) -> None:
    from nncert_cli.batch import summary

    def comparable(found):
        return [(a["key"], a["status"], a.get("bounds")) for a in found]

    first = next(iter(answers))
    ref, count = answers[first], len(answers[first])
    ref_s = statistics.median(w for w, _ in times[first])
    print(f"\n== {title}, {len(times[first])} runs each")
    print(
        f"statuses: {summary(ref)['by_status']};  compute per entry {summary(ref)['seconds_sum'] / count * 1e3:.1f} ms"
    )
    before, after = (tuple(round(x, 2) for x in load) for load in (load_before, os.getloadavg()))
    print(f"load average before {before}, after {after}")
    print(f"{'run':34s} {'wall s':>7s} {'policies/s':>11s} {'vs 1':>6s} {'cores':>6s} {'CPU s':>6s}  same  (all walls)")
    for label, runs in times.items():
        wall = statistics.median(w for w, _ in runs)
        cores = statistics.median(c for _, c in runs)
        cpu = statistics.median(w * c for w, c in runs)
        same = comparable(answers[label]) == comparable(ref)
        walls = " ".join(f"{w:.2f}" for w, _ in runs)
        rate = f"{wall:7.2f} {count / wall:11.1f} {ref_s / wall:5.2f}x"
        print(f"{label:34s} {rate} {cores:6.2f} {cpu:6.2f}  {same}  ({walls})")


def main() -> None:
    count, heavy = int(_arg("--policies", "100")), int(_arg("--heavy-policies", "40"))
    rel, cw, repeat = float(_arg("--rel", "0.05")), int(_arg("--cluster-workers", "2")), int(_arg("--repeat", "3"))
    spawn = "--spawn" in sys.argv
    if "--one-case" in sys.argv:  # a case in a process of its own (see below)
        method, folder = _arg("--one-case", "alg1"), Path(_arg("--folder", "."))
        if method == "cli":
            run_cli_case(folder, count, repeat, cw)
        else:
            run_case(method, folder, heavy if method == "tight" else count, repeat, cw, spawn)
        return
    cases = _arg("--cases", "alg1,support,tight,cli").split(",")
    print(f"os.cpu_count() = {os.cpu_count()}, load average {os.getloadavg()}")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        write_policies(folder, max(count, heavy), rel)
        for method in cases:
            # Each case in a fresh process: a Dask client leaves threads behind, and a process
            # with threads starts its workers by spawn (batch.start_method), not fork.
            args = [sys.executable, __file__, "--one-case", method, "--folder", str(folder)]
            for opt in ("--policies", "--heavy-policies", "--cluster-workers", "--repeat"):
                args += [opt, _arg(opt, "")] if opt in sys.argv else []
            subprocess.run(args + (["--spawn"] if spawn else []), check=True)


if __name__ == "__main__":
    main()
