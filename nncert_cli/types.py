"""Array type aliases used across nncert (all numeric work is float64)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["Matrix", "Vector"]

Vector = npt.NDArray[np.float64]
Matrix = npt.NDArray[np.float64]
