"""Branch and bound over ReLU neurons with optimised relaxations (alpha- and beta-CROWN), over
a convex input set S known by its support function.

The question: upper bounds of objectives g_r(s) = c_r . f(s) + d_r . s over s in S, f a ReLU
network (bounds.crown's Network, every hidden activation relu), for a batch of rows r. It is
what CROWN over a SupportSet answers (bounds.crown_over), made tighter in three ways:

* alpha (Xu et al. 2021, "alpha-CROWN"): the lower line alpha z of an unstable neuron is a valid
  lower relaxation of relu on [lo, hi] for every alpha in [0, 1]; alpha is chosen per row and
  neuron by projected gradient steps on the bound;
* domains (Wang et al. 2021, "beta-CROWN"): S is cut into the parts where an unstable neuron is
  active (z >= 0) and where it is not (z <= 0); on each part that neuron's relaxation is exact,
  and the split constraint enters the bound through a Lagrange multiplier beta >= 0: over
  {z >= 0}, g <= g + beta z (over {z <= 0}, g - beta z), for every beta >= 0;
* the set itself: every linear bound a . s + c is concretised by the support function,
  max_{s in S} a . s <= h_S(a), which is exact for the set (no box around it).

Soundness. Every alpha in [0, 1] and beta >= 0 gives a valid bound; the optimiser (torch, float64)
only steers, on a cheap surrogate of h_S. The bound that is returned is re-evaluated once with
the final parameters: in float64 with a running magnitude of every coefficient and constant
(the same computation with absolute values), whose gamma_N multiple bounds the rounding of the
whole computation (the standard model, N the longest chain of roundings), and concretised with
the sound h_S. The pre-activation bounds (lo, hi) the relaxations use are such bounds themselves.
The domains of a branch and bound cover S (each split keeps both halves), so the maximum of the
domain bounds bounds the maximum over S. The rounding of the network that runs against the
exact one is the caller's (as for bounds.crown: Policy.float_error).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from nncert_cli.bounds.crown import preactivation_bounds
from nncert_cli.policy.network import Network
from nncert_cli.progress import report

__all__ = ["ConvexSet", "BabResult", "branch_and_bound", "root_bounds", "relu_network"]

_EPS = float(np.finfo(np.float64).eps)
ROOT_STEPS = 40  # projected-gradient steps for each layer's pre-activation bounds
DOMAIN_STEPS = 40  # steps for a batch of new domains (warm-started from their parent)
SPLIT_BATCH = 128  # domains split at once
LR = 0.3
TIGHTEN_STEPS = 10  # steps for the bounds of the layers after a split (their own alpha, beta)


@dataclass(frozen=True)
class ConvexSet:
    """A convex set S of inputs s (p,): `support` maps rows (k, p) to sound upper bounds of
    max_{s in S} row . s (k,); `magnitude` (p,) bounds |s_j| on S. The zonotope {G t : |t| <= 1}
    plus the box |s| <= rest steers the optimiser (any approximation of S will do): G (p, g)."""

    support: Callable[[np.ndarray], np.ndarray]
    magnitude: np.ndarray
    G: np.ndarray
    rest: np.ndarray


def relu_network(net: Network) -> bool:
    """Whether branch and bound applies: every hidden activation a relu, exact coefficients."""
    return net.coefficient_error is None and all(a.name == "relu" for a in net.activations)


@dataclass
class _Torch:
    """The network and the steering set as float64 tensors."""

    W: list
    b: list
    G: object
    rest: object

    @classmethod
    def of(cls, net: Network, S: ConvexSet) -> _Torch:
        import torch

        t = torch.from_numpy
        return cls(
            [t(np.ascontiguousarray(W)) for W, _ in net.layers],
            [t(b.copy()) for _, b in net.layers],
            t(np.ascontiguousarray(S.G)),
            t(S.rest.copy()),
        )

    def h(self, a):
        """The steering support of rows a (..., p): differentiable, no bound."""
        return (a @ self.G).abs().sum(-1) + a.abs() @ self.rest


def _relaxation(lo: np.ndarray, hi: np.ndarray, split: np.ndarray | None):
    """Per neuron (D, n): active / unstable masks and the chord above, s_up z + c_up.

    A split neuron is active (z >= 0 on its domain: relu = z) or inactive (relu = 0) there. The
    chord's slope hi / (hi - lo) is rounded up (fl(hi - lo) and the quotient each carry an ulp), and
    its intercept -s_up lo >= 0 as well: the line is then above the exact chord on [lo, hi]."""
    act, ina = lo >= 0.0, hi <= 0.0
    if split is not None:
        act, ina = act | (split > 0), ina | (split < 0)
    uns = ~(act | ina)
    width = np.where(uns, hi - lo, 1.0)
    s_up = np.where(uns, hi / width * (1.0 + 4.0 * _EPS), 0.0)
    c_up = np.where(uns, -s_up * lo * (1.0 + 4.0 * _EPS), 0.0)
    return act.astype(np.float64), uns.astype(np.float64), s_up, c_up


def _backward(tn: _Torch, k: int, lam, relax: list, alpha: list, beta: list | None, splits: list | None):
    """Linear bound of lam . z_k (lam (D, R, n_k)) over the domains: (a_s (D, R, p), const (D, R),
    the coefficients on each hidden layer's output (list, layer j at j; then lam itself where
    layer k has splits of its own, whose constraints enter through beta[k])). Differentiable."""
    on_h = [None] * k
    if beta is not None and splits is not None and len(splits) > k:
        # Splits in the target layer itself: over {sigma_i z_k,i >= 0}, lam . z_k <= (lam + beta sigma) . z_k.
        on_h.append(lam)
        lam = lam + beta[k] * splits[k][:, None]
    const = lam @ tn.b[k]
    a = lam @ tn.W[k]
    for j in range(k - 1, -1, -1):
        act, uns, s_up, c_up = relax[j]
        on_h[j] = a
        pos, neg = a.clamp(min=0.0), a.clamp(max=0.0)
        g = a * act[:, None] + uns[:, None] * (pos * s_up[:, None] + neg * alpha[j])
        const = const + (pos * c_up[:, None]).sum(-1)
        if beta is not None and splits is not None:
            g = g + beta[j] * splits[j][:, None]
        const = const + g @ tn.b[j]
        a = g @ tn.W[j]
    return a, const, on_h


def _sound(net: Network, S: ConvexSet, k: int, lam, relax_np: list, alpha: list, beta, splits, d):
    """(bound (D, R), a (D, R, p)): the bound of lam . z_k + d . s over each domain and its
    coefficients on s, in float64 with its rounding bounded:
    the computation of _backward once more with magnitudes (absolute values throughout), and
    gamma_N times them added, N the longest chain of roundings (products, sums, the input)."""
    widths = [W.shape[1] for W, _ in net.layers[: k + 1]]
    N = 2 * (sum(widths) + 4 * (k + 1) + 8)
    gamma = N * _EPS / (1.0 - N * _EPS)
    W, b = net.layers[k]
    lmag = np.abs(lam)
    if beta is not None and splits is not None and len(splits) > k:
        lam = lam + beta[k] * splits[k][:, None]
        lmag = lmag + beta[k] * np.abs(splits[k][:, None])
    const = lam @ b
    cmag = lmag @ np.abs(b)
    a = lam @ W
    amag = lmag @ np.abs(W)
    for j in range(k - 1, -1, -1):
        act, uns, s_up, c_up = relax_np[j]
        al = alpha[j]
        pos, neg = np.maximum(a, 0.0), np.minimum(a, 0.0)
        g = a * act[:, None] + uns[:, None] * (pos * s_up[:, None] + neg * al)
        gmag = amag * (act[:, None] + uns[:, None] * np.maximum(s_up[:, None], al))
        const = const + (pos * c_up[:, None]).sum(-1)
        cmag = cmag + (amag * c_up[:, None]).sum(-1)
        if beta is not None and splits is not None:
            g = g + beta[j] * splits[j][:, None]
            gmag = gmag + beta[j] * np.abs(splits[j][:, None])
        Wj, bj = net.layers[j]
        const, cmag = const + g @ bj, cmag + gmag @ np.abs(bj)
        a, amag = g @ Wj, gmag @ np.abs(Wj)
    if d is not None:
        a, amag = a + d, amag + np.abs(d)
    D, R, p = a.shape
    value = S.support(a.reshape(D * R, p)).reshape(D, R) + const
    err = gamma * (amag @ S.magnitude + cmag + np.abs(value))
    value = value + err
    return np.where(np.isnan(value), np.inf, value), a  # an overflow bounds nothing


def _steps(tn: _Torch, k: int, lam, relax: list, alpha: list, beta: list | None, splits: list | None, d, steps: int):
    """Projected Adam steps on alpha (in [0, 1]) and beta (>= 0) for the surrogate bound summed
    over rows. Returns the final (alpha, beta) as numpy arrays."""
    import torch

    t = torch.from_numpy
    relax_t = [tuple(t(x) for x in r) for r in relax]
    lam_t = t(np.array(lam, dtype=np.float64))  # a writable copy: torch takes no read-only array
    d_t = None if d is None else t(np.array(d, dtype=np.float64))
    al = [t(x.copy()).requires_grad_(True) for x in alpha]
    be = None if beta is None else [t(x.copy()).requires_grad_(True) for x in beta]
    sp = None if splits is None else [t(s.astype(np.float64)) for s in splits]
    if steps > 0:
        # beta's natural size is that of the coefficients it is added to: scale its steps by them.
        with torch.no_grad():
            _, _, on_h = _backward(tn, k, lam_t, relax_t, al, be, sp)
            scale = [h.abs().mean(-1, keepdim=True) + 1e-12 for h in on_h]
        params = al + ([] if be is None else be)
        moments = [(torch.zeros_like(x), torch.zeros_like(x)) for x in params]
        for step in range(1, steps + 1):
            bb = None if be is None else [x * s for x, s in zip(be, scale)]
            a, const, _ = _backward(tn, k, lam_t, relax_t, al, bb, sp)
            if d_t is not None:
                a = a + d_t
            grads = torch.autograd.grad((tn.h(a) + const).sum(), params)
            with torch.no_grad():
                _adam(params, grads, moments, step, LR)
                for x in al:
                    x.clamp_(0.0, 1.0)
                if be is not None:
                    for x in be:
                        x.clamp_(min=0.0)
        if be is not None:
            with torch.no_grad():
                for x, s in zip(be, scale):
                    x.mul_(s)
    # A step that met an overflow leaves nan: 0 is a valid alpha and beta (any value in range is).
    alpha_out = [np.nan_to_num(x.detach().numpy(), nan=0.0, posinf=1.0, neginf=0.0) for x in al]
    beta_out = None if be is None else [np.nan_to_num(x.detach().numpy(), nan=0.0, posinf=0.0) for x in be]
    return alpha_out, beta_out


def _adam(params: list, grads: tuple, moments: list, step: int, lr: float) -> None:
    """One Adam step (Kingma and Ba 2015) in place: a few lines, where torch.optim costs seconds
    of imports."""
    b1, b2 = 0.9, 0.999
    for x, g, (m, v) in zip(params, grads, moments):
        m.mul_(b1).add_(g, alpha=1.0 - b1)
        v.mul_(b2).addcmul_(g, g, value=1.0 - b2)
        denom = (v / (1.0 - b2**step)).sqrt_().add_(1e-12)
        x.addcdiv_(m, denom, value=-lr / (1.0 - b1**step))


def _adaptive_alpha(lo: np.ndarray, hi: np.ndarray, R: int) -> np.ndarray:
    """CROWN's lower slopes (1 where the neuron is more on than off), per row: (D, R, n)."""
    a0 = (hi >= -lo).astype(np.float64)
    return np.repeat(a0[:, None, :], R, axis=1)


