"""Benchmark: CROWN over input boxes at widths 16-1024 and over a batch of boxes, optionally
against auto_LiRPA on the same networks, boxes and bounds.

    python benchmarks/bench_crown.py [--tree OLD --tree NEW] [--repeat 5] [--alirpa PYTHON [--rounds 3]]

Issue 15 asks CROWN at widths 256-1024 to be at least 5x auto_LiRPA on the same bounds. Random
ReLU networks (weights N(0, 1/fan_in), biases 0.1 N(0, 1), seed 0), float64. One box: radius 0.1
around 0; 64 boxes: centers 0.5 N(0, 1), radius 0.1 (branch and bound bounds many at once).
Times are medians over --repeat calls after one untimed call, one BLAS / torch thread.

Without --alirpa: the usual table per tree (_compare.py): seconds and the sum of the upper bounds.
With --alirpa PYTHON (an interpreter where auto_LiRPA imports; it is not a dependency of nncert):
each tree (or this one) and auto_LiRPA (benchmarks/_alirpa_worker.py: method "CROWN", backward,
no alpha, model.double()) bound the same arrays, read from one file; the table gives each one's
seconds, auto_LiRPA / the last tree, and the largest |difference| of the bounds. The sides take
turns --rounds times (each a median over --repeat calls); the table gives the median round, a
second one the fastest call of all (less sensitive to other processes on a shared machine). If
PYTHON cannot import auto_LiRPA the column is skipped with a message.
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _compare import NEUTRAL_CWD, compare, env_for, median_s  # noqa: E402

# (name, inputs p, width, hidden layers, boxes)
CASES = (
    ("4-16x2-1", 4, 16, 2, 1),
    ("50-256x3-1", 50, 256, 3, 1),
    ("50-512x3-1", 50, 512, 3, 1),
    ("50-1024x2-1", 50, 1024, 2, 1),
    ("4-16x2-1, 64 boxes", 4, 16, 2, 64),
    ("50-256x3-1, 64 boxes", 50, 256, 3, 64),
)


def _arg(name: str, default: str | None) -> str | None:
    return sys.argv[sys.argv.index(name) + 1] if name in sys.argv else default


def case_arrays(p: int, width: int, depth: int, boxes: int):
    """(layers, center, radius) of one case: the same arrays in every tree and for auto_LiRPA."""
    rng = np.random.default_rng(0)
    sizes = [p] + [width] * depth + [1]
    layers = [(rng.normal(size=(b, a)) / np.sqrt(a), rng.normal(size=b) * 0.1) for a, b in zip(sizes[:-1], sizes[1:])]
    center = np.zeros((1, p)) if boxes == 1 else rng.normal(size=(boxes, p)) * 0.5
    return layers, center, np.full((boxes, p), 0.1)


def _network(layers):
    from nncert_cli.policy.network import make_policy

    policy = make_policy(layers)
    return getattr(policy, "network", None) or policy.relaxable_layers


def measure() -> list[tuple[str, float, str]]:
    from nncert_cli.bounds.crown import crown

    repeat = int(_arg("--repeat", "5"))
    rows = []
    for name, p, width, depth, boxes in CASES:
        layers, c, r = case_arrays(p, width, depth, boxes)
        net = _network(layers)
        crown(net, c, r)
        sec, lb = median_s(lambda: crown(net, c, r), repeat)
        rows.append((f"crown {name}: seconds", sec, "s"))
        rows.append((f"crown {name}: sum of upper bounds", float(lb.upper.sum()), "bound"))
    return rows


def _nncert_side(cases_path: str, out_path: str, repeat: int) -> None:
    """Bound the cases of CASES_PATH with this tree's crown; write lower/upper/seconds per case."""
    from nncert_cli.bounds.crown import crown

    data, out = np.load(cases_path), {}
    for i in range(len(CASES)):
        layers = []
        while f"W{i}_{len(layers)}" in data:
            layers.append((data[f"W{i}_{len(layers)}"], data[f"b{i}_{len(layers)}"]))
        net, c, r = _network(layers), data[f"center{i}"], data[f"radius{i}"]
        crown(net, c, r)
        times = []
        for _ in range(repeat):
            t = time.perf_counter()
            lb = crown(net, c, r)
            times.append(time.perf_counter() - t)
        out[f"lower{i}"], out[f"upper{i}"] = lb.lower, lb.upper
        out[f"seconds{i}"] = np.array(statistics.median(times))
        out[f"fastest{i}"] = np.array(min(times))
    np.savez(out_path, **out)


