"""The YAML spec (format v1, docs/spec.md): user files turned into a checked `Spec`.

Every check happens here, once; messages name the field and what was expected. Unknown keys
are errors. Values are converted to physical units on load: limits, the initial set and noise
bounds are given in each component's unit (`units.x`, `units.y`, `units.w`, `units.u`, or the
single `units.scale` for every x, y and w quantity), u limits by default in the policy's output
units; the attack level in the unit of each attacked channel.
"""

from __future__ import annotations

import math
import os
import re
import sys
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

import numpy as np
import yaml

from nncert_cli.errors import ArgumentError, SpecError, require_file
from nncert_cli.loop.dynamics import Dynamics, parse_dynamics
from nncert_cli.loop.initial import InitialSet
from nncert_cli.loop.plant import Plant, as_matrix, make_plant
from nncert_cli.loop.problem import Combination, Limits, Problem
from nncert_cli.policy.activations import Activation, parse_activation
from nncert_cli.policy.network import Policy, Quantiser, make_policy
from nncert_cli.policy.readers.contents import PolicyFile, check_chain
from nncert_cli.policy.readers.files import read_policy
from nncert_cli.policy.readers.vecnormalize import VecNormalize, in_front, read_vec_normalize
from nncert_cli.spec.matrices import discretise, read_matrix
from nncert_cli.spec.targets import SIGNALS, label, parse_target, signal_sizes
from nncert_cli.spec.units import Unit, parse_unit
from nncert_cli.types import Vector

__all__ = ["Spec", "TOP_KEYS", "default_spec_path", "load_spec", "read_spec_yaml", "spec_from_dict"]

SCHEMA = 1
# The top-level keys, in the order of docs/spec.md (a written spec follows it).
TOP_KEYS = (
    "nncert",
    "name",
    "units",
    "plant",
    "uncertainty",
    "limits",
    "attack",
    "initial",
    "watch",
    "simulator",
    "policy",
    "certify",
    "data",
)
_MATRICES = ("A", "B", "B_w", "B_d", "C", "D_w", "C_a", "D_au", "D_aw")
_PLANT = {"state_names", "continuous", "dt", "offset", "dynamics", *_MATRICES}
_POLICY = {"file", "key", "activation", "batchnorm_eps", "vec_normalize", "input", "output", "K_d"}
SIMULATORS = ("cartpole",)  # built in; any other simulator is `package.module:function` or `file.py:function`
_SIMULATOR = re.compile(
    r"^(?:(?P<file>[^:]+\.py)|(?P<module>[A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)*))"
    r":(?P<function>[A-Za-z_][A-Za-z0-9_]*)$"
)
IN_MEMORY = Path("<in-memory policy>")  # Spec.policy_file of a policy given as arrays, not a file


@dataclass(frozen=True)
class Spec:
    """A loaded spec: the physical Problem plus what the CLI needs to talk in the spec's units."""

    name: str
    problem: Problem
    scale: float  # physical value of one spec unit (`units.scale`): the default for w, x and y
    unit: str
    state_names: tuple[str, ...]
    watch: tuple[str, int]  # (signal, index), e.g. ('x', 2)
    policy_file: Path
    simulator: str | None  # the true nonlinear plant: 'cartpole', 'package.module:function' or 'file.py:function'
    path: Path | None = None
    # Per component: {'x': (n,), 'y': (p,), 'w': (q,), 'u': (m,)} Units; None: `scale` for x, y, w, 1 for u.
    units: dict[str, tuple[Unit, ...]] | None = None
    w_ref: float | None = None  # physical value of one unit of the attack level (default: scale)
    noise_channels: tuple[int, ...] = ()  # channels of w with a fixed noise bound (not scaled by w_inf)
    continuous: dict | None = None  # {'dt': ..., 'A': ..., ...} the continuous-time model, when given so
    dynamics: Dynamics | None = None  # the true nonlinear plant as expressions (`plant.dynamics`)

    @property
    def plant(self) -> Plant:
        return self.problem.plant

    @property
    def policy(self) -> Policy:
        return self.problem.policy

    @property
    def level_unit(self) -> float:
        """Physical value of one unit of the attack level w_inf."""
        return self.scale if self.w_ref is None else self.w_ref

    @property
    def w_inf(self) -> float:
        """The attack level in spec units."""
        return self.problem.w_inf / self.level_unit

    @property
    def uniform_units(self) -> bool:
        """True when every x, y and w quantity is in the one unit `scale` (the format before units.x)."""
        return self.units is None

    def scales(self, signal: str) -> Vector:
        """Physical value of one spec unit of each component of signal ('x', 'y', 'w', 'u'; 'z',
        the combination limits, are in spec units already: their rows carry the states' units)."""
        if signal == "z":
            return np.ones(len(self.problem.limits.z))
        if self.units is None:
            size = {"x": self.plant.n, "y": self.plant.p, "w": self.plant.q, "u": self.plant.m}[signal]
            return np.full(size, 1.0 if signal == "u" else self.scale)
        return np.array([u.scale for u in self.units[signal]])

    def unit_names(self, signal: str) -> list[str]:
        if signal == "z":
            return ["spec units"] * len(self.problem.limits.z)
        if self.units is None:
            size = {"x": self.plant.n, "y": self.plant.p, "w": self.plant.q, "u": self.plant.m}[signal]
            return ["policy units" if signal == "u" else self.unit] * size
        return [u.name for u in self.units[signal]]

    @property
    def watch_unit(self) -> str:
        """The unit name of the watched component (limits and bounds on it are in this unit)."""
        signal, index = self.watch
        if signal == "z":
            return "spec units"
        return self.unit if self.units is None else self.units[signal][index].name

    @property
    def combination_names(self) -> list[str]:
        """The names of the limits on combinations of the states (targets 'z')."""
        return [c.name for c in self.problem.limits.z]

    def label(self, target) -> str:
        """A target's name: a state's, x[i], y[i], u[i] or a combination limit's (target.label)."""
        return label(target, self.state_names, self.combination_names)

    @property
    def level_name(self) -> str:
        """The unit name of the attack level: that of the attacked channels."""
        if self.units is None:
            return self.unit
        names = [u.name for j, u in enumerate(self.units["w"]) if j not in self.noise_channels]
        return ", ".join(dict.fromkeys(names)) or self.unit

    def unit_of(self, signal: str, index: int | None = None) -> float:
        """Physical value of one spec unit of signal[index] (index may be left out only when the
        signal's components share one unit)."""
        if index is not None:
            return float(self.scales(signal)[index])
        values = self.scales(signal)
        if values.size and np.any(values != values[0]):
            raise ValueError(f"the components of {signal} have different units: give the index")
        return float(values[0]) if values.size else (1.0 if signal == "u" else self.scale)

    def to_units(self, signal: str, value) -> np.ndarray:
        """A physical vector of signal ((..., size)) in the spec's units."""
        return np.asarray(value) / self.scales(signal)

    def with_w(self, w_inf: float) -> Spec:
        """The same spec at attack level w_inf (spec units); noise bounds stay as they are."""
        level = _argument("w_inf", _nonneg, w_inf)
        return replace(self, problem=replace(self.problem, w_inf=_physical("w_inf", level, self.level_unit, True)))

    def with_limit(self, value: float, watch: tuple[str, int] | None = None) -> Spec:
        """The same spec with the limit on the watched component set to `value` (spec units)."""
        signal, index = watch or self.watch
        if signal == "z":
            raise ArgumentError("x_lim", "a limit on a combination is set in the spec (limits.z), not by --xlim")
        limits = self.problem.limits
        level = _argument("x_lim", _positive, value, f" (the limit on {signal}[{index}])")
        physical = _physical("x_lim", level, self.unit_of(signal, index), True)
        return replace(self, problem=replace(self.problem, limits=limits.with_symmetric(signal, index, physical)))

    def watch_label(self) -> str:
        return self.label(self.watch)


