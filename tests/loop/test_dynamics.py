"""plant.dynamics: the safe parser, numpy/torch/interval evaluation and the symbolic Jacobian.

Reference values come from outside the module: Python's own evaluation of the generated
expressions (math functions), mpmath at 60 digits (interval enclosures, derivatives by
high-precision numerical differentiation), and the cart-pole simulator of Appendix B.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import mpmath
import numpy as np
import pytest
import torch
import yaml

from nncert_cli import api
from nncert_cli.bounds.interval import Interval
from nncert_cli.errors import SpecError
from nncert_cli.loop import cartpole
from nncert_cli.loop.dynamics import INTERVAL, parse_dynamics

ROOT = Path(__file__).resolve().parents[2]
mpmath.mp.dps = 60


class MP:
    """mpmath as an evaluation namespace for the expression trees."""

    sin, cos, tan, exp, log, sqrt, tanh, sign = (
        mpmath.sin,
        mpmath.cos,
        mpmath.tan,
        mpmath.exp,
        mpmath.log,
        mpmath.sqrt,
        mpmath.tanh,
        mpmath.sign,
    )
    abs = staticmethod(mpmath.fabs)


def random_expression(rng: np.random.Generator, names: list[str], depth: int) -> str:
    """A random expression over `names`, defined and moderate for arguments in [-1, 1]."""
    if depth == 0 or rng.random() < 0.2:
        if rng.random() < 0.7:
            return str(rng.choice(names))
        return repr(round(float(rng.normal()), 3))
    a = random_expression(rng, names, depth - 1)
    b = random_expression(rng, names, depth - 1)
    forms = [
        f"({a} + {b})",
        f"({a} - {b})",
        f"({a} * {b})",
        f"({a} / (2 + ({b})**2))",
        f"sin({a})",
        f"cos({a})",
        f"tanh({a})",
        f"exp(tanh({a}))",
        f"log(1.5 + tanh({a}))",
        f"sqrt(1 + ({a})**2)",
        f"tan(0.5*tanh({a}))",
        f"abs({a})",
        f"({a})**3",
        f"1/(1 + ({a})**2)**2",
    ]
    return forms[rng.integers(len(forms))]


def _python_value(text: str, env: dict[str, float]) -> float:
    """The test's own evaluation of a generated expression (these strings are ours, not input)."""
    fns = {f: getattr(math, f) for f in ("sin", "cos", "tan", "exp", "log", "sqrt", "tanh")}
    return eval(text, {"__builtins__": {}, "abs": abs, **fns}, env)  # noqa: S307 - test-generated text


def _dynamics(texts, names=("a", "b"), m=1, params=None):
    raw = {"x_next": list(texts), **({"params": params} if params else {})}
    return parse_dynamics(raw, tuple(names), m, continuous=False, dt=None)


@pytest.mark.parametrize("seed", range(6))
def test_numpy_torch_and_python_agree_on_random_expressions(seed):
    rng = np.random.default_rng(seed)
    texts = [random_expression(rng, ["a", "b", "u0"], 4) for _ in range(2)]
    dyn = _dynamics(texts)
    x = rng.uniform(-1, 1, size=(50, 2))
    u = rng.uniform(-1, 1, size=(50, 1))
    got = dyn(x, u)
    want = np.array([[_python_value(t, {"a": xi[0], "b": xi[1], "u0": ui[0]}) for t in texts] for xi, ui in zip(x, u)])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    got_t = dyn(torch.from_numpy(x), torch.from_numpy(u)).numpy()
    np.testing.assert_allclose(got_t, got, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("seed", range(8))
def test_interval_evaluation_encloses_mpmath_on_random_expressions(seed):
    rng = np.random.default_rng(100 + seed)
    texts = [random_expression(rng, ["a", "b", "u0"], 4) for _ in range(2)]
    dyn = _dynamics(texts)
    for _ in range(5):
        c = rng.uniform(-1, 1, size=3)
        r = np.abs(rng.normal(size=3)) * 10.0 ** rng.integers(-8, 0)
        box = [Interval(np.array(ci - ri), np.array(ci + ri)) for ci, ri in zip(c, r)]
        enclosure = dyn.interval(box)
        for _ in range(8):
            z = [mpmath.mpf(float(v)) for v in rng.uniform(c - r, c + r)]
            for e, iv in zip(dyn.exprs, enclosure):
                exact = e.eval(z, MP)
                assert mpmath.mpf(float(iv.lo)) <= exact <= mpmath.mpf(float(iv.hi)), (e, z, iv)


@pytest.mark.parametrize("seed", range(6))
def test_symbolic_jacobian_matches_mpmath_derivatives(seed):
    rng = np.random.default_rng(200 + seed)
    texts = [random_expression(rng, ["a", "b", "u0"], 3) for _ in range(2)]
    dyn = _dynamics(texts)
    z0 = [mpmath.mpf(float(v)) for v in rng.uniform(-0.9, 0.9, size=3)]
    for i, row in enumerate(dyn.jacobian_exprs):
        for k, d in enumerate(row):

            def f(t, i=i, k=k):
                z = list(z0)
                z[k] = t
                return dyn.exprs[i].eval(z, MP)

            if any(mpmath.fabs(v) < mpmath.mpf("1e-6") for v in z0) and "abs" in texts[i]:
                continue  # |.| has no derivative at 0
            want = mpmath.diff(f, z0[k])
            got = d.eval(z0, MP)
            assert mpmath.fabs(got - want) <= mpmath.mpf("1e-20") * (1 + mpmath.fabs(want)), (texts[i], k)


def test_structurally_zero_derivatives_are_exactly_zero():
    dyn = _dynamics(["a + 0.1*b", "b + 0.1*sin(a) + 0.1*u0"])
    assert [str(d) for d in dyn.jacobian_exprs[0]] == ["1.0", "0.1", "0.0"]
    J = dyn.jacobian_exprs[1]
    assert str(J[1]) == "1.0" and str(J[2]) == "0.1"


def test_cartpole_expressions_agree_with_the_simulator():
    spec = api.load(ROOT / "specs/cartpole.yaml")
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, 4)) * [1.0, 2.0, 1.0, 3.0]
    u = rng.normal(size=(2000, 1)) * 10.0
    np.testing.assert_allclose(spec.dynamics(x, u), cartpole.step(x, u[:, 0]), rtol=1e-13, atol=1e-13)
    # The shipped default spec carries the same dynamics, and their Jacobian at 0 is the spec's A, B.
    default = api.load(None)
    np.testing.assert_array_equal(default.dynamics(x, u), spec.dynamics(x, u))
    A, B = spec.dynamics.jacobian(np.zeros(4), np.zeros(1))
    np.testing.assert_allclose(A, spec.plant.A, atol=1e-15)
    np.testing.assert_allclose(B, spec.plant.B, atol=1e-15)


