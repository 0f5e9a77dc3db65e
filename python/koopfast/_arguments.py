"""Argument coercion shared by the public wrappers: one place that turns user input into what the
Rust core expects (C-contiguous float64) and raises `InvalidInputError` naming the argument."""

from __future__ import annotations

import math
import numbers

import numpy as np

from ._core import InvalidInputError


def as_float_array(name: str, value, ndim: int | None = None) -> np.ndarray:
    """Return `value` as a C-contiguous float64 array (copying only if needed)."""
    try:
        arr = np.asarray(value)
    except Exception as exc:  # ragged lists and the like
        raise InvalidInputError(f"{name}: could not convert to an array ({exc})") from None
    if arr.dtype.kind not in "biuf":
        raise InvalidInputError(f"{name}: expected real numbers, got dtype {arr.dtype}")
    if ndim is not None and arr.ndim != ndim:
        raise InvalidInputError(f"{name}: expected a {ndim}-d array, got {arr.ndim}-d with shape {arr.shape}")
    if not (arr.flags.c_contiguous and arr.dtype == np.float64):
        try:
            return np.ascontiguousarray(arr, dtype=np.float64)
        except MemoryError:
            raise InvalidInputError(
                f"{name}: too large to convert to a contiguous float64 array ({arr.size * 8 / 2**30:.1f} GiB)"
            ) from None
    return arr


def as_variances(name: str, value) -> list[float]:
    """A scalar or one value per state, as a list (the core checks length and sign)."""
    arr = as_float_array(name, value)
    if arr.ndim > 1:
        raise InvalidInputError(
            f"{name}: expected a scalar or a 1-d array of per-state variances, got shape {arr.shape}"
        )
    return [float(v) for v in np.atleast_1d(arr)]


def as_seed(name: str, value) -> int:
    """A seed in [0, 2**64)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InvalidInputError(f"{name}: expected an integer, got {type(value).__name__}")
    if not 0 <= int(value) < 2**64:
        raise InvalidInputError(f"{name}: expected 0 <= {name} < 2**64, got {value}")
    return int(value)


def as_threads(value) -> int | None:
    """None (all cores) or a positive thread count."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or int(value) < 1:
        raise InvalidInputError(f"threads: expected None or an integer >= 1, got {value!r}")
    return int(value)


def as_positive(name: str, value) -> float:
    """A finite float > 0."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) or value <= 0:
        raise InvalidInputError(f"{name}: expected a finite number > 0, got {value!r}")
    return float(value)


def as_count(name: str, value, minimum: int = 0) -> int:
    """An integer >= minimum."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or int(value) < minimum:
        raise InvalidInputError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return int(value)
