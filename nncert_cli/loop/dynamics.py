"""The true nonlinear plant of a spec, as expressions (`plant.dynamics`, docs/spec.md).

    plant:
      state_names: [theta, omega]
      dynamics:
        x_next: ["theta + dt*omega", "omega + dt*(g/l*sin(theta) - c*omega + u0)"]
        params: {dt: 0.02, g: 9.81, l: 1.0, c: 0.1}

Each expression is parsed with Python's `ast` and only a whitelist of nodes is accepted: numbers,
the names (state names, u0..u{m-1}, params), + - * /, ** with an integer exponent, unary -,
and the calls sin cos tan exp log sqrt tanh abs with one argument. Nothing is ever evaluated by
Python itself: the tree is rebuilt in small node classes, which evaluate

- on numpy float64 arrays (and torch tensors) of a batch, for simulation and attacks;
- in outward-rounded interval arithmetic (interval.py), for certificates;
- symbolically differentiated (`derivative`), so the interval Jacobian of the mean-value
  remainder (remainder.py) is an expression too.

Numbers in the expressions are read as float64, like every matrix of the spec: the plant is the
one with those float constants.
"""

from __future__ import annotations

import ast
import math
import re
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from nncert_cli.bounds.interval import Interval, point
from nncert_cli.errors import SpecError

__all__ = ["Const", "Dynamics", "Expr", "FUNCTIONS", "INTERVAL", "ZERO", "parse_dynamics", "parse_expression"]

FUNCTIONS = ("sin", "cos", "tan", "exp", "log", "sqrt", "tanh", "abs")
MAX_LENGTH = 10_000  # characters per expression
SUBSTEPS = 10  # RK4 steps per sample when simulating continuous-time dynamics
MAX_POWER = 64  # |n| in x**n: far beyond any plant, and it keeps the symbolic derivative small


# ------------------------------------------------------------------------------------ nodes
INTERVAL = "interval"  # the namespace argument of Expr.eval for outward-rounded interval evaluation


class Expr:
    """A node of an expression tree over the variables z = [x (n), u (m)]."""

    def eval(self, z: list, xp):
        """The value for a list of variables: arrays of one shape with xp = numpy or torch, or
        Intervals with xp = INTERVAL (every constant then enters as its exact point interval)."""
        raise NotImplementedError

    def diff(self, k: int) -> Expr:
        """d/dz_k, simplified (zeros folded away, so a structurally zero derivative is Const(0))."""
        raise NotImplementedError


@dataclass(frozen=True)
class Const(Expr):
    value: float

    def eval(self, z, xp):
        if xp is INTERVAL:
            return point(self.value)  # the float64 constant is exact: the plant is the one with it
        return np.float64(self.value) if xp is np else self.value

    def diff(self, k):
        return ZERO

    def __str__(self):
        return repr(self.value)


@dataclass(frozen=True)
class Var(Expr):
    index: int
    name: str

    def eval(self, z, xp):
        return z[self.index]

    def diff(self, k):
        return ONE if k == self.index else ZERO

    def __str__(self):
        return self.name


@dataclass(frozen=True)
class Add(Expr):
    a: Expr
    b: Expr

    def eval(self, z, xp):
        return self.a.eval(z, xp) + self.b.eval(z, xp)

    def diff(self, k):
        return add(self.a.diff(k), self.b.diff(k))

    def __str__(self):
        return f"({self.a} + {self.b})"


@dataclass(frozen=True)
class Sub(Expr):
    a: Expr
    b: Expr

    def eval(self, z, xp):
        return self.a.eval(z, xp) - self.b.eval(z, xp)

    def diff(self, k):
        return sub(self.a.diff(k), self.b.diff(k))

    def __str__(self):
        return f"({self.a} - {self.b})"


@dataclass(frozen=True)
class Mul(Expr):
    a: Expr
    b: Expr

    def eval(self, z, xp):
        return self.a.eval(z, xp) * self.b.eval(z, xp)

    def diff(self, k):
        return add(mul(self.a.diff(k), self.b), mul(self.a, self.b.diff(k)))

    def __str__(self):
        return f"({self.a} * {self.b})"


@dataclass(frozen=True)
class Div(Expr):
    a: Expr
    b: Expr

    def eval(self, z, xp):
        return self.a.eval(z, xp) / self.b.eval(z, xp)

    def diff(self, k):
        # (a/b)' = a'/b - a b' / b**2
        return sub(div(self.a.diff(k), self.b), div(mul(self.a, self.b.diff(k)), power(self.b, 2)))

    def __str__(self):
        return f"({self.a} / {self.b})"


