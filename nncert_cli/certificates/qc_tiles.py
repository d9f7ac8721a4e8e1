"""The tiled form of the qc certificate for wide networks: one LMI per tile of the measurement box.

docs/method.md, "Quadratic constraints, proved exactly" (wide networks).

Over a box |e_j| <= box_j that contains the measurement deviations of the ellipsoid E (E's exact
support function), the box is cut into tiles (bisection, each cut at a float that both halves
share, so the tiles cover the box exactly). On each tile CROWN bounds the network before its
clip by two affine functions of e (bounds/crown.py: float64, widened by the network's rounding
error and CROWN's own), K_L e + b_L <= v(e) <= K_U e + b_U, and its range [v_lo, v_hi]. In the
lifted loop of qc.py a tile's network is v = v0 + K e + d (K, v0 the midpoints of CROWN's lines)
with the nonnegative rows

    d - (K_L - K) e - (b_L - v0),   (K_U - K) e + (b_U - v0) - d,   e_j - lo_j,   hi_j - e_j,

paired with every row, and the clip's exact constraints with its ReLU bounds from [v_lo, v_hi]
(no fixed point on them: they hold on the whole tile). E is invariant if the S-procedure's LMI
holds on every tile, with one P and lambda and each tile's own multipliers: every state of E
has its measurement in some tile, and there that tile's constraints hold.

The tiles refine where the clipped output's CROWN gap is largest; a tile where the clip holds
the output at one level has no gap. The fixed point grows the box from the linear loop's until
the new E's box lies inside the one tiled. The proof (`verify_tiled`): lambda, P > 0, each
tile's LMI exactly, E's measurement deviations inside the box (exactly), the tiles regenerated
from the box and equal to those in the LMI (the tiling and CROWN are deterministic), and the
bounds on xi, e, u as qc proves them (u from the tiles' ranges).
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from nncert_cli.bounds.crown import crown
from nncert_cli.certificates import exact, qc
from nncert_cli.certificates.qc_grouped import pre_clip
from nncert_cli.loop.transfer import gamma
from nncert_cli.policy.activations import RELU
from nncert_cli.policy.network import Policy
from nncert_cli.types import Matrix, Vector

__all__ = ["TILES", "Tile", "solve_tiled", "tiles_of", "verify_tiled"]

TILES = 32  # tiles (LMIs) per round
ROUNDS = 12  # fixed-point rounds on the box
_EPS = float(np.finfo(np.float64).eps)


@dataclass(frozen=True)
class Tile:
    """lo <= e <= hi; there K_L e + b_L <= v(e) <= K_U e + b_U and v_lo <= v(e) <= v_hi."""

    lo: Vector  # (p,)
    hi: Vector
    K_L: Matrix  # (m, p)
    b_L: Vector  # (m,)
    K_U: Matrix
    b_U: Vector
    v_lo: Vector  # (m,)
    v_hi: Vector
    K: Matrix  # (m, p) the lines' midpoint
    v0: Vector  # (m,)

    def lift(self, lf: qc._Lifted, Ein: np.ndarray) -> np.ndarray:
        """d as one column per output (its lines: the constant range of d over the tile), the
        rows above, and the network's inputs [e, d] as rows of zeta."""
        num = lf.num
        p, m = self.lo.size, self.v0.size
        zero = num.zeros(1)[0]
        scalar = (lambda x: Fraction(float(x))) if num.exact else float
        Ein = lf.pad(Ein)
        d_lo, d_hi = self.d_range()
        cols = []
        for i in range(m):
            col = lf.cols
            lf.cols += 1
            lf.phis.append(qc._Phi(col, num.zeros(col), zero, scalar(d_lo[i]), zero, scalar(d_hi[i]), None, -1, i))
            cols.append(col)
        Ein = lf.pad(Ein)
        D = num.zeros((m, lf.cols))
        for i, col in enumerate(cols):
            D[i, col] = 1
        E = Ein[:p]
        KL, KU, K = num.of(self.K_L), num.of(self.K_U), num.of(self.K)
        bL, bU, v0 = num.of(self.b_L), num.of(self.b_U), num.of(self.v0)
        for i in range(m):
            below = D[i] - (KL[i] - K[i]) @ E
            below[lf.one] = below[lf.one] - (bL[i] - v0[i])
            above = (KU[i] - K[i]) @ E - D[i]
            above[lf.one] = above[lf.one] + (bU[i] - v0[i])
            lf.extra_rows.extend([below, above])
        lo, hi = num.of(self.lo), num.of(self.hi)
        for j in range(p):
            up, down = E[j].copy(), -E[j]
            up[lf.one] = up[lf.one] - lo[j]
            down[lf.one] = down[lf.one] + hi[j]
            lf.extra_rows.extend([up, down])
        return np.vstack([Ein, D])

    def d_range(self) -> tuple[Vector, Vector]:
        """Float bounds of d = v - v0 - K e over the tile, rounded outward (the lines of d)."""
        c, r = (self.lo + self.hi) / 2.0, (self.hi - self.lo) / 2.0
        mag = np.abs(c) + r
        g = gamma(c.size + 4)
        lo = (self.K_L - self.K) @ c - np.abs(self.K_L - self.K) @ r + self.b_L - self.v0
        hi = (self.K_U - self.K) @ c + np.abs(self.K_U - self.K) @ r + self.b_U - self.v0
        err_L = g * ((np.abs(self.K_L) + np.abs(self.K)) @ mag + np.abs(self.b_L) + np.abs(self.v0))
        err_U = g * ((np.abs(self.K_U) + np.abs(self.K)) @ mag + np.abs(self.b_U) + np.abs(self.v0))
        return lo - err_L - 1e-300, hi + err_U + 1e-300


