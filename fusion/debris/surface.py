"""The debris surface: its level, the isosurface of a volume, per-beam first echoes, and the
volume as VTK image data (:func:`image_data`, also what ``write_vti`` saves)."""

from __future__ import annotations

import math

import numpy as np

from ultrasound.errors import DataError, ParameterError
from ultrasound.validate import in_range, positive

from .volume import DebrisVolume, VoxelGrid, compound, image_points  # noqa: F401 - VoxelGrid, compound: docstring examples

__all__ = ["surface_level", "image_data", "isosurface", "first_echo_points"]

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


def image_data(volume: DebrisVolume):
    """The volume as pyvista ImageData (point data mean, maximum, weight, count, known, filled;
    world frame, m; VTK's x-fastest point order)."""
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
    img = image_data(volume)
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
    env, pos = image_points(envelope, positions)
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
