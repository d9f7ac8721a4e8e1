"""The true nonlinear plant of a spec (`simulator:`), for attacks, Monte Carlo and `learn`.

    simulator: cartpole                       the built-in cart-pole of Appendix B
    simulator: package.module:function        your own step, importable from the spec's folder
    simulator: path/to/model.py:function      your own step, in a file relative to the spec

Your function is one step of the true plant, x+ = f(x, u), on numpy float64 arrays:
x (N, n), u (N, m) -> (N, n), N states at once (a batch). The spec's B_w w is added to it, as
on the built-in simulator. nncert imports and runs it only to simulate (`attack --plant
nonlinear`, `montecarlo --plant nonlinear`, `learn`); `certify` never imports it, since a
certificate is about the linear model. A function that does not import, raises, or returns the
wrong shape or non-finite numbers on a probe is refused with a SpecError naming it.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, cast

import numpy as np

from nncert_cli.errors import SpecError
from nncert_cli.loop import cartpole

__all__ = ["load_step"]

if TYPE_CHECKING:
    from importlib.abc import Loader
    from importlib.machinery import ModuleSpec

BUILT_IN = ("cartpole",)

StepXU = Callable[[np.ndarray, np.ndarray], np.ndarray]


def load_step(
    simulator: str, n: int, m: int, *, base_dir: Path | None = None, probe: np.ndarray | None = None
) -> StepXU:
    """x+ = f(x, u) for batches, checked on a probe state (default 0) with u = 0."""
    if simulator == "cartpole":
        if (n, m) != (4, 1):
            raise SpecError(f"simulator cartpole: expects 4 states and 1 control, the plant has {n} and {m}")

        def step(x, u):
            return cartpole.step(x, u[..., 0])

        return step
    fn = _import(simulator, base_dir)
    x = np.zeros((1, n)) if probe is None else np.asarray(probe, dtype=np.float64).reshape(1, n)
    check_step(simulator, fn, x, np.zeros((1, m)))
    return fn


def check_step(name: str, fn: StepXU, x: np.ndarray, u: np.ndarray) -> None:
    """One call on (x (N, n), u (N, m)): it must return N finite states of size n."""
    try:
        out = fn(x.copy(), u.copy())
    except (Exception, SystemExit) as exc:  # a user's step may call exit()
        raise SpecError(f"simulator {name}: raised {type(exc).__name__} on a probe step ({exc})") from None
    try:
        arr = np.asarray(out, dtype=np.float64)
    except (TypeError, ValueError):
        raise SpecError(f"simulator {name}: returned {type(out).__name__}, expected an array of states") from None
    if arr.shape != x.shape:
        raise SpecError(
            f"simulator {name}: returned shape {arr.shape} for x of shape {x.shape} and u of shape {u.shape}, "
            f"expected {x.shape} (a step x (N, n), u (N, m) -> x+ (N, n))"
        )
    if not np.all(np.isfinite(arr)):
        raise SpecError(f"simulator {name}: returned non-finite states on a probe step")


def _import(simulator: str, base_dir: Path | None) -> StepXU:
    target, _, function = simulator.rpartition(":")
    if not target or not function:
        raise SpecError(f"simulator: expected package.module:function or file.py:function, got {simulator!r}")
    if target.endswith(".py"):
        path = Path(target)
        if not path.is_file():
            raise SpecError(f"simulator {simulator}: file not found: {path}")
        mod_name = f"_nncert_simulator_{abs(hash(path.resolve().as_posix()))}"
        try:
            # (a path ending in .py: the spec and its loader are never None)
            spec = cast("ModuleSpec", importlib.util.spec_from_file_location(mod_name, path))
            module = importlib.util.module_from_spec(spec)
            sys.modules[mod_name] = module
            cast("Loader", spec.loader).exec_module(module)
        except (Exception, SystemExit) as exc:  # a user's file may call exit() at import
            sys.modules.pop(mod_name, None)
            raise SpecError(f"simulator {simulator}: cannot import {path.name} ({type(exc).__name__}: {exc})") from None
    else:
        added = base_dir is not None and str(base_dir) not in sys.path
        if added:
            sys.path.insert(0, str(base_dir))
        try:
            module = importlib.import_module(target)
        except (Exception, SystemExit) as exc:  # a user's file may call exit() at import
            raise SpecError(f"simulator {simulator}: cannot import {target} ({type(exc).__name__}: {exc})") from None
        finally:
            if added:
                sys.path.remove(str(base_dir))
    fn = getattr(module, function, None)
    if not callable(fn):
        raise SpecError(f"simulator {simulator}: {target} has no function {function!r}")
    return fn