def _crown_tiles(pre: Policy, lo: np.ndarray, hi: np.ndarray) -> list[Tile]:
    """Tiles with CROWN's bounds over boxes (B, p) lo..hi (each CROWN box widened to cover)."""
    c = (lo + hi) / 2.0
    r = (hi - lo) / 2.0
    r = r + 4.0 * _EPS * (np.abs(c) + r) + 1e-300  # fl(c) -+ fl(r) covers [lo, hi]
    lb = crown(pre, c, r)
    out = []
    for t in range(lo.shape[0]):
        K = (lb.K_L[t] + lb.K_U[t]) / 2.0
        v0 = (lb.b_L[t] + lb.b_U[t]) / 2.0
        out.append(Tile(lo[t], hi[t], lb.K_L[t], lb.b_L[t], lb.K_U[t], lb.b_U[t], lb.lower[t], lb.upper[t], K, v0))
    return out


def _gap(tile: Tile, clip) -> float:
    """The largest width of CROWN's bounds over the tile, after the clip (0 where it holds the
    output at a level): what refining the tile could gain."""
    c, r = (tile.lo + tile.hi) / 2.0, (tile.hi - tile.lo) / 2.0
    dK = tile.K_U - tile.K_L
    width = dK @ c + np.abs(dK) @ r + tile.b_U - tile.b_L
    if clip is not None:
        lo, hi = clip
        held = (tile.v_lo >= hi) | (tile.v_hi <= lo)
        width = np.where(held, 0.0, np.minimum(width, hi - lo))
    return float(np.max(width))


def tiles_of(pi_tilde: Policy, box: Vector, count: int | None = None) -> list[Tile]:
    """The tiles of |e_j| <= box_j: the tile of largest gap halved first (across the input whose
    half-width most moves the network's lines), until `count` (default TILES); deterministic in
    its inputs."""
    count = TILES if count is None else count
    pre = pre_clip(pi_tilde, np.zeros(pi_tilde.n_out))
    clip = pi_tilde.clip_range
    box = np.asarray(box, dtype=np.float64)
    tiles = _crown_tiles(pre, -box[None], box[None])
    gaps = [_gap(t, clip) for t in tiles]
    while len(tiles) < count:
        worst = int(np.argmax(gaps))  # the first of equal gaps: deterministic
        t = tiles[worst]
        weight = (np.abs(t.K_L) + np.abs(t.K_U)).sum(axis=0) + 1e-300
        order = np.argsort(-(t.hi - t.lo) * weight, kind="stable")
        for j in order:
            mid = t.lo[j] + (t.hi[j] - t.lo[j]) / 2.0
            if t.lo[j] < mid < t.hi[j]:
                break
        else:
            gaps[worst] = -1.0  # too thin to halve in floats
            if max(gaps) < 0.0:
                break
            continue
        a_hi, b_lo = t.hi.copy(), t.lo.copy()
        a_hi[j], b_lo[j] = mid, mid  # both halves share the cut: [lo, mid] and [mid, hi]
        halves = _crown_tiles(pre, np.stack([t.lo, b_lo]), np.stack([a_hi, t.hi]))
        tiles[worst : worst + 1] = halves
        gaps[worst : worst + 1] = [_gap(h, clip) for h in halves]
    return tiles


