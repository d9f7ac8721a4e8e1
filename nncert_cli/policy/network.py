"""The policy u = pi(y): an MLP with an optional saturation and quantisation of its output.

    v = W_L sigma_{L-1}(... sigma_1(W_1 y + b_1) ...) + b_L   (input map and output scale folded in)
    u = quantise(clip(v, lo, hi)) + offset

Each hidden layer has its own activation sigma_k (nncert_cli/activations.py: relu, tanh, sigmoid,
leaky_relu, identity). Saturation is written as two more ReLU layers, clip(v) = lo + relu(v - lo)
- relu(v - hi), so the bound propagation treats it exactly (docs/method.md). Quantisation is not
continuous: bounds widen by its rounding error, and Lipschitz methods refuse it. `offset` is zero
for a loaded policy; the equilibrium shift (docs/method.md, "The loop") sets it to -pi(y*).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import cast

import numpy as np

from nncert_cli.errors import PolicyError
from nncert_cli.policy.activations import RELU, Activation, parse_activation
from nncert_cli.policy.folds import Inexact, U
from nncert_cli.types import Matrix, Vector

__all__ = ["Layer", "Network", "Policy", "Quantiser", "make_policy"]

Layer = tuple[Matrix, Vector]  # (W, b) of one affine layer; an activation follows all but the last


def _check_coefficient_error(layers, coef) -> None:
    if coef is None:
        return
    if len(coef) != len(layers):
        raise PolicyError(f"coefficient errors for {len(coef)} layers, the network has {len(layers)}")
    for (W, _), (rel, bias) in zip(layers, coef):
        bias = np.asarray(bias)
        if not (0.0 <= rel < 0.01) or bias.shape != (W.shape[0],) or not np.all(bias >= 0):
            raise PolicyError("coefficient errors must be small nonnegative bounds, one bias bound per output")
        if not np.all(np.isfinite(bias)):
            raise PolicyError("coefficient errors must be finite")


@dataclass(frozen=True)
class Network:
    """Affine layers with activations[k] applied after layers[k], for every layer but the last.

    What bound propagation (bounds.py) takes: a Policy's continuous part is one (`Policy.network`).
    """

    layers: tuple[Layer, ...]
    activations: tuple[Activation, ...]
    # Per layer (rel, bias): how far the float64 coefficients may be from the exact network's
    # (policy_fold.py: a BatchNorm or a normalisation folded in); None: every layer is exact.
    coefficient_error: tuple[Inexact, ...] | None = None

    def __post_init__(self):
        if len(self.activations) != len(self.layers) - 1:
            raise PolicyError(
                f"a network of {len(self.layers)} layers needs {len(self.layers) - 1} hidden activations, "
                f"got {len(self.activations)}"
            )
        _check_coefficient_error(self.layers, self.coefficient_error)

    @property
    def n_in(self) -> int:
        return self.layers[0][0].shape[1]

    @property
    def n_out(self) -> int:
        return self.layers[-1][0].shape[0]

    def __call__(self, y: np.ndarray) -> np.ndarray:
        """The network's output at y (..., p), float64."""
        h = np.asarray(y, dtype=np.float64)
        for (W, b), act in zip(self.layers, self.activations):
            h = act(h @ W.T + b)
        W, b = self.layers[-1]
        return h @ W.T + b

    def float_error(self, magnitude: np.ndarray) -> np.ndarray:
        """A bound on the float64 rounding error of evaluating the network at inputs with
        |y| <= magnitude ((B, p) -> (B, m)).

        Affine layers: the standard model |fl(a.b) - a.b| <= n eps |a|.|b| (n + 2 roundings with
        the bias). An activation maps an error e on its input to lipschitz * e, plus its own
        evaluation error (activations.py: zero for relu and identity, an ulp of a z for
        leaky_relu, the libm allowance for tanh and sigmoid). `mag` bounds each computed value.

        With coefficient errors (rel, bias) the bound is on the distance to the exact network:
        |W_x h_x + b_x - W h| <= |W| |h_x - h| + rel |W| |h_x| + bias, one term more per layer;
        `mag` then bounds the exact network's values as well.
        """
        eps = np.finfo(np.float64).eps
        mag = np.atleast_2d(np.asarray(magnitude, dtype=np.float64))
        err = np.zeros_like(mag)
        coef = self.coefficient_error
        for k, (W, b) in enumerate(self.layers):
            absW = np.abs(W)
            exact = mag @ absW.T + np.abs(b)
            new = err @ absW.T + (W.shape[1] + 2) * eps * exact
            if coef is not None:
                rel, bias = coef[k]
                new = new + rel * (mag @ absW.T) + bias
            err = new
            mag = exact + err
            if k < len(self.activations):
                act = self.activations[k]
                own = act.eval_error(mag)
                err = act.lipschitz * err + own
                mag = act.magnitude(mag) + own
        return err

    def propagated(self, first: np.ndarray) -> np.ndarray:
        """How far the output can move (exact arithmetic) when every first-layer pre-activation
        moves by at most `first` (n1,): through |W_k| and each activation's Lipschitz constant."""
        err = np.asarray(first, dtype=np.float64)
        for k, (W, _) in enumerate(self.layers[1:]):
            err = np.abs(W) @ (self.activations[k].lipschitz * err)
        return err


