"""Components of the loop's signals, by name: the one grammar of `watch:` and of targets.

A component is (signal, index) with signal 'x' (state), 'y' (measurement) or 'u' (control):
    'x[2]', 'y[0]', 'u[0]'     a signal and an index
    'theta'                    a state name (plant.state_names)
    2  or  '2'                 an index of `default_signal` (only where one is given)
    ('x', 2)                   already parsed
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

import numpy as np

from nncert_cli.errors import ArgumentError

SIGNALS = ("x", "y", "u")
Target = tuple[str, int]  # (signal, index): ('x', 2) is the cart-pole's pole angle

_COMPONENT = re.compile(r"^(?P<signal>[xyu])\[(?P<index>\d+)\]$")


def signal_sizes(plant) -> dict[str, int]:
    """{'x': n, 'y': p, 'u': m} of a plant."""
    return {"x": plant.n, "y": plant.p, "u": plant.m}


def parse_target(
    value,
    *,
    sizes: Mapping[str, int],
    names: Sequence[str] = (),
    default_signal: str | None = None,
    argument: str = "target",
) -> Target:
    """The component `value` names (see the module doc), checked against `sizes`.

    Raises ArgumentError(argument, ...) naming what was expected; a caller that reads a file
    turns it into its own kind (the spec's `watch:` into a SpecError)."""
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
    return signal, index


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


def label(target: Target, names: Sequence[str] = ()) -> str:
    """'theta' for a named state, else 'x[2]', 'y[0]', 'u[0]'."""
    signal, index = target
    if signal == "x" and index < len(names):
        return names[index]
    return f"{signal}[{index}]"


def limited_targets(limits) -> list[Target]:
    """Every component with a finite limit, in the order x, y, u (Limits of problem.py)."""
    return [(signal, int(i)) for signal in SIGNALS for i in np.nonzero(np.isfinite(getattr(limits, signal)))[0]]


def resolve_target(spec, target=None) -> Target:
    """A target of `spec` (a Spec): None -> the spec's watch; an index -> that component of the
    watched signal; otherwise the grammar of the module doc."""
    if target is None:
        return spec.watch
    return parse_target(target, sizes=signal_sizes(spec.plant), names=spec.state_names, default_signal=spec.watch[0])