@dataclass(frozen=True)
class Neg(Expr):
    a: Expr

    def eval(self, z, xp):
        return -self.a.eval(z, xp)

    def diff(self, k):
        return neg(self.a.diff(k))

    def __str__(self):
        return f"(-{self.a})"


@dataclass(frozen=True)
class Pow(Expr):
    a: Expr
    n: int

    def eval(self, z, xp):
        a = self.a.eval(z, xp)
        if xp is INTERVAL or self.n >= 0:
            return a**self.n
        return 1.0 / a**-self.n

    def diff(self, k):
        return mul(mul(Const(float(self.n)), power(self.a, self.n - 1)), self.a.diff(k))

    def __str__(self):
        return f"({self.a} ** {self.n})"


@dataclass(frozen=True)
class Call(Expr):
    fn: str  # one of FUNCTIONS, or 'sign' (the derivative of abs, never written by a user)
    a: Expr

    def eval(self, z, xp):
        a = self.a.eval(z, xp)
        if xp is INTERVAL:
            return abs(a) if self.fn == "abs" else getattr(a, self.fn)()
        if isinstance(a, (float, np.floating)) and getattr(xp, "__name__", "") == "torch":
            return float(getattr(np, self.fn)(a))  # a constant argument, beside torch tensors
        return getattr(xp, self.fn)(a)

    def diff(self, k):
        da = self.a.diff(k)
        if da == ZERO:
            return ZERO
        a, fn = self.a, self.fn
        outer = {
            "sin": lambda: call("cos", a),
            "cos": lambda: neg(call("sin", a)),
            "tan": lambda: add(ONE, power(call("tan", a), 2)),
            "exp": lambda: call("exp", a),
            "log": lambda: div(ONE, a),
            "sqrt": lambda: div(Const(0.5), call("sqrt", a)),
            "tanh": lambda: sub(ONE, power(call("tanh", a), 2)),
            # Clarke's gradient of |.|: [-1, 1] at 0 keeps the mean-value form valid there.
            "abs": lambda: call("sign", a),
        }.get(fn)
        if outer is None:
            raise ValueError(f"{fn}: not differentiable here")
        return mul(outer(), da)

    def __str__(self):
        return f"{self.fn}({self.a})"


ZERO, ONE = Const(0.0), Const(1.0)


# Constructors that fold constants and drop zeros and ones: the derivative of a large tree stays
# readable, and a derivative that is zero everywhere is exactly ZERO (its column can be skipped).
def add(a: Expr, b: Expr) -> Expr:
    if a == ZERO:
        return b
    if b == ZERO:
        return a
    if isinstance(a, Const) and isinstance(b, Const):
        return Const(a.value + b.value)
    return Add(a, b)


def sub(a: Expr, b: Expr) -> Expr:
    if b == ZERO:
        return a
    if a == ZERO:
        return neg(b)
    if isinstance(a, Const) and isinstance(b, Const):
        return Const(a.value - b.value)
    return Sub(a, b)


def mul(a: Expr, b: Expr) -> Expr:
    if a == ZERO or b == ZERO:
        return ZERO
    if a == ONE:
        return b
    if b == ONE:
        return a
    if isinstance(a, Const) and isinstance(b, Const):
        return Const(a.value * b.value)
    return Mul(a, b)


def div(a: Expr, b: Expr) -> Expr:
    if a == ZERO:
        return ZERO
    if b == ONE:
        return a
    return Div(a, b)


def neg(a: Expr) -> Expr:
    if isinstance(a, Const):
        return Const(-a.value)
    if isinstance(a, Neg):
        return a.a
    return Neg(a)


def power(a: Expr, n: int) -> Expr:
    if n == 0:
        return ONE
    if n == 1:
        return a
    return Pow(a, n)


def call(fn: str, a: Expr) -> Expr:
    return Call(fn, a)


# ------------------------------------------------------------------------------------ parsing
_BINARY = {ast.Add: Add, ast.Sub: Sub, ast.Mult: Mul, ast.Div: Div}
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class _Reject(Exception):
    """A node outside the whitelist; the message says which."""