def root_bounds(net: Network, S: ConvexSet, box_radius: np.ndarray, steps: int = ROOT_STEPS) -> list:
    """Pre-activation bounds (lo, hi) of every hidden layer over S, each (n_k,): the first layer's
    by h_S exactly, each later one by alpha-optimised CROWN concretised by h_S, intersected with
    CROWN's over the box |s| <= box_radius (a box around S)."""
    W0, b0 = net.layers[0]
    h = S.support(np.vstack([W0, -W0]))
    n0 = W0.shape[0]
    # b0 +- h: one rounding each, on values of size |b0| + h.
    err = 2.0 * _EPS * (np.abs(b0) + h[:n0] + h[n0:])
    box = preactivation_bounds(net, np.zeros((1, box_radius.size)), box_radius[None])
    bounds = [(np.maximum(b0 - h[n0:] - err, box[0][0][0]), np.minimum(b0 + h[:n0] + err, box[0][1][0]))]
    tn = _Torch.of(net, S)
    for k in range(1, len(net.layers) - 1):
        n = net.layers[k][0].shape[0]
        lam = np.vstack([np.eye(n), -np.eye(n)])[None]
        relax = [_relaxation(lo[None], hi[None], None) for lo, hi in bounds]
        alpha = [_adaptive_alpha(lo[None], hi[None], 2 * n) for lo, hi in bounds]
        plain = _sound(net, S, k, lam, relax, alpha, None, None, None)[0][0]  # CROWN's own slopes
        alpha, _ = _steps(tn, k, lam, relax, alpha, None, None, None, steps)
        v = np.minimum(plain, _sound(net, S, k, lam, relax, alpha, None, None, None)[0][0])
        bounds.append((np.maximum(-v[n:], box[k][0][0]), np.minimum(v[:n], box[k][1][0])))
    return bounds


