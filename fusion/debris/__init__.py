"""The debris map: aperture-synthesis images compounded into a world voxel grid, and its surface.

Every function works on arrays (images, their pixels' world positions, weights, point clouds);
none touches files: the writers live in :mod:`fusion.products.debris`. See ``docs/debris_map.md`` for the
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
4. ``surface_coverage(...)``: accuracy against the whole true surface and completeness of its
   whole sensor-facing (upward) part, sampled by area (:func:`area_samples`), at 2, 5, 10 and
   20 mm, the covered area and the largest covered component; ``insonified_truth(...)`` and
   ``score_surface(...)``: the secondary completeness of what the views insonified.
5. Writers: :mod:`fusion.products.debris` (``write_vti``, ``write_vtp``, ``write_hdf5``,
   ``render_png``, all of them ``write_products``), which imports this package; nothing here
   imports them back.

Modules
-------
volume    :class:`VoxelGrid`, :class:`DebrisVolume`, :func:`compound`, :func:`merge`,
          :func:`fill_holes`, :func:`image_weight`, :func:`grating_ghost_mask`
surface   :func:`surface_level`, :func:`isosurface`, :func:`first_echo_points`, :func:`image_data`
score     :class:`View`, :func:`yaw_pose`, :func:`truth_samples`, :func:`area_samples`,
          :func:`insonified_truth`, :func:`score_surface`, :func:`surface_coverage`
mapping   :func:`debris_map` (all of the above in one call), :class:`DebrisMap`
simulate  :func:`simulate_view` (tests, demo), :func:`crop_faces`
_kernels  the numba scatter-add of :func:`compound`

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

from .mapping import DebrisMap, debris_map
from .score import SCORE_THRESHOLDS, View, area_samples, insonified_truth, score_surface, surface_coverage, truth_samples, yaw_pose
from .simulate import simulate_view
from .surface import first_echo_points, isosurface, surface_level
from .volume import (MAX_VOXELS, DebrisVolume, VoxelGrid, compound, fill_holes,  # noqa: F401 - MAX_VOXELS as before
                     grating_ghost_mask, image_weight, merge)

__all__ = ["VoxelGrid", "DebrisVolume", "DebrisMap", "View", "debris_map", "compound", "merge", "fill_holes", "image_weight",
           "surface_level", "isosurface", "first_echo_points", "grating_ghost_mask", "truth_samples", "insonified_truth",
           "score_surface", "area_samples", "surface_coverage", "SCORE_THRESHOLDS", "simulate_view", "yaw_pose"]
