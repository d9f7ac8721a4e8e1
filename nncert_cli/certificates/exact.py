"""Exact rational arithmetic for checking a solver's answer (docs/method.md, "Quadratic constraints").

A conic solver returns floats that satisfy its constraints only up to its tolerance. Every float
is a rational number (a dyadic one), so the rounded answer can be checked exactly: the matrices
are rebuilt in `fractions.Fraction` from the very floats that will be claimed, and positive
definiteness is decided by the pivots of an exact LDL' factorisation (Sylvester: a symmetric
matrix is positive definite if and only if every pivot of its elimination without pivoting is
positive). Nothing here rounds, so a check passes only if the claim is true.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np

__all__ = [
    "FractionArray",
    "fractions",
    "inverse",
    "is_positive_definite",
    "quadratic_at_most",
]

FractionArray = np.ndarray  # dtype=object, every entry a Fraction

_to_fraction = np.vectorize(Fraction, otypes=[object])


def fractions(a) -> FractionArray:
    """The exact value of every float (or int, or Fraction) in `a`, as an object array of Fractions.

    Raises ValueError for a non-finite entry: infinity and NaN are not numbers to prove with.
    """
    arr = np.asarray(a)
    if arr.dtype != object and not np.all(np.isfinite(arr)):
        raise ValueError("a non-finite number cannot enter an exact check")
    if arr.size == 0:
        return np.zeros(arr.shape, dtype=object)
    return _to_fraction(arr)


def is_positive_definite(M: FractionArray) -> tuple[bool, int]:
    """(True, -1) if the symmetric matrix M is positive definite, else (False, k) with k the
    first pivot of its exact LDL' factorisation that is not positive.

    M must be exactly symmetric (it is checked): the test is about the quadratic form, and a
    non-symmetric array would be a bug in the caller, not a property of the claim.
    """
    A = np.array(M, dtype=object, copy=True)
    n = A.shape[0]
    if A.shape != (n, n):
        raise ValueError(f"expected a square matrix, got {A.shape}")
    if not np.all(A == A.T):
        raise ValueError("expected an exactly symmetric matrix")
    _check_exact(A)
    for k in range(n):
        pivot = A[k, k]
        if not pivot > 0:
            return False, k
        if k + 1 < n:
            col = A[k + 1 :, k]
            # Schur complement of the pivot: exact, and symmetric again.
            A[k + 1 :, k + 1 :] = A[k + 1 :, k + 1 :] - np.outer(col, col / pivot)
    return True, -1


def _check_exact(A: np.ndarray) -> None:
    """A float that slipped into an exact computation (int / int, a float constant) would make
    every later step rounded: refuse it."""
    if A.dtype != object or not all(isinstance(v, (Fraction, int)) for v in A.flat):
        raise TypeError("an exact check got a float: every entry must be a Fraction or an int")


def inverse(M: FractionArray) -> FractionArray:
    """The exact inverse of a nonsingular square matrix (Gauss-Jordan in Fractions)."""
    _check_exact(np.asarray(M))
    n = M.shape[0]
    aug = np.concatenate([np.array(M, dtype=object), fractions(np.eye(n))], axis=1)
    for k in range(n):
        rows = [i for i in range(k, n) if aug[i, k] != 0]
        if not rows:
            raise ZeroDivisionError("singular matrix")
        if rows[0] != k:
            aug[[k, rows[0]]] = aug[[rows[0], k]]
        aug[k] = aug[k] / aug[k, k]
        for i in range(n):
            if i != k and aug[i, k] != 0:
                aug[i] = aug[i] - aug[i, k] * aug[k]
    return aug[:, n:]


def quadratic_at_most(c: FractionArray, Q: FractionArray, t: Fraction) -> bool:
    """Exactly: sqrt(c' Q c) <= t, for Q positive semidefinite (the support function of the
    ellipsoid {x' P x <= 1} in direction c is sqrt(c' P^-1 c), so Q = P^-1)."""
    _check_exact(np.asarray(c, dtype=object))
    if not isinstance(t, (Fraction, int)):
        raise TypeError("an exact check got a float: t must be a Fraction")
    if t < 0:
        return False
    return c @ Q @ c <= t * t
