"""Derivative-free search over the linear part K for the largest certified attack level.

The certificate holds for any K with rho(A + B K C) < 1 (Section 3.3), so K is free to tune.
Nelder-Mead on the entries of K, scaled relative to the starting K, maximising w*(K) found by
bisection; K that does not stabilise the loop scores 0.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from nncert_cli.levels.bisection import largest_certified
from nncert_cli.loop.problem import Certificate
from nncert_cli.loop.transfer import closed_loop_matrix, spectral_radius
from nncert_cli.types import Matrix


@dataclass(frozen=True)
class KSearchResult:
    K: Matrix
    w_star: float  # at the tuned K (spec units, as returned by the bisection)
    K_start: Matrix
    w_start: float
    evaluations: int  # bisections run
    seconds: float


def tune_k(
    certify_with_k: Callable[[Matrix, float], Certificate],
    plant,
    K_start: Matrix,
    *,
    budget: int = 60,
    rel_tol: float = 1e-2,
) -> KSearchResult:
    """Maximise w*(K); certify_with_k(K, w) certifies at level w (spec units) with K fixed."""
    started = time.perf_counter()
    scale = np.abs(K_start) + 1e-3 * (np.abs(K_start).max() + 1e-12)
    cache: dict[bytes, float] = {}

    def level(K: Matrix) -> float:
        key = np.round(K, 12).tobytes()
        if key not in cache:
            if not spectral_radius(closed_loop_matrix(plant, K)) < 1.0:
                cache[key] = 0.0
            else:
                cache[key] = largest_certified(lambda w: certify_with_k(K, w), rel_tol=rel_tol).w_star
        return cache[key]

    def to_k(z: np.ndarray) -> Matrix:
        return K_start + scale * z.reshape(K_start.shape)

    w_start = level(K_start)
    # scipy.optimize costs 0.3 s to import: only the K search pays for it.
    from scipy.optimize import minimize

    res = minimize(
        lambda z: -level(to_k(z)),
        np.zeros(K_start.size),
        method="Nelder-Mead",
        options={"maxfev": budget, "initial_simplex": _simplex(K_start.size, 0.2), "xatol": 1e-3, "fatol": 1e-4},
    )
    K_best = to_k(res.x)
    w_best = level(K_best)
    if w_best < w_start:
        K_best, w_best = K_start, w_start
    return KSearchResult(
        K=K_best,
        w_star=w_best,
        K_start=K_start,
        w_start=w_start,
        evaluations=len(cache),
        seconds=time.perf_counter() - started,
    )


def _simplex(dim: int, step: float) -> np.ndarray:
    return np.vstack([np.zeros(dim), step * np.eye(dim)])
