"""The tight-residual certificate (docs/method.md, "Tight residuals and a fitted K").

The support method's argument with two changes that matter on cloned policies:

1. u0_bar, the bound of the residual u0(e) = pi~(e) - K e over the reachable set Y, is computed
   by branch and bound over tiles of Y (residual.py) instead of one CROWN pass over all of Y.
2. K is fitted to the network over Y (least squares on points of Y, iterated with the set,
   because Y depends on K), instead of the Jacobian at x*, whose slope a clone matches only
   near x*; where the network has several linear pieces over Y, a few steps of a search then
   move K to where the sound residual bound it gives drives the smallest bounds (search_gain).

Invariance, as for the support method: let Y(u0_bar) be the set of deviations e reachable when
|u0[s]| <= u0_bar for all s < t. If max_{e in Y(u0_bar)} |u0(e)| <= u0_bar, then by induction
|u0[t]| <= u0_bar for all t and every e[t] lies in Y(u0_bar), whose bounds then hold for ever.
Any u0_bar with that property is a proof, however it was found: here the candidate comes from a
cheap estimate (|u0| at points of Y), inflated by a small slack, and branch and bound checks it.
The choice of K never affects soundness (any K with rho(A + B K C) < 1 gives valid transfer
matrices); it only decides how much is proved.

tight is never worse than support on the same loop: support's certificate (K_d, one CROWN pass
over Y) is computed beside it, at a small fraction of tight's cost, and the answer is the better
of the two. Two proofs of the same loop both hold, so where both certify the bounds are their
elementwise minimum; where only support certifies, its certificate is the answer.

Support runs first. Where it certifies and no refinement could gain more than FINAL_TOL (its
residual bound u0_bar is within that of the largest |u0| seen at points of its own set, or the
deviations u0_bar drives are within it of those that residual drives), its certificate is the
answer at once: no K is fitted and no tile is bounded. Points of Y decide only that the
refinement stops; every bound in the answer is support's proof. The reachable-set machinery
(its sums over the horizon, per K) is kept between certificates, so a bisection builds it once
per K and not once per level.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.optimize import linprog

from nncert_cli.bounds.crown import SupportSet, crown_over
from nncert_cli.certificates.alg1 import limit_sides
from nncert_cli.certificates.residual import MAX_TILES, ReachableSet, default_directions, residual_bound
from nncert_cli.certificates.support import extrapolate, state_support, support_certificate
from nncert_cli.loop.initial import FreeResponse, free_response
from nncert_cli.loop.problem import CERTIFIED, INCONCLUSIVE, NOT_CERTIFIED, Certificate, Problem, answers
from nncert_cli.loop.setup import Setup, deviation_bounds, no_stabilising_k, prepare, verdict
from nncert_cli.loop.transfer import (
    LoopResponse,
    TailBoundError,
    closed_loop_matrix,
    loop_response,
    outward,
    spectral_radius,
)
from nncert_cli.progress import report, stage
from nncert_cli.types import Matrix, Vector

SLACK = 2e-3  # candidate u0_bar = (1 + SLACK) x the current value; doubles when the tile budget runs out
SLACK_MAX = 0.05
WIDEN_MAX = 6  # times the tile budget may run out before the answer is `inconclusive`
DESCENT_MAX = 4  # steps down from an invariant candidate to the residual proved over its set
FIT_ROUNDS = 4
SEARCH_STEPS = 3  # rounds of the sound-score search for K after the least-squares fit
SCORE_TILES = 2_000  # tiles per sound score: a coarser bound than the certificate's (in 6-D, 500 misranked)
SCORE_DOMAINS = 60  # neuron-split domains per sound score where the tiles run out (a tenth of a bound's)
SEARCH_GAIN = 1e-2  # a step is taken when it lowers the score by more than this (relative): below, the
# coarser bound's ranking is noise against the certificate's
TOTAL_TILES = 10 * MAX_TILES  # over all iterations of one certificate
FINAL_TOL = 1e-2  # support's answer is final when no refinement could gain more than this (relative)
_SETS_MAX = 8  # reachable-set machinery kept per K (its sums over the horizon do not depend on the level)
_sets: dict[bytes, tuple] = {}


class _Loop:
    """The loop around one K: transfer matrices, the reachable-set machinery, the input bounds."""

    def __init__(self, problem: Problem, setup: Setup, K: Matrix):
        plant = problem.plant
        self.problem, self.setup, self.K = problem, setup, K
        self.resp = loop_response(plant, K)
        # The start anywhere in the initial set: its free response joins every bound.
        self.free = (
            None
            if setup.x0_dev is None
            else free_response(self.resp.A_cl, self.resp.C_all, *setup.x0_dev, dA=self.resp.dA, dC=self.resp.dC)
        )
        self.Y = _reachable_set(self.resp, setup, K, self.free, plant.p)
        eq = setup.equilibrium
        self.w_bar = problem.w_bar  # per channel: the attack level and any fixed noise bound
        self.r_abs = eq.r_bound
        self.a_star = eq.a_bound
        # The deviations the attack, noise and start drive with no residual: the scale that says
        # "without bound" where nothing is limited (absolute sizes mean nothing there).
        self.xi_ref = float(self.bounds(np.zeros(plant.m), np.zeros(plant.na))[0].sum())

    def d_bar(self, a_ref: Vector) -> Vector:
        return self.problem.plant.Gamma @ (self.a_star + a_ref)

    def at(self, u0_bar: Vector, a_ref: Vector) -> ReachableSet:
        return self.Y.set_bounds(np.concatenate([self.w_bar, u0_bar, self.d_bar(a_ref), self.r_abs]))

    def bounds(self, u0_bar: Vector, a_ref: Vector):
        return deviation_bounds(self.resp, self.w_bar, u0_bar, self.d_bar(a_ref), self.r_abs, self.free)

    def sides(self, xi_bar: Vector, e_bar: Vector, u_lower: Vector, u_upper: Vector, Y: ReachableSet) -> dict:
        """limit_sides with the exact support of the state deviations (the set Y belongs to)."""
        h_x = state_support(self.resp, Y.bounds, self.free) if self.problem.limits.z else None
        return limit_sides(self.problem, self.setup.equilibrium, xi_bar, e_bar, u_lower, u_upper, h_x)

    def estimate(self, iterations: int = 200, rtol: float = 1e-6) -> tuple[Vector, Vector, bool]:
        """The fixed point of u0_bar -> max |u0| at points of Y(u0_bar) (and a_ref -> a_bar):
        a LOWER estimate of the certificate's fixed point (points of Y give lower bounds).
        (u0_bar, a_ref, settled): settled is False when it ran far past the limits (then the
        last iterate before that is returned, still useful to fit K on)."""
        m, na = self.problem.plant.m, self.problem.plant.na
        u, a = np.zeros(m), np.zeros(na)
        for _ in range(iterations):
            Y = self.at(u, a)
            pts = Y.points
            u_new = np.max(np.abs(self.setup.pi_tilde(pts) - pts @ self.K.T), axis=0)
            xi_bar, _, a_new = self.bounds(u, a)
            finite = np.all(np.isfinite(u_new)) and np.all(np.isfinite(a_new))
            if not finite or self.ratio(xi_bar, Y, u) > 10.0:
                return u, a, False
            done = np.all(u_new <= u * (1 + rtol)) and np.all(a_new <= a * (1 + rtol))
            u, a = np.maximum(u, u_new), np.maximum(a, a_new)
            if done:
                return u, a, True
        return u, a, True

    def ratio(self, xi_bar: Vector, Y: ReachableSet, u0_bar: Vector) -> float:
        """How close the bounds come to the limits (max of bound / limit; > 1 is a violation),
        with |u| <= |u*| + h_Y(K) + u0_bar. Where nothing is limited: 1e-6 x the growth of the
        state deviations over those the inputs drive with no residual (so > 10 means 1e7 x that,
        whatever the loop's scale or its equilibrium)."""
        eq, lim = self.setup.equilibrium, self.problem.limits
        x_bar = np.abs(eq.x_star) + xi_bar
        y_bar = eq.y_bound + Y.box
        u_bar = np.abs(eq.u_star) + Y.row_support + u0_bar
        pairs = ((x_bar, lim.x), (y_bar, lim.y), (u_bar, lim.u))
        parts = [bound[np.isfinite(cap)] / cap[np.isfinite(cap)] for bound, cap in pairs]
        parts = np.concatenate(parts)
        if parts.size:
            return float(parts.max())
        grown = float(xi_bar.sum())
        return 0.0 if grown == 0.0 else grown / max(self.xi_ref, np.finfo(float).tiny) * 1e-6


def _reachable_set(resp: LoopResponse, setup: Setup, K: Matrix, free: FreeResponse | None, p: int) -> ReachableSet:
    """The ReachableSet around K, built once per (loop response, policy, K, initial set) and reused
    by later certificates (the bisection's levels): its sums over the horizon depend on none of
    the level, the limits or the input bounds (set_bounds sets those on every use: _Loop.at, and
    each use follows its own call, so loops sharing the set never see each other's). The entry
    holds the objects its key names by identity, so a key cannot outlive them and be reused."""
    K = np.ascontiguousarray(K, dtype=np.float64)
    directions = default_directions(setup.pi_tilde, K, p)
    x0 = b"" if setup.x0_dev is None else b"".join(np.asarray(v, dtype=np.float64).tobytes() for v in setup.x0_dev)
    key = repr((id(resp), id(setup.pi_tilde), K.shape)).encode() + K.tobytes() + directions.tobytes() + x0
    hit = _sets.get(key)
    if hit is not None and hit[0] is resp and hit[1] is setup.pi_tilde:
        return hit[2]
    report(f"the reachable set's sums over {resp.T} steps")
    Y = ReachableSet(resp, directions, rows=K, free=free)
    if len(_sets) >= _SETS_MAX:
        _sets.pop(next(iter(_sets)))
    _sets[key] = (resp, setup.pi_tilde, Y)
    return Y


def limited(problem: Problem) -> bool:
    """Some component of x, y or u has a finite limit (what _Loop.ratio measures against)."""
    lim = problem.limits
    return bool(any(np.any(np.isfinite(v)) for v in (lim.x, lim.y, lim.u)))


def fit_gain(problem: Problem, setup: Setup, K0: Matrix, search: bool = True) -> tuple[Matrix, list[dict]]:
    """K fitted to pi~ by least squares over points of the estimated Y, iterated with the set
    (Y depends on K), keeping the candidate whose estimated bounds sit furthest inside the
    limits; then, with search, the sound-score search from it (search_gain). Only a choice:
    any stabilising K is sound."""
    plant = problem.plant
    history, best, best_score = [], K0, np.inf
    K = K0
    for r in range(FIT_ROUNDS):
        report(f"least squares, round {r + 1} of at most {FIT_ROUNDS}")
        try:
            loop = _Loop(problem, setup, K)
        except TailBoundError:
            break
        u, a, settled = loop.estimate()
        Y = loop.at(u, a)
        score = loop.ratio(loop.bounds(u, a)[0], Y, u) if settled else np.inf
        history.append({"K": K, "score": score})
        if score < best_score:
            best, best_score = K, score
        pts = Y.points
        sol, *_ = np.linalg.lstsq(pts, setup.pi_tilde(pts), rcond=None)
        K_new = sol.T
        if not (np.all(np.isfinite(K_new)) and spectral_radius(closed_loop_matrix(plant, K_new)) < 1.0):
            break
        if np.abs(K_new - K).max() <= 1e-4 * (np.abs(K).max() + 1e-12):
            break
        K = K_new
    if best_score > 1.0 and limited(problem):
        # No candidate's estimate (a lower bound of what a proof needs) stays inside the limits:
        # none can certify. A K fitted over a set that ran past the limits (the network saturated
        # over most of it) says nothing about the loop: keep the Jacobian, whose failure says why.
        return K0, history
    if search:
        best, steps = search_gain(problem, setup, best)
        history += steps
    return best, history


def sound_score(
    problem: Problem, setup: Setup, K: Matrix, max_tiles: int | None = None, max_domains: int | None = None
) -> tuple[float, dict | None]:
    """How far inside the limits the sound residual bound that K gives drives the bounds
    (_Loop.ratio; lower is better, inf where K does not stabilise or the estimate runs away),
    and what it was computed on ({'loop', 'Y', 'meets'}: the set, for the next step to steer
    by, and whether the bound is within SEARCH_GAIN of the residual seen at points of the set,
    or of u_c).

    The set is Y(u_c), u_c the estimate of the fixed point inflated by the slack (points of Y
    choose u_c; that is all they do): the residual over it is bounded by branch and bound
    (residual_bound with max_tiles tiles and max_domains neuron splits, by default SCORE_TILES
    and SCORE_DOMAINS: sound), and the score
    is the ratio of the deviations that bound drives. It ranks gains; it proves nothing (the
    certificate with the chosen K does)."""
    if not spectral_radius(closed_loop_matrix(problem.plant, K)) < 1.0:
        return np.inf, None
    try:
        loop = _Loop(problem, setup, K)
    except TailBoundError:
        return np.inf, None
    u, a, settled = loop.estimate()
    if not settled:
        return np.inf, None
    u_c = outward((1.0 + SLACK) * u + 1e-12)
    Y = loop.at(u_c, a)
    max_tiles = SCORE_TILES if max_tiles is None else max_tiles
    max_domains = SCORE_DOMAINS if max_domains is None else max_domains
    rb = residual_bound(setup.pi_tilde, K, Y, u_c, rel_tol=SLACK / 4.0, max_tiles=max_tiles, max_domains=max_domains)
    u_s = np.maximum(rb.upper, u_c)  # below u_c the bound proves the candidate: its own set decides
    xi_bar = loop.bounds(u_s, a)[0]
    score = loop.ratio(xi_bar, loop.at(u_s, a), u_s)
    loop.at(u_c, a)  # the set the steering reads
    # The bound meets the residual seen in the set (or proves u_c): nothing is lost to the bound.
    meets = bool(np.all(rb.upper <= (1.0 + SEARCH_GAIN) * np.maximum(rb.lower, u_c)))
    return (score if np.isfinite(score) else np.inf), {"loop": loop, "Y": Y, "meets": meets}


def search_gain(problem: Problem, setup: Setup, K: Matrix) -> tuple[Matrix, list[dict]]:
    """A few steps of a search for the K whose sound residual bound drives the smallest bounds
    (sound_score), from K (the least-squares fit). Each step proposes, over the set of the best
    K so far, the minimax fit of pi~ at points of Y (min_K max |pi~(e) - K e|, a linear program
    per output) and the midpoint of CROWN's linear bounds over Y ((K_L + K_U) / 2, the slope the
    sound bound is centred on), and keeps the one whose sound score is lowest. Samples and
    relaxations only propose; the sound score decides. Where the network is linear on the points
    (the least-squares residual is at rounding level) K is already exact and nothing is tried;
    where the sound bound at K meets the residual seen in its set, the bound costs nothing over
    the estimate, which the least-squares rounds ranked their candidates by, and nothing is
    tried either (on the double integrator a search there bought nothing at twice tight's time).
    Returns the chosen K and one {'K', 'score', 'sound': True} entry per score computed."""
    with stage("sound score of candidate 1"):
        score, at = sound_score(problem, setup, K)
    history = [{"K": K, "score": score, "sound": True}]
    if at is None or at["meets"]:
        return K, history
    pts = at["Y"].points
    seen = np.max(np.abs(setup.pi_tilde(pts) - pts @ K.T))
    if seen <= 1e-9 * (1.0 + float(np.abs(K).sum(axis=1).max()) * float(at["Y"].box.max())):
        return K, history
    for _ in range(SEARCH_STEPS):
        improved = False
        for K_new in _proposals(setup, at["Y"]):
            with stage(f"sound score of candidate {len(history) + 1}"):
                s_new, at_new = sound_score(problem, setup, K_new)
            history.append({"K": K_new, "score": s_new, "sound": True})
            if s_new < score * (1.0 - SEARCH_GAIN):
                K, score, best_at, improved = K_new, s_new, at_new, True
        if not improved:
            break
        at = best_at
    return K, history


def _proposals(setup: Setup, Y: ReachableSet) -> list[Matrix]:
    """Gains to try over Y: the minimax fit at Y's points and CROWN's midpoint slope over Y."""
    out = []
    K_mm = _minimax_fit(Y.points, setup.pi_tilde(Y.points))
    if K_mm is not None:
        out.append(K_mm)
    lb = crown_over(setup.pi_tilde, SupportSet(Y.support, Y.p))
    K_mid = 0.5 * (lb.K_L[0] + lb.K_U[0])
    if np.all(np.isfinite(K_mid)):
        out.append(K_mid)
    return out


def _minimax_fit(points: np.ndarray, values: np.ndarray) -> Matrix | None:
    """min_K max_i |values_i - K points_i| per output (the Chebyshev fit), by linear programming;
    None where the solver fails (it only proposes a gain)."""
    n, p = points.shape
    rows = []
    c = np.zeros(p + 1)
    c[-1] = 1.0
    A_ub = np.vstack([np.hstack([points, -np.ones((n, 1))]), np.hstack([-points, -np.ones((n, 1))])])
    for j in range(values.shape[1]):
        b_ub = np.concatenate([values[:, j], -values[:, j]])
        res = linprog(c, A_ub=A_ub, b_ub=b_ub, bounds=[(None, None)] * p + [(0, None)], method="highs")
        if res.status != 0:
            return None
        rows.append(res.x[:p])
    return np.array(rows)


@np.errstate(over="ignore", invalid="ignore")  # overflow is caught below as "bound not finite"
def tight_certificate(
    problem: Problem,
    *,
    K: Matrix | None = None,
    setup: Setup | None = None,
    fit: bool = True,
    max_tiles: int = MAX_TILES,
    total_tiles: int = TOTAL_TILES,
    with_support: bool = True,
) -> Certificate:
    """Certify with the branch-and-bound residual bound; K given, or fitted from K_d (fit=True),
    or K_d itself (fit=False). With with_support, the better of this and support's certificate
    (with the given K, else K_d): never worse than support."""
    setup = setup or prepare(problem)
    if not with_support:
        return _tight(problem, K=K, setup=setup, fit=fit, max_tiles=max_tiles, total_tiles=total_tiles)
    report("support's certificate first")
    support = support_certificate(problem, K=K, setup=setup)
    final = support_is_final(problem, setup, support)
    if final is not None:
        return replace(
            support, method="tight", reason=f"{support.reason} ({final})", extras={"tiles": 0, "from": "support"}
        )
    own = _tight(problem, K=K, setup=setup, fit=fit, max_tiles=max_tiles, total_tiles=total_tiles)
    return better_of(own, support)


def support_is_final(problem: Problem, setup: Setup, support: Certificate) -> str | None:
    """Why refining cannot pay (a note for the reason), or None: support certified and its
    residual bound u0_bar is within FINAL_TOL of the largest |u0| seen at points of its own set
    Y(u0_bar), or the deviations it drives are. Points of Y only show what any bound over Y must
    reach; they decide that refining stops, never a bound (the answer is support's proof)."""
    if not support.certified or support.u0_bar is None or support.K is None:
        return None
    try:
        loop = _Loop(problem, setup, support.K)
    except TailBoundError:
        return None
    u_c, a_c = support.u0_bar, support.a_bar if support.a_bar is not None else np.zeros(problem.plant.na)
    pts = loop.at(u_c, a_c).points
    seen = np.max(np.abs(setup.pi_tilde(pts) - pts @ support.K.T), axis=0)
    if np.all(u_c <= (1.0 + FINAL_TOL) * seen):
        return "its residual bound is within the tolerance of the residual seen in its set: tiles cannot pay"
    xi_c, e_c, _ = loop.bounds(u_c, a_c)
    xi_s, e_s, _ = loop.bounds(seen, a_c)
    if np.all(xi_c <= (1.0 + FINAL_TOL) * xi_s) and np.all(e_c <= (1.0 + FINAL_TOL) * e_s):
        return "the deviations it bounds are within the tolerance of those the residual seen in its set drives"
    return None


def better_of(own: Certificate, support: Certificate) -> Certificate:
    """tight's answer, or support's where only support certifies; where both do, tight's with
    each bound the smaller of the two (both sets are invariant, so both bounds hold)."""
    if not support.certified:
        return own
    if not own.certified:
        note = f"support's set with its K; tight's own iteration: {own.status}, {own.reason}"
        return replace(
            support, method="tight", reason=f"{support.reason} ({note})", extras={**own.extras, "from": "support"}
        )
    tighter = {f: np.minimum(getattr(own, f), getattr(support, f)) for f in ("x_bar", "y_bar", "u_bar")}
    return replace(own, **tighter)


@np.errstate(over="ignore", invalid="ignore")  # overflow is caught below as "bound not finite"
def _tight(
    problem: Problem, *, K: Matrix | None, setup: Setup, fit: bool, max_tiles: int, total_tiles: int
) -> Certificate:
    plant = problem.plant
    eq = setup.equilibrium
    if K is None:
        K = setup.K_d
        if fit and spectral_radius(closed_loop_matrix(plant, K)) < 1.0:
            with stage("fitting K over Y"):
                K, _ = fit_gain(problem, setup, K)
    tiles = 0
    answer = answers("tight", problem, eq, K=K, rho=spectral_radius(closed_loop_matrix(plant, K)))

    def result(status, reason, k, **kw):
        return answer(status, reason, k, extras={"tiles": tiles}, **kw)  # the tiles spent so far

    if not spectral_radius(closed_loop_matrix(plant, K)) < 1.0:
        return result(INCONCLUSIVE, no_stabilising_k(setup), 0)
    try:
        loop = _Loop(problem, setup, K)
    except TailBoundError as exc:
        return result(INCONCLUSIVE, f"tail bound could not be established ({exc})", 0)
    report("estimating u0_bar at points of Y")
    u, a, settled = loop.estimate()
    if not settled:
        return _runaway(problem, loop, u, a, result)
    beyond = _beyond_limits(problem, loop, u, a, result)
    if beyond is not None:
        return beyond
    slack, history, jumps, jumped, widened = SLACK, [], True, False, 0
    last = {}

    def check(u_c: Vector, a_c: Vector, budget: int, name: str):
        """The candidate's verdict: (done, bounds, the residual bound over its set, a_bar)."""
        nonlocal tiles
        Y = loop.at(u_c, a_c)
        xi_bar, e_bar, a_bar = loop.bounds(u_c, a_c)
        with stage(name):
            rb = residual_bound(setup.pi_tilde, K, Y, u_c, rel_tol=slack / 4.0, max_tiles=budget)
        tiles += rb.tiles
        u_lo, u_hi = _control_range(K, Y, rb)
        bounds = dict(
            x_bar=outward(np.abs(eq.x_star) + xi_bar),
            y_bar=outward(eq.y_bound + e_bar),
            u_bar=outward(np.maximum(np.abs(eq.u_star + u_lo), np.abs(eq.u_star + u_hi))),
            u0_bar=u_c,
            e_bar=e_bar,
            a_bar=a_c,
            horizon=loop.resp.T,
            sides=loop.sides(xi_bar, e_bar, eq.u_star + u_lo, eq.u_star + u_hi, Y),
        )
        invariant = rb.proves(u_c) and np.all(a_bar <= a_c)
        done = verdict(problem, bounds, (rb.upper, xi_bar, e_bar, a_bar), invariant, "invariant support set found")
        return done, bounds, rb, a_bar

    for k in range(1, problem.max_iter + 1):
        budget = min(max_tiles, total_tiles - tiles)
        if budget < 1:
            return result(INCONCLUSIVE, f"tile budget ({total_tiles} tiles in all) ran out", k, **last)
        # The candidate: slightly above the current value, so that a fixed point can be proved.
        u_c = outward((1.0 + slack) * u + 1e-12)
        a_c = (1.0 + slack) * a
        done, last, rb, a_bar = check(u_c, a_c, budget, f"iteration {k}")
        if done is not None and done[0] == NOT_CERTIFIED and jumped:
            # An extrapolated candidate overshot into a limit: back to the plain iteration.
            jumps, jumped = False, False
            z = history[-1]
            u, a = z[: plant.m], z[plant.m :]
            continue
        if done is not None and done[0] == CERTIFIED:
            # An invariant candidate may lie far above the least one (an extrapolated jump near
            # the edge, where the iteration converges slowly): the residual proved over its set
            # is then a smaller candidate, whose set lies inside this one. Descend while it proves.
            for step in range(1, DESCENT_MAX + 1):
                u_d = outward((1.0 + slack) * rb.upper + 1e-12)
                a_d = (1.0 + slack) * a_bar
                budget = min(max_tiles, total_tiles - tiles)
                if budget < 1 or not (np.all(u_d <= u_c) and np.all(a_d <= a_c)):
                    break
                if np.all(u_d >= u_c / (1.0 + 2.0 * slack)) and np.all(a_d >= a_c / (1.0 + 2.0 * slack)):
                    break  # nothing worth a step
                lower = check(u_d, a_d, budget, f"iteration {k}, descent {step}")
                if lower[0] is None or lower[0][0] != CERTIFIED:
                    break
                done, last, rb, a_bar = lower
                u_c, a_c = u_d, a_d
        if done is not None:
            return result(*done, k, **last)
        if rb.exhausted and np.all(rb.lower <= u_c):
            # Undecided: the tiles could not settle the candidate within the budget. Their bound
            # is still sound, so take it as the next candidate (looser, and easier to prove).
            widened += 1
            if widened > WIDEN_MAX:
                return result(
                    INCONCLUSIVE,
                    f"{rb.budget} ran out {WIDEN_MAX} times: the residual "
                    f"bound stayed {_excess(rb.upper, u_c)} above the assumed u0_bar",
                    k,
                    **last,
                )
            u, a = np.maximum(u, rb.upper), np.maximum(a, a_bar)
            slack = min(2.0 * slack, SLACK_MAX)
            continue
        history.append(np.concatenate([rb.upper, a_bar]))
        z = extrapolate(history) if jumps else history[-1]
        jumped = bool(np.any(z > history[-1]))
        u, a = np.maximum(u, z[: plant.m]), np.maximum(a, z[plant.m :])
    return result(
        INCONCLUSIVE,
        f"iteration limit ({problem.max_iter}) reached: the residual bound was "
        f"{_excess(history[-1][: plant.m], last['u0_bar']) if history else 'not settled'} above the assumed u0_bar",
        problem.max_iter,
        **last,
    )


def _beyond_limits(problem: Problem, loop: _Loop, u: Vector, a: Vector, result) -> Certificate | None:
    """`not certified` at once, with no tile bounded, when the estimate already breaks a limit;
    else None. Every candidate this K could prove lies above the estimate (each iterate of
    estimate() is |u0| at points of a set inside the candidate's, by induction from 0), and the
    bounds a candidate's verdict meets grow with it: the deviations (sums of nonnegative terms),
    the range of pi~ (its tiles cover the points here). So no candidate passes a limit that
    these bounds fail; refining would only find that out at the cost of the tiles."""
    eq = loop.setup.equilibrium
    xi_bar, e_bar, a_bar = loop.bounds(u, a)
    Y = loop.at(u, a)
    seen = loop.setup.pi_tilde(Y.points)  # pi~ at points of Y: inside any range that bounds it on Y
    u_lo, u_hi = eq.u_star + seen.min(axis=0), eq.u_star + seen.max(axis=0)
    last = dict(
        x_bar=np.abs(eq.x_star) + xi_bar,
        y_bar=eq.y_bound + e_bar,
        u_bar=np.maximum(np.abs(u_lo), np.abs(u_hi)),
        u0_bar=u,
        e_bar=e_bar,
        a_bar=a,
        horizon=loop.resp.T,
        sides=loop.sides(xi_bar, e_bar, u_lo, u_hi, Y),
    )
    done = verdict(problem, last, (u, xi_bar, e_bar, a_bar), False, "")
    if done is None or done[0] != NOT_CERTIFIED:
        return None
    past = done[1].replace("bound exceeds its limit", "reaches past its limit")
    return result(
        NOT_CERTIFIED,
        f"no invariant set inside the limits with this K: {past} already at the estimate "
        "(a lower bound of what a proof needs)",
        0,
        **last,
    )


def _runaway(problem: Problem, loop: _Loop, u: Vector, a: Vector, result) -> Certificate:
    """The answer when the estimate ran far past the limits: it is a lower bound of what the
    proof needs at every u0_bar, so a proof below the limits would have stopped it there (up to
    sampling). Its last iterate bounds nothing; the reason says where it went."""
    eq = loop.setup.equilibrium
    xi_bar, e_bar, a_bar = loop.bounds(u, a)
    Y = loop.at(u, a)
    reach = Y.row_support + u
    last = dict(
        x_bar=outward(np.abs(eq.x_star) + xi_bar),
        y_bar=outward(eq.y_bound + e_bar),
        u_bar=outward(np.abs(eq.u_star) + reach),
        u0_bar=u,
        e_bar=e_bar,
        a_bar=a,
        horizon=loop.resp.T,
        sides=loop.sides(xi_bar, e_bar, eq.u_star - reach, eq.u_star + reach, Y),
    )
    done = verdict(problem, last, (u, xi_bar, e_bar, a_bar), False, "")
    if done is not None and done[0] == NOT_CERTIFIED:
        past = done[1].replace("bound exceeds its limit", "reaches past its limit")
        return result(
            NOT_CERTIFIED,
            f"no invariant set inside the limits: the residual grows with the set ({past} at the "
            "estimate, a lower bound of what a proof needs)",
            0,
            **last,
        )
    if done is not None:
        return result(*done, 0, **last)
    return result(NOT_CERTIFIED, "no invariant set: the residual grows with the set without bound", 0, **last)


def _control_range(K: Matrix, Y: ReachableSet, rb) -> tuple[Vector, Vector]:
    """pi~(e) on Y: within the tiles' range, and within K e +- u0_bar, |K_j e| <= h_Y(K_j)
    (Y is symmetric about 0); the second is the tight one when the residual is small."""
    reach = outward(Y.row_support + rb.upper)
    return np.maximum(rb.u_lower, -reach), np.minimum(rb.u_upper, reach)


def _excess(value: Vector, assumed: Vector) -> str:
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(assumed > 0, value / assumed - 1.0, np.inf)
    j = int(np.argmax(rel))
    return f"{100 * rel[j]:.2g}% (u0[{j}]: {value[j]:.4g} against {assumed[j]:.4g})"
