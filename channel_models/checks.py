"""Argument checks shared by the pure modules (raise :class:`ArgumentError`)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from channel_models.errors import ArgumentError

FloatArray = NDArray[np.float64]


def as_array(name: str, value: Any, shape: tuple[int, ...]) -> FloatArray:
    """Return ``value`` as a finite float64 array of ``shape`` or raise.

    The error names the argument, the expected shape and what was got.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ArgumentError(
            f"{name}: expected a numeric array of shape {shape}, got {type(value).__name__}"
        ) from exc
    if arr.shape != shape:
        raise ArgumentError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        where = tuple(int(i) for i in bad)
        raise ArgumentError(
            f"{name}: expected finite values, got {arr[tuple(bad)]} at index {where}"
        )
    return arr


def finite_float(name: str, value: Any, *, low: float = -math.inf, high: float = math.inf) -> float:
    """Return ``value`` as a finite float in ``[low, high]`` or raise."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise ArgumentError(f"{name}: expected a number, got {type(value).__name__}")
    out = float(value)
    if not math.isfinite(out) or not low <= out <= high:
        raise ArgumentError(f"{name}: expected a finite number in [{low}, {high}], got {value!r}")
    return out


def int_in(name: str, value: Any, *, low: int, high: int | None = None) -> int:
    """Return ``value`` as an int in ``[low, high]`` or raise."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ArgumentError(f"{name}: expected an integer, got {type(value).__name__}")
    out = int(value)
    if out < low or (high is not None and out > high):
        upper = "inf" if high is None else str(high)
        raise ArgumentError(f"{name}: expected an integer in [{low}, {upper}], got {out}")
    return out