def default_spec_path() -> Path:
    """The shipped cart-pole spec, packaged with nncert."""
    return Path(str(resources.files("nncert_cli") / "data" / "cartpole.yaml"))


# libyaml's parser when PyYAML was built with it (30x faster on a spec with 100x100 matrices);
# the constructor and resolver are the same Python classes either way, so the checks below
# (duplicate keys, YAML 1.2 floats, plain data only) apply to both. A malformed file is parsed
# again by the pure-Python loader, so the error message (and its line) does not depend on libyaml.
class _PySpecLoader(yaml.SafeLoader):
    """A safe loader (plain data only) that also reads YAML 1.2 floats such as 1e-3 and 1e400
    (YAML 1.1, and so plain safe_load, reads them as strings, and `eps: 1e-6` would be refused as
    not a number) and refuses duplicate keys."""


class _SpecLoader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):
    """The same loader on libyaml's parser (when present)."""


def _construct_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode, deep: bool = False):
    # YAML lets a repeated key silently overwrite the first; in a spec that hides a mistake.
    seen = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=True)
        if key in seen:
            raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key!r}", key_node.start_mark)
        try:
            seen.add(key)
        except TypeError:  # an unhashable key: the base constructor reports it
            pass
    return yaml.constructor.SafeConstructor.construct_mapping(loader, node, deep=deep)


for _loader in (_SpecLoader, _PySpecLoader):
    _loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
    _loader.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
        list("-+0123456789"),
    )


def load_spec(path: str | Path) -> Spec:
    """Read and check the spec at `path`; its policy file is resolved against its folder."""
    path = Path(path)
    return spec_from_dict(read_spec_yaml(path), base_dir=path.parent, path=path)


def read_spec_yaml(path: str | Path):
    """The parsed YAML of a spec file (plain data, never objects), or a SpecError naming why not."""
    path = Path(path)
    require_file(path, "spec file", SpecError)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(f"{path}: cannot read the spec ({type(exc).__name__})") from None
    try:
        try:
            raw = yaml.load(text, Loader=_SpecLoader)  # a safe loader: plain data only, never objects
        except yaml.YAMLError:
            raw = yaml.load(text, Loader=_PySpecLoader)  # the reference parser names the problem
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or getattr(exc, "reason", None) or "syntax error"
        raise SpecError(f"{path}: malformed YAML{where}: {problem}") from None
    except RecursionError:
        raise SpecError(f"{path}: malformed YAML: nested too deeply") from None
    if raw is None:
        raise SpecError(f"{path}: the spec is empty")
    return raw


