"""Jacobians of the real policy network at many points at once, for the attacks' gradients and
the linearisation of the loop along a trajectory."""

from __future__ import annotations

import numpy as np

from nncert_cli.policy.network import Policy

__all__ = ["policy_jacobians"]


def policy_jacobians(policy: Policy, y: np.ndarray) -> np.ndarray:
    """d pi_c / d y at every point of y (..., p) -> (..., m, p): Policy.jacobian, batched over any
    leading axes; pi_c is pi without its quantiser (straight-through).

    The product W_L S_k W_k ... S_1 W_1 (S_k the activations' derivatives) is carried through the
    layers as min(m, p) rows per point (from the output end when m <= p, else from the input end):
    plain matrix products of (points x rows, width) blocks, never a small product per point. The
    same derivative rule as Policy.jacobian (the inactive side at a kink; a saturated output has
    derivative 0 at lo, 1 at hi).
    """
    y = np.asarray(y, dtype=np.float64)
    flat = y.reshape(-1, y.shape[-1])
    J = _batched_jacobian(policy, flat) if type(policy) is Policy else policy.jacobian(flat)
    return J.reshape(*y.shape[:-1], *J.shape[1:])


def _batched_jacobian(policy: Policy, y: np.ndarray) -> np.ndarray:
    *hidden, (W, b) = policy.layers
    activations = getattr(policy, "activations", None)
    h, slopes = y, []
    for k, (Wk, bk) in enumerate(hidden):
        z = h @ Wk.T + bk
        if activations is None:
            slopes.append((z > 0).astype(np.float64))
            h = np.maximum(z, 0.0)
        else:
            slopes.append(activations[k].derivative(z))
            h = activations[k](z)
    B, m, p = y.shape[0], policy.n_out, policy.n_in
    out_mask = None
    rng = policy.clip_range
    if rng is not None:
        v = h @ W.T + b
        out_mask = (v > rng[0]) & (v <= rng[1])  # (B, m)
    if m <= p:  # rows d v_i / d h, from the output end
        G = np.broadcast_to(W, (B, *W.shape))
        if out_mask is not None:
            G = G * out_mask[:, :, None]
        for (Wk, _), slope in zip(reversed(hidden), reversed(slopes)):
            G = ((G * slope[:, None, :]).reshape(B * m, -1) @ Wk).reshape(B, m, -1)
        return np.ascontiguousarray(G)
    # columns d h / d y_j, from the input end: G (B, p, width)
    G = np.broadcast_to(np.eye(p), (B, p, p))
    for (Wk, _), slope in zip(hidden, slopes):
        G = (G.reshape(B * p, -1) @ Wk.T).reshape(B, p, -1) * slope[:, None, :]
    G = (G.reshape(B * p, -1) @ W.T).reshape(B, p, m)
    if out_mask is not None:
        G = G * out_mask[:, None, :]
    return np.ascontiguousarray(G.transpose(0, 2, 1))
