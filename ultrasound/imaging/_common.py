"""Input checks and geometry shared by the imaging back ends (internal).

Everything here is plain numpy and independent of the back end. The conventions:

* ``data`` is either a full matrix ``(n_tx, n_rx, n_samples)`` (``pairs="fmc"``) or a
  set of pulse-echo A-scans ``(n_el, n_samples)`` with tx == rx (``pairs="diag"``).
* The value of a trace at fractional sample ``s`` is the zero-extended linear
  interpolation ``(1 - f) x[k] + f x[k + 1]`` with ``k = floor(s)``, ``f = s - k`` and
  ``x[k] = 0`` outside ``0 <= k < n_samples``: samples outside the record contribute 0.
* Delays in samples are ``(time of flight - t0) * fs``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..validate import finite_array, in_range, points, positive
from ..array import DualPlaneArray, LinearArray
from ..errors import GeometryError, ParameterError, ShapeError

#: Allowed sound speed range in m/s (gases excluded; water is ~1400-1560 m/s).
C_RANGE = (100.0, 10000.0)


@dataclass(frozen=True)
class Geometry:
    """Element positions, normals and (optionally) in-plane axes, all ``(n, 3)``."""

    positions: np.ndarray
    normals: np.ndarray
    axes: np.ndarray | None
    f0: float | None
    planar: bool = False  # all elements on one face: one normal, positions perpendicular to it

    @property
    def n(self) -> int:
        return self.positions.shape[0]


def geometry(array) -> Geometry:
    """Normalise a LinearArray, DualPlaneArray or ``(n, 3)`` position array."""
    if isinstance(array, LinearArray):
        ax = np.repeat(np.asarray(array.axis, dtype=np.float64)[None, :], array.n_elements, axis=0)
        return Geometry(np.asarray(array.positions, dtype=np.float64),
                        np.asarray(array.normals, dtype=np.float64), ax, float(array.f0), True)
    if isinstance(array, DualPlaneArray):
        subs = (array.upper, array.lower)
        pos_all = np.asarray(array.positions, dtype=np.float64)
        ax = np.concatenate([np.repeat(np.asarray(s.axis)[None, :], s.n_elements, axis=0) for s in subs])
        nrm = np.concatenate([s.normals for s in subs])
        return Geometry(np.asarray(array.positions, dtype=np.float64), nrm.astype(np.float64),
                        ax.astype(np.float64), float(max(s.f0 for s in subs)), _is_planar(pos_all, nrm))
    pos = points("array", array)
    if pos.ndim != 2 or pos.shape[0] < 1:
        raise ShapeError(f"array must be a LinearArray, a DualPlaneArray or element positions "
                         f"of shape (n, 3) in m, got shape {pos.shape}")
    nrm = np.zeros_like(pos)
    nrm[:, 0] = 1.0
    return Geometry(pos, nrm, None, None, _is_planar(pos, nrm))


def _is_planar(pos: np.ndarray, nrm: np.ndarray) -> bool:
    n0 = nrm[0]
    return bool(np.allclose(nrm, n0[None, :], atol=1e-12)
                and np.allclose((pos - pos[0]) @ n0, 0.0, atol=1e-12))


def check_scalars(geom: Geometry, c, fs, t0) -> tuple[float, float, float]:
    """Validate c (m/s), fs (Hz) against the array's f0, and t0 (s)."""
    c = in_range("c", c, C_RANGE[0], C_RANGE[1], "m/s")
    fs = positive("fs", fs, "Hz")
    if geom.f0 is not None and fs <= 2.0 * geom.f0:
        raise ParameterError(f"fs = {fs:g} Hz must be > 2 * f0 = {2.0 * geom.f0:g} Hz (Nyquist) "
                             f"for an array centred at f0 = {geom.f0:g} Hz")
    t0 = float(t0)
    if not math.isfinite(t0):
        raise ParameterError(f"t0 = {t0!r} s must be a finite time")
    return c, fs, t0


def check_f_number(f_number) -> float | None:
    """``None`` (full aperture) or a float in (0, 100]."""
    if f_number is None:
        return None
    return in_range("f_number", f_number, 0.0, 100.0, lo_open=True)


