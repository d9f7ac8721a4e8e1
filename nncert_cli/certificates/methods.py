"""The certification methods by name, so every command runs them the same way."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.certificates.lemma1 import lemma1
from nncert_cli.certificates.support import support_certificate
from nncert_cli.certificates.tight import tight_certificate
from nncert_cli.errors import ArgumentError
from nncert_cli.loop.problem import Certificate, Problem
from nncert_cli.loop.setup import Setup, prepare

if TYPE_CHECKING:
    from nncert_cli.spec.loader import Spec

CertifyFn = Callable[[Problem, Setup], Certificate]

METHODS: dict[str, CertifyFn] = {
    "alg1": lambda problem, setup: algorithm1(problem, setup=setup),
    "lemma1": lambda problem, setup: lemma1(problem, gamma="certified", setup=setup),
    "lemma1-sampled": lambda problem, setup: lemma1(problem, gamma="sampled", setup=setup),
    "support": lambda problem, setup: support_certificate(problem, setup=setup),
    # Branch-and-bound residual over the reachable set, K fitted to the network over it.
    "tight": lambda problem, setup: tight_certificate(problem, setup=setup),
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
    names = [m.strip() for m in text.split(",") if m.strip()]
    unknown = [m for m in names if m not in allowed]
    if unknown or not names:
        raise ValueError(f"unknown method {unknown[0] if unknown else text!r} (choose from {', '.join(allowed)})")
    return list(dict.fromkeys(names))
