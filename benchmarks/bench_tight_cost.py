"""Benchmark: what `tight` costs in a bisection where it cannot buy much (issue: cost of tight).

    python benchmarks/bench_tight_cost.py [--tree OLD --tree NEW]

A slow loop (rho(A + B K) = 0.997, horizon 8192) whose policy is a ReLU carrier of a linear gain
plus a residual of amplitude 1e-4 (16 random ReLU neurons), built into a temporary folder as a
spec and a state dict. There `support` comes within 1% of the attack. Measured in a subprocess
each (so the peak RSS is that command's own): wall time and peak RSS of
    python -m nncert_cli bisect SPEC --xlim 1 --method support
    python -m nncert_cli bisect SPEC --xlim 1 --method alg1,support,tight
and the w* each method certifies. Target: all three in at most 3x support's time, under 800 MB.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _compare import NEUTRAL_CWD, compare, env_for  # noqa: E402

# The tree measured: the one --tree names (its PYTHONPATH, set by compare), else this script's own.
TREE = os.environ.get("PYTHONPATH") or str(Path(__file__).resolve().parents[1])


def slow_loop(folder: Path) -> Path:
    """Write the slow loop's spec and policy into `folder`; the spec's path. Run in a process of
    its own (`--write-spec`): Linux carries a process's peak RSS across exec, so the measuring
    process stays small (no numpy, no torch) and the children's peaks are their own."""
    import numpy as np
    import scipy.signal
    import torch

    rng = np.random.default_rng(0)
    A = np.array([[1.0, 0.05], [0.0, 0.99]])
    B = np.array([[0.0], [0.05]])
    K = -scipy.signal.place_poles(A, B, [0.997, 0.985]).gain_matrix
    width = 16
    a = rng.normal(size=(width, 2))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    W1 = np.vstack([K, a])
    b1 = np.concatenate([[50.0], rng.normal(size=width) * 0.3])  # the carrier neuron never switches
    W2 = np.hstack([[[1.0]], rng.normal(size=(1, width)) * 1e-4 / np.sqrt(width)])
    state = {"0.weight": W1, "0.bias": b1, "2.weight": W2, "2.bias": np.array([-50.0])}
    torch.save({k: torch.tensor(v, dtype=torch.float64) for k, v in state.items()}, folder / "policy.pt")
    spec = folder / "slow.yaml"
    spec.write_text(
        "nncert: 1\nname: slow-loop\n"
        f"plant:\n  A: {A.tolist()}\n  B: {B[:, 0].tolist()}\n  D_w: [1.0, 0.0]\n"
        "limits:\n  x: {x0: 1.0}\nattack:\n  w_inf: 0.01\nwatch: x0\n"
        "policy:\n  file: policy.pt\n  activation: relu\n"
    )
    return spec


# The child reports its own peak RSS on exit (RUSAGE_CHILDREN would count this process's image,
# which the child shares until it execs).
_RUN = (
    "import atexit, resource, runpy, sys; sys.argv = sys.argv[1:]; "
    "atexit.register(lambda: print('PEAK_RSS_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "
    "file=sys.stderr)); runpy.run_module('nncert_cli', run_name='__main__')"
)


def bisect(spec: Path, methods: str) -> tuple[float, float, dict]:
    """(wall s, peak RSS MB, {method: w*}) of one `bisect` in its own process."""
    out = Path(tempfile.mkstemp(suffix=".json")[1])
    argv = ["nncert", "bisect", str(spec), "--xlim", "1", "--method", methods, "-o", str(out)]
    t = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-c", _RUN, *argv], env=env_for(TREE), cwd=NEUTRAL_CWD, capture_output=True, text=True
    )
    wall = time.perf_counter() - t
    if done.returncode != 0:
        sys.exit(f"bisect --method {methods} failed\n{done.stderr[-2000:]}")
    peak = float(done.stderr.rsplit("PEAK_RSS_KB ", 1)[1].split()[0]) / 1024.0
    doc = json.loads(out.read_text())
    out.unlink()
    entry = doc["results"][0]
    return wall, peak, {name: m.get("w_star", m.get("w_break")) for name, m in entry["methods"].items()}


def measure() -> list[tuple[str, float, str]]:
    with tempfile.TemporaryDirectory() as d:
        subprocess.run([sys.executable, __file__, "--write-spec", d], env=env_for(TREE), cwd=NEUTRAL_CWD, check=True)
        spec = Path(d) / "slow.yaml"
        s_wall, s_rss, s_w = bisect(spec, "support")
        a_wall, a_rss, a_w = bisect(spec, "alg1,support,tight")
        _, _, broken = bisect(spec, "attack")  # not timed: the level it breaks, for the gap
    rows = [
        ("support: wall", round(s_wall, 2), "s"),
        ("support: peak RSS", round(s_rss, 1), "MB"),
        ("alg1,support,tight: wall", round(a_wall, 2), "s"),
        ("alg1,support,tight: peak RSS", round(a_rss, 1), "MB (target < 800)"),
        ("alg1,support,tight / support", round(a_wall / s_wall, 2), "x (target <= 3)"),
    ]
    rows += [(f"w* {name}", w, "certified level") for name, w in {**s_w, **a_w}.items() if w is not None]
    rows.append(("attack breaks at", broken["attack"], "level (support within 1% of it: w* support / this)"))
    return rows


if __name__ == "__main__":
    if sys.argv[1:2] == ["--write-spec"]:
        slow_loop(Path(sys.argv[2]))
    else:
        compare(__file__, sys.argv[1:], measure)
