"""The grouped relaxation of a wide network for the qc certificate.

docs/method.md, "Quadratic constraints, proved exactly" (wide networks).

One constraint per neuron (qc.py) makes an SDP that grows with the network: past a few dozen
switching or Tanh neurons it cannot be solved in minutes. The grouped form replaces the whole
network before its output clip by an affine map and a remainder. Over a box |e_j| <= box_j that
contains the measurement deviations of the ellipsoid E (E's exact support function), the
pre-clip output v(e) is

    v(e) = v0 + K e + d,   d_i = sum_j p_ij + d0_i,

with two descriptions of the remainder d, each a sound claim over the box:

* sectors (the mean value theorem on the segment [0, e], inside the box): v(e) - v(0) = G e with
  G in the interval hull of the network's Jacobians over the box, so p_ij = (G_ij - K_ij) e_j
  satisfies p_ij^2 <= r_ij^2 e_j^2 with r_ij the interval radius around K_ij (K the interval's
  midpoint), and d0 = v(0) - v0 is the float64 error of v0; this keeps d small where e is;
* a bound |d_i| <= delta_i: CROWN over tiles that cover the box (bounds/crown.py, with the
  network's rounding error and an outward margin for the concretisation); this keeps d bounded
  where the Jacobians spread (a saturating Tanh).

In the lifted loop of qc.py the p_ij are further variables (with |p_ij| <= r_ij box_j as lines),
the sectors are quadratic forms >= 0 with their own multipliers, delta_i -/+ d_i are nonnegative
rows paired with every row, d0 is a bounded channel, and the clip keeps its exact constraints
on v. The fixed point re-bounds r and delta over each new E's box.

The claims the proof adds to qc.verify's: E's measurement deviations lie in the box (exactly,
by the support function), and the r, delta and d0 bound of the LMI are at least those recomputed
over that box at verification (deterministic, so a corrupted one fails).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from fractions import Fraction

import numpy as np

from nncert_cli.bounds.crown import crown, preactivation_bounds
from nncert_cli.certificates import qc
from nncert_cli.loop.transfer import gamma, outward
from nncert_cli.policy.activations import RELU
from nncert_cli.policy.network import Policy
from nncert_cli.types import Matrix, Vector

__all__ = ["TILES", "Grouped", "grouped_net", "lift_remainder", "remainder_bound", "sector_radius", "solve_grouped"]

TILES = 512  # CROWN tiles per remainder bound
SPLIT = 64  # tiles split at once
ROUNDS = 12  # fixed-point rounds on the box
_EPS = float(np.finfo(np.float64).eps)


@dataclass(frozen=True)
class Grouped:
    """v(e) = v0 + K e + sum_j p_.j + d0 for |e_j| <= box_j, with p_ij^2 <= r_ij^2 e_j^2,
    |sum_j p_ij + d0_i| <= delta_i and |d0_i| <= eps0_i."""

    K: Matrix  # (m, p)
    v0: Vector  # (m,)
    box: Vector  # (p,)
    r: Matrix  # (m, p)
    delta: Vector  # (m,)
    eps0: Vector  # (m,)

    def lift(self, lf: qc._Lifted, Ein: np.ndarray) -> np.ndarray:
        return lift_remainder(lf, self, Ein)


def pre_clip(pi_tilde: Policy, v0: Vector) -> Policy:
    """e -> v(e) - v0: the network before its clip (no quantiser, no offset)."""
    return replace(pi_tilde, clip_lo=None, clip_hi=None, quantiser=None, offset=-np.asarray(v0, dtype=np.float64))


def grouped_net(pi_tilde: Policy, g: Grouped) -> qc._Net:
    """The network as qc sees it in the grouped form: inputs [e, d], v = v0 + K e + d, then the
    clip's two ReLU neurons relu(v - hi), relu(lo - v) per output, as in qc._qc_net."""
    m = g.K.shape[0]
    W = np.hstack([g.K, np.eye(m)])
    offset = np.zeros(m) if pi_tilde.offset is None else np.asarray(pi_tilde.offset, dtype=np.float64)
    rng = pi_tilde.clip_range
    layers: tuple = ()
    if rng is not None:
        lo, hi = rng
        layers = (qc._Layer(np.vstack([W, -W]), np.concatenate([g.v0 - hi, lo - g.v0]), RELU),)
    return qc._Net(layers, W, np.asarray(g.v0, dtype=np.float64), rng is not None, offset, g)


