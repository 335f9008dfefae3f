"""Image-quality figures: peak position and -6 dB widths of a point-spread function.

Functions of arrays only; used by the tests, the ``rhinous image`` summary and the
benchmarks to compare images with the simulator's truth.

Examples
--------
>>> import numpy as np
>>> x = np.linspace(-1e-3, 1e-3, 401)
>>> profile = np.exp(-x**2 / (2 * (0.2e-3) ** 2))
>>> round(width_at_level(profile, x, -6.0) * 1e3, 3)    # 2 sigma sqrt(2 ln(1/0.501)) = 2.350 sigma
0.47
"""

from __future__ import annotations

import numpy as np

from .validate import finite_array
from .errors import ParameterError, ShapeError

__all__ = ["width_at_level", "peak_position", "point_spread"]


def _crossing(x0, x1, v0, v1, level):
    return x0 + (level - v0) * (x1 - x0) / (v1 - v0)


def width_at_level(profile, coords, level_db=-6.0) -> float:
    """Width (in the units of ``coords``) of the main lobe of ``profile`` at ``level_db``.

    The lobe is the contiguous run around the maximum that stays above
    ``max * 10**(level_db / 20)``; its edges are found by linear interpolation.

    Raises
    ------
    ParameterError
        If the lobe reaches an end of the profile (the width is not measurable).
    """
    p = np.abs(finite_array("profile", profile, dtype=None)).astype(np.float64).ravel()
    x = finite_array("coords", coords, dtype=np.float64).ravel()
    if p.size != x.size or p.size < 3:
        raise ShapeError(f"profile and coords must be 1-D of equal length >= 3, got {p.size} and {x.size}")
    if level_db >= 0:
        raise ParameterError(f"level_db = {level_db} must be < 0 dB")
    k = int(np.argmax(p))
    level = p[k] * 10.0 ** (level_db / 20.0)
    lo = k
    while lo > 0 and p[lo - 1] >= level:
        lo -= 1
    hi = k
    while hi < p.size - 1 and p[hi + 1] >= level:
        hi += 1
    if lo == 0 or hi == p.size - 1:
        raise ParameterError(f"the {level_db:g} dB lobe reaches the end of the profile; widen the grid")
    left = _crossing(x[lo - 1], x[lo], p[lo - 1], p[lo], level)
    right = _crossing(x[hi], x[hi + 1], p[hi], p[hi + 1], level)
    return float(abs(right - left))


def peak_position(image, lateral, depth):
    """Sub-pixel (lateral, depth) position in m of the maximum of a 2-D magnitude image.

    ``image`` is (n_depth, n_lateral) on the axes ``depth`` and ``lateral`` (m); the
    position is refined by a parabola through the peak and its neighbours on each axis.
    """
    img = np.abs(finite_array("image", image, dtype=None)).astype(np.float64)
    lat = np.asarray(lateral, dtype=np.float64).ravel()
    dep = np.asarray(depth, dtype=np.float64).ravel()
    if img.shape != (dep.size, lat.size):
        raise ShapeError(f"image shape {img.shape} must be (len(depth), len(lateral)) = {(dep.size, lat.size)}")
    iz, ix = np.unravel_index(int(np.argmax(img)), img.shape)

    def refine(v, i, axis):
        if 0 < i < v.size - 1:
            a, b, c = v[i - 1], v[i], v[i + 1]
            den = a - 2 * b + c
            off = 0.5 * (a - c) / den if den != 0 else 0.0
            return axis[i] + off * (axis[1] - axis[0])
        return axis[i]

    return float(refine(img[iz, :], ix, lat)), float(refine(img[:, ix], iz, dep))


def point_spread(image, lateral, depth, level_db=-6.0) -> dict:
    """Peak position and lateral/axial widths at ``level_db`` of a point-target image.

    Returns a dict with ``lateral``, ``depth`` (peak position, m), ``lateral_width`` and
    ``axial_width`` (m) measured through the peak pixel.
    """
    img = np.abs(np.asarray(image))
    x, z = peak_position(img, lateral, depth)
    iz, ix = np.unravel_index(int(np.argmax(img)), img.shape)
    return {"lateral": x, "depth": z,
            "lateral_width": width_at_level(img[iz, :], lateral, level_db),
            "axial_width": width_at_level(img[:, ix], depth, level_db)}