def tile_net(pi_tilde: Policy, tile: Tile) -> tuple[qc._Net, qc.Bounds]:
    """The tile's network as qc lifts it (inputs [e, d], v = v0 + K e + d, then the clip's two
    ReLU neurons) and their bounds from the tile's range of v (rounded outward)."""
    m = tile.K.shape[0]
    W = np.hstack([tile.K, np.eye(m)])
    offset = np.zeros(m) if pi_tilde.offset is None else np.asarray(pi_tilde.offset, dtype=np.float64)
    rng = pi_tilde.clip_range
    if rng is None:
        return qc._Net((), W, tile.v0, False, offset, tile), qc.Bounds([], [], [])
    lo, hi = rng
    layer = qc._Layer(np.vstack([W, -W]), np.concatenate([tile.v0 - hi, lo - tile.v0]), RELU)
    z_lo = np.concatenate([tile.v_lo - hi, lo - tile.v_hi])
    z_hi = np.concatenate([tile.v_hi - hi, lo - tile.v_lo])
    room = 4.0 * _EPS * (np.abs(z_lo) + np.abs(z_hi) + np.abs(np.concatenate([hi, lo]))) + 1e-300
    # The kinds from exact comparisons of floats (v_hi <= hi: relu(v - hi) is off on the tile).
    off = np.concatenate([tile.v_hi <= hi, tile.v_lo >= lo])
    on = np.concatenate([tile.v_lo >= hi, tile.v_hi <= lo])
    kinds = np.where(off, "off", np.where(on, "on", "switch")).astype(object)
    z_lo = np.where(kinds == "switch", np.minimum(z_lo - room, -1e-300), z_lo - room)
    z_hi = np.where(kinds == "switch", np.maximum(z_hi + room, 1e-300), z_hi + room)
    return qc._Net((layer,), W, tile.v0, True, offset, tile), qc.Bounds([kinds], [z_lo], [z_hi])


@dataclass
class _Piece:
    tile: Tile
    net: qc._Net
    bounds: qc.Bounds


def _pieces(pi_tilde: Policy, box: Vector) -> list[_Piece]:
    return [_Piece(t, *tile_net(pi_tilde, t)) for t in tiles_of(pi_tilde, box)]


class _TiledSDP(qc._SDP):
    """One invariance LMI per tile, sharing P and lambda; each tile's multipliers are a slice
    of tau and mu (in tile order)."""

    def __init__(self, parts, loop: qc._Loop, objective, vertices, rho: float):
        import cvxpy as cp

        self.rho = min(max(rho, 0.0), 0.999)
        n = loop.A.shape[0]
        n_tau = sum(len(prods) for _, prods, _, _ in parts)
        n_mu = sum(len(eqs) for _, _, eqs, _ in parts)
        self.P = cp.Variable((n, n), symmetric=True)
        self.tau = cp.Variable(n_tau, nonneg=True)
        self.mu = cp.Variable(max(n_mu, 1))
        self.t = cp.Variable()
        self.lam = cp.Parameter(nonneg=True)
        self.margin = cp.Parameter(nonneg=True, value=qc.MARGIN)
        cons = [self.mu == 0] if n_mu == 0 else []  # (a variable the LMIs do not use has no value)
        a = b = 0
        for M, prods, eqs, lf in parts:
            N = lf.cols
            E11 = np.zeros((N, N))
            E11[lf.one, lf.one] = 1.0
            J = np.zeros((n, N))
            J[:, :n] = np.eye(n)
            R = (1 - self.lam) * E11 + self.lam * (J.T @ self.P @ J)
            tau = self.tau[a : a + len(prods)]
            R = R - cp.reshape(tau @ prods.reshape(len(prods), N * N).astype(float), (N, N), order="C")
            if len(eqs):
                mu = self.mu[b : b + len(eqs)]
                R = R - cp.reshape(mu @ eqs.reshape(len(eqs), N * N).astype(float), (N, N), order="C")
            a, b = a + len(prods), b + len(eqs)
            MP = M.T @ self.P
            L = cp.bmat([[R, MP], [MP.T, self.P]])
            cons.append((L + L.T) / 2 >> self.margin * np.eye(N + n))
        for c, cap in objective:
            block = cp.bmat([[cp.reshape(self.t * cap, (1, 1), order="C"), c[None, :]], [c[:, None], self.P]])
            cons.append((block + block.T) / 2 >> 0)
        for v in vertices:
            cons.append(v @ self.P @ v <= 1.0 - qc.MARGIN)
        self.problem = cp.Problem(cp.Minimize(self.t), cons)


