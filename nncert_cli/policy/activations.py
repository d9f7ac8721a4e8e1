"""The hidden-layer activations sigma of a policy network, and what bound propagation needs of each.

    relu(z) = max(z, 0)          leaky_relu(z) = z if z > 0 else a z   (0 <= a <= 1)
    tanh(z)                      sigmoid(z) = 1 / (1 + exp(-z))        identity(z) = z

For each: its value on numpy and on float64 torch, its derivative (for Jacobians: the equilibrium
Newton step, K_d and gradient attacks), and three sound bounds over an interval [l, u] of its
input, elementwise: the interval of its values (IBP), the interval of its derivative (Lemma 1's
certified gain) and a pair of lines a_L z + c_L <= sigma(z) <= a_U z + c_U (CROWN).

Soundness is with respect to the exact function. Two float effects are accounted for:
  * tanh and exp come from libm or a SIMD library (numpy's and torch's differ), and are not
    exactly rounded: their documented error is a few ulps. Every value of sigma computed here is
    therefore taken as uncertain by EVAL_REL |sigma| + EVAL_ABS (256 ulps relative, far above any
    documented error, plus an absolute term for results in the subnormal range, where relative
    error bounds do not hold), and `eval_error` tells the policy's float-error bound the same.
  * A relaxation line a z + c is computed from such values with a few more roundings. Each line
    is widened by LINE_SLACK (|c| + (|a| + 1) (|l| + |u|) + 1), 16 times the worst deviation those
    errors can cause over [l, u]: a computed value of sigma is off by at most EVAL_REL (|sigma| <=
    1), a computed slope by at most 2 EVAL_REL (sigma' = 1 - tanh^2 or s (1 - s) from such values;
    a slope error acts over |z - d| <= |l| + |u|), and each rounding by an ulp of |c| or |a z|.
The widening is of order 1e-13 per neuron, invisible at the scale of any certificate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Activation", "RELU", "parse_activation"]

EVAL_REL = 2.0**-44  # 256 ulps: a bound on the relative error of fl(tanh), fl(sigmoid)
EVAL_ABS = 2.0**-1000  # covers results below the normal range (about 1e-301)
LINE_SLACK = 2.0**-40  # relative widening of a relaxation line (see the module doc)
_BISECT_STEPS = 40  # tangent-point search: 2^-40 of the interval; any step count stays sound

NAMES = ("relu", "tanh", "sigmoid", "leaky_relu", "identity")


@dataclass(frozen=True)
class Activation:
    """One activation function: `name` in NAMES and, for leaky_relu, its negative slope."""

    name: str
    slope: float = 0.0  # leaky_relu's a; 0 otherwise

    def __post_init__(self):
        if self.name not in NAMES:
            raise ValueError(f"unknown activation {self.name!r} (known: {', '.join(NAMES)})")
        if self.name == "leaky_relu" and not (0.0 <= self.slope <= 1.0):
            raise ValueError(f"leaky_relu slope must lie in [0, 1], got {self.slope!r}")
        if self.name != "leaky_relu" and self.slope != 0.0:
            raise ValueError(f"{self.name} takes no slope")

    def __str__(self) -> str:
        return f"leaky_relu({self.slope:g})" if self.name == "leaky_relu" else self.name

    # -- properties ------------------------------------------------------------------------------

    @property
    def is_piecewise_linear(self) -> bool:
        """relu, leaky_relu and identity: computed exactly up to one rounding (a z)."""
        return self.name in ("relu", "leaky_relu", "identity")

    @property
    def lipschitz(self) -> float:
        """max |sigma'|: 1/4 for sigmoid, 1 for the others."""
        return 0.25 if self.name == "sigmoid" else 1.0

    # -- evaluation ------------------------------------------------------------------------------

    def __call__(self, z: np.ndarray) -> np.ndarray:
        """sigma(z) in float64 numpy: the function the running policy computes."""
        name = self.name
        if name == "relu":
            return np.maximum(z, 0.0)
        if name == "tanh":
            return np.tanh(z)
        if name == "sigmoid":
            with np.errstate(over="ignore"):  # exp(-z) = inf for z < -709 gives exactly 0
                return 1.0 / (1.0 + np.exp(-z))
        if name == "leaky_relu":
            return np.where(z > 0.0, z, self.slope * z)
        return np.asarray(z, dtype=np.float64)

    def torch(self, z):
        """sigma(z) on a float64 torch tensor, differentiable."""
        import torch

        name = self.name
        if name == "relu":
            return z.clamp_min(0.0)
        if name == "tanh":
            return torch.tanh(z)
        if name == "sigmoid":
            return torch.sigmoid(z)
        if name == "leaky_relu":
            return torch.where(z > 0.0, z, self.slope * z)
        return z

    def derivative(self, z: np.ndarray) -> np.ndarray:
        """sigma'(z); at the kink z = 0 of relu / leaky_relu the left (inactive) side."""
        name = self.name
        if name == "relu":
            return (z > 0.0).astype(np.float64)
        if name == "tanh":
            t = np.tanh(z)
            return 1.0 - t * t
        if name == "sigmoid":
            s = self(z)
            return s * (1.0 - s)
        if name == "leaky_relu":
            return np.where(z > 0.0, 1.0, self.slope)
        return np.ones_like(z, dtype=np.float64)

    def eval_error(self, magnitude: np.ndarray) -> np.ndarray:
        """A bound on |fl(sigma(z)) - sigma(z)| for a float64 z with |z| <= magnitude.

        relu and identity are exact; leaky_relu rounds a z once; tanh and sigmoid take the libm
        allowance of the module doc, on |sigma| <= min(|z|, 1) (tanh) and <= 1 (sigmoid).
        """
        eps = np.finfo(np.float64).eps
        if self.name in ("relu", "identity"):
            return np.zeros_like(magnitude)
        if self.name == "leaky_relu":
            return 0.5 * eps * self.slope * magnitude
        top = np.minimum(magnitude, 1.0) if self.name == "tanh" else np.ones_like(magnitude)
        return EVAL_REL * top + EVAL_ABS

    def magnitude(self, magnitude: np.ndarray) -> np.ndarray:
        """A bound on |sigma(z)| for |z| <= magnitude."""
        if self.name == "tanh":
            return np.minimum(magnitude, 1.0)
        if self.name == "sigmoid":
            return np.ones_like(magnitude)
        return magnitude

    # -- bounds over [l, u] ----------------------------------------------------------------------

    def _widened(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) around a computed value of tanh / sigmoid, containing the exact value."""
        tol = EVAL_REL * np.abs(v) + EVAL_ABS
        return v - tol, v + tol

    def interval(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[sigma(l), sigma(u)] over [l, u]: every activation here is nondecreasing."""
        if self.is_piecewise_linear:
            # relu and identity are exact; a z rounds to nearest, which keeps order and sign,
            # and the exact a z lies between fl(a z) and its neighbour: widen by one ulp.
            f_lo, f_hi = self(lo), self(hi)
            if self.name == "leaky_relu":
                f_lo = np.where(lo > 0.0, f_lo, np.nextafter(f_lo, -np.inf))
                f_hi = np.where(hi > 0.0, f_hi, np.nextafter(f_hi, np.inf))
            return f_lo, f_hi
        f_lo, f_hi = self._widened(self(lo))[0], self._widened(self(hi))[1]
        # The true range of tanh is (-1, 1) and of sigmoid (0, 1): clamping is exact and sound.
        floor = -1.0 if self.name == "tanh" else 0.0
        return np.maximum(f_lo, floor), np.minimum(f_hi, 1.0)

    def derivative_interval(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[d_lo, d_hi] containing sigma'(z) (the Clarke derivative at a kink) for z in [l, u].

        relu / leaky_relu: {a}, [a, 1] or {1} by the signs of l and u (a = 0 for relu), with the
        kink counted as the inactive side, as Policy.jacobian takes it. tanh' and sigmoid' are
        even and decrease in |z|: the largest value is at the point of [l, u] nearest 0, the
        smallest at the endpoint farthest from it.
        """
        name = self.name
        if name in ("relu", "leaky_relu"):
            a = self.slope if name == "leaky_relu" else 0.0
            return np.where(lo > 0.0, 1.0, a), np.where(hi > 0.0, 1.0, a)
        if name == "identity":
            return np.ones_like(lo), np.ones_like(hi)
        near = np.clip(0.0, lo, hi)
        far = np.where(np.abs(lo) > np.abs(hi), lo, hi)
        # 1 - t^2 and s (1 - s) from values t, s off by EVAL_REL are off by at most 2 EVAL_REL
        # plus two roundings: 8 EVAL_REL covers it; the clamp to [0, sigma'(0)] is exact.
        top = self.lipschitz
        d_hi = np.minimum(self.derivative(near) + 8.0 * EVAL_REL, top)
        d_lo = np.maximum(self.derivative(far) - 8.0 * EVAL_REL, 0.0)
        return d_lo, d_hi

    def relaxation(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(a_L, c_L, a_U, c_U) with a_L z + c_L <= sigma(z) <= a_U z + c_U for all z in [l, u].

        CROWN (Zhang et al. 2018): for relu / leaky_relu the chord above and the adaptive slope
        below; for tanh and sigmoid (convex for z < 0, concave for z > 0) a tangent on the side
        where the function bends away from the line and a chord on the other; on an interval that
        straddles 0, the tangent from the far endpoint (see _straddling).
        """
        lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        if self.name == "identity":
            one, zero = np.ones_like(lo), np.zeros_like(lo)
            return one, zero, one, zero
        if self.is_piecewise_linear:
            return _leaky_relaxation(lo, hi, self.slope if self.name == "leaky_relu" else 0.0)
        return self._smooth_relaxation(lo, hi)

    def _smooth_relaxation(self, lo, hi):
        f, df = self, self.derivative
        f_lo_int, f_hi_int = self.interval(lo, hi)
        mid = 0.5 * (lo + hi)
        width = hi - lo
        safe = np.where(width > 0.0, width, 1.0)
        chord_a = np.where(width > 0.0, (f(hi) - f(lo)) / safe, 0.0)
        chord_a = np.clip(chord_a, 0.0, self.lipschitz)
        chord_c_lo = f(lo) - chord_a * lo  # the chord through (l, f(l))
        tan_a = df(mid)
        tan_c = f(mid) - tan_a * mid

        # Convex side (u <= 0): tangent below, chord above. Concave side (l >= 0): the reverse.
        convex, concave = hi <= 0.0, lo >= 0.0
        a_L = np.where(convex, tan_a, chord_a)
        c_L = np.where(convex, tan_c, chord_c_lo)
        a_U = np.where(convex, chord_a, tan_a)
        c_U = np.where(convex, chord_c_lo, tan_c)

        straddle = ~(convex | concave)
        if np.any(straddle):
            aU, cU = self._straddling(lo, hi, upper=True)
            aL, cL = self._straddling(lo, hi, upper=False)
            a_U, c_U = np.where(straddle, aU, a_U), np.where(straddle, cU, c_U)
            a_L, c_L = np.where(straddle, aL, a_L), np.where(straddle, cL, c_L)

        # Float widening of each line (module doc). On a degenerate interval (l = u up to
        # rounding, where a chord's slope is noise) or where a line is not finite, the constant
        # interval bound replaces it: it is always sound.
        reach = np.abs(lo) + np.abs(hi)
        c_L = c_L - LINE_SLACK * (np.abs(c_L) + (np.abs(a_L) + 1.0) * reach + 1.0)
        c_U = c_U + LINE_SLACK * (np.abs(c_U) + (np.abs(a_U) + 1.0) * reach + 1.0)
        bad = ~(width > 1e-9 * (1.0 + reach)) | ~np.isfinite(c_L) | ~np.isfinite(c_U)
        bad |= ~np.isfinite(a_L) | ~np.isfinite(a_U)
        zero = np.zeros_like(lo)
        a_L, c_L = np.where(bad, zero, a_L), np.where(bad, f_lo_int, c_L)
        a_U, c_U = np.where(bad, zero, a_U), np.where(bad, f_hi_int, c_U)
        return a_L, c_L, a_U, c_U

    def _straddling(self, lo, hi, *, upper: bool):
        """A line bounding sigma over [l, u] with l < 0 < u, from above (upper) or below.

        Upper: the tangent T_d at a point d in [0, u] of the concave side lies above sigma on
        [0, u]; it also lies above on [l, 0] iff T_d(l) >= sigma(l) (on [l, 0] sigma is convex,
        so below its chord from l to 0, and T_d(0) >= sigma(0)). T_d(l) grows with d
        (dT_d(l)/dd = sigma''(d) (l - d) >= 0), so bisection finds the smallest valid d; if even
        d = u fails, the tangent point lies beyond u and the chord from l to u is an upper bound
        (CROWN's case split). The lower bound is the mirror image, d in [l, 0], checked at u.
        Each candidate is accepted only by the computed check, so the search never needs to
        converge for soundness; the check's own rounding is covered by LINE_SLACK.
        """
        f, df = self, self.derivative
        far = lo if upper else hi  # the endpoint the tangent must clear
        sign = 1.0 if upper else -1.0

        def valid(d):
            return sign * (f(d) + df(d) * (far - d) - f(far)) >= 0.0

        # bracket: `bad_end` fails the check (d = 0), `good_end` passes it, when the tangent exists
        edge = hi if upper else lo
        good_end, bad_end = edge.copy(), np.zeros_like(edge)
        exists = valid(edge)
        for _ in range(_BISECT_STEPS):
            d = 0.5 * (good_end + bad_end)
            ok = valid(d)
            good_end = np.where(ok, d, good_end)
            bad_end = np.where(ok, bad_end, d)
        d = good_end
        tan_a = df(d)
        tan_c = f(d) - tan_a * d
        width = np.where(hi > lo, hi - lo, 1.0)
        chord_a = np.clip((f(hi) - f(lo)) / width, 0.0, self.lipschitz)
        chord_c = f(lo) - chord_a * lo
        return np.where(exists, tan_a, chord_a), np.where(exists, tan_c, chord_c)


def _leaky_relaxation(lo, hi, a: float):
    """CROWN's lines for leaky_relu(z) = max(z, a z), 0 <= a <= 1 (relu: a = 0).

    Above: the chord from (l, a l) to (u, u) when l < 0 < u. Below: the adaptive slope, 1 when the
    neuron is more on than off, else a (both lines pass through 0 and lie under max(z, a z)).
    These are exact in the sense that matters: each is computed with O(eps) relative error, and
    the bound propagation's final float margin covers the result as it does for relu.
    """
    active, inactive = lo >= 0.0, hi <= 0.0
    unstable = ~(active | inactive)
    width = np.where(unstable, hi - lo, 1.0)
    slope_up = np.where(active, 1.0, np.where(unstable, (hi - a * lo) / width, a))
    with np.errstate(over="ignore", invalid="ignore"):
        icpt_up = (a - 1.0) * lo * hi / width
        # lo * hi overflows on huge boxes where lo * (hi / width) does not (|hi / width| <= 1)
        icpt_up = np.where(np.isfinite(icpt_up), icpt_up, (a - 1.0) * lo * (hi / width))
    icpt_up = np.where(unstable, icpt_up, 0.0)
    slope_lo = np.where(active, 1.0, np.where(unstable & (hi >= -lo), 1.0, a))
    return slope_lo, np.zeros_like(lo), slope_up, icpt_up


RELU = Activation("relu")


def parse_activation(name: str) -> Activation:
    """An Activation from a name: relu, tanh, sigmoid, identity, leaky_relu or leaky_relu(a)."""
    if not isinstance(name, str):
        raise ValueError(f"expected an activation name, got {name!r:.40}")
    text = name.strip().lower().replace("-", "_")
    aliases = {"linear": "identity", "none": "identity", "leakyrelu": "leaky_relu", "logistic": "sigmoid"}
    if text.startswith(("leaky_relu(", "leakyrelu(")) and text.endswith(")"):
        inner = text[text.index("(") + 1 : -1]
        try:
            slope = float(inner)
        except ValueError:
            raise ValueError(f"leaky_relu slope must be a number, got {inner!r:.20}") from None
        return Activation("leaky_relu", slope)
    text = aliases.get(text, text)
    if text == "leaky_relu":
        raise ValueError("leaky_relu needs its negative slope, e.g. leaky_relu(0.01)")
    return Activation(text)
