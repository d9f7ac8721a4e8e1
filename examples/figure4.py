"""Figures 4a and 4b: the designed attack against random ones, on the same loop, at one level.

A random (Monte Carlo) attack runs before 100 s and after 150 s; the paper's sign attack,
designed for T = 2,500 steps (tau = 0.02 s, so 50 s), runs between. Figure 4a shows the attack
sequence, 4b the pole angle: the designed attack excites the loop's resonance and drives the
angle several times further than any random phase does. The script also prints the numbers of
Section 5.1 (Monte Carlo over 1M steps: mean, std, max of the angle; the sign attack's peak).

    python examples/figure4.py [SPEC] [--w 5] [--dist uniform] [--seed 0] [--plant linear]
                               [--out docs/figures]

SPEC defaults to the shipped cart-pole spec; levels and angles are in its units (0.014 deg).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from nncert_cli.attacks.montecarlo import montecarlo
from nncert_cli.attacks.search import T_DEFAULT, attack, sign_pattern
from nncert_cli.loop.setup import prepare
from nncert_cli.loop.simulate import closed_loop, simulate
from nncert_cli.spec.loader import default_spec_path, load_spec

# The figures of docs/, wherever the script is run from.
FIGURES = Path(__file__).resolve().parent.parent / "docs" / "figures"

TAU = 0.02  # s, the cart-pole's sampling time (Appendix B)
BEFORE, AFTER = 100.0, 50.0  # s of random attack before and after the designed one


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("spec", nargs="?", default=str(default_spec_path()))
    parser.add_argument("--w", type=float, default=5.0, help="attack level (spec units)")
    parser.add_argument("--dist", choices=("uniform", "sign"), default="uniform", help="the random attack")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--plant", choices=("linear", "nonlinear"), default="linear")
    parser.add_argument("--mc-steps", type=int, default=1_000_000, help="steps of the Monte Carlo numbers")
    parser.add_argument("--out", default=str(FIGURES))
    args = parser.parse_args()
    started = time.perf_counter()

    spec = load_spec(args.spec).with_w(args.w)
    problem, scale = spec.problem, spec.scale
    signal, index = spec.watch
    loop = closed_loop(problem, plant=args.plant, simulator=spec.simulator)
    T = T_DEFAULT
    n_before, n_after = round(BEFORE / TAU), round(AFTER / TAU)

    # The attack sequence: random | sign attack w[0..T-1] (its last entry w[T] only feeds y[T]) | random.
    rng = np.random.default_rng(args.seed)
    q = spec.plant.q

    def random_phase(steps: int) -> np.ndarray:
        unit = rng.uniform(-1, 1, (steps, q)) if args.dist == "uniform" else rng.choice([-1.0, 1.0], (steps, q))
        return problem.w_inf * unit

    designed = problem.w_inf * sign_pattern(spec.plant, prepare(problem).K_d, spec.watch, T)[:T]
    w = np.concatenate([random_phase(n_before), designed, random_phase(n_after)])
    traj = simulate(loop, w)
    z = traj.signal(signal)[0, :, index] / spec.unit_of(signal)
    t_w = np.arange(w.shape[0]) * TAU
    t_z = np.arange(z.size) * TAU
    before = t_z < BEFORE
    designed_phase = (t_z >= BEFORE) & (t_z <= BEFORE + T * TAU)

    # Section 5.1's numbers: 1M steps of Monte Carlo against the sign attack from the equilibrium.
    mc = montecarlo(problem, spec.watch, loop=loop, steps=args.mc_steps, dist=args.dist, seed=args.seed)
    sign = attack(problem, spec.watch, "sign", T=T, loop=loop)
    label = spec.watch_label()
    print(f"{spec.name}: level {args.w:g} ({spec.unit}), {args.plant} plant, watched {label}")
    print(
        f"  Monte Carlo ({args.dist}, {mc.steps:,} steps, seed {args.seed}): mean {mc.mean / scale:.3g}, "
        f"std {mc.std / scale:.3g}, max |{label}| {mc.max_abs / scale:.3g}   (paper: 0, 1.1, 5.2)"
    )
    print(
        f"  sign attack (T = {T}): max |{label}| {sign.max_deviation / scale:.3g}   (paper: 31.4); "
        f"{sign.max_deviation / mc.max_abs:.1f}x Monte Carlo's max, "
        f"{(sign.max_deviation - abs(mc.mean)) / mc.std:.0f} std"
    )
    print(
        f"  in the figure: max |{label}| {np.abs(z[before]).max():.3g} before {BEFORE:g} s (random), "
        f"{np.abs(z[designed_phase]).max():.3g} between {BEFORE:g} and {BEFORE + T * TAU:g} s (designed)"
    )

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, (t, values, ylabel, color) in {
        "figure4a": (t_w, w[:, 0] / scale, f"attack w ({spec.unit})", "tab:blue"),
        "figure4b": (t_z, z, f"{label} ({spec.unit})", "tab:red"),
    }.items():
        fig, ax = plt.subplots(figsize=(7.0, 3.2))
        ax.plot(t, values, lw=0.4, color=color)
        ax.axvspan(BEFORE, BEFORE + T * TAU, color="k", alpha=0.07, lw=0)
        ax.set_xlabel("time (s)")
        ax.set_ylabel(ylabel)
        ax.set_xlim(0, t[-1])
        ax.set_title(
            f"{'Attack' if name == 'figure4a' else 'Pole angle'}: random before {BEFORE:g} s and after "
            f"{BEFORE + T * TAU:g} s, designed between (level {args.w:g})",
            fontsize=9,
        )
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / f"{name}.png", dpi=130)
        plt.close(fig)
        print(f"  wrote {out / name}.png")
    print(f"  ({time.perf_counter() - started:.1f} s)")


if __name__ == "__main__":
    main()
