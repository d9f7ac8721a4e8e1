"""The invariant-ellipsoid certificate with local quadratic constraints.

docs/method.md, "Quadratic constraints, proved exactly".

The loop in deviation coordinates xi = x - x*, each state scaled by a power of two near its l1
reachable size at the level (so the scaling is exact), and every bounded input normalised to
|omega_j| <= 1: the attack and noise channels, the float64 evaluation error of the running
network and a quantiser's rounding (both through B), and the equilibrium's rounding residual r.
Over an ellipsoid E = {xi' P xi <= 1} each neuron is always on, always off, or switching with
local pre-activation bounds l < 0 < u; a Tanh or Sigmoid neuron is always "smooth", between its
CROWN lines on [l, u]. The output clip is written exactly as clip(v) = v - relu(v - hi) +
relu(lo - v): two more ReLU neurons, stable while the clip does not act.

With the outputs phi of the switching and smooth neurons as extra variables, the network is
affine in zeta = [xi, omega, 1, phi], and so is the next state xi+ = M zeta. The local
constraints are rows g(zeta) >= 0 (phi >= 0, phi >= z, phi <= s (z - l) for a ReLU; the lines for
a smooth neuron; 1 -/+ omega_j; the constant 1) and equalities phi (phi - z) = 0. By the
S-procedure, E is invariant if for some lambda in (0, 1), multipliers tau >= 0 on the pairwise
products of rows and free mu on the equalities,

    1 - (M zeta)' P (M zeta) - lambda (1 - xi' P xi) - sum tau_kl g_k g_l - sum mu_j q_j >= 0

for every zeta (a quadratic form in zeta, so: a positive semidefinite matrix; with P in Schur
form it is one LMI, linear in P, tau, mu for fixed lambda). The bounds [l, u] must hold over the
E they certify: a fixed point re-solves until they do (`_fixed_point`).

The solver's answer is only a candidate. `verify` rebuilds every matrix from the rounded floats
in exact rational arithmetic (exact.py) and proves each claim; a failed claim is named in an
`inconclusive` answer.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from fractions import Fraction
from itertools import combinations, product

import numpy as np

from nncert_cli.certificates import exact
from nncert_cli.loop.initial import free_response
from nncert_cli.loop.problem import (
    CERTIFIED,
    INCONCLUSIVE,
    NOT_CERTIFIED,
    Certificate,
    Problem,
    first_violation,
)
from nncert_cli.loop.setup import Setup, deviation_bounds, no_stabilising_k
from nncert_cli.loop.transfer import TailBoundError, closed_loop_matrix, loop_response, outward, spectral_radius
from nncert_cli.types import Matrix, Vector

__all__ = ["MARGIN", "MAX_NONLINEAR", "Bounds", "conclude", "inverse", "verify"]

MARGIN = 1e-6  # the LMI >= MARGIN I after scaling: what lets the rounded answer pass exactly
ROUNDS = 10  # fixed-point rounds on the neuron bounds
WIDEN = 0.03  # a switching neuron's next bounds: the range found, widened by this share of its width
PAIR_ALL = 60  # up to this many rows, every pair of rows gets a multiplier; above it, fewer pairs
MAX_NONLINEAR = 24  # switching + smooth neurons: beyond this the SDP is too large to solve in minutes
MAX_VERTICES = 4096  # an initial box with more vertices than this is not checked (inconclusive)
_EPS = float(np.finfo(np.float64).eps)


# -- the network as the quadratic constraints see it --------------------------------------------


@dataclass(frozen=True)
class _Layer:
    W: Matrix
    b: Vector
    act: object  # an Activation


@dataclass(frozen=True)
class _Net:
    """pi~ as hidden layers, then (with a clip) one ReLU layer for relu(v - hi), relu(lo - v)."""

    layers: tuple[_Layer, ...]
    W_out: Matrix
    b_out: Vector
    clipped: bool
    offset: Vector  # pi~(e) = out(...) + offset
    # The grouped form (qc_grouped.py): the network's inputs are [e, d], d = the sum of sector
    # variables plus bounded channels; None for the network neuron by neuron.
    grouped: object = None


def _qc_net(pi_tilde) -> _Net:
    from nncert_cli.policy.activations import RELU

    *hidden, (W_out, b_out) = pi_tilde.layers
    layers = [_Layer(W, b, act) for (W, b), act in zip(hidden, pi_tilde.activations)]
    rng = pi_tilde.clip_range
    if rng is not None:
        lo, hi = rng
        # relu(v - hi) and relu(lo - v) with v = W_out h + b_out (clip(v) = v - first + second)
        layers.append(_Layer(np.vstack([W_out, -W_out]), np.concatenate([b_out - hi, lo - b_out]), RELU))
    offset = np.zeros(pi_tilde.n_out) if pi_tilde.offset is None else np.asarray(pi_tilde.offset, dtype=np.float64)
    return _Net(tuple(layers), W_out, b_out, rng is not None, offset)


# -- arithmetic: float for the solver, Fraction for the proof ------------------------------------


class _Float:
    exact = False

    @staticmethod
    def of(a):
        return np.asarray(a, dtype=np.float64)

    @staticmethod
    def zeros(shape):
        return np.zeros(shape)


class _Exact:
    exact = True

    @staticmethod
    def of(a):
        return exact.fractions(a)

    @staticmethod
    def zeros(shape):
        return exact.fractions(np.zeros(shape))


# -- neuron bounds and the lifted loop ---------------------------------------------------------


@dataclass
class Bounds:
    """Per layer of _Net: each neuron's kind ('on', 'off', 'switch', 'smooth', 'linear') and its
    pre-activation bounds (lo, hi) over E (only what the kind needs is claimed)."""

    kinds: list[np.ndarray]
    lo: list[Vector]
    hi: list[Vector]

    def switching(self) -> int:
        return int(sum(np.sum((k == "switch") | (k == "smooth")) for k in self.kinds))


@dataclass
class _Phi:
    """One switching or smooth neuron: its column in zeta, its pre-activation row Z, its lines."""

    col: int
    Z: np.ndarray  # (cols at creation,)
    aL: object
    cL: object
    aU: object
    cU: object
    leak: object  # the equality (phi - z)(phi - leak z) = 0 for relu (0) / leaky relu; None for smooth
    layer: int
    index: int


class _Lifted:
    """zeta = [xi (n), omega (k), 1, phi (grows)]: the network's layers as affine rows of zeta."""

    def __init__(self, num, n: int, k: int):
        self.num, self.n, self.k = num, n, k
        self.one = n + k
        self.cols = n + k + 1
        self.phis: list[_Phi] = []
        self.Z: list[np.ndarray] = []  # per layer, (n_l, cols at that layer)
        self.U = None  # (m, cols): pi~(e) (without the float error, which is a channel)
        self.clip: tuple[int, int] | None = None  # (layer, m) of the clip's relu(v - hi), relu(lo - v)
        self.extra_rows: list[np.ndarray] = []  # further nonnegative rows (the grouped form's)
        self.extra_forms: list[np.ndarray] = []  # quadratic forms >= 0 (the grouped form's sectors)

    def pad(self, R: np.ndarray) -> np.ndarray:
        R = np.atleast_2d(R)
        if R.shape[1] == self.cols:
            return R
        out = self.num.zeros((R.shape[0], self.cols))
        out[:, : R.shape[1]] = R
        return out

    def eliminate(self, C: np.ndarray, upper: bool = True) -> np.ndarray:
        """Rows C (R, cols) with every phi replaced by its line (upper line where the coefficient
        is positive, lower where negative: an upper bound of C zeta; CROWN's back-substitution),
        leaving only xi, omega and the constant."""
        C = self.pad(C).copy()
        for ph in reversed(self.phis):
            g = C[:, ph.col].copy()
            C[:, ph.col] = 0
            if not np.any(g != 0):
                continue
            pos = g > 0 if upper else g < 0
            a = np.where(pos, ph.aU, ph.aL)
            c = np.where(pos, ph.cU, ph.cL)
            C[:, : ph.Z.size] = C[:, : ph.Z.size] + np.outer(g * a, ph.Z)
            C[:, self.one] = C[:, self.one] + g * c
        return C


