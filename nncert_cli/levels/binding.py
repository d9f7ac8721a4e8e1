"""Which nonlinearity binds: the neuron or output clip that first leaves its linear piece as the
attack level grows, and the method to try past it.

alg1, support and tight charge the residual pi~(e) - K e as a free bounded input; they are good
while the network stays near one affine piece over the reachable set and stop soon after it
leaves it. So where a certified level lies far below what attacks need, the useful question is
which piece the loop leaves first, and at what level. The answer here is an estimate, not a
bound: the loop linearised at the equilibrium (pi ~ u* + K_d e, no residual), whose reachable
set at level w is known exactly (its support function grows affinely with w), and each
pre-activation and the pre-clip output linearised at y* too:

    z_j(e) ~ z_j* + J_j e,   leaves its piece when  h_Y(w)(J_j) >= the distance of z_j* to the piece's edge.

The pieces: ReLU and leaky ReLU change slope at 0; Tanh and Sigmoid are counted as leaving their
linear piece where their slope falls below half its largest value (|z| > 0.881 for Tanh,
|z| > 1.763 for Sigmoid); the output clip at its ends; a quantiser's steps are not a piece (its
error is bounded beside the clip). A neuron already outside its piece at y* does not leave it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from nncert_cli.certificates.support import measurement_support
from nncert_cli.loop.initial import free_response
from nncert_cli.loop.problem import Problem
from nncert_cli.loop.setup import Setup, stable_response

__all__ = ["advice", "first_to_leave"]

# |z| beyond which a smooth activation's slope is below half its maximum (1 - tanh^2 = 1/2,
# sigmoid (1 - sigmoid) = 1/8).
SMOOTH_EDGE = {"tanh": float(np.arctanh(np.sqrt(0.5))), "sigmoid": float(np.log(3.0 + 2.0 * np.sqrt(2.0)))}
GAP_ADVICE = 2.0  # a gap_ratio above this gets the advice
SHARE = 0.1  # a neuron carrying less of the output's swing than this does not bind


def first_to_leave(problem_at: Callable[[float], Problem], setup: Setup) -> dict | None:
    """{"what", "level", "layer", "index"} for the nonlinearity that leaves its linear piece at the
    lowest attack level in the linearised loop, or None (nothing leaves it, or the linearised loop
    is not stable). problem_at(w): the loop at level w (in the unit the answer's level is in);
    layer 0 names the output clip."""
    base = problem_at(0.0)
    plant, policy = base.plant, base.policy
    K = setup.K_d
    resp = stable_response(plant, K)
    if resp is None:
        return None
    free = None
    if setup.x0_dev is not None:
        free = free_response(resp.A_cl, resp.C_all, *setup.x0_dev, dA=resp.dA, dC=resp.dC)
    eq = setup.equilibrium

    def support_at(w: float):
        problem = problem_at(w)
        d_bar = plant.Gamma @ eq.a_bound
        bounds = np.concatenate([problem.w_bar, np.zeros(plant.m), d_bar, eq.r_bound])
        return measurement_support(resp, bounds, free)

    h0, h1 = support_at(0.0), support_at(1.0)
    pieces, Jv = _linear_pieces(policy, eq.y_star)
    if not pieces:
        return None
    L = np.vstack([row for row, _, _, _ in pieces])
    a, b = h0(L), h1(L) - h0(L)  # h_Y(w)(L) = a + b w, exactly (the bounds are affine in w)
    dist = np.array([d for _, d, _, _ in pieces])
    with np.errstate(divide="ignore", invalid="ignore"):
        level = np.where(b > 0, (dist - a) / b, np.inf)
    level = np.where(dist <= a, 0.0, level)
    # A neuron whose linear part moves the output by a small share of the output's own swing
    # over the set bends the loop little when it leaves its piece: it does not bind.
    carries = np.vstack([c for _, _, _, c in pieces])
    carried = h1(carries) - h0(carries)
    swing = np.max(h1(np.vstack([Jv, -Jv])) - h0(np.vstack([Jv, -Jv])))
    level = np.where(carried >= SHARE * swing, level, np.inf)
    names = [n for _, _, n, _ in pieces]
    if not np.any(np.isfinite(level)):
        return None
    j = int(np.argmin(level))
    what, layer, index = names[j]
    return {"what": what, "layer": layer, "index": index, "level": float(level[j])}


def _linear_pieces(policy, y_star: np.ndarray) -> tuple[list, np.ndarray]:
    """Per neuron in its linear piece at y* and per end of an output's clip: (the gradient at y*
    of its pre-activation or pre-clip output, the distance to the piece's edge, its name, the
    gradient of the output its linear part carries); and the outputs' gradient Jv."""
    h = np.asarray(y_star, dtype=np.float64)
    J = np.eye(policy.n_in)
    *hidden, (W_out, b_out) = policy.layers
    zs, Jzs = [], []
    for (W, b), act in zip(hidden, policy.activations):
        z = W @ h + b
        zs.append(z)
        Jzs.append(W @ J)
        h = act(z)
        J = act.derivative(z)[:, None] * Jzs[-1]
    v = W_out @ h + b_out
    Jv = W_out @ J
    pieces = []
    G = W_out  # d v / d h_k at y*, from the output backwards
    for k in range(len(hidden) - 1, -1, -1):
        act, z, Jz = policy.activations[k], zs[k], Jzs[k]
        Gz = G * act.derivative(z)[None, :]  # d v / d z_k
        for j in range(z.size):
            edge = _distance_to_edge(act, z[j])
            if edge is not None:
                carry = np.abs(Gz[:, j]).max() * Jz[j]
                name = (f"neuron {j} of hidden layer {k + 1} ({act})", k + 1, j)
                pieces += [(Jz[j], edge, name, carry), (-Jz[j], edge, name, carry)]
        G = Gz @ hidden[k][0]
    rng = policy.clip_range
    if rng is not None:
        lo, hi = rng
        for i in range(v.size):
            if lo[i] < v[i] < hi[i]:
                pieces.append((Jv[i], hi[i] - v[i], (f"the output clip (u[{i}] = {hi[i]:g})", 0, i), Jv[i]))
                pieces.append((-Jv[i], v[i] - lo[i], (f"the output clip (u[{i}] = {lo[i]:g})", 0, i), Jv[i]))
    return pieces, Jv


