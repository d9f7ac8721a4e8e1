"""Units of the spec's numbers: what one unit of a limit, bound or attack level is, physically.

The plant's matrices are in its own coordinates: SI units (m, m/s, rad, rad/s, N, ...) unless
a unit is given as a bare number. A unit is written as
    "m", "deg/s", "0.014 deg", "2 cm"    a symbol of the table below, optionally times a number;
    2.443e-4                             a bare number: the value of one unit in plant coordinates.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from nncert_cli.errors import SpecError

# Value of one unit in SI (angles in rad). Symbols are case-sensitive (m is metre, M is not a unit).
SYMBOLS: dict[str, float] = {
    "1": 1.0,
    "m": 1.0,
    "cm": 1e-2,
    "mm": 1e-3,
    "km": 1e3,
    "m/s": 1.0,
    "cm/s": 1e-2,
    "mm/s": 1e-3,
    "km/h": 1.0 / 3.6,
    "m/s^2": 1.0,
    "m/s2": 1.0,
    "g0": 9.80665,
    "rad": 1.0,
    "mrad": 1e-3,
    "deg": math.pi / 180.0,
    "rad/s": 1.0,
    "deg/s": math.pi / 180.0,
    "rad/s^2": 1.0,
    "deg/s^2": math.pi / 180.0,
    "rpm": 2.0 * math.pi / 60.0,
    "s": 1.0,
    "ms": 1e-3,
    "N": 1.0,
    "kN": 1e3,
    "N m": 1.0,
    "Nm": 1.0,
    "kg": 1.0,
    "V": 1.0,
    "A": 1.0,
    "W": 1.0,
    "%": 1e-2,
}
_TEXT = re.compile(r"^\s*(?P<number>[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)?\s*(?P<symbol>\S.*?)?\s*$")


@dataclass(frozen=True)
class Unit:
    """One unit: `scale` is its value in plant coordinates, `name` how tables and JSON show it."""

    scale: float
    name: str


def parse_unit(field: str, value) -> Unit:
    """A Unit from a spec value (a string such as '0.014 deg', or a positive number)."""
    if isinstance(value, bool):
        raise SpecError(f"{field}: expected a unit such as 'm', 'deg' or '0.014 deg', got {value!r}")
    if isinstance(value, (int, float)):
        try:
            scale = float(value)
        except OverflowError:  # an integer beyond float64
            scale = math.inf
        if not (math.isfinite(scale) and scale > 0):
            raise SpecError(f"{field}: a unit given as a number must be positive and finite, got {value!r}")
        return Unit(scale, f"x {scale:g}")
    if not isinstance(value, str):
        raise SpecError(f"{field}: expected a unit such as 'm', 'deg' or '0.014 deg', got {value!r:.40}")
    match = _TEXT.match(value)
    symbol = match["symbol"] if match else None
    if match is None or symbol is None or symbol not in SYMBOLS:
        raise SpecError(
            f"{field}: cannot read {value!r:.40} as a unit (an optional number and one of "
            f"{', '.join(s for s in SYMBOLS if s != '1')})"
        )
    factor = float(match["number"]) if match["number"] else 1.0
    scale = factor * SYMBOLS[symbol]
    if not (math.isfinite(scale) and scale > 0):
        raise SpecError(f"{field}: the unit {value!r:.40} must be a positive multiple")
    return Unit(scale, " ".join(value.split()))
