"""The `cells` method: an invariant union of grid cells, found by forward closure.

docs/method.md, "Cells". For loops of a few states (at most MAX_STATES), where the reachable set
is far from any ellipsoid or box (a saturated clip, a switching neuron), the state deviations
xi = x - x* are cut into a grid of cells, the cell of index k covering (k -+ 1/2) h per state.
Every spacing h_i is a power of two, so every cell edge is an exact float.

A cell's image, xi+ = A xi + B pi~(e) + B_w w + r over the cell, every attack and noise value
|w_j| <= w_bar_j and the equilibrium's rounding |r| <= r_bound, is bounded by a box in interval
arithmetic rounded outward, pi~ by the range of CROWN over tiles of the measurement space that
cover the cell's measurement box e = C xi + D_w w (crown on the running policy: its float64
error, clip and quantiser included). The image meets a box of cells. Starting from the cells of
the initial set (the cell of x* without one), the closure R is the smallest set of cells that
holds the images of its own cells: by induction on t every trajectory stays in R, for every
attack sequence. Every limit is checked on every cell of R (x, y = y* + e, u = u* + pi~, and the
combination rows). No solver and no sampling: only interval bounds of the kind every other
method uses, each rounded outward where it is formed.

A closure that passes a limit says nothing yet: the grid is refined (every spacing halved, over
what the coarser closure reached) while the next closure fits the cell budget; a state without a
limit whose cells run past the grid widens it. Interval propagation on the tiles instead of
CROWN is an order of magnitude cheaper and was measured far looser (ACC at 3.0: 3.83 m with
CROWN's tiles, 5.36 m with intervals').
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.ndimage import maximum_filter1d, minimum_filter1d

from nncert_cli.bounds.crown import crown
from nncert_cli.loop.problem import (
    CERTIFIED,
    INCONCLUSIVE,
    NOT_CERTIFIED,
    Certificate,
    Problem,
    answers,
    combination_rows,
    first_violation,
)
from nncert_cli.loop.setup import (
    Setup,
    deviation_bounds,
    no_stabilising_k,
    prepare,
    stable_response,
    unstable_at_equilibrium,
)
from nncert_cli.loop.transfer import gamma
from nncert_cli.progress import report
from nncert_cli.types import Vector

__all__ = ["MAX_CELLS", "MAX_STATES", "cells_certificate"]

MAX_STATES = 3  # past three states the grids a limit needs do not close in minutes (the cart-pole: 4)
MAX_CELLS = 2**22  # cells a closure may reach (the work is per reached cell)
MAX_GRID = 2**27  # cells of the grid's bitmap (one byte each)
MAX_TILES = 2**23  # interval tiles of the measurement space
TILE_SHARE = 1.0 / 32.0  # a tile's width against a wide measurement box
PAST = 0.25  # the grid reaches past a limit by this share of its width, to see how far
FIRST = 16  # cells per state of the first grid
CHUNK = 32768  # frontier cells handled at once
BATCH = 2**22  # cell indices enumerated at once (the images' boxes)
MAX_WORK = 2**28  # cells the images of one closure may meet, counted with repeats
_EPS = float(np.finfo(np.float64).eps)
_TINY = float(np.finfo(np.float64).tiny)


def _pow2_at_most(v: np.ndarray) -> np.ndarray:
    return np.exp2(np.floor(np.log2(v)))


@dataclass(frozen=True)
class _Grid:
    """Cells k in [first, first + shape) per state, centres k h, edges (k -+ 1/2) h."""

    h: Vector  # (n,) powers of two
    first: np.ndarray  # (n,) int64
    shape: tuple[int, ...]

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    def index(self, v: np.ndarray) -> np.ndarray:
        """(N, n) the index of the cell that holds each point (an edge point: the upper cell; both
        hold it). v / h is exact (h a power of two) and so is + 1/2 below 2^51."""
        return np.floor(v / self.h + 0.5).astype(np.int64)


@dataclass
class _Loop:
    """The deviation loop's matrices and bounded inputs, physical units."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D_w: np.ndarray
    B_w: np.ndarray
    w_bar: Vector
    r_bar: Vector


