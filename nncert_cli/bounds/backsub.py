"""CROWN's back-substitution (bounds.py): one layer's output bounded through the activation
relaxations of the layers below it down to the input set, for a batch of input sets at once.

Layout. The upper bound's coefficients lam_U and the negated lower bound's -lam_L travel stacked
as lam (B, 2R, n): both then take a line's upper relaxation where positive and its lower one
where negative, so one rule serves both (negation is exact in floats). With slopes a_L, a_U and
intercepts c_L, c_U of the relaxation over a layer's pre-activation bounds, and

    a_m = (a_U + a_L) / 2,  a_h = (a_U - a_L) / 2   (c_m, c_h alike),

the relaxed coefficients are lam a_L + max(lam, 0)(a_U - a_L) = lam a_m + |lam| a_h, and the
constant gains lam c_m + |lam| c_h. a_h and c_h vanish where the two lines coincide (a stable
relu neuron), and those columns drop out of the |lam| products.

Products. The first step starts from the box-independent stack [W; -W] of the layer's own
weights, so its relaxed coefficients are never formed: [W; -W] a_m [W' | b' | c_m] and
[|W|; |W|] a_h [W' | b' | c_h] are two products of W and |W| with per-box row-scaled copies of the
layer below, [W' | b'] (one product for the whole batch; the bias and intercept ride as the last
column). Later steps, whose coefficients differ per box, relax elementwise and then multiply,
except onto a narrow layer (fewer than _SCALED_BELOW inputs), where scaling the small [W' | b']
per box costs less than the elementwise passes.

Work arrays. A fresh large numpy array costs a page fault per 4 KiB on first touch (on the
machines measured, more than the arithmetic done on it), and every operation without out= makes
one. The passes therefore write into a few named arrays kept between calls, one set per thread
(_Scratch), and work on blocks of boxes and rows sized so that no array exceeds _BLOCK_BYTES;
release_scratch() frees them.

Every result is the same float64 CROWN bound as the plain elementwise form, up to the rounding of
sums taken in another order (tests/test_crown_batched.py).
"""

from __future__ import annotations

import math
import threading
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np

_BLOCK_BYTES = 4 * 2**20  # the largest work array of one block (the budget that sizes blocks)
# Onto a layer with fewer inputs q than this, a step multiplies by per-box scaled copies of it
# (about q extra multiply-adds per coefficient) instead of relaxing elementwise first (four
# passes over (B, 2R, n), each costing about a dozen multiply-adds). Around q = 50 to 100 the two
# forms measured the same within this machine's noise (benchmarks/bench_crown.py's networks).
_SCALED_BELOW = 96


class _Scratch(threading.local):
    """Named work arrays reused between calls, one set per thread (module doc)."""

    def __init__(self):
        self.buffers: dict[str, np.ndarray] = {}
        self.depth = 0

    def take(self, slot: str, shape: tuple[int, ...]) -> np.ndarray:
        """An uninitialised array of `shape` in work array `slot` (valid until `slot` is taken again)."""
        size = math.prod(shape)
        if self.depth > 1:  # a nested call (e.g. a support function that runs CROWN): no sharing
            return np.empty(shape)
        buf = self.buffers.get(slot)
        if buf is None or buf.size < size:
            buf = np.empty(size)
            self.buffers[slot] = buf
        return buf[:size].reshape(shape)


_SCRATCH = _Scratch()


@contextmanager
def holding_scratch():
    """Marks a top-level CROWN call: a call nested inside it allocates its own arrays."""
    _SCRATCH.depth += 1
    try:
        yield
    finally:
        _SCRATCH.depth -= 1


def release_scratch() -> None:
    """Free this thread's work arrays (they are otherwise kept for the next call)."""
    _SCRATCH.buffers.clear()


def absolute(W: np.ndarray, slot: str = "absW") -> np.ndarray:
    """|W| in work array `slot`."""
    return np.abs(W, out=_SCRATCH.take(slot, W.shape))


