"""Bounds of an MLP over input boxes: IBP, CROWN and interval Jacobians, in float64.

All functions take a Network (layers with their activations; a Policy's is `policy.network`) and
are vectorised over a leading batch of boxes: `center` and `radius` have shape (B, p) and every
result has the batch axis first. CROWN follows Zhang et al. 2018 (backward linear relaxation:
for relu the adaptive lower slope, for tanh / sigmoid tangent and chord lines; activations.py);
the intermediate pre-activation bounds are themselves CROWN bounds, so every layer is as tight
as the method allows. The activation-specific parts (value, derivative and line bounds over an
interval) live in activations.py, each sound for the exact function despite libm's rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nncert_cli.policy import Network, Policy


def _network(net) -> Network:
    # A bare tuple of layers says nothing about its activations: never assume relu.
    if not isinstance(net, Network):
        raise TypeError(f"expected a Network (layers with their activations), got {type(net).__name__}")
    return net


class BoxSet:
    """The boxes |y - center| <= radius, (B, p) each: CROWN's usual input set."""

    def __init__(self, center: np.ndarray, radius: np.ndarray):
        self.center, self.radius = np.atleast_2d(center), np.atleast_2d(radius)

    @property
    def batch(self) -> int:
        return self.center.shape[0]

    def center_term(self, lam: np.ndarray) -> np.ndarray:
        return np.einsum("bij,bj->bi", lam, self.center)

    def radius_term(self, lam: np.ndarray) -> np.ndarray:
        return np.einsum("bij,bj->bi", np.abs(lam), self.radius)

    def magnitude(self) -> np.ndarray:
        """max |y_j| over each box, (B, p)."""
        return np.abs(self.center) + self.radius


class SupportSet:
    """A convex set symmetric about 0 known by its support function h(L) = max_{y in Y} L y.

    `support` maps rows L (k, p) to (k,). CROWN meets its input set only through such maxima
    (docs/method.md, "Methods"), so any set with a computable support function can replace the box.
    """

    batch = 1

    def __init__(self, support, dim: int):
        self.support, self.dim = support, dim

    def center_term(self, lam: np.ndarray) -> np.ndarray:
        return np.zeros(lam.shape[:2])

    def radius_term(self, lam: np.ndarray) -> np.ndarray:
        return self.support(lam[0])[None]

    def magnitude(self) -> np.ndarray:
        """max |y_j| over the set, (1, p): the support in the coordinate directions."""
        return self.support(np.eye(self.dim))[None]


@dataclass(frozen=True)
class LinearBounds:
    """K_L y + b_L <= f(y) <= K_U y + b_U for every y in the box; shapes (B, m, p) and (B, m).

    lower / upper (B, m) are the bounds concretised over the box.
    """

    K_L: np.ndarray
    b_L: np.ndarray
    K_U: np.ndarray
    b_U: np.ndarray
    lower: np.ndarray
    upper: np.ndarray