@dataclass
class BabResult:
    """Sound bounds per row over S: values (domains, R), each row's bound the column maximum."""

    values: np.ndarray
    domains: int  # domains bounded
    exhausted: bool  # the domain budget ran out before every domain was below its threshold
    upper: np.ndarray = field(init=False)

    def __post_init__(self):
        self.upper = self.values.max(axis=0)


def branch_and_bound(
    net: Network,
    S: ConvexSet,
    C: np.ndarray,
    d: np.ndarray,
    threshold: np.ndarray,
    max_domains: int,
    box_radius: np.ndarray,
    bounds: list | None = None,
    refine: Callable[[np.ndarray], np.ndarray] | None = None,
) -> BabResult:
    """Upper bounds of c_r . f(s) + d_r . s over S (rows C (R, m), d (R, p)), refined by ReLU
    splits until every domain's rows lie below `threshold` (R,; inf: never split for that row),
    no unstable neuron is left to split, or max_domains domains have been bounded.

    refine(a) (a: each new domain's final coefficients on s, (D, R, p)) may return a new
    threshold: the caller's points of S at which the rows are large (steering only)."""
    if bounds is None:
        report("neuron splits, the root's pre-activation bounds")
        bounds = root_bounds(net, S, box_radius)
    tn = _Torch.of(net, S)
    L = len(net.layers) - 1
    R = C.shape[0]
    lam0 = C  # (R, n_L): the objective on the output layer
    # One domain: no split. Per layer, each domain's splits (D, n_j) in {-1, 0, 1} and bounds.
    new = {
        "splits": [np.zeros((1, lo.size), dtype=np.int8) for lo, _ in bounds],
        "l": [lo[None].copy() for lo, _ in bounds],
        "u": [hi[None].copy() for _, hi in bounds],
        "alpha": [_adaptive_alpha(lo[None], hi[None], R) for lo, hi in bounds],
        "beta": [np.zeros((1, R, lo.size)) for lo, _ in bounds],
    }
    pool = {key: [x[:0] for x in v] for key, v in new.items()}
    pool_values = np.zeros((0, R))
    count, exhausted = 0, False
    steps = ROOT_STEPS
    inherited = np.full((1, R), np.inf)
    while True:
        Dn = new["splits"][0].shape[0]
        relax = [_relaxation(lo, hi, sp) for lo, hi, sp in zip(new["l"], new["u"], new["splits"])]
        lam = np.broadcast_to(lam0, (Dn, *lam0.shape))
        dd = np.broadcast_to(d, (Dn, *d.shape))
        if count == 0:  # the root: never above CROWN's own slopes, whatever the steps do
            inherited = _sound(net, S, L, lam, relax, new["alpha"], None, None, dd)[0]
        new["alpha"], new["beta"] = _steps(tn, L, lam, relax, new["alpha"], new["beta"], new["splits"], dd, steps)
        sp = [x.astype(np.float64) for x in new["splits"]]
        values, a_s = _sound(net, S, L, lam, relax, new["alpha"], new["beta"], sp, dd)
        # A child lies inside its parent: the parent's bound holds on it too.
        values = np.minimum(values, inherited)
        count += Dn
        report(f"neuron splits, {count} {'domain' if count == 1 else 'domains'}", often=True)
        if refine is not None:
            threshold = refine(a_s)
        pool_values = np.vstack([pool_values, values])
        for key in pool:
            pool[key] = [np.concatenate([p_, n_]) for p_, n_ in zip(pool[key], new[key])]
        excess = np.max(_values_over(pool_values, threshold), axis=1)
        # Candidates: unstable on the domain, not yet split.
        cand = [(lo < 0) & (hi > 0) & (sp == 0) for lo, hi, sp in zip(pool["l"], pool["u"], pool["splits"])]
        splittable = np.any(np.concatenate(cand, axis=1), axis=1)
        open_ = np.nonzero((excess > 1.0) & splittable)[0]
        if not open_.size:
            break
        if count + 2 * min(open_.size, SPLIT_BATCH) > max_domains:
            exhausted = True
            break
        worst = open_[np.argsort(-excess[open_])[:SPLIT_BATCH]]
        layer, neuron = _choose(net, S, pool, worst, cand, lam0, threshold, pool_values)
        rows = np.concatenate([worst, worst])
        new = {key: [x[rows].copy() for x in v] for key, v in pool.items()}
        n_w = worst.size
        for i in range(n_w):
            j, k = layer[i], neuron[i]
            new["splits"][j][i, k], new["splits"][j][n_w + i, k] = 1, -1
            new["l"][j][i, k] = max(new["l"][j][i, k], 0.0)
            new["u"][j][n_w + i, k] = min(new["u"][j][n_w + i, k], 0.0)
        inherited = pool_values[rows]
        empty = _tighten(net, S, tn, new, int(layer.min()))
        if np.any(empty):
            # No point of S meets these splits (their bounds contradict): nothing to bound.
            new = {key: [x[~empty] for x in v] for key, v in new.items()}
            inherited = inherited[~empty]
        keep = np.ones(pool_values.shape[0], dtype=bool)
        keep[worst] = False
        pool_values = pool_values[keep]
        for key in pool:
            pool[key] = [x[keep] for x in pool[key]]
        steps = DOMAIN_STEPS
        if not new["splits"][0].shape[0]:
            break
    return BabResult(pool_values, count, exhausted)


