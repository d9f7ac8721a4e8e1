"""Benchmark: the tight-residual certificate (`--method tight`), its speed and how it grows.

    python benchmarks/bench_research.py [--quick]

1. the shipped cart-pole: one `tight` certificate at x_lim = 50 (target: under 30 s) and a
   bisection at x_lim = 50 (target: under 5 min), beside `support`;
2. the double integrator (specs/double-integrator.yaml): w* per limit for support, tight with
   K = the Jacobian at x*, and tight with the fitted K, with the time of each bisection;
3. growth with the state size n: chains of n integrators with an LQR gain carried by a ReLU
   network plus a random ReLU residual; for n = 4, 8, 12 with |x_0| <= 1, the largest level
   `tight` certifies against the smallest the `best` attack breaks (time of each search, the
   tiles of the certificate at the certified level);
4. growth with the number of switching neurons: the double-integrator LQR gain plus k neurons
   (0.4 / k) relu(a.y - b) whose kinks lie inside the reachable set.
All single-threaded; wall times on whatever machine runs it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import scipy.linalg

from nncert_cli.certificates.support import support_certificate
from nncert_cli.certificates.tight import tight_certificate
from nncert_cli.levels.bisection import largest_certified
from nncert_cli.levels.breaking import smallest_breaking_level
from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.problem import Limits, Problem
from nncert_cli.loop.setup import prepare
from nncert_cli.policy.network import make_policy
from nncert_cli.spec.loader import Spec, load_spec

ROOT = Path(__file__).resolve().parents[1]


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def cartpole(quick: bool) -> None:
    spec = load_spec(ROOT / "specs" / "cartpole.yaml").with_limit(50.0)
    setup = prepare(spec.problem)
    for w in (3.0, 3.7):
        cert, s = timed(lambda: tight_certificate(spec.with_w(w).problem, setup=setup))
        print(f"cart-pole x_lim 50, w = {w}: tight {cert.status}, tiles {cert.extras['tiles']}, {s:.2f} s")
    if quick:
        return
    for name, fn in (("support", support_certificate), ("tight", tight_certificate)):
        found, s = timed(lambda: largest_certified(lambda w: fn(spec.with_w(w).problem, setup=setup)))
        print(f"cart-pole x_lim 50: {name} w* = {found.w_star:.4f} ({found.evaluations} certificates, {s:.1f} s)")


def double_integrator(quick: bool) -> None:
    spec = load_spec(ROOT / "specs" / "double-integrator.yaml")
    setup = prepare(spec.problem)
    methods = {
        "support": lambda p: support_certificate(p, setup=setup),
        "tight, K = Jacobian": lambda p: tight_certificate(p, setup=setup, fit=False),
        "tight, fitted K": lambda p: tight_certificate(p, setup=setup),
    }
    for lim in (1.0, 2.0) if quick else (1.0, 2.0, 5.0):
        limited = spec.with_limit(lim)
        cells = []
        for name, fn in methods.items():
            found, s = timed(lambda: largest_certified(lambda w: fn(limited.with_w(w).problem)))
            cells.append(f"{name} {found.w_star:.4f} ({s:.1f} s)")
        print(f"double integrator, limit {lim:g}: " + "; ".join(cells))


def chain(n: int, seed: int = 0, width: int = 32) -> Problem:
    """n integrators in a chain (dt = 0.1), LQR gain carried through pass-through neurons, a
    random ReLU residual of amplitude about 0.02, attack on the first measurement."""
    rng = np.random.default_rng(seed)
    A = np.eye(n) + np.diag(np.full(n - 1, 0.1), 1)
    B = np.zeros((n, 1))
    B[-1, 0] = 0.1
    P = scipy.linalg.solve_discrete_are(A, B, np.eye(n), np.eye(1))
    K = -np.linalg.solve(np.eye(1) + B.T @ P @ B, B.T @ P @ A)
    W1 = np.vstack([K, rng.normal(size=(width, n))])
    b1 = np.concatenate([[50.0], rng.normal(size=width) * 0.2])
    W2 = np.hstack([[[1.0]], rng.normal(size=(1, width)) * 0.02 / np.sqrt(width)])
    policy = make_policy([(W1, b1), (W2, np.array([-50.0]))])
    D_w = np.zeros((n, 1))
    D_w[0, 0] = 1.0
    plant = make_plant(A, B, D_w=D_w)
    return Problem(plant, policy, Limits.none(plant), 0.05)


def switching(k: int, w: float = 0.5) -> Problem:
    """Double integrator, LQR gain plus k neurons (0.4 / k) relu(a_i.y - b_i) with kinks inside
    Y (the total slope they add stays 0.4, so every k is certifiable and only the cost grows)."""
    rng = np.random.default_rng(k)
    A = np.array([[1.0, 1.0], [0.0, 1.0]])
    B = np.array([[0.5], [1.0]])
    P = scipy.linalg.solve_discrete_are(A, B, np.eye(2), np.eye(1))
    K = -np.linalg.solve(np.eye(1) + B.T @ P @ B, B.T @ P @ A)
    a = rng.normal(size=(k, 2))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    W1 = np.vstack([K, a])
    b1 = np.concatenate([[50.0], -rng.uniform(0.05, 0.5, size=k)])
    W2 = np.hstack([[[1.0]], np.full((1, k), 0.4 / k)])
    plant = make_plant(A, B, D_w=[[1.0], [0.0]])
    return Problem(plant, make_policy([(W1, b1), (W2, np.array([-50.0]))]), Limits.none(plant), w)


def chain_spec(n: int, x_lim: float = 1.0) -> Spec:
    """chain(n) with the limit |x_0| <= x_lim, as a Spec (the attack level search takes one)."""
    problem = chain(n)
    limits = Limits.none(problem.plant)
    limits.x[0] = x_lim
    names = tuple(f"x{i}" for i in range(n))
    return Spec(
        f"chain-{n}",
        Problem(problem.plant, problem.policy, limits, problem.w_inf),
        1.0,
        "1",
        names,
        ("x", 0),
        Path("chain"),
        None,
    )


def chain_levels(n: int) -> None:
    """The certified level against the attack's on a chain of n integrators, |x_0| <= 1."""
    spec = chain_spec(n)
    setup = prepare(spec.problem)
    found, s_cert = timed(
        lambda: largest_certified(lambda w: tight_certificate(spec.with_w(w).problem, setup=setup), rel_tol=0.01)
    )
    broken, s_att = timed(lambda: smallest_breaking_level(spec, method="best", rel_tol=0.01))
    tiles = found.certificate.extras.get("tiles", 0) if found.certificate is not None else 0
    gap = broken.w_break / found.w_star if broken.w_break and found.w_star > 0 else float("inf")
    print(
        f"chain of {n:2d} integrators, |x0| <= 1: tight w* = {found.w_star:.4f} ({found.evaluations} certificates, "
        f"{s_cert:.1f} s, {tiles} tiles at w*); best attack breaks at {broken.w_break:.4f} ({s_att:.1f} s); "
        f"gap {gap:.2f}"
    )


