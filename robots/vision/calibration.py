"""Camera calibration and the ground-plane top view (thesis Section 3.2, Eq. 3.4).

* :func:`calibrate_intrinsics` - Zhang's checkerboard calibration (OpenCV) from several views.
* :func:`fit_homography` - the plane-to-image homography by least squares on the
  reprojection error (Eq. 3.4), from at least 4 non-collinear correspondences.
* :func:`ground_homography_from_checkerboard` - detect a checkerboard lying on the floor and
  fit the homography from checkerboard-frame floor coordinates (m) to image pixels.
* :class:`TopView` - the metric top view: a window of the floor in the checkerboard frame at
  a chosen mm-per-pixel, the remap tables that warp a camera frame into it, and ``r_c``, the
  checkerboard origin in the robot frame (the camera-to-robot offset R_c of Eq. 3.9).

Coordinates: the checkerboard frame has its axes parallel to the robot's (x forward, y left);
top-view images show forward up and the robot's left on the left.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ._cv import cv2
import numpy as np
from scipy.optimize import least_squares

from ultrasound.config import TomlChecker, read_toml
from ultrasound.errors import ConfigError, GeometryError, ParameterError, ShapeError
from ultrasound.validate import finite_array, positive

__all__ = ["fit_homography", "apply_homography", "calibrate_intrinsics",
           "ground_homography_from_checkerboard", "checkerboard_object_points", "TopView",
           "save_calibration", "load_calibration"]


def apply_homography(h: np.ndarray, pts) -> np.ndarray:
    """Map ``(..., 2)`` points through the 3 x 3 homography ``h``."""
    p = np.asarray(pts, dtype=float)
    q = p @ h[:, :2].T + h[:, 2]
    return q[..., :2] / q[..., 2:3]


def _normaliser(p: np.ndarray) -> np.ndarray:
    m = p.mean(axis=0)
    d = np.sqrt(np.mean(np.sum((p - m) ** 2, axis=1)))
    s = np.sqrt(2.0) / d
    return np.array([[s, 0.0, -s * m[0]], [0.0, s, -s * m[1]], [0.0, 0.0, 1.0]])


def fit_homography(src, dst) -> np.ndarray:
    """Homography ``H`` with ``dst ~ H src`` minimising the reprojection error (Eq. 3.4).

    A normalised direct linear transform gives the start; Levenberg-Marquardt then minimises
    ``sum_i |dst_i - H(src_i)|^2`` over the 8 free entries (``h33 = 1``).

    Parameters
    ----------
    src, dst : array_like, shape (n, 2)
        Corresponding points, n >= 4, not all on one line and no three of four collinear.

    Returns
    -------
    ndarray, shape (3, 3)
        Normalised so that ``H[2, 2] == 1``.

    Raises
    ------
    ShapeError
        Fewer than 4 points, or different lengths.
    GeometryError
        The points are (nearly) collinear, so the homography is undetermined.

    Example
    -------
    >>> sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    >>> np.round(fit_homography(sq, 2 * sq + 1), 6) + 0.0
    array([[2., 0., 1.],
           [0., 2., 1.],
           [0., 0., 1.]])
    """
    src = finite_array("src", src, dtype=float)
    dst = finite_array("dst", dst, dtype=float)
    if src.ndim != 2 or src.shape[1] != 2 or src.shape != dst.shape:
        raise ShapeError(f"src and dst must both be (n, 2) with the same n, got {src.shape} and {dst.shape}")
    n = src.shape[0]
    if n < 4:
        raise ShapeError(f"a homography needs at least 4 point pairs, got {n}")
    for name, p in (("src", src), ("dst", dst)):
        sv = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
        if sv[0] == 0.0 or sv[1] / sv[0] < 1e-6:
            raise GeometryError(f"{name} points are collinear (singular values {sv[0]:.3g}, {sv[1]:.3g}); "
                                "a homography needs points spanning the plane")
        if n == 4:
            for k in range(4):
                q = np.delete(p, k, axis=0)
                d1, d2 = q[1] - q[0], q[2] - q[0]
                area = abs(d1[0] * d2[1] - d1[1] * d2[0])
                if area < 1e-9 * sv[0] ** 2:
                    raise GeometryError(f"three of the four {name} points are collinear ({q.tolist()}); "
                                        "the homography is undetermined")
    ts, td = _normaliser(src), _normaliser(dst)
    a = apply_homography(ts, src)
    b = apply_homography(td, dst)
    rows = []
    for (x, y), (u, v) in zip(a, b):
        rows.append([x, y, 1, 0, 0, 0, -u * x, -u * y, -u])
        rows.append([0, 0, 0, x, y, 1, -v * x, -v * y, -v])
    _, _, vt = np.linalg.svd(np.asarray(rows))
    hn = vt[-1].reshape(3, 3)
    h0 = np.linalg.inv(td) @ hn @ ts
    if abs(h0[2, 2]) < 1e-12:
        raise GeometryError("degenerate homography (h33 = 0); the points do not span the plane")
    h0 = h0 / h0[2, 2]

    def resid(p):
        h = np.append(p, 1.0).reshape(3, 3)
        return (apply_homography(h, src) - dst).ravel()

    if n > 4:
        sol = least_squares(resid, h0.ravel()[:8], method="lm", x_scale="jac")
        h0 = np.append(sol.x, 1.0).reshape(3, 3)
    return h0


def checkerboard_object_points(pattern_size, square: float) -> np.ndarray:
    """Inner-corner coordinates ``(n, 2)`` in m of a checkerboard, in OpenCV's corner order.

    ``pattern_size = (cols, rows)`` of inner corners; corner (i, j) lies at
    ``(i * square, j * square)``.
    """
    cols, rows = int(pattern_size[0]), int(pattern_size[1])
    if cols < 2 or rows < 2:
        raise ParameterError(f"pattern_size = {pattern_size!r} must have >= 2 inner corners each way")
    square = positive("square", square, "m")
    jj, ii = np.mgrid[0:rows, 0:cols]
    return np.stack([ii.ravel() * square, jj.ravel() * square], axis=1).astype(float)


def _find_corners(image, pattern_size):
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    ok, corners = cv2.findChessboardCorners(grey, tuple(int(v) for v in pattern_size),
                                            flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    corners = cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1), crit)
    return _canonical_order(corners.reshape(-1, 2).astype(float), grey, pattern_size)


def _canonical_order(c, grey, pattern_size):
    """Reorder detected corners into the board's own frame.

    OpenCV may start the corner list at any end. The board frame used here: origin at the
    inner corner next to a dark corner square, x along the ``pattern_size[0]`` direction and
    the frame right-handed seen from the camera side (the camera looks at the board's front,
    as a robot camera looks down at the floor).
    """
    cols, rows = int(pattern_size[0]), int(pattern_size[1])
    g = c.reshape(rows, cols, 2)
    dx, dy = g[0, 1] - g[0, 0], g[1, 0] - g[0, 0]
    if dx[0] * dy[1] - dx[1] * dy[0] > 0:       # mirrored: flip the row order
        g = g[::-1]
    dx, dy = g[0, 1] - g[0, 0], g[1, 0] - g[0, 0]
    probe = g[0, 0] - 0.5 * (dx + dy)
    u = int(np.clip(round(probe[0]), 0, grey.shape[1] - 1))
    v = int(np.clip(round(probe[1]), 0, grey.shape[0] - 1))
    inner = g[0, 0] + 0.5 * (dx - dy)           # the neighbouring square, opposite colour
    ui = int(np.clip(round(inner[0]), 0, grey.shape[1] - 1))
    vi = int(np.clip(round(inner[1]), 0, grey.shape[0] - 1))
    if float(grey[v, u]) > float(grey[vi, ui]):  # the outer corner square is the light one
        g = g[::-1, ::-1]
    return g.reshape(-1, 2)


def calibrate_intrinsics(images, pattern_size, square: float):
    """Camera intrinsics from checkerboard views (Zhang's method via OpenCV).

    Parameters
    ----------
    images : sequence of ndarray
        Grey or BGR views of the same checkerboard in different poses (at least 3 usable).
    pattern_size : (int, int)
        Inner corners (cols, rows).
    square : float
        Square size, m.

    Returns
    -------
    K : ndarray (3, 3)
    dist : ndarray (5,)
        OpenCV distortion coefficients (k1, k2, p1, p2, k3).
    rms : float
        RMS reprojection error, px.

    Example
    -------
    >>> K, dist, rms = calibrate_intrinsics(views, (9, 6), 0.025)  # doctest: +SKIP
    """
    obj = np.zeros((int(pattern_size[0]) * int(pattern_size[1]), 3), np.float32)
    obj[:, :2] = checkerboard_object_points(pattern_size, square)
    objs, imgs, shape = [], [], None
    for im in images:
        c = _find_corners(np.asarray(im), pattern_size)
        if c is not None:
            objs.append(obj)
            imgs.append(c.astype(np.float32))
            shape = np.asarray(im).shape[:2]
    if len(objs) < 3:
        raise GeometryError(f"checkerboard {tuple(pattern_size)} found in {len(objs)} of {len(images)} images; "
                            "calibration needs at least 3")
    rms, k, dist, _, _ = cv2.calibrateCamera(objs, imgs, (shape[1], shape[0]), None, None)
    return k, dist.ravel()[:5].astype(float), float(rms)


def ground_homography_from_checkerboard(image, pattern_size, square: float, *, K=None, dist=None):
    """Floor-to-image homography from one view of a checkerboard lying on the floor (Eq. 3.4).

    Parameters
    ----------
    image : ndarray
        Grey or BGR frame from the robot's camera.
    pattern_size : (int, int)
        Inner corners (cols, rows); corner 0 is the checkerboard-frame origin, the first
        pattern direction is its +x.
    square : float
        Square size, m.
    K, dist : optional
        Intrinsics; with distortion the corners are undistorted first, so the homography maps
        to undistorted pixel coordinates.

    Returns
    -------
    H : ndarray (3, 3)
        Floor (m, checkerboard frame) to image (px).
    rms : float
        Reprojection RMS, px.
    """
    c = _find_corners(np.asarray(image), pattern_size)
    if c is None:
        raise GeometryError(f"no {tuple(pattern_size)} checkerboard found in the image")
    if K is not None and dist is not None and np.any(np.asarray(dist) != 0):
        c = cv2.undistortPoints(c.reshape(-1, 1, 2), np.asarray(K, float), np.asarray(dist, float),
                                P=np.asarray(K, float)).reshape(-1, 2)
    obj = checkerboard_object_points(pattern_size, square)
    h = fit_homography(obj, c)
    rms = float(np.sqrt(np.mean(np.sum((apply_homography(h, obj) - c) ** 2, axis=1))))
    return h, rms


def _distort(k, dist, pts):
    """Apply OpenCV's (k1, k2, p1, p2, k3) model to undistorted pixel coordinates."""
    k = np.asarray(k, float)
    d = np.zeros(5)
    d[:len(dist)] = dist
    x = (pts[..., 0] - k[0, 2]) / k[0, 0]
    y = (pts[..., 1] - k[1, 2]) / k[1, 1]
    r2 = x * x + y * y
    rad = 1 + d[0] * r2 + d[1] * r2 ** 2 + d[4] * r2 ** 3
    xd = x * rad + 2 * d[2] * x * y + d[3] * (r2 + 2 * x * x)
    yd = y * rad + d[2] * (r2 + 2 * y * y) + 2 * d[3] * x * y
    return np.stack([xd * k[0, 0] + k[0, 2], yd * k[1, 1] + k[1, 2]], axis=-1)


@dataclass
class TopView:
    """Metric top view of the floor (thesis Fig. 3.2) and the camera-to-robot offset.

    Parameters
    ----------
    h_ground_to_image : ndarray (3, 3)
        Floor (m, checkerboard frame) to undistorted image pixels.
    x_range, y_range : (float, float)
        Window of the floor shown, in the checkerboard frame, m (x forward, y left).
    mm_per_px : float
        Top-view resolution, mm per pixel.
    r_c : (float, float)
        Checkerboard-frame origin in the robot frame, m (R_c of Eq. 3.9).
    image_size : (int, int)
        Camera frame (width, height), px.
    K, dist : optional
        Intrinsics and distortion; with distortion the remap also undistorts.

    Example
    -------
    >>> tv = TopView(h, (0.1, 0.4), (-0.2, 0.2), 1.0, (0.2, 0.0), (1280, 720))  # doctest: +SKIP
    >>> top = tv.warp(frame)                                                     # doctest: +SKIP
    """

    h_ground_to_image: np.ndarray
    x_range: tuple
    y_range: tuple
    mm_per_px: float
    r_c: tuple
    image_size: tuple
    K: np.ndarray | None = None
    dist: np.ndarray | None = None
    _maps: tuple | None = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        self.h_ground_to_image = finite_array("h_ground_to_image", self.h_ground_to_image, dtype=float)
        if self.h_ground_to_image.shape != (3, 3):
            raise ShapeError(f"h_ground_to_image must be 3 x 3, got {self.h_ground_to_image.shape}")
        positive("mm_per_px", self.mm_per_px, "mm")
        for name, r in (("x_range", self.x_range), ("y_range", self.y_range)):
            if len(r) != 2 or not r[1] > r[0]:
                raise ParameterError(f"{name} = {r!r} m must be (low, high) with high > low")
        self.x_range = (float(self.x_range[0]), float(self.x_range[1]))
        self.y_range = (float(self.y_range[0]), float(self.y_range[1]))
        self.r_c = (float(self.r_c[0]), float(self.r_c[1]))
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))

    @property
    def scale(self) -> float:
        """Metres per top-view pixel."""
        return self.mm_per_px * 1e-3

    @property
    def shape(self) -> tuple:
        """(rows, cols) of the top-view image."""
        return (int(round((self.x_range[1] - self.x_range[0]) / self.scale)),
                int(round((self.y_range[1] - self.y_range[0]) / self.scale)))

    @property
    def pixel_to_ground(self) -> np.ndarray:
        """3 x 3 affine map from top-view pixel (u, v) to checkerboard-frame floor (x, y), m."""
        s = self.scale
        return np.array([[0.0, -s, self.x_range[1]], [-s, 0.0, self.y_range[1]], [0.0, 0.0, 1.0]])

    def pixels_to_ground(self, uv) -> np.ndarray:
        """Top-view pixel coordinates ``(..., 2)`` to floor coordinates in m."""
        return apply_homography(self.pixel_to_ground, uv)

    @property
    def centre(self) -> np.ndarray:
        """Centre of the top-view window in the checkerboard frame, m."""
        return np.array([np.mean(self.x_range), np.mean(self.y_range)])

    def _build(self):
        rows, cols = self.shape
        vv, uu = np.mgrid[0:rows, 0:cols].astype(float)
        g = self.pixels_to_ground(np.stack([uu, vv], axis=-1))
        pix = apply_homography(self.h_ground_to_image, g)
        if self.K is not None and self.dist is not None and np.any(np.asarray(self.dist) != 0):
            pix = _distort(self.K, self.dist, pix)
        w, h = self.image_size
        inside = (pix[..., 0] >= 0) & (pix[..., 0] <= w - 1) & (pix[..., 1] >= 0) & (pix[..., 1] <= h - 1)
        if np.count_nonzero(inside) < 0.9 * inside.size:
            raise GeometryError(f"the top-view window x {self.x_range} m, y {self.y_range} m is only "
                                f"{100 * np.mean(inside):.0f} % inside the {w} x {h} camera frame; "
                                "choose a window the camera sees")
        mask = cv2.erode(inside.astype(np.uint8), np.ones((5, 5), np.uint8))
        self._maps = (pix[..., 0].astype(np.float32), pix[..., 1].astype(np.float32), mask)

    @property
    def mask(self) -> np.ndarray:
        """uint8 mask of top-view pixels that come from inside the camera frame."""
        if self._maps is None:
            self._build()
        return self._maps[2]

    def warp(self, frame: np.ndarray) -> np.ndarray:
        """Warp a camera frame (grey or BGR, ``image_size``) into the top view (grey uint8)."""
        frame = np.asarray(frame)
        if frame.shape[:2] != (self.image_size[1], self.image_size[0]):
            raise ShapeError(f"frame has shape {frame.shape[:2]}, the calibration is for "
                             f"{self.image_size[1]} x {self.image_size[0]} (rows x cols)")
        if frame.ndim == 3:
            frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        if self._maps is None:
            self._build()
        return cv2.remap(frame, self._maps[0], self._maps[1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def save_calibration(path, tv: TopView, *, fps: float | None = None) -> None:
    """Write a :class:`TopView` calibration as TOML (``rhinous vo --calib``)."""
    def arr(a):
        return "[" + ", ".join("[" + ", ".join(repr(float(v)) for v in row) + "]" for row in np.atleast_2d(a)) + "]"
    lines = ["# rhinous VO calibration: floor homography (checkerboard frame, m -> px) and top view",
             "[camera]", f"width = {tv.image_size[0]}", f"height = {tv.image_size[1]}"]
    if fps is not None:
        lines.append(f"fps = {float(fps)!r}")
    if tv.K is not None:
        lines.append(f"K = {arr(tv.K)}")
        lines.append("dist = [" + ", ".join(repr(float(v)) for v in np.ravel(tv.dist if tv.dist is not None else np.zeros(5))) + "]")
    lines += ["", "[homography]", f"ground_to_image = {arr(tv.h_ground_to_image)}", "",
              "[top_view]", f"x_range = [{tv.x_range[0]!r}, {tv.x_range[1]!r}]",
              f"y_range = [{tv.y_range[0]!r}, {tv.y_range[1]!r}]", f"mm_per_px = {float(tv.mm_per_px)!r}", "",
              "[robot]", f"r_c = [{tv.r_c[0]!r}, {tv.r_c[1]!r}]", ""]
    Path(path).write_text("\n".join(lines))


#: The tables and keys of a calibration file (what :func:`save_calibration` writes).
_CALIBRATION_KEYS = {"camera": {"width", "height", "fps", "K", "dist"}, "homography": {"ground_to_image"},
                     "top_view": {"x_range", "y_range", "mm_per_px"}, "robot": {"r_c"}}


def load_calibration(path):
    """Read a calibration TOML written by :func:`save_calibration`.

    Returns
    -------
    tv : TopView
    fps : float or None

    Raises
    ------
    ConfigError
        Missing file, key or a bad value, an unknown key or table, text that is not UTF-8
        or not TOML; the message names the file and key.
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"calibration file {p} does not exist")
    cfg, where = read_toml(p, p.parent, what="calibration")
    ck = TomlChecker(where)
    ck.known(cfg, "", set(_CALIBRATION_KEYS))
    for section, keys in _CALIBRATION_KEYS.items():
        if section in cfg:
            ck.known(cfg[section], section, keys)

    def get(section, key, default=...):
        try:
            return cfg[section][key]
        except KeyError:
            if default is not ...:
                return default
            raise ConfigError(f"{p}: missing key [{section}] {key}") from None

    try:
        k = get("camera", "K", None)
        tv = TopView(np.asarray(get("homography", "ground_to_image"), float),
                     tuple(get("top_view", "x_range")), tuple(get("top_view", "y_range")),
                     float(get("top_view", "mm_per_px")), tuple(get("robot", "r_c", (0.0, 0.0))),
                     (int(get("camera", "width")), int(get("camera", "height"))),
                     None if k is None else np.asarray(k, float),
                     None if k is None else np.asarray(get("camera", "dist", [0.0] * 5), float))
    except (ParameterError, ShapeError, TypeError, ValueError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{p}: {exc}") from None
    fps = get("camera", "fps", None)
    return tv, (None if fps is None else float(fps))