def spec_from_dict(raw, *, base_dir: Path, path: Path | None = None, network: PolicyFile | None = None) -> Spec:
    """Build a Spec from parsed YAML; the policy file (and matrix files) resolve against base_dir.

    network: the policy in memory (its layers and, where known, activations) instead of
    `policy.file` (which is then optional, and not read); the spec's policy input/output maps
    and `activation` apply to it as to a file."""
    _mapping("spec", raw, set(TOP_KEYS), required={"plant"} if network is not None else {"plant", "policy"})
    version = raw.get("nncert", SCHEMA)
    if isinstance(version, bool) or version != SCHEMA:
        raise SpecError(f"nncert: unsupported spec format version {version!r} (this nncert reads {SCHEMA})")
    name = str(raw.get("name", path.stem if path else "spec"))
    units_raw = _mapping("units", raw.get("units", {}), {"scale", "name", *_UNIT_SIGNALS})
    scale = _positive("units.scale", units_raw.get("scale", 1.0))
    unit = str(units_raw.get("name", "physical units" if scale == 1.0 else f"x {scale:g}"))

    with_dynamics = isinstance(raw["plant"], dict) and "dynamics" in raw["plant"]
    plant_raw = _mapping("plant", raw["plant"], _PLANT, required=set() if with_dynamics else {"A", "B"})
    unc = _mapping("uncertainty", raw.get("uncertainty", {}), {"Gamma"})
    matrices = {
        k: read_matrix(f"plant.{k}" if isinstance(v, dict) else k, v, Path(base_dir))
        for k, v in plant_raw.items()
        if k in _MATRICES
    }
    dynamics = None
    if "dynamics" in plant_raw:
        dynamics = _dynamics(plant_raw, matrices)
        if "A" not in matrices or "B" not in matrices:
            # The linear model defaults to the Jacobian of the dynamics at the origin.
            A0, B0 = dynamics.jacobian(np.zeros(dynamics.n), np.zeros(dynamics.m))
            if not (np.all(np.isfinite(A0)) and np.all(np.isfinite(B0))):
                raise SpecError("plant.dynamics: the Jacobian at the origin is not finite: give A and B")
            matrices.setdefault("A", A0)
            matrices.setdefault("B", B0)
    gamma = unc.get("Gamma")
    if isinstance(gamma, dict):
        gamma = read_matrix("uncertainty.Gamma", gamma, Path(base_dir))
    offset = plant_raw.get("offset")
    if isinstance(offset, dict):
        offset = read_matrix("plant.offset", offset, Path(base_dir))
    continuous = None
    if "dt" in plant_raw and not plant_raw.get("continuous", False):
        raise SpecError("plant.dt: only a continuous-time plant (continuous: true) takes a sample time")
    if plant_raw.get("continuous", False) is not False:
        if plant_raw["continuous"] is not True:
            raise SpecError(f"plant.continuous: expected true or false, got {plant_raw['continuous']!r:.40}")
        if "dt" not in plant_raw:
            raise SpecError("plant.dt: a continuous-time plant needs the sample time dt (seconds)")
        dt = _positive("plant.dt", plant_raw["dt"])
        checked = make_plant(**matrices, Gamma=gamma, offset=offset)  # shapes checked on the model as written
        continuous = {"dt": dt, **{k: getattr(checked, k) for k in ("A", "B", "B_w", "B_d", "offset")}}
        matrices.update(discretise(checked, dt))
        offset = matrices.pop("offset", None)
    plant = make_plant(**matrices, Gamma=gamma, offset=offset)
    state_names = _state_names(plant_raw.get("state_names"), plant.n)
    units = _units(units_raw, plant, state_names, Unit(scale, unit))
    sizes = {"x": plant.n, "y": plant.p, "w": plant.q, "u": plant.m}
    scales = {
        s: np.full(size, 1.0 if s == "u" else scale) if units is None else np.array([u.scale for u in units[s]])
        for s, size in sizes.items()
    }

    limits = _limits(raw.get("limits", {}), plant, state_names, scales)
    attack = _mapping("attack", raw.get("attack", {}), {"w_inf", "noise"})
    w_level = _nonneg("attack.w_inf", attack.get("w_inf", 0.0))
    noise = _noise(attack.get("noise"), plant, scales["w"])
    w_ref, w_dir, w_fixed = _attack_channels(units, noise, scales["w"])
    w_inf = _physical("attack.w_inf", w_level, scale if w_ref is None else w_ref)
    watch = _watch(raw.get("watch"), limits, state_names, plant)
    initial = _initial(raw.get("initial"), plant, state_names, scales["x"], limits)

    if network is None:
        policy_raw = _mapping("policy", raw["policy"], _POLICY, required={"file"})
        policy_file = Path(base_dir) / _string("policy.file", policy_raw["file"])
    else:
        policy_raw = _mapping("policy", raw.get("policy", {}), _POLICY)
        policy_file = IN_MEMORY
    policy = _policy(policy_raw, policy_file, plant, network, base_dir=Path(base_dir))
    K_d = None
    if "K_d" in policy_raw:
        K_d = as_matrix("policy.K_d", policy_raw["K_d"])
        if K_d.shape != (plant.m, plant.p):
            hint = (
                " (a flat list is a column: write one row per control, [[...]])"
                if K_d.shape == (plant.p, plant.m)
                else ""
            )
            raise SpecError(f"policy.K_d: expected {plant.m}x{plant.p}, got {K_d.shape[0]}x{K_d.shape[1]}{hint}")

    cert = _mapping("certify", raw.get("certify", {}), {"max_iter", "eps", "equilibrium", "start"})
    max_iter = cert.get("max_iter", 200)
    if not isinstance(max_iter, int) or isinstance(max_iter, bool) or max_iter < 1:
        raise SpecError(f"certify.max_iter: expected a positive integer, got {max_iter!r}")
    eps = _positive("certify.eps", cert.get("eps", 1e-6))
    mode = cert.get("equilibrium", "auto")
    if mode not in ("auto", "zero"):
        raise SpecError(f"certify.equilibrium: expected 'auto' or 'zero', got {mode!r}")
    start = None
    if "start" in cert:  # where the equilibrium search starts: {state: value} or a full list, spec units
        value = cert["start"]
        if isinstance(value, dict):
            start = np.zeros(plant.n)
            for k, v in value.items():
                i = _component("certify.start", k, plant.n, state_names)
                start[i] = _number(f"certify.start.{k}", v)
        else:
            start = _vector("certify.start", value, plant.n)
        start = start * scales["x"]
    simulator = _simulator(raw.get("simulator"), base_dir)
    if "data" in raw and not isinstance(raw["data"], dict):
        raise SpecError("data: expected a mapping (a summary of the data a model was learned from)")

    problem = Problem(
        plant=plant,
        policy=policy,
        limits=limits,
        w_inf=w_inf,
        K_d=K_d,
        max_iter=max_iter,
        eps=eps,
        equilibrium=mode,
        equilibrium_start=start,
        initial=initial,
        w_dir=w_dir,
        w_fixed=w_fixed,
    )
    return Spec(
        name=name,
        problem=problem,
        scale=scale,
        unit=unit,
        state_names=state_names,
        watch=watch,
        policy_file=policy_file,
        simulator=simulator,
        path=path,
        units=units,
        w_ref=w_ref,
        noise_channels=tuple(sorted(noise)),
        continuous=continuous,
        dynamics=dynamics,
    )