def _parts(pieces: list[_Piece], loop: qc._Loop, num, n: int):
    """Per tile: (M, product forms, equality forms, lifted loop) in `num`'s arithmetic."""
    out = []
    for pc in pieces:
        lf = qc._lift(pc.net, loop.net_rows(num), num, n, loop.bound.size, pc.bounds)
        M, prods, eqs = qc._lmi_parts(lf, loop, qc._rows(lf))
        out.append((M, prods, eqs, lf))
    return out


def _fixed_point(ctx: qc._Context, box: Vector, margin: float, hint: float | None):
    """(solution, (pieces, box), rounds) or (None, reason, rounds)."""
    pi, problem = ctx.setup.pi_tilde, ctx.problem
    n = problem.plant.n
    for rnd in range(1, ROUNDS + 1):
        pieces = _pieces(pi, box)
        parts = _parts(pieces, ctx.loop, qc._Float, n)
        sdp = _TiledSDP(parts, ctx.loop, ctx.objective, ctx.vertices, ctx.rho)
        sdp.margin.value = margin
        sol = sdp.best(hint)
        if sol is None:
            return None, f"no invariant ellipsoid over the {len(pieces)} tiles (round {rnd})", rnd
        hint = sol.lam
        Pinv, why = qc.inverse(sol.P, rnd)
        if Pinv is None:
            return None, why, rnd
        e_lo, e_hi = qc._ranges(parts[0][3], ctx.loop.input_rows(qc._Float), Pinv)
        e_bar = np.maximum(-e_lo, e_hi)
        ok = bool(np.all(e_bar <= box * (1.0 - 1e-7)))
        if not np.all(e_bar <= ctx.loop.e_mag):
            ctx.loop = qc._channels(problem, ctx.setup, 2.0 * e_bar, ctx.loop.S)
            ok = False
        if ok:
            return sol, (pieces, box), rnd
        if sol.t > 1e4:
            return None, "no invariant ellipsoid near the limits: the tiled box runs away", rnd
        box = e_bar * (1.0 + qc.WIDEN) + 1e-300
    return None, f"the tiled box did not settle in {ROUNDS} rounds", ROUNDS


def verify_tiled(ctx: qc._Context, sol: qc._Solution, pieces: list[_Piece], box: Vector) -> tuple[str | None, dict]:
    """Every claim of the tiled certificate, exactly: (None, bars) or (the claim that failed, {})."""
    pi, n = ctx.setup.pi_tilde, ctx.problem.plant.n
    try:
        lam = float(sol.lam)
        if not (0.0 < lam < 1.0):
            raise qc._Failed("lambda outside (0, 1)")
        P = (sol.P + sol.P.T) / 2.0
        tau = np.where(sol.tau > 1e-12, sol.tau, 0.0)
        mu = np.where(np.abs(sol.mu) > 1e-12, sol.mu, 0.0)
        if not (np.all(np.isfinite(P)) and np.all(np.isfinite(tau)) and np.all(np.isfinite(mu))):
            raise qc._Failed("the solver's answer is not finite")
        again = tiles_of(pi, box)
        if len(again) != len(pieces) or not all(_same(a, pc.tile) for a, pc in zip(again, pieces)):
            raise qc._Failed("the tiles of the LMI are not the tiles of the box")
        Pf = exact.fractions(P)
        if not exact.is_positive_definite(Pf)[0]:
            raise qc._Failed("P > 0 failed in exact arithmetic")
        parts = _parts(pieces, ctx.loop, qc._Exact, n)
        a = b = 0
        for t, (M, prods, eqs, lf) in enumerate(parts):
            if a + len(prods) > tau.size or b + len(eqs) > mu.size:
                raise qc._Failed("the constraint rows do not match the solver's multipliers")
            tau_t, mu_t = exact.fractions(tau[a : a + len(prods)]), exact.fractions(mu[b : b + len(eqs)])
            a, b = a + len(prods), b + len(eqs)
            R = qc._residual_form(lf, M, prods, eqs, Pf, exact.fractions(lam), tau_t, mu_t)
            ok, pivot = exact.is_positive_definite(R)
            if not ok:
                raise qc._Failed(f"the invariance LMI > 0 failed in exact arithmetic on tile {t} (pivot {pivot})")
        if a != tau.size or not (b == mu.size or (b == 0 and mu.size == 1)):  # (one unused mu: _TiledSDP)
            raise qc._Failed("the constraint rows do not match the solver's multipliers")
        Pinv = exact.inverse(Pf)
        lf0 = parts[0][3]
        rows = ctx.loop.input_rows(qc._Exact)
        for sign, name in ((1, "upper"), (-1, "lower")):
            if not np.all(qc._proves_at_most(lf0, sign * rows, box, Pinv)):
                raise qc._Failed(f"the measurement box of the tiles ({name}) failed in exact arithmetic")
        ctx.net = pieces[0].net
        u_range = _u_range(ctx, sol, pieces, [part[3] for part in parts], Pinv)
        Pinv_f = np.linalg.inv(P)
        bars = qc._prove_bounds(ctx, Pinv_f, pieces[0].bounds, lf0, Pinv, u_range=u_range)
        qc._prove_initial(ctx, Pf)
    except qc._Failed as exc:
        return str(exc), {}
    return None, bars