def _tighten(net: Network, S: ConvexSet, tn: _Torch, dom: dict, first: int) -> np.ndarray:
    """Recompute, in place, the pre-activation bounds of the hidden layers from `first` on for
    each domain (CROWN with its splits' exact relaxations and their constraints through beta,
    those of the same layer included, concretised by h_S; intersected with the bounds it had).
    Returns the domains found empty (some bound crossed: lo > hi)."""
    D = dom["splits"][0].shape[0]
    empty = np.zeros(D, dtype=bool)
    for k in range(first, len(net.layers) - 1):
        lo, hi = dom["l"][k], dom["u"][k]
        # Only neurons still unstable and unsplit in some domain: a stable neuron's relaxation
        # is exact whatever its bounds (the same rows for the batch keep the products batched).
        cols = np.flatnonzero(np.any((lo < 0) & (hi > 0) & (dom["splits"][k] == 0), axis=0))
        if not cols.size:
            continue
        c, eye = cols.size, np.eye(net.layers[k][0].shape[0])[cols]
        lam = np.broadcast_to(np.vstack([eye, -eye]), (D, 2 * c, eye.shape[1]))
        relax = [_relaxation(a, b, sp) for a, b, sp in zip(dom["l"][:k], dom["u"][:k], dom["splits"][:k])]
        alpha = [_adaptive_alpha(a, b, 2 * c) for a, b in zip(dom["l"][:k], dom["u"][:k])]
        splits = dom["splits"][: k + 1]  # layer k's own splits too (the Lagrangian over S cut by them)
        beta = [np.zeros((D, 2 * c, x.shape[1])) for x in splits]
        if TIGHTEN_STEPS:
            alpha, beta = _steps(tn, k, lam, relax, alpha, beta, splits, None, TIGHTEN_STEPS)
        sp = [x.astype(np.float64) for x in splits]
        v, _ = _sound(net, S, k, lam, relax, alpha, beta, sp, None)
        lo[:, cols] = np.maximum(lo[:, cols], -v[:, c:])
        hi[:, cols] = np.minimum(hi[:, cols], v[:, :c])
        empty |= np.any(lo > hi, axis=1)
    return empty


