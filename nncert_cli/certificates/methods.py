"""The certification methods by name: the one registry that every command, plot and help text
reads (`--method NAME`, `bisect`, `batch`, the front door, the figures)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import TYPE_CHECKING

from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.certificates.cells import cells_certificate
from nncert_cli.certificates.lemma1 import lemma1
from nncert_cli.certificates.quadratic import qc_certificate
from nncert_cli.certificates.support import support_certificate
from nncert_cli.certificates.tight import tight_certificate
from nncert_cli.errors import ArgumentError
from nncert_cli.loop.problem import Certificate, Problem
from nncert_cli.loop.setup import Setup, prepare
from nncert_cli.types import Matrix

if TYPE_CHECKING:
    from nncert_cli.spec.loader import Spec

__all__ = ["METHODS", "PLANTS", "Method", "certifier", "parse_methods"]

CertifyFn = Callable[[Problem, Setup], Certificate]


@dataclass(frozen=True)
class Method:
    """One certifier: `method(problem, setup)` runs it; `method(problem, setup, K)` fixes its linear
    part K, for the methods that take one (`takes_k`, the K search of `bisect --tune`)."""

    run: Callable[..., Certificate]  # run(problem, setup=..., [K=...])
    summary: str  # one line for --help
    takes_k: bool = False
    colour: str = "tab:gray"  # in the figures

    def __call__(self, problem: Problem, setup: Setup, K: Matrix | None = None) -> Certificate:
        if K is None:
            return self.run(problem, setup=setup)
        if not self.takes_k:
            raise ValueError("this method has no linear part K to fix")
        return self.run(problem, setup=setup, K=K)


METHODS: dict[str, Method] = {
    "alg1": Method(algorithm1, "an invariant box (Algorithm 1)", takes_k=True, colour="tab:blue"),
    "lemma1": Method(partial(lemma1, gamma="certified"), "the Lipschitz baseline (Lemma 1)", colour="tab:red"),
    "lemma1-sampled": Method(
        partial(lemma1, gamma="sampled"), "Lemma 1 with a sampled gain (not a proof)", colour="tab:orange"
    ),
    "support": Method(support_certificate, "the support function of the reachable set", True, "tab:cyan"),
    # Branch-and-bound residual over the reachable set, K fitted to the network over it.
    "tight": Method(tight_certificate, "support, with the residual bounded tightly over the set", True, "tab:green"),
    # An invariant ellipsoid with local quadratic constraints, its solver answer proved exactly.
    "qc": Method(qc_certificate, "an ellipsoid with quadratic constraints, proved exactly", colour="tab:purple"),
    # The forward closure of the initial cells on a grid of the states: any shape, few states.
    "cells": Method(cells_certificate, "a union of grid cells closed under the loop (<= 3 states)", colour="tab:brown"),
}


PLANTS = ("linear", "nonlinear")


def certifier(spec: Spec, method: str, plant: str = "linear") -> Callable[[Problem], Certificate]:
    """problem -> the certificate of `method` for one level and limits of `spec`, on the linear
    model or (plant 'nonlinear') on the spec's `plant.dynamics` (remainder.py). What does not
    depend on the level (the equilibrium, the setup) is computed once."""
    if method not in METHODS:
        raise ArgumentError("method", f"expected one of {', '.join(METHODS)}, got {method!r}")
    if plant not in PLANTS:
        raise ArgumentError("plant", f"expected one of {', '.join(PLANTS)}, got {plant!r}")
    fn = METHODS[method]
    if plant == "linear":
        setup = prepare(spec.problem)
        return lambda problem: fn(problem, setup)
    if spec.dynamics is None:
        raise ArgumentError(
            "plant",
            "'nonlinear' certificates need the dynamics as expressions (plant.dynamics in the spec); "
            "a `simulator:` can be attacked, not certified",
        )
    from nncert_cli.certificates.remainder import certify_nonlinear, nonlinear_loop

    loop = nonlinear_loop(spec.dynamics, spec.problem)
    return lambda problem: certify_nonlinear(problem, loop, fn, method)


def parse_methods(text: str, allowed: tuple[str, ...]) -> list[str]:
    """Comma-separated method names, each in `allowed`, without repeats (ValueError otherwise)."""
    names = [m.strip() for m in text.split(",") if m.strip()]
    unknown = [m for m in names if m not in allowed]
    if unknown or not names:
        raise ValueError(f"unknown method {unknown[0] if unknown else text!r} (choose from {', '.join(allowed)})")
    return list(dict.fromkeys(names))