def _lines(num, act, lo, hi):
    """(aL, cL, aU, cU, leak) of a switching / smooth neuron on [lo, hi], in `num`'s arithmetic."""
    if act.name in ("relu", "leaky_relu"):
        a = 0.0 if act.name == "relu" else act.slope
        L, H, A = (Fraction(lo), Fraction(hi), Fraction(a)) if num.exact else (lo, hi, a)
        aU = (H - A * L) / (H - L)  # the chord from (l, a l) to (u, u)
        cU = A * L - aU * L
        aL = 1 if hi >= -lo else A  # either line through 0 lies below max(z, a z)
        zero = Fraction(0) if num.exact else 0.0
        return (Fraction(aL) if num.exact else float(aL)), zero, aU, cU, A
    aL, cL, aU, cU = (float(np.ravel(v)[0]) for v in act.relaxation(np.array([lo]), np.array([hi])))
    if num.exact:
        return Fraction(aL), Fraction(cL), Fraction(aU), Fraction(cU), None
    return aL, cL, aU, cU, None


def _kind(act, lo: float, hi: float) -> str:
    if act.name == "identity":
        return "linear"
    if act.name in ("tanh", "sigmoid"):
        return "smooth"
    if lo >= 0.0:
        return "on"
    if hi <= 0.0:
        return "off"
    return "switch"


def _lift(net: _Net, Ein: np.ndarray, num, n: int, k: int, bounds: Bounds) -> _Lifted:
    """The lifted loop for given kinds and bounds (nothing is checked here)."""
    lf = _Lifted(num, n, k)
    if net.grouped is not None:  # its own variables and rows; the network's inputs as rows of zeta
        Ein = net.grouped.lift(lf, Ein)
    H = Ein
    below = H
    for li, layer in enumerate(net.layers):
        below = H
        Z = num.of(layer.W) @ H
        Z[:, lf.one] = Z[:, lf.one] + num.of(layer.b)
        lf.Z.append(Z)
        H = _activate(lf, layer, Z, bounds.kinds[li], bounds.lo[li], bounds.hi[li], li)
    # pi~ = W_out h + b_out (+ the clip's two relus) + offset
    if net.clipped:
        m = net.W_out.shape[0]
        lf.clip = (len(net.layers) - 1, m)
        v = num.of(net.W_out) @ lf.pad(below)
        H = lf.pad(H)
        U = v - H[:m] + H[m:]
    else:
        U = num.of(net.W_out) @ lf.pad(H)
    U[:, lf.one] = U[:, lf.one] + num.of(net.b_out) + num.of(net.offset)
    lf.U = U
    return lf


def _activate(lf: _Lifted, layer: _Layer, Z: np.ndarray, kinds, lo, hi, li: int) -> np.ndarray:
    """The layer's outputs as rows of zeta; a new phi column for each switching / smooth neuron."""
    num = lf.num
    a = layer.act.slope if layer.act.name == "leaky_relu" else 0.0
    rows = []
    for i, kind in enumerate(kinds):
        if kind in ("on", "linear"):
            rows.append(Z[i])
        elif kind == "off":
            rows.append(Z[i] * (Fraction(a) if num.exact else a))
        else:
            col = lf.cols
            lf.cols += 1
            aL, cL, aU, cU, leak = _lines(num, layer.act, float(lo[i]), float(hi[i]))
            lf.phis.append(_Phi(col, Z[i].copy(), aL, cL, aU, cU, leak, li, i))
            unit = num.zeros(col + 1)
            unit[col] = 1
            rows.append(unit)
    out = num.zeros((len(rows), lf.cols))
    for i, r in enumerate(rows):
        out[i, : r.size] = r
    return out


# -- the loop's data in scaled coordinates -------------------------------------------------------


