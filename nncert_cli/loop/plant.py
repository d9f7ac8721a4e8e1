"""The linear plant of Section 2, with its uncertainty block.

x[t+1] = A x + B u + B_w w + B_d d + offset
y[t]   = C x + D_w w
a[t]   = C_a x + D_au u + D_aw w
|d[t]| <= Gamma |a[t]|  (elementwise)
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np

from nncert_cli.errors import SpecError
from nncert_cli.types import Matrix, Vector

__all__ = ["Plant", "as_matrix", "make_plant"]


@dataclass(frozen=True)
class Plant:
    A: Matrix  # n x n
    B: Matrix  # n x m
    B_w: Matrix  # n x q
    B_d: Matrix  # n x nd
    C: Matrix  # p x n
    D_w: Matrix  # p x q
    C_a: Matrix  # na x n
    D_au: Matrix  # na x m
    D_aw: Matrix  # na x q
    Gamma: Matrix  # nd x na, nonnegative
    # n: the constant term of a model linearised away from its own rest point (gravity, friction,
    # a set point); None is zero. It moves the equilibrium x* only: the deviations from x*
    # follow the same linear dynamics, so every certificate works on them unchanged.
    offset: Vector | None = None

    def __post_init__(self) -> None:
        if self.offset is None:
            object.__setattr__(self, "offset", np.zeros(self.A.shape[0]))

    @property
    def has_offset(self) -> bool:
        return bool(np.any(self.offset))

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    @property
    def p(self) -> int:
        return self.C.shape[0]

    @property
    def q(self) -> int:
        return self.B_w.shape[1]

    @property
    def nd(self) -> int:
        return self.B_d.shape[1]

    @property
    def na(self) -> int:
        return self.C_a.shape[0]

    @property
    def has_uncertainty(self) -> bool:
        return self.nd > 0 and self.na > 0 and bool(np.any(self.Gamma > 0))


def make_plant(
    A,
    B,
    *,
    B_w=None,
    B_d=None,
    C=None,
    D_w=None,
    C_a=None,
    D_au=None,
    D_aw=None,
    Gamma=None,
    offset=None,
) -> Plant:
    """Build a checked Plant; omitted blocks are zero, C defaults to the identity.

    Sizes not fixed by A, B, C are taken from the first block that names them
    (q from B_w or D_w, nd from B_d or Gamma, na from C_a, D_au, D_aw or Gamma).
    offset: the constant term (n,) of the state update (default zero).
    """
    A = as_matrix("A", A)
    n = A.shape[0]
    _expect("A", A, (n, n))
    B = as_matrix("B", B)
    _expect("B", B, (n, None))
    m = B.shape[1]
    C = np.eye(n) if C is None else as_matrix("C", C)
    _expect("C", C, (None, n))
    p = C.shape[0]
    given = {
        name: as_matrix(name, value)
        for name, value in dict(B_w=B_w, B_d=B_d, D_w=D_w, C_a=C_a, D_au=D_au, D_aw=D_aw, Gamma=Gamma).items()
        if value is not None
    }
    q, q_from = _size_from(given, ("B_w", 1), ("D_w", 1), ("D_aw", 1))
    nd, nd_from = _size_from(given, ("B_d", 1), ("Gamma", 0))
    na, na_from = _size_from(given, ("C_a", 0), ("D_au", 0), ("D_aw", 0), ("Gamma", 1))
    # Say where an inferred size came from: the block at fault may be the one that set it.
    origin = {"q": q_from, "nd": nd_from, "na": na_from}
    uses = {
        "B_w": ("q",),
        "B_d": ("nd",),
        "D_w": ("q",),
        "C_a": ("na",),
        "D_au": ("na",),
        "D_aw": ("na", "q"),
        "Gamma": ("nd", "na"),
    }
    shapes = {
        "B_w": (n, q),
        "B_d": (n, nd),
        "D_w": (p, q),
        "C_a": (na, n),
        "D_au": (na, m),
        "D_aw": (na, q),
        "Gamma": (nd, na),
    }
    built = {}
    for name, shape in shapes.items():
        if name in given:
            sources = [f"{size} from {origin[size]}" for size in uses[name] if origin[size] not in (None, name)]
            _expect(name, given[name], shape, f" ({', '.join(sources)})" if sources else "")
            built[name] = given[name]
        else:
            built[name] = np.zeros(shape)
    if np.any(built["Gamma"] < 0):
        raise SpecError("Gamma: entries must be nonnegative (|d| <= Gamma |a|)")
    no_channel = not np.any(built["B_d"]) or not (
        np.any(built["C_a"]) or np.any(built["D_au"]) or np.any(built["D_aw"])
    )
    if np.any(built["Gamma"] > 0) and no_channel:
        raise SpecError("Gamma: the uncertainty has no channel into the loop (give B_d and one of C_a, D_au, D_aw)")
    return Plant(A=A, B=B, C=C, **built, offset=None if offset is None else as_vector("offset", offset, n))


def as_vector(name: str, value, size: int) -> Vector:
    """A finite float64 vector of `size` entries (a list, or an n x 1 / 1 x n matrix), or a
    SpecError naming the field and the length found."""
    arr = as_matrix(name, value)
    if 1 not in arr.shape or arr.size != size:
        raise SpecError(f"{name}: expected {size} entries (one per state), got {arr.shape[0]}x{arr.shape[1]}")
    return arr.reshape(size)


def as_matrix(name: str, value) -> Matrix:
    """A finite float64 2-D array, or a SpecError naming the field."""
    if isinstance(value, list):
        _check_rows(name, value)
    elif not isinstance(value, (np.ndarray, tuple)):
        _check_number(name, value, what="a matrix (a list of rows)")
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise SpecError(f"{name}: expected a matrix of numbers (a list of rows)") from None
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    elif arr.ndim == 1:
        # A flat list is a column: the common case for B, B_w with one input.
        arr = arr.reshape(-1, 1)
    if arr.ndim != 2:
        raise SpecError(f"{name}: expected a matrix (list of rows), got {arr.ndim} dimensions")
    bad = np.argwhere(~np.isfinite(arr))
    if bad.size:
        i, j = bad[0]
        raise SpecError(f"{name}: entries must be finite numbers (found {arr[i, j]} at row {i}, column {j})")
    return arr


MAX_ENTRIES = 1_000_000  # per matrix: far beyond any plant nncert can certify


def _check_rows(name: str, rows: list) -> None:
    """Check a list (of rows) from YAML before numpy sees it.

    numpy would turn True into 1.0, '1e-3' into 0.001 and None into NaN, and would try to convert
    an alias-expanded YAML bomb entry by entry; this looks two levels deep at most.
    """
    if any(isinstance(row, np.ndarray) for row in rows):
        return  # numpy rows from library code: numpy checks them
    if not rows:
        raise SpecError(f"{name}: expected a non-empty matrix, got an empty list")
    if not any(isinstance(row, list) for row in rows):  # a flat list is a column
        if len(rows) > MAX_ENTRIES:
            raise SpecError(f"{name}: {len(rows)}x1 is too large (at most {MAX_ENTRIES} entries)")
        cells = ((f"{name}[{i}]", v) for i, v in enumerate(rows))
    else:
        width = len(rows[0]) if isinstance(rows[0], list) else 1
        for i, row in enumerate(rows):
            if not isinstance(row, list):
                raise SpecError(f"{name}: row {i} is {row!r:.40}, expected a list (a matrix is a list of rows)")
            if len(row) != width:
                raise SpecError(f"{name}: row {i} has {len(row)} entries, row 0 has {width}")
        if len(rows) * width > MAX_ENTRIES:
            raise SpecError(f"{name}: {len(rows)}x{width} is too large (at most {MAX_ENTRIES} entries)")
        cells = ((f"{name}[{i}][{j}]", v) for i, row in enumerate(rows) for j, v in enumerate(row))
    for where, v in cells:
        if isinstance(v, list):
            raise SpecError(f"{name}: expected a matrix (a list of rows), got more than 2 levels of nesting")
        _check_number(where, v)


def _check_number(where: str, v, what: str = "a number") -> None:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.number)):
        raise SpecError(f"{where}: expected {what}, got {v!r:.40}")
    if isinstance(v, int) and abs(v) > sys.float_info.max:
        raise SpecError(f"{where}: expected a finite number, got an integer too large for a float")


def _expect(name: str, arr: Matrix, shape: tuple[int | None, int | None], why: str = "") -> None:
    rows, cols = shape
    if (rows is not None and arr.shape[0] != rows) or (cols is not None and arr.shape[1] != cols):
        want = f"{'?' if rows is None else rows}x{'?' if cols is None else cols}"
        raise SpecError(f"{name}: expected {want}, got {arr.shape[0]}x{arr.shape[1]}{why}")


def _size_from(given: dict[str, Matrix], *candidates: tuple[str, int]) -> tuple[int, str | None]:
    for name, axis in candidates:
        if name in given:
            return given[name].shape[axis], name
    return 0, None