def ibp(net: Network, center: np.ndarray, radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interval bound propagation: (lower, upper) of the network output, each (B, m).

    Every activation is nondecreasing, so [sigma(l), sigma(u)] bounds it (activations.py).
    """
    net = _network(net)
    c, r = np.atleast_2d(center), np.atleast_2d(radius)
    for k, (W, b) in enumerate(net.layers):
        c, r = c @ W.T + b, r @ np.abs(W).T
        if k < len(net.activations):
            lo, hi = net.activations[k].interval(c - r, c + r)
            c, r = (lo + hi) / 2.0, (hi - lo) / 2.0
    return c - r, c + r


def preactivation_bounds(net: Network, center: np.ndarray, radius: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """CROWN bounds (l, u) on the pre-activation of every hidden layer over boxes, each (B, n_k)."""
    return _preactivation_bounds(_network(net), BoxSet(center, radius))[0]


def _preactivation_bounds(net: Network, inputs):
    """(bounds, relaxations): the pre-activation bounds of every hidden layer, and the
    relaxations of all but the last (what the backward passes have used so far)."""
    W1, b1 = net.layers[0]
    lam = np.broadcast_to(W1, (inputs.batch, *W1.shape))
    z, rad = inputs.center_term(lam) + b1, inputs.radius_term(lam)
    bounds = [(z - rad, z + rad)]
    relax: list = []  # each layer's relaxation, computed once from its bounds and reused
    for k in range(1, len(net.layers) - 1):
        lb = _backward(net, k + 1, bounds, inputs, relax)
        bounds.append((lb.lower, lb.upper))
    return bounds, relax


def crown(policy_or_net: Policy | Network, center: np.ndarray, radius: np.ndarray) -> LinearBounds:
    """CROWN linear bounds of the network output over the boxes |y - center| <= radius.

    Given a Policy, the bounds are those of pi itself: its continuous part (saturation included)
    widened by the quantisation error, since q(v) - v lies in a known interval.
    """
    return crown_over(policy_or_net, BoxSet(center, radius))


def crown_over(policy_or_net: Policy | Network, inputs: BoxSet | SupportSet) -> LinearBounds:
    """CROWN over any input set with a support function (a batch of boxes, or a SupportSet)."""
    policy = policy_or_net if isinstance(policy_or_net, Policy) else None
    net = policy.network if policy is not None else _network(policy_or_net)
    bounds, relax = _preactivation_bounds(net, inputs)
    lb = _backward(net, len(net.layers), bounds, inputs, relax)
    if policy is None:
        return lb
    off = 0.0 if policy.offset is None else policy.offset
    # The bounds are of the network in exact arithmetic; the policy that runs is float64. Widen
    # by a bound on its rounding error (twice it, for CROWN's own arithmetic as well), before
    # any quantiser, so that a value on a rounding boundary cannot jump a level unseen.
    eps = np.finfo(np.float64).eps
    margin = 2.0 * policy.float_error(inputs.magnitude())
    margin = margin + 4.0 * eps * (np.maximum(np.abs(lb.lower), np.abs(lb.upper)) + np.abs(off))
    lower, upper = lb.lower - margin, lb.upper + margin
    b_L, b_U = lb.b_L - margin, lb.b_U + margin
    rng = policy.clip_range
    q = policy.quantiser.apply if policy.quantiser is not None else (lambda v: v)
    if policy.quantiser is not None:
        # q is monotone, so q(lower) <= q(v) <= q(upper): exact level bounds for the extremes;
        # the linear bounds widen by the rounding error q(v) - v in [err_lo, err_hi].
        err_lo, err_hi = policy.quantiser.error_range
        b_L, b_U = b_L + err_lo, b_U + err_hi
        lower, upper = q(lower - off) + off, q(upper - off) + off
    if rng is not None:
        # CROWN is loose on wide saturations, and the clip itself is a bound: np.clip is exact
        # and q and float addition are monotone, so fl(q(clip(v)) + off) lies in these.
        lower = np.maximum(lower, q(rng[0]) + off)
        upper = np.minimum(upper, q(rng[1]) + off)
    return LinearBounds(lb.K_L, b_L, lb.K_U, b_U, lower, upper)


def _backward(net: Network, depth: int, bounds, inputs, relax: list) -> LinearBounds:
    """Back-substitute layer `depth` - 1 of `net` (its output before any activation) through the
    activation relaxations of the layers below it to the input.

    relax: the relaxations of layers 0, 1, ... computed so far; extended here as needed.
    """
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
        # a_L z + c_L <= sigma_k(z) <= a_U z + c_U over the pre-activation bounds of layer k.
        slope_lo, icpt_lo, slope_up, icpt_up = relax[k]
        # Upper bound: positive coefficients take the upper relaxation, negative the lower one.
        pos, neg = np.maximum(lam_U, 0.0), np.minimum(lam_U, 0.0)
        const_U = const_U + np.einsum("bij,bj->bi", pos, icpt_up)
        if np.any(icpt_lo):  # relu's lower line passes through 0: skip the zero term
            const_U = const_U + np.einsum("bij,bj->bi", neg, icpt_lo)
        lam_U = pos * slope_up[:, None, :] + neg * slope_lo[:, None, :]
        pos, neg = np.maximum(lam_L, 0.0), np.minimum(lam_L, 0.0)
        const_L = const_L + np.einsum("bij,bj->bi", neg, icpt_up)
        if np.any(icpt_lo):
            const_L = const_L + np.einsum("bij,bj->bi", pos, icpt_lo)
        lam_L = neg * slope_up[:, None, :] + pos * slope_lo[:, None, :]
        W, b = layers[k]
        const_U = const_U + lam_U @ b
        const_L = const_L + lam_L @ b
        lam_U = lam_U @ W
        lam_L = lam_L @ W
    upper = inputs.center_term(lam_U) + inputs.radius_term(lam_U) + const_U
    lower = inputs.center_term(lam_L) - inputs.radius_term(lam_L) + const_L
    return LinearBounds(K_L=lam_L, b_L=const_L, K_U=lam_U, b_U=const_U, lower=lower, upper=upper)


def jacobian_bounds(net: Network, center: np.ndarray, radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Elementwise interval [J_lo, J_hi] (each (B, m, p)) containing every (Clarke) Jacobian of
    the network over the boxes, from interval products with each activation's derivative interval
    over its pre-activation bounds (relu: {0}, [0, 1] or {1}; tanh / sigmoid: their derivative's
    range, activations.py).
    """
    net = _network(net)
    layers = net.layers
    c, r = np.atleast_2d(center), np.atleast_2d(radius)
    bounds = preactivation_bounds(net, c, r)
    W1 = layers[0][0]
    mid = np.broadcast_to(W1, (c.shape[0], *W1.shape)).copy()
    rad = np.zeros_like(mid)
    for k in range(1, len(layers)):
        d_lo, d_hi = net.activations[k - 1].derivative_interval(*bounds[k - 1])
        d_lo, d_hi = d_lo[:, :, None], d_hi[:, :, None]
        lo_a, hi_a = mid - rad, mid + rad
        cands = np.stack([d_lo * lo_a, d_lo * hi_a, d_hi * lo_a, d_hi * hi_a])
        lo, hi = cands.min(axis=0), cands.max(axis=0)
        mid, rad = (lo + hi) / 2.0, (hi - lo) / 2.0
        W = layers[k][0]
        mid, rad = W @ mid, np.abs(W) @ rad
    return mid - rad, mid + rad