@dataclass
class _Loop:
    """Plant, channels and scaling: xi = S xi_s, physical input j = bound_j omega_j."""

    A: Matrix
    B: Matrix
    C: Matrix
    S: Vector  # (n,) powers of two
    bound: Vector  # (k,)
    to_x: Matrix  # (n, k) physical columns into x+
    to_e: Matrix  # (p, k) into the measurement e
    names: list[str]
    delta_bar: Vector  # (m,) float error + quantiser bound (its channels are among the k)
    e_mag: Vector  # (p,) the |e| the float error bound assumed
    # (r, k) channels that are further inputs of the network beside e (the grouped form's
    # residual d, qc_grouped.py); None: the network sees e only.
    to_d: Matrix | None = None

    def input_rows(self, num) -> np.ndarray:
        """e = C S xi_s + to_e diag(bound) omega as rows of [xi, omega, 1]."""
        n, k = self.A.shape[0], self.bound.size
        E = num.zeros((self.C.shape[0], n + k + 1))
        E[:, :n] = num.of(self.C) * num.of(self.S)[None, :]
        E[:, n : n + k] = num.of(self.to_e) * num.of(self.bound)[None, :]
        return E

    def net_rows(self, num) -> np.ndarray:
        """The network's inputs as rows of [xi, omega, 1]: e, then the rows of to_d."""
        E = self.input_rows(num)
        if self.to_d is None:
            return E
        n, k = self.A.shape[0], self.bound.size
        D = num.zeros((self.to_d.shape[0], n + k + 1))
        D[:, n : n + k] = num.of(self.to_d) * num.of(self.bound)[None, :]
        return np.vstack([E, D])

    def next_state(self, lf: _Lifted) -> np.ndarray:
        """M (n, cols): xi_s+ = S^-1 (A S xi_s + B pi~ + to_x diag(bound) omega)."""
        num, n, k = lf.num, lf.n, lf.k
        S = num.of(self.S)
        Sinv = np.array([1 / s for s in S], dtype=S.dtype)
        M = num.zeros((n, lf.cols))
        M[:, :n] = num.of(self.A) * S[None, :]
        M[:, n : n + k] = num.of(self.to_x) * num.of(self.bound)[None, :]
        M = M + num.of(self.B) @ lf.pad(lf.U)
        return M * Sinv[:, None]


def _pow2(v: Vector) -> Vector:
    v = np.where(np.isfinite(v) & (v > 0), v, 1.0)
    return np.exp2(np.round(np.log2(v)))


def _channels(problem: Problem, setup: Setup, e_mag: Vector, S: Vector) -> _Loop:
    plant, eq, pi = problem.plant, setup.equilibrium, setup.pi_tilde
    n, m = plant.n, plant.m
    bound, to_x, to_e, names = [], [], [], []
    w_bar = outward(np.asarray(problem.w_bar, dtype=np.float64))
    for j in range(plant.q):
        if w_bar[j] > 0:
            bound.append(w_bar[j])
            to_x.append(plant.B_w[:, j])
            to_e.append(plant.D_w[:, j])
            names.append(f"w[{j}]")
    delta = np.asarray(pi.float_error(e_mag[None])[0], dtype=np.float64)
    if pi.quantiser is not None:
        lo, hi = pi.quantiser.error_range
        delta = delta + max(abs(lo), abs(hi))
    delta = outward(delta) * (1.0 + 1e-6) + 1e-300
    for j in range(m):
        bound.append(delta[j])
        to_x.append(plant.B[:, j])
        to_e.append(np.zeros(plant.p))
        names.append(f"u error[{j}]")
    for i in range(n):
        if eq.r_bound[i] > 0:
            bound.append(float(eq.r_bound[i]))
            to_x.append(np.eye(n)[i])
            to_e.append(np.zeros(plant.p))
            names.append(f"r[{i}]")
    k = len(bound)
    return _Loop(
        plant.A,
        plant.B,
        plant.C,
        S,
        np.array(bound),
        np.array(to_x).T.reshape(n, k),
        np.array(to_e).T.reshape(plant.p, k),
        names,
        delta,
        e_mag,
    )


# -- support of affine rows over E x {|omega| <= 1} ----------------------------------------------


def _inverses(Pinv) -> tuple:
    """P^-1 of one ellipsoid, or a tuple of them: the set is their intersection (qc_shapes.py)."""
    return tuple(Pinv) if isinstance(Pinv, (tuple, list)) else (Pinv,)


def _upper(lf: _Lifted, C: np.ndarray, Pinv) -> Vector:
    """Float upper bounds of the rows C zeta over E (a guess for the next round, never a proof).
    Over an intersection of ellipsoids (Pinv a tuple) the smallest of their support functions."""
    D = lf.eliminate(C).astype(np.float64)
    n, k = lf.n, lf.k
    cx = D[:, :n]
    quad = np.min([np.einsum("ri,ij,rj->r", cx, Q, cx) for Q in _inverses(Pinv)], axis=0)
    return np.sqrt(np.maximum(quad, 0.0)) + np.abs(D[:, n : n + k]).sum(axis=1) + D[:, lf.one]


def _ranges(lf: _Lifted, C: np.ndarray, Pinv: np.ndarray) -> tuple[Vector, Vector]:
    C = lf.pad(C)
    return -_upper(lf, -C, Pinv), _upper(lf, C, Pinv)


def _proves_at_most(lf: _Lifted, C: np.ndarray, claim, Pinv) -> np.ndarray:
    """Exactly, per row: max of C zeta over E x box x the phi lines <= claim (rows C in Fractions).
    Over an intersection (Pinv a tuple of exact inverses) one ellipsoid's support suffices."""
    D = lf.eliminate(C)
    n, k = lf.n, lf.k
    ok = np.zeros(D.shape[0], dtype=bool)
    for r in range(D.shape[0]):
        t = Fraction(claim[r]) - sum(abs(v) for v in D[r, n : n + k]) - D[r, lf.one]
        ok[r] = any(exact.quadratic_at_most(D[r, :n], Q, t) for Q in _inverses(Pinv))
    return ok


# -- the S-procedure's rows ----------------------------------------------------------------------


@dataclass
class _Rows:
    """Nonnegative rows G (R, cols), the pairs that get a multiplier, the equality forms."""

    G: np.ndarray
    owner: list[int]  # per row: the phi it belongs to (-1: the constant, -2: an input)
    pairs: list[tuple[int, int]]
    Q: list[np.ndarray]  # symmetric (cols, cols) forms with zeta' Q zeta = 0