@dataclass(frozen=True)
class Quantiser:
    """Output quantisation: uniform levels k*step with a rounding rule, or an explicit level list.

    rule: 'nearest' (ties to even), 'floor' or 'ceil' for uniform levels; explicit levels always
    round to the nearest level (values beyond the list go to its end levels).
    """

    step: float | None = None
    levels: tuple[float, ...] | None = None
    rule: str = "nearest"

    def apply(self, v: np.ndarray) -> np.ndarray:
        if self.levels is not None:
            lv = np.asarray(self.levels)
            idx = np.abs(v[..., None] - lv).argmin(axis=-1)
            return lv[idx]
        s = self.step
        if self.rule == "floor":
            return np.floor(v / s) * s
        if self.rule == "ceil":
            return np.ceil(v / s) * s
        return np.round(v / s) * s

    def apply_torch(self, v):
        import torch

        if self.levels is not None:
            lv = torch.tensor(self.levels, dtype=v.dtype)
            return lv[(v[..., None] - lv).abs().argmin(dim=-1)]
        s = self.step
        rounder = {"floor": torch.floor, "ceil": torch.ceil}.get(self.rule, torch.round)
        # Straight-through gradient: the rounding error is treated as a constant, so gradient
        # attacks still see the network underneath.
        return v + (rounder(v / s) * s - v).detach()

    @property
    def error_range(self) -> tuple[float, float]:
        """(lo, hi) with q(v) - v in [lo, hi] for every v inside the level range."""
        if self.levels is not None:
            gap = float(np.max(np.diff(np.sort(self.levels)))) if len(self.levels) > 1 else 0.0
            return (-gap / 2.0, gap / 2.0)
        s = float(cast(float, self.step))  # (uniform levels have a step)
        return {"floor": (-s, 0.0), "ceil": (0.0, s)}.get(self.rule, (-s / 2.0, s / 2.0))

    @property
    def level_range(self) -> tuple[float, float] | None:
        if self.levels is None:
            return None
        return (float(min(self.levels)), float(max(self.levels)))