def parse_expression(text: str, names: dict[str, int], params: dict[str, float], field: str) -> Expr:
    """One expression as a tree; SpecError naming `field` and the expression when it is not allowed.

    names: variable name -> index into z = [x, u]; params: constant name -> value.
    """
    if not isinstance(text, str) or isinstance(text, bool):
        raise SpecError(f"{field}: expected an expression (a string), got {text!r:.40}")
    shown = text if len(text) <= 60 else text[:57] + "..."
    if len(text) > MAX_LENGTH:
        raise SpecError(f"{field}: expression longer than {MAX_LENGTH} characters")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise SpecError(f"{field}: {shown!r} is not an expression ({exc.msg})") from None
    except (ValueError, RecursionError, MemoryError):
        raise SpecError(f"{field}: {shown!r} is not an expression") from None
    try:
        return _build(tree.body, names, params)
    except _Reject as exc:
        raise SpecError(f"{field}: {shown!r}: {exc}") from None
    except RecursionError:
        raise SpecError(f"{field}: {shown!r} is nested too deeply") from None


def _build(node: ast.AST, names: dict[str, int], params: dict[str, float]) -> Expr:
    if isinstance(node, ast.Constant):
        v = node.value
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise _Reject(f"{v!r} is not a number")
        value = float(v)
        if not math.isfinite(value):
            raise _Reject(f"{v!r} is not a finite float64")
        return Const(value)
    if isinstance(node, ast.Name):
        if node.id in names:
            return Var(names[node.id], node.id)
        if node.id in params:
            return Const(params[node.id])
        if node.id in FUNCTIONS:
            raise _Reject(f"{node.id} is a function: call it, {node.id}(...)")
        known = ", ".join([*names, *params])
        raise _Reject(f"unknown name {node.id!r} (known: {known})")
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        inner = _build(node.operand, names, params)
        return neg(inner) if isinstance(node.op, ast.USub) else inner
    if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
        return _BINARY[type(node.op)](_build(node.left, names, params), _build(node.right, names, params))
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Pow):
        return Pow(_build(node.left, names, params), _exponent(node.right))
    if isinstance(node, ast.Call):
        if isinstance(node.func, ast.Attribute):
            raise _Reject(f"attribute access (.{node.func.attr}) is not allowed")
        if not isinstance(node.func, ast.Name):
            raise _Reject("only the functions " + ", ".join(FUNCTIONS) + " may be called")
        fn = node.func.id
        if fn not in FUNCTIONS:
            raise _Reject(f"{fn}() is not allowed (allowed: {', '.join(FUNCTIONS)})")
        if node.keywords or len(node.args) != 1 or isinstance(node.args[0], ast.Starred):
            raise _Reject(f"{fn}() takes exactly one argument")
        return Call(fn, _build(node.args[0], names, params))
    if isinstance(node, ast.Attribute):
        raise _Reject(f"attribute access (.{node.attr}) is not allowed")
    if isinstance(node, ast.BinOp):
        raise _Reject(f"the operator {type(node.op).__name__} is not allowed (allowed: + - * / and ** n)")
    raise _Reject(f"{type(node).__name__} is not allowed in an expression")


def _exponent(node: ast.AST) -> int:
    """The integer n of x ** n: a literal, optionally negated."""
    sign = 1
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        sign = -1 if isinstance(node.op, ast.USub) else 1
        node = node.operand
    if isinstance(node, ast.Constant) and isinstance(node.value, int) and not isinstance(node.value, bool):
        n = sign * node.value
        if abs(n) > MAX_POWER:
            raise _Reject(f"the exponent {n} is out of range (|n| <= {MAX_POWER})")
        return n
    raise _Reject("** takes an integer literal exponent (x ** 2); write sqrt(x) for x ** 0.5")