def _rows(lf: _Lifted, pair_all: int = PAIR_ALL) -> _Rows:
    num, N = lf.num, lf.cols
    rows, owner, Q = [], [], []

    def vec():
        return num.zeros(N)

    one = vec()
    one[lf.one] = 1
    rows.append(one)
    owner.append(-1)
    for j in range(lf.k):
        for sign in (1, -1):
            g = vec()
            g[lf.one] = 1
            g[lf.n + j] = -sign
            rows.append(g)
            owner.append(-2)
    for idx, ph in enumerate(lf.phis):
        Z = lf.pad(ph.Z)[0]
        F = vec()
        F[ph.col] = 1
        upper = ph.aU * Z - F
        upper[lf.one] = upper[lf.one] + ph.cU
        if ph.leak is not None:
            g1, g2 = F - Z, F - ph.leak * Z  # phi >= z, phi >= a z (phi >= 0 for relu)
            new = [g1, g2, upper]
            Q.append(_sym(g1, g2))  # (phi - z)(phi - a z) = 0
        else:
            lower = F - ph.aL * Z
            lower[lf.one] = lower[lf.one] - ph.cL
            new = [lower, upper]
        rows.extend(new)
        owner.extend([idx] * len(new))
    for g in lf.extra_rows:
        rows.append(lf.pad(g)[0])
        owner.append(-2)  # paired with every row, as the inputs' are
    if lf.clip is not None:
        # v > hi and v < lo exclude each other: relu(v - hi) relu(lo - v) = 0
        layer, m = lf.clip
        cols = {ph.index: ph.col for ph in lf.phis if ph.layer == layer}
        for i in range(m):
            if i in cols and i + m in cols:
                Fa, Fb = vec(), vec()
                Fa[cols[i]], Fb[cols[i + m]] = 1, 1
                Q.append(_sym(Fa, Fb))
    R = len(rows)
    many = pair_all < R
    pairs = [(0, 0)]
    for a, b in combinations(range(R), 2):
        oa, ob = owner[a], owner[b]
        if many:  # fewer pairs: each row with the constant and the inputs, and within a neuron
            keep = oa < 0 or ob < 0 or oa == ob
        else:
            keep = True
        if keep:
            pairs.append((a, b))
    return _Rows(np.array(rows, dtype=rows[0].dtype), owner, pairs, Q)


def _sym(g: np.ndarray, h: np.ndarray) -> np.ndarray:
    """The symmetric form of the product (g zeta)(h zeta)."""
    outer = np.outer(g, h)
    if outer.dtype != object:  # the solver's float forms: float arithmetic (the proof's are Fractions)
        return (outer + outer.T) * 0.5
    return (outer + outer.T) * Fraction(1, 2)  # not / 2: int / int is a float


def _lmi_parts(lf: _Lifted, loop: _Loop, rows: _Rows) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """M (n, N), the product forms (pairs, N, N) and the equality forms (eq, N, N)."""
    M = loop.next_state(lf)
    G = rows.G
    forms = [_sym(G[a], G[b]) for a, b in rows.pairs]
    for F in lf.extra_forms:  # forms built at lift time, padded to the final columns
        out = lf.num.zeros((lf.cols, lf.cols))
        out[: F.shape[0], : F.shape[1]] = F
        forms.append(out)
    prods = np.array(forms)
    eqs = np.array(rows.Q) if rows.Q else np.zeros((0, lf.cols, lf.cols), dtype=G.dtype)
    return M, prods, eqs


def _residual_form(lf, M, prods, eqs, P, lam, tau, mu) -> np.ndarray:
    """(1 - lam) e1 e1' + lam J'PJ - sum tau prods - sum mu eqs - M'PM: must be > 0."""
    num, n, N = lf.num, lf.n, lf.cols
    R = num.zeros((N, N))
    R[lf.one, lf.one] = 1 - lam
    R[:n, :n] = R[:n, :n] + lam * P
    for t, F in zip(tau, prods):
        if t != 0:
            R = R - t * F
    for u, F in zip(mu, eqs):
        if u != 0:
            R = R - u * F
    return R - M.T @ P @ M


# -- the SDP -------------------------------------------------------------------------------------


@dataclass
class _Solution:
    P: Matrix
    lam: float
    tau: Vector
    mu: Vector
    t: float
    accurate: bool = True  # the solver says "optimal", not "optimal_inaccurate"
    solves: int = 0

    @property
    def score(self) -> float:
        """The objective, an inaccurate answer ranked after every accurate one (its proof mostly fails)."""
        return self.t if self.accurate else 1e6 + self.t


class _SDP:
    """The invariance LMI for one set of neuron bounds, with lambda a parameter (one compile)."""

    def __init__(
        self,
        lf: _Lifted,
        loop: _Loop,
        rows: _Rows,
        objective: list[tuple[Vector, float]],
        vertices,
        rho: float,
    ):
        import cvxpy as cp

        self.rho = min(max(rho, 0.0), 0.999)
        n, N = lf.n, lf.cols
        M, prods, eqs = _lmi_parts(lf, loop, rows)
        self.P = cp.Variable((n, n), symmetric=True)
        self.tau = cp.Variable(len(prods), nonneg=True)
        self.mu = cp.Variable(len(eqs))
        self.t = cp.Variable()
        self.lam = cp.Parameter(nonneg=True)
        self.margin = cp.Parameter(nonneg=True, value=MARGIN)
        E11 = np.zeros((N, N))
        E11[lf.one, lf.one] = 1.0
        J = np.zeros((n, N))
        J[:, :n] = np.eye(n)
        R = (1 - self.lam) * E11 + self.lam * (J.T @ self.P @ J)
        R = R - cp.reshape(self.tau @ prods.reshape(len(prods), N * N), (N, N), order="C")
        if len(eqs):
            R = R - cp.reshape(self.mu @ eqs.reshape(len(eqs), N * N), (N, N), order="C")
        MP = M.T @ self.P
        L = cp.bmat([[R, MP], [MP.T, self.P]])
        cons = [(L + L.T) / 2 >> self.margin * np.eye(N + n)]
        for c, cap in objective:
            block = cp.bmat([[cp.reshape(self.t * cap, (1, 1), order="C"), c[None, :]], [c[:, None], self.P]])
            cons.append((block + block.T) / 2 >> 0)
        for v in vertices:
            cons.append(v @ self.P @ v <= 1.0 - MARGIN)
        self.problem = cp.Problem(cp.Minimize(self.t), cons)

    def solve(self, lam: float) -> _Solution | None:
        import cvxpy as cp

        self.lam.value = lam
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # "may be inaccurate": the exact check decides
                self.problem.solve(solver=cp.CLARABEL)
        except (cp.error.SolverError, ValueError, ArithmeticError):
            return None
        if self.problem.status not in ("optimal", "optimal_inaccurate") or self.P.value is None:
            return None
        mu = self.mu.value if self.mu.size else np.zeros(0)
        return _Solution(self.P.value, lam, self.tau.value, mu, float(self.t.value), self.problem.status == "optimal")

    def best(self, hint: float | None) -> _Solution | None:
        """The lambda in (0, 1) with the smallest objective: a coarse grid in log(1 - lambda) (or
        around the last round's lambda), then golden-section steps."""
        full = (1.0 - self.rho) * np.array([2.5, 1.6, 1.0, 0.6, 0.35, 0.2, 0.1, 0.05])
        if hint is None:  # lambda near the linear loop's spectral radius (exact for one state)
            grid, steps = full, 3
        else:
            grid, steps = (1.0 - hint) * np.array([1.6, 1.0, 0.6, 0.35]), 2
        grid = np.unique(np.clip(grid, 1e-6, 0.995))[::-1]
        tried: dict[float, _Solution | None] = {}

        def f(gap: float) -> float:
            if gap not in tried:
                tried[gap] = self.solve(1.0 - gap)
            s = tried[gap]
            return s.score if s is not None else math.inf

        vals = [f(g) for g in grid]
        if hint is not None and not any(math.isfinite(v) for v in vals):
            grid = np.unique(np.clip(full, 1e-6, 0.995))[::-1]  # the hint was off: the whole grid
            vals = [f(g) for g in grid]
        i = int(np.argmin(vals))
        if not math.isfinite(vals[i]):
            return None
        lo = math.log(grid[min(i + 1, len(grid) - 1)])
        hi = math.log(grid[max(i - 1, 0)])
        golden = (math.sqrt(5) - 1) / 2
        a, b = hi, lo  # log gaps, a > b
        for _ in range(steps):
            x1, x2 = b + golden * (a - b), a - golden * (a - b)
            if f(math.exp(x1)) <= f(math.exp(x2)):
                b = x2
            else:
                a = x1
        found = sorted((s for s in tried.values() if s is not None), key=lambda s: s.score)
        self.found = found
        found[0].solves = len(tried)
        return found[0]


