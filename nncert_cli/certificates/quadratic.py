"""The `qc` method: which quadratic-constraint form answers for a loop.

One ellipsoid with a constraint per switching or smooth neuron (qc.py) where the network is
narrow; one LMI per CROWN tile (qc_tiles.py) or an affine map with a remainder (qc_grouped.py)
where it is wide; an intersection of ellipsoids (qc_shapes.py) where one ellipsoid fails with the
output clip switching. Every form's answer is proved exactly before it is returned.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from nncert_cli.certificates import qc
from nncert_cli.certificates.qc_grouped import solve_grouped
from nncert_cli.certificates.qc_shapes import intersection
from nncert_cli.certificates.qc_tiles import solve_tiled
from nncert_cli.loop.problem import INCONCLUSIVE, Certificate, Problem, answers
from nncert_cli.loop.setup import Setup, prepare

__all__ = ["MAX_TILED_INPUTS", "qc_certificate"]

# The tiled form's tiles cover the box of the network's inputs: with each input the tiles a
# clip's gap needs multiply, and so do the rows paired on each. Measured: 2 inputs certify in
# about a minute (DC motor, double integrator); 4 took 998 s and found nothing (cart-pole), 3
# and 6 did not finish in 30 min (ACC, quadrotor). `auto` does not start it past this.
MAX_TILED_INPUTS = 2


def _wide(ctx: qc._Context, result, form: str) -> Certificate:
    """The wide-network forms: 'tiles' (qc_tiles.py) or 'grouped' (qc_grouped.py)."""
    if form == "tiles":
        sol, pieces, failed, bars, rounds = solve_tiled(ctx)
        # every tile's clip neurons: `switching` counts those that switch, over all tiles
        bounds = qc.Bounds(*([x for pc in pieces for x in getattr(pc.bounds, f)] for f in ("kinds", "lo", "hi")))
        extras: dict = {"form": "tiles", "tiles": len(pieces)}
    else:
        sol, state, failed, bars, rounds = solve_grouped(ctx)
        bounds, extras = state.bounds, {"form": "grouped"}
    if sol is None:
        return qc.conclude(ctx, result, failed, {}, rounds, extras)
    if failed is not None:
        return qc.conclude(ctx, result, f"exact check failed: {failed}", {}, rounds, extras)
    extras.update({"lambda": float(sol.lam), "switching": bounds.switching()})
    return qc.conclude(ctx, result, None, bars, rounds, extras)


@np.errstate(over="ignore", invalid="ignore")
def qc_certificate(problem: Problem, *, setup: Setup | None = None, form: str = "auto") -> Certificate:
    """Certify with an invariant ellipsoid and local quadratic constraints, proved exactly; where
    one ellipsoid fails and the output clip switches, with an intersection of them (qc_shapes.py).

    form: 'neurons' (one constraint per switching / smooth neuron), 'tiles' (one LMI per CROWN
    tile of the measurement box, qc_tiles.py), 'grouped' (the network before its clip as an
    affine map with Jacobian sectors and a remainder bound, qc_grouped.py) or 'auto' (neurons
    up to qc.MAX_NONLINEAR Tanh / Sigmoid or switching neurons, tiles above for networks of at
    most MAX_TILED_INPUTS inputs).
    """
    if form not in ("auto", "neurons", "grouped", "tiles"):
        raise ValueError(f"form: expected auto, neurons, grouped or tiles, got {form!r}")
    setup = setup or prepare(problem)
    result = answers("qc", problem, setup.equilibrium, K=None, rho=None)
    ctx = qc._context(problem, setup, result)
    if isinstance(ctx, Certificate):
        return ctx
    smooth = qc._smooth(setup)
    wide = smooth > qc.MAX_NONLINEAR
    too_many = f"{smooth} Tanh / Sigmoid neurons, more than the {qc.MAX_NONLINEAR} the per-neuron form solves for"
    if form == "neurons" and wide:
        return result(INCONCLUSIVE, too_many, 0)
    inputs = setup.pi_tilde.n_in
    if form == "auto" and wide and inputs > MAX_TILED_INPUTS:
        why = f"{too_many}, and {inputs} network inputs, more than the {MAX_TILED_INPUTS} the tiled form covers"
        return result(INCONCLUSIVE, why, 0)
    if form in ("tiles", "grouped") or (form == "auto" and wide):
        return _wide(ctx, result, "grouped" if form == "grouped" else "tiles")
    cert = qc._one_ellipsoid(ctx, result)
    if form == "auto" and cert.status == INCONCLUSIVE and cert.reason.startswith("more than"):
        if inputs <= MAX_TILED_INPUTS:
            # Too many neurons switch over the ellipsoid for one constraint each: tile the network.
            fresh = qc._context(problem, setup, result)
            return fresh if isinstance(fresh, Certificate) else _wide(fresh, result, "tiles")
        # No tiled form here; the intersection below may still certify where the clip switched.
        cert = replace(cert, reason=f"{cert.reason}; the tiled form covers at most {MAX_TILED_INPUTS} network inputs")
    if cert.certified or not ctx.clip_switched:  # without a switching clip the intersection is E_0 alone
        return cert
    # A fresh context: the fixed point may have rebuilt the channels for a wider measurement.
    fresh = qc._context(problem, setup, result)
    if isinstance(fresh, Certificate):
        return cert
    other = intersection(fresh, result)
    return other if other is not None and other.certified else cert
