"""The debris map's voxel grid and volume: compounding images into it, merging, hole filling,
and the per-image inputs (weights, grating-ghost mask). See :mod:`fusion.debris`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ultrasound.errors import DataError, GeometryError, ParameterError, ShapeError
from ultrasound.validate import finite_array, in_range, points, positive

__all__ = ["image_points", "MAX_VOXELS", "VoxelGrid", "DebrisVolume", "compound", "merge", "fill_holes", "image_weight",
           "grating_ghost_mask"]

MAX_VOXELS = 200_000_000



def image_points(envelope, positions, name: str = "positions", hint: str = ""):
    """A finite 2-D image (n_depth, n_lateral) and the (n_depth, n_lateral, 3) world positions
    of its pixels as float arrays; :class:`ShapeError` naming ``name`` otherwise."""
    env = finite_array("envelope", envelope, dtype=np.float64)
    if env.ndim != 2:
        raise ShapeError(f"envelope must be a 2-D image (n_depth, n_lateral), got shape {env.shape}")
    pos = np.asarray(positions, dtype=np.float64)
    if pos.shape != env.shape + (3,):
        raise ShapeError(f"{name} must have shape {env.shape + (3,)}{hint}, got {pos.shape}")
    return env, pos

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

    env, g = image_points(envelope, grid, "grid", " (the image's shape + (3,))")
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