# -- the fixed point on the neuron bounds --------------------------------------------------------


def _at_equilibrium(net: _Net) -> Bounds:
    """Round 0: every neuron in its state at e = 0 (the network's affine piece at x*)."""
    kinds, lo, hi = [], [], []
    h = np.zeros(net.layers[0].W.shape[1]) if net.layers else None
    for layer in net.layers:
        z = layer.W @ h + layer.b
        k = np.array([_kind(layer.act, zi, zi) if zi != 0 else "off" for zi in z], dtype=object)
        pad = 1e-3 * (1.0 + np.abs(z))
        smooth = k == "smooth"
        lo.append(np.where(smooth, z - pad, z))
        hi.append(np.where(smooth, z + pad, z))
        kinds.append(k)
        h = layer.act(z)
    return Bounds(kinds, lo, hi)


def _next_bounds(lf: _Lifted, net: _Net, bounds: Bounds, Pinv: Matrix) -> tuple[Bounds, bool]:
    """The ranges over E (with these bounds' lines), whether they lie inside the bounds assumed,
    and the bounds for the next round. A neuron once switching stays switching: its next bounds
    straddle 0 even where this E keeps it on one side, so the sets shrink instead of jumping."""
    kinds, los, his, ok = [], [], [], True
    for li, layer in enumerate(net.layers):
        lo_f, hi_f = _ranges(lf, lf.Z[li], Pinv)
        old, old_lo, old_hi = bounds.kinds[li], bounds.lo[li], bounds.hi[li]
        # With a little room, so that the exact check (other rounding) agrees with this one.
        room = 1e-7 * (np.abs(lo_f) + np.abs(hi_f)) + 1e-12
        inside = np.where(
            old == "on",
            lo_f >= room,
            np.where(
                old == "off",
                hi_f <= -room,
                np.where(old == "linear", True, (lo_f >= old_lo + room) & (hi_f <= old_hi - room)),
            ),
        )
        ok = ok and bool(np.all(inside))
        k = np.array([_kind(layer.act, a, b) for a, b in zip(lo_f, hi_f)], dtype=object)
        width = np.maximum(hi_f - lo_f, 1e-12 * (1.0 + np.abs(hi_f)))
        stays = (old == "switch") & ((k == "on") | (k == "off"))
        k = np.where(stays, "switch", k)
        nlo = lo_f - WIDEN * width
        nhi = hi_f + WIDEN * width
        nlo = np.where(stays, np.minimum(nlo, -WIDEN * width), nlo)
        nhi = np.where(stays, np.maximum(nhi, WIDEN * width), nhi)
        # A neuron already switching keeps the wider of its bounds (never narrower than needed).
        kinds.append(k)
        los.append(np.where(k == "switch", np.minimum(nlo, -1e-12), nlo))
        his.append(np.where(k == "switch", np.maximum(nhi, 1e-12), nhi))
    return Bounds(kinds, los, his), ok


@dataclass
class _Context:
    problem: Problem
    setup: Setup
    net: _Net
    loop: _Loop
    objective: list[tuple[Vector, float]]
    vertices: list[Vector]
    rho: float
    timings: dict = field(default_factory=dict)
    clip_switched: bool = False  # some fixed-point round had a clip neuron switching (qc_shapes.py)


def _objective(problem: Problem, setup: Setup, loop: _Loop) -> tuple[list[tuple[Vector, float]], str | None]:
    """(c, cap): minimise t with c' P^-1 c <= t cap for each limited x or y (t <= 1: within
    the limit); without such a limit, every state's scaled size. A reason when the equilibrium
    alone exhausts a limit."""
    eq, lim, n = setup.equilibrium, problem.limits, problem.plant.n

    def room_of(signal: str, centre: Vector) -> Vector:  # the nearer side from the equilibrium
        return np.minimum(lim.upper(signal) - centre, centre - lim.lower(signal))

    room_x, room_y = room_of("x", eq.x_star), room_of("y", eq.y_star) - eq.y_error
    out = []
    for i in np.flatnonzero(lim.limited("x")):
        room = room_x[i] / loop.S[i]
        if not room > 0:
            return [], f"x[{i}]: the equilibrium alone reaches the limit"
        out.append((np.eye(n)[i], float(room) ** 2))
    noise = np.abs(loop.to_e) @ loop.bound
    for i in np.flatnonzero(lim.limited("y")):
        room = room_y[i] - noise[i]
        if not room > 0:
            return [], f"y[{i}]: the equilibrium and the noise alone reach the limit"
        out.append((loop.C[i] * loop.S, float(room) ** 2))
    if not out:
        out = [(np.eye(n)[i], 1.0) for i in range(n)]
    return out, None


