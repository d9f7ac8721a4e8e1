"""The YAML spec (format v1, docs/spec.md): user files turned into a checked `Spec`.

Every check happens here, once; messages name the field and what was expected. Unknown keys
are errors. Values are converted to physical units on load: the attack level and the x / y
limits are given in multiples of `units.scale`, u limits in the policy's output units.
"""

from __future__ import annotations

import math
import re
import sys
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

import numpy as np
import yaml

from nncert_cli.errors import ArgumentError, PolicyError, SpecError, require_file
from nncert_cli.plant import Plant, as_matrix, make_plant
from nncert_cli.policy import Policy, Quantiser, make_policy
from nncert_cli.policy_io import read_layers
from nncert_cli.problem import Limits, Problem
from nncert_cli.target import label, parse_target, signal_sizes

SCHEMA = 1
SIGNALS = ("x", "y", "u")
_TOP = {
    "nncert",
    "name",
    "units",
    "plant",
    "uncertainty",
    "limits",
    "attack",
    "watch",
    "policy",
    "certify",
    "simulator",
    "data",
}
_PLANT = {"state_names", "A", "B", "B_w", "B_d", "C", "D_w", "C_a", "D_au", "D_aw"}
_POLICY = {"file", "input", "output", "K_d"}
SIMULATORS = ("cartpole",)
IN_MEMORY = Path("<in-memory policy>")  # Spec.policy_file of a policy given as arrays, not a file


@dataclass(frozen=True)
class Spec:
    """A loaded spec: the physical Problem plus what the CLI needs to talk in the spec's units."""

    name: str
    problem: Problem
    scale: float  # physical value of one spec unit for w, x and y
    unit: str
    state_names: tuple[str, ...]
    watch: tuple[str, int]  # (signal, index), e.g. ('x', 2)
    policy_file: Path
    simulator: str | None  # name of the true nonlinear plant, if the spec has one
    path: Path | None = None

    @property
    def plant(self) -> Plant:
        return self.problem.plant

    @property
    def policy(self) -> Policy:
        return self.problem.policy

    @property
    def w_inf(self) -> float:
        """The attack level in spec units."""
        return self.problem.w_inf / self.scale

    def unit_of(self, signal: str) -> float:
        return 1.0 if signal == "u" else self.scale

    def with_w(self, w_inf: float) -> Spec:
        """The same spec at attack level w_inf (spec units)."""
        return replace(self, problem=replace(self.problem, w_inf=_argument("w_inf", _nonneg, w_inf) * self.scale))

    def with_limit(self, value: float, watch: tuple[str, int] | None = None) -> Spec:
        """The same spec with the limit on the watched component set to `value` (spec units)."""
        signal, index = watch or self.watch
        limits = self.problem.limits
        arr = getattr(limits, signal).copy()
        arr[index] = _argument("x_lim", _positive, value, f" (the limit on {signal}[{index}])") * self.unit_of(signal)
        return replace(self, problem=replace(self.problem, limits=replace(limits, **{signal: arr})))

    def watch_label(self) -> str:
        return label(self.watch, self.state_names)


def default_spec_path() -> Path:
    """The shipped cart-pole spec, packaged with nncert."""
    return Path(str(resources.files("nncert_cli") / "data" / "cartpole.yaml"))


class _SpecLoader(yaml.SafeLoader):
    """yaml.SafeLoader that also reads YAML 1.2 floats such as 1e-3 and 1e400 (YAML 1.1, and so
    plain safe_load, reads them as strings, and `eps: 1e-6` would be refused as not a number)."""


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
    return yaml.SafeLoader.construct_mapping(loader, node, deep=deep)


_SpecLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
_SpecLoader.add_implicit_resolver(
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
        raw = yaml.load(text, Loader=_SpecLoader)  # a SafeLoader: plain data only, never objects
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


def spec_from_dict(raw, *, base_dir: Path, path: Path | None = None, layers: list | None = None) -> Spec:
    """Build a Spec from parsed YAML; the policy file is resolved against base_dir.

    layers: the network's affine layers [(W, b), ...] in memory, instead of `policy.file` (which
    is then optional, and not read); the spec's policy input/output maps still apply."""
    _mapping("spec", raw, _TOP, required={"plant"} if layers is not None else {"plant", "policy"})
    version = raw.get("nncert", SCHEMA)
    if isinstance(version, bool) or version != SCHEMA:
        raise SpecError(f"nncert: unsupported spec format version {version!r} (this nncert reads {SCHEMA})")
    name = str(raw.get("name", path.stem if path else "spec"))
    units = _mapping("units", raw.get("units", {}), {"scale", "name"})
    scale = _positive("units.scale", units.get("scale", 1.0))
    unit = str(units.get("name", "physical units" if scale == 1.0 else f"x {scale:g}"))

    plant_raw = _mapping("plant", raw["plant"], _PLANT, required={"A", "B"})
    unc = _mapping("uncertainty", raw.get("uncertainty", {}), {"Gamma"})
    plant = make_plant(
        **{k: v for k, v in plant_raw.items() if k != "state_names"},
        Gamma=unc.get("Gamma"),
    )
    state_names = _state_names(plant_raw.get("state_names"), plant.n)

    limits = _limits(raw.get("limits", {}), plant, state_names, scale)
    attack = _mapping("attack", raw.get("attack", {}), {"w_inf"})
    w_inf = _nonneg("attack.w_inf", attack.get("w_inf", 0.0)) * scale
    watch = _watch(raw.get("watch"), limits, state_names, plant)

    if layers is None:
        policy_raw = _mapping("policy", raw["policy"], _POLICY, required={"file"})
        policy_file = Path(base_dir) / _string("policy.file", policy_raw["file"])
    else:
        policy_raw = _mapping("policy", raw.get("policy", {}), _POLICY)
        policy_file = IN_MEMORY
    policy = _policy(policy_raw, policy_file, plant, layers)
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

    cert = _mapping("certify", raw.get("certify", {}), {"max_iter", "eps", "equilibrium"})
    max_iter = cert.get("max_iter", 200)
    if not isinstance(max_iter, int) or isinstance(max_iter, bool) or max_iter < 1:
        raise SpecError(f"certify.max_iter: expected a positive integer, got {max_iter!r}")
    eps = _positive("certify.eps", cert.get("eps", 1e-6))
    mode = cert.get("equilibrium", "auto")
    if mode not in ("auto", "zero"):
        raise SpecError(f"certify.equilibrium: expected 'auto' or 'zero', got {mode!r}")
    simulator = raw.get("simulator")
    if simulator is not None and simulator not in SIMULATORS:
        raise SpecError(f"simulator: expected one of {', '.join(SIMULATORS)}, got {simulator!r}")
    if "data" in raw and not isinstance(raw["data"], dict):
        raise SpecError("data: expected a mapping (a summary of the data a model was learned from)")

    problem = Problem(
        plant=plant, policy=policy, limits=limits, w_inf=w_inf, K_d=K_d, max_iter=max_iter, eps=eps, equilibrium=mode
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
    )


def _policy(raw: dict, policy_file: Path, plant: Plant, layers: list | None = None) -> Policy:
    if layers is None:
        layers = read_layers(policy_file, n_in=plant.p, n_out=plant.m)
    elif layers[0][0].shape[1] != plant.p or layers[-1][0].shape[0] != plant.m:
        raise PolicyError(
            f"policy: the network maps {layers[0][0].shape[1]} inputs to {layers[-1][0].shape[0]} outputs, "
            f"the spec's y has {plant.p} and u has {plant.m}"
        )
    inp = _mapping("policy.input", raw.get("input", {}), {"offset", "scale"})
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
    quantiser = _quantiser(out["quantise"]) if "quantise" in out else None
    return make_policy(
        layers, input_offset=offset, input_scale=in_scale, output_scale=out_scale, clip=clip, quantiser=quantiser
    )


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


def _limits(raw, plant: Plant, names: tuple[str, ...], scale: float) -> Limits:
    lim = _mapping("limits", raw, set(SIGNALS))
    sizes = {"x": plant.n, "y": plant.p, "u": plant.m}
    out = {}
    for signal in SIGNALS:
        arr = np.full(sizes[signal], np.inf)
        unit = 1.0 if signal == "u" else scale
        value = lim.get(signal)
        if value is None:
            out[signal] = arr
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
            raise SpecError(f"limits.{signal}: expected a mapping like {{theta: 50}} or a list with null entries")
        for i, v in items:
            if np.isfinite(arr[i]):
                raise SpecError(f"limits.{signal}: component {i} is given twice")
            arr[i] = _positive(f"limits.{signal}[{i}]", v) * unit
        out[signal] = arr
    return Limits(**out)


def _watch(raw, limits: Limits, names: tuple[str, ...], plant: Plant) -> tuple[str, int]:
    if raw is None:
        for signal in SIGNALS:
            finite = np.nonzero(np.isfinite(getattr(limits, signal)))[0]
            if finite.size:
                return signal, int(finite[0])
        return "x", 0
    if not isinstance(raw, str):
        raise SpecError(f"watch: expected a state name ({', '.join(names)}) or x[i], y[i], u[i], got {raw!r}")
    try:
        return parse_target(raw, sizes=signal_sizes(plant), names=names, argument="watch")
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
