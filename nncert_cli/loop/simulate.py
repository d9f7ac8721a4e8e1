"""The closed loop in time, with the REAL network in it (never its linear part).

    y[t]   = C x[t] + D_w w[t]
    u[t]   = pi(y[t])                         (saturation and quantisation included)
    x[t+1] = A x[t] + B u[t] + B_w w[t] (+ B_d d[t]) + c  on the spec's linear plant (c its offset), or
    x[t+1] = f(x[t], u[t]) + B_w w[t]                       on the true nonlinear plant (cart-pole)

Every trajectory starts at the nominal equilibrium x* (docs/method.md, "The loop"), the state the
certificate's box is centred on. A model-error realisation d = Delta a, a = C_a x + D_au u + D_aw w
(|Delta| <= Gamma elementwise is what the certificate covers), a sampled true plant (its own
matrices) or any callable true dynamics can replace the nominal update, so the learned-model
experiments (Experiment II) simulate the plant that generated the data.

Two engines with the same arithmetic: numpy float64, vectorised over trajectories (the reference,
used for every reported number), and torch float64, differentiable in the attack sequence (for
gradient attacks). Shapes: N trajectories, T steps, x (N, T+1, n), y (N, T, p), u (N, T, m).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Any, cast

import numpy as np

from nncert_cli.errors import ArgumentError, SpecError
from nncert_cli.loop import cartpole
from nncert_cli.loop.dynamics import Dynamics
from nncert_cli.loop.equilibrium import find_equilibrium
from nncert_cli.loop.plant import Plant
from nncert_cli.loop.problem import Limits, Problem, combination_rows
from nncert_cli.loop.simulators import load_step
from nncert_cli.policy.network import Policy
from nncert_cli.spec.targets import SIGNALS
from nncert_cli.types import Matrix, Vector

__all__ = [
    "ClosedLoop",
    "PLANTS",
    "SIGNALS",
    "StepFn",
    "Trajectory",
    "broken_limits",
    "closed_loop",
    "policy_forward",
    "rest_value",
    "simulate",
    "simulate_torch",
]

PLANTS = ("linear", "nonlinear")

# x_next = step(x (N, n), u (N, m), w (N, q)); must accept numpy arrays (simulate) and, for
# gradient attacks, float64 torch tensors (simulate_torch).
StepFn = Callable[[Any, Any, Any], Any]


@dataclass(frozen=True)
class ClosedLoop:
    """What to simulate: measurement map, policy, start state and the true state update.

    plant: y = C x + D_w w, and (when `step` is None) x+ = A x + B u + B_w w + B_d Delta a + c
    (c the plant's offset; a step function is the true plant, offset included if it has one).
    step: the true state update replacing the linear one (e.g. the nonlinear cart-pole).
    Delta: a model-error realisation (nd x na), d = Delta a; None means d = 0.
    """

    plant: Plant
    policy: Policy
    x0: Vector  # (n,) the start state, the nominal equilibrium x* by default
    step: StepFn | None = None
    Delta: Matrix | None = None
    name: str = "linear"

    @cached_property
    def _np(self) -> dict[str, Matrix]:
        P = self.plant
        mats = {"C": P.C.T, "D_w": P.D_w.T, "A": P.A.T, "B": P.B.T, "B_w": P.B_w.T}
        if self.Delta is not None:
            # d = Delta (C_a x + D_au u + D_aw w) enters as B_d d: fold it into the update.
            BdD = P.B_d @ self.Delta
            mats.update(A=(P.A + BdD @ P.C_a).T, B=(P.B + BdD @ P.D_au).T, B_w=(P.B_w + BdD @ P.D_aw).T)
        return mats

    @cached_property
    def _torch(self) -> dict:
        import torch

        mats = {**self._np, "offset": self.plant.offset}
        return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in mats.items()}

    def output(self, x, w):
        """y = C x + D_w w for numpy (N, n), (N, q)."""
        return x @ self._np["C"] + w @ self._np["D_w"]

    def advance(self, x, u, w):
        """x+ for numpy arrays (N, n), (N, m), (N, q)."""
        M = self._np
        if self.step is not None:
            return self.step(x, u, w)
        return x @ M["A"] + u @ M["B"] + w @ M["B_w"] + self.plant.offset


@dataclass(frozen=True)
class Trajectory:
    """Simulated signals, physical units: x (N, T+1, n) from x[0] = x0, y (N, T, p), u (N, T, m)."""

    x: np.ndarray
    y: np.ndarray
    u: np.ndarray

    @property
    def T(self) -> int:
        return self.y.shape[1]

    def signal(self, name: str) -> np.ndarray:
        return {"x": self.x, "y": self.y, "u": self.u}[name]

    def peaks(self) -> dict[str, np.ndarray]:
        """max over time of |x|, |y|, |u| per trajectory: {'x': (N, n), 'y': (N, p), 'u': (N, m)}."""
        return {s: np.abs(self.signal(s)).max(axis=1) for s in SIGNALS}

    def extremes(self, limits: Limits | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """(min, max) over time per trajectory of x, y, u ({'x': ((N, n), (N, n)), ...}) and, with
        limits, of each combination row . x + u_row . u ('z': ((N, k), (N, k))). nan (a diverged
        loop) stays nan."""
        out = {s: (self.signal(s).min(axis=1), self.signal(s).max(axis=1)) for s in SIGNALS}
        if limits is not None:
            out["z"] = combination_extremes(limits, self.x, self.u)
        return out


def closed_loop(
    problem: Problem,
    *,
    plant: str = "linear",
    simulator: str | None = None,
    dynamics: Dynamics | None = None,
    true_plant: Plant | None = None,
    step: StepFn | None = None,
    Delta: Matrix | None = None,
    x0: Vector | None = None,
) -> ClosedLoop:
    """The loop of `problem` (policy and measurement of its plant), started at its equilibrium.

    plant 'linear': the spec's linear model, or `true_plant` (e.g. a sampled model, same sizes)
    or `step`; 'nonlinear': the spec's `plant.dynamics` when given (dynamics.py, started at the
    nonlinear equilibrium), else its `simulator` ('cartpole' or the user's own step, see
    simulator.py), x+ = f(x, u) + B_w w.
    Delta: model-error realisation d = Delta a on the linear update. x0 overrides the start.
    """
    if plant not in PLANTS:
        raise ArgumentError("plant", f"expected one of {', '.join(PLANTS)}, got {plant!r}")
    nominal = problem.plant
    expressions = plant == "nonlinear" and dynamics is not None
    if x0 is None and expressions:
        from nncert_cli.certificates.remainder import nonlinear_equilibrium

        x0 = (
            nonlinear_equilibrium(cast(Dynamics, dynamics), problem)[0]
            if problem.equilibrium == "auto"
            else np.zeros(nominal.n)
        )
    if x0 is None:
        x0 = find_equilibrium(nominal, problem.policy, problem.equilibrium, problem.equilibrium_start).x_star
    x0 = np.asarray(x0, dtype=np.float64)
    if x0.shape != (nominal.n,):
        raise SpecError(f"x0: expected {nominal.n} entries, got shape {x0.shape}")
    sim_plant = nominal
    if true_plant is not None:
        for attr in ("n", "m", "p", "q"):
            if getattr(true_plant, attr) != getattr(nominal, attr):
                raise SpecError(
                    f"true plant: {attr} = {getattr(true_plant, attr)}, the spec's plant has {getattr(nominal, attr)}"
                )
        sim_plant = true_plant
    name = "linear" if true_plant is None and step is None else "custom"
    if Delta is not None:
        Delta = np.asarray(Delta, dtype=np.float64)
        if Delta.shape != (sim_plant.nd, sim_plant.na):
            raise SpecError(
                f"Delta: expected {sim_plant.nd}x{sim_plant.na} (nd x na), got {'x'.join(map(str, Delta.shape))}"
            )
        name = "perturbed"
    if expressions:
        if step is not None or true_plant is not None or Delta is not None:
            raise ArgumentError("plant", "'nonlinear' cannot be combined with a true plant, step or Delta")
        step = dynamics_step(cast(Dynamics, dynamics), nominal.B_w)
        name = "nonlinear"
    elif plant == "nonlinear":
        if simulator is None:
            raise ArgumentError(
                "plant",
                "'nonlinear' needs the true plant, and the spec gives none "
                "(add plant.dynamics, or `simulator: cartpole` or `simulator: package.module:function`)",
            )
        if step is not None or true_plant is not None or Delta is not None:
            raise ArgumentError("plant", "'nonlinear' cannot be combined with a true plant, step or Delta")
        if simulator == "cartpole":
            if (nominal.n, nominal.m) != (4, 1):
                raise SpecError(
                    f"simulator cartpole: expects 4 states and 1 control, the plant has {nominal.n} and {nominal.m}"
                )
            step = cartpole_step(nominal.B_w)
        else:
            step = user_step(load_step(simulator, nominal.n, nominal.m, probe=x0), nominal.B_w)
        name = "nonlinear"
    return ClosedLoop(plant=sim_plant, policy=problem.policy, x0=x0, step=step, Delta=Delta, name=name)


def cartpole_step(B_w: Matrix) -> StepFn:
    """The nonlinear Euler cart-pole of Appendix B as a step function, plus the direct input B_w w."""
    B_wT = np.ascontiguousarray(B_w.T)
    direct = bool(np.any(B_w != 0))
    cache: dict = {}

    def step(x, u, w):
        x_next = cartpole.step(x, u[..., 0])
        if not direct:
            return x_next
        if isinstance(x, np.ndarray):
            return x_next + w @ B_wT
        if "t" not in cache:
            import torch

            cache["t"] = torch.from_numpy(B_wT)
        return x_next + w @ cache["t"]

    return step


def dynamics_step(dynamics: Dynamics, B_w: Matrix) -> StepFn:
    """The spec's expressions x+ = f(x, u) (the sampled map of dx = f(x, u) for a continuous-time
    plant) plus the direct input B_w w, on numpy arrays and torch tensors alike."""
    B_wT = np.ascontiguousarray(B_w.T)
    cache: dict = {}

    def step(x, u, w):
        x_next = dynamics.sampled(x, u)
        if isinstance(x, np.ndarray):
            return x_next + w @ B_wT
        if "t" not in cache:
            import torch

            cache["t"] = torch.from_numpy(B_wT)
        return x_next + w @ cache["t"]

    return step


def user_step(f, B_w: Matrix) -> StepFn:
    """A user's numpy step x+ = f(x, u) (simulator.py) plus the direct input B_w w. It runs on
    numpy arrays only: gradient attacks take its Jacobians by finite differences."""
    B_wT = np.ascontiguousarray(B_w.T)

    def step(x, u, w):
        if not isinstance(x, np.ndarray):
            raise SpecError("the spec's simulator runs on numpy arrays only: use the adjoint gradient")
        return np.asarray(f(x, u), dtype=np.float64) + w @ B_wT

    step.numpy_only = True  # type: ignore[attr-defined]
    return step


def as_batch(w: np.ndarray, q: int) -> np.ndarray:
    """An attack sequence (T, q) or (N, T, q) as a float64 batch (N, T, q)."""
    w = np.asarray(w, dtype=np.float64)
    if w.ndim == 2:
        w = w[None]
    if w.ndim != 3 or w.shape[2] != q:
        raise SpecError(f"attack sequence: expected shape (T, {q}) or (N, T, {q}), got {w.shape}")
    return w


def simulate(loop: ClosedLoop, w: np.ndarray, *, x0: Vector | np.ndarray | None = None) -> Trajectory:
    """Run the loop under the attack w (T, q) or (N, T, q), from loop.x0 (or x0: (n,) or (N, n))."""
    w = as_batch(w, loop.plant.q)
    N, T, _ = w.shape
    n, p, m = loop.plant.n, loop.plant.p, loop.plant.m
    x = np.empty((N, T + 1, n))
    y = np.empty((N, T, p))
    u = np.empty((N, T, m))
    x[:, 0] = loop.x0 if x0 is None else x0
    policy = loop.policy
    with np.errstate(over="ignore", invalid="ignore"):  # a diverging loop runs to inf / nan, reported as such
        _run(loop, policy, w, x, y, u)
    return Trajectory(x=x, y=y, u=u)


def _run(
    loop: ClosedLoop, policy: Policy, w: np.ndarray, x: np.ndarray, y: np.ndarray, u: np.ndarray, t0: int = 0
) -> None:
    # The arithmetic of loop.output, policy(y) and loop.advance, step by step, with every lookup
    # done once: a step is a dozen tiny numpy calls, so their overhead is the run time.
    # The input terms w D_w and w B_w of every step are one product each, before the loop.
    # t0: start from x[:, t0] (the steps before it are given).
    pi = policy_forward(policy)
    M = loop._np
    C, A, B = M["C"], M["A"], M["B"]
    step = loop.step
    wD = w @ M["D_w"]
    xt = x[:, t0]
    if step is not None:
        for t in range(t0, w.shape[1]):
            y[:, t] = yt = xt @ C + wD[:, t]
            u[:, t] = ut = pi(yt)
            x[:, t + 1] = xt = step(xt, ut, w[:, t])
        return
    wB = w @ M["B_w"] + cast(Vector, loop.plant.offset)  # the constant term rides with the input term of each step
    for t in range(t0, w.shape[1]):
        y[:, t] = yt = xt @ C + wD[:, t]
        u[:, t] = ut = pi(yt)
        x[:, t + 1] = xt = xt @ A + ut @ B + wB[:, t]


def policy_forward(policy: Policy) -> Callable[[np.ndarray], np.ndarray]:
    """pi(y) for numpy y (N, p): Policy.__call__'s arithmetic, operation for operation (so the
    values are bit-identical, tested), with the layer list, the activations, the clip range and
    the quantiser looked up once instead of on every call. Another kind of policy is called as it is."""
    if type(policy) is not Policy:
        return policy
    activations = getattr(policy, "activations", None)
    *hidden, (W, b) = [(Wk.T, bk) for Wk, bk in policy.layers]
    if activations is None:  # a policy without per-layer activations: ReLU throughout
        acts = [_relu] * len(hidden)
    else:
        acts = [_relu if getattr(a, "name", None) == "relu" else a for a in activations]
    steps = [(WkT, bk, act) for (WkT, bk), act in zip(hidden, acts)]
    rng = policy.clip_range
    lo, hi = (None, None) if rng is None else rng
    quant, offset = policy.quantiser, policy.offset
    # Quantiser.apply's uniform rules as their ufuncs: np.round(x) with no decimals is np.rint(x)
    # (numpy rounds with rint there), without the wrapper's Python frames on every step.
    rounder = None
    if quant is not None and quant.levels is None:
        rounder = {"floor": np.floor, "ceil": np.ceil}.get(quant.rule, np.rint)
        q_step = quant.step

    relu = np.maximum

    def forward(y: np.ndarray) -> np.ndarray:
        h = y
        for WkT, bk, act in steps:
            h = relu(h @ WkT + bk, 0.0) if act is _relu else act(h @ WkT + bk)
        v = h @ W + b
        if lo is not None:  # np.clip's value, without its wrapper's overhead
            v = np.minimum(np.maximum(v, lo), hi)  # type: ignore[arg-type]  # hi is set with lo
        if rounder is not None:
            v = rounder(v / q_step) * q_step
        elif quant is not None:
            v = quant.apply(v)
        return v if offset is None else v + offset

    return forward


def _relu(z: np.ndarray) -> np.ndarray:
    return np.maximum(z, 0.0)  # Activation('relu')'s arithmetic, without the dispatch on its name


def simulate_torch(loop: ClosedLoop, w, *, x0=None):
    """The same loop on a float64 torch tensor w (N, T, q), differentiable in w.

    Returns torch tensors (x (N, T+1, n), y (N, T, p), u (N, T, m)). A quantised output passes
    gradients straight through (as in Policy.torch_forward); the values equal the numpy ones.
    """
    import torch

    N, T, _ = w.shape
    M = loop._torch
    start = loop.x0 if x0 is None else x0
    if torch.is_tensor(start):  # a start to differentiate in (the attack's choice of x[0])
        x = start.expand(N, loop.plant.n) if start.dim() == 1 else start
    else:
        x = torch.as_tensor(np.broadcast_to(start, (N, loop.plant.n)).copy(), dtype=torch.float64)
    # All input terms at once, and fused multiply-adds below: a 2,500-step graph is a long chain
    # of tiny ops, so the number of autograd nodes per step is what sets the run time.
    wD = w @ M["D_w"]
    wB = w @ M["B_w"] + M["offset"] if loop.step is None else None
    net = loop.policy.torch_forward
    xs, ys, us = [x], [], []
    for t in range(T):
        yt = torch.addmm(wD[:, t], x, M["C"])
        ut = net(yt)
        if wB is None:
            x = cast(StepFn, loop.step)(x, ut, w[:, t])
        else:
            x = torch.addmm(torch.addmm(wB[:, t], x, M["A"]), ut, M["B"])
        xs.append(x)
        ys.append(yt)
        us.append(ut)
    return torch.stack(xs, 1), torch.stack(ys, 1), torch.stack(us, 1)


def combination_extremes(limits: Limits, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) over time of every combination along trajectories x (N, T+1, n), u (N, T, m):
    a state row over x[0..T], a row with a control part over t < T (where u is)."""
    rows, u_rows = combination_rows(limits.z, x.shape[-1], u.shape[-1])
    on_x = x @ rows.T
    with_u = x[:, : u.shape[1]] @ rows.T + u @ u_rows.T
    over_u = np.array([c.over_u for c in limits.z], dtype=bool)
    lo = np.where(over_u, with_u.min(axis=1, initial=np.inf), on_x.min(axis=1))
    hi = np.where(over_u, with_u.max(axis=1, initial=-np.inf), on_x.max(axis=1))
    return lo, hi