def _distance_to_edge(act, z: float) -> float | None:
    """How far z may move before the activation leaves its linear piece (None: not in one)."""
    if act.name in ("relu", "leaky_relu"):
        return abs(float(z)) if z != 0.0 else 0.0
    if act.name in SMOOTH_EDGE:
        edge = SMOOTH_EDGE[act.name]
        return edge - abs(float(z)) if abs(z) < edge else None
    return None  # identity: one piece


CELLS_STATES = 3  # the states a grid of cells covers (certificates/cells.py, MAX_STATES)


def advice(binding: dict | None, methods: list[str], available: list[str], states: int | None = None) -> str:
    """One line: what binds (first_to_leave's answer, or None), at what level, and the method
    to try: cells on a loop of at most CELLS_STATES states, else qc, where registered and not
    run, else tight, else none of the others."""
    where = ""
    if binding is not None:
        where = f"{binding['what']} leaves its linear piece at about w = {binding['level']:.3g} (linearised at x*)"
    if "cells" in available and "cells" not in methods and states is not None and states <= CELLS_STATES:
        try_ = "try --method cells (a union of grid cells closed under the loop, any nonlinearity)"
    elif "qc" in available and "qc" not in methods:
        try_ = "try --method qc (quadratic constraints for the clip and switching neurons)"
    elif "tight" in available and "tight" not in methods:
        try_ = "try --method tight"
    else:
        try_ = "the free-residual methods stop near there; attacks bound the truth from above"
    return f"{where}; {try_}" if where else try_