def _dynamics(plant_raw: dict, matrices: dict) -> Dynamics:
    """`plant.dynamics` against the state names and the number of controls (from B, or `controls`)."""
    raw = plant_raw["dynamics"]
    names = plant_raw.get("state_names")
    if "A" in matrices:
        n = as_matrix("A", matrices["A"]).shape[0]
    elif isinstance(names, list):
        n = len(names)
    else:
        raise SpecError("plant.dynamics: without A, give plant.state_names (the dynamics' variable names)")
    state_names = _state_names(names, n)
    if "B" in matrices:
        m = as_matrix("B", matrices["B"]).shape[1]
    else:
        m = _controls(raw)
    continuous = plant_raw.get("continuous", False) is True
    raw = {k: v for k, v in raw.items() if k != "controls"} if isinstance(raw, dict) else raw
    dt = _positive("plant.dt", plant_raw["dt"]) if continuous and "dt" in plant_raw else None
    return parse_dynamics(raw, state_names, m, continuous=continuous, dt=dt)


def _controls(raw) -> int:
    """The number of controls m of dynamics given without B: `controls`, else the u names used."""
    if isinstance(raw, dict) and "controls" in raw:
        m = raw["controls"]
        if not isinstance(m, int) or isinstance(m, bool) or m < 1:
            raise SpecError(f"plant.dynamics.controls: expected a positive integer, got {m!r:.40}")
        return m
    texts = []
    if isinstance(raw, dict):
        for key in ("x_next", "dx"):
            if isinstance(raw.get(key), list):
                texts += [t for t in raw[key] if isinstance(t, str)]
    used = [int(k) for t in texts for k in re.findall(r"\bu([0-9]+)\b", t)]
    if not used:
        raise SpecError("plant.dynamics: without B, give plant.dynamics.controls (the number of controls)")
    return max(used) + 1


_UNIT_SIGNALS = ("x", "y", "w", "u")


def _units(raw: dict, plant: Plant, names: tuple[str, ...], default: Unit) -> dict[str, tuple[Unit, ...]] | None:
    """Per-component units, or None when the spec gives only the single `units.scale` (every x, y
    and w quantity in that unit, u in the policy's output units: the format before units.x).

    Unlisted components: y_i takes the unit of x_k when its row of C is e_k (it measures x_k),
    else the default; w_j the unit of the measurement (or state) it enters alone with
    coefficient 1 (D_w column e_i, else B_w column e_i), else the default; u the policy's units."""
    if not any(s in raw for s in _UNIT_SIGNALS):
        return None
    sizes = {"x": plant.n, "y": plant.p, "w": plant.q, "u": plant.m}
    given = {s: _component_units(f"units.{s}", raw.get(s), sizes[s], names if s == "x" else ()) for s in sizes}
    x = tuple(given["x"].get(i, default) for i in range(plant.n))
    y = tuple(given["y"].get(i, _picked(plant.C[i], x, default)) for i in range(plant.p))
    w = []
    for j in range(plant.q):
        if j in given["w"]:
            w.append(given["w"][j])
        elif np.any(plant.D_w[:, j]):
            w.append(_picked(plant.D_w[:, j], y, default))
        else:
            w.append(_picked(plant.B_w[:, j], x, default))
    u = tuple(given["u"].get(i, Unit(1.0, "policy units")) for i in range(plant.m))
    return {"x": x, "y": y, "w": tuple(w), "u": u}


def _picked(column: np.ndarray, units: tuple[Unit, ...], default: Unit) -> Unit:
    """The unit of component k when `column` is the unit vector e_k, else the default."""
    nonzero = np.flatnonzero(column)
    if nonzero.size == 1 and column[nonzero[0]] == 1.0:
        return units[int(nonzero[0])]
    return default


def _component_units(field: str, raw, size: int, names: tuple[str, ...]) -> dict[int, Unit]:
    if raw is None:
        return {}
    if isinstance(raw, (str, int, float)) and not isinstance(raw, bool):
        unit = parse_unit(field, raw)
        return dict.fromkeys(range(size), unit)
    if isinstance(raw, list):
        if len(raw) != size:
            raise SpecError(f"{field}: expected {size} units (one per component), got {len(raw)}")
        return {i: parse_unit(f"{field}[{i}]", v) for i, v in enumerate(raw) if v is not None}
    if isinstance(raw, dict):
        return {_component(field, k, size, names): parse_unit(f"{field}.{k}", v) for k, v in raw.items()}
    raise SpecError(f"{field}: expected a unit, a list of units or a mapping (component -> unit)")


def _attack_channels(units, noise: dict[int, float], w_scale: Vector):
    """(w_ref, w_dir, w_fixed) of Problem: |w_j| <= w_inf w_dir[j] + w_fixed[j], w_inf = level * w_ref.

    Without per-channel units or noise: (None, None, None), |w_j| <= w_inf = level * scale."""
    if units is None and not noise:
        return None, None, None
    q = w_scale.size
    attacked = [j for j in range(q) if j not in noise]
    ref = w_scale[attacked]
    w_ref = float(ref[0]) if ref.size and np.all(ref == ref[0]) else 1.0
    w_dir = np.where(np.isin(np.arange(q), attacked), w_scale / w_ref, 0.0)
    w_fixed = np.zeros(q)
    for j, bound in noise.items():
        w_fixed[j] = bound
    if not noise and np.all(w_dir == 1.0):
        return w_ref, None, None
    return w_ref, w_dir, (w_fixed if noise else None)