def _same(a: Tile, b: Tile) -> bool:
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in Tile.__dataclass_fields__)


def _u_range(ctx: qc._Context, sol: qc._Solution, pieces: list[_Piece], lifted, Pinv) -> tuple[Vector, Vector]:
    """The range of pi~(e) = clip(v) + offset over E: per tile, the smaller of its range over the
    whole tile (clip is monotone: [clip(v_lo), clip(v_hi)] + offset, rounded outward) and its
    range over E by the tile's lines (valid on E and the tile; each proved exactly, else not
    used); the hull over the tiles, since every state of E has its measurement in one."""
    pi, n, k = ctx.setup.pi_tilde, ctx.problem.plant.n, ctx.loop.bound.size
    rng = pi.clip_range
    off = np.zeros(pi.n_out) if pi.offset is None else np.asarray(pi.offset, dtype=np.float64)
    Pinv_f = np.linalg.inv((sol.P + sol.P.T) / 2.0)
    los, his = [], []
    for pc, lf in zip(pieces, lifted):
        v_lo, v_hi = pc.tile.v_lo, pc.tile.v_hi
        if rng is not None:
            v_lo, v_hi = np.clip(v_lo, rng[0], rng[1]), np.clip(v_hi, rng[0], rng[1])
        lo, hi = v_lo + off, v_hi + off
        room = 2.0 * _EPS * (np.abs(lo) + np.abs(hi)) + 1e-300
        lo, hi = lo - room, hi + room
        lf_f = qc._lift(pc.net, ctx.loop.net_rows(qc._Float), qc._Float, n, k, pc.bounds)
        s_lo, s_hi = qc._ranges(lf_f, lf_f.U, Pinv_f)
        s_lo, s_hi = -qc._claim(-s_lo), qc._claim(s_hi)
        for i in range(lo.size):
            if s_hi[i] < hi[i] and qc._proves_at_most(lf, lf.U[i : i + 1], s_hi[i : i + 1], Pinv)[0]:
                hi[i] = s_hi[i]
            if s_lo[i] > lo[i] and qc._proves_at_most(lf, -lf.U[i : i + 1], -s_lo[i : i + 1], Pinv)[0]:
                lo[i] = s_lo[i]
        los.append(lo)
        his.append(hi)
    return np.min(los, axis=0), np.max(his, axis=0)


def solve_tiled(ctx: qc._Context):
    """(solution, pieces, failed, bars, rounds): the fixed point from the linear loop's
    measurement bound (e_mag is 4x it), then the exact proof, with more margin where the rounded
    answer fails an exact LMI (as qc does)."""
    box, hint, rounds = np.asarray(ctx.loop.e_mag, dtype=np.float64) / 4.0, None, 0
    sol, pieces, failed, bars = None, [], None, {}
    for margin in (qc.MARGIN, 10 * qc.MARGIN, 100 * qc.MARGIN):
        sol, found, used = _fixed_point(ctx, box, margin, hint)
        rounds += used
        if sol is None:
            failed = found
            break
        (pieces, box), hint = found, sol.lam
        failed, bars = verify_tiled(ctx, sol, pieces, box)
        if failed is None or "LMI" not in failed:
            break
    return sol, pieces, failed, bars, rounds
