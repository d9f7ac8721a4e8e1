"""Benchmark: attack time and strength (the peak each attack reaches), old and new side by side.

    python benchmarks/bench_attack.py [--tree OLD --tree NEW] [--seeds 12] [--repeat 3] [--quick]

Targets (issue 15): `best` under 1 s on the shipped cart-pole with the same strength: the same
or higher peaks on the shipped case and on the soundness suite's random specs
(tests/test_soundness.py's random_loop, T = 300, default settings: the peak of `best` on x[0]).
Only the public API is used (attack(), simulate(), montecarlo()), so any two trees can be
compared. Rows: wall times (medians over --repeat) and peaks (absolute, spec units for the
cart-pole); also 1M Monte Carlo steps (docs/reproduction.md quotes that row) and the wall time of
the whole `nncert attack` command on the shipped spec (a fresh process: start-up and imports too).
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _compare import NEUTRAL_CWD, compare, median_s  # noqa: E402


def _arg(name: str, default: int) -> int:
    return int(sys.argv[sys.argv.index(name) + 1]) if name in sys.argv else default


def _random_loop():
    import nncert_cli

    path = Path(nncert_cli.__file__).resolve().parents[1] / "tests" / "test_soundness.py"
    spec = importlib.util.spec_from_file_location("soundness_cases", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.random_loop


def measure() -> list[tuple[str, float, str]]:
    from nncert_cli.attacks.montecarlo import montecarlo
    from nncert_cli.attacks.search import attack
    from nncert_cli.loop.simulate import closed_loop, simulate
    from nncert_cli.spec.loader import default_spec_path, load_spec

    repeat, seeds = _arg("--repeat", 3), _arg("--seeds", 12)
    rows: list[tuple[str, float, str]] = []
    spec = load_spec(default_spec_path())
    loop = closed_loop(spec.problem)
    w = np.random.default_rng(0).uniform(-1, 1, (1, 2501, 1)) * spec.problem.w_inf
    rows.append(("simulate 1 x 2500 steps, cart-pole", median_s(lambda: simulate(loop, w), repeat)[0], "s"))
    mc_problem = spec.with_w(5.0).problem
    sec, mc = median_s(lambda: montecarlo(mc_problem, spec.watch, loop=loop, steps=1_000_000), repeat)
    rows.append((f"montecarlo 1,000,000 steps ({mc.trajectories} x {mc.horizon}), w=5", sec, "s"))
    w8 = np.repeat(w, 8, axis=0)
    rows.append(("simulate 8 x 2500 steps, cart-pole", median_s(lambda: simulate(loop, w8), repeat)[0], "s"))
    for level in (1.0, 5.0):
        case = spec.with_w(level)
        for method in ("sign", "pgd", "best"):
            sec, res = median_s(lambda: attack(case.problem, case.watch, method, loop=loop), repeat)
            rows.append((f"{method} cart-pole w={level:g}: seconds", sec, "s"))
            rows.append((f"{method} cart-pole w={level:g}: peak", res.max_deviation / spec.scale, "peak"))
    quantised = Path(default_spec_path()).resolve().parents[2] / "specs" / "cartpole-quantised.yaml"
    if quantised.exists():  # the shipped quantised policy: a noisy objective, where pgd matters
        q = load_spec(quantised)
        sec, res = median_s(lambda: attack(q.problem, q.watch, "best"), 1)
        rows.append(("best cart-pole-quantised w=1: seconds", sec, "s"))
        rows.append(("best cart-pole-quantised w=1: peak", res.max_deviation / q.scale, "peak"))
    shipped = Path(default_spec_path()).resolve().parents[2] / "specs" / "cartpole.yaml"
    if shipped.exists():  # the whole command, start-up included, in a fresh process
        cmd = [sys.executable, "-m", "nncert_cli", "attack", str(shipped), "--w", "1", "--method", "best"]
        run = lambda: subprocess.run(cmd, capture_output=True, cwd=NEUTRAL_CWD, check=False)  # noqa: E731
        sec, done = median_s(run, repeat)
        if done.returncode == 0:
            rows.append(("nncert attack cartpole.yaml --w 1 --method best: wall seconds", sec, "s"))
    if "--quick" not in sys.argv:
        random_loop = _random_loop()
        total = 0.0
        for seed in range(seeds):
            problem = random_loop(seed)
            sec, res = median_s(lambda: attack(problem, ("x", 0), "best", T=300), 1)
            total += sec
            rows.append((f"best random spec {seed:2d} (T=300): peak", res.max_deviation, "peak"))
        rows.append((f"best on {seeds} random specs (T=300): total seconds", total, "s"))
    return rows


if __name__ == "__main__":
    compare(__file__, sys.argv[1:], measure)
