"""Components of the loop's signals, by name: the one grammar of `watch:` and of targets.

A component is (signal, index) with signal 'x' (state), 'y' (measurement) or 'u' (control):
    'x[2]', 'y[0]', 'u[0]'     a signal and an index
    'theta'                    a state name (plant.state_names)
    'safe_gap'                 the name of a limit on a combination of the states (signal 'z',
                               the index of limits.z)
    2  or  '2'                 an index of `default_signal` (only where one is given)
    ('x', 2)                   already parsed
A target may push one way: (signal, index, side) with side +1 (its largest value, against the
upper side of an interval limit) or -1 (its smallest, against the lower side), written
'D:upper' / 'D:lower'. Without a side, a target's score is its largest magnitude |z|.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

import numpy as np

from nncert_cli.errors import ArgumentError

__all__ = [
    "SIGNALS",
    "Target",
    "component",
    "label",
    "limited_targets",
    "parse_target",
    "parts",
    "resolve_target",
    "signal_sizes",
]

SIGNALS = ("x", "y", "u")
# (signal, index): ('x', 2) is the cart-pole's pole angle; (signal, index, side): pushed one way.
Target = tuple[str, int] | tuple[str, int, int]
SIDES = {"upper": 1, "lower": -1}

_COMPONENT = re.compile(r"^(?P<signal>[xyu])\[(?P<index>\d+)\]$")


def parts(target: Target) -> tuple[str, int, int]:
    """(signal, index, side) of a target; side 0 when it has none (its magnitude is scored)."""
    if len(target) == 3:
        return target[0], int(target[1]), int(target[2])
    return target[0], int(target[1]), 0


def component(target: Target) -> tuple[str, int]:
    """(signal, index) of a target, without its side."""
    return target[0], int(target[1])


def signal_sizes(plant, combinations: int = 0) -> dict[str, int]:
    """{'x': n, 'y': p, 'u': m} of a plant (and 'z': the number of combination limits, if any)."""
    sizes = {"x": plant.n, "y": plant.p, "u": plant.m}
    if combinations:
        sizes["z"] = combinations
    return sizes


def parse_target(
    value,
    *,
    sizes: Mapping[str, int],
    names: Sequence[str] = (),
    default_signal: str | None = None,
    argument: str = "target",
    combinations: Sequence[str] = (),
) -> Target:
    """The component `value` names (see the module doc), checked against `sizes`; combinations:
    the names of the combination limits (signal 'z').

    Raises ArgumentError(argument, ...) naming what was expected; a caller that reads a file
    turns it into its own kind (the spec's `watch:` into a SpecError)."""
    side = 0
    if isinstance(value, tuple) and len(value) == 3 and value[2] in (1, -1):
        value, side = value[:2], int(value[2])
    elif isinstance(value, str) and ":" in value:
        value, _, word = value.rpartition(":")
        if word.strip() not in SIDES:
            raise ArgumentError(argument, f"expected ':upper' or ':lower' after the component, got {word!r}")
        side = SIDES[word.strip()]
    if isinstance(value, str) and value.strip() in combinations:
        return ("z", list(combinations).index(value.strip())) + ((side,) if side else ())
    if isinstance(value, tuple) and len(value) == 2 and value[0] == "z" and "z" in sizes:
        index = value[1]
        if isinstance(index, (int, np.integer)) and not isinstance(index, bool) and 0 <= index < sizes["z"]:
            return ("z", int(index)) + ((side,) if side else ())
    found = _parse(value, names, default_signal)
    if found is None:
        state_names = f" ({', '.join(names)})" if names else ""
        index_form = ", an index" if default_signal is not None else ""
        raise ArgumentError(
            argument, f"expected a state name{state_names}{index_form} or x[i], y[i], u[i], got {value!r}"
        )
    signal, index = found
    if index >= sizes[signal]:
        raise ArgumentError(argument, f"{signal}[{index}] is out of range ({signal} has {sizes[signal]} components)")
    return (signal, index) + ((side,) if side else ())


def _parse(value, names: Sequence[str], default_signal: str | None) -> Target | None:
    if isinstance(value, tuple) and len(value) == 2:
        signal, index = value
        if signal in SIGNALS and isinstance(index, (int, np.integer)) and not isinstance(index, bool) and index >= 0:
            return str(signal), int(index)
        return None
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return (default_signal, int(value)) if default_signal is not None and value >= 0 else None
    if not isinstance(value, str):
        return None
    text = value.strip()
    if text.isdigit() and text.isascii():
        return (default_signal, int(text)) if default_signal is not None else None
    if text in names:
        return "x", list(names).index(text)
    match = _COMPONENT.match(text)
    if match:
        return match["signal"], int(match["index"])
    return None


def label(target: Target, names: Sequence[str] = (), combinations: Sequence[str] = ()) -> str:
    """'theta' for a named state, else 'x[2]', 'y[0]', 'u[0]'; a combination limit's name;
    ':upper' / ':lower' after a target pushed one way."""
    signal, index, side = parts(target)
    if signal == "x" and index < len(names):
        text = names[index]
    elif signal == "z":
        text = combinations[index] if index < len(combinations) else f"z[{index}]"
    else:
        text = f"{signal}[{index}]"
    return text + {1: ":upper", -1: ":lower", 0: ""}[side]


def limited_targets(limits) -> list[Target]:
    """Every limit as a target, in the order x, y, u, z (Limits of problem.py): a symmetric limit
    once (its magnitude), each finite side of an interval or combination limit on its own."""
    out: list[Target] = []
    for signal in SIGNALS:
        lo, hi, sym = limits.lower(signal), limits.upper(signal), limits.symmetric(signal)
        for i in range(hi.size):
            if sym[i]:
                if np.isfinite(hi[i]):
                    out.append((signal, i))
                continue
            out += [(signal, i, s) for s, bound in ((1, hi[i]), (-1, lo[i])) if np.isfinite(bound)]
    for k, comb in enumerate(limits.z):
        out += [("z", k, s) for s, bound in ((1, comb.hi), (-1, comb.lo)) if np.isfinite(bound)]
    return out


def resolve_target(spec, target=None) -> Target:
    """A target of `spec` (a Spec): None -> the spec's watch; an index -> that component of the
    watched signal; otherwise the grammar of the module doc."""
    if target is None:
        return spec.watch
    z = spec.problem.limits.z
    return parse_target(
        target,
        sizes=signal_sizes(spec.plant, len(z)),
        names=spec.state_names,
        default_signal=spec.watch[0] if spec.watch[0] != "z" else None,
        combinations=[c.name for c in z],
    )