def _noise(raw, plant: Plant, w_scale: Vector) -> dict[int, float]:
    """attack.noise: {channel: bound} (or a list with null): a sensor-noise bound, in the channel's
    unit, on channels the attack level does not scale."""
    if raw is None:
        return {}
    q = plant.q
    if isinstance(raw, list):
        if len(raw) != q:
            raise SpecError(f"attack.noise: expected {q} entries (null for an attacked channel), got {len(raw)}")
        items = [(i, v) for i, v in enumerate(raw) if v is not None]
    elif isinstance(raw, dict):
        items = [(_component("attack.noise", k, q, ()), v) for k, v in raw.items()]
    else:
        raise SpecError("attack.noise: expected a mapping {channel: bound} or a list with null entries")
    out = {}
    for j, v in items:
        out[j] = _nonneg(f"attack.noise[{j}]", v) * float(w_scale[j])
    return out


def _initial(raw, plant: Plant, names: tuple[str, ...], x_scale: Vector, limits: Limits) -> InitialSet | None:
    """initial: {box: ...} (|x[0] - x*| <= box, unlisted states start at x*) or {lower, upper}
    (x[0] in [lower, upper], absolute), in the states' units. None when absent."""
    if raw is None:
        return None
    spec = _mapping("initial", raw, {"box", "lower", "upper"})
    if ("box" in spec) == ("lower" in spec or "upper" in spec):
        raise SpecError("initial: give either box (around the equilibrium) or lower and upper (absolute)")
    n = plant.n

    def vector(field: str, value, *, full: bool) -> np.ndarray:
        if isinstance(value, list):
            if len(value) != n:
                raise SpecError(f"{field}: expected {n} entries, got {len(value)}")
            items = list(enumerate(value))
        elif isinstance(value, dict) and not full:
            items = [(_component(field, k, n, names), v) for k, v in value.items()]
        else:
            kind = "a list of numbers" if full else "a mapping like {theta: 10} or a list"
            raise SpecError(f"{field}: expected {kind} (one entry per state)")
        out = np.zeros(n)
        for i, v in items:
            out[i] = _number(f"{field}[{i}]", v)
        return out

    def physical(v: np.ndarray) -> np.ndarray:
        return v * x_scale

    if "box" in spec:
        box = vector("initial.box", spec["box"], full=False)
        if np.any(box < 0):
            i = int(np.flatnonzero(box < 0)[0])
            raise SpecError(f"initial.box[{i}]: expected a nonnegative half-width, got {box[i]:g}")
        radius = physical(box)
        # A box around x* wider than its limit's range cannot lie inside it, wherever x* is.
        over = np.flatnonzero(radius > np.where(limits.symmetric("x"), limits.x, (limits.x - limits.x_lo) / 2.0))
        if over.size:
            i = int(over[0])
            raise SpecError(f"initial.box: {names[i]} is outside its limit (half-width above the limit on x[{i}])")
        return InitialSet(center=np.zeros(n), radius=radius, relative=True)
    if "lower" not in spec or "upper" not in spec:
        raise SpecError("initial: an absolute box needs both lower and upper")
    lower = physical(vector("initial.lower", spec["lower"], full=True))
    upper = physical(vector("initial.upper", spec["upper"], full=True))
    if np.any(lower > upper):
        i = int(np.flatnonzero(lower > upper)[0])
        raise SpecError(f"initial: lower[{i}] is above upper[{i}]")
    outside = np.flatnonzero((lower < limits.x_lo) | (upper > limits.x))
    if outside.size:
        i = int(outside[0])
        raise SpecError(f"initial: {names[i]} is outside its limit (the box reaches beyond the limit on x[{i}])")
    return InitialSet(center=(lower + upper) / 2.0, radius=(upper - lower) / 2.0, relative=False)


def _simulator(raw, base_dir: Path) -> str | None:
    """'cartpole', 'package.module:function' or 'file.py:function' (a file relative to the spec).
    Checked for form only: certify never imports it; attacks and learn do (simulate.py)."""
    if raw is None:
        return None
    if raw in SIMULATORS:
        return raw
    if isinstance(raw, str) and _SIMULATOR.match(raw.strip()):
        text = raw.strip()
        match = _SIMULATOR.match(text)
        if match["file"]:
            return f"{Path(os.path.normpath(Path(base_dir) / match['file'])).as_posix()}:{match['function']}"
        return text
    raise SpecError(
        f"simulator: expected one of {', '.join(SIMULATORS)}, package.module:function or file.py:function "
        f"(a step x, u -> x+ of your own), got {raw!r:.60}"
    )


def _policy(
    raw: dict, policy_file: Path, plant: Plant, network: PolicyFile | None = None, *, base_dir: Path = Path(".")
) -> Policy:
    bn_eps = _batchnorm_eps(raw.get("batchnorm_eps"))
    key = _checkpoint_key(raw["key"]) if "key" in raw else None
    if network is None:
        read = read_policy(policy_file, n_in=plant.p, n_out=plant.m, batchnorm_eps=bn_eps, key=key)
    else:  # in memory (the front door): the same checks as a file's
        if bn_eps is not None:
            raise SpecError("policy.batchnorm_eps: an in-memory module records its own BatchNorm eps (remove the key)")
        if key is not None:
            raise SpecError("policy.key: the policy is given in memory, not as a checkpoint file (remove the key)")
        check_chain(network.layers, policy_file, plant.p, plant.m)
        read = network
    activations = _activations(raw.get("activation"), read, policy_file)
    inp = _mapping("policy.input", raw.get("input", {}), {"offset", "scale"})
    if read.input_offset is not None and (inp or raw.get("vec_normalize") is not None):
        read = read.folded()  # a map of the spec's applies first: the file's offset goes into its layers
    out = _mapping("policy.output", raw.get("output", {}), {"scale", "clip", "quantise"})
    offset = _vector("policy.input.offset", inp["offset"], plant.p) if "offset" in inp else None
    in_scale = _vector("policy.input.scale", inp["scale"], plant.p) if "scale" in inp else None
    out_scale = _vector("policy.output.scale", out["scale"], plant.m) if "scale" in out else None
    clip = None
    if "clip" in out:
        c = out["clip"]
        if not isinstance(c, list) or len(c) != 2:
            raise SpecError("policy.output.clip: expected [lo, hi]")
        lo, hi = _vector("policy.output.clip[0]", c[0], plant.m), _vector("policy.output.clip[1]", c[1], plant.m)
        if np.any(lo >= hi):
            raise SpecError("policy.output.clip: expected lo < hi")
        clip = (lo, hi)
    if read.clip is not None:
        clip = _with_file_clip(read, out_scale, clip, policy_file)
    quantiser = _quantiser(out["quantise"]) if "quantise" in out else None
    layers, coefficient_error = list(read.layers), read.coefficient_error
    if read.input_offset is not None:  # the file's own y - o, folded as policy.input.offset is
        offset = read.input_offset
    vn = _vec_normalize(raw.get("vec_normalize"), base_dir, plant.p)
    if vn is not None:  # SB3's observation normalisation, in front of the network it trained
        layers, coefficient_error, activations = in_front(vn, layers, coefficient_error, activations)
    return make_policy(
        layers,
        activation=activations,
        input_offset=offset,
        input_scale=in_scale,
        output_scale=out_scale,
        clip=clip,
        quantiser=quantiser,
        coefficient_error=coefficient_error,
    )