def _values_over(values: np.ndarray, threshold: np.ndarray) -> np.ndarray:
    """values / threshold per row (0 where the threshold is infinite: no row forces a split)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # a ratio only steers
        return np.where(np.isfinite(threshold), values / np.maximum(threshold, np.finfo(float).tiny), 0.0)


def _choose(net, S, pool, worst, cand, lam0, threshold, values):
    """The neuron to split in each domain: the largest BaBSR-like score, the intercept that the
    chord above costs the rows still over their threshold, sum_r max(a_rj, 0) c_up_j (a_rj the
    row's coefficient on the neuron's output, from the domain's own parameters)."""
    import torch

    t = torch.from_numpy
    tn = _Torch.of(net, S)
    Dn = worst.size
    splits = [s[worst] for s in pool["splits"]]
    ls, us = [x[worst] for x in pool["l"]], [x[worst] for x in pool["u"]]
    relax = [_relaxation(lo, hi, s) for lo, hi, s in zip(ls, us, splits)]
    lam = np.broadcast_to(lam0, (Dn, *lam0.shape))
    open_rows = _values_over(values[worst], threshold) > 1.0  # (Dn, R)
    with torch.no_grad():
        _, _, on_h = _backward(
            tn,
            len(net.layers) - 1,
            t(np.array(lam, dtype=np.float64)),
            [tuple(t(x) for x in r) for r in relax],
            [t(a[worst]) for a in pool["alpha"]],
            [t(x[worst]) for x in pool["beta"]],
            [t(s.astype(np.float64)) for s in splits],
        )
    best = np.full(Dn, -1.0)
    layer, neuron = np.zeros(Dn, dtype=int), np.zeros(Dn, dtype=int)
    for j, a in enumerate(on_h):
        a = a.numpy()
        c_up = relax[j][3]
        score = (np.maximum(a, 0.0) * open_rows[:, :, None]).sum(1) * c_up
        # A tie-break that still prefers the widest unsplit unstable neuron where no chord costs.
        score = score + 1e-9 * (us[j] - ls[j]) * (np.abs(a).sum(1) + 1e-30)
        score = np.where(cand[j][worst], score, -1.0)
        i = np.argmax(score, axis=1)
        s = score[np.arange(Dn), i]
        better = s > best
        best[better], layer[better], neuron[better] = s[better], j, i[better]
    return layer, neuron
