"""qc past one ellipsoid: an intersection of invariant ellipsoids sharing the neuron bounds.

docs/method.md, "Quadratic constraints, proved exactly", "Past one ellipsoid".

One ellipsoid must cover the loop's linear and saturated regimes at once, and the output clip's
switching range over it sets how weak the clip's constraints are. Here the set is an
intersection X = E_0 n E_1 n ... of ellipsoids E_j = {xi' P_j xi <= 1}: E_0 minimises the
limits (qc's objective), each further E_j the support of one clipped output's pre-activation
(its rows in xi, through the switching hidden neurons' lines). Every E_j has its own
S-procedure LMI (qc.py) with the same constraint rows, built from one set of neuron bounds
[l, u] that must hold over X: an upper bound of a row over X is the smallest of the E_j's
support functions. Sound by induction on t: if xi_t lies in every E_j, every neuron's bounds
hold at xi_t (each was proved over X), so the quadratic constraints hold, and each E_j's own
LMI (which assumes only those constraints and xi_t in E_j) gives xi_t+1 in E_j; the initial
set lies in every E_j. The fixed point is qc's: tighter bounds from X, tighter constraints,
smaller ellipsoids, until the bounds each round assumes contain the ranges over the X it finds.
"""

from __future__ import annotations

import numpy as np

from nncert_cli.certificates import exact, qc
from nncert_cli.loop.problem import Certificate
from nncert_cli.types import Vector

__all__ = ["MAX_ELLIPSOIDS", "intersection", "verify"]

MAX_ELLIPSOIDS = 3  # E_0 and up to two clip directions: each costs one SDP search per round
DESCENT = 3  # rounds of tighter bounds tried once the bounds hold
SHRINK = 0.99  # a descending round is kept where it shrinks E_0's objective by 1% or more
# Past these the climb has left the limits behind, and each round's SDP grows by minutes:
MAX_NONLINEAR = 12  # switching + smooth neurons (qc's own cap is 24)
RUNAWAY = 16.0  # E_0's objective t: its support 4x the limits (or the linear loop's l1 sizes)


def _directions(lf: qc._Lifted) -> list[Vector]:
    """Unit directions in xi of the switching clip neurons' pre-activations, one per direction up
    to its sign (relu(v - hi) and relu(lo - v) share one), at most MAX_ELLIPSOIDS - 1."""
    if lf.clip is None:
        return []
    layer, _ = lf.clip
    out: list[Vector] = []
    for ph in lf.phis:
        if ph.layer != layer:
            continue
        d = np.asarray(lf.eliminate(lf.pad(ph.Z))[0, : lf.n], dtype=np.float64)
        norm = float(np.linalg.norm(d))
        if not norm > 0.0:
            continue
        d = d / norm
        if all(abs(abs(float(d @ e)) - 1.0) > 1e-9 for e in out):
            out.append(d)
    return out[: MAX_ELLIPSOIDS - 1]


def _fixed_point(ctx: qc._Context, bounds: qc.Bounds, margin: float, hints: dict[int, float]):
    """(solutions, bounds, rounds) or (None, reason, rounds): qc's fixed point, one SDP per E_j,
    then descending: once the bounds hold, the ranges found (widened) are tighter bounds to try,
    kept while they hold and shrink E_0 (the fixed point climbs in steps and overshoots)."""
    best, tries = None, 0
    for rnd in range(1, qc.ROUNDS + DESCENT + 1):
        found = _round(ctx, bounds, margin, hints, rnd, rebuild=best is None)
        if isinstance(found, str):
            return (best[0], best[1], rnd) if best is not None else (None, found, rnd)
        sols, new, ok = found
        if best is not None:
            tries += 1
            if not ok or sols[0].t > SHRINK * best[0][0].t:
                return best[0], best[1], rnd
        if ok:
            best = (sols, bounds)
        if best is not None and tries >= DESCENT:
            return best[0], best[1], rnd
        if best is None and rnd >= qc.ROUNDS:
            break
        bounds = new
    if best is not None:
        return best[0], best[1], qc.ROUNDS + DESCENT
    return None, f"the neuron bounds did not settle in {qc.ROUNDS} rounds", qc.ROUNDS