@dataclass(frozen=True)
class Policy:
    """An MLP from measurement y (p) to control u (m), all float64.

    activations[k] follows layers[k] (one per hidden layer; none for a single affine layer).
    """

    layers: tuple[Layer, ...]
    activations: tuple[Activation, ...] = ()
    clip_lo: Vector | None = None
    clip_hi: Vector | None = None
    quantiser: Quantiser | None = None
    offset: Vector | None = field(default=None)
    # Per layer (rel, bias): Network.coefficient_error (a BatchNorm, a normalisation or a shift
    # folded in by float arithmetic); None: the layers are the exact network.
    coefficient_error: tuple[Inexact, ...] | None = None
    # A shifted policy (`shifted`) remembers what runs: the unshifted policy pi at y = y* + e,
    # a bound on |y*| (y* itself is C x* rounded), and a bound on how far its own first-layer
    # pre-activations are from pi's at y in exact arithmetic (the shift was rounded).
    origin: tuple[Policy, Vector, Vector] | None = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        Network(self.layers, self.activations, self.coefficient_error)  # one activation per hidden layer
        _ = self.clip_range  # raises PolicyError when the saturation misses the quantiser's levels

    @property
    def n_in(self) -> int:
        return self.layers[0][0].shape[1]

    @property
    def n_out(self) -> int:
        return self.layers[-1][0].shape[0]

    @property
    def is_lipschitz(self) -> bool:
        return self.quantiser is None

    @property
    def clip_range(self) -> tuple[Vector, Vector] | None:
        """The saturation actually applied, including the hull of an explicit level list."""
        lo, hi = self.clip_lo, self.clip_hi
        if self.quantiser is not None and self.quantiser.level_range is not None:
            qlo, qhi = self.quantiser.level_range
            lo = np.full(self.n_out, qlo) if lo is None else np.maximum(lo, qlo)
            hi = np.full(self.n_out, qhi) if hi is None else np.minimum(hi, qhi)
        if lo is None:
            return None
        hi = cast(Vector, hi)  # (clip_lo and clip_hi are set together)
        if np.any(lo > hi):
            raise PolicyError("policy.output: the clip range lies outside the quantisation levels")
        return lo, hi

    @cached_property
    def network(self) -> Network:
        """clip(v) + offset as one network: the continuous part of pi, what bounds.py propagates.

        The saturation becomes two ReLU layers (module doc), the offset joins the last bias.
        """
        layers = list(self.layers)
        activations = list(self.activations)
        coef = None if self.coefficient_error is None else list(self.coefficient_error)
        rng = self.clip_range
        if rng is not None:
            lo, hi = rng
            W, b = layers[-1]
            eye = np.eye(self.n_out)
            layers[-1] = (np.vstack([W, W]), np.concatenate([b - lo, b - hi]))
            layers.append((np.hstack([eye, -eye]), lo.copy()))
            activations.append(RELU)
            if coef is not None:  # b - lo and b - hi: one rounding each, on top of b's own error
                rel, bias = coef[-1]
                shifted = np.concatenate([bias, bias]) + 2.0 * U * np.abs(layers[-2][1])
                coef[-1] = (rel, shifted)
                coef.append((0.0, np.zeros(self.n_out)))
        if self.offset is not None:
            W, b = layers[-1]
            layers[-1] = (W, b + self.offset)
            if coef is not None:
                rel, bias = coef[-1]
                coef[-1] = (rel, bias + 2.0 * U * np.abs(layers[-1][1]))
        return Network(tuple(layers), tuple(activations), None if coef is None else tuple(coef))

    @property
    def relaxable_layers(self) -> tuple[Layer, ...]:
        """The affine layers of `network` (without their activations: use `network` to bound)."""
        return self.network.layers

    def _net(self, y: np.ndarray) -> np.ndarray:
        h = np.asarray(y, dtype=np.float64)
        *hidden, (W, b) = self.layers
        for (Wk, bk), act in zip(hidden, self.activations):
            h = act(h @ Wk.T + bk)
        return h @ W.T + b

    def _clipped(self, y: np.ndarray) -> np.ndarray:
        # The clip is evaluated exactly (np.clip), not through its ReLU form, whose rounding can
        # overshoot the range by an ulp of |v| and, under a quantiser, by a whole level.
        v = self._net(y)
        rng = self.clip_range
        return v if rng is None else np.clip(v, rng[0], rng[1])

    def continuous(self, y: np.ndarray) -> np.ndarray:
        """clip(v) + offset for y (..., p): pi without its quantisation."""
        v = self._clipped(y)
        return v if self.offset is None else v + self.offset

    def __call__(self, y: np.ndarray) -> np.ndarray:
        """u = pi(y) for y (..., p) -> (..., m): quantise(clip(v)) + offset."""
        if self.quantiser is None:
            return self.continuous(y)
        u = self.quantiser.apply(self._clipped(y))
        return u if self.offset is None else u + self.offset

    def jacobian(self, y: np.ndarray) -> np.ndarray:
        """d pi_c / dy at y (p,) -> (m, p), or at a batch (B, p) -> (B, m, p).

        At a kink of relu / leaky_relu the inactive side is taken (a saturated output has derivative 0 at v = lo, 1 at
        v = hi, as clip(v) = lo + relu(v - lo) - relu(v - hi) gives with that rule).
        """
        h = np.asarray(y, dtype=np.float64)
        batched = h.ndim == 2
        h = np.atleast_2d(h)
        J = np.broadcast_to(np.eye(self.n_in), (h.shape[0], self.n_in, self.n_in))
        *hidden, (W, b) = self.layers
        for (Wk, bk), act in zip(hidden, self.activations):
            z = h @ Wk.T + bk
            J = (act.derivative(z)[:, :, None] * Wk) @ J
            h = act(z)
        J = W @ J
        rng = self.clip_range
        if rng is not None:
            v = h @ W.T + b
            J = J * ((v > rng[0]) & (v <= rng[1]))[:, :, None]
        return J if batched else J[0]

    def shifted(self, y_star: Vector, y_error: Vector | None = None) -> Policy:
        """pi~(e) = pi(y* + e) - pi(y*): the policy seen by deviations around an equilibrium.

        y_error bounds |y - (y* + e)| elementwise, for a y* that is itself rounded (C x* in
        float). The first bias b1 + W1 y* is rounded too; both errors are carried in `origin`,
        so that float_error bounds the policy that runs, pi(y) at the true y.
        """
        (W1, b1), *rest = self.layers
        u_star = self(y_star)
        base = np.zeros(self.n_out) if self.offset is None else self.offset
        eps = np.finfo(np.float64).eps
        y_error = np.zeros(self.n_in) if y_error is None else np.asarray(y_error, dtype=np.float64)
        # Standard model for fl(b1 + fl(W1 y*)): n_in roundings of the product (taken twice over),
        # then one of the sum. A row whose products are all zero adds exactly 0: no error at all.
        b1_shifted = b1 + W1 @ y_star
        products = np.abs(W1) @ np.abs(y_star)
        shift = (W1.shape[1] + 2) * eps * products + np.where(products > 0, eps * np.abs(b1_shifted), 0.0)
        first = shift + np.abs(W1) @ y_error
        origin = (self, (np.abs(y_star) + y_error) * (1.0 + 4.0 * eps), first * (1.0 + 8.0 * eps))
        return replace(self, layers=((W1, b1_shifted), *rest), offset=base - u_star, origin=origin)

    @cached_property
    def _torch_parts(self):
        import torch

        layers = [(torch.from_numpy(W), torch.from_numpy(b)) for W, b in self.layers]
        rng = self.clip_range
        clip = None if rng is None else (torch.from_numpy(rng[0]), torch.from_numpy(rng[1]))
        off = None if self.offset is None else torch.from_numpy(self.offset)
        return layers, clip, off

    def torch_forward(self, y):
        """pi(y) on a float64 torch tensor (..., p), differentiable through the network."""
        layers, clip, off = self._torch_parts
        h = y
        *hidden, (W, b) = layers
        for (Wk, bk), act in zip(hidden, self.activations):
            h = act.torch(h @ Wk.T + bk)
        u = h @ W.T + b
        if clip is not None:
            u = u.clamp(clip[0], clip[1])
        if self.quantiser is not None:
            u = self.quantiser.apply_torch(u)
        return u if off is None else u + off

    def float_error(self, magnitude: np.ndarray) -> np.ndarray:
        """A bound on the float64 rounding error of evaluating pi's network at inputs with
        |y| <= magnitude ((B, p) -> (B, m)): Network.float_error of `network` (the clip adds no
        error: np.clip is exact).

        For a shifted policy, the distance from this network, in exact arithmetic at e, to the
        policy that runs, in float at y = y* + e: the unshifted policy's float error at
        |y| <= |y*| + y_error + magnitude, plus the shift's own error carried through the layers.
        """
        if self.origin is None:
            return self.network.float_error(magnitude)
        pi, y_reach, first = self.origin
        if first.size != self.network.layers[0][0].shape[0]:
            # One affine layer under a clip: the network's first layer is [W1; W1] (see
            # `network`), and both copies of a row move with W1's own row.
            first = np.concatenate([first, first])
        eps = np.finfo(np.float64).eps
        running = pi.float_error(y_reach + np.asarray(magnitude, dtype=np.float64))
        return running + self.network.propagated(first) * (1.0 + 8.0 * eps)