def lift_remainder(lf: qc._Lifted, g: Grouped, Ein: np.ndarray) -> np.ndarray:
    """Add the sector variables p_ij to the lifted loop (columns with the lines |p_ij| <= r_ij
    box_j, and the forms r_ij^2 e_j^2 - p_ij^2 >= 0) and the rows delta_i -/+ d_i >= 0; return the
    network's input rows [e, d0 + sum_j p_.j]."""
    num = lf.num
    p, m = g.box.size, g.v0.size
    r, box, delta = num.of(g.r), num.of(g.box), num.of(g.delta)
    zero = num.zeros(1)[0]
    Ein = lf.pad(Ein)
    cols = []
    for i in range(m):
        for j in range(p):
            if not g.r[i, j] > 0:
                continue
            col = lf.cols
            lf.cols += 1
            c = r[i, j] * box[j]
            lf.phis.append(qc._Phi(col, num.zeros(col), zero, -c, zero, c, None, -1, i * p + j))
            E, F = num.zeros(col + 1), num.zeros(col + 1)
            E[: Ein.shape[1]] = Ein[j]
            F[col] = 1
            lf.extra_forms.append(r[i, j] * r[i, j] * np.outer(E, E) - np.outer(F, F))
            cols.append((i, col))
    Ein = lf.pad(Ein)
    for i, col in cols:
        Ein[p + i, col] = Ein[p + i, col] + 1
    for i in range(m):
        for sign in (1, -1):
            row = -sign * Ein[p + i]
            row[lf.one] = row[lf.one] + delta[i]
            lf.extra_rows.append(row)
    return Ein


# -- the claims over the box -----------------------------------------------------------------------