class _Tiles:
    """CROWN ranges of pi~ on the tiles [t g, (t + 1) g] of the measurement space, g powers of
    two (exact edges), over a block grown to hold every block asked for (within MAX_TILES)."""

    def __init__(self, pi_tilde, g: Vector):
        self.pi, self.g = pi_tilde, g
        self.first: Any = None
        self.lo: Any = None
        self.hi: Any = None

    def ranges(self, first: np.ndarray, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray] | None:
        """(lo, hi), each shape + (m,), over the tiles first .. first + shape - 1 (None: too many)."""
        want, last = first, first + np.array(shape) - 1
        if (
            self.first is None
            or np.any(first < self.first)
            or np.any(last >= self.first + np.array(self.lo.shape[:-1]))
        ):
            if self.first is not None:  # grow to the union of what was asked before and now
                u_first = np.minimum(first, self.first)
                u_last = np.maximum(last, self.first + np.array(self.lo.shape[:-1]) - 1)
                if math.prod(int(s) for s in u_last - u_first + 1) <= MAX_TILES:
                    first, last = u_first, u_last
            full = tuple(int(s) for s in last - first + 1)
            if math.prod(full) > MAX_TILES:
                return None
            axes = [(first[j] + np.arange(s) + 0.5) * self.g[j] for j, s in enumerate(full)]
            c = np.stack([m.ravel() for m in np.meshgrid(*axes, indexing="ij")], axis=1)
            m = self.pi.n_out
            lo, hi = np.empty((c.shape[0], m)), np.empty((c.shape[0], m))
            todo = np.ones(c.shape[0], dtype=bool)
            if self.first is not None:  # the tiles already bounded keep their bounds
                idx = np.stack([a.ravel() for a in np.meshgrid(*(np.arange(s) for s in full), indexing="ij")], axis=1)
                old = idx + first - self.first
                held = np.all((old >= 0) & (old < np.array(self.lo.shape[:-1])), axis=1)
                lo[held], hi[held] = self.lo[tuple(old[held].T)], self.hi[tuple(old[held].T)]
                todo = ~held
            rows = np.flatnonzero(todo)
            r = np.broadcast_to(self.g / 2.0, (min(rows.size, 65536), c.shape[1]))
            for s in range(0, rows.size, 65536):
                part = rows[s : s + 65536]
                lb = crown(self.pi, c[part], r[: part.size])
                lo[part], hi[part] = lb.lower, lb.upper
            self.first = first
            self.lo, self.hi = lo.reshape(*full, m), hi.reshape(*full, m)
        off = want - self.first  # the block held may start below the one asked for
        sl = tuple(slice(int(o), int(o) + s) for o, s in zip(off, shape))
        return self.lo[sl], self.hi[sl]


