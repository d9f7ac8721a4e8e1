"""Attack levels per limit (Figure 3): for each limit on the watched component, the largest level
each certifier certifies (w*) and the smallest level each attack breaks (w_break), with the gap.

`level_sweep` is what `nncert bisect` prints; its entries are plain dicts in spec units, the
same that the JSON carries.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from nncert_cli.certificates.methods import METHODS, certifier
from nncert_cli.errors import ArgumentError
from nncert_cli.levels.binding import GAP_ADVICE, advice, first_to_leave
from nncert_cli.levels.bisection import gap_summary, largest_certified
from nncert_cli.levels.breaking import smallest_breaking_level
from nncert_cli.levels.ksearch import tune_k
from nncert_cli.loop.problem import Certificate
from nncert_cli.loop.setup import Setup, prepare
from nncert_cli.report import named_reason
from nncert_cli.spec.loader import Spec

__all__ = ["ALL_METHODS", "BREAKING_METHODS", "CERTIFY_METHODS", "LevelProgress", "MC_STEPS", "level_sweep"]

CERTIFY_METHODS = tuple(METHODS)
# Breaking methods: the smallest level an attack (or random search) finds that breaks the limit.
BREAKING_METHODS = {"attack": "best", "attack-sign": "sign", "montecarlo": "montecarlo"}
ALL_METHODS = CERTIFY_METHODS + tuple(BREAKING_METHODS)
MC_STEPS = 200_000  # Monte Carlo steps per level tried, when random attacks look for a breaking level

# progress(method, x_lim, w): called before each evaluation (a certification or an attack at
# level w, spec units); w is None before a K search, whose evaluations are not reported one by one.
LevelProgress = Callable[[str, "float | None", "float | None"], None]


def level_sweep(
    spec: Spec,
    limits: Sequence[float | None],
    methods: Sequence[str] = ("alg1", "lemma1"),
    *,
    rel_tol: float = 1e-3,
    tune: bool = False,
    mc_steps: int = MC_STEPS,
    plant: str = "linear",
    progress: LevelProgress | None = None,
) -> list[dict]:
    """One entry per limit (spec units): {"x_lim", "methods": {name: entry}, + the gap summary}.

    A limit None stands for the spec's own limits as written (an interval or a combination
    limit on the watched component, which a single number cannot give).

    plant 'nonlinear': certifiers and attacks on the spec's `plant.dynamics`."""
    unknown = [m for m in methods if m not in ALL_METHODS]
    if unknown or not methods:
        raise ArgumentError(
            "methods", f"unknown method {unknown[0] if unknown else methods!r} (choose from {', '.join(ALL_METHODS)})"
        )
    if not (0 < rel_tol < 1):
        raise ArgumentError("rel_tol", f"expected a number in (0, 1), got {rel_tol:g}")
    for x_lim in limits:
        if x_lim is None:
            continue
        if not (x_lim > 0 and x_lim != float("inf")):
            raise ArgumentError("x_lim", f"limits must be positive finite numbers, got {x_lim!r}")
    if plant == "nonlinear" and tune:
        raise ArgumentError("tune_k", "the K search runs on the linear plant only")
    setup = prepare(spec.problem)
    certifiers = {name: certifier(spec, name, plant) for name in methods if name in METHODS}
    report = progress or (lambda name, x_lim, w: None)
    results, binding = [], None
    for x_lim in limits:
        limited = spec if x_lim is None else spec.with_limit(x_lim)
        entry: dict[str, Any] = {"x_lim": x_lim, "methods": {}}
        for name in methods:
            if name in BREAKING_METHODS:
                entry["methods"][name] = _breaking_entry(name, limited, x_lim, rel_tol, mc_steps, report, plant)
            elif tune and METHODS[name].takes_k:
                entry["methods"][name] = _tuned_entry(name, limited, setup, rel_tol, report, x_lim)
            else:
                fn = certifiers[name]

                def certify_at(w: float, fn=fn, name=name, x_lim=x_lim, limited=limited) -> Certificate:
                    report(name, x_lim, w)
                    return fn(limited.with_w(w).problem)

                entry["methods"][name] = method_entry(largest_certified(certify_at, rel_tol=rel_tol), limited)
        entry.update(gap_summary(entry["methods"]))
        if (entry.get("gap_ratio") or 0.0) > GAP_ADVICE:
            if binding is None:
                binding = first_to_leave(lambda w: spec.with_w(w).problem, setup) or {}
            entry["binds"] = {
                **binding,
                "advice": advice(binding or None, list(methods), list(METHODS), spec.problem.plant.n),
            }
        results.append(entry)
    return results


def _tuned_entry(name: str, spec: Spec, setup: Setup, tol: float, report: LevelProgress, x_lim: float | None) -> dict:
    """w* at the K found by the search, re-bisected to the requested tolerance."""
    fn = METHODS[name]
    report(f"{name} (K search)", x_lim, None)
    search = tune_k(lambda K, w: fn(spec.with_w(w).problem, setup, K), spec.plant, setup.K_d)

    def certify_at(w: float) -> Certificate:
        report(name, x_lim, w)
        return fn(spec.with_w(w).problem, setup, search.K)

    entry = method_entry(largest_certified(certify_at, rel_tol=tol), spec)
    entry.update(
        {
            "K": search.K,
            "w_star_default_K": search.w_start,
            "tune_evaluations": search.evaluations,
            "tune_seconds": round(search.seconds, 1),
        }
    )
    return entry


def _breaking_entry(
    name: str, spec: Spec, x_lim: float | None, tol: float, mc_steps: int, report: LevelProgress, plant: str = "linear"
) -> dict:
    """The smallest level found to break the limit on the watched component."""
    method = BREAKING_METHODS[name]
    # Monte Carlo maxima are noisy in w: a percent is as fine as its bisection can honestly go.
    rel_tol = max(tol, 1e-2) if method == "montecarlo" else tol
    found = smallest_breaking_level(
        spec,
        x_lim,
        method=method,
        plant=plant,
        rel_tol=rel_tol,
        mc_steps=mc_steps,
        progress=lambda w: report(name, x_lim, w),
    )
    return {"w_break": found.w_break, "w_hold": found.w_hold, "evaluations": found.evaluations, "attack": method}


def method_entry(found, spec: Spec) -> dict:
    # Nothing certified, not even w = 0 (the equilibrium itself breaks a limit, or no K
    # stabilises the loop): no w*, rather than a 0 that would read as "certified at 0".
    w_star = found.w_star if found.certificate is not None else None
    entry = {"w_star": w_star, "w_fail": found.w_fail, "evaluations": found.evaluations}
    if found.failure is not None:
        entry["reason_at_w_fail"] = named_reason(found.failure.reason, spec)
    cert = found.certificate
    if cert is not None:
        signal, index = spec.watch
        if signal == "z" or not spec.problem.limits.symmetric(signal)[index]:  # both sides
            lo, hi = (float(v[index]) / spec.unit_of(signal, index) for v in cert.sides[signal])
            entry["bound_at_w_star"] = [lo, hi]
        else:
            entry["bound_at_w_star"] = getattr(cert, f"{signal}_bar")[index] / spec.unit_of(signal, index)
        entry["iterations"] = cert.iterations
        # Methods with a gain kind (Lemma 1) say whether their claim is a proof.
        extras = {**cert.extras, "sound": cert.sound} if "gamma_kind" in cert.extras else cert.extras
        for key in ("gamma_kind", "sound", "gamma_pi"):
            if key in extras:
                entry[key] = extras[key]
    return entry