def _vertices(setup: Setup, S: Vector) -> list[Vector] | None:
    if setup.x0_dev is None:
        return []
    c, r = setup.x0_dev
    free = np.flatnonzero(r > 0)
    if 2**free.size > MAX_VERTICES:
        return None
    out = []
    for signs in product((-1.0, 1.0), repeat=free.size):
        v = np.array(c, dtype=np.float64).copy()
        v[free] = v[free] + np.array(signs) * r[free]
        out.append(v)
    return [v / S for v in out]  # S is a power of two: exact


def inverse(P: np.ndarray, rnd: int) -> tuple[np.ndarray | None, str | None]:
    """The float inverse of the solver's P (it only steers: every claim is proved exactly), or
    why there is none."""
    try:
        Pinv = np.linalg.inv(P)
    except np.linalg.LinAlgError:
        return None, f"the solver's P is singular (round {rnd})"
    if not np.all(np.isfinite(Pinv)):
        return None, f"the solver's P is not finite or singular (round {rnd})"
    return Pinv, None


def _fixed_point(ctx: _Context, bounds: Bounds, margin: float, hint: float | None = None):
    """(solution, bounds, lifted, rounds) or (None, reason, None, rounds)."""
    n, k = ctx.problem.plant.n, ctx.loop.bound.size
    t_solve = ctx.timings.get("solve_s", 0.0)
    for rnd in range(1, ROUNDS + 1):
        lf = _lift(ctx.net, ctx.loop.net_rows(_Float), _Float, n, k, bounds)
        if len(lf.phis) > MAX_NONLINEAR:
            return None, f"more than {MAX_NONLINEAR} neurons switch over the ellipsoid (round {rnd})", None, rnd
        rows = _rows(lf)
        ctx.clip_switched |= lf.clip is not None and any(ph.layer == lf.clip[0] for ph in lf.phis)
        t0 = time.perf_counter()
        sdp = _SDP(lf, ctx.loop, rows, ctx.objective, ctx.vertices, ctx.rho)
        sdp.margin.value = margin
        sol = sdp.best(hint)
        t_solve += time.perf_counter() - t0
        ctx.timings["solve_s"] = round(t_solve, 2)
        if sol is None:
            why = f"no invariant ellipsoid: the SDP was infeasible at every lambda tried (round {rnd})"
            return None, why, None, rnd
        hint = sol.lam
        Pinv, why = inverse(sol.P, rnd)
        if Pinv is None:
            return None, why, None, rnd
        new, ok = _next_bounds(lf, ctx.net, bounds, Pinv)
        e_lo, e_hi = _ranges(lf, ctx.loop.input_rows(_Float), Pinv)
        e_bar = np.maximum(-e_lo, e_hi)
        if not np.all(e_bar <= ctx.loop.e_mag):
            ctx.loop = _channels(ctx.problem, ctx.setup, 2.0 * e_bar, ctx.loop.S)
            ok = False
        if ok:
            return sol, bounds, lf, rnd
        if sol.t > 1e4:
            return None, "no invariant ellipsoid near the limits: the neuron bounds run away", None, rnd
        bounds = new
    return None, f"the neuron bounds did not settle in {ROUNDS} rounds", None, ROUNDS


# -- the proof -----------------------------------------------------------------------------------


def _claim(v: Vector) -> Vector:
    """A float claim a little above a float estimate, so that its exact check has room."""
    v = np.asarray(v, dtype=np.float64)
    return v + 1e-9 * np.abs(v) + 1e-12


class _Failed(Exception):
    """A claim of the certificate that the exact check did not prove (its message names it)."""


def verify(ctx: _Context, sol: _Solution, bounds: Bounds) -> tuple[str | None, dict]:
    """Prove the rounded answer exactly. (None, bounds) when every claim holds, else (the first
    claim that failed, {}). The bounds are absolute: x_bar, y_bar, u_bar, and e_bar (deviation)."""
    try:
        Pf, lf = _prove_invariance(ctx, sol, bounds)
        Pinv = exact.inverse(Pf)
        _prove_neurons(ctx, lf, bounds, Pinv)
        bars = _prove_bounds(ctx, np.linalg.inv((sol.P + sol.P.T) / 2.0), bounds, lf, Pinv)
        _prove_initial(ctx, Pf)
    except _Failed as exc:
        return str(exc), {}
    return None, bars


def _prove_invariance(ctx: _Context, sol: _Solution, bounds: Bounds):
    """0 < lambda < 1, P > 0 and the S-procedure's matrix R - M'PM > 0, exactly: (P, lifted)."""
    n, k = ctx.problem.plant.n, ctx.loop.bound.size
    P = (sol.P + sol.P.T) / 2.0
    lam = float(sol.lam)
    tau = np.where(sol.tau > 1e-12, sol.tau, 0.0)
    mu = np.where(np.abs(sol.mu) > 1e-12, sol.mu, 0.0)
    if not (0.0 < lam < 1.0):
        raise _Failed("lambda outside (0, 1)")
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(tau)) and np.all(np.isfinite(mu))):
        raise _Failed("the solver's answer is not finite")
    Pf = exact.fractions(P)
    if not exact.is_positive_definite(Pf)[0]:
        raise _Failed("P > 0 failed in exact arithmetic")
    lf = _lift(ctx.net, ctx.loop.net_rows(_Exact), _Exact, n, k, bounds)
    M, prods, eqs = _lmi_parts(lf, ctx.loop, _rows(lf))
    if len(prods) != tau.size or len(eqs) != mu.size:
        raise _Failed("the constraint rows do not match the solver's multipliers")
    R = _residual_form(lf, M, prods, eqs, Pf, Fraction(lam), exact.fractions(tau), exact.fractions(mu))
    ok, pivot = exact.is_positive_definite(R)
    if not ok:
        raise _Failed(f"the invariance LMI > 0 failed in exact arithmetic (pivot {pivot})")
    return Pf, lf


