"""The certification methods by name, so every command runs them the same way."""

from __future__ import annotations

from collections.abc import Callable

from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.certificates.lemma1 import lemma1
from nncert_cli.certificates.support import support_certificate
from nncert_cli.certificates.tight import tight_certificate
from nncert_cli.loop.problem import Certificate, Problem
from nncert_cli.loop.setup import Setup

CertifyFn = Callable[[Problem, Setup], Certificate]

METHODS: dict[str, CertifyFn] = {
    "alg1": lambda problem, setup: algorithm1(problem, setup=setup),
    "lemma1": lambda problem, setup: lemma1(problem, gamma="certified", setup=setup),
    "lemma1-sampled": lambda problem, setup: lemma1(problem, gamma="sampled", setup=setup),
    "support": lambda problem, setup: support_certificate(problem, setup=setup),
    # Branch-and-bound residual over the reachable set, K fitted to the network over it.
    "tight": lambda problem, setup: tight_certificate(problem, setup=setup),
}


# One line per method, for every help text and table that lists them (the same keys as METHODS).
DESCRIPTIONS: dict[str, str] = {
    "alg1": "Algorithm 1 (an invariant box)",
    "lemma1": "Lemma 1, the Lipschitz small-gain baseline (certified gain)",
    "lemma1-sampled": "Lemma 1 with a sampled gain, as in the paper (not a proof)",
    "support": "the support function of the reachable set",
    "tight": "branch-and-bound residual over the reachable set, K fitted to it",
}


def method_help() -> str:
    """'alg1: Algorithm 1 (an invariant box); lemma1: ...', every registered method."""
    return "; ".join(f"{name}: {DESCRIPTIONS.get(name, name)}" for name in METHODS)


def parse_methods(text: str, allowed: tuple[str, ...]) -> list[str]:
    names = [m.strip() for m in text.split(",") if m.strip()]
    unknown = [m for m in names if m not in allowed]
    if unknown or not names:
        raise ValueError(f"unknown method {unknown[0] if unknown else text!r} (choose from {', '.join(allowed)})")
    return list(dict.fromkeys(names))
