"""initial.py's streamed free response: the same head as the stored powers, error bounds that
hold against exact rational arithmetic, bounds that contain simulated trajectories of loops that
need many blocks of terms, and no (T, n, n) array kept."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from nncert_cli.loop.initial import free_response
from nncert_cli.loop.transfer import BLOCK, T_MIN


def _loop(rng: np.random.Generator, n: int, rho: float, skew: float) -> np.ndarray:
    """A stable loop matrix of spectral radius rho; skew > 0 adds a strictly upper part (non-normal)."""
    M = rng.standard_normal((n, n)) + skew * np.triu(rng.standard_normal((n, n)), 1)
    return rho * M / max(np.abs(np.linalg.eigvals(M)))


def _stored_head(A: np.ndarray, C: np.ndarray, c: np.ndarray, r: np.ndarray, T: int) -> np.ndarray:
    """max_{t<T} |C A^t c| + |C A^t| r with every power formed and kept (A^t = A^(t-1) A)."""
    powers = [np.eye(A.shape[0])]
    for _ in range(T - 1):
        powers.append(powers[-1] @ A)
    G = C @ np.array(powers)
    return (np.abs(G @ c) + np.abs(G) @ r).max(axis=0)


@pytest.mark.parametrize("seed, n, rho, skew", [(0, 4, 0.9, 0.0), (1, 12, 0.97, 3.0), (2, 30, 0.995, 1.0)])
def test_streamed_head_equals_the_stored_powers(seed, n, rho, skew):
    rng = np.random.default_rng(seed)
    A = _loop(rng, n, rho, skew)
    C = np.vstack([np.eye(n), rng.standard_normal((3, n))])
    c, r = rng.standard_normal(n), np.abs(rng.standard_normal(n))
    fr = free_response(A, C, c, r)
    assert fr.T >= T_MIN and fr.T % BLOCK == 0
    ref = _stored_head(A, C, c, r, fr.T)
    # Two float evaluations of the same powers (blocks A^j A^(kB) here, successive products in
    # the reference) differ by rounding only: a few hundred ulps of the head's size at most.
    np.testing.assert_allclose(fr.head, ref, rtol=1e-11, atol=1e-13 * ref.max())
    # The terms computed again for `support` are the stream's own: their maximum is abs_G, and
    # support with L = I is bound() (summaries) to rounding of the final products.
    G, abs_G = fr.terms()
    np.testing.assert_array_equal(abs_G, fr.abs_G)
    np.testing.assert_allclose(fr.support(np.eye(C.shape[0])), fr.bound(), rtol=1e-13)


def test_no_array_of_the_horizon_is_kept():
    # rho = 0.995: the free response needs T = 2048 terms; the stored version kept (T, n, n)
    # powers, their (T, n, n) error bounds and (T, n_out, n) outputs.
    rng = np.random.default_rng(3)
    n = 20
    A = _loop(rng, n, 0.995, 1.0)
    fr = free_response(A, np.eye(n), np.ones(n), np.ones(n))
    assert fr.T >= 8 * BLOCK
    sizes = [v.size for v in vars(fr).values() if isinstance(v, np.ndarray)]
    assert max(sizes) <= n * n  # nothing of the horizon's length
    assert not fr._terms  # the terms are computed only when support asks
    fr.support(np.ones((1, n)), slice(0, n))
    assert list(fr._terms) == [(0, n, None)]


def _exact_powers(A: np.ndarray, T: int) -> list[list[list[Fraction]]]:
    n = A.shape[0]
    Af = [[Fraction(float(x)) for x in row] for row in A]
    P = [[Fraction(int(i == j)) for j in range(n)] for i in range(n)]
    out = [P]
    for _ in range(T - 1):
        P = [[sum(P[i][k] * Af[k][j] for k in range(n)) for j in range(n)] for i in range(n)]
        out.append(P)
    return out


@pytest.mark.parametrize("seed, skew", [(4, 0.0), (5, 4.0)])
def test_error_bounds_hold_against_exact_arithmetic(seed, skew):
    """err_G >= |fl(C A^t) - C A^t| for every head term and the head itself within its error of
    the exact maximum: checked with rational arithmetic over every head term (T >= 2 blocks)."""
    rng = np.random.default_rng(seed)
    n = 3
    A = _loop(rng, n, 0.98, skew)
    C = np.vstack([np.eye(n), rng.standard_normal((2, n))])
    c, r = rng.standard_normal(n), np.abs(rng.standard_normal(n))
    fr = free_response(A, C, c, r)
    assert fr.T >= 2 * BLOCK  # the running A^(kB) and its error enter
    G, _ = fr.terms()
    exact = _exact_powers(A, fr.T)
    Cf = [[Fraction(float(x)) for x in row] for row in C]
    cf = [Fraction(float(x)) for x in c]
    rf = [Fraction(float(x)) for x in r]
    head_exact = [Fraction(0)] * C.shape[0]
    worst = 0.0  # largest |G - exact| / err_G seen: below 1 where the bound holds
    for t, P in enumerate(exact):
        CP = [[sum(Cf[i][k] * P[k][j] for k in range(n)) for j in range(n)] for i in range(C.shape[0])]
        for i in range(C.shape[0]):
            value = abs(sum(CP[i][j] * cf[j] for j in range(n))) + sum(abs(CP[i][j]) * rf[j] for j in range(n))
            head_exact[i] = max(head_exact[i], value)
            for j in range(n):
                gap = abs(Fraction(float(G[t, i, j])) - CP[i][j])
                if gap:
                    assert gap <= Fraction(float(fr.err_G[i, j])), (t, i, j)
                    worst = max(worst, float(gap / Fraction(float(fr.err_G[i, j]))))
    bound = fr.bound()
    for i in range(C.shape[0]):
        assert Fraction(float(bound[i])) >= head_exact[i]
    # The tail is below the head here, so the bound is the exact head plus rounding terms and
    # the 1e-9 outward rounding: no more than 1e-8 above it.
    assert np.all(np.abs(C) @ fr.tail_v <= fr.head)
    np.testing.assert_array_less(bound, np.array([float(h) for h in head_exact]) * (1 + 1e-8))
    assert 0.0 < worst < 1.0  # some terms carry rounding, all within their bound


@pytest.mark.parametrize("seed, n, rho, skew", [(6, 6, 0.99, 2.0), (7, 10, 0.98, 0.0)])
def test_bounds_contain_trajectories_from_the_set(seed, n, rho, skew):
    """Every vertex of the initial box and random points in it, simulated far beyond T (slow
    loops: several blocks of terms), stay inside the bound; the bound is attained to 1e-6 by the
    vertices (the head is exact up to rounding when the tail is below it)."""
    rng = np.random.default_rng(seed)
    A = _loop(rng, n, rho, skew)
    C = np.vstack([np.eye(n), rng.standard_normal((2, n))])
    c, r = 0.3 * rng.standard_normal(n), np.abs(rng.standard_normal(n))
    fr = free_response(A, C, c, r)
    assert fr.T > BLOCK
    bound = fr.bound()
    signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * n)).reshape(n, -1).T
    inside = rng.uniform(-1.0, 1.0, (256, n))
    x = c + np.vstack([signs, inside]) * r
    peak = np.abs(x @ C.T).max(axis=0)
    for _ in range(20 * fr.T):
        x = x @ A.T
        peak = np.maximum(peak, np.abs(x @ C.T).max(axis=0))
    assert np.all(peak <= bound)
    assert np.all(bound <= peak * (1 + 1e-6) + 1e-12)
