"""Bounds of an MLP over input boxes: IBP, CROWN and interval Jacobians, in float64.

All functions take a Network (layers with their activations; a Policy's is `policy.network`) and
are vectorised over a leading batch of boxes: `center` and `radius` have shape (B, p) and every
result has the batch axis first. CROWN follows Zhang et al. 2018 (backward linear relaxation:
for relu the adaptive lower slope, for tanh / sigmoid tangent and chord lines; activations.py);
the intermediate pre-activation bounds are themselves CROWN bounds, except for the neurons an
interval step from the layer below already proves stable (a relu of one sign), whose relaxation
is then exact and needs no tighter bound (_preactivation_bounds). The back-substitution itself,
batched over boxes and rows, is backsub.py. The activation-specific parts (value, derivative and
line bounds over an interval) live in activations.py, each sound for the exact function despite
libm's rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nncert_cli.bounds.backsub import absolute, back_substitute, holding_scratch, prepare
from nncert_cli.policy.network import Network, Policy

__all__ = ["SupportSet", "crown", "crown_over", "jacobian_bounds", "preactivation_bounds"]

_EPS, _TINY = float(np.finfo(np.float64).eps), float(np.finfo(np.float64).tiny)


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
    """The pre-activation bounds (l, u) CROWN uses for every hidden layer over boxes, each (B, n_k).

    A neuron's bound is its CROWN bound, except where the interval bound from the layer below
    already proves its relaxation exact (a relu / leaky relu of one sign, an identity): there it
    is that interval bound (sound, and what the relaxation needs), and CROWN is not computed.
    """
    with holding_scratch():
        return _preactivation_bounds(_network(net), BoxSet(center, radius))[0]


def _preactivation_bounds(net: Network, inputs):
    """(bounds, relaxations): the pre-activation bounds of every hidden layer, and the
    relaxations of all but the last (what the backward passes have used so far).

    Layer 0's bounds are exact intervals. For each later layer an interval step from the bounds
    below comes first; CROWN back-substitutes only the rows (neurons) where that does not already
    make the relaxation exact in some box (the same rows for the whole batch, so the products stay
    batched). Where it does, a tighter bound would change no line: the relaxations, hence every
    later bound and the output's, are those of full CROWN whenever full CROWN proves the same
    neurons stable, and otherwise exact where full CROWN's were not.
    """
    W1, b1 = net.layers[0]
    lam = np.broadcast_to(W1, (inputs.batch, *W1.shape))
    z, rad = inputs.center_term(lam) + b1, inputs.radius_term(lam)
    bounds = [(z - rad, z + rad)]
    relax: list = []  # each layer's relaxation, computed once from its bounds and reused
    for k in range(1, len(net.layers) - 1):
        lo, hi, absW = _interval_step(net, k, bounds[k - 1])
        rows = np.flatnonzero(~np.all(_stable(net.activations[k], lo, hi), axis=0))
        _relax_upto(net, relax, bounds, k)
        if rows.size == lo.shape[1]:
            lo, hi = back_substitute(net, k + 1, relax, inputs, None, absW)
        elif rows.size:
            lo[:, rows], hi[:, rows] = back_substitute(net, k + 1, relax, inputs, rows, absW)
        bounds.append((lo, hi))
    return bounds, relax


def _relax_upto(net: Network, relax: list, bounds: list, k: int) -> None:
    """Extend `relax` with the relaxations of layers len(relax) .. k - 1 (from their bounds)."""
    while len(relax) < k:
        j = len(relax)
        relax.append(prepare(net.activations[j].relaxation(*bounds[j]), net.layers[j]))


def _stable(act, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Where act's CROWN relaxation over [lo, hi] is exact, hence the same for every narrower
    interval: relu and leaky relu on a neuron of one sign (the test of
    activations._leaky_relaxation), identity everywhere; tanh and sigmoid never (their tangent
    points and chords use both bounds)."""
    if act.name == "identity":
        return np.ones(lo.shape, dtype=bool)
    if act.name in ("relu", "leaky_relu"):
        return (lo >= 0.0) | (hi <= 0.0)
    return np.zeros(lo.shape, dtype=bool)


def _interval_step(net: Network, k: int, bound: tuple[np.ndarray, np.ndarray]):
    """(lo, hi, |W_k|): interval bounds (B, n_k) of layer k's pre-activation from layer k - 1's.

    W mid -+ |W| rad + b over the activation's interval [mid - rad, mid + rad], widened by
    (2 n + 8) eps (|W| max|h| + |b|): that covers the rounding of mid and rad (a few ulps of |h|)
    and of the products and sums (at most (n + 2) eps |W| max|h| + 2 eps |b| in any summation
    order), so a neuron is called stable only if it is."""
    h_lo, h_hi = net.activations[k - 1].interval(*bound)
    W, b = net.layers[k]
    absW = absolute(W)
    mid = 0.5 * (h_lo + h_hi)
    rad_mag = np.stack([0.5 * (h_hi - h_lo), np.maximum(np.abs(h_lo), np.abs(h_hi))]) @ absW.T
    z = mid @ W.T + b
    rad = rad_mag[0] + (2 * W.shape[1] + 8) * _EPS * (rad_mag[1] + np.abs(b)) + _TINY
    return z - rad, z + rad, absW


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
    with holding_scratch():
        bounds, relax = _preactivation_bounds(net, inputs)
        _relax_upto(net, relax, bounds, len(net.layers) - 1)
        lb = LinearBounds(*back_substitute(net, len(net.layers), relax, inputs, keep=True))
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