def _vec_normalize(raw, base_dir: Path, p: int) -> VecNormalize | None:
    """policy.vec_normalize: {file: the VecNormalize.save file} or {mean, var, epsilon, clip_obs}."""
    if raw is None:
        return None
    keys = {"file", "mean", "var", "epsilon", "clip_obs"}
    vn = _mapping("policy.vec_normalize", raw, keys)
    if "file" in vn:
        if set(vn) != {"file"}:
            raise SpecError("policy.vec_normalize: give either `file` or mean, var, epsilon and clip_obs, not both")
        return read_vec_normalize(Path(base_dir) / _string("policy.vec_normalize.file", vn["file"]))
    missing = [k for k in ("mean", "var", "epsilon", "clip_obs") if k not in vn]
    if missing:
        raise SpecError(
            f"policy.vec_normalize: add `{missing[0]}` (VecNormalize's obs_rms.mean, obs_rms.var, epsilon and "
            "clip_obs; or `file:` the file VecNormalize.save wrote)"
        )
    return VecNormalize(
        _vector("policy.vec_normalize.mean", vn["mean"], p),
        _vector("policy.vec_normalize.var", vn["var"], p),
        _nonneg("policy.vec_normalize.epsilon", vn["epsilon"]),
        _positive("policy.vec_normalize.clip_obs", vn["clip_obs"]),
    )


def _batchnorm_eps(raw) -> float | list[float] | None:
    """policy.batchnorm_eps: one number for every BatchNorm layer, or a list with one each."""
    if raw is None:
        return None
    if isinstance(raw, list):
        return [_nonneg(f"policy.batchnorm_eps[{i}]", v) for i, v in enumerate(raw)]
    return _nonneg("policy.batchnorm_eps", raw)


_ACTIVATION_HINT = "relu, tanh, sigmoid, leaky_relu(<slope>) or identity, or a list with one per hidden layer"


def _activations(raw, read: PolicyFile, policy_file: Path) -> tuple[Activation, ...]:
    """The hidden activations: recorded by the file, or declared by `policy.activation`.

    A state dict records none, and nncert never assumes one: it must be declared. A declaration
    for a file that records its own must agree with it.
    """
    n = read.n_hidden
    declared = None
    if raw is not None:
        names = raw if isinstance(raw, list) else [raw] * n
        if isinstance(raw, list) and len(raw) != n:
            raise SpecError(f"policy.activation: the network has {n} hidden layers, the list gives {len(raw)}")
        try:
            declared = tuple(parse_activation(a) for a in names)
        except ValueError as exc:
            raise SpecError(f"policy.activation: {exc} (expected {_ACTIVATION_HINT})") from None
    if read.activations is not None:
        if declared is not None and declared != read.activations:
            said = ", ".join(map(str, declared)) or "none"
            has = ", ".join(map(str, read.activations))
            raise SpecError(
                f"policy.activation: the spec says {said}, but {policy_file.name} records {has} "
                "(remove the key to use the file's)"
            )
        return read.activations
    if declared is None and n > 0:
        raise SpecError(
            f"policy.activation: {policy_file.name} is a {read.kind}, which does not record its activation "
            f"functions: add `activation: relu` under `policy:` (or {_ACTIVATION_HINT.removeprefix('relu, ')})"
        )
    return declared or ()


def _with_file_clip(read: PolicyFile, out_scale, clip, policy_file: Path):
    """The file's own saturation (in network units) through the output scale, met with the spec's."""
    s = np.ones(read.layers[-1][0].shape[0]) if out_scale is None else out_scale
    lo, hi = np.minimum(s * read.clip[0], s * read.clip[1]), np.maximum(s * read.clip[0], s * read.clip[1])
    if clip is not None:
        lo, hi = np.maximum(lo, clip[0]), np.minimum(hi, clip[1])
        if np.any(lo >= hi):
            raise SpecError(
                f"policy.output.clip: the range does not overlap the action range {policy_file.name} clips to"
            )
    return lo, hi


def _quantiser(raw) -> Quantiser:
    q = _mapping("policy.output.quantise", raw, {"step", "levels", "rule"})
    if ("step" in q) == ("levels" in q):
        raise SpecError("policy.output.quantise: give exactly one of 'step' or 'levels'")
    rule = q.get("rule", "nearest")
    if rule not in ("nearest", "floor", "ceil"):
        raise SpecError(f"policy.output.quantise.rule: expected nearest, floor or ceil, got {rule!r}")
    if "step" in q:
        return Quantiser(step=_positive("policy.output.quantise.step", q["step"]), rule=rule)
    levels = q["levels"]
    if not isinstance(levels, list) or not levels:
        raise SpecError("policy.output.quantise.levels: expected a non-empty list of numbers")
    if rule != "nearest":
        raise SpecError("policy.output.quantise.rule: explicit levels always round to the nearest level")
    vals = sorted(_number(f"policy.output.quantise.levels[{i}]", v) for i, v in enumerate(levels))
    return Quantiser(levels=tuple(vals))