def broken_limits(
    limits: Limits, peaks: dict[str, np.ndarray], extremes: dict[str, tuple[np.ndarray, np.ndarray]] | None = None
) -> tuple[str, ...]:
    """Names 'x[2]', 'u[0]', 'safe_gap', ... of the limits that some run breaks.

    peaks: {'x': (..., n), 'y': (..., p), 'u': (..., m)} max |.| over time, reduced over any
    leading axes, for the symmetric limits; extremes: (min, max) over time in the same shapes
    (and 'z' for the combinations), for interval and combination limits (needed where the
    limits have any: without them those are not checked).
    """
    broken: list[str] = []
    for s in SIGNALS:
        size = getattr(limits, s).size
        peak = np.asarray(peaks[s], dtype=np.float64).reshape(-1, size).max(axis=0, initial=0.0)
        peak = np.nan_to_num(peak, nan=np.inf)  # a diverged simulation breaks every finite limit
        sym = limits.symmetric(s)
        over = sym & (peak > getattr(limits, s))
        if extremes is not None and not np.all(sym):
            low, high = (np.asarray(v, dtype=np.float64).reshape(-1, size) for v in extremes[s])
            low = np.nan_to_num(low, nan=-np.inf).min(axis=0, initial=np.inf)
            high = np.nan_to_num(high, nan=np.inf).max(axis=0, initial=-np.inf)
            over |= ~sym & ((low < limits.lower(s)) | (high > limits.upper(s)))
        broken.extend(f"{s}[{int(i)}]" for i in np.nonzero(over)[0])
    if extremes is not None and limits.z:
        k = len(limits.z)
        low, high = (np.asarray(v, dtype=np.float64).reshape(-1, k) for v in extremes["z"])
        low = np.nan_to_num(low, nan=-np.inf).min(axis=0, initial=np.inf)
        high = np.nan_to_num(high, nan=np.inf).max(axis=0, initial=-np.inf)
        broken.extend(c.name for j, c in enumerate(limits.z) if low[j] < c.lo or high[j] > c.hi)
    return tuple(broken)


def rest_value(loop: ClosedLoop, signal: str, index: int) -> float:
    """The value of x[i], y[i] or u[i] at the start state with w = 0 (z* when x0 = x*)."""
    x = loop.x0
    if signal == "x":
        return float(x[index])
    y = loop.output(x[None], np.zeros((1, loop.plant.q)))
    return float(y[0, index]) if signal == "y" else float(loop.policy(y)[0, index])
