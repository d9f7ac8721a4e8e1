"""A sound, tight bound on the residual u0(e) = pi~(e) - K e over a reachable set Y.

Y is known by its exact support function h_Y (support.measurement_support). CROWN over the
whole of Y is loose when Y holds many ReLU kinks (a behaviour-cloned policy has kinks
everywhere), so here Y is covered by boxes ("tiles") and refined by branch and bound:

* the first tile is Y's bounding box (h_Y in the coordinate directions);
* a tile is dropped when a support halfspace L e <= h_Y(L) separates it from Y (checked with
  a float margin, so rounding cannot drop a tile that touches Y);
* every other tile is bounded by CROWN over the tile (float64, widened by the network's
  rounding error and the quantiser's, bounds.crown), which bounds u0 on tile ∩ Y;
* tiles whose bound exceeds the threshold are split in two along the input that moves the
  first layer most, until every tile is below it or the tile budget runs out.

The answer `upper` is the maximum of the tile bounds over a cover of Y: a sound upper bound of
max_{e in Y} |u0(e)|, whatever the refinement did. `lower` is the largest |u0| seen at points
that are certainly in Y (support points e*(L) of Y and their convex combinations, Y being
convex), used only to decide when refinement is pointless; it is never a bound.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from nncert_cli.bounds.branch import ConvexSet, branch_and_bound, relu_network
from nncert_cli.bounds.crown import SupportSet, crown, crown_over
from nncert_cli.certificates.support import measurement_support
from nncert_cli.loop.initial import FreeResponse
from nncert_cli.loop.transfer import ADD_UP, ERR_SELF, LoopResponse, gamma, outward
from nncert_cli.policy.network import Policy
from nncert_cli.progress import report
from nncert_cli.types import Matrix, Vector

MAX_TILES = 20_000  # tiles bounded per call (the budget that an `inconclusive` names)
MAX_DOMAINS = 600  # neuron-split domains bounded per call (each costs an optimised bound)
NEURON_SPLITS_FROM = 3  # inputs from which Y is cut along neurons, not into tiles
SPLIT_BATCH = 2048  # tiles split at once (vectorised CROWN over the batch)
T_BLOCK = 256  # steps of the horizon per block of the reachable set's sums


@dataclass(frozen=True)
class ResidualBound:
    """max_{e in Y} |u0_j(e)| <= upper_j (sound); u_lower <= pi~(e) <= u_upper on Y (sound)."""

    upper: Vector
    lower: Vector  # |u0| attained at points of Y: a lower bound of the maximum
    u_lower: Vector
    u_upper: Vector
    tiles: int  # tiles bounded
    exhausted: bool  # the tile budget ran out before every tile was below the threshold
    budget: str = "tile budget"  # what ran out, in words (a reason names it)

    def proves(self, target: Vector) -> bool:
        return bool(np.all(self.upper <= target))


class ReachableSet:
    """Y around K for input bounds [w; u0; d; r]: its support function in a fixed set of
    directions (a polytope of support halfspaces around Y), its bounding box and points in it.

    h_Y(L) and the support points e*(L) are both linear in the input bounds, so the per-K work
    (sums over the horizon) is done once and every set of bounds costs a matrix product.
    """

    def __init__(
        self,
        resp: LoopResponse,
        directions: np.ndarray,
        rows: np.ndarray | None = None,
        free: FreeResponse | None = None,
    ):
        """rows: further directions (e.g. the rows of K) whose support is wanted as `row_support`;
        free: the initial set's free response, whose support is added (support.py does the same)."""
        o = resp.out_slices["y"]
        D, H, C = resp.D[o], resp.H[:, o], resp.C_all[o]
        self._resp, self._free = resp, free
        self.p = directions.shape[1]
        self._rows = 0 if rows is None else rows.shape[0]
        if rows is not None:
            directions = np.vstack([directions, rows, -rows])
        self.directions = directions
        L = np.vstack([np.eye(self.p), directions])
        k = directions.shape[0]
        # sum_t |L H[t]| and the support points' sum_t H[t] sign(L H[t]), streamed over blocks of
        # steps: memory O(directions x inputs x T_BLOCK), not O(directions x inputs x T). Any order
        # of summing T nonnegative terms keeps the gamma_T error bound used below.
        LH_abs = np.zeros((L.shape[0], H.shape[2]))
        M_H = np.zeros((k, self.p, H.shape[2]))
        for t0 in range(0, H.shape[0], T_BLOCK):
            LH = np.einsum("kp,tpi->tki", L, H[t0 : t0 + T_BLOCK])
            LH_abs += np.abs(LH).sum(axis=0)
            M_H += np.einsum("tpi,tki->kpi", H[t0 : t0 + T_BLOCK], np.sign(LH[:, self.p :]))
        # sup_t |L C A^t xi0| over the initial set: a constant of the set, added to every h_Y(L).
        self._free_h = np.zeros(L.shape[0]) if free is None else free.support(L, o)
        # h_Y(L) = G(L) @ bounds: the exact support function of measurement_support (with tail).
        # Float error bounded as in support.measurement_support: H's own error, the products with
        # L (gamma_p |L| |M|), the sum of T nonnegative terms (gamma_T).
        absL = np.abs(L)
        g_p, g_T = gamma(max(C.shape[0], 1)), gamma(H.shape[0] + 1)
        head = np.abs(L @ D) + LH_abs
        err = absL @ resp.measurement_impulse_err + g_p * (absL @ (np.abs(D) + np.abs(H).sum(axis=0))) + g_T * head
        LC = np.abs(L @ C) + g_p * (absL @ np.abs(C))
        self._G = (head + err * ERR_SELF) * ADD_UP + LC @ resp.tail_factor
        # e*(L) = M(L) @ bounds: inputs at their bounds with the signs of L Phi[t] (horizon T).
        self._M = D[None] * np.sign(directions @ D)[:, None, :] + M_H
        rng = np.random.default_rng(0)  # fixed: the same set gives the same points
        self._pairs = rng.integers(0, k, size=(4 * k, 2))
        self._mix = rng.uniform(0, 1, size=(4 * k, 1))
        self.set_bounds(np.zeros(H.shape[2]))

    def set_bounds(self, bounds: Vector) -> ReachableSet:
        self.bounds = bounds
        h = outward(self._G @ bounds + self._free_h)
        self.box, self.offsets = h[: self.p], h[self.p :]  # |e_j| <= box_j, L_k e <= offsets_k
        k = self.offsets.size - 2 * self._rows
        self.row_support = self.offsets[k : k + self._rows]  # max_{e in Y} rows_j e
        self.points = self._points(bounds)
        return self

    def _points(self, bounds: Vector) -> np.ndarray:
        """Support points e*(L) (each reached by an admissible input sequence of length T),
        convex combinations and shrunk copies of them, and 0: all points of the convex set Y."""
        pts = self._M @ bounds
        t = self._mix
        mixed = t * pts[self._pairs[:, 0]] + (1 - t) * pts[self._pairs[:, 1]]
        shrunk = (pts[None] * np.array([0.25, 0.5, 0.75])[:, None, None]).reshape(-1, self.p)
        return np.vstack([pts, mixed, shrunk, np.zeros((1, self.p))])

    def support(self, L: np.ndarray) -> np.ndarray:
        """h_Y(L) for rows L (k, p): exact, with the tail bound (support.measurement_support)."""
        return measurement_support(self._resp, self.bounds, self._free)(L)

    def generators(self, count: int = 512) -> tuple[np.ndarray, np.ndarray]:
        """(G (p, g), rest (p,)): Y's largest zonotope generators (the columns of D and H[t]
        scaled by the input bounds) and the box |e| <= rest of the others. Without the tail or
        the initial set: an approximation of Y that steers an optimiser, never a bound."""
        o = self._resp.out_slices["y"]
        D, H = self._resp.D[o], self._resp.H[:, o]
        G = np.hstack([D * self.bounds, (H * self.bounds).transpose(1, 0, 2).reshape(self.p, -1)])
        norms = np.abs(G).sum(axis=0)
        order = np.argsort(-norms)
        top, others = order[:count], order[count:]
        return G[:, top[norms[top] > 0]], np.abs(G[:, others]).sum(axis=1)

    def support_points(self, L: np.ndarray) -> np.ndarray:
        """e*(L) (k, p) for rows L (k, p): the inputs at their bounds with the signs of L Phi[t],
        points of Y (each reached by an admissible input sequence of length T)."""
        o = self._resp.out_slices["y"]
        D, H = self._resp.D[o], self._resp.H[:, o]
        pts = (np.sign(L @ D) * self.bounds) @ D.T
        for t0 in range(0, H.shape[0], T_BLOCK):
            Hb = H[t0 : t0 + T_BLOCK]
            signs = np.sign(np.einsum("kp,tpi->tki", L, Hb)) * self.bounds
            pts = pts + np.einsum("tki,tpi->kp", signs, Hb)
        return pts

    def outside(self, center: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """Tiles (B, p) that a support halfspace separates from Y: min_tile L e > h_Y(L)."""
        L = self.directions
        lo = center @ L.T - radius @ np.abs(L).T
        # Margin for the float error of lo (a few ulps of its terms) and of h_Y (rounded outward).
        scale = np.abs(center) @ np.abs(L).T + radius @ np.abs(L).T + np.abs(self.offsets)
        return np.any(lo > self.offsets + 1e-9 * scale, axis=1)


def default_directions(policy: Policy, K: Matrix, p: int, count: int = 64) -> np.ndarray:
    """Support directions for the polytope around Y: evenly spread in 2-D; else the axes,
    their pairwise diagonals, the first layer's rows, the rows of K and fixed random ones."""
    if p == 1:
        return np.array([[1.0], [-1.0]])
    if p == 2:
        a = np.linspace(0, 2 * np.pi, count, endpoint=False)
        return np.stack([np.cos(a), np.sin(a)], axis=1)
    eye = np.eye(p)
    rows = [eye, -eye]
    i, j = np.triu_indices(p, 1)
    diag = eye[i] + eye[j]
    anti = eye[i] - eye[j]
    rows += [diag, -diag, anti, -anti]
    W1 = policy.layers[0][0]
    rows += [W1, -W1, K, -K]
    rng = np.random.default_rng(1)
    g = rng.normal(size=(count, p))
    rows += [g, -g]
    L = np.vstack(rows)
    norms = np.linalg.norm(L, axis=1)
    keep = norms > 0
    return L[keep] / norms[keep, None]


def residual_bound(
    pi_tilde: Policy,
    K: Matrix,
    Y: ReachableSet,
    target: Vector,
    *,
    rel_tol: float = 1e-3,
    max_tiles: int = MAX_TILES,
    max_domains: int = MAX_DOMAINS,
) -> ResidualBound:
    """Branch and bound for max_{e in Y} |pi~(e) - K e| (per output), refined until every tile
    is below max(target, (1 + rel_tol) lower) or the tile budget runs out.

    Y is cut into tiles first, each bounded by CROWN: cheap, and enough with few inputs. Where
    the tile budget runs out on a loop of NEURON_SPLITS_FROM inputs or more and the network is
    all relu, Y is cut along unstable neurons as well, each part bounded by optimised CROWN over
    Y's exact support (bounds.branch, _neuron_splits); both bounds hold, so each output takes
    the smaller."""
    m, p = K.shape
    # CROWN over Y itself (the support method's bound): sound, often enough on its own, and a
    # cap on the tiles' answer when the tile budget runs out.
    report("one CROWN pass over Y")
    whole_u0, whole_lo, whole_hi = _whole_set_bounds(pi_tilde, K, Y)
    u_pts = pi_tilde(Y.points)
    lower = np.max(np.abs(u_pts - Y.points @ K.T), axis=0)
    # An absolute floor, far below any residual that matters: a residual that is exactly zero
    # (a linear policy against its own K) leaves CROWN's float margin to refine forever.
    floor = 1e-10 * (1.0 + np.abs(K) @ Y.box)
    if np.all(whole_u0 <= target):
        return ResidualBound(whole_u0, lower, whole_lo, whole_hi, 1, False)
    frame = _Frame(pi_tilde, K, Y)
    rb = _tiles(frame, K, Y, target, floor, rel_tol, lower, max_tiles, (whole_u0, whole_lo, whole_hi))
    if not rb.exhausted or p < NEURON_SPLITS_FROM or pi_tilde.quantiser is not None:
        return rb
    if not relu_network(frame.pi_s.network):
        return rb
    # Outputs the tiles settled need no neuron split: their threshold is infinite there.
    settled = rb.upper <= np.maximum(np.maximum(target, floor), (1.0 + rel_tol) * rb.lower)
    goal = np.where(settled, np.inf, target)
    nb = _neuron_splits(frame, Y, goal, floor, rel_tol, rb.lower, max_domains, (whole_u0, whole_lo, whole_hi))
    return ResidualBound(
        upper=np.minimum(rb.upper, nb.upper),
        lower=np.maximum(rb.lower, nb.lower),
        u_lower=np.maximum(rb.u_lower, nb.u_lower),
        u_upper=np.minimum(rb.u_upper, nb.u_upper),
        tiles=rb.tiles + nb.tiles,
        exhausted=nb.exhausted,
        budget=nb.budget,
    )


def _tiles(frame, K: Matrix, Y: ReachableSet, target, floor, rel_tol, lower, max_tiles, whole) -> ResidualBound:
    """The residual over Y by branch and bound over input tiles (the module doc)."""
    m, p = K.shape
    pi_tilde = frame.pi
    whole_u0, whole_lo, whole_hi = whole
    threshold = np.maximum(np.maximum(target, floor), (1.0 + rel_tol) * lower)
    # The pool covers Y: every tile dropped was separated from Y, every split keeps the cover.
    pool_c, pool_r, pool_u0 = np.zeros((0, p)), np.zeros((0, p)), np.zeros((0, m))
    pool_lo, pool_hi = np.zeros((0, m)), np.zeros((0, m))
    new_c, new_r = np.zeros((1, p)), frame.box[None].copy()
    tiles, exhausted = 1, False
    while True:
        keep = ~frame.outside(new_c, new_r)
        new_c, new_r = new_c[keep], new_r[keep]
        if new_c.shape[0]:
            tile_u0, tile_lo, tile_hi = frame.tile_bounds(new_c, new_r)
            tiles += new_c.shape[0]
            report(f"bounding the residual, {tiles} tiles", often=True)
            # Centres inside the polytope are (nearly always) in Y: they sharpen the estimate
            # that decides when to stop, and only that (the bound is the pool's maximum).
            inside = ~frame.outside(new_c, np.zeros_like(new_r))
            if np.any(inside):
                c = new_c[inside] @ frame.T.T
                lower = np.maximum(lower, np.max(np.abs(pi_tilde(c) - c @ K.T), axis=0))
                threshold = np.maximum(np.maximum(target, floor), (1.0 + rel_tol) * lower)
            pool_c, pool_r = np.vstack([pool_c, new_c]), np.vstack([pool_r, new_r])
            pool_u0 = np.vstack([pool_u0, tile_u0])
            pool_lo, pool_hi = np.vstack([pool_lo, tile_lo]), np.vstack([pool_hi, tile_hi])
        excess = np.max(pool_u0 / np.maximum(threshold, np.finfo(float).tiny), axis=1)
        open_ = np.nonzero(excess > 1.0)[0]
        if not open_.size:
            break
        if tiles + 2 * min(open_.size, SPLIT_BATCH) > max_tiles:
            exhausted = True
            break
        worst = open_[np.argsort(-excess[open_])[:SPLIT_BATCH]]
        new_c, new_r = _split(pool_c[worst], pool_r[worst], frame.weight)
        rest = np.ones(pool_c.shape[0], dtype=bool)
        rest[worst] = False
        pool_c, pool_r, pool_u0 = pool_c[rest], pool_r[rest], pool_u0[rest]
        pool_lo, pool_hi = pool_lo[rest], pool_hi[rest]
    upper = np.minimum(outward(pool_u0.max(axis=0, initial=0.0)), whole_u0)
    return ResidualBound(
        upper=upper,
        lower=lower,
        # The pool is never empty: no halfspace separates 0 from Y.
        u_lower=np.maximum(pool_lo.min(axis=0), whole_lo),
        u_upper=np.minimum(pool_hi.max(axis=0), whole_hi),
        tiles=tiles,
        exhausted=exhausted,
        budget=f"tile budget ({max_tiles} tiles per bound)",
    )


def _neuron_splits(frame, Y: ReachableSet, target, floor, rel_tol, lower, max_domains, whole) -> ResidualBound:
    """The residual over Y by branch and bound over the neurons of pi_s (bounds.branch).

    The input set is {s : T s in Y} (T the frame's axes), known by its support: for s = T^-1 e,
    A s = (A T^-1) e <= h_Y(fl(A T')) + |A| |T^-1 - T'| |e| + the rounding of A T', with
    |T^-1 - T'| <= 2 p ortho elementwise (T' T = I + E, |E| <= ortho) and |e_i| <= Y.box_i. The
    domain bounds are of the exact network pi_s (bounds.branch); as for a tile, CROWN's own
    margin 2 F_s and the fold's 2 F(M) (_Frame.tile_bounds) widen them."""
    pi_s, K_s, T = frame.pi_s, frame.K_s, frame.T
    m, p = K_s.shape
    eps = np.finfo(np.float64).eps
    ortho = np.abs(T.T @ T - np.eye(p)).max()
    skew = (2.0 * p * ortho + (p + 10) * eps) * 4.0 * Y.box.sum()

    def support(A: np.ndarray) -> np.ndarray:
        return outward(Y.support(A @ T.T) + np.abs(A).sum(axis=1) * skew)

    G, rest = Y.generators()
    S = ConvexSet(support, frame.box, T.T @ G, np.abs(T.T) @ rest)
    eye = np.eye(m)
    C = np.vstack([eye, -eye, eye, -eye])  # rows: u0 above, u0 below, pi~ above, pi~ below
    d = np.vstack([-K_s, K_s, np.zeros((2 * m, p))])
    seen = [lower]

    def threshold_of(low: Vector) -> Vector:
        thr = np.maximum(np.maximum(target, floor), (1.0 + rel_tol) * low)
        return np.concatenate([thr, thr, np.full(2 * m, np.inf)])

    def refine(a: np.ndarray) -> Vector:
        # Where each domain's bound is attained on Y's steering zonotope: points of Y, whose |u0|
        # decides when refining stops (never a bound).
        rows = a[:, : 2 * m].reshape(-1, p) @ T.T
        pts = Y.support_points(rows[np.abs(rows).sum(axis=1) > 0])
        if pts.size:
            seen[0] = np.maximum(seen[0], np.max(np.abs(frame.pi(pts) - pts @ frame.K.T), axis=0))
        return threshold_of(seen[0])

    bab = branch_and_bound(pi_s.network, S, C, d, threshold_of(lower), max_domains, frame.box, refine=refine)
    v = bab.values
    # CROWN's margin for pi_s (bounds.crown_over) and the fold's (tile_bounds): per row.
    off = 0.0 if pi_s.offset is None else np.abs(pi_s.offset)
    mag = frame.box @ np.abs(T).T
    err = 2.0 * pi_s.float_error(frame.box[None])[0] + 2.0 * frame.pi.float_error(mag[None])[0]
    err = err + 4.0 * eps * (np.abs(v).reshape(-1, 4, m).max(axis=1) + off)
    err4 = np.tile(err, (1, 4)) if err.ndim == 2 else np.tile(err, 4)
    v = v + err4
    up, dn, f_up, f_dn = v[:, :m], v[:, m : 2 * m], v[:, 2 * m : 3 * m], v[:, 3 * m :]
    # The range of pi~ minus that of K e: tighter where the output saturates (Y is symmetric).
    h_K = support(K_s)
    u0 = np.maximum(np.minimum(up, f_up + h_K), np.minimum(dn, f_dn + h_K))
    whole_u0, whole_lo, whole_hi = whole
    return ResidualBound(
        upper=np.minimum(outward(u0.max(axis=0)), whole_u0),
        lower=seen[0],
        u_lower=np.maximum(-f_dn.max(axis=0), whole_lo),
        u_upper=np.minimum(f_up.max(axis=0), whole_hi),
        tiles=bab.domains,
        exhausted=bab.exhausted,
        budget=f"domain budget ({max_domains} neuron-split domains per bound)",
    )


class _Frame:
    """Tiles live in coordinates s aligned with Y: e = T s, T orthonormal (Y's principal axes,
    from its points), so that boxes waste less outside a thin, tilted Y than axis boxes do.

    Soundness does not need T exact: the network seen by the tiles is s -> pi~(T s) (T folded
    into the first layer), the s-box bounds T^-1 e over Y by its support in T's columns with a
    margin for T^-1 != T' in float, and the float error of evaluating pi~ at e (the policy that
    runs) and of the fold are added per tile on top of CROWN's own margin for the folded network
    (tile_bounds has the proof).
    """

    def __init__(self, pi_tilde: Policy, K: Matrix, Y: ReachableSet):
        p = Y.p
        if p > 1:
            _, _, Vt = np.linalg.svd(Y.points, full_matrices=False)
            T = Vt.T if Vt.shape[0] == p else np.eye(p)
        else:
            T = np.eye(1)
        self.T, self.K, self.pi, self.Y = T, K, pi_tilde, Y
        (W1, b1), *rest = pi_tilde.layers
        self.pi_s = replace(pi_tilde, layers=((W1 @ T, b1), *rest), origin=None)  # its running error: tile_bounds
        self.K_s = K @ T
        # |s_j| = |(T^-1 e)_j| <= h_Y(T_j) + |T^-1 - T'| |e|: the second term is a few ulps.
        ortho = np.abs(T.T @ T - np.eye(p)).max()
        self.box = outward(Y.support(T.T) + (p * ortho + 8 * np.finfo(float).eps) * 4.0 * Y.box.sum() + 1e-300)
        self.L = Y.directions @ T
        self.weight = np.abs(W1 @ T).sum(axis=0) + np.abs(self.K_s).sum(axis=0)

    def outside(self, center: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """Tiles separated from Y by a support halfspace: min_tile (L T) s > h_Y(L)."""
        L, off = self.L, self.Y.offsets
        lo = center @ L.T - radius @ np.abs(L).T
        # Margin for the float error of lo and of L T (a few ulps of their terms).
        scale = np.abs(center) @ np.abs(L).T + radius @ np.abs(L).T + np.abs(off)
        return np.any(lo > off + 1e-9 * scale, axis=1)

    def tile_bounds(self, centers: np.ndarray, radii: np.ndarray):
        """Bounds of u0 = pi(e) - K e (pi the policy that runs, or the exact network its
        coefficient errors describe) over e = T s, s in each tile.

        Why the folded first layer needs no coefficient error of its own. Write F(M) for
        self.pi.float_error(M) (Network.float_error: nondecreasing in M), N_s for the network
        of pi_s in exact arithmetic (first layer fl(W1 T), then pi~'s layers), and M = |T| (|c| + r)
        for a tile |s - c| <= r; then |e| = |T s| <= |T| |s| <= M. For e = T s (exact: s is T^-1 e):
        (a) the target (the running float64 policy, or the exact network) is within F(|e|) <= F(M)
            of pi~(e) in exact arithmetic with its float coefficients: F's definition, and its
            coefficient terms rel |W1| M + bias use pi~'s own W1, not fl(W1 T);
        (b) pi~(e) = rest(W1 T s + b1) and N_s(s) = rest(fl(W1 T) s + b1) differ in the first
            layer by |fl(W1 T) - W1 T| |s| <= gamma_p |W1| |T| |s| <= (p + 2) eps |W1| M, F's first-
            layer rounding term at M, and the same later layers carry it on as F's recursion does
            (|W_k| and each activation's Lipschitz constant): <= F(M) again;
        (c) CROWN on pi_s bounds N_s(s) with the margin 2 F_s(|s|) (bounds.crown_over), whose
            coefficient term rel |fl(W1 T)| |s| may be below rel |W1| |T| |s| when W1 T cancels:
            it is only ever used for CROWN's own arithmetic, never for (a) or (b).
        So target = N_s(s) +- CROWN's bound +- 2 F(M): the 2 F(M) added here."""
        u0, lo, hi = _tile_bounds(self.pi_s, self.K_s, centers, radii)
        mag = (np.abs(centers) + radii) @ np.abs(self.T).T
        err = 2.0 * self.pi.float_error(mag)  # (a) + (b) above
        return u0 + err, lo - err, hi + err


def _whole_set_bounds(pi_tilde: Policy, K: Matrix, Y: ReachableSet):
    """|pi~(e) - K e| <= u0 and lo <= pi~(e) <= hi on all of Y, by CROWN over Y (support.py)."""
    lb = crown_over(pi_tilde, SupportSet(Y.support, Y.p))
    K_L, b_L, K_U, b_U = lb.K_L[0], lb.b_L[0], lb.K_U[0], lb.b_U[0]
    linear = np.maximum(Y.support(K_U - K) + b_U, Y.support(K_L - K) - b_L)
    ranged = np.maximum(np.abs(lb.lower[0]), np.abs(lb.upper[0])) + Y.support(K)
    return outward(np.minimum(linear, ranged)), lb.lower[0], lb.upper[0]


def _tile_bounds(pi_tilde: Policy, K: Matrix, centers: np.ndarray, radii: np.ndarray):
    """Per tile: a bound of |pi~(e) - K e| (B, m), and the range of pi~ (B, m) each."""
    lb = crown(pi_tilde, centers, radii)
    Kc = centers @ K.T
    Kr = radii @ np.abs(K).T
    # (K_U - K) e + b_U over the tile, and the same below: CROWN's bound on the residual.
    up = np.einsum("bmp,bp->bm", lb.K_U - K, centers) + np.einsum("bmp,bp->bm", np.abs(lb.K_U - K), radii) + lb.b_U
    lo = np.einsum("bmp,bp->bm", lb.K_L - K, centers) - np.einsum("bmp,bp->bm", np.abs(lb.K_L - K), radii) + lb.b_L
    # The range of pi~ minus the range of K e: tighter where the output saturates.
    up = np.minimum(up, lb.upper - (Kc - Kr))
    lo = np.maximum(lo, lb.lower - (Kc + Kr))
    return np.maximum(up, -lo), lb.lower, lb.upper


def _split(centers: np.ndarray, radii: np.ndarray, weight: np.ndarray):
    """Halve each tile across the input with the largest weighted radius."""
    j = np.argmax(radii * weight, axis=1)
    rows = np.arange(centers.shape[0])
    half = radii.copy()
    half[rows, j] /= 2.0
    shift = np.zeros_like(centers)
    shift[rows, j] = half[rows, j]
    children = np.vstack([centers - shift, centers + shift])
    # fl(c -+ h) is off by an ulp at most: widen the halves by a few ulps so they still cover.
    grow = 4.0 * np.finfo(np.float64).eps * (np.abs(children) + np.vstack([half, half]))
    return children, np.vstack([half, half]) + grow
