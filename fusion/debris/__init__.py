"""The debris map: aperture-synthesis images compounded into a world voxel grid, and its surface.

Every function works on arrays (images, their pixels' world positions, weights, point clouds);
the writers at the end are the only ones that touch files. See ``docs/debris_map.md`` for the
method, the definitions (known voxel, surface level, insonified truth) and measured figures.

Pipeline
--------
1. ``compound(images, positions, weights, grid=VoxelGrid.around(...))``: pixel-nearest-voxel
   (PNN) bin filling; per voxel the weighted mean, the maximum, the weight sum and the count.
   Weights per image from :func:`image_weight` (SNR and position covariance).
2. ``fill_holes(volume)``: normalised Gaussian convolution of unknown voxels where the share of
   known voxels in the neighbourhood is at least ``min_known_ratio``.
3. ``isosurface(volume)`` (pyvista ``contour``) at :func:`surface_level` (a fraction of a robust
   maximum), and/or :func:`first_echo_points` (per-beam first echo peak picking).
4. ``insonified_truth(...)`` and ``score_surface(...)``: accuracy and completeness (thesis
   Eqs. 5.2, 5.3) at 20 mm and 5 mm, completeness against the insonified part of the truth.
5. Writers: :func:`write_vti`, :func:`write_vtp`, :func:`write_hdf5`, :func:`render_png`.

Example
-------
>>> import numpy as np
>>> img = np.zeros((4, 5)); img[2, :] = 1.0
>>> pix = np.stack(np.meshgrid(np.arange(5) * 1e-3, [0.0], np.arange(4) * 1e-3, indexing="ij"),
...                axis=-1)[:, 0].transpose(1, 0, 2)          # (4, 5, 3): depth along z
>>> grid = VoxelGrid.around(pix, spacing=1e-3)
>>> vol = compound([img], [pix], grid=grid, backend="numpy")
>>> int(vol.count.sum()), float(vol.maximum.max())
(20, 1.0)
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ultrasound.errors import DataError, GeometryError, ParameterError, ShapeError
from ultrasound._validate import finite_array, in_range, points, positive

__all__ = ["VoxelGrid", "DebrisVolume", "DebrisMap", "View", "debris_map", "write_products", "compound", "merge", "fill_holes", "image_weight",
           "surface_level", "isosurface", "first_echo_points", "grating_ghost_mask", "truth_samples", "insonified_truth",
           "score_surface", "simulate_view", "write_vti", "write_vtp", "write_hdf5", "render_png",
           "yaw_pose"]

MAX_VOXELS = 200_000_000


# --------------------------------------------------------------------------------------------
# grid and volume


@dataclass(frozen=True)
class VoxelGrid:
    """A regular world-frame voxel grid (cubic voxels).

    Attributes
    ----------
    origin : (3,) ndarray
        Centre of voxel ``[0, 0, 0]``, m (world frame: x forward, y left, z up).
    spacing : float
        Voxel edge, m.
    shape : (3,) tuple of int
        Voxels along x, y, z.

    Example
    -------
    >>> g = VoxelGrid((0.0, 0.0, 0.0), 1e-3, (10, 10, 5))
    >>> g.index([[0.0021, 0.0, 0.0], [1.0, 0.0, 0.0]])
    array([100,  -1])
    """

    origin: tuple
    spacing: float
    shape: tuple

    def __post_init__(self):
        o = finite_array("origin", self.origin, dtype=np.float64).reshape(-1)
        if o.shape != (3,):
            raise ShapeError(f"origin must have shape (3,), got {np.shape(self.origin)}")
        h = positive("spacing", self.spacing, "m")
        shp = tuple(int(s) for s in np.asarray(self.shape).reshape(-1))
        if len(shp) != 3 or any(s < 1 for s in shp) or any(int(s) != s for s in np.asarray(self.shape).ravel()):
            raise ShapeError(f"shape must be 3 positive integers (nx, ny, nz), got {self.shape!r}")
        n = shp[0] * shp[1] * shp[2]
        if n > MAX_VOXELS:
            raise ParameterError(f"the grid has {n} voxels, more than {MAX_VOXELS}; use a coarser spacing "
                                 f"(now {h:g} m) or a smaller region")
        object.__setattr__(self, "origin", tuple(float(x) for x in o))
        object.__setattr__(self, "spacing", h)
        object.__setattr__(self, "shape", shp)

    @classmethod
    def around(cls, pts, spacing: float, margin: float = 0.0) -> "VoxelGrid":
        """The smallest grid of ``spacing`` that holds ``pts`` (any (..., 3) array, m) plus ``margin`` m."""
        p = points("points", pts).reshape(-1, 3)
        if p.shape[0] == 0:
            raise DataError("points is empty: cannot size a grid around no points")
        h = positive("spacing", spacing, "m")
        m = in_range("margin", margin, 0.0, 100.0, "m")
        lo = p.min(axis=0) - m
        hi = p.max(axis=0) + m
        shape = np.floor((hi - lo) / h + 1e-9).astype(np.int64) + 1
        return cls(tuple(lo), h, tuple(int(s) for s in shape))

    @property
    def size(self) -> int:
        """Number of voxels."""
        return self.shape[0] * self.shape[1] * self.shape[2]

    @property
    def bounds(self) -> tuple:
        """(xmin, xmax, ymin, ymax, zmin, zmax) of the voxel centres, m."""
        o = np.asarray(self.origin)
        e = o + self.spacing * (np.asarray(self.shape) - 1)
        return (o[0], e[0], o[1], e[1], o[2], e[2])

    def centers(self) -> np.ndarray:
        """Voxel centres, ``shape + (3,)`` m."""
        ax = [self.origin[k] + self.spacing * np.arange(self.shape[k]) for k in range(3)]
        return np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1)

    def index(self, pts) -> np.ndarray:
        """Flat (C-order) index of the nearest voxel of each point; -1 outside the grid."""
        p = np.asarray(pts, dtype=np.float64)
        if p.shape[-1:] != (3,):
            raise ShapeError(f"points must have shape (..., 3), got {p.shape}")
        ijk = np.rint((p - np.asarray(self.origin)) / self.spacing)
        shp = np.asarray(self.shape)
        inside = np.all((ijk >= 0) & (ijk < shp) & np.isfinite(ijk), axis=-1)
        ijk = np.where(inside[..., None], ijk, 0).astype(np.int64)
        flat = (ijk[..., 0] * shp[1] + ijk[..., 1]) * shp[2] + ijk[..., 2]
        return np.where(inside, flat, -1)


@dataclass
class DebrisVolume:
    """A compounded volume on a :class:`VoxelGrid` (arrays of ``grid.shape``).

    Attributes
    ----------
    grid : VoxelGrid
    mean : ndarray float64
        Weighted mean of the pixel values per voxel (0 where unknown; filled where ``filled``).
    maximum : ndarray float64
        Largest pixel value per voxel (0 where unknown; filled where ``filled``).
    weight : ndarray float64
        Sum of the pixel weights per voxel.
    count : ndarray int64
        Number of pixels per voxel.
    filled : ndarray bool
        Voxels given a value by :func:`fill_holes` (not measured).
    """

    grid: VoxelGrid
    mean: np.ndarray
    maximum: np.ndarray
    weight: np.ndarray
    count: np.ndarray
    filled: np.ndarray = field(default=None)

    def __post_init__(self):
        if self.filled is None:
            self.filled = np.zeros(self.grid.shape, dtype=bool)

    @property
    def known(self) -> np.ndarray:
        """Voxels with at least one pixel of positive weight (measured)."""
        return self.weight > 0

    @property
    def known_ratio(self) -> float:
        """Share of measured voxels in the grid."""
        return float(np.count_nonzero(self.known)) / self.grid.size


def _as_image(k, img, pos, w):
    v = finite_array(f"images[{k}]", img, dtype=np.float64)
    p = np.asarray(pos, dtype=np.float64)
    if p.shape != v.shape + (3,):
        raise ShapeError(f"positions[{k}] must have shape {v.shape + (3,)} (the image's shape + (3,)), "
                         f"got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise DataError(f"positions[{k}] holds NaN or inf")
    if w is None:
        wa = np.ones(v.shape)
    else:
        wa = finite_array(f"weights[{k}]", w, dtype=np.float64)
        try:
            wa = np.broadcast_to(wa, v.shape)
        except ValueError:
            raise ShapeError(f"weights[{k}] of shape {wa.shape} does not broadcast to the image shape "
                             f"{v.shape}") from None
        if np.any(wa < 0):
            raise ParameterError(f"weights[{k}] must be >= 0, got min {float(wa.min()):g}")
    return v.ravel(), p.reshape(-1, 3), np.ascontiguousarray(wa, dtype=np.float64).ravel()


def _scatter_numpy(idx, val, w, n, sum_w, sum_wv, vmax, count):
    ok = (idx >= 0) & (w > 0)
    idx, val, w = idx[ok], val[ok], w[ok]
    if idx.size == 0:
        return
    sum_w += np.bincount(idx, weights=w, minlength=n)
    sum_wv += np.bincount(idx, weights=w * val, minlength=n)
    count += np.bincount(idx, minlength=n)
    order = np.argsort(idx, kind="stable")
    s_idx = idx[order]
    u, start = np.unique(s_idx, return_index=True)
    m = np.maximum.reduceat(val[order], start)
    vmax[u] = np.maximum(vmax[u], m)


_NUMBA_KERNEL = None


def _numba_kernel():
    global _NUMBA_KERNEL
    if _NUMBA_KERNEL is None:
        from ._kernels import scatter_add
        _NUMBA_KERNEL = scatter_add
    return _NUMBA_KERNEL


def compound(images, positions, weights=None, *, grid: VoxelGrid, backend: str = "numba") -> DebrisVolume:
    """Compound images into a world voxel grid by pixel-nearest-voxel bin filling.

    Each pixel goes to the voxel whose centre is nearest to its world position; per voxel the
    weighted mean ``sum(w v) / sum(w)``, the maximum, ``sum(w)`` and the pixel count are kept.
    Pixels outside the grid are dropped (count them with ``grid.index(p) < 0`` if needed), and so
    are pixels of weight 0 (masked: they count nowhere, not even in the maximum).

    Parameters
    ----------
    images : sequence of array_like
        Pixel values (e.g. TFM envelopes), any shape each: a 2-D image in a sub-array's plane or
        a 1-D set of 3-D points.
    positions : sequence of array_like
        World position of each pixel, m, shape ``image.shape + (3,)``.
    weights : sequence of (float or array_like), optional
        Per-image (scalar) or per-pixel weights >= 0 (default 1), e.g. from :func:`image_weight`.
    grid : VoxelGrid
        The output grid.
    backend : {"numba", "numpy"}
        Scatter-add implementation (identical results up to rounding of the sums).

    Returns
    -------
    DebrisVolume

    Raises
    ------
    ShapeError, DataError, ParameterError
        Mismatched shapes, NaN/inf values or positions, negative weights, unknown backend.

    Example
    -------
    >>> g = VoxelGrid((0.0, 0.0, 0.0), 1e-3, (3, 1, 1))
    >>> v = compound([[1.0, 3.0], [5.0]], [[[0, 0, 0], [0.0004, 0, 0]], [[0.002, 0, 0]]],
    ...              weights=[1.0, 2.0], grid=g, backend="numpy")
    >>> v.mean.ravel().tolist(), v.maximum.ravel().tolist(), v.count.ravel().tolist()
    ([2.0, 0.0, 5.0], [3.0, 0.0, 5.0], [2, 0, 1])
    """
    if not isinstance(grid, VoxelGrid):
        raise ParameterError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
    if backend not in ("numba", "numpy"):
        raise ParameterError(f"backend = {backend!r}; choose 'numba' or 'numpy'")
    images = list(images)
    positions = list(positions)
    if len(positions) != len(images):
        raise ShapeError(f"{len(images)} images but {len(positions)} position arrays; give one per image")
    if weights is None:
        weights = [None] * len(images)
    else:
        weights = list(weights)
        if len(weights) != len(images):
            raise ShapeError(f"{len(images)} images but {len(weights)} weights; give one per image")
    if not images:
        raise DataError("no images to compound")
    n = grid.size
    sum_w = np.zeros(n)
    sum_wv = np.zeros(n)
    vmax = np.full(n, -np.inf)
    count = np.zeros(n, dtype=np.int64)
    kern = _numba_kernel() if backend == "numba" else None
    for k, (img, pos, w) in enumerate(zip(images, positions, weights)):
        v, p, wa = _as_image(k, img, pos, w)
        idx = grid.index(p)
        if kern is not None:
            kern(idx, v, wa, sum_w, sum_wv, vmax, count)
        else:
            _scatter_numpy(idx, v, wa, n, sum_w, sum_wv, vmax, count)
    known = sum_w > 0
    mean = np.where(known, sum_wv / np.where(known, sum_w, 1.0), 0.0)
    vmax = np.where(count > 0, vmax, 0.0)
    sh = grid.shape
    return DebrisVolume(grid, mean.reshape(sh), vmax.reshape(sh), sum_w.reshape(sh), count.reshape(sh))


def merge(volumes) -> DebrisVolume:
    """Combine volumes compounded separately on the same grid (exactly as one compounding).

    Useful to map a campaign over workers: compound subsets, then merge. Hole-filled voxels are
    not carried over (fill after merging).

    Example
    -------
    >>> g = VoxelGrid((0.0, 0.0, 0.0), 1e-3, (2, 1, 1))
    >>> a = compound([[1.0]], [[[0, 0, 0]]], grid=g, backend="numpy")
    >>> b = compound([[3.0]], [[[0, 0, 0]]], grid=g, backend="numpy")
    >>> merge([a, b]).mean.ravel().tolist()
    [2.0, 0.0]
    """
    vols = list(volumes)
    if not vols:
        raise DataError("no volumes to merge")
    g = vols[0].grid
    for k, v in enumerate(vols):
        if v.grid != g:
            raise GeometryError(f"volumes[{k}] is on grid {v.grid}, not {g}; merge needs one grid")
    w = sum(np.where(v.filled, 0.0, v.weight) for v in vols)
    swv = sum(np.where(v.filled, 0.0, v.mean * v.weight) for v in vols)
    cnt = sum(np.where(v.filled, 0, v.count) for v in vols)
    mx = np.max(np.stack([np.where((v.count > 0) & ~v.filled, v.maximum, -np.inf) for v in vols]), axis=0)
    known = w > 0
    return DebrisVolume(g, np.where(known, swv / np.where(known, w, 1.0), 0.0),
                        np.where(cnt > 0, mx, 0.0), w, cnt)


def fill_holes(volume: DebrisVolume, *, radius: int = 2, sigma: float | None = None,
               min_known_ratio: float = 0.25) -> DebrisVolume:
    """Fill unknown voxels by normalised Gaussian convolution where enough neighbours are known.

    For an unknown voxel, ``value = (G * (W V)) / (G * W)`` with ``G`` a Gaussian of ``sigma``
    voxels truncated at ``radius`` voxels and ``W`` the voxel weights (so better-measured voxels
    count more, PLUS's GAUSSIAN_ACCUMULATION); it is filled only where the share of known voxels
    in its ``(2 radius + 1)**3`` cube is at least ``min_known_ratio``. Known voxels are unchanged.
    Both ``mean`` and ``maximum`` are filled; ``filled`` marks the filled voxels.

    Parameters
    ----------
    volume : DebrisVolume
    radius : int
        Neighbourhood half-size, voxels (1 to 10).
    sigma : float, optional
        Gaussian width, voxels (default ``radius / 2``).
    min_known_ratio : float
        Minimum share of known voxels in the neighbourhood, 0 to 1 (default 0.25).

    Returns
    -------
    DebrisVolume
        A new volume.

    Example
    -------
    >>> g = VoxelGrid((0.0, 0.0, 0.0), 1e-3, (3, 3, 1))
    >>> img = np.ones(8); pos = g.centers().reshape(-1, 3)[[0, 1, 2, 3, 5, 6, 7, 8]]
    >>> f = fill_holes(compound([img], [pos], grid=g, backend="numpy"), radius=1)
    >>> bool(f.filled[1, 1, 0]), float(f.mean[1, 1, 0])
    (True, 1.0)
    """
    from scipy import ndimage

    if isinstance(radius, bool) or int(radius) != radius or not 1 <= int(radius) <= 10:
        raise ParameterError(f"radius = {radius!r} voxels must be an integer in [1, 10]")
    r = int(radius)
    s = 0.5 * r if sigma is None else positive("sigma", sigma, "voxels")
    ratio = in_range("min_known_ratio", min_known_ratio, 0.0, 1.0)
    known = volume.known & ~volume.filled
    w = np.where(known, volume.weight, 0.0)
    kw = dict(sigma=s, truncate=r / s, mode="constant", cval=0.0)
    den = ndimage.gaussian_filter(w, **kw)
    num_mean = ndimage.gaussian_filter(w * volume.mean, **kw)
    num_max = ndimage.gaussian_filter(w * volume.maximum, **kw)
    share = ndimage.uniform_filter(known.astype(np.float64), size=2 * r + 1, mode="constant", cval=0.0)
    tiny = 1e-12 * max(float(den.max()), 1e-300)
    hole = ~known & (share >= ratio - 1e-12) & (den > tiny)
    safe = np.where(hole, den, 1.0)
    mean = np.where(hole, num_mean / safe, np.where(known, volume.mean, 0.0))
    mx = np.where(hole, num_max / safe, np.where(known, volume.maximum, 0.0))
    return DebrisVolume(volume.grid, mean, mx, w, np.where(known, volume.count, 0), hole)


def image_weight(snr_db=None, position_covariance=None, *, resolution: float) -> float:
    """Weight of one image in the compounding from its SNR and its pose confidence.

    ``w = w_snr * w_pose`` with ``w_snr = s / (1 + s)``, ``s = 10**(snr_db / 10)`` (1 when no
    SNR is given) and ``w_pose = r**2 / (r**2 + sigma**2)``, ``sigma**2 = trace(C) / 3`` the mean
    variance of the image's position covariance ``C`` (m^2) and ``r`` = ``resolution`` (m, e.g.
    the voxel size): a pose known to much better than a voxel weighs 1, one known to 3 voxels 0.1.

    Example
    -------
    >>> round(image_weight(30.0, np.eye(3) * 1e-6, resolution=1e-3), 4)
    0.4995
    """
    r = positive("resolution", resolution, "m")
    ws = 1.0
    if snr_db is not None:
        snr = in_range("snr_db", snr_db, -100.0, 200.0, "dB")
        s = 10.0 ** (snr / 10.0)
        ws = s / (1.0 + s)
    wp = 1.0
    if position_covariance is not None:
        cov = finite_array("position_covariance", position_covariance, dtype=np.float64)
        if cov.shape != (3, 3):
            raise ShapeError(f"position_covariance must be (3, 3) in m^2, got shape {cov.shape}")
        var = float(np.trace(cov)) / 3.0
        if var < 0:
            raise ParameterError(f"position_covariance has a negative trace {3 * var:g} m^2")
        wp = r * r / (r * r + var)
    return float(ws * wp)


def grating_ghost_mask(envelope, array, grid, *, c: float, ratio: float = 0.7, orders=(1,),
                       bandwidth: float | None = None, range_tolerance: float | None = None) -> np.ndarray:
    """Pixels of a TFM image that are not grating-lobe ghosts of a brighter echo (True = keep).

    A linear array of pitch ``p`` focused at a point also images it at the grating angles
    ``sin(theta) = sin(theta_s) +- k lambda / p`` at the same range from the array centre
    (k = 1, 2, ...; 6.7 wavelengths of pitch at 4 MHz puts the first at 8.5 deg). The pulse's
    band spreads each ghost over ``u = sin(theta)`` offsets ``k lambda0 / p * (1 -+ bw / 2)``. A
    pixel is masked when some pixel at about its range (+-``range_tolerance``, default one
    wavelength, plus 1.5 bins of lambda/2: the ghost is as long as the pulse) and at such an offset
    (+-lambda / 4D in ``u``, D = aperture) is brighter than ``envelope / ratio``: with
    ``ratio = 1`` only the brightest of a ghost pair survives (a ghost is never brighter than its
    source); the default 0.7 (-3 dB) keeps true echoes up to 1.4 times weaker than their partner
    (measured trade-off in ``docs/debris_map.md``). Use the mask as (a factor of) the pixel
    weights in :func:`compound`.

    Parameters
    ----------
    envelope : (n_depth, n_lateral) array_like
        TFM envelope image.
    array : ultrasound.array.LinearArray
        The sub-array that made it (sensor frame).
    grid : (n_depth, n_lateral, 3) array_like
        The image's sensor-frame pixel positions (``array.plane_grid(lateral, depth)``), m.
    c : float
        Speed of sound, m/s.
    ratio : float
        In (0, 1] (default 0.7).
    orders : sequence of int
        Grating orders to test (default (1,)).
    bandwidth : float, optional
        Fractional bandwidth (default ``array.bandwidth``).
    range_tolerance : float, optional
        Range window, m (default lambda at f0).

    Returns
    -------
    ndarray of bool, image shape

    Example
    -------
    >>> from ultrasound.array import LinearArray
    >>> a = LinearArray(7, 2.5e-3, 4e6)
    >>> u = np.linspace(-0.3, 0.3, 601)                 # one arc at 40 mm from the centre
    >>> g = (0.04 * np.stack([np.sqrt(1 - u**2), u, 0 * u], axis=-1))[None]
    >>> env = np.exp(-(u / 0.01) ** 2) + 0.5 * np.exp(-((u - 1480 / 4e6 / 2.5e-3) / 0.01) ** 2)
    >>> keep = grating_ghost_mask(env[None, :], a, g, c=1480.0)
    >>> bool(keep[0, 300]), bool(keep[0, 448])          # the source (u = 0), its ghost (u = 0.148)
    (True, False)
    """
    from scipy import ndimage

    env = finite_array("envelope", envelope, dtype=np.float64)
    if env.ndim != 2:
        raise ShapeError(f"envelope must be a 2-D image (n_depth, n_lateral), got shape {env.shape}")
    g = np.asarray(grid, dtype=np.float64)
    if g.shape != env.shape + (3,):
        raise ShapeError(f"grid must have shape {env.shape + (3,)} (the image's shape + (3,)), got {g.shape}")
    cc = positive("c", c, "m/s")
    rat = in_range("ratio", ratio, 1e-6, 1.0)
    bw = array.bandwidth if bandwidth is None else in_range("bandwidth", bandwidth, 0.0, 2.0)
    ords = [int(k) for k in orders]
    if not ords or any(k < 1 or k > 10 for k in ords):
        raise ParameterError(f"orders = {orders!r} must be integers in [1, 10]")
    centre = array.positions.mean(axis=0)
    d = g - centre
    r = np.linalg.norm(d, axis=-1)
    if np.any(r <= 0):
        raise GeometryError("a pixel lies at the array centre; ghost angles are undefined there")
    u = np.clip((d @ np.asarray(array.axis, dtype=np.float64)) / r, -1.0, 1.0)
    lam = cc / array.f0
    tol = lam if range_tolerance is None else in_range("range_tolerance", range_tolerance, 0.0, 0.1, "m")
    dr = lam / 2.0
    du = lam / (4.0 * array.aperture)
    ri = np.floor((r - r.min()) / dr).astype(np.int64)
    ui = np.floor((u + 1.0) / du).astype(np.int64)
    polar = np.zeros((int(ri.max()) + 2, int(ui.max()) + 2))
    np.maximum.at(polar, (ri.ravel(), ui.ravel()), env.ravel())
    n_r = int(math.ceil(tol / dr))
    polar = ndimage.maximum_filter(polar, size=(2 * n_r + 3, 3), mode="constant", cval=0.0)
    source = np.zeros_like(polar)
    nu = polar.shape[1]
    for k in ords:
        ug = k * lam / array.pitch
        lo = max(1, int(math.floor(ug * (1.0 - bw / 2.0) / du)))
        hi = int(math.ceil(ug * (1.0 + bw / 2.0) / du))
        for s in range(lo, min(hi, nu - 1) + 1):
            np.maximum(source[:, :-s], polar[:, s:], out=source[:, :-s])     # partner at u + s du
            np.maximum(source[:, s:], polar[:, :-s], out=source[:, s:])      # partner at u - s du
    return env >= rat * source[ri, ui]


# --------------------------------------------------------------------------------------------
# surface


def surface_level(volume: DebrisVolume, *, fraction: float = 0.1, percentile: float = 99.5,
                  field: str = "maximum") -> float:
    """The isosurface level: ``fraction`` times a robust maximum of the volume.

    The robust maximum is the ``percentile`` of ``field`` over the known (measured or filled)
    voxels, so a few hot voxels (noise spikes, a specular glint) do not set it. Default
    ``fraction = 0.1`` is -20 dB of the brightest echoes: rough facets seen up to ~30 deg off
    normal stay above it, grating-lobe and side-lobe clutter of the 7-element TFM stays below.

    Example
    -------
    >>> g = VoxelGrid((0.0, 0.0, 0.0), 1e-3, (4, 1, 1))
    >>> v = compound([[1.0, 2.0, 4.0, 8.0]], [g.centers().reshape(-1, 3)], grid=g, backend="numpy")
    >>> surface_level(v, fraction=0.5, percentile=100.0)
    4.0
    """
    f = in_range("fraction", fraction, 0.0, 1.0)
    q = in_range("percentile", percentile, 0.0, 100.0, "%")
    data = _field(volume, field)
    sel = volume.known | volume.filled
    if not np.any(sel):
        raise DataError("the volume has no known voxel; nothing to take a level from")
    return float(f * np.percentile(data[sel], q))


def _field(volume, name):
    if name not in ("maximum", "mean"):
        raise ParameterError(f"field = {name!r}; choose 'maximum' or 'mean'")
    return getattr(volume, name)


def _image_data(volume: DebrisVolume):
    import pyvista as pv

    g = volume.grid
    img = pv.ImageData(dimensions=g.shape, spacing=(g.spacing,) * 3, origin=g.origin)
    # VTK point order is x fastest: Fortran order of (nx, ny, nz)
    img.point_data["mean"] = volume.mean.ravel(order="F")
    img.point_data["maximum"] = volume.maximum.ravel(order="F")
    img.point_data["weight"] = volume.weight.ravel(order="F")
    img.point_data["count"] = volume.count.ravel(order="F").astype(np.int32)
    img.point_data["known"] = volume.known.ravel(order="F").astype(np.uint8)
    img.point_data["filled"] = volume.filled.ravel(order="F").astype(np.uint8)
    return img


def isosurface(volume: DebrisVolume, level: float | None = None, *, field: str = "maximum"):
    """The debris surface: pyvista ``contour`` (flying edges) of ``field`` at ``level``.

    Parameters
    ----------
    volume : DebrisVolume
    level : float, optional
        Iso value (default :func:`surface_level` of the volume).
    field : {"maximum", "mean"}
        Which compounded field to contour (maximum is recommended where views cross).

    Returns
    -------
    pyvista.PolyData
        Triangles in the world frame, m (``.points``, ``.regular_faces``); may be empty.

    Example
    -------
    >>> g = VoxelGrid((0.0, 0.0, 0.0), 1e-3, (5, 5, 5))
    >>> c = g.centers().reshape(-1, 3)
    >>> v = compound([np.linalg.norm(c - 2e-3, axis=1) < 1.5e-3], [c], grid=g, backend="numpy")
    >>> isosurface(v, 0.5).n_points > 0
    True
    """
    data = _field(volume, field)
    lev = surface_level(volume, field=field) if level is None else float(level)
    if not math.isfinite(lev):
        raise ParameterError(f"level = {level!r} must be finite")
    img = _image_data(volume)
    img.point_data["_f"] = data.ravel(order="F")
    surf = img.contour([lev], scalars="_f", method="flying_edges")
    for name in list(surf.point_data.keys()):
        if name != "_f":
            del surf.point_data[name]
    if "_f" in surf.point_data:
        surf.point_data[field] = surf.point_data.pop("_f")
    return surf


def first_echo_points(envelope, positions, *, threshold_db: float = -20.0, reference: float | None = None,
                      axis: int = 0):
    """Surface points by per-beam first-echo peak picking in one image.

    Along ``axis`` (the range/depth axis of a TFM image in ``plane_grid`` layout, axis 0) each
    beam (column) is searched for its first sample at or above ``threshold_db`` relative to
    ``reference`` (default: the image maximum); the point is the envelope peak of that echo
    (following the rise to its local maximum).

    Parameters
    ----------
    envelope : (n_depth, n_lateral) array_like
        Envelope image, >= 0.
    positions : (n_depth, n_lateral, 3) array_like
        World position of each pixel, m.
    threshold_db : float
        Detection threshold, dB (-120 to 0).
    reference : float, optional
        0 dB amplitude (default ``envelope.max()``); pass a common value across images.
    axis : int
        Range axis of the image (0 or 1).

    Returns
    -------
    points : (m, 3) ndarray
        One world point per beam that has an echo, m.
    values : (m,) ndarray
        Envelope at those points.

    Example
    -------
    >>> env = np.zeros((6, 2)); env[3:5, 0] = [1.0, 2.0]
    >>> pos = np.stack(list(np.meshgrid(np.arange(6.0), np.arange(2.0), indexing="ij")) + [np.zeros((6, 2))], -1)
    >>> first_echo_points(env, pos)[0].tolist()
    [[4.0, 0.0, 0.0]]
    """
    env = finite_array("envelope", envelope, dtype=np.float64)
    if env.ndim != 2:
        raise ShapeError(f"envelope must be a 2-D image (n_depth, n_lateral), got shape {env.shape}")
    pos = np.asarray(positions, dtype=np.float64)
    if pos.shape != env.shape + (3,):
        raise ShapeError(f"positions must have shape {env.shape + (3,)}, got {pos.shape}")
    if axis not in (0, 1):
        raise ParameterError(f"axis = {axis!r} must be 0 or 1")
    thr_db = in_range("threshold_db", threshold_db, -120.0, 0.0, "dB")
    if axis == 1:
        env, pos = env.T, pos.transpose(1, 0, 2)
    ref = float(env.max()) if reference is None else positive("reference", reference)
    if ref <= 0:
        return np.zeros((0, 3)), np.zeros(0)
    thr = ref * 10.0 ** (thr_db / 20.0)
    above = env >= thr
    has = above.any(axis=0)
    first = np.argmax(above, axis=0)
    n = env.shape[0]
    pts, vals = [], []
    for j in np.flatnonzero(has):
        i = int(first[j])
        while i + 1 < n and env[i + 1, j] >= env[i, j]:
            i += 1
        pts.append(pos[i, j])
        vals.append(env[i, j])
    if not pts:
        return np.zeros((0, 3)), np.zeros(0)
    return np.asarray(pts), np.asarray(vals)


# --------------------------------------------------------------------------------------------
# truth, insonified part, scores


@dataclass(frozen=True, eq=False)
class View:
    """One image's acquisition geometry, for :func:`insonified_truth`.

    Attributes
    ----------
    array : ultrasound.array.LinearArray
        The sub-array that made the image, in the sensor frame.
    rotation : (3, 3) ndarray
        Sensor-to-world rotation (world = rotation @ sensor + translation).
    translation : (3,) ndarray
        Sensor origin in the world frame, m.
    pixels : (..., 3) ndarray
        World positions of the image pixels, m.
    half_thickness : float
        Elevation half-thickness of the imaged slice, m (a 1-D array does not focus in
        elevation; use the elevation beam half-width, or the simulator's slab).
    """

    array: object
    rotation: np.ndarray
    translation: np.ndarray
    pixels: np.ndarray
    half_thickness: float

    def __post_init__(self):
        R = finite_array("rotation", self.rotation, dtype=np.float64)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise GeometryError(f"rotation must be a proper 3x3 rotation matrix, got {R.tolist()}")
        t = finite_array("translation", self.translation, dtype=np.float64).reshape(-1)
        if t.shape != (3,):
            raise ShapeError(f"translation must have shape (3,), got {np.shape(self.translation)}")
        px = points("pixels", self.pixels).reshape(-1, 3)
        if px.shape[0] == 0:
            raise DataError("pixels is empty")
        object.__setattr__(self, "rotation", R)
        object.__setattr__(self, "translation", t)
        object.__setattr__(self, "pixels", px)
        object.__setattr__(self, "half_thickness", positive("half_thickness", self.half_thickness, "m"))

    def to_sensor(self, pts) -> np.ndarray:
        """World points (..., 3) -> sensor frame."""
        return (np.asarray(pts, dtype=np.float64) - self.translation) @ self.rotation

    @property
    def element_positions(self) -> np.ndarray:
        """The sub-array's element positions in the world frame, (n, 3) m."""
        return self.array.positions @ self.rotation.T + self.translation


def yaw_pose(yaw: float, position) -> tuple[np.ndarray, np.ndarray]:
    """Sensor-to-world rotation and translation of a sensor hanging level, turned by ``yaw`` rad.

    Sensor X (range) points along world ``(cos yaw, sin yaw, 0)``, sensor Z stays world up.

    Example
    -------
    >>> R, t = yaw_pose(np.pi / 2, (0, 0, -0.3))
    >>> np.round(R @ [1, 0, 0], 6).tolist(), t.tolist()
    ([0.0, 1.0, 0.0], [0.0, 0.0, -0.3])
    """
    a = float(yaw)
    if not math.isfinite(a):
        raise ParameterError(f"yaw = {yaw!r} rad must be finite")
    c, s = math.cos(a), math.sin(a)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    t = points("position", position).reshape(-1)
    if t.shape != (3,):
        raise ShapeError(f"position must have shape (3,), got {np.shape(position)}")
    return R, t


def truth_samples(vertices, faces, *, spacing: float = 1e-3):
    """Sample a truth mesh (world frame) into points and outward normals about ``spacing`` apart.

    Uses :func:`ultrasound.simulate.mesh_scatterers` (deterministic centroid sampling).

    Returns
    -------
    points, normals : (n, 3) ndarray

    Example
    -------
    >>> from ultrasound.simulate import plane_mesh
    >>> p, n = truth_samples(*plane_mesh((0, 0, 0), (0, 0, 1), (0.01, 0.01)), spacing=2e-3)
    >>> p.shape, n[0].tolist()
    ((128, 3), [0.0, 0.0, 1.0])
    """
    from ultrasound.simulate import mesh_scatterers

    s = mesh_scatterers(vertices, faces, spacing=positive("spacing", spacing, "m"))
    return s.positions, s.normals


def insonified_truth(truth_points, truth_normals, views, *, c: float, max_incidence: float = math.radians(30.0),
                     directivity_min: float = 0.5, occlusion_bin: float = math.radians(1.0),
                     occlusion_tolerance: float = 3e-3) -> np.ndarray:
    """Which truth surface samples the survey insonifies (the reference of completeness).

    A sample counts if, for at least one view, all of these hold:

    1. in the imaged region: within ``view.half_thickness`` (elevation slice) of one of the
       view's pixels (so inside the image's lateral and range extent as well);
    2. facing the array: the angle between its outward normal and the direction to the
       sub-array centre is at most ``max_incidence`` (front-facing, not grazing);
    3. within the element directivity: the largest one-way element directivity
       (:meth:`~ultrasound.array.LinearArray.directivity`, at ``f0``) toward it is at least
       ``directivity_min`` (0.5 = -6 dB one way, -12 dB two way);
    4. not occluded: among the view's in-region samples in the same angular bin (width
       ``occlusion_bin`` rad, seen from the sub-array centre in its imaging plane), its range is
       within ``occlusion_tolerance`` m of the nearest one (the first surface along the beam).

    Parameters
    ----------
    truth_points, truth_normals : (n, 3) array_like
        Truth surface samples and outward unit normals, world frame (:func:`truth_samples`).
    views : sequence of View
    c : float
        Speed of sound, m/s.

    Returns
    -------
    ndarray of bool, (n,)

    Example
    -------
    >>> from ultrasound.array import load_probe
    >>> a = load_probe("rhinous-dual-4mhz").upper
    >>> R, t = yaw_pose(0.0, (0, 0, 0))
    >>> px = a.plane_grid(np.linspace(-0.01, 0.01, 41), np.linspace(0.03, 0.05, 41))
    >>> v = View(a, R, t, px, 1.5e-3)
    >>> pts = np.array([[0.04, 0.0, 0.0085], [0.04, 0.0, 0.02], [0.04, 0.0, 0.0085]])
    >>> nrm = np.array([[-1.0, 0, 0], [-1.0, 0, 0], [1.0, 0, 0]])
    >>> insonified_truth(pts, nrm, [v], c=1480.0).tolist()
    [True, False, False]
    """
    from scipy.spatial import cKDTree

    p = points("truth_points", truth_points)
    nrm = points("truth_normals", truth_normals)
    if p.ndim != 2 or nrm.shape != p.shape:
        raise ShapeError(f"truth_points and truth_normals must both be (n, 3), got {p.shape}, {nrm.shape}")
    cc = positive("c", c, "m/s")
    max_inc = in_range("max_incidence", max_incidence, 0.0, math.pi / 2, "rad")
    dmin = in_range("directivity_min", directivity_min, 0.0, 1.0)
    obin = in_range("occlusion_bin", occlusion_bin, 1e-6, math.pi / 4, "rad")
    otol = positive("occlusion_tolerance", occlusion_tolerance, "m")
    views = list(views)
    if not views:
        raise DataError("no views: nothing is insonified")
    out = np.zeros(p.shape[0], dtype=bool)
    cos_max = math.cos(max_inc)
    for k, v in enumerate(views):
        if not isinstance(v, View):
            raise ParameterError(f"views[{k}] must be a View, got {type(v).__name__}")
        d, _ = cKDTree(v.pixels).query(p, k=1, distance_upper_bound=v.half_thickness)
        region = np.isfinite(d)
        if not np.any(region):
            continue
        idx = np.flatnonzero(region)
        ps = v.to_sensor(p[idx])
        arr = v.array
        centre = arr.positions.mean(axis=0)
        los = centre - ps
        rng = np.linalg.norm(los, axis=1)
        ns = nrm[idx] @ v.rotation
        facing = np.einsum("ij,ij->i", ns, los) >= cos_max * rng
        direc = arr.directivity(ps, cc).max(axis=0) >= dmin
        ang = np.arctan2((ps - centre) @ np.asarray(arr.axis), (ps - centre) @ np.asarray(arr.normal))
        b = np.floor(ang / obin).astype(np.int64)
        b -= b.min()
        nearest = np.full(int(b.max()) + 1, np.inf)
        np.minimum.at(nearest, b, rng)
        visible = rng <= nearest[b] + otol
        out[idx[facing & direc & visible]] = True
    return out


def score_surface(reconstruction, truth_points, insonified=None, *, thresholds=(0.02, 0.005)) -> dict:
    """Accuracy and completeness of a reconstructed surface (thesis Eqs. 5.2, 5.3).

    Accuracy is the share of reconstructed points within the threshold of the whole truth
    surface; completeness the share of the insonified truth samples (``insonified`` mask, default
    all) within the threshold of the reconstruction. Uses
    :func:`robots.vision.metrics.accuracy_completeness`.

    Returns
    -------
    dict
        ``{"20mm": {"accuracy", "completeness", "n_rec", "n_truth", "threshold"}, "5mm": ...}``
        keyed by the threshold in mm.

    Example
    -------
    >>> t = np.array([[0.0, 0, 0], [0.0, 0.1, 0]])
    >>> s = score_surface([[0.0, 0, 0.001]], t, thresholds=(0.005,))
    >>> s["5mm"]["accuracy"], s["5mm"]["completeness"]
    (1.0, 0.5)
    """
    from robots.vision.metrics import accuracy_completeness

    tru = points("truth_points", truth_points)
    if tru.ndim != 2:
        raise ShapeError(f"truth_points must be (n, 3), got {tru.shape}")
    ins = np.ones(tru.shape[0], dtype=bool) if insonified is None else np.asarray(insonified)
    if ins.shape != (tru.shape[0],) or ins.dtype != bool:
        raise ShapeError(f"insonified must be a bool mask of shape ({tru.shape[0]},), got {ins.shape} {ins.dtype}")
    if not np.any(ins):
        raise DataError("no insonified truth sample: completeness is undefined")
    out = {}
    for th in thresholds:
        a = accuracy_completeness(reconstruction, tru, th)
        cmp = accuracy_completeness(reconstruction, tru[ins], th)
        out[f"{th * 1e3:g}mm"] = {"accuracy": a.accuracy, "completeness": cmp.completeness,
                                  "n_rec": a.n_rec, "n_truth": cmp.n_truth, "threshold": float(th)}
    return out


# --------------------------------------------------------------------------------------------
# the whole map in one call


@dataclass
class DebrisMap:
    """Result of :func:`debris_map`.

    Attributes
    ----------
    volume : DebrisVolume
        Compounded (and, if asked, hole-filled) volume.
    surface : pyvista.PolyData
        Isosurface at ``level`` (world frame, m).
    level : float
        Iso value used.
    scores : dict or None
        :func:`score_surface` result (``"20mm"``, ``"5mm"``) when a truth was given.
    insonified : ndarray of bool or None
        Which truth samples count for completeness.
    times : dict
        Seconds per stage: ``compound``, ``fill``, ``surface``, ``score``.
    n_pixels : int
        Pixels compounded (inside the grid); ``summary()`` gives pixels and known voxels per
        second of compounding.
    """

    volume: DebrisVolume
    surface: object
    level: float
    scores: dict | None
    insonified: np.ndarray | None
    times: dict
    n_pixels: int

    def summary(self) -> dict:
        """Plain figures for ``summary.json``."""
        out = {"voxels": self.volume.grid.size, "voxel_m": self.volume.grid.spacing,
               "known_ratio": self.volume.known_ratio, "filled_voxels": int(self.volume.filled.sum()),
               "pixels": self.n_pixels, "level": self.level, "surface_points": int(self.surface.n_points),
               "times_s": dict(self.times),
               "pixels_per_s": self.n_pixels / max(self.times.get("compound", 0.0), 1e-9),
               "known_voxels_per_s": int(self.volume.known.sum()) / max(self.times.get("compound", 0.0), 1e-9)}
        if self.scores is not None:
            out["scores"] = self.scores
            out["insonified_truth_samples"] = int(self.insonified.sum())
        return out


def debris_map(images, positions, weights=None, *, spacing: float = 1e-3, margin: float = 2e-3, grid=None,
               fill: bool = True, fill_radius: int = 1, min_known_ratio: float = 0.3,
               level_fraction: float = 0.1, field: str = "maximum", truth=None, views=None, c=None,
               thresholds=(0.02, 0.005), backend: str = "numba") -> DebrisMap:
    """Compound images into a world voxel grid, extract the surface and (optionally) score it.

    Parameters
    ----------
    images, positions, weights
        As :func:`compound` (TFM envelopes and their pixels' world positions, m; weights e.g.
        from :func:`image_weight`).
    spacing, margin : float
        Voxel edge and margin around the pixels, m, when ``grid`` is not given.
    grid : VoxelGrid, optional
    fill : bool
        Fill holes (:func:`fill_holes` with ``fill_radius``, ``min_known_ratio``).
    level_fraction : float
        Isosurface level as a fraction of the robust maximum (:func:`surface_level`).
    field : {"maximum", "mean"}
    truth : (points, normals), optional
        Truth surface samples (world frame); with ``views`` and ``c`` completeness is computed
        against :func:`insonified_truth`, otherwise against all of them.
    views : sequence of View, optional
    c : float, optional
        Speed of sound, m/s (needed with ``views``).
    thresholds : sequence of float
        Acc/Com distance thresholds, m.
    backend : {"numba", "numpy"}

    Returns
    -------
    DebrisMap

    Example
    -------
    >>> g = VoxelGrid((0.0, 0.0, 0.0), 1e-3, (9, 9, 9))
    >>> c = g.centers().reshape(-1, 3)
    >>> m = debris_map([np.linalg.norm(c - 4e-3, axis=1) < 3e-3], [c], grid=g, fill=False,
    ...                level_fraction=0.5, backend="numpy")
    >>> m.surface.n_points > 0, m.scores is None
    (True, True)
    """
    import time

    times = {}
    t = time.perf_counter()
    images, positions = list(images), list(positions)
    if grid is None:
        if not positions:
            raise DataError("no images to compound")
        allp = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in positions])
        grid = VoxelGrid.around(allp, spacing, margin)
    vol = compound(images, positions, weights, grid=grid, backend=backend)
    times["compound"] = time.perf_counter() - t
    n_pix = int(vol.count.sum())
    t = time.perf_counter()
    if fill:
        vol = fill_holes(vol, radius=fill_radius, min_known_ratio=min_known_ratio)
    times["fill"] = time.perf_counter() - t
    t = time.perf_counter()
    level = surface_level(vol, fraction=level_fraction, field=field)
    surf = isosurface(vol, level, field=field)
    times["surface"] = time.perf_counter() - t
    scores = ins = None
    if truth is not None:
        t = time.perf_counter()
        tp, tn = truth
        tp = points("truth points", tp)
        if views is not None:
            if c is None:
                raise ParameterError("c (m/s) is needed to find the insonified truth from views")
            ins = insonified_truth(tp, tn, views, c=c)
        else:
            ins = np.ones(tp.shape[0], dtype=bool)
        if surf.n_points == 0:
            raise DataError(f"the isosurface at level {level:g} is empty: no debris surface to score")
        scores = score_surface(np.asarray(surf.points), tp, ins, thresholds=thresholds)
        times["score"] = time.perf_counter() - t
    return DebrisMap(vol, surf, level, scores, ins, times, n_pix)


