"""Results as strict JSON-ready dicts, in the spec's units (no NaN or Infinity tokens)."""

from __future__ import annotations

import json
import math

import numpy as np

from nncert_cli.problem import Certificate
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
    return {"scale": spec.scale, "name": spec.unit, "applies_to": ["w", "x", "y"]}


def limits_dict(spec: Spec) -> dict:
    lim = spec.problem.limits
    return {s: np.asarray(getattr(lim, s)) / spec.unit_of(s) for s in ("x", "y", "u")}


def certificate_dict(cert: Certificate, spec: Spec) -> dict:
    """One certificate in spec units: bounds are absolute (|x| <= |x*| + xi_bar)."""
    bounds = {"x": cert.x_bar / spec.scale, "y": cert.y_bar / spec.scale, "u": cert.u_bar}
    signal, index = spec.watch
    eq = cert.equilibrium
    doc = {
        "method": cert.method,
        "status": cert.status,
        "reason": cert.reason,
        "w_inf": cert.w_inf / spec.scale,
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
            "x": eq.x_star / spec.scale,
            "u": eq.u_star,
            "converged": eq.converged,
            "residual": float(np.abs(eq.residual).max()) / spec.scale if eq.residual.size else 0.0,
        },
    }
    doc.update(cert.extras)
    return doc
