"""Input checks shared by every rhinous package: each returns the checked value or raises the
project's own error (:mod:`ultrasound.errors`) naming the bad value and the allowed range.

Part of the shared base of the bottom layer, with :mod:`ultrasound.errors` (the error types),
:mod:`ultrasound.config` (TOML files: :class:`~ultrasound.config.TomlChecker`,
:func:`~ultrasound.config.setting`) and ``ultrasound.__version__``; ``acquisition``, ``robots``
and ``fusion`` use these instead of writing their own.

Examples
--------
>>> from ultrasound.validate import positive, in_range
>>> positive("fs", 40e6, "Hz")
40000000.0
>>> in_range("yaw", 200.0, -180.0, 180.0, "deg")
Traceback (most recent call last):
...
ultrasound.errors.ParameterError: yaw = 200.0 deg is outside the allowed range [-180, 180] deg
"""

from __future__ import annotations

import math

import numpy as np

from .errors import DataError, ParameterError, ShapeError

__all__ = ["positive", "in_range", "finite_array", "points"]


def positive(name: str, value, unit: str = "") -> float:
    """Return ``value`` as float, raising :class:`ParameterError` unless finite and > 0."""
    v = float(value)
    if not math.isfinite(v) or v <= 0.0:
        raise ParameterError(f"{name} = {value!r}{' ' + unit if unit else ''} must be a finite number > 0")
    return v


def in_range(name: str, value, lo: float, hi: float, unit: str = "", *,
             lo_open: bool = False, hi_open: bool = False) -> float:
    """Return ``value`` as float, raising :class:`ParameterError` unless inside [lo, hi]."""
    v = float(value)
    bad = not math.isfinite(v) or (v <= lo if lo_open else v < lo) or (v >= hi if hi_open else v > hi)
    if bad:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        u = f" {unit}" if unit else ""
        raise ParameterError(f"{name} = {value!r}{u} is outside the allowed range {left}{lo:g}, {hi:g}{right}{u}")
    return v


def finite_array(name: str, a, *, dtype=None) -> np.ndarray:
    """Return ``a`` as an array, raising :class:`DataError` if it holds NaN or inf."""
    arr = np.asarray(a) if dtype is None else np.asarray(a, dtype=dtype)
    if arr.dtype.kind not in "biufc":
        raise DataError(f"{name} must be numeric, got dtype {arr.dtype}")
    if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
        n_bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise DataError(f"{name} holds {n_bad} NaN or inf value(s) out of {arr.size}; clean the data first")
    return arr


def points(name: str, a) -> np.ndarray:
    """Return an ``(..., 3)`` float64 array of positions in metres."""
    arr = finite_array(name, a, dtype=np.float64)
    if arr.ndim < 1 or arr.shape[-1] != 3:
        raise ShapeError(f"{name} must have shape (..., 3) (x, y, z in m), got {arr.shape}")
    return arr