def make_policy(
    layers: list[Layer],
    *,
    activation: str | Activation | list[str | Activation] | tuple = "relu",
    input_offset: Vector | None = None,
    input_scale: Vector | None = None,
    output_scale: Vector | float | None = None,
    clip: tuple[Vector, Vector] | None = None,
    quantiser: Quantiser | None = None,
    coefficient_error: tuple[Inexact, ...] | list | None = None,
) -> Policy:
    """Fold the input map v_in = (y - input_offset) * input_scale and the output scale into the net.

    activation: one activation for every hidden layer, or a list with one per hidden layer (names
    as activations.parse_activation reads them, or Activation objects).
    coefficient_error: per layer (rel, bias), how far the layers may be from the exact network
    (policy_fold.py); the folds here add their own rounding to it.

    A scale folded into exact layers is one rounding per coefficient, which the float-error
    bound's factor of two over the standard model already covers (so exact layers stay exact,
    and their results are unchanged). An input offset is a sum of p + 1 terms, and folds into
    layers that already carry an error are accounted for explicitly.
    """
    layers = [(np.array(W, dtype=np.float64), np.array(b, dtype=np.float64)) for W, b in layers]
    activations = hidden_activations(activation, len(layers) - 1)
    coef = None if coefficient_error is None else [(float(r), np.asarray(e, np.float64)) for r, e in coefficient_error]
    W1, b1 = layers[0]
    p = W1.shape[1]
    if input_offset is not None and np.any(input_offset) and coef is None:
        coef = [(0.0, np.zeros(len(b))) for _, b in layers]
    if input_scale is not None or input_offset is not None:
        scale = np.ones(p) if input_scale is None else np.asarray(input_scale, dtype=np.float64)
        offset = np.zeros(p) if input_offset is None else np.asarray(input_offset, dtype=np.float64)
        layers[0] = (W1 * scale, b1 - W1 @ (scale * offset))
        if coef is not None:
            # W1 s: one rounding; W1 (s o): p + 1 terms, with o's own product s o.
            rel, bias = coef[0]
            term = np.abs(W1) @ np.abs(scale * offset)
            e = 2.0 * (p + 3) * U * (term + np.abs(b1)) + rel * term + bias
            coef[0] = ((rel + U) * (1.0 + 4.0 * U), e * (1.0 + 8.0 * U))
    if output_scale is not None:
        s = np.broadcast_to(np.asarray(output_scale, dtype=np.float64), (layers[-1][0].shape[0],))
        WL, bL = layers[-1]
        layers[-1] = (WL * s[:, None], bL * s)
        if coef is not None:
            rel, bias = coef[-1]
            coef[-1] = ((rel + U) * (1.0 + 4.0 * U), (np.abs(s) * bias + 2.0 * U * np.abs(bL * s)) * (1.0 + 8.0 * U))
    lo = hi = None
    if clip is not None:
        m = layers[-1][0].shape[0]
        lo = np.broadcast_to(np.asarray(clip[0], dtype=np.float64), (m,)).copy()
        hi = np.broadcast_to(np.asarray(clip[1], dtype=np.float64), (m,)).copy()
        if np.any(lo >= hi) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise PolicyError("policy.output.clip: expected finite [lo, hi] with lo < hi")
    return Policy(
        layers=tuple(layers),
        activations=activations,
        clip_lo=lo,
        clip_hi=hi,
        quantiser=quantiser,
        coefficient_error=None if coef is None else tuple(coef),
    )


def hidden_activations(activation, n_hidden: int) -> tuple[Activation, ...]:
    """One Activation per hidden layer from a single name / Activation or a list of them."""

    def one(a) -> Activation:
        if isinstance(a, Activation):
            return a
        try:
            return parse_activation(a)
        except ValueError as exc:
            raise PolicyError(f"policy.activation: {exc}") from None

    if isinstance(activation, (list, tuple)):
        if len(activation) != n_hidden:
            raise PolicyError(
                f"policy.activation: the network has {n_hidden} hidden layers, the list gives {len(activation)}"
            )
        return tuple(one(a) for a in activation)
    return (one(activation),) * n_hidden
