"""The whole debris map in one call: :func:`debris_map` and its result :class:`DebrisMap`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ultrasound.errors import DataError, ParameterError
from ultrasound.validate import points

from .score import SCORE_THRESHOLDS, insonified_truth, score_surface, surface_coverage
from .surface import isosurface, surface_level
from .volume import DebrisVolume, VoxelGrid, compound, fill_holes

__all__ = ["DebrisMap", "debris_map"]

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
        Per threshold (``"2mm"``, ``"5mm"``, ``"10mm"``, ``"20mm"``) when a truth was given:
        ``accuracy`` and ``completeness`` (with ``truth_mesh``: of the whole sensor-facing
        surface, :func:`~fusion.debris.score.surface_coverage`; otherwise of all the given truth
        samples), ``completeness_insonified`` (with ``views``: of the insonified samples only),
        ``n_rec``, ``n_truth``, ``threshold`` (m).
    insonified : ndarray of bool or None
        Which truth samples the views insonify (the reference of ``completeness_insonified``).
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
    coverage: dict | None = None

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
            if self.insonified is not None:
                out["insonified_truth_samples"] = int(self.insonified.sum())
            sc = list(self.scores.values())
            mm = [f"{v['threshold'] * 1e3:g}" for v in sc]
            out["completeness_mm"] = {k: v["completeness"] for k, v in zip(mm, sc)}
            out["accuracy_mm"] = {k: v["accuracy"] for k, v in zip(mm, sc)}
            if "completeness_insonified" in sc[0]:
                out["completeness_insonified_mm"] = {k: v["completeness_insonified"] for k, v in zip(mm, sc)}
        if self.coverage is not None:
            for k in ("covered_area_m2", "top_area_m2", "largest_component_share", "n_components",
                      "covered_threshold_m", "min_normal_z"):
                out[k] = self.coverage[k]
        return out


def debris_map(images, positions, weights=None, *, spacing: float = 1e-3, margin: float = 2e-3, grid=None,
               fill: bool = True, fill_radius: int = 1, min_known_ratio: float = 0.3,
               level_fraction: float = 0.1, field: str = "maximum", truth=None, truth_mesh=None, views=None,
               c=None, thresholds=SCORE_THRESHOLDS, backend: str = "numba") -> DebrisMap:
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
        Truth surface samples (world frame, m); without ``truth_mesh`` accuracy and completeness
        are against all of them; with ``views`` and ``c`` also ``completeness_insonified``,
        against the samples :func:`insonified_truth` finds.
    truth_mesh : (vertices, faces), optional
        The truth mesh (world frame, m): accuracy against its whole surface, completeness of
        its sensor-facing part (:func:`~fusion.debris.score.surface_coverage`, from above), with
        the covered area and the largest covered component (:attr:`DebrisMap.coverage`).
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
    scores = ins = cov = None
    if truth is not None or truth_mesh is not None:
        t = time.perf_counter()
        if surf.n_points == 0:
            raise DataError(f"the isosurface at level {level:g} is empty: no debris surface to score")
        rec = np.asarray(surf.points)
        scores = {}
        if truth is not None:
            tp, tn = truth
            tp = points("truth points", tp)
            scores = score_surface(rec, tp, thresholds=thresholds)
            ins = np.ones(tp.shape[0], dtype=bool)
            if views is not None:
                if c is None:
                    raise ParameterError("c (m/s) is needed to find the insonified truth from views")
                ins = insonified_truth(tp, tn, views, c=c)
                si = score_surface(rec, tp, ins, thresholds=thresholds)
                for k, v in si.items():
                    scores[k]["completeness_insonified"] = v["completeness"]
                    scores[k]["n_insonified"] = v["n_truth"]
        if truth_mesh is not None:
            cov = surface_coverage(rec, *truth_mesh, thresholds=thresholds)
            for th in thresholds:
                k = f"{th * 1e3:g}"
                scores.setdefault(f"{k}mm", {"threshold": float(th)}).update(
                    accuracy=cov["accuracy_mm"][k], completeness=cov["completeness_mm"][k], n_rec=cov["n_rec"],
                    n_truth=cov["n_top_samples"])
        times["score"] = time.perf_counter() - t
    return DebrisMap(vol, surf, level, scores, ins, times, n_pix, cov)