def back_substitute(net, depth: int, relax: list, inputs, rows: np.ndarray | None = None, absW=None, keep=False):
    """Bounds of layer `depth` - 1's output (before any activation; only `rows` of it if given)
    over `inputs` (a BoxSet or a SupportSet of bounds.py), through relax[0 .. depth - 2].

    absW: |W| of that layer (all its rows), if at hand. Returns (lower, upper), each (B, R); with
    keep, (K_L, b_L, K_U, b_U, lower, upper), the linear bounds K y + b as well.
    """
    W, b = net.layers[depth - 1]
    if rows is not None:
        W, b = np.take(W, rows, axis=0, out=_SCRATCH.take("Wrows", (rows.size, W.shape[1]))), b[rows]
        if absW is not None:
            absW = np.take(absW, rows, axis=0, out=_SCRATCH.take("absWr", W.shape))
    R, n = W.shape
    B = inputs.batch
    p = net.layers[0][0].shape[1]
    budget = _BLOCK_BYTES // 8
    q = net.layers[depth - 2][0].shape[1] if depth >= 2 else p
    closed = depth >= 2 and q < 5 * R  # the first step's per-box copies of [W' | b'] pay off
    # the per-box scaled copies: built once per block of boxes, shared by its blocks of rows
    copied = ([depth - 2] if closed else []) + [
        k for k in range(depth - 2) if net.layers[k][0].shape[1] < _SCALED_BELOW
    ]
    per_box = max([1] + [net.layers[k][0].shape[0] * (net.layers[k][0].shape[1] + 1) for k in copied])
    box_block = max(1, min(B, budget // per_box))
    # the coefficient arrays of one block: (boxes, 2 rows, width) for the widths below the first step
    widest = max([p] + [layer[0].shape[0] for layer in net.layers[: max(depth - 2, 0)]])
    row_block = max(1, min(R, budget // (box_block * 2 * (widest + 1))))
    row_block = -(-R // -(-R // row_block))  # even blocks
    lower, upper = np.empty((B, R)), np.empty((B, R))
    if keep:
        K_L, K_U, b_L, b_U = np.empty((B, R, p)), np.empty((B, R, p)), np.empty((B, R)), np.empty((B, R))
    for b0 in range(0, B, box_block):
        bs = slice(b0, min(B, b0 + box_block))
        box_relax = relax[: depth - 1] if box_block == B else [rl.boxes(bs) for rl in relax[: depth - 1]]
        copies = {k: _copies(k, box_relax[k], net.layers[k]) for k in copied}
        for r0 in range(0, R, row_block):
            rs = slice(r0, min(R, r0 + row_block))
            Wr = W[rs]
            absWr = np.abs(Wr, out=_SCRATCH.take("absWb", Wr.shape)) if absW is None else absW[rs]
            lam, const = _pass(net, depth, Wr, absWr, b[rs], box_relax, copies, bs.stop - bs.start, closed)
            value = _maximum(inputs, lam, bs) + const
            r = rs.stop - rs.start
            upper[bs, rs], lower[bs, rs] = value[:, :r], -value[:, r:]
            if keep:
                K_U[bs, rs], b_U[bs, rs] = lam[:, :r], const[:, :r]
                np.negative(lam[:, r:], out=K_L[bs, rs])
                b_L[bs, rs] = -const[:, r:]
    if keep:
        return K_L, b_L, K_U, b_U, lower, upper
    return lower, upper


def _copies(k: int, rl: Relaxation, layer) -> tuple[np.ndarray, np.ndarray | None]:
    """(S_m, S_h): per box, a_m [W | b | c_m] and a_h [W_h | b_h | c_h] of layer k, each
    (rows, boxes, q + 1); S_h is None where no neuron's lines differ."""
    W, b = layer
    S_m = _scaled(f"Sm{k}", rl.a_m, W, b, rl.c_m)
    S_h = _scaled(f"Sh{k}", rl.a_h, rl.W_h, rl.b_h, rl.c_h) if rl.W_h.shape[0] else None
    return S_m, S_h


def _maximum(inputs, lam: np.ndarray, bs: slice) -> np.ndarray:
    """max over the input set of lam y, for each row of lam (Bc, r, p): boxes bs of a BoxSet, or
    the one set of a SupportSet (through its support function)."""
    if not hasattr(inputs, "radius"):
        return inputs.center_term(lam) + inputs.radius_term(np.ascontiguousarray(lam))
    center, radius = inputs.center[bs], inputs.radius[bs]
    mag = np.abs(lam, out=_SCRATCH.take("A", lam.shape))
    return (lam @ center[:, :, None])[:, :, 0] + (mag @ radius[:, :, None])[:, :, 0]


def _bmm(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> np.ndarray:
    """a[i] @ b[i] into out[i] for each box i: one BLAS product per box where they are large
    (numpy's stacked matmul is up to 2x slower there), numpy's stacked loop where they are tiny."""
    if a.shape[1] * a.shape[2] * b.shape[2] < 32768:
        return np.matmul(a, b, out=out)
    for i in range(a.shape[0]):
        np.matmul(a[i], b[i], out=out[i])
    return out


@dataclass(frozen=True)
class Relaxation:
    """One layer's relaxation as the steps use it (module doc), each array (B, n): a_m, c_m over
    all neurons; a_h, c_h only at `cols`, the neurons where some box's two lines differ (None:
    all), with the rows W_h, b_h of the layer [W | b] that the relaxed activations feed."""

    a_m: np.ndarray
    c_m: np.ndarray
    a_h: np.ndarray
    c_h: np.ndarray
    cols: np.ndarray | None
    W_h: np.ndarray
    b_h: np.ndarray

    def boxes(self, bs: slice) -> Relaxation:
        return replace(self, a_m=self.a_m[bs], c_m=self.c_m[bs], a_h=self.a_h[bs], c_h=self.c_h[bs])


def prepare(relaxation, layer) -> Relaxation:
    """A Relaxation from activations.relaxation's (a_L, c_L, a_U, c_U) over the pre-activations
    of `layer` (W, b), the layer a back-substitution step multiplies by after relaxing."""
    a_lo, c_lo, a_up, c_up = relaxation
    a_h, c_h = 0.5 * a_up - 0.5 * a_lo, 0.5 * c_up - 0.5 * c_lo
    W, b = layer
    mask = np.any((a_h != 0.0) | (c_h != 0.0), axis=0)
    cols = None if mask.all() else np.flatnonzero(mask)
    if cols is not None:
        a_h, c_h, W, b = a_h[:, cols], c_h[:, cols], W[cols], b[cols]
    return Relaxation(0.5 * a_up + 0.5 * a_lo, 0.5 * c_up + 0.5 * c_lo, a_h, c_h, cols, W, b)


def _scaled(slot: str, scale: np.ndarray, W: np.ndarray, b: np.ndarray, extra: np.ndarray) -> np.ndarray:
    """(n, Bc, q + 1) in work array `slot`: per box, diag(scale) [W | b] plus `extra` (Bc, n) in
    the last column. W (n, q), b (n,), scale (Bc, n)."""
    n, q = W.shape
    out = _SCRATCH.take(slot, (n, scale.shape[0], q + 1))
    np.multiply(scale.T[:, :, None], W[:, None, :], out=out[:, :, :q])
    np.multiply(scale.T, b[:, None], out=out[:, :, q])
    out[:, :, q] += extra.T
    return out


def _pass(net, depth: int, W, absW, b, relax: list, copies: dict, Bc: int, closed: bool):
    """One block of Bc boxes: coefficients (Bc, 2r, p) (a work array) and constants (Bc, 2r) of
    the stacked [upper; -lower] bounds of W h + b, h the activations after layer depth - 2."""
    r = W.shape[0]
    if depth == 1:
        lam = np.broadcast_to(np.vstack([W, -W]), (Bc, 2 * r, W.shape[1]))
        return lam, np.broadcast_to(np.concatenate([b, -b]), (Bc, 2 * r)).copy()
    layer = net.layers[depth - 2]
    if closed:
        lam, const = _first_closed(W, absW, b, relax[depth - 2], copies[depth - 2])
    else:
        lam, const = _first_dense(W, absW, b, relax[depth - 2], layer)
    slot = "L0"  # where lam is; each step writes the other one
    for k in range(depth - 3, -1, -1):
        slot = "L1" if slot == "L0" else "L0"
        lam, const = _step(lam, const, relax[k], net.layers[k], copies.get(k), slot)
    return lam, const


def _first_closed(W, absW, b, rl: Relaxation, copies):
    """The first step by products of W and |W| with scaled copies of the layer below (module doc)."""
    S_m, S_h = copies
    r, n = W.shape
    _, Bc, q1 = S_m.shape
    q = q1 - 1
    P = np.matmul(W, S_m.reshape(n, -1), out=_SCRATCH.take("P", (r, Bc * q1)))
    out = _SCRATCH.take("L0", (2 * r, Bc, q1))
    top, bottom = out[:r].reshape(r, -1), out[r:].reshape(r, -1)
    if S_h is not None:
        S = S_h
        cols = rl.cols
        A = absW if cols is None else np.take(absW, cols, axis=1, out=_SCRATCH.take("G", (r, cols.size)))
        Q = np.matmul(A, S.reshape(S.shape[0], -1), out=_SCRATCH.take("Q", (r, Bc * q1)))
        np.add(Q, P, out=top)
        np.subtract(Q, P, out=bottom)
    else:
        top[...] = P
        np.negative(P, out=bottom)
    const = np.concatenate([b, -b])[None, :] + out[:, :, q].T
    return out.transpose(1, 0, 2)[:, :, :q], const


def _first_dense(W, absW, b, rl: Relaxation, layer):
    """The first step by forming the relaxed coefficients, for a wide layer below and few rows."""
    r, n = W.shape
    Bc = rl.a_m.shape[0]
    lam = _SCRATCH.take("N", (Bc, 2 * r, n))
    top, bottom = lam[:, :r], lam[:, r:]
    np.multiply(W, rl.a_m[:, None, :], out=top)
    np.negative(top, out=bottom)
    Wc = W @ rl.c_m.T  # (r, Bc)
    Ac = np.zeros_like(Wc)
    if rl.W_h.shape[0]:
        A = absW if rl.cols is None else absW[:, rl.cols]
        mag = np.multiply(A, rl.a_h[:, None, :], out=_SCRATCH.take("A", (Bc, r, A.shape[1])))
        if rl.cols is None:
            top += mag
            bottom += mag
        else:
            top[:, :, rl.cols] += mag
            bottom[:, :, rl.cols] += mag
        Ac = A @ rl.c_h.T
    const = np.concatenate([b[:, None] + Wc + Ac, -b[:, None] - Wc + Ac]).T
    return _times_layer(lam, const, layer, "L0")


def _times_layer(lam, const, layer, slot):
    """lam (Bc, 2r, n) (contiguous) times the layer [W | b] below: one product for the batch."""
    W, b = layer
    Bc, r2, n = lam.shape
    flat = lam.reshape(Bc * r2, n)
    out = np.matmul(flat, W, out=_SCRATCH.take(slot, (Bc * r2, W.shape[1])))
    return out.reshape(Bc, r2, -1), const + (flat @ b).reshape(Bc, r2)


def _step(lam, const, rl: Relaxation, layer, copies, slot):
    """A later step, of box-dependent stacked coefficients lam (Bc, 2r, n), into work array `slot`
    (by the scaled copies of the layer below where given, else elementwise)."""
    Wb, bb = layer
    Bc, r2, n = lam.shape
    q = Wb.shape[1]
    cols, c = rl.cols, rl.W_h.shape[0]
    if copies is not None:
        S_m, S_h = copies
        out = _bmm(lam, S_m.transpose(1, 0, 2), _SCRATCH.take(slot, (Bc, r2, q + 1)))
        if S_h is not None:
            A = _SCRATCH.take("A", (Bc, r2, c))
            np.abs(lam if cols is None else np.take(lam, cols, axis=2, out=A), out=A)
            out += _bmm(A, S_h.transpose(1, 0, 2), _SCRATCH.take("Q", (Bc, r2, q + 1)))
        return out[:, :, :q], const + out[:, :, q]
    new = np.multiply(lam, rl.a_m[:, None, :], out=_SCRATCH.take("N", lam.shape))
    if np.any(rl.c_m):
        const = const + (lam @ rl.c_m[:, :, None])[:, :, 0]
    if c:
        A = _SCRATCH.take("A", (Bc, r2, c))
        np.abs(lam if cols is None else np.take(lam, cols, axis=2, out=A), out=A)
        if np.any(rl.c_h):
            const = const + (A @ rl.c_h[:, :, None])[:, :, 0]
        A *= rl.a_h[:, None, :]
        if cols is None:
            new += A
        else:
            new[:, :, cols] += A
    return _times_layer(new, const, layer, slot)