class _Windows:
    """For each tile t: the min of the tiles' lower bounds and the max of their upper bounds over
    the window of tiles t .. t + L - 1 (per axis), over a block of tiles grown as cells need it."""

    def __init__(self, tiles: _Tiles):
        self.tiles = tiles
        self.first: Any = None
        self.last: Any = None
        self.L: Any = None
        self.lo: Any = None
        self.hi: Any = None

    def lookup(self, t_lo: np.ndarray, span: np.ndarray, cap) -> tuple[np.ndarray, np.ndarray] | None:
        """(u_lo, u_hi) (F, m) over the tiles t_lo .. t_lo + span - 1 of each cell (or more);
        cap: (lo, hi) the window starts any cell of the grid can have."""
        need_lo, need_hi = t_lo.min(axis=0), t_lo.max(axis=0)
        L = span.max(axis=0)
        fits = (
            self.first is not None
            and np.all(L <= self.L)
            and np.all(need_lo >= self.first)
            and np.all(need_hi <= self.last)
        )
        if not fits:
            if self.first is not None:  # grow to hold what was held and a margin around it
                L = np.maximum(L, self.L)
                need_lo, need_hi = np.minimum(need_lo, self.first), np.maximum(need_hi, self.last)
            pad = (need_hi - need_lo) // 4 + 1  # room to grow into, no further than the grid
            first = np.minimum(need_lo, np.maximum(need_lo - pad, cap[0]))
            last = np.maximum(need_hi, np.minimum(need_hi + pad, cap[1]))
            shape = tuple(int(v) for v in last - first + L)
            got = self.tiles.ranges(first, shape)
            if got is None:
                return None
            lo, hi = got
            # min over the window [t, t + L): the filters centre a window of size L at
            # floor(L / 2); origin -(L // 2) moves its start to t (scipy's convention)
            for j, Lj in enumerate(int(v) for v in L):
                if Lj > 1:
                    lo = minimum_filter1d(lo, Lj, axis=j, mode="nearest", origin=-(Lj // 2))
                    hi = maximum_filter1d(hi, Lj, axis=j, mode="nearest", origin=-(Lj // 2))
            self.first, self.last, self.L, self.lo, self.hi = first, last, L, lo, hi
        idx = tuple((t_lo - self.first).T)
        return self.lo[idx], self.hi[idx]


def _measurement_box(loop: _Loop, xc: np.ndarray, r: Vector) -> tuple[np.ndarray, np.ndarray]:
    """e = C xi + D_w w over the boxes |xi - xc| <= r (xc (F, n)) and the attack box, outward:
    (F, p) lo and hi."""
    C = loop.C
    rad = np.abs(C) @ r + np.abs(loop.D_w) @ loop.w_bar
    mid = xc @ C.T
    err = gamma(C.shape[1] + loop.D_w.shape[1] + 2) * (np.abs(xc) @ np.abs(C).T + rad) + _TINY
    return mid - rad - err, mid + rad + err


def _images(loop: _Loop, grid: _Grid, xc: np.ndarray, u_lo: np.ndarray, u_hi: np.ndarray):
    """The box of cells each cell's image meets: (k_lo, k_hi), each (F, n), absolute indices;
    None where an image overflows float64 or lies past 2^50 cells (no index holds it exactly)."""
    A, B = loop.A, loop.B
    uc, ur = (u_lo + u_hi) / 2.0, (u_hi - u_lo) / 2.0
    ur = ur + _EPS * np.abs(uc)  # the midpoint's rounding
    mid = xc @ A.T + uc @ B.T
    rad = np.abs(A) @ (grid.h / 2.0) + ur @ np.abs(B).T + np.abs(loop.B_w) @ loop.w_bar + loop.r_bar
    k = A.shape[1] + B.shape[1] + loop.B_w.shape[1] + 4  # the terms of the longest sum, and the last roundings
    err = gamma(k) * (np.abs(xc) @ np.abs(A).T + np.abs(uc) @ np.abs(B).T + rad) + _TINY
    lo, hi = mid - rad - err, mid + rad + err
    if (
        not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)))
        or max(_steps_away(lo, grid.h), _steps_away(hi, grid.h)) > 2.0**50
    ):
        return None
    return grid.index(lo), grid.index(hi)


def _spacing(h: Vector) -> str:
    return " x ".join(f"{v:.3g}" for v in h)


def _steps_away(v: np.ndarray, h: Vector) -> float:
    """How many spacings h from 0 the farthest of the points v (F, n) lies."""
    return float(np.max(np.abs(v) / h)) if v.size else 0.0


def _tile_spacing(loop: _Loop, h: Vector) -> Vector:
    """Tiles about a cell's measurement width, or a TILE_SHARE of the measurement box where the
    attack makes it wide (the window then spans many tiles, and its ends cost one tile each)."""
    cell = np.abs(loop.C) @ h
    box = cell + 2.0 * np.abs(loop.D_w) @ loop.w_bar
    return _pow2_at_most(np.maximum(cell, box * TILE_SHARE) + _TINY)


def _deviation_loop(problem: Problem, setup: Setup) -> _Loop:
    plant, eq = problem.plant, setup.equilibrium
    w_bar = np.asarray(problem.w_bar, dtype=np.float64) * (1.0 + 4.0 * _EPS)
    return _Loop(plant.A, plant.B, plant.C, plant.D_w, plant.B_w, w_bar, np.asarray(eq.r_bound, dtype=np.float64))


def _in_boxes(k_lo: np.ndarray, k_hi: np.ndarray) -> np.ndarray:
    """(T, n): every index in the boxes [k_lo, k_hi] (each (F, n)), box after box."""
    counts = (k_hi - k_lo + 1).astype(np.int64)
    per_box = counts.prod(axis=1)
    box = np.repeat(np.arange(k_lo.shape[0]), per_box)
    r = np.arange(per_box.sum()) - np.repeat(np.cumsum(per_box) - per_box, per_box)
    out = np.empty((r.size, k_lo.shape[1]), dtype=np.int64)
    for i in range(k_lo.shape[1] - 1, -1, -1):  # mixed radix, the last state fastest
        c = counts[box, i]
        out[:, i] = k_lo[box, i] + r % c
        r = r // c
    return out


@dataclass
class _Context:
    problem: Problem
    setup: Setup
    loop: _Loop
    windows: _Windows


def _initial_cells(setup: Setup, grid: _Grid) -> np.ndarray | None:
    """Grid-relative indices (F, n) of the cells that meet the initial set (the cell of xi = 0
    without one), None where it does not fit the grid."""
    n = grid.h.size
    if setup.x0_dev is None:
        lo = hi = np.zeros(n, dtype=np.int64)
    else:
        c, r = (np.asarray(v, dtype=np.float64) for v in setup.x0_dev)
        pad = 4.0 * _EPS * (np.abs(c) + r) + _TINY
        lo, hi = grid.index((c - r - pad)[None])[0], grid.index((c + r + pad)[None])[0]
    lo, hi = lo - grid.first, hi - grid.first
    if np.any(lo < 0) or np.any(hi >= np.array(grid.shape)):
        return None
    return _in_boxes(lo[None], hi[None])


class _Hull:
    """Running bounds over the cells handled so far: state index, measurement, control and the
    combination rows, each side rounded outward where it was formed."""

    def __init__(self, problem: Problem, setup: Setup, n: int, m: int):
        self.rows, self.u_rows = combination_rows(problem.limits.z, n, m)
        self.eq = setup.equilibrium
        self.k: Any = None  # (lo, hi) each, once a cell is added
        self.e: Any = None
        self.u: Any = None
        self.z: Any = None

    @staticmethod
    def _merge(old, lo, hi):
        lo, hi = lo.min(axis=0), hi.max(axis=0)
        return (lo, hi) if old is None else (np.minimum(old[0], lo), np.maximum(old[1], hi))

    def add(self, grid: _Grid, k: np.ndarray, e_lo, e_hi, u_lo, u_hi) -> None:
        self.k = self._merge(self.k, k, k)
        self.e = self._merge(self.e, e_lo, e_hi)
        self.u = self._merge(self.u, u_lo, u_hi)
        if self.rows.shape[0]:
            self.z = self._merge(self.z, *self._rows(grid, k, u_lo, u_hi))

    def _rows(self, grid: _Grid, k: np.ndarray, u_lo, u_hi):
        """row . x + u_row . u over each cell and its control range, outward."""
        rows, u_rows, eq = self.rows, self.u_rows, self.eq
        x_abs = k * grid.h + eq.x_star  # rounded: the error term below covers it
        uc, ur = (u_lo + u_hi) / 2.0, (u_hi - u_lo) / 2.0
        u_abs = uc + eq.u_star
        mid = x_abs @ rows.T + u_abs @ u_rows.T
        rad = np.abs(rows) @ (grid.h / 2.0) + ur @ np.abs(u_rows).T
        mag = np.abs(x_abs) @ np.abs(rows).T + np.abs(u_abs) @ np.abs(u_rows).T + rad
        err = gamma(rows.shape[1] + u_rows.shape[1] + 4) * (mag + np.abs(eq.x_star) @ np.abs(rows).T)
        err = err + 2.0 * _EPS * (np.abs(uc) + ur + np.abs(eq.u_star)) @ np.abs(u_rows).T + _TINY
        return mid - rad - err, mid + rad + err

    def sides(self, grid: _Grid) -> dict:
        """Absolute bounds {'x', 'y', 'u', 'z'}: (lo, hi) each, rounded outward."""
        eq = self.eq
        xi_lo, xi_hi = (self.k[0] - 0.5) * grid.h, (self.k[1] + 0.5) * grid.h  # exact

        def shifted(centre, lo, hi, err: Any = 0.0):
            pad = 2.0 * _EPS * (np.abs(centre) + np.maximum(np.abs(lo), np.abs(hi))) + err + _TINY
            return centre + lo - pad, centre + hi + pad

        z = self.z if self.z is not None else (np.zeros(0), np.zeros(0))
        return {
            "x": shifted(eq.x_star, xi_lo, xi_hi),
            "y": shifted(eq.y_star, self.e[0], self.e[1], eq.y_error),
            "u": shifted(eq.u_star, self.u[0], self.u[1]),
            "z": z,
        }


@dataclass
class _Closure:
    """The cells reached (`count`, their bounds in `hull`) and the sides of the grid the closure
    ran past (`leaves`: (state, side), side -1 below, +1 above). Closed under the loop only when
    `leaves` is empty; cut short (hull None) where it ran past a side without a limit."""

    count: int
    leaves: list[tuple[int, int]]
    hull: _Hull | None
    rounds: int = 0


def _newly_reached(reached: np.ndarray, shape: tuple[int, ...], k_lo, k_hi, per_box) -> np.ndarray:
    """Mark the cells of the boxes [k_lo, k_hi] in `reached` (flat) and return the flat indices
    of those not marked before, enumerating about BATCH indices at a time (no box is larger)."""
    csum = np.cumsum(per_box)
    cuts = np.unique(np.concatenate([[0], np.searchsorted(csum, np.arange(BATCH, csum[-1], BATCH)), [per_box.size]]))
    new = []
    for start, end in zip(cuts[:-1], cuts[1:]):
        hit = np.ravel_multi_index(tuple(_in_boxes(k_lo[start:end], k_hi[start:end]).T), shape)
        hit = np.unique(hit[~reached[hit]])
        reached[hit] = True
        new.append(hit)
    return np.concatenate(new)


def _close(ctx: _Context, grid: _Grid, limited: np.ndarray, max_cells: int) -> _Closure | str:
    """The forward closure of the initial cells on `grid`; a string where it cannot be formed.
    An image past a side of the grid that is a limit (`limited`, (2, n): below, above) is cut
    there and the closure goes on, to see what it reaches; past a free side it stops."""
    loop, shape = ctx.loop, np.array(grid.shape)
    frontier = _initial_cells(ctx.setup, grid)
    if frontier is None:
        return "the initial set does not fit the grid"
    reached = np.zeros(grid.size, dtype=bool)
    reached[np.ravel_multi_index(tuple(frontier.T), grid.shape)] = True
    hull = _Hull(ctx.problem, ctx.setup, grid.h.size, loop.B.shape[1])
    g = ctx.windows.tiles.g
    centre, radius = (2 * grid.first + shape - 1) / 2.0 * grid.h, shape / 2.0 * grid.h  # the grid's box
    e_lo, e_hi = _measurement_box(loop, centre[None], radius)
    cap = (np.floor(e_lo[0] / g).astype(np.int64), np.floor(e_hi[0] / g).astype(np.int64))
    count, rounds, past, work = frontier.shape[0], 0, set(), 0
    while frontier.shape[0]:
        rounds += 1
        found = []
        for s in range(0, frontier.shape[0], CHUNK):
            k = frontier[s : s + CHUNK] + grid.first
            xc = k * grid.h  # exact
            e_lo, e_hi = _measurement_box(loop, xc, grid.h / 2.0)
            finite = np.all(np.isfinite(e_lo)) and np.all(np.isfinite(e_hi))
            if not finite or max(_steps_away(e_lo, g), _steps_away(e_hi, g)) > 2.0**50:
                return "a measurement box overflows float64 (or lies past 2^50 tiles)"
            t_lo = np.floor(e_lo / g).astype(np.int64)  # the tile [t g, (t + 1) g] holding e_lo
            span = np.floor(e_hi / g).astype(np.int64) - t_lo + 1
            got = ctx.windows.lookup(t_lo, span, cap)
            if got is None:
                return f"the measurement boxes need more than {MAX_TILES} tiles"
            u_lo, u_hi = got
            hull.add(grid, k, e_lo, e_hi, u_lo, u_hi)
            got = _images(loop, grid, xc, u_lo, u_hi)
            if got is None:
                return "a cell's image overflows float64 (or lies past 2^50 cells)"
            k_lo, k_hi = got[0] - grid.first, got[1] - grid.first
            for side, out in ((0, k_lo < 0), (1, k_hi >= shape)):
                for i in np.flatnonzero(out.any(axis=0)):
                    if not limited[side, i]:
                        return _Closure(count, [(int(i), 2 * side - 1)], None, rounds)
                    past.add((int(i), 2 * side - 1))
            k_lo, k_hi = np.clip(k_lo, 0, shape - 1), np.clip(k_hi, 0, shape - 1)
            per_box = (k_hi - k_lo + 1).astype(np.int64).prod(axis=1)
            work += int(per_box.sum())
            if work > MAX_WORK or per_box.max() > BATCH:
                return f"the images meet more than {min(work, MAX_WORK)} cells"
            hit = _newly_reached(reached, grid.shape, k_lo, k_hi, per_box)
            found.append(hit)
            count += hit.size
            if count > max_cells:
                return f"the closure reaches more than {max_cells} cells"
        flat = np.concatenate(found)
        frontier = np.stack(np.unravel_index(flat, grid.shape), axis=1).astype(np.int64)
        report(f"cells of spacing {_spacing(grid.h)}: {count} reached, {frontier.shape[0]} new", often=True)
    return _Closure(count, sorted(past), hull, rounds)


def _extent(problem: Problem, setup: Setup, loop: _Loop) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The first domain of the deviations, (lo, hi) per state, and which sides are limits
    (lo_fixed, hi_fixed): a limit's side where there is one, else a guess from the loop linearised
    at x* (four times its reachable size; widened where the closure runs past it)."""
    eq, lim = setup.equilibrium, problem.limits
    lo_lim, hi_lim = lim.lower("x") - eq.x_star, lim.upper("x") - eq.x_star
    guess = None
    resp = stable_response(problem.plant, setup.K_d)
    if resp is not None:
        plant = problem.plant
        xi_lin, _, _ = deviation_bounds(resp, loop.w_bar, np.zeros(plant.m), np.zeros(plant.nd), eq.r_bound, None)
        if np.all(np.isfinite(xi_lin)):
            guess = 4.0 * xi_lin
    if guess is None:
        guess = np.ones(problem.plant.n)
    if setup.x0_dev is not None:
        c, r = setup.x0_dev
        guess = np.maximum(guess, 2.0 * (np.abs(c) + r))
    finite_lo, finite_hi = np.isfinite(lo_lim), np.isfinite(hi_lim)
    scale = np.where(finite_lo & finite_hi, (hi_lim - lo_lim) / 2.0, guess)
    guess = np.where(guess > 0, guess, np.where(scale > 0, scale, 1.0))
    lo = np.where(finite_lo, lo_lim, -guess)
    hi = np.where(finite_hi, hi_lim, guess)
    return lo, hi, finite_lo, finite_hi


def _next_domain(grid: _Grid, hull: _Hull, outer_lo: Vector, outer_hi: Vector) -> tuple[Vector, Vector]:
    """The next (finer) grid spans what these cells reached, two of them wider on each side, and
    no more than `outer`: a finer closure lies close inside a coarser one (where it does not, the
    grid widens)."""
    reach_lo, reach_hi = (hull.k[0] - 2.5) * grid.h, (hull.k[1] + 2.5) * grid.h
    return np.maximum(reach_lo, outer_lo), np.minimum(reach_hi, outer_hi)


def _windows(pi_tilde, g: Vector) -> _Windows:
    """Fresh windows (their lengths are this closure's) over one policy's tiles, which are kept
    between the closures of a refinement and the levels of a bisection (they do not depend on
    the level)."""
    key = id(pi_tilde)
    hit = _TILES.get(key)
    if hit is None or hit[0] is not pi_tilde or not np.array_equal(hit[1].g, g):
        _TILES.clear()  # one policy and spacing at a time: the tiles are large
        hit = (pi_tilde, _Tiles(pi_tilde, g))
        _TILES[key] = hit
    return _Windows(hit[1])


_TILES: dict[int, tuple[object, _Tiles]] = {}


@np.errstate(over="ignore", invalid="ignore")
def cells_certificate(problem: Problem, *, setup: Setup | None = None, max_cells: int = MAX_CELLS) -> Certificate:
    """Certify with the forward closure of the initial cells on a grid of the state deviations,
    refined while the closure passes a limit and reaches at most `max_cells` cells."""
    setup = setup or prepare(problem)
    result = answers("cells", problem, setup.equilibrium, K=None, rho=None)
    plant = problem.plant
    if unstable_at_equilibrium(setup) or not np.all(np.isfinite(setup.K_d)):
        return result(INCONCLUSIVE, no_stabilising_k(setup), 0)
    with np.errstate(over="ignore"):
        if not np.all(np.isfinite(np.abs(plant.A) @ np.abs(plant.A))):
            return result(INCONCLUSIVE, "the plant's A overflows float64 in a product (|A| |A| is not finite)", 0)
    if plant.n > MAX_STATES:
        return result(INCONCLUSIVE, f"{plant.n} states, more than the {MAX_STATES} a grid of cells covers", 0)
    if plant.p > MAX_STATES:
        why = f"{plant.p} measurements, more than the {MAX_STATES} the tiles cover"
        return result(INCONCLUSIVE, why, 0)
    if plant.has_uncertainty:
        why = "cells does not yet support an uncertainty block (Gamma); use alg1, support or tight"
        return result(INCONCLUSIVE, why, 0)
    loop = _deviation_loop(problem, setup)
    if not all(np.all(np.isfinite(v)) for v in (loop.A, loop.B, loop.w_bar, loop.r_bar, setup.equilibrium.x_star)):
        return result(INCONCLUSIVE, "bound not finite", 0)
    lo, hi, fixed_lo, fixed_hi = _extent(problem, setup, loop)
    width = hi - lo
    lo, hi = np.where(fixed_lo, lo - PAST * width, lo), np.where(fixed_hi, hi + PAST * width, hi)
    outer_lo, outer_hi = np.where(fixed_lo, lo, -np.inf), np.where(fixed_hi, hi, np.inf)
    limited = np.stack([fixed_lo, fixed_hi])
    h = _pow2_at_most((hi - lo) / FIRST)
    rounds, last, reached, widened, violated = 0, "no grid fits the cell budget", 1, False, False
    base = (lo.copy(), hi.copy())
    while True:
        first = np.floor(lo / h + 0.5).astype(np.int64) - 1
        shape = tuple(int(v) for v in np.floor(hi / h + 0.5).astype(np.int64) + 1 - first + 1)
        if math.prod(shape) > MAX_GRID or reached * 2**plant.n > 2 * max_cells:
            return result(NOT_CERTIFIED if violated else INCONCLUSIVE, last, rounds)
        grid = _Grid(h, first, shape)
        ctx = _Context(problem, setup, loop, _windows(setup.pi_tilde, _tile_spacing(loop, h)))
        cl = _close(ctx, grid, limited, max_cells)
        if isinstance(cl, str):
            status = NOT_CERTIFIED if violated else INCONCLUSIVE
            return result(status, f"{last}; on a finer grid {cl}" if rounds else cl, rounds)
        rounds += cl.rounds
        if cl.hull is None:
            # Past a side without a limit: widen that side (by its width) and close again; where
            # that did not hold it, a finer grid on the extent before (a coarse closure can run
            # away where a finer one stays).
            if widened:
                (lo, hi), h, widened = base, h / 2.0, False
                continue
            base, widened = (lo.copy(), hi.copy()), True
            for i, side in cl.leaves:
                if side < 0:
                    lo[i] = lo[i] - (hi[i] - lo[i])
                else:
                    hi[i] = hi[i] + (hi[i] - lo[i])
            i = cl.leaves[0][0]
            last, violated = f"x[{i}] runs past every grid tried (the cells of spacing {grid.h[i]:.3g})", False
            continue
        reached, widened = cl.count, False
        if cl.leaves:
            i = cl.leaves[0][0]
            last = f"x[{i}] bound exceeds its limit (cells of spacing {grid.h[i]:.3g} reach far past it)"
            violated = True
        else:
            sides = cl.hull.sides(grid)
            x_bar, y_bar, u_bar = (np.maximum(np.abs(sides[v][0]), np.abs(sides[v][1])) for v in ("x", "y", "u"))
            bars = {"x_bar": x_bar, "y_bar": y_bar, "u_bar": u_bar, "sides": sides}
            violation = first_violation(problem.limits, x_bar, y_bar, u_bar, sides)
            if violation is None:
                extras = {"cells": cl.count, "spacing": [float(v) for v in grid.h]}
                why = f"{cl.count} cells closed under the loop"
                return result(CERTIFIED, why, rounds, extras=extras, **bars)
            last, violated = violation, True
        lo, hi = _next_domain(grid, cl.hull, outer_lo, outer_hi)
        h = h / 2.0
