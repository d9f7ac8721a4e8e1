"""Results as strict JSON-ready dicts, in the spec's units (no NaN or Infinity tokens)."""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable

import numpy as np

from nncert_cli.attacks.montecarlo import MonteCarloResult
from nncert_cli.attacks.search import AttackResult
from nncert_cli.attacks.sweep import Sweep, limit_ratio
from nncert_cli.loop.initial import active
from nncert_cli.loop.problem import NOT_CERTIFIED, Certificate
from nncert_cli.spec.loader import Spec
from nncert_cli.spec.targets import component, parts

__all__ = ["dumps", "named_reason", "schema"]

SCHEMA_PREFIX = "nncert"


def schema(kind: str) -> str:
    return f"{SCHEMA_PREFIX}/{kind}/v1"


def clean(value):
    """numpy -> plain Python, non-finite floats -> None (strict JSON has no NaN or inf)."""
    if isinstance(value, dict):
        return {str(k): clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return clean(value.tolist())
    if isinstance(value, (np.floating, float)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def dumps(doc: dict) -> str:
    return json.dumps(clean(doc), allow_nan=False, indent=2, sort_keys=False)


def units(spec: Spec) -> dict:
    doc = {"scale": spec.scale, "name": spec.unit, "applies_to": ["w", "x", "y"]}
    if not spec.uniform_units:  # one unit per component: these are the ones every number uses
        doc = {
            "scale": spec.level_unit,
            "name": spec.level_name,
            "applies_to": ["w"],
            "per_component": {s: spec.unit_names(s) for s in ("x", "y", "w", "u")},
        }
    return doc


def limits_dict(spec: Spec) -> dict:
    """Per signal, one entry per component in spec units: the number lim of a symmetric limit
    |z_i| <= lim (null for none), or [lo, hi] for an interval (null for a free side); under 'z'
    (only where the spec has any) the combination limits {name, row, lo, hi} (and u_row where
    one has a control part)."""
    lim = spec.problem.limits
    doc = {}
    for s in ("x", "y", "u"):
        hi, lo, scale = lim.upper(s) / spec.scales(s), lim.lower(s) / spec.scales(s), spec.scales(s)
        sym = lim.symmetric(s)
        doc[s] = [hi[i] if sym[i] else [lo[i], hi[i]] for i in range(scale.size)]
    if lim.z:
        x_scale, u_scale = spec.scales("x"), spec.scales("u")
        doc["z"] = [{"name": c.name, "row": c.row * x_scale, "lo": c.lo, "hi": c.hi} for c in lim.z]
        for entry, c in zip(doc["z"], lim.z):
            if c.over_u:  # the control part, in the spec's units of u
                entry["u_row"] = np.asarray(c.u_row) * u_scale
    return doc


def sides_dict(cert: Certificate, spec: Spec) -> dict | None:
    """The certificate's per-side bounds in spec units ({'x': {'lower', 'upper'}, ..., 'z': one
    {name, lower, upper} per combination limit}), None where the method gives none."""
    if not cert.sides:
        return None
    doc = {}
    for s in ("x", "y", "u"):
        lo, hi = cert.sides[s]
        doc[s] = {"lower": spec.to_units(s, lo), "upper": spec.to_units(s, hi)}
    if spec.problem.limits.z:
        lo, hi = cert.sides["z"]
        doc["z"] = [{"name": c.name, "lower": lo[k], "upper": hi[k]} for k, c in enumerate(spec.problem.limits.z)]
    return doc


def spec_sections(spec: Spec, x_star) -> dict:
    """What a spec adds beyond the paper's setting, for the JSON of certify (absent when unused):
    the discrete matrices of a continuous-time plant, the initial set, per-component units and
    the sensor-noise channels beside the attack level."""
    doc = {}
    if spec.continuous is not None:
        plant = spec.plant
        doc["plant"] = {
            "continuous": True,
            "dt": spec.continuous["dt"],
            "discretisation": "zero-order hold (python-control c2d)",
            "A": plant.A,
            "B": plant.B,
            "B_w": plant.B_w,
            "B_d": plant.B_d,
        }
    if active(spec.problem.initial):
        lower, upper = spec.problem.initial.bounds(np.asarray(x_star))
        doc["initial"] = {"lower": spec.to_units("x", lower), "upper": spec.to_units("x", upper)}
    if not spec.uniform_units:
        doc["units"] = units(spec)
    if spec.noise_channels:
        w_bar = spec.problem.w_bar
        doc["noise"] = {
            "channels": list(spec.noise_channels),
            "bounds": [w_bar[j] / spec.scales("w")[j] for j in spec.noise_channels],
            "attack_level": spec.w_inf,
            "attacked_channels": [j for j in range(spec.plant.q) if j not in spec.noise_channels],
        }
    return doc


def certificate_dict(cert: Certificate, spec: Spec) -> dict:
    """One certificate in spec units: bounds are absolute (|x| <= |x*| + xi_bar).

    A claim that is not a proof (Lemma 1 with a sampled gain) is reported as not certified,
    with the claim beside it, so that status and exit code always agree."""
    bounds = {"x": spec.to_units("x", cert.x_bar), "y": spec.to_units("y", cert.y_bar), "u": cert.u_bar}
    if not spec.uniform_units:
        bounds["u"] = spec.to_units("u", cert.u_bar)
    status, reason = cert.status, named_reason(cert.reason, spec)
    if cert.claims and not cert.sound:
        status, reason = NOT_CERTIFIED, f"{reason}, but with a sampled (lower-bound) gain: not a proof"
    signal, index = spec.watch
    eq = cert.equilibrium
    sides = sides_dict(cert, spec)
    limits = limits_dict(spec)
    if signal == "z":
        comb = limits["z"][index]
        watch_bound = None if sides is None else [sides["z"][index]["lower"], sides["z"][index]["upper"]]
        watch_limit = [comb["lo"], comb["hi"]]
    else:
        watch_bound, watch_limit = bounds[signal][index], limits[signal][index]
    doc = {
        "method": cert.method,
        "status": status,
        "reason": reason,
        "sound": cert.sound,
        "w_inf": cert.w_inf / spec.level_unit,
        "iterations": cert.iterations,
        "bounds": bounds,
        "limits": limits,
        "watch": {
            "signal": signal,
            "index": index,
            "name": spec.watch_label(),
            "bound": watch_bound,
            "limit": watch_limit,
        },
        "K": cert.K,
        "rho": cert.rho,
        "u0_bar": cert.u0_bar,
        "horizon": cert.horizon,
        "equilibrium": {
            "x": spec.to_units("x", eq.x_star),
            "u": eq.u_star,
            "converged": eq.converged,
            "residual": float(np.abs(spec.to_units("x", eq.residual)).max()) if eq.residual.size else 0.0,
        },
    }
    if sides is not None:
        doc["sides"] = sides
    extras = dict(cert.extras)
    if "y_inf" in extras:  # Lemma 1's measurement radius, like every y quantity, in spec units
        # (with per-component units it is one radius over components of different units: left
        # in plant coordinates)
        extras["y_inf"] = extras["y_inf"] / spec.scale if spec.uniform_units else extras["y_inf"]
    for key in ("x_star_linear", "remainder_bar", "remainder_needed"):  # state quantities (--plant nonlinear)
        if extras.get(key) is not None:
            extras[key] = spec.to_units("x", np.asarray(extras[key]))
    if cert.claims and not cert.sound:
        extras["claim"] = cert.status
    doc.update(extras)
    doc.update(spec_sections(spec, eq.x_star))
    return doc


def observed_dict(attack: AttackResult, montecarlo: MonteCarloResult, spec: Spec) -> dict:
    """What a sign attack and a Monte Carlo run show where nothing is certified around x*: per
    signal the range [min, max] each reached (spec units) and the limits they broke."""

    def ranges(extremes) -> dict:
        return {
            s: {
                "lower": spec.to_units(s, np.ravel(extremes[s][0])),
                "upper": spec.to_units(s, np.ravel(extremes[s][1])),
            }
            for s in ("x", "y", "u")
        }

    return {
        "note": "no certificate around x*: what attacks reach instead (not a bound)",
        "sign_attack": {
            "T": attack.T,
            "range": ranges(attack.trajectory.extremes()),
            "violations": list(attack.violations),
        },
        "montecarlo": {
            "steps": montecarlo.steps,
            "dist": montecarlo.dist,
            "range": ranges(montecarlo.extremes),
            "violations": list(montecarlo.violations),
        },
    }


def named_reason(reason: str, spec: Spec) -> str:
    """'x[2] bound exceeds its limit' -> 'x[2] (theta) bound exceeds its limit'."""
    match = re.match(r"^x\[(\d+)\]", reason)
    if match and int(match[1]) < len(spec.state_names) and spec.state_names[int(match[1])] != f"x{match[1]}":
        return f"x[{match[1]}] ({spec.state_names[int(match[1])]}){reason[match.end() :]}"
    return reason


def target_dict(spec: Spec, target: tuple, equilibrium_value: float) -> dict:
    """The attacked / watched component in spec units: its name, limit, rest value and, for a
    target pushed one way, its side."""
    signal, index, side = parts(target)
    limits = limits_dict(spec)
    limit = [limits["z"][index]["lo"], limits["z"][index]["hi"]] if signal == "z" else limits[signal][index]
    doc = {
        "signal": signal,
        "index": index,
        "name": spec.label(target),
        "limit": limit,
        "equilibrium": equilibrium_value / spec.unit_of(signal, index),
    }
    if side:
        doc["side"] = "upper" if side > 0 else "lower"
    return doc


def peak_to_limit(spec: Spec, target: tuple, peak: float, rest: float = 0.0) -> float | None:
    """peak / limit of the target (> 1: broken; for one side of an interval, the way from the
    rest value toward that side, sweep.limit_ratio); None where the target has no limit."""
    ratio = limit_ratio(spec.problem, target, float(peak), float(rest))
    return None if np.isnan(ratio) else float(ratio)


def attack_dict(result: AttackResult, spec: Spec) -> dict:
    """One attack in spec units (u in policy units)."""
    unit = spec.unit_of(*component(result.target))
    doc = {
        "method": result.method,
        "plant": result.plant,
        "w_inf": result.w_inf / spec.level_unit,
        "T": result.T,
        "target": target_dict(spec, result.target, result.equilibrium_value),
        "max_deviation": result.max_deviation / unit,
        "max_from_equilibrium": result.max_from_equilibrium / unit,
        "peak_to_limit": peak_to_limit(spec, result.target, result.max_deviation, result.equilibrium_value),
        "t_max": result.t_max,
        "violates": result.violates,
        "violations": list(result.violations),
        "peaks": {s: spec.to_units(s, result.peaks[s]) for s in ("x", "y", "u")},
        "limits": limits_dict(spec),
        "candidates": [{"name": n, "max_deviation": v / unit} for n, v in result.candidates],
        "K": result.K,
        "units": units(spec),
    }
    if active(spec.problem.initial) and result.x0 is not None:  # the start the attack chose
        doc["start"] = spec.to_units("x", result.x0)
    return doc


def montecarlo_dict(result: MonteCarloResult, spec: Spec) -> dict:
    """One run in spec units (u in policy units); no timings, so the same seed gives the same JSON."""
    unit = spec.unit_of(*component(result.target))
    return {
        "dist": result.dist,
        "plant": result.plant,
        "w_inf": result.w_inf / spec.level_unit,
        "seed": result.seed,
        "steps": result.steps,
        "trajectories": result.trajectories,
        "horizon": result.horizon,
        "target": target_dict(spec, result.target, result.equilibrium_value),
        "mean": result.mean / unit,
        "std": result.std / unit,
        "max_abs": result.max_abs / unit,
        "peak_to_limit": peak_to_limit(spec, result.target, result.max_abs, result.equilibrium_value),
        "t_max": result.t_max,
        "violates": result.violates,
        "violations": list(result.violations),
        "peaks": {s: spec.to_units(s, result.peaks[s]) for s in ("x", "y", "u")},
        "limits": limits_dict(spec),
        "units": units(spec),
    }


# Fields every target of one run shares: kept once, at the top of a multi-target document.
_SHARED = ("method", "dist", "plant", "w_inf", "T", "seed", "steps", "trajectories", "horizon", "limits", "units")


def sweep_dict(sweep: Sweep, spec: Spec, one: Callable[[object, Spec], dict]) -> dict:
    """Attacks (or Monte Carlo runs) on several targets: the worst one's document at the top
    level (so a reader of a single-target document reads it unchanged), each target under
    `targets`, and `violates` / `violations` over all of them."""
    docs = [one(r, spec) for r in sweep.results]
    doc = dict(docs[sweep.worst])
    doc["violates"] = sweep.violates
    doc["violations"] = list(sweep.violations)
    doc["worst"] = docs[sweep.worst]["target"]["name"]
    doc["targets"] = [{k: v for k, v in d.items() if k not in _SHARED} for d in docs]
    return doc
