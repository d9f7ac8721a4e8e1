"""Results as strict JSON-ready dicts, in the spec's units (no NaN or Infinity tokens)."""

from __future__ import annotations

import json
import math
import re

import numpy as np

from nncert_cli.initial import active
from nncert_cli.problem import NOT_CERTIFIED, Certificate
from nncert_cli.spec import Spec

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
    lim = spec.problem.limits
    return {s: np.asarray(getattr(lim, s)) / spec.scales(s) for s in ("x", "y", "u")}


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
    doc = {
        "method": cert.method,
        "status": status,
        "reason": reason,
        "sound": cert.sound,
        "w_inf": cert.w_inf / spec.level_unit,
        "iterations": cert.iterations,
        "bounds": bounds,
        "limits": limits_dict(spec),
        "watch": {
            "signal": signal,
            "index": index,
            "name": spec.watch_label(),
            "bound": bounds[signal][index],
            "limit": limits_dict(spec)[signal][index],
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
    extras = dict(cert.extras)
    if "y_inf" in extras:  # Lemma 1's measurement radius, like every y quantity, in spec units
        extras["y_inf"] = extras["y_inf"] / spec.scale
    if cert.claims and not cert.sound:
        extras["claim"] = cert.status
    doc.update(extras)
    doc.update(spec_sections(spec, eq.x_star))
    return doc


def named_reason(reason: str, spec: Spec) -> str:
    """'x[2] bound exceeds its limit' -> 'x[2] (theta) bound exceeds its limit'."""
    match = re.match(r"^x\[(\d+)\]", reason)
    if match and int(match[1]) < len(spec.state_names) and spec.state_names[int(match[1])] != f"x{match[1]}":
        return f"x[{match[1]}] ({spec.state_names[int(match[1])]}){reason[match.end():]}"
    return reason
