"""Checks of the env constructors' numeric arguments.

A NaN goal or a negative radius builds an env that runs and returns NaN rewards or never
terminates, so the constructors refuse such values at once, naming the argument.

Examples:
    >>> from torchrl_bpr.envs._checks import number
    >>> number("radius", -1.0, positive=True)
    Traceback (most recent call last):
        ...
    ValueError: radius must be a finite number > 0, got -1.0
"""

from __future__ import annotations

from typing import Any

import numpy as np


def number(name: str, value: Any, *, positive: bool = False, non_negative: bool = False) -> float:
    """``value`` as a finite float (``> 0`` with ``positive``, ``>= 0`` with ``non_negative``)."""
    bound = " > 0" if positive else " >= 0" if non_negative else ""
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = float("nan")
    if not np.isfinite(x) or (positive and x <= 0) or (non_negative and x < 0):
        raise ValueError(f"{name} must be a finite number{bound}, got {value!r}")
    return x


def vector(name: str, value: Any, size: int) -> np.ndarray:
    """``value`` as ``size`` finite float64 numbers."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.size != size or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be {size} finite numbers, got {value!r}")
    return arr.reshape(size)


def interval(name: str, value: Any) -> tuple[float, float]:
    """``value`` as a finite ``(low, high)`` with ``low < high``."""
    low, high = vector(name, value, 2)
    if not low < high:
        raise ValueError(f"{name} must be (low, high) with low < high, got {value!r}")
    return float(low), float(high)


def non_negative_int(name: str, value: Any) -> int:
    """``value`` as an integer ``>= 0`` (a seed)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
    return int(value)