def growth(quick: bool) -> None:
    for n in (2, 3, 4) if quick else (2, 3, 4, 5, 6):
        cert, s = timed(lambda: tight_certificate(chain(n)))
        print(f"chain of {n} integrators: tight {cert.status}, tiles {cert.extras['tiles']}, {s:.2f} s")
    for n in (4,) if quick else (4, 8, 12):
        chain_levels(n)
    for k in (1, 4, 16) if quick else (1, 2, 4, 8, 16, 32, 64):
        cert, s = timed(lambda: tight_certificate(switching(k)))
        print(f"{k:2d} switching neurons: tight {cert.status}, tiles {cert.extras['tiles']}, {s:.2f} s")


THREADS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def main() -> None:
    if any(os.environ.get(name) != "1" for name in THREADS):
        # One BLAS thread, as every number here is reported: the thread count is read when numpy
        # loads, so the script starts again with it set.
        os.execve(sys.executable, [sys.executable, *sys.argv], {**os.environ, **dict.fromkeys(THREADS, "1")})
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer cases, no cart-pole bisection")
    ap.add_argument("--only", choices=("cartpole", "double_integrator", "growth"), default=None)
    args = ap.parse_args()
    for name, fn in (("cartpole", cartpole), ("double_integrator", double_integrator), ("growth", growth)):
        if args.only in (None, name):
            fn(args.quick)


if __name__ == "__main__":
    main()
