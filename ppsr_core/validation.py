"""The one home of input validation: real numbers, integers, ranges, vectors, time samples.

Every check raises :class:`~ppsr_core.errors.InvalidInputError` (or the subclass passed as
``error``, e.g. ``InvalidPlanError``) with the offending name under ``details[key]`` (``"name"``
by default; the planner and the viewer use ``"field"``) and the value where it helps; nothing
here uses ``assert``. The messages read ``"<name> must ..."``: the CLI and the REST API show
them as they are.
"""

from __future__ import annotations

import math
from numbers import Integral, Real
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
    error: type[InvalidInputError] = InvalidInputError,
    key: str = "name",
) -> float:
    """``value`` as a finite float within the given bounds.

    Raises:
        InvalidInputError: not a real number (bools and strings refused), not finite, or out
            of bounds.
    """
    if isinstance(value, bool) or not isinstance(value, Real):
        raise error(f"{name} must be a real number, got {value!r}", **{key: name})
    out = float(value)
    if not math.isfinite(out):
        raise error(f"{name} must be finite, got {out}", **{key: name}, value=str(out))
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
        raise error(
            f"{name} must be {limits}, got {out:g}",
            **{key: name},
            value=out,
            **{k: v for k, v in bounds.items() if v is not None},
        )
    return out


def in_range(
    name: str,
    value: Any,
    lo: float,
    hi: float,
    *,
    unit: str = "",
    error: type[InvalidInputError] = InvalidInputError,
    key: str = "field",
) -> float:
    """``value`` as a finite float in ``[lo, hi]`` (the configs' "must lie in" check)."""
    if isinstance(value, bool) or not isinstance(value, Real):
        raise error(f"{name} must be a number", **{key: name})
    out = float(value)
    if not (math.isfinite(out) and lo <= out <= hi):
        space = " " if unit else ""
        raise error(
            f"{name} must lie in [{lo:g}, {hi:g}]{space}{unit}, got {value!r}",
            **{key: name},
            min=lo,
            max=hi,
        )
    return out


def integer(
    name: str,
    value: Any,
    *,
    ge: int | None = None,
    le: int | None = None,
    whole_floats: bool = True,
    error: type[InvalidInputError] = InvalidInputError,
    key: str = "name",
) -> int:
    """``value`` as an int in ``[ge, le]``; integral floats such as ``2.0`` are accepted unless
    ``whole_floats`` is False (a JSON request asks for an integer literal)."""
    if not whole_floats and (isinstance(value, bool) or not isinstance(value, Integral)):
        raise error(f"{name} must be an integer", **{key: name})
    number = real(name, value, ge=ge, le=le, error=error, key=key)
    if number != int(number):
        raise error(f"{name} must be an integer, got {number:g}", **{key: name})
    return int(number)


def choice(
    name: str,
    value: Any,
    allowed: tuple[str, ...],
    *,
    error: type[InvalidInputError] = InvalidInputError,
    key: str = "field",
) -> str:
    """``value`` when it is one of the names in ``allowed`` (``details["allowed"]`` lists them)."""
    if not isinstance(value, str) or value not in allowed:
        raise error(
            f"{name} must be one of {', '.join(allowed)}, got {value!r}",
            **{key: name},
            allowed=list(allowed),
        )
    return value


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


def vector(
    name: str,
    value: Any,
    n: int,
    *,
    flatten: bool = False,
    read_only: bool = True,
    key: str = "name",
) -> np.ndarray:
    """A finite (n,) float64 array (a fresh copy), read-only unless ``read_only`` is False;
    ``flatten`` accepts any shape holding n values (e.g. (1, 3))."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be {n} numbers", **{key: name}) from exc
    if flatten:
        arr = arr.reshape(-1)
    if arr.shape != (n,):
        raise InvalidInputError(
            f"{name} must have shape ({n},), got {np.shape(value)}",
            **{key: name},
            shape=list(np.shape(value)),
        )
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} contains NaN or inf", **{key: name})
    return readonly(arr) if read_only else arr


def vector3(name: str, value: Any, *, unit: bool = False) -> np.ndarray:
    """A finite (3,) float64 array, read-only; normalised when ``unit`` (zero refused)."""
    arr = vector(name, value, 3, read_only=False)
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


class ReadOnlyArrays:
    """Mixin of the frozen dataclasses whose arrays are read-only: they stay read-only when
    unpickled (a plan built in one of the server's building processes crosses back pickled,
    and ``pickle`` hands arrays back writeable)."""

    def __setstate__(self, state: dict[str, Any]) -> None:
        for value in state.values():
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
        self.__dict__.update(state)
