"""Iterative attacks: ascend the peak of the target from given start sequences, all at once.

Both optimisers run several chains side by side: one batched simulation and one batched
gradient per iteration, whatever the number of chains (a step of the loop costs about the same
for one sequence or for dozens, since the time loop is what takes the time).

    adjoint iteration  re-linearise along a chain's trajectory, take the sign of the new impulse
                       response (w_inf sign(gradient)), repeat while the peak grows;
    pgd                projected sign-gradient ascent with a linearly decaying step, keeping the
                       best iterate; every start runs two chains, one ascending z at its current
                       peak, the other at the designed time T (the peak's gradient alone stalls
                       when the network's nonlinearity moves the peak early: measured on a
                       saturating loop, 3.9 against 7.8).

w_bar (q,) bounds each channel, |w_j[t]| <= w_bar_j. With an initial set (box), the start x[0]
moves too: to the vertex its gradient points at (adjoint iteration), or by projected ascent
inside the box (pgd).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from nncert_cli.attacks.candidates import Scored
from nncert_cli.attacks.loop_gradient import LoopGradient
from nncert_cli.loop.simulate import Trajectory

# evaluate(names, w (N, T+1, q), x0 (N, n) or None) -> Scored;
# gradient(scored, t_star, sign) -> LoopGradient (d / d w (N, T+1, q), d / d x[0] (N, n))
Evaluate = Callable[[list[str], np.ndarray, np.ndarray | None], Scored]
Gradient = Callable[[Scored, np.ndarray, np.ndarray], LoopGradient]
Box = tuple[np.ndarray, np.ndarray]  # (centre, r): the initial set the start may move in


def objective(scored: Scored, T: int, at_final: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(t*, s) per candidate: ascend s z[t*], t* the peak of |z| (or the designed time T)."""
    t = scored.t_peak.copy()
    if at_final is not None:
        t[at_final] = T
    z = scored.z[np.arange(t.size), t]
    if scored.side:  # a target pushed one way: ascend side * z wherever it peaks
        return t, np.full(t.size, float(scored.side))
    return t, np.where(z >= 0, 1.0, -1.0)


def adjoint_iteration(
    evaluate: Evaluate, gradient: Gradient, starts: Scored, w_bar: np.ndarray, steps: int, box: Box | None = None
) -> Scored:
    """Each start's chain: w <- w_bar sign(d z[t*] / d w) while that raises its peak. Returns the
    chains' final (best) sequences, in the order of `starts`."""
    best = starts
    active = np.ones(len(starts.names), dtype=bool)
    T = starts.w.shape[1] - 1
    for k in range(steps):
        idx = np.nonzero(active)[0]
        if idx.size == 0:
            break
        cur = best.pick(idx)
        g = gradient(cur, *objective(cur, T))
        w_new = np.where(g.w != 0, w_bar * np.sign(g.w), cur.w)
        changed = ~np.all(w_new.reshape(idx.size, -1) == cur.w.reshape(idx.size, -1), axis=1)
        x0_new = None
        if box is not None:  # the start goes to the vertex its gradient points at
            centre, r = box
            x0_new = np.where(g.x0 != 0, centre + r * np.sign(g.x0), cur.x0)
            changed |= ~np.all(x0_new == cur.x0, axis=1)
            x0_new = x0_new[changed]
        active[idx[~changed]] = False
        idx, w_new = idx[changed], w_new[changed]
        if idx.size == 0:
            break
        cand = evaluate([f"adjoint:{k + 1}"] * idx.size, w_new, x0_new)
        better = cand.score > best.score[idx]
        active[idx[~better]] = False
        if np.any(better):
            best = _replace(best, idx[better], cand.pick(np.nonzero(better)[0]))
    return best