# ------------------------------------------------------------------------------------ the plant
@dataclass(frozen=True)
class Dynamics:
    """x+ = f(x, u) (discrete) or dx/dt = f(x, u) (continuous, sampled with the input held).

    exprs: n expressions over z = [x (n), u (m)]; texts: as written; continuous: dx, not x_next.
    """

    exprs: tuple[Expr, ...]
    texts: tuple[str, ...]
    n: int
    m: int
    continuous: bool = False
    dt: float | None = None
    names: tuple[str, ...] = ()  # of z = [x, u]: the state names, then u0..u{m-1}

    def field(self, i: int) -> str:
        """The spec field of expression i: 'plant.dynamics.x_next[i]'."""
        return f"plant.dynamics.{'dx' if self.continuous else 'x_next'}[{i}]"

    def __call__(self, x, u):
        """f for a batch: x (..., n), u (..., m) numpy arrays or torch tensors -> (..., n)."""
        xp = np if isinstance(x, np.ndarray) else _torch()
        z = [x[..., i] for i in range(self.n)] + [u[..., j] for j in range(self.m)]
        zero = x[..., 0] * 0.0
        return xp.stack([e.eval(z, xp) + zero for e in self.exprs], -1)

    def sampled(self, x, u):
        """The state after one sample: f itself (discrete), or dx = f(x, u) over dt with u held,
        by RK4 in SUBSTEPS steps (a simulation, never a proof: certificates refuse dx)."""
        if not self.continuous:
            return self(x, u)
        h = self.dt / SUBSTEPS
        for _ in range(SUBSTEPS):
            k1 = self(x, u)
            k2 = self(x + 0.5 * h * k1, u)
            k3 = self(x + 0.5 * h * k2, u)
            k4 = self(x + h * k3, u)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x

    def interval(self, z: list[Interval]) -> list[Interval]:
        """An enclosure of f over the box z (n + m Intervals), outward rounded."""
        return [e.eval(z, INTERVAL) for e in self.exprs]

    @cached_property
    def jacobian_exprs(self) -> list[list[Expr]]:
        """df_i/dz_k, n x (n + m) expressions (ZERO where the derivative vanishes identically)."""
        return [[e.diff(k) for k in range(self.n + self.m)] for e in self.exprs]

    def jacobian(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(df/dx (n x n), df/du (n x m)) at one point, in float64."""
        z = [np.float64(v) for v in (*x, *u)]
        with np.errstate(all="ignore"):  # a pole gives inf or nan, which the caller reports
            J = np.array([[float(d.eval(z, np)) for d in row] for row in self.jacobian_exprs])
        return J[:, : self.n], J[:, self.n :]


def _torch():
    import torch

    return torch


def parse_dynamics(raw, state_names: tuple[str, ...], m: int, *, continuous: bool, dt: float | None) -> Dynamics:
    """`plant.dynamics` of a spec: {x_next: [...]} or {dx: [...]} and optional params."""
    if not isinstance(raw, dict):
        raise SpecError("plant.dynamics: expected a mapping with x_next (or dx) and optional params")
    unknown = sorted(set(raw) - {"x_next", "dx", "params", "controls"})
    if unknown:
        raise SpecError(f"plant.dynamics: unknown key {unknown[0]!r} (expected x_next or dx, and params)")
    key = "dx" if continuous else "x_next"
    other = "x_next" if continuous else "dx"
    if other in raw:
        why = "continuous: true" if continuous else "a discrete-time plant (continuous: true for dx)"
        raise SpecError(f"plant.dynamics.{other}: not for {why}; give {key}")
    if key not in raw:
        raise SpecError(f"plant.dynamics: expected {key}, a list of {len(state_names)} expressions")
    exprs_raw = raw[key]
    n = len(state_names)
    if not isinstance(exprs_raw, list):
        raise SpecError(f"plant.dynamics.{key}: expected a list of {n} expressions")
    if len(exprs_raw) != n:
        raise SpecError(f"plant.dynamics.{key}: expected {n} expressions (one per state), got {len(exprs_raw)}")
    names: dict[str, int] = {}
    for i, name in enumerate((*state_names, *(f"u{j}" for j in range(m)))):
        if not _NAME.match(name):
            raise SpecError(f"plant.state_names: {name!r} cannot be used in plant.dynamics (not a plain name)")
        if name in FUNCTIONS:
            raise SpecError(f"plant.state_names: {name!r} is a function name, rename the state")
        if name in names:
            raise SpecError(f"plant.dynamics: the name {name!r} is both a state and a control")
        names[name] = i
    params = _params(raw.get("params", {}), names)
    exprs = tuple(
        parse_expression(text, names, params, f"plant.dynamics.{key}[{i}]") for i, text in enumerate(exprs_raw)
    )
    return Dynamics(exprs=exprs, texts=tuple(exprs_raw), n=n, m=m, continuous=continuous, dt=dt, names=tuple(names))


def _params(raw, names: dict[str, int]) -> dict[str, float]:
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise SpecError("plant.dynamics.params: expected a mapping name: number")
    out = {}
    for key, value in raw.items():
        field = f"plant.dynamics.params.{key}"
        if not isinstance(key, str) or not _NAME.match(key):
            raise SpecError(f"plant.dynamics.params: {key!r} is not a plain name")
        if key in names:
            raise SpecError(f"{field}: the name is a state or a control")
        if key in FUNCTIONS:
            raise SpecError(f"{field}: the name is a function")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(float(value)):
            raise SpecError(f"{field}: expected a finite number, got {value!r:.40}")
        out[key] = float(value)
    return out