def remainder_bound(pi_tilde: Policy, K: Matrix, v0: Vector, box: Vector, tiles: int = TILES) -> Vector:
    """A sound bound delta of max over |e_j| <= box_j of |v(e) - v0 - K e| (per output).

    The box is covered by tiles, each bounded by CROWN on the pre-clip policy (its margin covers
    the network's float64 evaluation and CROWN's own arithmetic) and concretised over the tile
    with an outward margin for the float products; the worst tiles are halved until the budget
    is spent or the bound is within 5% of what the tile centres attain. The answer is the
    maximum over a cover of the box, whatever the refinement did.
    """
    pre = pre_clip(pi_tilde, v0)
    p = box.size
    weight = np.abs(pi_tilde.layers[0][0]).sum(axis=0) + np.abs(K).sum(axis=0)
    centers, radii = np.zeros((1, p)), np.asarray(box, dtype=np.float64)[None].copy()
    pool_c, pool_r, pool_b = np.zeros((0, p)), np.zeros((0, p)), np.zeros((0, K.shape[0]))
    lower = np.zeros(K.shape[0])
    count = 0
    while True:
        bound = _tile_bounds(pre, K, centers, radii)
        count += centers.shape[0]
        lower = np.maximum(lower, np.max(np.abs(pre(centers) - centers @ K.T), axis=0))
        pool_c, pool_r = np.vstack([pool_c, centers]), np.vstack([pool_r, radii])
        pool_b = np.vstack([pool_b, bound])
        top = pool_b.max(axis=0)
        if np.all(top <= 1.05 * lower + 1e-12 * (1.0 + top)) or count + 2 > tiles:
            break
        excess = np.max(pool_b / np.maximum(top, 1e-300), axis=1)
        worst = np.argsort(-excess)[: min(SPLIT, (tiles - count) // 2)]
        worst = worst[excess[worst] > 1.05 * np.max(lower / np.maximum(top, 1e-300))]
        if not worst.size:
            break
        centers, radii = _split(pool_c[worst], pool_r[worst], weight)
        rest = np.ones(pool_c.shape[0], dtype=bool)
        rest[worst] = False
        pool_c, pool_r, pool_b = pool_c[rest], pool_r[rest], pool_b[rest]
    return outward(pool_b.max(axis=0))


def _tile_bounds(pre: Policy, K: Matrix, c: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Per tile (B, m): max over the tile of |pre(e) - K e|, from CROWN's linear bounds and from
    its output range, each with a margin for the float concretisation (gamma of its length)."""
    lb = crown(pre, c, r)
    g = gamma(c.shape[1] + 4)
    mag = np.abs(c) + r
    up_lin = np.einsum("bmp,bp->bm", lb.K_U - K, c) + np.einsum("bmp,bp->bm", np.abs(lb.K_U - K), r) + lb.b_U
    lo_lin = np.einsum("bmp,bp->bm", lb.K_L - K, c) - np.einsum("bmp,bp->bm", np.abs(lb.K_L - K), r) + lb.b_L
    err_U = g * (np.einsum("bmp,bp->bm", np.abs(lb.K_U) + np.abs(K), mag) + np.abs(lb.b_U))
    err_L = g * (np.einsum("bmp,bp->bm", np.abs(lb.K_L) + np.abs(K), mag) + np.abs(lb.b_L))
    Kc, Kr = c @ K.T, r @ np.abs(K).T
    err_K = g * (mag @ np.abs(K).T + np.abs(lb.upper) + np.abs(lb.lower))
    up = np.minimum(up_lin + err_U, lb.upper - (Kc - Kr) + err_K)
    lo = np.maximum(lo_lin - err_L, lb.lower - (Kc + Kr) - err_K)
    return np.maximum(up, -lo)


def _split(c: np.ndarray, r: np.ndarray, weight: np.ndarray):
    """Halve each tile across its input with the largest weighted radius (children widened by a
    few ulps, so that they still cover the parent after rounding)."""
    j = np.argmax(r * weight, axis=1)
    rows = np.arange(c.shape[0])
    half = r.copy()
    half[rows, j] /= 2.0
    shift = np.zeros_like(c)
    shift[rows, j] = half[rows, j]
    children = np.vstack([c - shift, c + shift])
    radii = np.vstack([half, half])
    return children, radii + 4.0 * _EPS * (np.abs(children) + radii)


def jacobian_interval(pi_tilde: Policy, box: Vector) -> tuple[Matrix, Matrix]:
    """[J_lo, J_hi] (m, p) containing every (Clarke) Jacobian of the pre-clip network over the
    box: interval products of each activation's derivative range on its CROWN pre-activation
    bounds (widened by 1e-9 of their size for CROWN's own rounding), every product and sum
    widened for its float64 rounding."""
    net = pre_clip(pi_tilde, np.zeros(pi_tilde.n_out)).network
    p = box.size
    bounds = preactivation_bounds(net, np.zeros((1, p)), np.asarray(box, dtype=np.float64)[None])
    mid = np.asarray(net.layers[0][0], dtype=np.float64).copy()
    rad = np.zeros_like(mid)
    for k in range(1, len(net.layers)):
        lo_z, hi_z = bounds[k - 1]
        room = 1e-9 * (np.abs(lo_z) + np.abs(hi_z)) + 1e-300
        d_lo, d_hi = net.activations[k - 1].derivative_interval(lo_z[0] - room[0], hi_z[0] + room[0])
        lo_a, hi_a = mid - rad, mid + rad
        grow = 2.0 * _EPS * (np.abs(mid) + rad)
        lo_a, hi_a = lo_a - grow, hi_a + grow
        cands = np.stack([d_lo[:, None] * lo_a, d_lo[:, None] * hi_a, d_hi[:, None] * lo_a, d_hi[:, None] * hi_a])
        lo, hi = cands.min(axis=0), cands.max(axis=0)
        lo, hi = lo - 2.0 * _EPS * np.abs(lo), hi + 2.0 * _EPS * np.abs(hi)
        mid, rad = (lo + hi) / 2.0, (hi - lo) / 2.0
        rad = rad + 2.0 * _EPS * (np.abs(mid) + rad)
        W = net.layers[k][0]
        absW = np.abs(W)
        mid, rad = W @ mid, absW @ rad + gamma(W.shape[1] + 2) * (absW @ (np.abs(mid) + rad))
    return mid - rad, mid + rad


def sector_radius(pi_tilde: Policy, K: Matrix, box: Vector) -> Matrix:
    """r (m, p): |G_ij - K_ij| <= r_ij for every G in the Jacobians' interval hull over the box."""
    J_lo, J_hi = jacobian_interval(pi_tilde, box)
    r = np.maximum(J_hi - K, K - J_lo)
    return outward(np.maximum(r, 0.0) + 4.0 * _EPS * (np.abs(J_lo) + np.abs(J_hi) + np.abs(K)))


def relaxation(pi_tilde: Policy, box: Vector) -> Grouped:
    """The grouped relaxation over the box: K the Jacobian interval's midpoint, v0 = v(0) in
    float64 (d0 its error), r and delta the sound bounds around them."""
    J_lo, J_hi = jacobian_interval(pi_tilde, box)
    K = (J_lo + J_hi) / 2.0
    pre = pre_clip(pi_tilde, np.zeros(pi_tilde.n_out))
    zero = np.zeros((1, box.size))
    v0 = pre(zero)[0]
    return Grouped(K, v0, box, sector_radius(pi_tilde, K, box), remainder_bound(pi_tilde, K, v0, box), _eps0(pi_tilde))


def _eps0(pi_tilde: Policy) -> Vector:
    """|v(0) - v0|: the float64 error of evaluating the pre-clip network at e = 0."""
    pre = pre_clip(pi_tilde, np.zeros(pi_tilde.n_out))
    return outward(2.0 * pre.float_error(np.zeros((1, pi_tilde.n_in)))[0]) + 1e-300


# -- the fixed point and the proof ----------------------------------------------------------------


def with_remainder(base: qc._Loop, eps0: Vector) -> qc._Loop:
    """The loop's channels with d0 (|d0_i| <= eps0_i) appended: an input of the network only."""
    n, p, m = base.A.shape[0], base.to_e.shape[0], eps0.size
    k0 = base.bound.size
    return replace(
        base,
        bound=np.concatenate([base.bound, eps0]),
        to_x=np.hstack([base.to_x, np.zeros((n, m))]),
        to_e=np.hstack([base.to_e, np.zeros((p, m))]),
        names=base.names + [f"d0[{i}]" for i in range(m)],
        to_d=np.hstack([np.zeros((m, k0)), np.eye(m)]),
    )


@dataclass
class State:
    """Where the grouped fixed point stands."""

    grouped: Grouped
    base: qc._Loop  # the loop's channels without d0
    bounds: qc.Bounds  # of the clip's neurons


def _fixed_point(ctx: qc._Context, state: State, margin: float, hint: float | None):
    """(solution, state, rounds) or (None, reason, rounds). Each round: the SDP for the
    relaxation over the box, then the box and the clip's bounds over the new E; done when both
    hold over it, else the relaxation is re-bounded over the new box."""
    pi, problem = ctx.setup.pi_tilde, ctx.problem
    n = problem.plant.n
    for rnd in range(1, ROUNDS + 1):
        g = state.grouped
        loop = with_remainder(state.base, g.eps0)
        ctx.net, ctx.loop = grouped_net(pi, g), loop
        lf = qc._lift(ctx.net, loop.net_rows(qc._Float), qc._Float, n, loop.bound.size, state.bounds)
        sdp = qc._SDP(lf, loop, qc._rows(lf), ctx.objective, ctx.vertices, ctx.rho)
        sdp.margin.value = margin
        sol = sdp.best(hint)
        if sol is None:
            return None, f"no invariant ellipsoid for the grouped network (round {rnd}, delta {_show(g.delta)})", rnd
        hint = sol.lam
        Pinv, why = qc.inverse(sol.P, rnd)
        if Pinv is None:
            return None, why, rnd
        new, ok = qc._next_bounds(lf, ctx.net, state.bounds, Pinv)
        e_lo, e_hi = qc._ranges(lf, loop.input_rows(qc._Float), Pinv)
        e_bar = np.maximum(-e_lo, e_hi)
        inside = bool(np.all(e_bar <= g.box * (1.0 - 1e-7)))
        if not np.all(e_bar <= state.base.e_mag):
            state.base = qc._channels(problem, ctx.setup, 2.0 * e_bar, state.base.S)
            ok = False
        if ok and inside:
            return sol, state, rnd
        if sol.t > 1e4:
            return None, "no invariant ellipsoid near the limits: the grouped remainder runs away", rnd
        state.bounds = new
        state.grouped = relaxation(pi, e_bar * (1.0 + qc.WIDEN) + 1e-300)
    return None, f"the grouped remainder did not settle in {ROUNDS} rounds", ROUNDS


def _show(v: Vector) -> str:
    return "[" + ", ".join(f"{x:.3g}" for x in np.ravel(v)) + "]"


def verify_grouped(ctx: qc._Context, sol: qc._Solution, state: State) -> tuple[str | None, dict]:
    """qc.verify's claims, then the grouped form's own: E's measurement deviations inside the
    box (exactly), and the relaxation's r, delta and d0 bound at least those recomputed over it."""
    g, loop = state.grouped, ctx.loop
    n, m = ctx.problem.plant.n, g.v0.size
    pi = ctx.setup.pi_tilde
    if ctx.net.grouped is not g or not np.array_equal(loop.bound[-m:], g.eps0):
        return "the grouped relaxation is not the one in the LMI", {}
    if loop.to_d is None or not np.array_equal(loop.to_d, np.hstack([np.zeros((m, loop.bound.size - m)), np.eye(m)])):
        return "the grouped remainder d0 is not the network's last input channels", {}
    failed, bars = qc.verify(ctx, sol, state.bounds)
    if failed is not None:
        return failed, {}
    Pinv = qc.exact.inverse(qc.exact.fractions((sol.P + sol.P.T) / 2.0))
    lf = qc._lift(ctx.net, loop.net_rows(qc._Exact), qc._Exact, n, loop.bound.size, state.bounds)
    rows = loop.input_rows(qc._Exact)
    for sign, name in ((1, "upper"), (-1, "lower")):
        if not np.all(qc._proves_at_most(lf, sign * rows, g.box, Pinv)):
            return f"the measurement box of the grouped form ({name}) failed in exact arithmetic", {}
    claims = (
        ("delta", g.delta, remainder_bound(pi, g.K, g.v0, g.box)),
        ("sector radius", g.r, sector_radius(pi, g.K, g.box)),
        ("d0 bound", g.eps0, _eps0(pi)),
    )
    for name, used, need in claims:
        if not all(Fraction(a) >= Fraction(b) for a, b in zip(np.ravel(used), np.ravel(need))):
            return f"the grouped {name} is below its bound over the box", {}
    return None, bars


def initial_state(ctx: qc._Context) -> State:
    """Round 0: the linear loop's measurement bound as the box (e_mag is 4x it)."""
    pi = ctx.setup.pi_tilde
    g = relaxation(pi, np.asarray(ctx.loop.e_mag, dtype=np.float64) / 4.0)
    return State(g, ctx.loop, qc._at_equilibrium(grouped_net(pi, g)))


def solve_grouped(ctx: qc._Context):
    """(solution, state, failed, bars, rounds) of the grouped form: the fixed point, then the
    exact proof, with more margin where the rounded answer fails the exact LMI (as qc does)."""
    state, hint, rounds = initial_state(ctx), None, 0
    sol, failed, bars = None, None, {}
    for margin in (qc.MARGIN, 10 * qc.MARGIN, 100 * qc.MARGIN):
        sol, found, used = _fixed_point(ctx, state, margin, hint)
        rounds += used
        if sol is None:
            failed = found
            break
        state, hint = found, sol.lam
        failed, bars = verify_grouped(ctx, sol, state)
        if failed is None or "LMI" not in failed:
            break
    return sol, state, failed, bars, rounds
