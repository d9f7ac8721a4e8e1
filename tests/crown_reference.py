"""Plain CROWN (one full backward pass per hidden layer, every neuron, elementwise relaxation),
as bounds.py computed it before its batched form: the reference tests/test_crown_batched.py
compares bounds.crown against. Same relaxations (activations.py), float64.
"""

from __future__ import annotations

import numpy as np

from nncert_cli.bounds.crown import LinearBounds


def reference_crown(net, inputs) -> tuple[LinearBounds, list]:
    """(output bounds, pre-activation bounds of every hidden layer) over `inputs` (a BoxSet or
    SupportSet of bounds.py)."""
    W1, b1 = net.layers[0]
    lam = np.broadcast_to(W1, (inputs.batch, *W1.shape))
    z, rad = inputs.center_term(lam) + b1, inputs.radius_term(lam)
    bounds = [(z - rad, z + rad)]
    relax: list = []
    for k in range(1, len(net.layers) - 1):
        lb = _backward(net, k + 1, bounds, inputs, relax)
        bounds.append((lb.lower, lb.upper))
    return _backward(net, len(net.layers), bounds, inputs, relax), bounds


def _backward(net, depth, bounds, inputs, relax) -> LinearBounds:
    layers = net.layers[:depth]
    while len(relax) < depth - 1:
        k = len(relax)
        relax.append(net.activations[k].relaxation(*bounds[k]))
    W_last, b_last = layers[-1]
    batch = inputs.batch
    lam_U = np.broadcast_to(W_last, (batch, *W_last.shape)).copy()
    lam_L = lam_U.copy()
    const_U = np.broadcast_to(b_last, (batch, b_last.shape[0])).copy()
    const_L = const_U.copy()
    for k in range(len(layers) - 2, -1, -1):
        slope_lo, icpt_lo, slope_up, icpt_up = relax[k]
        pos, neg = np.maximum(lam_U, 0.0), np.minimum(lam_U, 0.0)
        const_U = const_U + np.einsum("bij,bj->bi", pos, icpt_up) + np.einsum("bij,bj->bi", neg, icpt_lo)
        lam_U = pos * slope_up[:, None, :] + neg * slope_lo[:, None, :]
        pos, neg = np.maximum(lam_L, 0.0), np.minimum(lam_L, 0.0)
        const_L = const_L + np.einsum("bij,bj->bi", neg, icpt_up) + np.einsum("bij,bj->bi", pos, icpt_lo)
        lam_L = neg * slope_up[:, None, :] + pos * slope_lo[:, None, :]
        W, b = layers[k]
        const_U = const_U + lam_U @ b
        const_L = const_L + lam_L @ b
        lam_U = lam_U @ W
        lam_L = lam_L @ W
    upper = inputs.center_term(lam_U) + inputs.radius_term(lam_U) + const_U
    lower = inputs.center_term(lam_L) - inputs.radius_term(lam_L) + const_L
    return LinearBounds(K_L=lam_L, b_L=const_L, K_U=lam_U, b_U=const_U, lower=lower, upper=upper)