def check_data(data, n_el: int, pairs: str) -> np.ndarray:
    """Validate the sample array's shape and values; returns it as float32 or complex64."""
    arr = np.asarray(data)
    if arr.dtype.kind not in "biufc":
        raise ShapeError(f"data must be a numeric array, got dtype {arr.dtype}")
    if pairs == "fmc":
        want = f"(n_tx, n_rx, n_samples) = ({n_el}, {n_el}, n_samples)"
        ok = arr.ndim == 3 and arr.shape[0] == n_el and arr.shape[1] == n_el
    else:
        want = f"(n_el, n_samples) = ({n_el}, n_samples)"
        ok = arr.ndim == 2 and arr.shape[0] == n_el
    if not ok:
        raise ShapeError(f"data must have shape {want} for a {n_el}-element array, got {arr.shape}")
    if arr.shape[-1] < 2:
        raise ShapeError(f"data needs at least 2 samples per trace, got shape {arr.shape}")
    arr = finite_array("data", arr)
    dtype = np.complex64 if arr.dtype.kind == "c" else np.float32
    return np.ascontiguousarray(arr, dtype=dtype)


def check_grid(grid) -> np.ndarray:
    """Validate an ``(..., 3)`` point set in m."""
    g = points("grid", grid)
    if g.ndim < 1:
        raise ShapeError(f"grid must have shape (..., 3), got {g.shape}")
    return g


def depth_lateral(geom: Geometry, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth along each element normal and lateral offset in the array plane.

    Parameters
    ----------
    pts : (P, 3) ndarray
        Points in m.

    Returns
    -------
    depth, lateral : (n, P) ndarrays
        ``depth = (p - e) . normal``; ``lateral = |(p - e) . axis|`` for a linear array
        (the offset along the array within its imaging plane) or, for bare element
        positions, the distance of ``p`` from the element's normal line.
    """
    d = pts[None, :, :] - geom.positions[:, None, :]
    depth = np.einsum("npk,nk->np", d, geom.normals)
    if geom.axes is not None:
        lateral = np.abs(np.einsum("npk,nk->np", d, geom.axes))
    else:
        lateral = np.sqrt(np.maximum(np.einsum("npk,npk->np", d, d) - depth * depth, 0.0))
    return depth, lateral


def check_in_front(geom: Geometry, pts: np.ndarray) -> None:
    """Raise GeometryError if any point has depth <= 0 along some element's normal."""
    if pts.shape[0] == 0:
        return
    if geom.planar:  # one face: the depth is the same for every element
        depth = (pts @ geom.normals[0] - float(geom.positions[0] @ geom.normals[0]))[None, :]
    else:
        depth = depth_lateral(geom, pts)[0]
    if depth.min() <= 0.0:
        bad = depth <= 0.0
        e, p = np.unravel_index(int(np.argmax(bad)), bad.shape)
        n_bad = int(np.count_nonzero(np.any(bad, axis=0)))
        raise GeometryError(
            f"{n_bad} image point(s) lie at or behind the array face, e.g. point "
            f"{tuple(float(v) for v in pts[p])} m at depth {float(depth[e, p]):g} m along the "
            f"normal of element {int(e)}; image points must have depth > 0")


def aperture_mask(geom: Geometry, pts: np.ndarray, f_number: float | None) -> np.ndarray | None:
    """Boxcar F-number apodisation: element e sees point p if |lateral| <= depth / (2 F).

    Returns an ``(n, P)`` bool array, or ``None`` for the full aperture.
    """
    if f_number is None:
        return None
    if geom.planar and geom.axes is not None and np.allclose(geom.axes, geom.axes[0][None, :], atol=1e-12):
        # one linear array: depth is per point, lateral offset = |u_p - u_e| along the axis
        n0, a0 = geom.normals[0], geom.axes[0]
        depth = (pts @ n0 - float(geom.positions[0] @ n0))[None, :]
        lateral = np.abs((pts @ a0)[None, :] - (geom.positions @ a0)[:, None])
    else:
        depth, lateral = depth_lateral(geom, pts)
    return lateral <= depth / (2.0 * f_number) * (1.0 + 1e-12) + 1e-15


def n_contributing(mask_tx: np.ndarray | None, mask_rx: np.ndarray | None, n_tx: int, n_rx: int,
                   n_pix: int, pairs: str) -> np.ndarray:
    """Number of (tx, rx) pairs that contribute to each pixel, ``(P,)`` float64."""
    if pairs == "diag":
        if mask_tx is None and mask_rx is None:
            return np.full(n_pix, float(n_tx))
        m = np.ones((n_tx, n_pix), bool)
        if mask_tx is not None:
            m &= mask_tx
        if mask_rx is not None:
            m &= mask_rx
        return m.sum(axis=0).astype(np.float64)
    a = np.full(n_pix, float(n_tx)) if mask_tx is None else mask_tx.sum(axis=0).astype(np.float64)
    b = np.full(n_pix, float(n_rx)) if mask_rx is None else mask_rx.sum(axis=0).astype(np.float64)
    return a * b