def pgd(
    evaluate: Evaluate,
    gradient: Gradient,
    starts: Scored,
    w_bar: np.ndarray,
    steps: int,
    step0: float,
    scales: tuple[float, ...] = (1.0,),
    patience: int = 0,
    box: Box | None = None,
) -> Scored:
    """Projected sign-gradient ascent from every start (two chains each); the best iterate seen
    by each start's chains, in the order of `starts` (never below the start itself).

    Step k is step0 w_bar (1 - k / steps) times each of `scales`, all tried in the same batch;
    each chain moves to the strongest of its tries (one scale: plain pgd). patience > 0 stops
    once that many steps in a row raised no start's best (0: run every step)."""
    S, R = len(starts.names), len(scales)
    best = starts
    at_final = np.tile([False, True], S)
    current = starts.pick(np.repeat(np.arange(S), 2))
    T = starts.w.shape[1] - 1
    factors = np.asarray(scales, dtype=np.float64)
    live = np.isfinite(current.score)
    stale = 0
    for k in range(steps):
        idx = np.nonzero(live)[0]
        if idx.size == 0:
            break
        decay = 1.0 - k / steps
        cur = current.pick(idx)
        g = gradient(cur, *objective(cur, T, at_final[idx]))
        size = (step0 * decay * factors)[None, :, None, None]
        tries = np.clip(cur.w[:, None] + size * w_bar * np.sign(g.w)[:, None], -w_bar, w_bar)
        x0_tries = None
        same = np.all((tries == cur.w[:, None]).reshape(idx.size, -1), axis=1)
        if box is not None:  # projected ascent on the start too, inside the initial set
            centre, r = box
            moved_x0 = cur.x0[:, None] + (step0 * decay * factors)[None, :, None] * r * np.sign(g.x0)[:, None]
            x0_tries = np.clip(moved_x0, centre - r, centre + r)
            same &= np.all((x0_tries == cur.x0[:, None]).reshape(idx.size, -1), axis=1)
        if np.any(same):
            # A chain none of whose tries moves it sits where every later step leaves it too
            # (the same sequence has the same gradient, and any step size clips back): done.
            live[idx[same]] = False
            keep = np.nonzero(~same)[0]
            idx, cur, tries = idx[keep], cur.pick(keep), tries[keep]
            x0_tries = None if x0_tries is None else x0_tries[keep]
            if idx.size == 0:
                break
        if x0_tries is not None:
            x0_tries = x0_tries.reshape(-1, cur.x0.shape[1])
        tried = evaluate(["pgd"] * idx.size * R, tries.reshape(-1, *cur.w.shape[1:]), x0_tries)
        pick = np.arange(idx.size) * R + tried.score.reshape(idx.size, R).argmax(axis=1)
        moved = tried.pick(pick)
        current = _replace(current, idx, moved)
        # Each start's better chain (the peak chain on a tie) against the start's best so far.
        by_chain = np.full(2 * S, -np.inf)
        by_chain[idx] = moved.score
        pair = by_chain.reshape(S, 2)
        chain = 2 * np.arange(S) + pair.argmax(axis=1)
        improved = np.nonzero(pair.max(axis=1) > best.score)[0]
        if improved.size:
            best = _replace(best, improved, moved.pick(np.searchsorted(idx, chain[improved])))
            stale = 0
        else:
            stale += 1
            if patience and stale >= patience:
                break
        # A chain whose loop diverged (score inf) has reached the strongest attack there is.
        live &= np.isfinite(current.score)
    return best


def _replace(batch: Scored, idx: np.ndarray, new: Scored) -> Scored:
    """`batch` with the candidates at idx replaced by those of `new` (same order)."""
    w, score, t_peak, z = batch.w.copy(), batch.score.copy(), batch.t_peak.copy(), batch.z.copy()
    x, y, u = batch.traj.x.copy(), batch.traj.y.copy(), batch.traj.u.copy()
    names = list(batch.names)
    for j, i in enumerate(idx):
        names[i] = new.names[j]
    w[idx], score[idx], t_peak[idx], z[idx] = new.w, new.score, new.t_peak, new.z
    x[idx], y[idx], u[idx] = new.traj.x, new.traj.y, new.traj.u
    return Scored(tuple(names), w, Trajectory(x, y, u), score, t_peak, z)