def _round(ctx: qc._Context, bounds: qc.Bounds, margin: float, hints: dict[int, float], rnd: int, rebuild: bool):
    """One round: (solutions, the next bounds, whether these bounds hold over the set), or a reason.
    With `rebuild`, a measurement range past the float error's assumption rebuilds the channels."""
    n, k = ctx.problem.plant.n, ctx.loop.bound.size
    lf = qc._lift(ctx.net, ctx.loop.input_rows(qc._Float), qc._Float, n, k, bounds)
    if len(lf.phis) > MAX_NONLINEAR:
        return f"more than {MAX_NONLINEAR} neurons switch over the ellipsoids (round {rnd})"
    rows = qc._rows(lf)
    objectives = [ctx.objective] + [[(d, 1.0)] for d in _directions(lf)]
    sols = []
    for j, objective in enumerate(objectives):
        sdp = qc._SDP(lf, ctx.loop, rows, objective, ctx.vertices, ctx.rho)
        sdp.margin.value = margin
        # Every E_j has the same LMI: E_0's lambda is feasible for each, so their search starts there.
        sol = sdp.best(hints.get(j) if j == 0 else sols[0].lam)
        if sol is None and j > 0:  # the solver failed on a feasible problem: X is one ellipsoid fewer
            continue
        if sol is None:
            return f"no invariant ellipsoid: the SDP was infeasible at every lambda tried (round {rnd})"
        hints[j] = sol.lam
        sols.append(sol)
    try:
        Pinv = tuple(np.linalg.inv(s.P) for s in sols)
    except np.linalg.LinAlgError:
        return f"a solver's P is singular (round {rnd})"
    if not all(np.all(np.isfinite(Q)) for Q in Pinv):
        return f"a solver's P is not finite or singular (round {rnd})"
    new, ok = qc._next_bounds(lf, ctx.net, bounds, Pinv)
    e_lo, e_hi = qc._ranges(lf, ctx.loop.input_rows(qc._Float), Pinv)
    e_bar = np.maximum(-e_lo, e_hi)
    if not np.all(e_bar <= ctx.loop.e_mag):
        if rebuild:
            ctx.loop = qc._channels(ctx.problem, ctx.setup, 2.0 * e_bar, ctx.loop.S)
        ok = False
    if not ok and sols[0].t > RUNAWAY:
        return f"the neuron bounds run away: E_0 is {np.sqrt(sols[0].t):.1f}x past its objective (round {rnd})"
    return sols, new, ok


def verify(ctx: qc._Context, sols: list[qc._Solution], bounds: qc.Bounds) -> tuple[str | None, dict]:
    """Prove the rounded answers exactly: each E_j's LMI, every neuron's bounds and every limit
    over the intersection, the initial set inside each E_j. (None, bounds) or (the failed claim, {})."""
    try:
        proved = []
        for j, sol in enumerate(sols):
            try:
                proved.append(qc._prove_invariance(ctx, sol, bounds))
            except qc._Failed as exc:
                raise qc._Failed(f"E_{j}: {exc}") from None
        Pinv = tuple(exact.inverse(Pf) for Pf, _ in proved)
        lf = proved[0][1]  # the lifted loop depends on the bounds only, not on P
        qc._prove_neurons(ctx, lf, bounds, Pinv)
        Pinv_f = tuple(np.linalg.inv((s.P + s.P.T) / 2.0) for s in sols)
        bars = qc._prove_bounds(ctx, Pinv_f, bounds, lf, Pinv)
        for Pf, _ in proved:
            qc._prove_initial(ctx, Pf)
    except qc._Failed as exc:
        return str(exc), {}
    return None, bars


def intersection(ctx: qc._Context | Certificate, result) -> Certificate | None:
    """The certificate of an intersection of ellipsoids, or None where it adds nothing to one
    ellipsoid (no clip, or no clip neuron switching over the set found)."""
    if isinstance(ctx, Certificate) or not ctx.net.clipped:
        return None
    bounds, hints, rounds = qc._at_equilibrium(ctx.net), {}, 0
    for margin in (qc.MARGIN, 10 * qc.MARGIN, 100 * qc.MARGIN):
        sols, found, used = _fixed_point(ctx, bounds, margin, hints)
        rounds += used
        if sols is None:
            return qc.conclude(ctx, result, f"intersection of ellipsoids: {found}", {}, rounds, {})
        if len(sols) == 1:
            return None
        bounds = found
        failed, bars = verify(ctx, sols, bounds)
        if failed is None or "LMI" not in failed:
            break
    if failed is not None:
        return qc.conclude(ctx, result, f"exact check failed: {failed}", {}, rounds, {})
    extras = {"lambda": float(sols[0].lam), "switching": bounds.switching(), "ellipsoids": len(sols)}
    return qc.conclude(ctx, result, None, bars, rounds, extras)