def _prove_neurons(ctx: _Context, lf: _Lifted, bounds: Bounds, Pinv) -> None:
    """Every neuron's claim over E, layer by layer (each uses the lines of the layers below)."""
    for li in range(len(ctx.net.layers)):
        Z = lf.pad(lf.Z[li])
        kinds, lo, hi = bounds.kinds[li], bounds.lo[li], bounds.hi[li]
        need_hi = (kinds == "switch") | (kinds == "smooth") | (kinds == "off")
        need_lo = (kinds == "switch") | (kinds == "smooth") | (kinds == "on")
        claim_hi = np.where(kinds == "off", 0.0, hi)
        claim_lo = np.where(kinds == "on", 0.0, lo)
        for sel, rows, claim in ((need_hi, Z, claim_hi), (need_lo, -Z, -claim_lo)):
            idx = np.flatnonzero(sel)
            if idx.size:
                good = _proves_at_most(lf, rows[idx], claim[idx], Pinv)
                if not np.all(good):
                    i = int(idx[np.flatnonzero(~good)[0]])
                    raise _Failed(f"layer {li} neuron {i}: its {kinds[i]} bounds do not hold over the ellipsoid")


def _prove_bounds(ctx: _Context, Pinv_f, bounds: Bounds, lf: _Lifted, Pinv, u_range=None) -> dict:
    """Float claims for |e|, |xi|, |u| over E, each proved exactly; the absolute bounds. Pinv_f
    (float) and Pinv (exact): P^-1, or a tuple of them for an intersection of ellipsoids.
    u_range: (u_lo, u_hi) of pi~ already proved by the caller (qc_tiles.py), else from lf."""
    problem, loop = ctx.problem, ctx.loop
    eq, n, k = ctx.setup.equilibrium, problem.plant.n, loop.bound.size
    lf_float = _lift(ctx.net, loop.net_rows(_Float), _Float, n, k, bounds)
    Ein_x = loop.input_rows(_Exact)
    e_lo, e_hi = _ranges(lf_float, loop.input_rows(_Float), Pinv_f)
    e_bar = _claim(np.maximum(-e_lo, e_hi))
    if not np.all(e_bar <= loop.e_mag):
        raise _Failed("the measurement left the range the float error bound assumed")
    for rows, name in ((Ein_x, "e upper"), (-Ein_x, "e lower")):
        if not np.all(_proves_at_most(lf, rows, e_bar, Pinv)):
            raise _Failed(f"the bound on |e| ({name}) failed in exact arithmetic")
    diag = np.min([np.diag(Q) for Q in _inverses(Pinv_f)], axis=0)
    xi_s = _claim(np.sqrt(np.maximum(diag, 0.0)))  # |xi_i| <= S_i sqrt((P^-1)_ii)
    for i in range(n):
        unit = exact.fractions(np.eye(n)[i])
        if not any(exact.quadratic_at_most(unit, Q, Fraction(xi_s[i])) for Q in _inverses(Pinv)):
            raise _Failed(f"the bound on xi[{i}] failed in exact arithmetic")
    xi_bar = xi_s * loop.S  # exact: S is a power of two
    if u_range is not None:
        u_lo, u_hi = u_range
    else:
        u_lo, u_hi = _ranges(lf_float, lf_float.U, Pinv_f)
        u_lo, u_hi = -_claim(-u_lo), _claim(u_hi)
        for rows, claim, name in ((lf.U, u_hi, "upper"), (-lf.U, -u_lo, "lower")):
            if not np.all(_proves_at_most(lf, rows, claim, Pinv)):
                raise _Failed(f"the {name} bound on the control failed in exact arithmetic")
    bars = dict(x_bar=outward(np.abs(eq.x_star) + xi_bar), y_bar=outward(eq.y_bound + e_bar), e_bar=e_bar)
    for name, parts in (("x", (np.abs(eq.x_star), xi_bar)), ("y", (eq.y_bound, e_bar))):
        big = bars[f"{name}_bar"]
        if not all(Fraction(big[i]) >= Fraction(parts[0][i]) + Fraction(parts[1][i]) for i in range(big.size)):
            raise _Failed(f"the absolute bound on {name} failed in exact arithmetic")
    bars["u_bar"] = _u_bar(problem, eq, loop, u_lo, u_hi)
    bars["sides"] = _sides(problem, eq, loop, xi_bar, e_bar, u_lo, u_hi)
    return bars


def _sides(problem: Problem, eq, loop: _Loop, xi_bar: Vector, e_bar: Vector, u_lo: Vector, u_hi: Vector) -> dict:
    """Absolute per-side bounds (what interval limits are checked against), each proved exactly:
    x* -+ xi_bar, y* -+ (its rounding + e_bar), u* + [u_lo, u_hi] -+ the float error."""
    y_rad = eq.y_error + e_bar
    parts = {
        "x": (eq.x_star, -xi_bar, xi_bar),
        "y": (eq.y_star, -y_rad, y_rad),
        "u": (eq.u_star, u_lo - loop.delta_bar, u_hi + loop.delta_bar),
    }
    out = {}
    for name, (centre, below, above) in parts.items():
        lo = centre + below
        hi = centre + above
        lo = lo - np.abs(lo) * 1e-12 - 1e-300
        hi = hi + np.abs(hi) * 1e-12 + 1e-300
        for i in range(lo.size):
            c = Fraction(centre[i])
            if name == "y":  # the exact y* is within y_error of y_star
                ok = Fraction(lo[i]) <= c - Fraction(eq.y_error[i]) - Fraction(e_bar[i])
                ok = ok and Fraction(hi[i]) >= c + Fraction(eq.y_error[i]) + Fraction(e_bar[i])
            elif name == "u":
                d = Fraction(loop.delta_bar[i])
                ok = Fraction(lo[i]) <= c + Fraction(u_lo[i]) - d and Fraction(hi[i]) >= c + Fraction(u_hi[i]) + d
            else:
                ok = Fraction(lo[i]) <= c - Fraction(xi_bar[i]) and Fraction(hi[i]) >= c + Fraction(xi_bar[i])
            if not ok:
                raise _Failed(f"the absolute sides of {name}[{i}] failed in exact arithmetic")
        out[name] = (lo, hi)
    return out


