"""What to tell a user beside a certificate: a cheaper method whose bounds are far tighter at the
same level, and which nonlinearity a failed certificate ran into.

A sound certificate may still be useless: alg1's box can converge to bounds of 1e22 where the
support function of the same loop proves 0.3 (both are proofs; the box iteration's contraction
was close to 1). So a certified answer whose bounds lie far beyond what the loop's linear part
drives (with K_d, the residual left out) is compared with the other cheap methods at the same
level, and the answer names the one to use.
"""

from __future__ import annotations

import numpy as np

from nncert_cli.loop.problem import Certificate, Problem
from nncert_cli.loop.setup import Setup, deviation_bounds, stable_response

__all__ = ["tighter_method"]

FAR = 100.0  # bounds this many times another's (or the linear loop's) are "far beyond"
CHEAP = ("alg1", "support")  # compared, at one CROWN pass per iteration each


def linear_reference(problem: Problem, setup: Setup) -> np.ndarray | None:
    """The state deviations the loop's linear part (K_d) drives with no residual: what any useful
    certificate is of the order of. None where K_d does not stabilise the loop."""
    plant, eq = problem.plant, setup.equilibrium
    K = setup.K_d
    resp = stable_response(plant, K)
    if resp is None:
        return None
    xi_bar, _, _ = deviation_bounds(resp, problem.w_bar, np.zeros(plant.m), plant.Gamma @ eq.a_bound, eq.r_bound)
    return np.abs(eq.x_star) + xi_bar


def tighter_method(problem: Problem, setup: Setup, cert: Certificate, methods: dict) -> dict | None:
    """{"method", "factor", "x_bar"} for the cheap method whose certificate at this level has
    bounds FAR or more times tighter than `cert`'s (on the state component where `cert` is
    loosest against the linear reference), or None. Only run when `cert` is certified and its
    bounds are FAR beyond the linear reference."""
    if not cert.certified:
        return None
    ref = linear_reference(problem, setup)
    if ref is None or not np.all(np.isfinite(cert.x_bar)):
        return None
    with np.errstate(divide="ignore", invalid="ignore"):
        excess = np.where(ref > 0, cert.x_bar / ref, np.where(cert.x_bar > 0, np.inf, 1.0))
    if not np.max(excess) >= FAR:
        return None
    i = int(np.argmax(excess))
    best = None
    for name in CHEAP:
        if name == cert.method or name not in methods:
            continue
        other = methods[name](problem, setup)
        if other.certified and other.x_bar[i] * FAR <= cert.x_bar[i]:
            factor = float(cert.x_bar[i] / max(other.x_bar[i], np.finfo(float).tiny))
            if best is None or factor > best["factor"]:
                best = {"method": name, "factor": factor, "state": i, "x_bar": other.x_bar}
    return best
