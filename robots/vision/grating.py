"""Top-view mosaic of the floor and the regular-grating-rate benchmark (Eq. 3.12).

:func:`build_mosaic` pastes the top-view frames into one map image at the VO's poses
(mean compositing, so a wrong motion estimate shows as doubled bars). :func:`detect_cells`
is a classical lattice detector: the grating openings are the dark connected regions of
the map (Otsu threshold); an opening is *visible* when it is a plausible fragment of a
lattice opening and *regular* when its minimum-area rectangle has the known opening size
(cell pitch minus bar width, 100 mm x 30 mm pitch by default) within a tolerance and it
fills that rectangle. GR = regular / visible (Eq. 3.12).
"""

from __future__ import annotations

from dataclasses import dataclass

from ._cv import cv2
import numpy as np

from ultrasound.errors import DataError, ParameterError, ShapeError
from ultrasound.validate import in_range, positive

from .calibration import TopView

__all__ = ["Mosaic", "build_mosaic", "Cell", "detect_cells", "grating_rate", "cells_traversed"]


@dataclass
class Mosaic:
    """A floor map: grey image, coverage weight, and the pixel <-> world mapping.

    ``world_to_pixel`` maps world (x, y) in m to map pixel (u, v); forward (+x) is up.
    """

    image: np.ndarray
    weight: np.ndarray
    world_to_pixel: np.ndarray
    mm_per_px: float

    @property
    def valid(self) -> np.ndarray:
        return self.weight > 0

    def pixel_to_world(self, uv) -> np.ndarray:
        inv = np.linalg.inv(self.world_to_pixel)
        p = np.asarray(uv, float)
        return p @ inv[:2, :2].T + inv[:2, 2]


def build_mosaic(frames, poses, top_view: TopView, *, step: int = 1, margin: float = 0.05,
                 frame_indices=None) -> Mosaic:
    """Paste top-view frames into a world map at the robot poses.

    Parameters
    ----------
    frames : sequence of ndarray
        Camera frames (they are warped with ``top_view``).
    poses : array_like (n, 3)
        Robot pose (x, y, theta) of each frame, m and rad.
    top_view : TopView
    step : int
        Use every ``step``-th frame.
    margin : float
        Border added around the covered area, m.
    frame_indices : sequence of int, optional
        Only these frames (default all).

    Returns
    -------
    Mosaic

    Example
    -------
    >>> m = build_mosaic(seq.frames, res.poses, tv, step=3)  # doctest: +SKIP
    """
    poses = np.asarray(poses, float)
    if poses.ndim != 2 or poses.shape[1] != 3 or poses.shape[0] != len(frames):
        raise ShapeError(f"poses must be ({len(frames)}, 3), got {poses.shape}")
    if int(step) < 1:
        raise ParameterError(f"step = {step} must be >= 1")
    idx = np.arange(len(frames)) if frame_indices is None else np.asarray(frame_indices, int)
    idx = idx[::int(step)]
    if idx.size == 0:
        raise DataError("no frames to paste into the mosaic")
    s = top_view.scale
    rows, cols = top_view.shape
    corners_px = np.array([[0, 0], [cols - 1, 0], [cols - 1, rows - 1], [0, rows - 1]], float)
    corners_cb = top_view.pixels_to_ground(corners_px) + np.asarray(top_view.r_c)
    pts = []
    for k in idx:
        x, y, th = poses[k]
        c, sn = np.cos(th), np.sin(th)
        pts.append(corners_cb @ np.array([[c, sn], [-sn, c]]) + [x, y])
    pts = np.concatenate(pts)
    x0, y0 = pts.min(axis=0) - margin
    x1, y1 = pts.max(axis=0) + margin
    h = int(np.ceil((x1 - x0) / s)) + 1
    w = int(np.ceil((y1 - y0) / s)) + 1
    if h * w > 60e6:
        raise ParameterError(f"mosaic of {w} x {h} px is too large; raise mm_per_px or use fewer frames")
    w2p = np.array([[0.0, -1.0 / s, y1 / s], [-1.0 / s, 0.0, x1 / s], [0.0, 0.0, 1.0]])
    acc = np.zeros((h, w), np.float32)
    wt = np.zeros((h, w), np.float32)
    mask = top_view.mask.astype(np.float32)
    tv_to_robot = top_view.pixel_to_ground.copy()
    tv_to_robot[:2, 2] += np.asarray(top_view.r_c)
    for k in idx:
        x, y, th = poses[k]
        c, sn = np.cos(th), np.sin(th)
        r2w = np.array([[c, -sn, x], [sn, c, y], [0.0, 0.0, 1.0]])
        m = (w2p @ r2w @ tv_to_robot)[:2]
        top = top_view.warp(frames[k]).astype(np.float32)
        acc += cv2.warpAffine(top * mask, m, (w, h), flags=cv2.INTER_LINEAR)
        wt += cv2.warpAffine(mask, m, (w, h), flags=cv2.INTER_LINEAR)
    img = np.where(wt > 0.5, acc / np.maximum(wt, 1e-6), 0.0)
    wt = np.where(wt > 0.5, wt, 0.0)
    return Mosaic(np.clip(img, 0, 255).astype(np.uint8), wt, w2p, top_view.mm_per_px)