def _limits(raw, plant: Plant, names: tuple[str, ...], scales: dict[str, Vector]) -> Limits:
    """limits: per signal a mapping (component -> limit) or a full list with null entries; a
    number is |z_i| <= lim, a pair [lo, hi] the interval lo <= z_i <= hi (absolute values, null
    for a free side); z: a list of {row, lo, hi, name} limits on combinations of the states."""
    lim = _mapping("limits", raw, {*SIGNALS, "z"})
    sizes = signal_sizes(plant)
    out = {}
    for signal in SIGNALS:
        hi, lo = np.full(sizes[signal], np.inf), np.full(sizes[signal], -np.inf)
        value = lim.get(signal)
        if value is None:
            out[signal], out[f"{signal}_lo"] = hi, lo
            continue
        if isinstance(value, list):
            if len(value) != sizes[signal]:
                raise SpecError(f"limits.{signal}: expected {sizes[signal]} entries (null for none), got {len(value)}")
            items = [(i, v) for i, v in enumerate(value) if v is not None]
        elif isinstance(value, dict):
            items = [
                (_component(f"limits.{signal}", k, sizes[signal], names if signal == "x" else ()), v)
                for k, v in value.items()
            ]
        else:
            raise SpecError(
                f"limits.{signal}: expected a mapping like {{theta: 50}} or {{D: [400, 440]}}, "
                "or a list with null entries"
            )
        given = set()
        for i, v in items:
            if i in given:
                raise SpecError(f"limits.{signal}: component {i} is given twice")
            given.add(i)
            field, unit = f"limits.{signal}[{i}]", float(scales[signal][i])
            if isinstance(v, list):
                lo[i], hi[i] = _interval_limit(field, v, unit)
            else:
                hi[i] = _physical(field, _positive(field, v), unit)
                lo[i] = -hi[i]
        out[signal], out[f"{signal}_lo"] = hi, lo
    z = _combinations(lim.get("z"), plant, names, scales["x"], scales["u"])
    return Limits(**out, z=z)


def _interval_limit(field: str, value: list, unit: float) -> tuple[float, float]:
    """[lo, hi] (absolute, spec units; null for a free side) -> physical (lo, hi)."""
    if len(value) != 2:
        raise SpecError(f"{field}: expected a limit (a number) or an interval [lo, hi], got a list of {len(value)}")
    if value[0] is None and value[1] is None:
        raise SpecError(f"{field}: an interval needs at least one side (got [null, null])")
    lo = -np.inf if value[0] is None else _physical(field, _number(f"{field}.lo", value[0]), unit)
    hi = np.inf if value[1] is None else _physical(field, _number(f"{field}.hi", value[1]), unit)
    if not lo < hi:
        raise SpecError(f"{field}: the interval is empty (lo {value[0]:g} is not below hi {value[1]:g})")
    return float(lo), float(hi)


def _combinations(
    raw, plant: Plant, names: tuple[str, ...], x_scale: Vector, u_scale: Vector
) -> tuple[Combination, ...]:
    """limits.z: [{row, u_row, lo, hi, name}]: lo <= row . x + u_row . u <= hi, x and u in their
    spec units (so the coefficients and lo, hi are in the units the spec writes them in); row a
    list of n numbers or a mapping {state: coefficient}, u_row a list of m numbers; either may be
    left out (zero), not both. Stored physical: row / scale, u_row / scale, lo and hi as given."""
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise SpecError(
            "limits.z: expected a list of {row, u_row, lo, hi, name} (a limit lo <= row . x + u_row . u <= hi)"
        )
    n, m = plant.n, plant.m
    out = []
    for k, item in enumerate(raw):
        field = f"limits.z[{k}]"
        entry = _mapping(field, item, {"row", "u_row", "lo", "hi", "name"})
        if "row" not in entry and "u_row" not in entry:
            raise SpecError(f"{field}: give row (over the states), u_row (over the controls) or both")
        row = _state_row(f"{field}.row", entry["row"], n, names) if "row" in entry else np.zeros(n)
        u_row = _control_row(f"{field}.u_row", entry["u_row"], m) if "u_row" in entry else None
        if not np.any(row) and (u_row is None or not np.any(u_row)):
            raise SpecError(f"{field}: every coefficient is zero")
        if "lo" not in entry and "hi" not in entry:
            raise SpecError(f"{field}: give lo, hi or both (the limit lo <= row . x + u_row . u <= hi)")
        lo = _number(f"{field}.lo", entry["lo"]) if entry.get("lo") is not None else -np.inf
        hi = _number(f"{field}.hi", entry["hi"]) if entry.get("hi") is not None else np.inf
        if not lo < hi:
            raise SpecError(f"{field}: the interval is empty (lo {lo:g} is not below hi {hi:g})")
        name = entry.get("name", f"z[{k}]")  # the default, 'z[k]', is the target's own name
        if "name" in entry and (not isinstance(name, str) or not name.isidentifier()):
            raise SpecError(f"{field}.name: expected a name (letters, digits, _), got {name!r:.40}")
        if name in names or name in {c.name for c in out}:
            raise SpecError(f"{field}.name: {name!r} is already the name of a state or another limit")
        with np.errstate(over="ignore"):
            physical_row = row / x_scale
            physical_u = None if u_row is None else u_row / u_scale
        if not np.all(np.isfinite(physical_row)) or (physical_u is not None and not np.all(np.isfinite(physical_u))):
            raise SpecError(f"{field}: a coefficient overflows float64 in physical units")
        out.append(Combination(row=physical_row, lo=float(lo), hi=float(hi), name=name, u_row=physical_u))
    return tuple(out)