def _u_bar(problem: Problem, eq, loop: _Loop, u_lo: Vector, u_hi: Vector) -> Vector:
    """|u| <= max |u* + [u_lo, u_hi]| + the float error, or the clip's levels where smaller."""
    u_bar = outward(np.maximum(np.abs(eq.u_star + u_lo), np.abs(eq.u_star + u_hi)) + loop.delta_bar)
    levels = _output_range(problem.policy)
    if levels is not None:  # the running u = q(clip(v)) lies in [q(lo), q(hi)] exactly
        u_bar = np.minimum(u_bar, levels)
    for i in range(u_bar.size):
        if levels is not None and u_bar[i] == levels[i]:
            continue
        top = max(abs(Fraction(eq.u_star[i]) + Fraction(u_lo[i])), abs(Fraction(eq.u_star[i]) + Fraction(u_hi[i])))
        if not Fraction(u_bar[i]) >= top + Fraction(loop.delta_bar[i]):
            raise _Failed(f"the absolute bound on u[{i}] failed in exact arithmetic")
    return u_bar


def _prove_initial(ctx: _Context, Pf) -> None:
    """The initial box's exact vertices c +- r (the SDP used rounded ones), scaled, inside E."""
    if ctx.setup.x0_dev is None:
        return
    c, r = (exact.fractions(np.asarray(a, dtype=np.float64)) for a in ctx.setup.x0_dev)
    S = exact.fractions(ctx.loop.S)
    free = np.flatnonzero(np.asarray(ctx.setup.x0_dev[1]) > 0)
    for signs in product((-1, 1), repeat=free.size):
        v = c.copy()
        v[free] = v[free] + np.array(signs, dtype=object) * r[free]
        v = v / S
        if not v @ Pf @ v <= 1:
            raise _Failed("the initial set inside the ellipsoid failed in exact arithmetic")


def _output_range(policy) -> Vector | None:
    """max |u| the running policy can output (a clip, no offset), or None."""
    rng = policy.clip_range
    if rng is None or policy.offset is not None:
        return None
    q = policy.quantiser.apply if policy.quantiser is not None else (lambda v: v)
    return np.maximum(np.abs(q(rng[0])), np.abs(q(rng[1])))


# -- the method ----------------------------------------------------------------------------------


def _smooth(setup: Setup) -> int:
    """The Tanh / Sigmoid neurons: each is a constraint of the per-neuron form wherever it is."""
    return sum(
        W.shape[0]
        for (W, _), act in zip(setup.pi_tilde.layers, setup.pi_tilde.activations)
        if act.name in ("tanh", "sigmoid")
    )


def _unsupported(problem: Problem, setup: Setup) -> str | None:
    if problem.limits.z:
        return "qc does not yet bound combinations of the states (a `combination` limit); use alg1, support or tight"
    if problem.plant.has_uncertainty:
        return "qc does not yet support an uncertainty block (Gamma); use alg1, support or tight"
    if setup.x0_dev is not None and _vertices(setup, np.ones(problem.plant.n)) is None:
        return f"qc checks an initial box by its vertices: more than {MAX_VERTICES} here"
    return None


def _context(problem: Problem, setup: Setup, result) -> _Context | Certificate:
    """The scaled loop, its channels and objective: a context, or the answer where there is none."""
    plant, eq = problem.plant, setup.equilibrium
    reason = _unsupported(problem, setup)
    if reason is not None:
        return result(INCONCLUSIVE, reason, 0)
    try:
        import cvxpy  # noqa: F401
    except ImportError:
        return result(INCONCLUSIVE, "qc needs cvxpy with the Clarabel solver (pip install cvxpy clarabel)", 0)
    # The scaling: each state's l1 reachable size in the network's linear piece at x*.
    K = setup.K_d
    if not (np.all(np.isfinite(K)) and spectral_radius(closed_loop_matrix(plant, K)) < 1.0):
        return result(INCONCLUSIVE, no_stabilising_k(setup), 0)
    try:
        resp = loop_response(plant, K)
    except TailBoundError as exc:
        return result(INCONCLUSIVE, f"tail bound could not be established ({exc})", 0)
    free = None if setup.x0_dev is None else free_response(resp.A_cl, resp.C_all, *setup.x0_dev, dA=resp.dA, dC=resp.dC)
    w_bar = np.asarray(problem.w_bar, dtype=np.float64)
    xi_lin, e_lin, _ = deviation_bounds(resp, w_bar, np.zeros(plant.m), np.zeros(plant.nd), eq.r_bound, free)
    scale_floor = 1e-9 * max(float(np.max(xi_lin)), 1e-300)
    S = _pow2(np.maximum(xi_lin, scale_floor))
    loop = _channels(problem, setup, 4.0 * e_lin + 1e-12, S)
    objective, why = _objective(problem, setup, loop)
    if why is not None:
        return result(NOT_CERTIFIED, why, 0)
    vertices = _vertices(setup, S)
    rho = spectral_radius(resp.A_cl)
    return _Context(problem, setup, _qc_net(setup.pi_tilde), loop, objective, vertices, rho)


def conclude(ctx: _Context, result, found: str | None, bars: dict, rounds: int, extras: dict) -> Certificate:
    """The answer from a proof's outcome: inconclusive where a claim failed, else the limits decide."""
    if found is not None:
        return result(INCONCLUSIVE, found, rounds, extras=extras)
    violation = first_violation(ctx.problem.limits, bars["x_bar"], bars["y_bar"], bars["u_bar"], bars["sides"])
    if violation is not None:
        return result(NOT_CERTIFIED, violation, rounds, extras=extras, **bars)
    what = "invariant ellipsoid" if extras.get("ellipsoids", 1) == 1 else "intersection of invariant ellipsoids"
    return result(CERTIFIED, f"{what} proved in exact arithmetic", rounds, extras=extras, **bars)


def _one_ellipsoid(ctx: _Context, result) -> Certificate:
    bounds, hint, rounds = _at_equilibrium(ctx.net), None, 0
    for margin in (MARGIN, 10 * MARGIN, 100 * MARGIN):
        sol, found, _, used = _fixed_point(ctx, bounds, margin, hint)
        rounds += used
        if sol is None:
            return conclude(ctx, result, found, {}, rounds, {})
        bounds, hint = found, sol.lam
        failed, bars = verify(ctx, sol, bounds)
        # The solver meets the margin only to its own tolerance: where the rounded answer fails
        # the exact LMI, ask for more room and settle the bounds again from where they are.
        if failed is None or "LMI" not in failed:
            break
    # No timings in the answer: the same command must give the same bytes (benchmarks time it).
    if failed is not None:
        return conclude(ctx, result, f"exact check failed: {failed}", {}, rounds, {})
    extras = {"lambda": float(sol.lam), "switching": bounds.switching()}
    return conclude(ctx, result, None, bars, rounds, extras)