def _alirpa_table(trees: list[str | None], python: str, repeat: int, rounds: int) -> None:
    env = env_for(None)
    try:
        probe = subprocess.run(
            [python, "-c", "import auto_LiRPA"], capture_output=True, text=True, env=env, cwd=NEUTRAL_CWD
        )
        problem = None if probe.returncode == 0 else (probe.stderr.strip().splitlines() or ["no output"])[-1]
    except OSError as exc:
        problem = str(exc)
    if problem is not None:
        print(f"auto_LiRPA column skipped: {python} cannot import auto_LiRPA ({problem})")
        return
    with tempfile.TemporaryDirectory() as tmp:
        cases = Path(tmp) / "cases.npz"
        arrays = {}
        for i, (_, p, width, depth, boxes) in enumerate(CASES):
            layers, c, r = case_arrays(p, width, depth, boxes)
            for k, (W, b) in enumerate(layers):
                arrays[f"W{i}_{k}"], arrays[f"b{i}_{k}"] = W, b
            arrays[f"center{i}"], arrays[f"radius{i}"] = c, r
        np.savez(cases, **arrays)
        worker = str(Path(__file__).resolve().parent / "_alirpa_worker.py")
        env["OMP_NUM_THREADS"] = "1"
        seconds: list[list[list[float]]] = [[[] for _ in CASES] for _ in range(len(trees) + 1)]
        fastest: list[list[float]] = [[float("inf")] * len(CASES) for _ in range(len(trees) + 1)]
        for _ in range(rounds):  # the sides take turns, so a change of the machine's load hits all
            results = []
            for k, tree in enumerate(trees):
                out = Path(tmp) / f"nncert{k}.npz"
                cmd = [sys.executable, __file__, "--nncert-side", str(cases), str(out), str(repeat)]
                run = subprocess.run(cmd, env=env_for(tree), capture_output=True, text=True, cwd=NEUTRAL_CWD)
                if run.returncode != 0:
                    sys.exit(f"{tree or 'this tree'}: nncert side failed\n{run.stderr[-2000:]}")
                results.append(dict(np.load(out)))
            out = Path(tmp) / "alirpa.npz"
            cmd = [python, worker, str(cases), str(out), str(repeat)]
            run = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=NEUTRAL_CWD)
            if run.returncode != 0:
                sys.exit(f"auto_LiRPA side failed\n{run.stderr[-2000:]}")
            for k, res in enumerate([*results, dict(np.load(out))]):
                for i in range(len(CASES)):
                    seconds[k][i].append(float(res[f"seconds{i}"]))
                    fastest[k][i] = min(fastest[k][i], float(res[f"fastest{i}"]))
        for k, res in enumerate(results):
            for i in range(len(CASES)):
                res[f"seconds{i}"] = statistics.median(seconds[k][i])
        theirs = dict(np.load(out))
        for i in range(len(CASES)):
            theirs[f"seconds{i}"] = statistics.median(seconds[-1][i])
        names = [Path(t).name if t else "this tree" for t in trees]
        head = "".join(f"{n + ' s':>16s}" for n in names)
        print(f"{'case':22s}{head}{'auto_LiRPA s':>16s}{'auto/last':>11s}{'max |diff|':>12s}")
        for i, (name, *_rest) in enumerate(CASES):
            secs = "".join(f"{float(r[f'seconds{i}']):16.6f}" for r in results)
            ours, alirpa = results[-1], float(theirs[f"seconds{i}"])
            diff = max(
                np.abs(ours[f"lower{i}"] - theirs[f"lower{i}"]).max(),
                np.abs(ours[f"upper{i}"] - theirs[f"upper{i}"]).max(),
            )
            ratio = alirpa / float(ours[f"seconds{i}"])
            print(f"{name:22s}{secs}{alirpa:16.6f}{ratio:10.2f}x{diff:12.2e}")
        for k in range(len(results) - 1):
            worst = max(
                max(np.abs(results[k][f"{s}{i}"] - results[-1][f"{s}{i}"]).max() for s in ("lower", "upper"))
                for i in range(len(CASES))
            )
            print(f"max |diff| of the bounds, {names[k]} vs {names[-1]}: {worst:.2e}")
        # the least time of any call: less sensitive to other processes on a shared machine
        print(f"\n{'case (fastest call)':22s}{head}{'auto_LiRPA s':>16s}{'auto/last':>11s}")
        for i, (name, *_rest) in enumerate(CASES):
            secs = "".join(f"{fastest[k][i]:16.6f}" for k in range(len(trees)))
            print(f"{name:22s}{secs}{fastest[-1][i]:16.6f}{fastest[-1][i] / fastest[-2][i]:10.2f}x")


if __name__ == "__main__":
    if "--nncert-side" in sys.argv:
        i = sys.argv.index("--nncert-side")
        _nncert_side(sys.argv[i + 1], sys.argv[i + 2], int(sys.argv[i + 3]))
    elif "--alirpa" in sys.argv and "--worker" not in sys.argv:
        trees = [sys.argv[i + 1] for i, a in enumerate(sys.argv) if a == "--tree"] or [None]
        python = os.path.expanduser(_arg("--alirpa", ""))
        _alirpa_table(trees, python, int(_arg("--repeat", "5")), int(_arg("--rounds", "3")))
    else:
        compare(__file__, sys.argv[1:], measure)
        if "--worker" not in sys.argv:
            print("auto_LiRPA column skipped: pass --alirpa PYTHON, an interpreter where auto_LiRPA imports")
