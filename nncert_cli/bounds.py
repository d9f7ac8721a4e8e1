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
    """The pre-activation bounds (l, u) CROWN uses for every hidden layer over boxes, each (B, n_k).

    A neuron's bound is its CROWN bound, except where the interval bound from the layer below
    already proves its relaxation exact (a relu / leaky relu of one sign, an identity): there it
    is that interval bound (sound, and what the relaxation needs), and CROWN is not computed.
    """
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
        lo, hi = _interval_step(net, k, bounds[k - 1])
        rows = np.flatnonzero(~np.all(_stable(net.activations[k], lo, hi), axis=0))
        if rows.size == lo.shape[1]:
            lb = _backward(net, k + 1, bounds, inputs, relax)
            bounds.append((lb.lower, lb.upper))
            continue
        if rows.size:
            lb = _backward(net, k + 1, bounds, inputs, relax, rows)
            lo[:, rows], hi[:, rows] = lb.lower, lb.upper
        bounds.append((lo, hi))
    return bounds, relax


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


def _interval_step(net: Network, k: int, bound: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Interval bounds (B, n_k) of layer k's pre-activation from layer k - 1's: W mid -+ |W| rad
    + b over the activation's interval [mid - rad, mid + rad], widened by (2 n + 8) eps
    (|W| max|h| + |b|), which covers the rounding of mid and rad (a few ulps of |h|) and of the
    products and sums (at most (n + 2) eps |W| max|h| + 2 eps |b| in any summation order), so a
    neuron is called stable only if it is."""
    h_lo, h_hi = net.activations[k - 1].interval(*bound)
    W, b = net.layers[k]
    absW = np.abs(W)
    mid = 0.5 * (h_lo + h_hi)
    rad_mag = np.stack([0.5 * (h_hi - h_lo), np.maximum(np.abs(h_lo), np.abs(h_hi))]) @ absW.T
    z = mid @ W.T + b
    eps = np.finfo(np.float64).eps
    rad = rad_mag[0] + (2 * W.shape[1] + 8) * eps * (rad_mag[1] + np.abs(b)) + np.finfo(np.float64).tiny
    return z - rad, z + rad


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


# Below this many columns q of the next layer's weights, a step multiplies the coefficients by
# per-box row-scaled copies of [W | b] (about q extra multiply-adds per coefficient) instead of
# relaxing them elementwise first (several passes over (B, 2R, n) arrays, each costing about a
# dozen multiply-adds); measured with benchmarks/bench_crown.py.
_SCALED_BELOW = 96


def _backward(net: Network, depth: int, bounds, inputs, relax: list, rows: np.ndarray | None = None) -> LinearBounds:
    """Back-substitute layer `depth` - 1 of `net` (its output before any activation; only `rows`
    of it if given) through the activation relaxations of the layers below it to the input.

    relax: the relaxations of layers 0, 1, ... computed so far; extended here as needed.
    The upper bound's coefficients lam_U and the negated lower bound's -lam_L travel stacked, as
    lam (B, 2R, n): both then take the upper line where positive and the lower line where
    negative, so one rule and one product per layer serve both (negation is exact in floats).
    With a_L, a_U the slopes, d = a_U - a_L, and c_L, c_U the intercepts, a step is
    lam a_L + max(lam, 0) d and adds lam c_L + max(lam, 0) (c_U - c_L) to the constant.
    """
    layers = net.layers[:depth]
    while len(relax) < depth - 1:
        k = len(relax)
        relax.append(net.activations[k].relaxation(*bounds[k]))
    W_last, b_last = layers[-1]
    if rows is not None:
        W_last, b_last = W_last[rows], b_last[rows]
    R = W_last.shape[0]
    batch = inputs.batch
    if depth == 1:
        lam = np.broadcast_to(np.vstack([W_last, -W_last]), (batch, 2 * R, W_last.shape[1]))
        const = np.broadcast_to(np.concatenate([b_last, -b_last]), (batch, 2 * R))
    else:
        lam, const = _first_step(W_last, b_last, relax[depth - 2], layers[depth - 2], batch)
        for k in range(depth - 3, -1, -1):
            lam, const = _step(lam, const, relax[k], layers[k])
    lam = np.ascontiguousarray(lam)
    value = inputs.center_term(lam) + inputs.radius_term(lam) + const  # max over the set, each row
    lam_U, lam_L = lam[:, :R], -lam[:, R:]
    return LinearBounds(
        K_L=lam_L,
        b_L=-const[:, R:],
        K_U=np.ascontiguousarray(lam_U),
        b_U=const[:, :R].copy(),
        lower=-value[:, R:],
        upper=value[:, :R].copy(),
    )


def _live(*arrays: np.ndarray) -> np.ndarray | None:
    """Column indices where any of the (B, n) arrays is nonzero in some box; None if all are."""
    mask = np.zeros(arrays[0].shape[1], dtype=bool)
    for a in arrays:
        mask |= np.any(a != 0.0, axis=0)
    return None if mask.all() else np.flatnonzero(mask)


def _scaled(scale: np.ndarray, W: np.ndarray, b: np.ndarray, extra: np.ndarray, cols) -> np.ndarray:
    """(c, B, q + 1): for each box, the rows `cols` (all if None) of diag(scale) [W | b] with
    `extra` (B, n) added to the last column. W (n, q), b (n,), scale (B, n)."""
    if cols is not None:
        scale, W, b, extra = scale[:, cols], W[cols], b[cols], extra[:, cols]
    n, q = W.shape
    out = np.empty((n, scale.shape[0], q + 1))
    np.multiply(scale.T[:, :, None], W[:, None, :], out=out[:, :, :q])
    np.multiply(scale.T, b[:, None], out=out[:, :, q])
    out[:, :, q] += extra.T
    return out


def _times(M: np.ndarray, S: np.ndarray) -> np.ndarray:
    """M (r, c) times each box's (c, q + 1) slice of S (c, B, q + 1), as one product: (r, B, q + 1)."""
    if M.shape[1] == 0:
        return np.zeros((M.shape[0], *S.shape[1:]))
    return (M @ S.reshape(S.shape[0], -1)).reshape(M.shape[0], *S.shape[1:])


def _first_step(W: np.ndarray, b: np.ndarray, relax, layer, batch: int) -> tuple[np.ndarray, np.ndarray]:
    """The first step, from the box-independent stack [W; -W] (2R, n) and [b; -b], through the
    relaxation (B, n each) and the layer [W' | b'] (W' (n, q)) below: (lam (B, 2R, q), const).

    max([W; -W], 0) = [W+; -W-] with W+ = max(W, 0), W- = min(W, 0). Below _SCALED_BELOW columns
    the relaxed coefficients are never formed: [W; -W] a_L [W' | b'] and [W+; -W-] d [W' | b']
    are products of W with per-box row-scaled copies of the small [W' | b'], one product for the
    whole batch, d's only over the columns where some box has an unstable neuron (d = 0 and
    c_U = c_L where a neuron's lines coincide).
    """
    slope_lo, icpt_lo, slope_up, icpt_up = relax
    W_below, b_below = layer
    R, n = W.shape
    q = W_below.shape[1]
    diff, dicpt = slope_up - slope_lo, icpt_up - icpt_lo
    cols = _live(diff, dicpt)
    Wc = W if cols is None else W[:, cols]
    split = np.empty((2 * R, Wc.shape[1]))  # [W+; -W-] over those columns
    np.maximum(Wc, 0.0, out=split[:R])
    np.maximum(-Wc, 0.0, out=split[R:])
    const = np.concatenate([b, -b])[:, None]  # (2R, 1), then (2R, B)
    if q < _SCALED_BELOW:
        live = _live(slope_lo, icpt_lo)
        base = _times(W if live is None else W[:, live], _scaled(slope_lo, W_below, b_below, icpt_lo, live))
        out = _times(split, _scaled(diff, W_below, b_below, dicpt, cols))
        out[:R] += base
        out[R:] -= base
        out = out.transpose(1, 0, 2)  # (B, 2R, q + 1)
        return out[:, :, :q], const.T + out[:, :, q]
    # Wide layer below: form the relaxed coefficients (B, 2R, n), then one product.
    lam = np.empty((batch, 2 * R, n))
    np.multiply(W, slope_lo[:, None, :], out=lam[:, :R])
    np.negative(lam[:, :R], out=lam[:, R:])
    if np.any(icpt_lo):
        const = const + np.vstack([W, -W]) @ icpt_lo.T
    if cols is None:
        lam += split * diff[:, None, :]
        const = const + split @ dicpt.T
    elif cols.size:
        lam[:, :, cols] += split * diff[:, None, cols]
        const = const + split @ dicpt[:, cols].T
    lam_W, lam_b = _affine(lam, W_below, b_below)
    return lam_W, const.T + lam_b


def _affine(lam: np.ndarray, W: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lam W, lam b) for lam (B, r, n), W (n, q): one product for the whole batch."""
    B, r, n = lam.shape
    flat = lam.reshape(B * r, n)
    return (flat @ W).reshape(B, r, -1), (flat @ b).reshape(B, r)


def _step(lam: np.ndarray, const: np.ndarray, relax, layer) -> tuple[np.ndarray, np.ndarray]:
    """One step of box-dependent stacked coefficients lam (B, 2R, n) through the relaxation and
    the layer [W | b] below (W (n, q)): the new (lam (B, 2R, q), const (B, 2R)).

    Below _SCALED_BELOW columns: lam (a_L [W | b | c_L]) + max(lam, 0) (d [W | b | c_U - c_L]) with
    per-box row-scaled copies of the small [W | b], the max only over the columns where some
    box's two lines differ (the unstable neurons of a relu)."""
    slope_lo, icpt_lo, slope_up, icpt_up = relax
    W, b = layer
    q = W.shape[1]
    diff, dicpt = slope_up - slope_lo, icpt_up - icpt_lo
    cols = _live(diff, dicpt)
    if q < _SCALED_BELOW:
        out = lam @ _scaled(slope_lo, W, b, icpt_lo, None).transpose(1, 0, 2)
        if cols is None or cols.size:
            pos = np.maximum(lam if cols is None else lam[:, :, cols], 0.0)
            out += pos @ _scaled(diff, W, b, dicpt, cols).transpose(1, 0, 2)
        return out[:, :, :q], const + out[:, :, q]
    if cols is None or cols.size:
        pos = np.maximum(lam if cols is None else lam[:, :, cols], 0.0)
    new = lam * slope_lo[:, None, :]
    if np.any(icpt_lo):  # relu's lower line passes through 0: skip the zero term
        const = const + (lam @ icpt_lo[:, :, None])[:, :, 0]
    if cols is None:
        const = const + (pos @ dicpt[:, :, None])[:, :, 0]
        pos *= diff[:, None, :]
        new += pos
    elif cols.size:
        const = const + (pos @ dicpt[:, cols, None])[:, :, 0]
        pos *= diff[:, None, cols]
        new[:, :, cols] += pos
    lam_W, lam_b = _affine(new, W, b)
    return lam_W, const + lam_b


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
