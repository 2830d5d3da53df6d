"""Input validation shared by the physiology modules (private).

Every check raises :class:`~ppsr_core.errors.InvalidInputError` with the offending name and
value in ``details``; nothing here uses ``assert``.
"""

from __future__ import annotations

import math
from numbers import Real
from typing import Any

import numpy as np

from ppsr_core.errors import InvalidInputError


def real(
    name: str,
    value: Any,
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
) -> float:
    """``value`` as a finite float within the given bounds.

    Raises:
        InvalidInputError: not a real number (bools and strings refused), not finite, or out
            of bounds.
    """
    if isinstance(value, bool) or not isinstance(value, Real):
        raise InvalidInputError(f"{name} must be a real number, got {value!r}", name=name)
    out = float(value)
    if not math.isfinite(out):
        raise InvalidInputError(f"{name} must be finite, got {out}", name=name, value=str(out))
    bounds = {"gt": gt, "ge": ge, "lt": lt, "le": le}
    failed = (
        (gt is not None and not out > gt)
        or (ge is not None and not out >= ge)
        or (lt is not None and not out < lt)
        or (le is not None and not out <= le)
    )
    if failed:
        limits = ", ".join(
            f"{sym} {b:g}"
            for sym, b in zip((">", ">=", "<", "<="), bounds.values(), strict=True)
            if b is not None
        )
        raise InvalidInputError(
            f"{name} must be {limits}, got {out:g}",
            name=name,
            value=out,
            **{k: v for k, v in bounds.items() if v is not None},
        )
    return out


def integer(name: str, value: Any, *, ge: int, le: int) -> int:
    """``value`` as an int in ``[ge, le]`` (integral floats such as ``2.0`` accepted)."""
    number = real(name, value, ge=ge, le=le)
    if number != int(number):
        raise InvalidInputError(f"{name} must be an integer, got {number:g}", name=name)
    return int(number)


def times(t: Any, name: str = "t") -> tuple[np.ndarray, bool]:
    """Time samples as a float64 array (any shape) and whether the input was a scalar.

    Raises:
        InvalidInputError: not numeric, or containing NaN/inf.
    """
    try:
        arr = np.asarray(t)
    except Exception as exc:  # ragged sequences and the like
        raise InvalidInputError(f"{name} must be a number or a numeric array", name=name) from exc
    if arr.dtype.kind not in "iuf":
        raise InvalidInputError(
            f"{name} must be a number or a numeric array, got dtype {arr.dtype}", name=name
        )
    arr = arr.astype(np.float64, copy=False)
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} contains NaN or inf", name=name)
    return arr, arr.ndim == 0


def out(values: np.ndarray, scalar: bool) -> float | np.ndarray:
    """A float for scalar input, else the array itself."""
    return float(values) if scalar else values


def vector3(name: str, value: Any, *, unit: bool = False) -> np.ndarray:
    """A finite (3,) float64 array, read-only; normalised when ``unit`` (zero refused)."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a 3-vector of numbers", name=name) from exc
    if arr.shape != (3,):
        raise InvalidInputError(
            f"{name} must have shape (3,), got {arr.shape}", name=name, shape=list(arr.shape)
        )
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} contains NaN or inf", name=name)
    if unit:
        norm = float(np.linalg.norm(arr))
        if norm < 1e-12:
            raise InvalidInputError(f"{name} must be a non-zero direction", name=name)
        arr = arr / norm
    return readonly(arr)


def readonly(arr: np.ndarray) -> np.ndarray:
    """``arr`` flagged read-only (callers pass their own fresh arrays)."""
    arr.setflags(write=False)
    return arr