def write_products(out, result: DebrisMap, *, h5_path=None, tank_bounds=None, truth_points=None,
                   sensors=None, title: str = "debris surface") -> dict:
    """Write a :class:`DebrisMap`'s files into folder ``out``.

    ``debris_volume.vti``, ``debris_surface.vtp`` (if the surface is not empty),
    ``debris_surface.png`` (3-D render) and the ``/debris`` group of ``h5_path`` (default
    ``out/products.h5``, added to an existing file). Returns ``{name: path}`` and the renderer.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = {"volume_vti": str(write_vti(result.volume, out / "debris_volume.vti"))}
    h5 = Path(h5_path) if h5_path is not None else out / "products.h5"
    files["hdf5"] = str(write_hdf5(h5, result.volume, result.surface if result.surface.n_points else None,
                                   scores=result.scores))
    if result.surface.n_points:
        files["surface_vtp"] = str(write_vtp(result.surface, out / "debris_surface.vtp"))
        files["renderer"] = render_png(out / "debris_surface.png", result.surface, tank_bounds=tank_bounds,
                                       truth=truth_points, sensors=sensors, title=title)
        files["surface_png"] = str(out / "debris_surface.png")
    return files


# --------------------------------------------------------------------------------------------
# a simulated view (tests, demo)


def _crop_faces(vertices, faces, keep):
    cent = vertices[faces].mean(axis=1)
    f = faces[keep(cent)]
    if f.size == 0:
        return vertices[:0], f
    used, inverse = np.unique(f, return_inverse=True)
    return vertices[used], inverse.reshape(f.shape)


def simulate_view(array, vertices, faces, rotation, translation, *, c: float, lateral, depth,
                  slab: float = 1.5e-3, snr_db: float | None = 30.0, seed: int = 0, backend: str = "numba",
                  fs: float | None = None, coherence: bool = False):
    """Simulate and image one view of a world-frame mesh: FMC (Kirchhoff surface), TFM envelope.

    The mesh is taken to the sensor frame, cropped to the sub-array's elevation slab of
    +-``slab`` m (a 1-D array has no elevation focus: the slab stands for the elevation beam,
    as in :func:`fusion.cli_image.debris_scene`), sampled at lambda/2 with back-face culling
    toward the elements, simulated with :func:`ultrasound.simulate.full_matrix` and imaged with
    :func:`ultrasound.imaging.tfm` on ``array.plane_grid(lateral, depth)`` (envelope; with
    ``coherence=True`` weighted by the coherence factor, which suppresses the grating-lobe
    ghosts of the sparse 7-element sub-arrays).

    Returns
    -------
    envelope : (n_depth, n_lateral) ndarray
    pixels : (n_depth, n_lateral, 3) ndarray
        World positions of the pixels, m.
    view : View
    """
    from ultrasound.imaging import tfm
    from ultrasound.simulate import SurfaceScatterers, full_matrix, mesh_scatterers

    R = finite_array("rotation", rotation, dtype=np.float64)
    t = finite_array("translation", translation, dtype=np.float64).reshape(-1)
    lat = finite_array("lateral", lateral, dtype=np.float64)
    dep = finite_array("depth", depth, dtype=np.float64)
    h = positive("slab", slab, "m")
    cc = positive("c", c, "m/s")
    fs = max(40e6, 8.0 * array.f0) if fs is None else positive("fs", fs, "Hz")
    grid = array.plane_grid(lat, dep)
    pixels = grid @ R.T + t
    view = View(array, R, t, pixels, h)
    v_s = view.to_sensor(points("vertices", vertices))
    origin, axis, normal = (np.asarray(x, dtype=np.float64) for x in (array.origin, array.axis, array.normal))
    elev = np.cross(normal, axis)
    half = 0.5 * (lat.max() - lat.min()) + 1e-3
    mid = 0.5 * (lat.max() + lat.min())

    def in_slab(q, m=0.0):
        return (np.abs((q - origin) @ elev) < h + m) & (np.abs((q - origin) @ axis - mid) < half + m)

    fc = np.asarray(faces, dtype=np.int64)
    vc, fc = _crop_faces(v_s, fc, lambda q: in_slab(q, 5e-3))
    lam = array.wavelength(cc)
    r_max = float(np.max(np.linalg.norm(grid - origin, axis=-1))) + 2e-3
    n_samples = int(np.ceil((2.0 * r_max / cc + 4e-6) * fs))
    surface = None
    if fc.shape[0]:
        try:
            s = mesh_scatterers(vc, fc, spacing=lam / 2, visible_from=array.positions)
        except GeometryError:
            s = None
        if s is not None:
            keep = in_slab(s.positions)
            if np.any(keep):
                surface = SurfaceScatterers(s.positions[keep], s.normals[keep], s.areas[keep], s.reflection,
                                            s.roughness, s.diffuse)
    if surface is None:
        # nothing in view: noise only (a far point of zero amplitude keeps the simulator's path)
        fmc = full_matrix(array, (origin + 10.0 * normal)[None, :], [0.0], c=cc, fs=fs, n_samples=n_samples)
        if snr_db is not None:
            rng = np.random.default_rng(seed)
            fmc = fmc + rng.normal(0.0, 1e-6, fmc.shape).astype(fmc.dtype)
    else:
        fmc = full_matrix(array, surface, c=cc, fs=fs, n_samples=n_samples, snr_db=snr_db, rng=seed)
    env = tfm(fmc, array, grid, c=cc, fs=fs, envelope=True, backend=backend, coherence=bool(coherence))
    return np.asarray(env, dtype=np.float64), pixels, view


# --------------------------------------------------------------------------------------------
# writers (the only functions here that touch files)


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def _save_atomic(obj, path):
    path = Path(path)
    tmp = _tmp(path).with_suffix(path.suffix)
    try:
        obj.save(str(tmp))
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_vti(volume: DebrisVolume, path) -> Path:
    """Write the volume as VTK ImageData (``.vti``; point data mean, maximum, weight, count,
    known, filled; world frame, m), atomically (temporary file, then rename)."""
    path = Path(path)
    if path.suffix != ".vti":
        raise ParameterError(f"path {str(path)!r} must end in .vti")
    return _save_atomic(_image_data(volume), path)


def write_vtp(surface, path) -> Path:
    """Write a surface (pyvista PolyData) or an (n, 3) point cloud (m) as ``.vtp``, atomically."""
    import pyvista as pv

    path = Path(path)
    if path.suffix != ".vtp":
        raise ParameterError(f"path {str(path)!r} must end in .vtp")
    if not isinstance(surface, pv.PolyData):
        surface = pv.PolyData(points("surface", surface).reshape(-1, 3))
    return _save_atomic(surface, path)


def write_hdf5(path, volume: DebrisVolume, surface=None, *, scores: dict | None = None,
               group: str = "debris", mode: str = "a") -> Path:
    """Write the debris map into an HDF5 product file (layout in ``docs/format.md``, "Products").

    ``/<group>/volume/{mean,maximum,weight,count,known,filled}`` (x, y, z voxel order) with
    attributes ``origin_m``, ``spacing_m``, ``frame = "world"``; ``/<group>/surface/vertices``
    (n, 3) m and ``faces`` (m, 3) int; scores as JSON-like attributes of ``/<group>/scores``.
    An existing ``/<group>`` is replaced. With ``mode="w"`` the file is written to a temporary
    name and renamed, so a crash leaves no half-written file.
    """
    import h5py

    path = Path(path)
    if mode not in ("a", "w"):
        raise ParameterError(f"mode = {mode!r}; choose 'a' (add to a product file) or 'w' (new file)")
    target = _tmp(path) if mode == "w" else path
    try:
        with h5py.File(target, mode) as f:
            if group in f:
                del f[group]
            g = f.create_group(group)
            g.attrs["frame"] = "world"
            vg = g.create_group("volume")
            gr = volume.grid
            vg.attrs["origin_m"] = np.asarray(gr.origin)
            vg.attrs["spacing_m"] = gr.spacing
            vg.attrs["shape"] = np.asarray(gr.shape)
            vg.attrs["axis_order"] = "x, y, z"
            for name, data, unit in (("mean", volume.mean, "envelope"), ("maximum", volume.maximum, "envelope"),
                                     ("weight", volume.weight, "1"), ("count", volume.count, "pixels"),
                                     ("known", volume.known, "bool"), ("filled", volume.filled, "bool")):
                d = vg.create_dataset(name, data=data, compression="gzip", compression_opts=4)
                d.attrs["units"] = unit
            if surface is not None:
                sg = g.create_group("surface")
                pts = np.asarray(surface.points, dtype=np.float64)
                faces = (np.asarray(surface.regular_faces, dtype=np.int64) if surface.n_cells
                         else np.zeros((0, 3), np.int64))
                sg.create_dataset("vertices", data=pts).attrs["units"] = "m"
                sg.create_dataset("faces", data=faces).attrs["units"] = "vertex index"
            if scores:
                sc = g.create_group("scores")
                for key, val in scores.items():
                    sub = sc.create_group(key)
                    for k2, v2 in val.items():
                        sub.attrs[k2] = v2
                    sub.attrs["threshold_units"] = "m"
        if mode == "w":
            os.replace(target, path)
    finally:
        if mode == "w" and target.exists():
            target.unlink()
    return path


def render_png(path, surface, *, tank_bounds=None, truth=None, sensors=None, title: str = "debris surface"):
    """A 3-D render of the debris surface in the tank, off-screen (pyvista; matplotlib fallback).

    Parameters
    ----------
    path : path-like
        PNG file.
    surface : pyvista.PolyData
        The isosurface (world frame, m).
    tank_bounds : (6,) sequence, optional
        (xmin, xmax, ymin, ymax, zmin, zmax) of the tank, m, drawn as a wire box.
    truth : (n, 3) array_like, optional
        Truth points drawn faintly.
    sensors : (m, 3) array_like, optional
        Sensor positions drawn as red dots.
    title : str

    Returns
    -------
    str
        ``"pyvista"`` or ``"matplotlib"``: which renderer produced the file (the matplotlib
        fallback says so in the title).
    """
    path = Path(path)
    if surface.n_points == 0:
        raise DataError("the surface is empty: nothing to render")
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        # headless: VTK's default X window fails with a warning per render; EGL renders off screen
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    try:
        import pyvista as pv

        pv.OFF_SCREEN = True
        pl = pv.Plotter(off_screen=True, window_size=(1400, 700), shape=(1, 2))
        pl.set_background("white")
        # left: the tank with the sensors and the debris; right: a close-up of the surface
        for col in (0, 1):
            pl.subplot(0, col)
            pl.add_mesh(surface, color="#b5651d", smooth_shading=True)
            if truth is not None:
                pl.add_points(np.asarray(truth, dtype=np.float64).reshape(-1, 3), color="grey", point_size=2,
                              opacity=0.25)
            if sensors is not None:
                pl.add_points(np.asarray(sensors, dtype=np.float64).reshape(-1, 3), color="red", point_size=8,
                              render_points_as_spheres=True)
            if col == 0 and tank_bounds is not None:
                pl.add_mesh(pv.Box(bounds=tuple(float(b) for b in tank_bounds)).outline(), color="black")
            pl.show_axes()
            pl.camera_position = "iso"
            if col == 1:
                pl.reset_camera(bounds=surface.bounds)
                pl.show_bounds(bounds=surface.bounds, color="black", xtitle="x (m)", ytitle="y (m)",
                               ztitle="z (m)", font_size=8, fmt="%.3f")
        pl.subplot(0, 0)
        pl.add_text(title, font_size=11, color="black")
        pl.subplot(0, 1)
        pl.add_text("close-up (brown: isosurface, grey: truth)", font_size=9, color="black")
        tmp = _tmp(path).with_suffix(".png")
        try:
            pl.screenshot(str(tmp))
            os.replace(tmp, path)
        finally:
            pl.close()
            if tmp.exists():
                tmp.unlink()
        return "pyvista"
    except Exception as exc:  # noqa: BLE001 - any VTK/OpenGL failure falls back to matplotlib
        reason = type(exc).__name__
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = np.asarray(surface.points)
    tri = np.asarray(surface.regular_faces) if surface.n_cells else None
    fig = plt.figure(figsize=(8, 6))
    ax = fig.add_subplot(projection="3d")
    if tri is not None and tri.size:
        ax.plot_trisurf(pts[:, 0], pts[:, 1], pts[:, 2], triangles=tri, color="#b5651d")
    else:
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=1)
    if sensors is not None:
        s = np.asarray(sensors).reshape(-1, 3)
        ax.scatter(s[:, 0], s[:, 1], s[:, 2], color="red")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(f"{title} (matplotlib fallback: pyvista failed with {reason})")
    tmp = _tmp(path).with_suffix(".png")
    try:
        fig.savefig(tmp, dpi=100)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if tmp.exists():
            tmp.unlink()
    return "matplotlib"