@dataclass
class Cell:
    """One detected grating opening: centre (world, m), size (m), area (m^2), regular or not."""

    centre: np.ndarray
    size: tuple
    area: float
    regular: bool


def detect_cells(mosaic: Mosaic, *, cell=(0.100, 0.030), bar_width: float = 0.006,
                 tolerance: float = 0.15, min_fill: float = 0.85, region=None, smooth: float = 1.5):
    """Detect grating openings in a mosaic and classify them as regular or not.

    Parameters
    ----------
    mosaic : Mosaic
    cell : (float, float)
        Lattice pitch, m (default 100 mm x 30 mm); the opening is ``pitch - bar_width``.
    bar_width : float
        Bar width, m.
    tolerance : float
        Allowed relative deviation of each side of the opening.
    min_fill : float
        Least (area / min-area-rectangle area) of a regular opening.
    region : ndarray of bool, optional
        Only openings whose centre lies inside this map mask count.
    smooth : float
        Gaussian smoothing (px) before thresholding, so that dirt on the bars does not
        open gaps between neighbouring openings.

    Returns
    -------
    cells : list of Cell
        Every visible opening (fragments of a broken lattice included).

    Example
    -------
    >>> cells = detect_cells(m)                   # doctest: +SKIP
    >>> sum(c.regular for c in cells) / len(cells) # doctest: +SKIP
    """
    positive("bar_width", bar_width, "m")
    in_range("tolerance", tolerance, 0.0, 1.0)
    in_range("min_fill", min_fill, 0.0, 1.0)
    hole = sorted((cell[0] - bar_width, cell[1] - bar_width))
    if hole[0] <= 0:
        raise ParameterError(f"cell = {cell!r} m must exceed bar_width = {bar_width} m")
    s = mosaic.mm_per_px * 1e-3
    img = cv2.GaussianBlur(mosaic.image, (0, 0), smooth) if smooth > 0 else mosaic.image
    valid = mosaic.valid
    if np.count_nonzero(valid) < 100:
        raise DataError("the mosaic covers fewer than 100 pixels; nothing to detect")
    vals = img[valid].reshape(-1, 1)
    thr, _ = cv2.threshold(vals, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    dark = ((img < thr) & valid).astype(np.uint8)
    dark = cv2.morphologyEx(dark, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    edge = cv2.dilate((~valid).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    n, lab, stats, cent = cv2.connectedComponentsWithStats(dark, connectivity=4)
    hole_area = hole[0] * hole[1] / s ** 2
    cells = []
    for k in range(1, n):
        area = stats[k, cv2.CC_STAT_AREA]
        if area < 0.15 * hole_area:
            continue
        comp = lab == k
        if np.any(comp & edge):
            continue                      # cut by the map border: not fully visible
        if region is not None and not region[int(round(cent[k, 1])), int(round(cent[k, 0]))]:
            continue
        ys, xs = np.nonzero(comp)
        (_, _), (rw, rh), _ = cv2.minAreaRect(np.stack([xs, ys], axis=1).astype(np.float32))
        dims = sorted((rw * s, rh * s))
        fill = area / max(rw * rh, 1.0)
        ok = (abs(dims[0] - hole[0]) <= tolerance * hole[0] and abs(dims[1] - hole[1]) <= tolerance * hole[1]
              and fill >= min_fill)
        centre = mosaic.pixel_to_world(cent[k])
        n_cells = max(1, int(round(area / hole_area))) if not ok else 1
        for _ in range(n_cells):
            cells.append(Cell(centre, (dims[0], dims[1]), area * s * s / n_cells, bool(ok)))
    return cells


def grating_rate(cells) -> float:
    """Regular grating rate GR = Ng_r / Ng_v (Eq. 3.12) of detected cells.

    Raises
    ------
    DataError
        No visible cell.

    Example
    -------
    >>> grating_rate([Cell(np.zeros(2), (0.02, 0.09), 0.002, True), Cell(np.zeros(2), (0.01, 0.05), 0.001, False)])
    0.5
    """
    cells = list(cells)
    if not cells:
        raise DataError("no visible grating cells: GR is undefined")
    return sum(c.regular for c in cells) / len(cells)


def cells_traversed(cells, poses, *, half_width: float = 0.10) -> int:
    """Number of regular cells whose centre lies within ``half_width`` m of the driven path."""
    poses = np.asarray(poses, float)
    if poses.ndim != 2 or poses.shape[1] < 2 or poses.shape[0] < 2:
        raise ShapeError(f"poses must be (n >= 2, 3), got {poses.shape}")
    a, b = poses[:-1, :2], poses[1:, :2]
    n = 0
    for c in cells:
        if not c.regular:
            continue
        ab = b - a
        t = np.clip(np.einsum("ij,ij->i", c.centre - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
        d = np.min(np.linalg.norm(a + t[:, None] * ab - c.centre, axis=1))
        n += d <= half_width
    return int(n)