def _state_row(field: str, row_raw, n: int, names: tuple[str, ...]) -> Vector:
    """A combination's row over the states: a list of n numbers or a mapping {state: coefficient}."""
    if isinstance(row_raw, dict):
        row = np.zeros(n)
        for key, v in row_raw.items():
            row[_component(field, key, n, names)] = _number(f"{field}.{key}", v)
        return row
    if isinstance(row_raw, list):
        if len(row_raw) != n:
            raise SpecError(f"{field}: expected {n} coefficients (one per state), got {len(row_raw)}")
        return np.array([_number(f"{field}[{i}]", v) for i, v in enumerate(row_raw)])
    raise SpecError(f"{field}: expected a list of {n} coefficients or a mapping {{state: coefficient}}")


def _control_row(field: str, row_raw, m: int) -> Vector:
    """A combination's row over the controls: a list of m numbers (a number when m = 1)."""
    if m == 1 and isinstance(row_raw, (int, float)) and not isinstance(row_raw, bool):
        row_raw = [row_raw]
    if not isinstance(row_raw, list) or len(row_raw) != m:
        got = f"{len(row_raw)}" if isinstance(row_raw, list) else type(row_raw).__name__
        raise SpecError(f"{field}: expected a list of {m} coefficients (one per control), got {got}")
    return np.array([_number(f"{field}[{i}]", v) for i, v in enumerate(row_raw)])


def _watch(raw, limits: Limits, names: tuple[str, ...], plant: Plant) -> tuple[str, int]:
    if raw is None:
        for signal in SIGNALS:
            finite = np.nonzero(limits.limited(signal))[0]
            if finite.size:
                return signal, int(finite[0])
        return ("z", 0) if limits.z else ("x", 0)
    if not isinstance(raw, str):
        raise SpecError(f"watch: expected a state name ({', '.join(names)}) or x[i], y[i], u[i], got {raw!r}")
    try:
        found = parse_target(
            raw,
            sizes=signal_sizes(plant, len(limits.z)),
            names=names,
            argument="watch",
            combinations=[c.name for c in limits.z],
        )
        if len(found) == 3:
            raise ArgumentError("watch", "names a component, without :upper / :lower")
        return found
    except ArgumentError as exc:
        raise SpecError(str(exc)) from None


def _state_names(raw, n: int) -> tuple[str, ...]:
    if raw is None:
        return tuple(f"x{i}" for i in range(n))
    if not isinstance(raw, list) or len(raw) != n or not all(isinstance(s, str) for s in raw):
        raise SpecError(f"plant.state_names: expected a list of {n} strings")
    if len(set(raw)) != n:
        raise SpecError("plant.state_names: names must be distinct")
    return tuple(raw)


def _component(field: str, key, size: int, names: tuple[str, ...]) -> int:
    if isinstance(key, int) and not isinstance(key, bool) and 0 <= key < size:
        return key
    if isinstance(key, str) and key in names:
        return names.index(key)
    hint = f"a name ({', '.join(names)}) or " if names else ""
    raise SpecError(f"{field}: unknown component {key!r} (expected {hint}an index 0..{size - 1})")


def _mapping(field: str, value, allowed: set[str], required: set[str] = frozenset()) -> dict:
    if value is None and not required:  # a section with only commented-out children
        return {}
    if not isinstance(value, dict):
        raise SpecError(f"{field}: expected a mapping, got {type(value).__name__}")
    unknown = sorted(str(k) for k in value if k not in allowed)
    if unknown:
        raise SpecError(f"{field}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(allowed))})")
    missing = sorted(required - set(value))
    if missing:
        raise SpecError(f"{field}: missing required key '{missing[0]}'")
    return value


def _number(field: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SpecError(f"{field}: expected a number, got {value!r:.40}")
    if isinstance(value, int) and abs(value) > sys.float_info.max:
        raise SpecError(f"{field}: expected a finite number, got an integer too large for a float")
    value = float(value)
    if not math.isfinite(value):
        raise SpecError(f"{field}: expected a finite number, got {value}")
    return value


def _physical(field: str, value: float, unit: float, argument: bool = False) -> float:
    """value x unit, the physical value of a number given in spec units; one that overflows
    float64 cannot be represented (a limit would silently become no limit at all)."""
    physical = value * unit
    if not math.isfinite(physical):
        message = f"{value:g} spec units of {unit:g} overflow float64"
        raise ArgumentError(field, message) if argument else SpecError(f"{field}: {message}")
    return physical


def _argument(argument: str, check, value, where: str = "") -> float:
    """A value passed as an argument (not read from the file), checked by `check`: its error is
    an ArgumentError naming the argument (the CLI shows its option instead)."""
    try:
        return check(argument, value)
    except SpecError as exc:
        raise ArgumentError(argument, str(exc).removeprefix(f"{argument}: ") + where) from None


def _positive(field: str, value) -> float:
    value = _number(field, value)
    if value <= 0:
        raise SpecError(f"{field}: expected a positive number, got {value:g}")
    return value


def _nonneg(field: str, value) -> float:
    value = _number(field, value)
    if value < 0:
        raise SpecError(f"{field}: expected a nonnegative number, got {value:g}")
    return value


def _checkpoint_key(value) -> str:
    """policy.key: the entry of a training checkpoint that holds the state dict ('model', 'a.b')."""
    if not isinstance(value, str) or not value or not value.isprintable() or "" in value.split("."):
        raise SpecError(f"policy.key: expected the name of a checkpoint entry (model, state_dict), got {value!r:.60}")
    return value


def _string(field: str, value) -> str:
    if not isinstance(value, str) or not value:
        raise SpecError(f"{field}: expected a file path (string)")
    if not value.isprintable():
        raise SpecError(f"{field}: expected a file path, got {value!r:.60} (control characters)")
    return value


def _vector(field: str, value, size: int) -> np.ndarray:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value] * size
    if not isinstance(value, list) or len(value) != size:
        found = f"a list of {len(value)}" if isinstance(value, list) else repr(value)
        raise SpecError(f"{field}: expected a number or a list of {size} numbers, got {found:.40}")
    return np.array([_number(f"{field}[{i}]", v) for i, v in enumerate(value)])
