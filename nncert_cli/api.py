"""The front door (`import nncert`): every command as one call, in the spec's units.

    import nncert
    cert = nncert.certify("specs/cartpole.yaml", w=1.0)          # or a Spec, or a dict
    cert.status, cert.bounds["x"]                                 # spec units, as the CLI prints
    cert.to_dict() == json.loads(`nncert certify ... --json`)     # the same document

Each function takes the spec as a path, a loaded Spec or a dict (parsed YAML; a policy file in
it is resolved against the working directory), and optionally the policy in memory: a torch
`nn.Sequential` of Linear layers and activations, or a list of weight pairs [(W, b), ...]
(`policy_network`). The spec's policy input/output maps (scale, clip, quantise) and
`activation` apply to it as they would to a file. The CLI calls these same functions, so
`.to_dict()` is, field for field, what `--json` prints.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, cast

import numpy as np

from nncert_cli.attacks.montecarlo import STEPS_DEFAULT, TRAJECTORIES_DEFAULT, MonteCarloResult
from nncert_cli.attacks.search import T_DEFAULT, AttackResult, AttackSettings
from nncert_cli.attacks.sweep import Sweep, TargetProgress, attack_targets, default_targets, montecarlo_targets
from nncert_cli.certificates.advice import tighter_method
from nncert_cli.certificates.methods import METHODS, certifier
from nncert_cli.errors import ArgumentError, PolicyError
from nncert_cli.levels.binding import advice, first_to_leave
from nncert_cli.levels.per_limit import MC_STEPS, LevelProgress, level_sweep
from nncert_cli.loop.problem import INCONCLUSIVE, Certificate
from nncert_cli.loop.setup import Setup, prepare, unstable_at_equilibrium
from nncert_cli.loop.simulate import closed_loop
from nncert_cli.policy.activations import parse_activation
from nncert_cli.policy.readers.contents import PolicyFile
from nncert_cli.report import (
    attack_dict,
    certificate_dict,
    clean,
    montecarlo_dict,
    observed_dict,
    schema,
    sweep_dict,
    units,
)
from nncert_cli.spec.loader import Spec, default_spec_path, read_spec_yaml, spec_from_dict
from nncert_cli.spec.targets import Target, label, resolve_target

__all__ = [
    "BisectResult",
    "CertifyResult",
    "SweepResult",
    "attack",
    "bisect",
    "certify",
    "load",
    "montecarlo",
    "policy_network",
]

SpecLike = str | Path | Spec | Mapping | None
Layers = list[tuple[np.ndarray, np.ndarray]]


def load(spec: SpecLike = None, *, policy=None, w: float | None = None, xlim: float | None = None) -> Spec:
    """A checked Spec, as every command loads it.

    Parameters
    ----------
    spec : str, Path, Spec, dict or None
        A spec file, a loaded Spec or parsed YAML (a dict; its files resolve against the working
        directory); None is the shipped cart-pole.
    policy : nn.Sequential or list of (W, b), optional
        The policy in memory, replacing the spec's policy file (see `policy_network`).
    w : float, optional
        The attack level, spec units (overrides `attack.w_inf`).
    xlim : float, optional
        A symmetric limit on the watched component, spec units.

    Returns
    -------
    Spec

    Raises
    ------
    SpecError, PolicyError, ArgumentError
        One line naming the field, the file or the argument at fault.
    """
    if spec is None:
        spec = default_spec_path()
    given = None  # a Spec whose policy is replaced: re-read from its file, keeping its level and limits
    if isinstance(spec, Spec) and policy is not None:
        if spec.path is None:
            raise ArgumentError("policy", "a Spec built from a dict cannot take another policy: pass the dict")
        given, spec = spec, spec.path
    if isinstance(spec, Spec):
        loaded = spec
    elif isinstance(spec, (str, Path, Mapping)):
        is_file = isinstance(spec, (str, Path))
        file = cast("str | Path", spec)  # (read where is_file)
        raw = read_spec_yaml(file) if is_file else dict(cast(Mapping, spec))
        network = policy_network(policy) if policy is not None else None
        if network is not None and network.activations is not None and isinstance(raw, dict):
            # The spec's `activation:` describes its file, which is not read: the module says its own.
            section = raw.get("policy")
            if isinstance(section, dict):
                raw = {**raw, "policy": {k: v for k, v in section.items() if k != "activation"}}
        loaded = spec_from_dict(
            raw,
            base_dir=Path(file).parent if is_file else Path.cwd(),
            path=Path(file) if is_file else None,
            network=network,
        )
    else:
        raise ArgumentError("spec", f"expected a path, a Spec or a dict, got {type(spec).__name__}")
    if given is not None:
        kept = replace(loaded.problem, w_inf=given.problem.w_inf, limits=given.problem.limits)
        loaded = replace(loaded, problem=kept)
    if w is not None:
        loaded = loaded.with_w(w)
    if xlim is not None:
        loaded = loaded.with_limit(xlim)
    return loaded


def policy_network(policy) -> PolicyFile:
    """The network of an in-memory policy, as a file reader would return it.

    Parameters
    ----------
    policy : nn.Sequential or list
        An nn.Sequential of Linear layers and activations (ReLU, Tanh, Sigmoid, LeakyReLU,
        Identity), with BatchNorm1d in eval mode beside a Linear (folded in, its own eps); or a
        list of (W, b) pairs, optionally with activation names between them,
        [(W1, b1), "tanh", (W2, b2)] (without names the spec's `policy.activation` declares them).

    Returns
    -------
    PolicyFile

    Raises
    ------
    PolicyError
        Naming what does not fit.
    """
    try:
        import torch.nn as nn
    except ImportError:  # pragma: no cover - torch is a core dependency
        nn = None  # type: ignore[assignment]
    if nn is not None and isinstance(policy, nn.Module):
        return _module_network(policy, nn)
    if isinstance(policy, (str, bytes)) or not isinstance(policy, Sequence) or not policy:
        raise PolicyError(
            f"policy: expected an nn.Sequential or a non-empty list of (W, b) pairs, got {type(policy).__name__}"
        )
    layers: list[tuple[np.ndarray, ...]]
    names: list[str]
    layers, names = [], []
    for k, item in enumerate(policy):
        if isinstance(item, str):
            if len(names) != len(layers) - 1 or not layers:
                raise PolicyError(f"policy[{k}]: an activation name goes between two (W, b) pairs")
            names.append(item)
            continue
        if not (isinstance(item, (tuple, list)) and len(item) == 2):
            raise PolicyError(f"policy[{k}]: expected a pair (W, b) or an activation name")
        if names and len(names) != len(layers):
            raise PolicyError(f"policy[{k}]: expected an activation name before this layer")
        layers.append(tuple(_array(f"policy[{k}].{n}", v) for n, v in zip(("W", "b"), item)))
    if names and len(names) != len(layers) - 1:
        raise PolicyError("policy: expected an activation name between every two (W, b) pairs")
    activations = tuple(_activation(f"policy: {name!r}", name) for name in names) if names else None
    return PolicyFile(tuple(_checked(cast(Layers, layers), "policy")), activations, kind="list of weight arrays")


_MODULE_ACTIVATIONS = {"ReLU": "relu", "Tanh": "tanh", "Sigmoid": "sigmoid", "Identity": "identity"}


def _module_network(module, nn) -> PolicyFile:
    """nn.Sequential(Linear, activation, ..., Linear), a BatchNorm1d in eval mode allowed directly
    before or after a Linear (folded into it with its rounding bounded: policy/readers/state_dict.fold_groups)."""
    from nncert_cli.policy.readers.state_dict import fold_groups

    children = list(module.children()) if isinstance(module, nn.Sequential) else [module]
    groups: list[list[tuple[str, dict]]] = [[]]
    activations, eps, expect_linear = [], [], True
    for k, child in enumerate(children):
        kind = type(child).__name__
        if isinstance(child, nn.Linear) and expect_linear:
            W = _array(f"policy[{k}].weight", child.weight)
            b = _array(f"policy[{k}].bias", child.bias) if child.bias is not None else np.zeros(W.shape[0])
            groups[-1].append((str(k), {"weight": W, "bias": b}))
            expect_linear = False
        elif isinstance(child, nn.BatchNorm1d):
            groups[-1].append((str(k), _batchnorm_entry(k, child)))
            eps.append(float(child.eps))
        elif not expect_linear and (kind in _MODULE_ACTIVATIONS or isinstance(child, nn.LeakyReLU)):
            leaky = isinstance(child, nn.LeakyReLU)
            name = f"leaky_relu({child.negative_slope})" if leaky else _MODULE_ACTIVATIONS[kind]
            activations.append(_activation(f"policy[{k}]", name))
            groups.append([])
            expect_linear = True
        else:
            want = "Linear" if expect_linear else "an activation (ReLU, Tanh, Sigmoid, LeakyReLU, Identity)"
            raise PolicyError(
                f"policy[{k}]: expected {want}, got {kind} "
                "(nncert reads nn.Sequential(Linear, activation, ..., Linear), BatchNorm1d beside a Linear)"
            )
    if expect_linear:
        raise PolicyError("policy: expected nn.Sequential(Linear, activation, ..., Linear), ending with a Linear layer")
    layers, coef, bn = fold_groups(groups, Path("policy"), eps or None)
    return PolicyFile(
        tuple(_checked(layers, "policy")), tuple(activations), kind="torch module", coefficient_error=coef, batchnorm=bn
    )


def _batchnorm_entry(k: int, child) -> dict:
    """A BatchNorm1d's eval-mode statistics; one in training mode normalises by its batch."""
    if child.training:
        raise PolicyError(f"policy[{k}]: BatchNorm1d in training mode normalises by the batch: call model.eval() first")
    if child.running_mean is None or child.running_var is None:
        raise PolicyError(
            f"policy[{k}]: BatchNorm1d without running statistics (track_running_stats=False) "
            "normalises by the batch: not a policy of one observation"
        )
    entry = {
        "running_mean": _array(f"policy[{k}].running_mean", child.running_mean),
        "running_var": _array(f"policy[{k}].running_var", child.running_var),
    }
    if child.weight is not None:
        entry["weight"] = _array(f"policy[{k}].weight", child.weight)
        entry["bias"] = _array(f"policy[{k}].bias", child.bias)
    return entry


def _activation(field: str, name: str):
    try:
        return parse_activation(name)
    except ValueError as exc:
        raise PolicyError(f"{field}: {exc}") from None


def _array(field: str, value) -> np.ndarray:
    if hasattr(value, "detach"):
        value = value.detach().to("cpu").double().numpy()
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise PolicyError(f"{field}: expected an array of numbers") from None
    if not np.all(np.isfinite(arr)):
        raise PolicyError(f"{field}: has NaN or infinite entries")
    return arr


def _checked(layers: Layers, field: str) -> Layers:
    for k, (W, b) in enumerate(layers):
        if W.ndim != 2:
            raise PolicyError(f"{field}[{k}]: W has shape {W.shape}, expected a 2-D weight (outputs x inputs)")
        if b.shape != (W.shape[0],):
            raise PolicyError(f"{field}[{k}]: b has shape {b.shape}, expected ({W.shape[0]},) to match W")
        if k and W.shape[1] != layers[k - 1][0].shape[0]:
            raise PolicyError(
                f"{field}[{k}]: takes {W.shape[1]} inputs but layer {k - 1} gives {layers[k - 1][0].shape[0]}"
            )
    return layers


# ------------------------------------------------------------------------------------ results
@dataclass(frozen=True)
class CertifyResult:
    """One certificate; attributes in spec units (u in policy units), `certificate` physical."""

    spec: Spec
    certificate: Certificate
    # Where the policy's linearisation at x* is unstable: what a sign attack and a Monte Carlo run
    # on the watched component show instead ((AttackResult, MonteCarloResult)); None otherwise.
    observed: tuple[AttackResult, MonteCarloResult] | None = None
    # Beside the certificate: "use" (a method whose bounds here are far tighter) and "binds"
    # (the nonlinearity a failed certificate ran into, and the method to try); spec units.
    advice: dict | None = None

    def __repr__(self) -> str:
        cert = self.certificate
        return (
            f"<CertifyResult {self.spec.name}: {cert.method} at w_inf = {self.w_inf:g} {self.spec.level_name}, "
            f"{self.status} ({self.reason})>"
        )

    def to_dict(self) -> dict:
        doc = certificate_dict(self.certificate, self.spec)
        if self.observed is not None:
            doc["observed"] = observed_dict(*self.observed, self.spec)
        if self.advice:
            doc["advice"] = self.advice
        return clean({"schema": schema("certify"), "spec": self.spec.name, **doc})

    @property
    def status(self) -> str:
        return self.to_dict()["status"]

    @property
    def reason(self) -> str:
        return self.to_dict()["reason"]

    @property
    def certified(self) -> bool:
        """A proof: 'certified' by a sound method (a sampled-gain Lemma 1 never is)."""
        return self.certificate.certified

    @property
    def bounds(self) -> dict[str, np.ndarray]:
        """|x|, |y|, |u| <= these for all time when certified; the last iterate otherwise."""
        return {k: np.asarray(v, dtype=np.float64) for k, v in self.to_dict()["bounds"].items()}

    @property
    def w_inf(self) -> float:
        return self.certificate.w_inf / self.spec.level_unit


@dataclass(frozen=True)
class BisectResult:
    """Per limit: each certifier's largest certified level, each attack's smallest breaking one."""

    spec: Spec
    rel_tol: float
    results: list[dict]

    def __repr__(self) -> str:
        methods = ", ".join(dict.fromkeys(n for r in self.results for n in r["methods"]))
        return f"<BisectResult {self.spec.name}: {len(self.results)} limit(s) on {self.spec.watch_label()}, {methods}>"

    def to_dict(self) -> dict:
        return clean(
            {
                "schema": schema("bisect"),
                "spec": self.spec.name,
                "watch": self.spec.watch_label(),
                "units": units(self.spec),
                "rel_tol": self.rel_tol,
                "results": self.results,
            }
        )

    def w_star(self, method: str) -> list[float | None]:
        """The method's level per limit (w* of a certifier, w_break of an attack), spec units."""
        key = "w_star" if method in METHODS else "w_break"
        return [r["methods"][method][key] for r in self.to_dict()["results"]]


@dataclass(frozen=True)
class SweepResult:
    """Attacks or Monte Carlo runs, one per target; the top level describes the worst target."""

    spec: Spec
    sweep: Sweep
    kind: str  # 'attack' or 'montecarlo'

    def __repr__(self) -> str:
        worst = self.spec.label(self.sweep.targets[self.sweep.worst])
        verdict = "limits broken: " + ", ".join(self.violations) if self.violates else "no limit broken"
        return (
            f"<SweepResult {self.spec.name} {self.kind}: {len(self.sweep.targets)} target(s), worst {worst} "
            f"(peak {self.peak:.4g}), {verdict}>"
        )

    def to_dict(self) -> dict:
        one: Callable[[Any, Spec], dict] = attack_dict if self.kind == "attack" else montecarlo_dict
        return clean({"schema": schema(self.kind), "spec": self.spec.name, **sweep_dict(self.sweep, self.spec, one)})

    @property
    def violates(self) -> bool:
        return self.sweep.violates

    @property
    def violations(self) -> tuple[str, ...]:
        return self.sweep.violations

    @property
    def worst(self) -> str:
        return self.to_dict()["worst"]

    @property
    def peak(self) -> float:
        """The worst target's max |z| over the run, spec units."""
        doc = self.to_dict()
        return doc["max_deviation"] if self.kind == "attack" else doc["max_abs"]


# ---------------------------------------------------------------------------------- commands
def certify(
    spec: SpecLike = None,
    *,
    w: float | None = None,
    method: str = "alg1",
    xlim: float | None = None,
    plant: str = "linear",
    policy=None,
) -> CertifyResult:
    """`nncert certify`: one certificate at one attack level.

    Parameters
    ----------
    spec : str, Path, Spec, dict or None
        The spec (see `load`); None is the shipped cart-pole.
    w : float, optional
        The attack level, spec units (default the spec's `attack.w_inf`).
    method : str
        A certifier of the registry (`nncert_cli.certificates.methods.METHODS`): alg1, support,
        tight, lemma1, lemma1-sampled.
    xlim : float, optional
        A symmetric limit on the watched component, spec units.
    plant : str
        'linear' (the model x+ = A x + B u) or 'nonlinear' (the spec's `plant.dynamics`).
    policy : nn.Sequential or list of (W, b), optional
        The policy in memory instead of the spec's file.

    Returns
    -------
    CertifyResult
        `.status`, `.reason`, `.bounds` (spec units), `.certified` (a proof), `.to_dict()` (what
        `--json` prints). Where the policy's linearisation at x* is unstable, `.observed` holds
        what a sign attack and a Monte Carlo run reach instead.
    """
    if method not in METHODS:
        raise ArgumentError("method", f"expected one of {', '.join(METHODS)}, got {method!r}")
    loaded = load(spec, policy=policy, w=w, xlim=xlim)
    cert = certifier(loaded, method, plant)(loaded.problem)
    setup = prepare(loaded.problem)
    observed = None
    if cert.status == INCONCLUSIVE and unstable_at_equilibrium(setup):
        observed = observe(loaded)
    # The advice compares and linearises the linear model: only for a certificate of it.
    notes = certificate_advice(loaded, setup, cert, method) if plant == "linear" else None
    return CertifyResult(loaded, cert, observed, notes)


def certificate_advice(spec: Spec, setup: Setup, cert: Certificate, method: str) -> dict | None:
    """What certify says beside its answer (CertifyResult.advice).

    Parameters
    ----------
    spec : Spec
        The loaded spec, at the certificate's level.
    setup : Setup
        Its equilibrium, shifted policy and K_d.
    cert : Certificate
        The answer of `method`.
    method : str
        The method's name.

    Returns
    -------
    dict or None
        "use": a method whose bounds at this level are FAR times tighter (certificates.advice);
        "binds": for a failed sound certificate, the nonlinearity that leaves its linear piece
        near this level and the method to try (levels.binding); each with its "line". None
        when there is nothing to say.
    """
    out = {}
    use = tighter_method(spec.problem, setup, cert, METHODS)
    if use is not None:
        name = label(("x", use["state"]), spec.state_names)
        out["use"] = {
            "method": use["method"],
            "factor": use["factor"],
            "bound": float(use["x_bar"][use["state"]] / spec.unit_of("x", use["state"])),
            "line": f"{use['method']} certifies {name} {use['factor']:.3g}x tighter at this level: "
            f"use --method {use['method']}",
        }
    if cert.sound and not cert.certified:
        binding = first_to_leave(lambda w: spec.with_w(w).problem, setup)
        level = cert.w_inf / spec.level_unit
        if binding is not None and binding["level"] <= 2.0 * level:  # it bends the loop near here
            out["binds"] = {**binding, "line": advice(binding, [method], list(METHODS), spec.problem.plant.n)}
    return out or None


OBSERVE_STEPS = 100_000  # Monte Carlo steps of `observe`


def observe(spec: Spec) -> tuple[AttackResult, MonteCarloResult]:
    """What the loop does where no certificate around x* exists.

    Parameters
    ----------
    spec : Spec
        The loaded spec, at its attack level.

    Returns
    -------
    (AttackResult, MonteCarloResult)
        The sign attack (T_DEFAULT steps) and i.i.d. uniform attacks (OBSERVE_STEPS steps) on the
        watched component, each with the range of every signal it reached (a bounded
        oscillation, or a divergence). Observations, not bounds.
    """
    from nncert_cli.attacks.montecarlo import montecarlo as run_montecarlo
    from nncert_cli.attacks.search import attack as run_attack

    loop = closed_loop(spec.problem, simulator=spec.simulator)
    target = spec.watch
    return (
        run_attack(spec.problem, target, "sign", loop=loop),
        run_montecarlo(spec.problem, target, loop=loop, steps=OBSERVE_STEPS, ranges=True),
    )


def bisect(
    spec: SpecLike = None,
    xlim: float | Sequence[float] | str | None = None,
    *,
    methods: Sequence[str] | str = ("alg1", "lemma1"),
    tol: float = 1e-3,
    tune_k: bool = False,
    mc_steps: int = MC_STEPS,
    plant: str = "linear",
    policy=None,
    progress: LevelProgress | None = None,
) -> BisectResult:
    """`nncert bisect`: per limit, the largest level each certifier certifies and the smallest
    level each attack breaks.

    Parameters
    ----------
    spec : str, Path, Spec, dict or None
        The spec (see `load`).
    xlim : float, sequence of float or str, optional
        Symmetric limits on the watched component, spec units ('10:100:10' and '10,20,50' too);
        default the spec's own, an interval or a combination limit as written.
    methods : sequence of str or str
        Certifiers of the registry and breakers (attack, attack-sign, montecarlo).
    tol : float
        Relative tolerance of the bisection.
    tune_k : bool
        Search the linear part K per limit (alg1, support, tight).
    mc_steps : int
        Monte Carlo steps per level tried (method montecarlo).
    policy : nn.Sequential or list of (W, b), optional
        The policy in memory instead of the spec's file.
    progress : callable, optional
        progress(method, x_lim, w) before each evaluation.

    Returns
    -------
    BisectResult
        `.w_star(method)` per limit, `.to_dict()` (what `--json` prints).
    """
    from nncert_cli.levels.bisection import parse_levels

    loaded = load(spec, policy=policy)
    limits: Sequence[float | None]
    if xlim is None:
        signal, index = loaded.watch
        if signal == "z" or not loaded.problem.limits.symmetric(signal)[index]:
            limits = [None]  # an interval or a combination: the spec's own, as written
        else:
            limits = [float(getattr(loaded.problem.limits, signal)[index]) / loaded.unit_of(signal, index)]
    elif isinstance(xlim, str):
        try:
            limits = parse_levels(xlim)
        except ValueError as exc:
            raise ArgumentError("x_lim", str(exc)) from None
    else:
        limits = [float(v) for v in np.atleast_1d(np.asarray(xlim, dtype=np.float64))]
    names = [m.strip() for m in methods.split(",")] if isinstance(methods, str) else list(methods)
    names = list(dict.fromkeys(n for n in names if n))
    results = level_sweep(
        loaded, limits, names, rel_tol=tol, tune=tune_k, mc_steps=mc_steps, plant=plant, progress=progress
    )
    return BisectResult(loaded, tol, results)


def _targets(loaded: Spec, target) -> list[Target]:
    if target is None:
        return default_targets(loaded.problem, loaded.watch)
    return [resolve_target(loaded, target)]


def attack(
    spec: SpecLike = None,
    *,
    w: float | None = None,
    method: str = "sign",
    target: str | int | Target | None = None,
    horizon: int = T_DEFAULT,
    plant: str = "linear",
    pgd_steps: int = AttackSettings.pgd_steps,
    policy=None,
    progress: TargetProgress | None = None,
    stage: Callable[[str], None] | None = None,
) -> SweepResult:
    """`nncert attack`: a designed attack on each limit (each side of an interval or combination
    limit on its own) or on `target`, at one level.

    Parameters
    ----------
    spec : str, Path, Spec, dict or None
        The spec (see `load`).
    w : float, optional
        The attack level, spec units.
    method : str
        sign, pgd or best.
    target : str, int or tuple, optional
        One component: 'theta', 'x[2]', 'D:lower', a combination limit's name, an index of the
        watched signal, or (signal, index[, side]); default every limited component.
    horizon : int
        The attack sequence w[0..horizon].
    plant : str
        'linear' (the spec's model) or 'nonlinear' (its simulator).
    pgd_steps : int
        Steps of the gradient attack (pgd, best).
    policy : nn.Sequential or list of (W, b), optional
        The policy in memory instead of the spec's file.
    progress, stage : callable, optional
        progress(target, k, count) before each target; stage(name) before each batch of
        simulations.

    Returns
    -------
    SweepResult
        `.violates`, `.violations`, `.worst`, `.peak` (spec units), `.to_dict()`.
    """
    loaded = load(spec, policy=policy, w=w)
    loop = closed_loop(loaded.problem, plant=plant, simulator=loaded.simulator, dynamics=loaded.dynamics)
    sweep = attack_targets(
        loaded.problem,
        _targets(loaded, target),
        method,
        T=horizon,
        loop=loop,
        settings=AttackSettings(pgd_steps=pgd_steps),
        progress=progress,
        stage=stage,
    )
    return SweepResult(loaded, sweep, "attack")


def montecarlo(
    spec: SpecLike = None,
    *,
    w: float | None = None,
    steps: int = STEPS_DEFAULT,
    dist: str = "uniform",
    seed: int = 0,
    trajectories: int = TRAJECTORIES_DEFAULT,
    target: str | int | Target | None = None,
    plant: str = "linear",
    policy=None,
    progress: TargetProgress | None = None,
    step_progress: Callable[[int, int], None] | None = None,
) -> SweepResult:
    """`nncert montecarlo`: i.i.d. random attacks, statistics of each limit's component.

    Parameters
    ----------
    spec : str, Path, Spec, dict or None
        The spec (see `load`).
    w : float, optional
        The attack level, spec units.
    steps : int
        Samples over all trajectories.
    dist : str
        'uniform' in [-w, w] or 'sign' (+-w).
    seed : int
        The generator's seed: the same seed gives the same document.
    trajectories : int
        At most this many trajectories side by side.
    target : str, int or tuple, optional
        As for `attack`; default every limited component (each side of an interval on its own).
    plant : str
        'linear' or 'nonlinear'.
    policy : nn.Sequential or list of (W, b), optional
        The policy in memory instead of the spec's file.
    progress, step_progress : callable, optional
        progress(target, k, count) before each target; step_progress(done, total) per chunk.

    Returns
    -------
    SweepResult
    """
    loaded = load(spec, policy=policy, w=w)
    loop = closed_loop(loaded.problem, plant=plant, simulator=loaded.simulator, dynamics=loaded.dynamics)
    sweep = montecarlo_targets(
        loaded.problem,
        _targets(loaded, target),
        loop=loop,
        steps=steps,
        dist=dist,
        seed=seed,
        trajectories=trajectories,
        progress=progress,
        step_progress=step_progress,
    )
    return SweepResult(loaded, sweep, "montecarlo")
