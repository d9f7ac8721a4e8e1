"""Benchmark: certify big loops (time and peak memory), old and new side by side.

    python benchmarks/bench_transfer.py [--tree OLD --tree NEW] [--repeat 3] [--cases NAMES]

Targets (issue 15): certify at n = 100 with a 3x256 policy under 0.5 s and 300 MB; the
rho = 0.999, n = 50 loop (16,384 terms before the tail bound) under 1 GB. Every case runs in a
fresh process (peak RSS is per process: the interpreter with numpy is about 60 MB of it).
Cases (public API only, so any two trees compare):
    n100   a random stable plant, n = p = 100, m = 2, q = 1, a 100-256-256-256-2 residual ReLU
           policy around an LQR gain (the soundness suite's construction): alg1 and support;
    slow50 n = p = 50, A = 0.999 I + a small strictly upper coupling, a small ReLU policy: alg1;
    grow   alg1 on n = 25, 50, 100 (growth in n);
    init   the n100 construction at n = 50 and 100 with an initial set (every state starts in
           x* +/- 0.01): alg1 and, at n = 100, support (the free response of initial.py);
    initslow the slow50 loop with an initial set x* +/- 0.01: alg1.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _compare import NEUTRAL_CWD, compare  # noqa: E402

CASE = r"""
import json, resource, statistics, sys, time
import numpy as np
import scipy.linalg
from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.certificates.support import support_certificate
from nncert_cli.loop.plant import make_plant
from nncert_cli.policy.network import make_policy
from nncert_cli.loop.problem import Limits, Problem

RES = 0.002  # the residual's output gain: small enough for a box certificate at n = 100
def residual_problem(n, width, depth, seed=0, w=0.01):
    rng = np.random.default_rng(seed)
    # Modes in [-0.9, 0.9] with a weak coupling: a random dense A has large transient gains,
    # and no small-gain certificate exists for it at any w.
    A = np.diag(rng.uniform(-0.9, 0.9, n)) + rng.normal(size=(n, n)) * 0.02 / np.sqrt(n)
    m = 2
    B = rng.normal(size=(n, m)) / np.sqrt(n)
    P = scipy.linalg.solve_discrete_are(A, B, np.eye(n), np.eye(m))
    K = -np.linalg.solve(np.eye(m) + B.T @ P @ B, B.T @ P @ A)
    layers, prev, off = [], n, 50.0
    for k in range(depth):
        if k == 0:
            W = np.zeros((m + width, n)); W[:m] = K; W[m:] = rng.normal(size=(width, n)) / np.sqrt(n)
            b = np.concatenate([np.full(m, off), rng.normal(size=width) * 0.1])
        else:
            W = np.zeros((m + width, m + width)); W[:m, :m] = np.eye(m)
            W[m:, m:] = rng.normal(size=(width, width)) / np.sqrt(width)
            b = np.concatenate([np.zeros(m), rng.normal(size=width) * 0.1])
        layers.append((W, b))
    layers.append((np.hstack([np.eye(m), rng.normal(size=(m, width)) * RES / np.sqrt(width)]), np.full(m, -off)))
    plant = make_plant(A, B, B_w=rng.normal(size=(n, 1)) * 0.1, D_w=rng.normal(size=(n, 1)))
    return Problem(plant, make_policy(layers), Limits.none(plant), w)

def slow_problem(n=50, seed=0, w=0.01):
    rng = np.random.default_rng(seed)
    A = 0.999 * np.eye(n) + np.triu(rng.normal(size=(n, n)) * 1e-4, 1)
    B = rng.normal(size=(n, 1)) * 0.01
    layers = [(rng.normal(size=(8, n)) * 1e-3, rng.normal(size=8) * 0.1), (rng.normal(size=(1, 8)) * 1e-3, np.zeros(1))]
    plant = make_plant(A, B, B_w=rng.normal(size=(n, 1)) * 0.01, D_w=rng.normal(size=(n, 1)))
    return Problem(plant, make_policy(layers), Limits.none(plant), w)

name, method, n, repeat = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
problem = {"slow": slow_problem, "initslow": slow_problem}.get(
    name, lambda n: residual_problem(n, 256, 3))(n)
if name.startswith("init"):
    from dataclasses import replace
    from nncert_cli.loop.initial import InitialSet
    problem = replace(problem, initial=InitialSet(np.zeros(n), np.full(n, 0.01)))
fn = algorithm1 if method == "alg1" else support_certificate
times = []
for _ in range(repeat):
    t = time.perf_counter(); cert = fn(problem); times.append(time.perf_counter() - t)
rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print("RESULT", json.dumps({"s": statistics.median(times), "rss_mb": rss_mb, "status": cert.status,
      "x_bar_max": float(np.nanmax(cert.x_bar)), "T": int(getattr(cert, "horizon", 0) or 0)}))
"""


def _run(name: str, method: str, n: int, repeat: int) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", CASE, name, method, str(n), str(repeat)],
        capture_output=True,
        text=True,
        env=dict(os.environ),
        cwd=NEUTRAL_CWD,
    )
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
    if not line:
        sys.exit(f"case {name} {method} {n} failed:\n{out.stderr[-2000:]}")
    return json.loads(line[-1][7:])


def measure() -> list[tuple[str, float, str]]:
    repeat = int(sys.argv[sys.argv.index("--repeat") + 1]) if "--repeat" in sys.argv else 3
    wanted = sys.argv[sys.argv.index("--cases") + 1].split(",") if "--cases" in sys.argv else ["n100", "slow50", "grow"]
    rows = []
    plan = []
    if "n100" in wanted:
        plan += [("n100", "alg1", 100), ("n100", "support", 100)]
    if "slow50" in wanted:
        plan += [("slow", "alg1", 50)]
    if "grow" in wanted:
        plan += [("grow", "alg1", n) for n in (25, 50)]
    if "init" in wanted:
        plan += [("init", "alg1", 50), ("init", "alg1", 100), ("init", "support", 100)]
    if "initslow" in wanted:
        plan += [("initslow", "alg1", 50)]
    labels = {
        "slow": "n=50 rho=0.999",
        "initslow": "n=50 rho=0.999 initial set",
    }
    for name, method, n in plan:
        r = _run(name, method, n, 1 if "slow" in name else repeat)
        label = f"{labels.get(name, f'n={n} 3x256' + (' initial set' if name == 'init' else ''))} {method}"
        rows.append((f"{label}: seconds", r["s"], f"{r['status']}, horizon {r['T']}"))
        rows.append((f"{label}: peak RSS MB", r["rss_mb"], "MB"))
        rows.append((f"{label}: max x_bar", r["x_bar_max"], "bound"))
    return rows


if __name__ == "__main__":
    compare(__file__, sys.argv[1:], measure)
