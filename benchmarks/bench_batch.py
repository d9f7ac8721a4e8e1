"""Benchmark: `nncert batch` over many policies with 1 and 2 local workers and a Dask cluster.

    python benchmarks/bench_batch.py [--policies 100] [--rel 0.05] [--cluster-workers 2]

Targets (issue 15): the same answers whichever way they run, and the throughput ratio. The
policies are random perturbations of the shipped cart-pole policy (each weight times
1 + rel N(0, 1), seeds 0..N-1), written as .safetensors files and certified (alg1) in the
shipped spec's loop. Each run starts its workers afresh (their start-up, torch-free, is part of
the wall time). Prints wall time, policies per second, the ratio to one worker, and whether the
answers (status and bounds of every entry) are identical.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _arg(name: str, default: float) -> float:
    return float(sys.argv[sys.argv.index(name) + 1]) if name in sys.argv else default


def write_policies(folder: Path, count: int, rel: float) -> None:
    import torch
    from safetensors.numpy import save_file

    from nncert_cli.spec import default_spec_path

    sd = torch.load(default_spec_path().parent / "cartpole_policy.pt", weights_only=True)
    base = {k: v.numpy().astype(np.float64) for k, v in sd.items()}
    for i in range(count):
        rng = np.random.default_rng(i)
        save_file(
            {k: v * (1.0 + rel * rng.standard_normal(v.shape)) for k, v in base.items()},
            str(folder / f"policy_{i:03d}.safetensors"),
        )


def main() -> None:
    from distributed import Client, LocalCluster

    from nncert_cli.batch import collect, run_batch, summary
    from nncert_cli.spec import default_spec_path

    count, rel, cw = int(_arg("--policies", 100)), _arg("--rel", 0.05), int(_arg("--cluster-workers", 2))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        write_policies(folder, count, rel)
        entries = collect([folder], base=default_spec_path())
        runs = {}
        for label, kw in (("1 worker", {"workers": 1}), ("2 workers", {"workers": 2})):
            t = time.perf_counter()
            runs[label] = (run_batch(entries, **kw), time.perf_counter() - t)
        with LocalCluster(n_workers=cw, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
            with Client(cluster) as client:
                t = time.perf_counter()
                runs[f"Dask LocalCluster ({cw} processes)"] = (
                    run_batch(entries, scheduler=client),
                    time.perf_counter() - t,
                )

    def comparable(answers):
        return [(a["key"], a["status"], a.get("bounds")) for a in answers]

    ref, ref_s = runs["1 worker"]
    print(f"{count} policies (perturbations rel {rel:g} of the shipped cart-pole policy), alg1 each")
    print(f"statuses: {summary(ref)['by_status']}")
    print(f"{'run':34s} {'wall s':>8s} {'policies/s':>11s} {'vs 1 worker':>12s}  same answers")
    for label, (answers, sec) in runs.items():
        same = comparable(answers) == comparable(ref)
        print(f"{label:34s} {sec:8.2f} {count / sec:11.2f} {ref_s / sec:11.2f}x  {same}")


if __name__ == "__main__":
    main()
