"""Benchmark: Monte Carlo (vectorised vs a per-step loop, same run), the sign attack, pgd and best.

    python benchmarks/bench_attack.py [SPEC] [--w 5] [--repeat 3] [--loop-steps 20000] [--full-loop]

Targets (issue 4): 1M Monte Carlo steps with a 16-16 policy under 1 s; the sign attack at
T = 2500 under 0.2 s. The per-step loop (one trajectory, one policy call per step, what a plain
simulation does) runs --loop-steps steps and is extrapolated to the Monte Carlo's step count,
unless --full-loop runs all of them. Also: one gradient of the attack objective at T = 2500 by
the adjoint recursion and by torch autograd through the whole simulation.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from nncert_cli.attack import T_DEFAULT, AttackSettings, _Runner, attack, sign_pattern
from nncert_cli.certify import prepare
from nncert_cli.montecarlo import montecarlo
from nncert_cli.simulate import closed_loop
from nncert_cli.spec import default_spec_path, load_spec


def timed(fn, repeat: int):
    """(median seconds, last result) over `repeat` runs."""
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def per_step_loop(spec, loop, steps: int, seed: int = 0) -> float:
    """One trajectory, one step at a time: the baseline the vectorised Monte Carlo replaces."""
    P, policy, w_inf = loop.plant, loop.policy, spec.problem.w_inf
    rng = np.random.default_rng(seed)
    x = loop.x0.copy()
    signal, index = spec.watch
    peak = 0.0
    for _ in range(steps):
        w = w_inf * rng.uniform(-1.0, 1.0, P.q)
        y = P.C @ x + P.D_w @ w
        u = policy(y)
        x = P.A @ x + P.B @ u + P.B_w @ w
        z = {"x": x, "y": y, "u": u}[signal][index]
        peak = max(peak, abs(z))
    return peak


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("spec", nargs="?", default=str(default_spec_path()))
    parser.add_argument("--w", type=float, default=5.0, help="attack level (spec units)")
    parser.add_argument("--steps", type=int, default=1_000_000, help="Monte Carlo steps")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--loop-steps", type=int, default=20_000, help="steps of the per-step baseline")
    parser.add_argument("--full-loop", action="store_true", help="run the per-step baseline for all --steps")
    parser.add_argument("--pgd-steps", type=int, default=AttackSettings.pgd_steps)
    args = parser.parse_args()

    spec = load_spec(args.spec).with_w(args.w)
    problem, scale = spec.problem, spec.scale
    loop = closed_loop(problem)
    sizes = "-".join(str(W.shape[0]) for W, _ in spec.policy.layers[:-1])
    print(f"spec {args.spec} (policy {sizes}), w = {args.w:g} ({spec.unit}), watched {spec.watch_label()}")
    rows: list[tuple[str, float, str]] = []

    mc_s, mc = timed(lambda: montecarlo(problem, spec.watch, loop=loop, steps=args.steps), args.repeat)
    rows.append(
        (
            f"montecarlo {args.steps:,} steps ({mc.trajectories} x {mc.horizon}, numpy)",
            mc_s,
            f"std {mc.std / scale:.3g}, max {mc.max_abs / scale:.3g}",
        )
    )
    loop_steps = args.steps if args.full_loop else min(args.loop_steps, args.steps)
    t = time.perf_counter()
    per_step_loop(spec, loop, loop_steps)
    loop_s = (time.perf_counter() - t) * args.steps / loop_steps
    what = "measured" if loop_steps == args.steps else f"{loop_steps:,} steps measured, extrapolated"
    rows.append((f"per-step loop, {args.steps:,} steps ({what})", loop_s, f"{loop_s / mc_s:.0f}x slower"))

    K_d = prepare(problem).K_d
    pat_s, _ = timed(lambda: sign_pattern(spec.plant, K_d, spec.watch, T_DEFAULT), 5)
    rows.append((f"sign pattern only (impulse response, T = {T_DEFAULT})", pat_s, ""))
    sign_s, sign = timed(lambda: attack(problem, spec.watch, "sign", loop=loop), 5)
    rows.append(
        (
            f"sign attack, T = {T_DEFAULT} (incl. equilibrium, K_d, simulation)",
            sign_s,
            f"max {sign.max_deviation / scale:.4g}",
        )
    )

    run = _Runner(problem, loop, spec.watch, K_d, T_DEFAULT, AttackSettings())
    scored = run.evaluate({"sign": problem.w_inf * sign_pattern(spec.plant, K_d, spec.watch, T_DEFAULT)})
    objective = run._objective(scored)
    adj_s, g_adj = timed(lambda: run._adjoint(scored, *objective), 3)
    torch_s, g_torch = timed(lambda: run._torch_gradient(scored, *objective), 1)
    diff = float(np.abs(g_adj - g_torch).max() / np.abs(g_torch).max())
    rows.append((f"one gradient, adjoint (numpy), T = {T_DEFAULT}", adj_s, f"rel. diff to autograd {diff:.1e}"))
    rows.append((f"one gradient, torch autograd, T = {T_DEFAULT}", torch_s, f"{torch_s / adj_s:.0f}x the adjoint"))

    settings = AttackSettings(pgd_steps=args.pgd_steps)
    pgd_s, pgd = timed(lambda: attack(problem, spec.watch, "pgd", loop=loop, settings=settings), 1)
    rows.append((f"pgd, {args.pgd_steps} steps x 2 chains", pgd_s, f"max {pgd.max_deviation / scale:.4g}"))
    best_s, best = timed(lambda: attack(problem, spec.watch, "best", loop=loop, settings=settings), 1)
    rows.append(("best (signs, square waves, adjoint iteration, pgd)", best_s, f"max {best.max_deviation / scale:.4g}"))

    width = max(len(r[0]) for r in rows)
    print(f"{'what':{width}s}  {'seconds':>9s}  note")
    for name, seconds, note in rows:
        print(f"{name:{width}s}  {seconds:9.3f}  {note}")
    print(
        f"targets: montecarlo {'OK' if mc_s < 1.0 else 'MISSED'} (< 1 s), "
        f"sign attack {'OK' if sign_s < 0.2 else 'MISSED'} (< 0.2 s); "
        f"sign / Monte Carlo max = {sign.max_deviation / mc.max_abs:.1f}"
    )


if __name__ == "__main__":
    main()
