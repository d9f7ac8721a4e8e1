"""Affine maps folded into Linear layers, with the rounding of the fold bounded.

A policy file may hold more than Linear layers: a BatchNorm in eval mode, an observation
normalisation, an action rescaling, an ONNX Mul or Div by a constant. Each is an elementwise
affine map x -> s x + t whose exact coefficients are real numbers (s = gamma / sqrt(var + eps)
is irrational), so its float64 coefficients, and those of a Linear layer it is folded into,
are off by a few roundings. The certificate speaks of the exact network: every layer carries a
bound on how far its float64 coefficients are from the exact ones,

    |W_exact - W| <= rel |W|,   |b_exact - b| <= bias      (elementwise)

and Network.float_error adds rel |W| |h| + bias to the rounding of its evaluation, so CROWN's
bounds (widened by twice the float error) hold for the exact network as well as for the
float64 one that runs. A layer read straight from a file is exact: (0, 0).

The bounds below follow the standard model fl(a op b) = (a op b)(1 + d), |d| <= U = 2^-53,
first-order terms doubled and every bound multiplied by (1 + 8U) so that the rounding of the
bound's own arithmetic cannot make it too small.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nncert_cli.errors import PolicyError
from nncert_cli.types import Matrix, Vector

__all__ = ["Inexact", "Layer", "U", "after", "batch_norm", "before", "exact"]

U = 2.0**-53  # unit roundoff of float64
_SAFE = 1.0 + 8.0 * U
Layer = tuple[Matrix, Vector]
Inexact = tuple[float, Vector]  # (rel, bias): how far (W, b) may be from the exact layer


def exact(layer: tuple[Matrix, Vector | None]) -> Inexact:
    """The error of a layer read from a file: none (float32 / float16 / bfloat16 -> float64 is exact)."""
    return 0.0, np.zeros(layer[0].shape[0])


@dataclass(frozen=True)
class Affine:
    """x -> s x + t elementwise, with |s_exact - s| <= rel |s| and |t_exact - t| <= bias."""

    s: Vector
    t: Vector
    rel: float = 0.0
    bias: Vector | None = None

    @property
    def t_error(self) -> Vector:
        return np.zeros_like(self.t) if self.bias is None else self.bias

    def as_layer(self) -> tuple[Layer, Inexact]:
        """The map as its own layer (diag(s), t), with its error."""
        return (np.diag(self.s), self.t.copy()), (self.rel, self.t_error.copy())


def batch_norm(
    mean: Vector, var: Vector, eps: float, weight: Vector | None = None, bias: Vector | None = None
) -> Affine:
    """BatchNorm in eval mode: (x - mean) / sqrt(var + eps) * weight + bias as s x + t.

    s = fl(weight / fl(sqrt(fl(var + eps)))): three roundings and a square root, |s - s_exact|
    <= 2.5 U |s| to first order (taken as 4 U); t = fl(bias - fl(mean s)).
    """
    mean, var = np.asarray(mean, np.float64), np.asarray(var, np.float64)
    gamma = np.ones_like(mean) if weight is None else np.asarray(weight, np.float64)
    beta = np.zeros_like(mean) if bias is None else np.asarray(bias, np.float64)
    if not (np.isfinite(eps) and eps >= 0.0):
        raise PolicyError(f"BatchNorm eps must be a finite number >= 0, got {eps!r}")
    if np.any(var < 0) or np.any(var + eps <= 0):
        raise PolicyError("BatchNorm running_var must be >= 0, and var + eps > 0")
    s = gamma / np.sqrt(var + eps)
    t = beta - mean * s
    rel = 4.0 * U
    t_err = (rel * np.abs(mean * s) + 2.0 * U * (np.abs(mean * s) + np.abs(beta))) * _SAFE
    out = Affine(s, t, rel, t_err)
    _finite(out, "BatchNorm")
    return out


def normalise(mean: Vector, var: Vector, eps: float) -> Affine:
    """(x - mean) / sqrt(var + eps) (SB3's VecNormalize, without its clip) as s x + t.

    s = fl(1 / fl(sqrt(fl(var + eps)))): off by <= 2.5 U |s| (taken as 4 U); t = -fl(mean s).
    """
    return batch_norm(mean, var, eps)


def rescale(low: Vector, high: Vector) -> Affine:
    """SB3's unscale_action, a in [-1, 1] -> low + (a + 1) (high - low) / 2, as s a + t with
    s = (high - low) / 2 and t = low + s (one rounding each: high - low, and the sum)."""
    from fractions import Fraction

    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    s = (high - low) / 2.0
    t = low + s
    # Exact when the roundings were (the usual [-1, 1], [-2, 2], [0, 1] boxes): checked in rationals.
    if all(
        2 * Fraction(si) == Fraction(hi) - Fraction(lo) and Fraction(ti) == Fraction(lo) + Fraction(si)
        for lo, hi, si, ti in zip(low, high, s, t)
    ):
        return Affine(s, t)
    return Affine(s, t, 2.0 * U, 2.0 * U * (np.abs(low) + np.abs(s)) * _SAFE)


def scale_by(c: Vector, *, divide: bool = False) -> Affine:
    """x * c (exact coefficients) or x / c (s = fl(1 / c), one rounding)."""
    c = np.asarray(c, np.float64)
    if divide:
        if np.any(c == 0):
            raise PolicyError("division by a constant that is zero")
        return Affine(1.0 / c, np.zeros_like(c), 2.0 * U, None)
    return Affine(c.copy(), np.zeros_like(c))


def shift_by(c: Vector) -> Affine:
    """x + c (exact)."""
    c = np.asarray(c, np.float64)
    return Affine(np.ones_like(c), c.copy())


def after(layer: Layer, err: Inexact, aff: Affine) -> tuple[Layer, Inexact]:
    """The layer followed by aff: (s W, s b + t), its error from both (see the module doc).

    |W' - s_x W_x| <= U|sW| + rel_s |sW| + (1 + rel_s)|s| rel |W|, and |sW| <= (1 + 2U)|W'|.
    """
    (W, b), (rel, bias) = layer, err
    s, t = aff.s, aff.t
    W2 = s[:, None] * W
    sb = s * b
    b2 = sb + t
    rel2 = (U + aff.rel + rel * (1.0 + aff.rel)) * (1.0 + 2.0 * U) * _SAFE
    bias2 = ((3.0 * U + aff.rel) * np.abs(sb) + 2.0 * U * np.abs(t) + (1.0 + aff.rel) * np.abs(s) * bias) * _SAFE
    bias2 = bias2 + aff.t_error * _SAFE
    return _checked((W2, b2), (rel2, bias2), "a folded layer")


def before(aff: Affine, layer: Layer, err: Inexact) -> tuple[Layer, Inexact]:
    """aff followed by the layer: W (s x + t) + b = (W diag s) x + (W t + b).

    W t + b is a sum of n + 1 terms: off by <= 2 (n + 2) U (|W||t| + |b|) in any order of summation.
    """
    (W, b), (rel, bias) = layer, err
    s, t = aff.s, aff.t
    n = W.shape[1]
    W2 = W * s[None, :]
    b2 = W @ t + b
    absW = np.abs(W)
    rel2 = (U + aff.rel + rel * (1.0 + aff.rel)) * (1.0 + 2.0 * U) * _SAFE
    bias2 = (
        2.0 * (n + 2) * U * (absW @ np.abs(t) + np.abs(b))
        + absW @ aff.t_error
        + rel * (absW @ (np.abs(t) + aff.t_error))
        + bias
    ) * _SAFE
    return _checked((W2, b2), (rel2, bias2), "a folded layer")


def _finite(aff: Affine, what: str) -> None:
    if not (np.all(np.isfinite(aff.s)) and np.all(np.isfinite(aff.t)) and np.all(np.isfinite(aff.t_error))):
        raise PolicyError(f"{what}: its coefficients overflow float64 (a variance near zero or huge entries)")


def _checked(layer: Layer, err: Inexact, what: str) -> tuple[Layer, Inexact]:
    (W, b), (rel, bias) = layer, err
    if not (np.all(np.isfinite(W)) and np.all(np.isfinite(b)) and np.isfinite(rel) and np.all(np.isfinite(bias))):
        raise PolicyError(f"{what}: its coefficients overflow float64")
    return (W, b), (float(rel), bias)
