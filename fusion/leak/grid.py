"""The gridded mean flow field of the leak map: :func:`grid_flow` into a :class:`FlowGrid`."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ultrasound.validate import finite_array
from ultrasound.errors import ParameterError, ShapeError

from .model import LeakData, leak_data  # noqa: F401 - leak_data: grid_flow's docstring example

__all__ = ["FlowGrid", "grid_flow"]

class FlowGrid(NamedTuple):
    """Gridded mean flow (voxel centres ``origin + (i + 0.5) * spacing``).

    origin (3,) m (grid corner); spacing (3,) m; shape (nx, ny, nz);
    counts (nx, ny, nz) int, rows per voxel; velocity (nx, ny, nz, 3) m/s, the
    weighted least-squares mean vector of the voxel's components (NaN where no
    direction is measured; components not measured are 0 with ``rank`` < 3);
    covariance (nx, ny, nz, 3, 3) (m/s)**2; rank (nx, ny, nz) int, directions measured.
    """

    origin: np.ndarray
    spacing: np.ndarray
    shape: tuple
    counts: np.ndarray
    velocity: np.ndarray
    covariance: np.ndarray
    rank: np.ndarray

    def centres(self) -> np.ndarray:
        """Voxel centres, (nx, ny, nz, 3) m."""
        ax = [self.origin[i] + (np.arange(self.shape[i]) + 0.5) * self.spacing[i] for i in range(3)]
        return np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1)


def grid_flow(data: LeakData, spacing, *, bounds=None, top_view=False, rank_tol=1e-3,
              max_voxels=4_000_000) -> FlowGrid:
    """Grid the components into voxels: counts and least-squares mean vectors.

    In each voxel ``V = N^+ b`` with ``N = sum e e^T / var``, ``b = sum e v / var``
    (the pseudo-inverse keeps the directions whose eigenvalue exceeds ``rank_tol`` times
    the largest), ``Cov = N^+``. Gate position errors are not folded in here (the grid
    is a display of the local field).

    Parameters
    ----------
    data : LeakData
    spacing : float or (3,) array_like
        Voxel size, m.
    bounds : ((3,), (3,)) array_like, optional
        Grid box, m (default: the rows' box, one voxel added).
    top_view : bool
        One layer in z spanning the whole box (a 2-D map for the top view).
    rank_tol : float
        Relative eigenvalue threshold of the per-voxel solve.
    max_voxels : int
        Refuse grids larger than this.

    Returns
    -------
    FlowGrid

    Examples
    --------
    >>> import numpy as np
    >>> d = leak_data([[0.01, 0.01, 0.0]] * 2, [[1, 0, 0], [0, 1, 0]], [0.1, 0.2], [1e-4, 1e-4])
    >>> g = grid_flow(d, 0.02, bounds=([0, 0, -0.01], [0.04, 0.04, 0.01]))
    >>> g.shape, int(g.counts[0, 0, 0]), np.round(g.velocity[0, 0, 0], 3).tolist()
    ((2, 2, 1), 2, [0.1, 0.2, 0.0])
    """
    if not isinstance(data, LeakData):
        raise ParameterError(f"data must be a LeakData, got {type(data).__name__}")
    sp = np.broadcast_to(finite_array("spacing", spacing, dtype=np.float64), (3,)).astype(np.float64)
    if np.any(sp <= 0):
        raise ParameterError(f"spacing = {sp.tolist()} m must be > 0")
    if bounds is None:
        lo = data.positions.min(axis=0) - 0.5 * sp
        hi = data.positions.max(axis=0) + 0.5 * sp
    else:
        b = finite_array("bounds", bounds, dtype=np.float64)
        if b.shape != (2, 3) or np.any(b[1] <= b[0]):
            raise ShapeError(f"bounds must be ((xmin, ymin, zmin), (xmax, ymax, zmax)) with max > min, got {bounds!r}")
        lo, hi = b
    if top_view:
        sp = sp.copy()
        sp[2] = hi[2] - lo[2]
    shape = tuple(int(max(1, math.ceil((hi[i] - lo[i]) / sp[i] - 1e-9))) for i in range(3))
    nvox = shape[0] * shape[1] * shape[2]
    if nvox > max_voxels:
        raise ParameterError(f"the grid has {nvox} voxels (shape {shape}); allowed up to {max_voxels}: "
                             "use a coarser spacing or smaller bounds")
    ijk = np.floor((data.positions - lo) / sp).astype(np.int64)
    ok = np.all((ijk >= 0) & (ijk < np.asarray(shape)), axis=1)
    flat = np.ravel_multi_index(tuple(ijk[ok].T), shape)
    e = data.directions[ok]
    wv = 1.0 / data.variances[ok]
    counts = np.bincount(flat, minlength=nvox)
    N = np.zeros((nvox, 3, 3))
    bvec = np.zeros((nvox, 3))
    np.add.at(N, flat, wv[:, None, None] * e[:, :, None] * e[:, None, :])
    np.add.at(bvec, flat, (wv * data.values[ok])[:, None] * e)
    vel = np.full((nvox, 3), np.nan)
    cov = np.full((nvox, 3, 3), np.nan)
    rank = np.zeros(nvox, dtype=np.int64)
    has = counts > 0
    if has.any():
        lam, u = np.linalg.eigh(N[has])
        keep = lam > rank_tol * lam[:, -1:]
        inv = np.where(keep, 1.0 / np.where(keep, lam, 1.0), 0.0)
        Np = np.einsum("nij,nj,nkj->nik", u, inv, u)
        vel[has] = np.einsum("nij,nj->ni", Np, bvec[has])
        cov[has] = Np
        rank[has] = keep.sum(axis=1)
    return FlowGrid(np.asarray(lo, dtype=np.float64), sp, shape, counts.reshape(shape),
                    vel.reshape(shape + (3,)), cov.reshape(shape + (3, 3)), rank.reshape(shape))