def test_linear_model_defaults_to_the_jacobian_at_the_origin():
    raw = yaml.safe_load((ROOT / "specs/pendulum.yaml").read_text())
    spec = api.load(raw | {"policy": {**raw["policy"], "file": str(ROOT / "examples/pendulum/lqr_clone.pt")}})
    np.testing.assert_allclose(spec.plant.A, [[1.0, 0.05], [0.05 * 9.81, 1.0 - 0.05 * 0.1]], rtol=1e-15)
    np.testing.assert_allclose(spec.plant.B, [[0.0], [0.05]], rtol=1e-15)


BAD = [
    ("unknown name", "a + bogus", "unknown name 'bogus'"),
    ("call not allowed", "a + floor(b)", "floor() is not allowed"),
    ("import", "__import__('os').system('true')", "attribute access"),
    ("attribute", "a.real", "attribute access (.real)"),
    ("method call", "np.sin(a)", "attribute access (.sin)"),
    ("two arguments", "sin(a, b)", "takes exactly one argument"),
    ("keyword", "sin(x=a)", "takes exactly one argument"),
    ("float power", "a**0.5", "integer literal exponent"),
    ("variable power", "a**b", "integer literal exponent"),
    ("comparison", "a < b", "Compare is not allowed"),
    ("lambda", "(lambda: 1)()", "only the functions"),
    ("syntax", "a +* b", "is not an expression"),
    ("string", "'a'", "is not a number"),
    ("subscript", "a[0]", "Subscript is not allowed"),
    ("function as a name", "sin + a", "sin is a function"),
]


@pytest.mark.parametrize("what, text, message", BAD, ids=[b[0] for b in BAD])
def test_bad_expressions_name_the_expression(what, text, message):
    with pytest.raises(SpecError) as info:
        _dynamics(["a", text])
    msg = str(info.value)
    assert "\n" not in msg and "plant.dynamics.x_next[1]" in msg and message in msg, msg


def test_wrong_count_and_bad_params():
    with pytest.raises(SpecError, match=r"expected 2 expressions \(one per state\), got 1"):
        _dynamics(["a"])
    with pytest.raises(SpecError, match="params.k: expected a finite number"):
        _dynamics(["a", "b"], params={"k": "two"})
    with pytest.raises(SpecError, match="the name is a state or a control"):
        _dynamics(["a", "b"], params={"a": 1.0})
    with pytest.raises(SpecError, match="not for a discrete-time plant"):
        parse_dynamics({"dx": ["a", "b"]}, ("a", "b"), 1, continuous=False, dt=None)


@pytest.mark.parametrize(
    "text, message",
    [
        ("omega + u0 + __import__('os').getcwd()", "attribute access"),
        ("omega + u0 + gravity", "unknown name 'gravity'"),
        ("omega + u0 + print(1)", "print() is not allowed"),
    ],
)
def test_cli_bad_expression_is_one_line_and_exit_2(tmp_path, text, message):
    raw = yaml.safe_load((ROOT / "specs/pendulum.yaml").read_text())
    raw["policy"]["file"] = str(ROOT / "examples/pendulum/lqr_clone.pt")
    raw["plant"]["dynamics"]["x_next"][1] = text
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(raw))
    out = subprocess.run(
        [sys.executable, "-m", "nncert_cli", "certify", str(path), "--plant", "nonlinear"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "plant.dynamics.x_next[1]" in lines[0] and message in lines[0], out.stderr


def test_interval_namespace_constants_are_point_intervals():
    dyn = _dynamics(["a", "b + sin(0.5)"])
    iv = dyn.exprs[1].eval([Interval(np.array(0.0), np.array(0.0))] * 3, INTERVAL)
    assert iv.lo < np.sin(0.5) < iv.hi or iv.lo <= np.sin(0.5) <= iv.hi
    assert mpmath.mpf(float(iv.lo)) <= mpmath.sin(mpmath.mpf(0.5)) <= mpmath.mpf(float(iv.hi))
