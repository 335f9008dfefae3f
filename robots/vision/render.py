"""Synthetic camera sequences over a textured grating floor, with ground-truth poses.

The default rig is the thesis's (Table 3.1): 1280 x 720 px at 30 fps, 400 mm above the
floor, inclined 50 deg from the vertical, looking along the robot's +x; the robot drives at
200 mm/s. The floor is a grating of rectangular lattice cells (100 mm x 30 mm by default)
with random dirt on the bars and in the holes (so that features are unique), an optional
printed texture, and texture-less patches (a plain wooden bridge) that starve ORB of
features. "Fast motion" stretches drop frames (the camera delivers fps / factor), so the
displacement between consecutive frames grows by ``factor`` and the overlap falls.

Frames are rendered by warping the floor texture through the exact floor-to-image
homography ``K R^T [e1 e2 -C]`` of the pinhole camera.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ._cv import cv2
import numpy as np

from ultrasound.errors import GeometryError, ParameterError
from ultrasound.validate import in_range, positive

from .calibration import TopView
from .geometry import compose

__all__ = ["GratingFloor", "CameraRig", "Trajectory", "SyntheticSequence", "render_sequence",
           "render_checkerboard_on_floor", "render_checkerboard_view", "default_top_view"]


@dataclass
class GratingFloor:
    """A textured grating floor as an image at ``res`` m per pixel.

    Parameters
    ----------
    x_range, y_range : (float, float)
        Extent in the world frame, m.
    cell : (float, float)
        Lattice pitch along world x and y, m (default 0.100 x 0.030).
    bar_width : float
        Width of the grating bars, m.
    res : float
        Texture resolution, m per pixel.
    printed_texture : bool
        Overlay a strong random print (the thesis's setup 2).
    plain_patches : list of (x0, x1, y0, y1)
        Texture-less rectangles (e.g. a plain wooden bridge), world m.
    seed : int
    """

    x_range: tuple = (-0.6, 2.4)
    y_range: tuple = (-0.9, 0.9)
    cell: tuple = (0.100, 0.030)
    bar_width: float = 0.006
    res: float = 0.001
    printed_texture: bool = False
    plain_patches: list = field(default_factory=list)
    seed: int = 0
    image: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        positive("res", self.res, "m")
        positive("bar_width", self.bar_width, "m")
        for c in self.cell:
            if not c > 2 * self.bar_width:
                raise ParameterError(f"cell = {self.cell!r} m must exceed 2 * bar_width = {2 * self.bar_width} m")
        rng = np.random.default_rng(self.seed)
        nx = int(round((self.x_range[1] - self.x_range[0]) / self.res))
        ny = int(round((self.y_range[1] - self.y_range[0]) / self.res))
        if nx * ny > 40e6:
            raise ParameterError(f"floor texture of {nx} x {ny} px exceeds 40 Mpx; coarsen res = {self.res} m")
        x = self.x_range[0] + np.arange(nx) * self.res
        y = self.y_range[0] + np.arange(ny) * self.res

        def noise(sigma_px, amp):
            n = rng.standard_normal((nx, ny)).astype(np.float32)
            n = cv2.GaussianBlur(n, (0, 0), sigma_px)
            return n * (amp / (n.std() + 1e-9))

        dirt = noise(1.5, 22.0) + noise(4.0, 22.0) + noise(12.0, 12.0)
        bar_x = np.mod(x, self.cell[0]) < self.bar_width
        bar_y = np.mod(y, self.cell[1]) < self.bar_width
        bars = bar_x[:, None] | bar_y[None, :]
        img = np.where(bars, 180.0, 45.0).astype(np.float32) + dirt * np.where(bars, 0.6, 0.5)
        if self.printed_texture:
            img += noise(2.5, 30.0)
        for (x0, x1, y0, y1) in self.plain_patches:
            sx = (x >= x0) & (x < x1)
            sy = (y >= y0) & (y < y1)
            grain = cv2.GaussianBlur(rng.standard_normal((nx, ny)).astype(np.float32), (0, 0), 25.0)
            grain *= 2.0 / (grain.std() + 1e-9)
            plain = 140.0 + grain
            img = np.where(sx[:, None] & sy[None, :], plain, img)
        # rows = world x, columns = world y (see texture_to_world)
        self.image = np.clip(img, 0, 255).astype(np.uint8)

    @property
    def texture_to_world(self) -> np.ndarray:
        """3 x 3 map from texture pixel (u = column, v = row) to world floor (x, y), m."""
        r = self.res
        return np.array([[0.0, r, self.x_range[0]], [r, 0.0, self.y_range[0]], [0.0, 0.0, 1.0]])

    def hole_size(self) -> tuple:
        """Size of one lattice opening (pitch minus bar), m, along world x and y."""
        return (self.cell[0] - self.bar_width, self.cell[1] - self.bar_width)


@dataclass
class CameraRig:
    """Pinhole camera on the robot.

    Parameters
    ----------
    width, height : int
        Frame size, px.
    hfov : float
        Horizontal field of view, rad (RealSense D435i colour: 69 deg).
    height_m : float
        Optical centre above the floor, m.
    tilt : float
        Inclination of the optical axis from the vertical, rad (0 = straight down).
    mount_x : float
        Optical centre ahead of the robot centre, m.
    fps : float
        Frame rate, Hz.
    """

    width: int = 1280
    height: int = 720
    hfov: float = np.deg2rad(69.0)
    height_m: float = 0.400
    tilt: float = np.deg2rad(50.0)
    mount_x: float = 0.10
    fps: float = 30.0

    def __post_init__(self):
        in_range("tilt", self.tilt, 0.0, np.deg2rad(80.0), "rad")
        positive("height_m", self.height_m, "m")
        positive("fps", self.fps, "Hz")
        in_range("hfov", self.hfov, 0.1, 3.0, "rad")

    @property
    def K(self) -> np.ndarray:
        """Intrinsic matrix (square pixels, centred principal point)."""
        f = 0.5 * self.width / np.tan(0.5 * self.hfov)
        return np.array([[f, 0.0, 0.5 * (self.width - 1)], [0.0, f, 0.5 * (self.height - 1)], [0.0, 0.0, 1.0]])

    @property
    def rotation(self) -> np.ndarray:
        """Camera axes (columns: image right, image down, optical axis) in the robot frame."""
        t = self.tilt
        xc = np.array([0.0, -1.0, 0.0])
        zc = np.array([np.sin(t), 0.0, -np.cos(t)])
        yc = np.cross(zc, xc)
        return np.stack([xc, yc, zc], axis=1)

    @property
    def centre(self) -> np.ndarray:
        """Optical centre in the robot frame, m."""
        return np.array([self.mount_x, 0.0, self.height_m])

    def ground_to_image(self) -> np.ndarray:
        """Exact homography from robot-frame floor (x, y), m, to image pixels."""
        c = self.centre
        m = np.array([[1.0, 0.0, -c[0]], [0.0, 1.0, -c[1]], [0.0, 0.0, -c[2]]])
        h = self.K @ self.rotation.T @ m
        return h / h[2, 2]


@dataclass
class Trajectory:
    """Piecewise-constant-velocity drive: segments of pure translation and pure rotation.

    Parameters
    ----------
    segments : list of (kind, amount)
        ``("forward", metres)``, ``("turn", radians)`` or ``("wait", seconds)``.
    speed : float
        Forward speed, m/s (thesis: 0.2).
    turn_rate : float
        Turning rate, rad/s.

    Example
    -------
    >>> tr = Trajectory([("forward", 0.4), ("turn", 0.3)])
    >>> np.round(tr.pose(tr.duration), 3)
    array([0.4, 0. , 0.3])
    """

    segments: list
    speed: float = 0.2
    turn_rate: float = np.deg2rad(30.0)
    start: tuple = (0.0, 0.0, 0.0)

    def __post_init__(self):
        positive("speed", self.speed, "m/s")
        positive("turn_rate", self.turn_rate, "rad/s")
        self._t = [0.0]
        self._p = [np.asarray(self.start, float)]
        self._v = []
        for kind, amount in self.segments:
            if kind == "forward":
                dur, v = abs(amount) / self.speed, (np.sign(amount) * self.speed, 0.0)
            elif kind == "turn":
                dur, v = abs(amount) / self.turn_rate, (0.0, np.sign(amount) * self.turn_rate)
            elif kind == "wait":
                dur, v = float(amount), (0.0, 0.0)
            else:
                raise ParameterError(f"segment kind {kind!r} must be 'forward', 'turn' or 'wait'")
            self._v.append(v)
            self._p.append(self._advance(self._p[-1], v, dur))
            self._t.append(self._t[-1] + dur)

    @staticmethod
    def _advance(p, v, dt):
        return compose(p, (v[0] * dt, 0.0, v[1] * dt)) if v[1] == 0.0 else \
            compose(p, (0.0, 0.0, v[1] * dt)) if v[0] == 0.0 else None

    @property
    def duration(self) -> float:
        """Total time, s."""
        return self._t[-1]

    @property
    def length(self) -> float:
        """Distance travelled by the robot centre, m."""
        return float(sum(abs(a) for k, a in self.segments if k == "forward"))

    def pose(self, t: float) -> np.ndarray:
        """Ground-truth robot pose (x, y, theta) at time ``t``, s."""
        t = float(np.clip(t, 0.0, self.duration))
        k = min(int(np.searchsorted(self._t, t, side="right")) - 1, len(self._v) - 1)
        return self._advance(self._p[k], self._v[k], t - self._t[k])

    def motion(self, t: float) -> str:
        """Kind of segment at time ``t``: 'forward', 'turn' or 'wait'."""
        k = min(int(np.searchsorted(self._t, t, side="right")) - 1, len(self._v) - 1)
        return self.segments[k][0]


@dataclass
class SyntheticSequence:
    """Frames, time stamps (s), ground-truth robot poses (n, 3), and what made them."""

    frames: list
    times: np.ndarray
    poses: np.ndarray
    rig: CameraRig
    floor: GratingFloor
    trajectory: Trajectory
    dropped: np.ndarray


def _frame_homography(rig: CameraRig, floor: GratingFloor, pose) -> np.ndarray:
    x, y, th = pose
    c, s = np.cos(th), np.sin(th)
    world_to_robot = np.array([[c, s, -(c * x + s * y)], [-s, c, s * x - c * y], [0.0, 0.0, 1.0]])
    return rig.ground_to_image() @ world_to_robot @ floor.texture_to_world


def render_sequence(trajectory: Trajectory, *, rig: CameraRig | None = None,
                    floor: GratingFloor | None = None, fast_stretches=(), noise: float = 2.0,
                    seed: int = 1) -> SyntheticSequence:
    """Render the frames a robot-mounted camera sees while driving ``trajectory``.

    Parameters
    ----------
    trajectory : Trajectory
    rig : CameraRig, optional
        Default: the thesis's camera (1280 x 720, 30 fps, 400 mm, 50 deg).
    floor : GratingFloor, optional
        Default: a plain grating floor.
    fast_stretches : sequence of (t0, t1, factor)
        Inside [t0, t1) s only every ``factor``-th frame is delivered (low overlap).
    noise : float
        Standard deviation of additive sensor noise, grey levels.
    seed : int

    Returns
    -------
    SyntheticSequence
        ``frames`` are grey uint8 (height, width); ``dropped`` counts frames skipped before
        each delivered one.

    Example
    -------
    >>> seq = render_sequence(Trajectory([("forward", 0.1)]))  # doctest: +SKIP
    """
    rig = CameraRig() if rig is None else rig
    floor = GratingFloor() if floor is None else floor
    rng = np.random.default_rng(seed)
    n_all = int(np.floor(trajectory.duration * rig.fps)) + 1
    t_all = np.arange(n_all) / rig.fps
    keep = np.ones(n_all, bool)
    for (t0, t1, factor) in fast_stretches:
        factor = int(factor)
        if factor < 2:
            raise ParameterError(f"fast-stretch factor = {factor} must be an integer >= 2")
        idx = np.flatnonzero((t_all >= t0) & (t_all < t1))
        if idx.size:
            sel = np.zeros(idx.size, bool)
            sel[::factor] = True
            keep[idx[~sel]] = False
    frames, poses, dropped = [], [], []
    gap = 0
    for k in range(n_all):
        if not keep[k]:
            gap += 1
            continue
        pose = trajectory.pose(t_all[k])
        h = _frame_homography(rig, floor, pose)
        img = cv2.warpPerspective(floor.image, h, (rig.width, rig.height), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if noise > 0:
            img = np.clip(img + rng.normal(0.0, noise, img.shape), 0, 255).astype(np.uint8)
        frames.append(img)
        poses.append(pose)
        dropped.append(gap)
        gap = 0
    return SyntheticSequence(frames, t_all[keep], np.asarray(poses), rig, floor, trajectory, np.asarray(dropped))


def render_checkerboard_on_floor(rig: CameraRig, origin, pattern_size=(9, 6), square: float = 0.025,
                                 noise: float = 1.0, seed: int = 0) -> np.ndarray:
    """Camera frame of a checkerboard lying on the floor, corner 0 at ``origin`` (robot frame, m).

    The board's first pattern direction is the robot's +x, its second the robot's +y; the
    outer border is one square wide and white.
    """
    cols, rows = pattern_size
    res = square / 40.0
    nsq_x, nsq_y = cols + 1, rows + 1
    pad = 40
    tex = np.full((nsq_y * 40 + 2 * pad, nsq_x * 40 + 2 * pad), 235, np.uint8)
    for j in range(nsq_y):
        for i in range(nsq_x):
            if (i + j) % 2 == 0:
                tex[pad + j * 40:pad + (j + 1) * 40, pad + i * 40:pad + (i + 1) * 40] = 20
    # texture pixel (u, v) -> board frame (x along u, y along v) with the first inner corner at 0
    off = (pad + 40 - 0.5) * res  # square edges lie between pixel centres
    t2b = np.array([[res, 0.0, -off], [0.0, res, -off], [0.0, 0.0, 1.0]])
    b2r = np.array([[1.0, 0.0, origin[0]], [0.0, 1.0, origin[1]], [0.0, 0.0, 1.0]])
    h = rig.ground_to_image() @ b2r @ t2b
    img = cv2.warpPerspective(tex, h, (rig.width, rig.height), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=128)
    if noise > 0:
        rng = np.random.default_rng(seed)
        img = np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)
    return img


def render_checkerboard_view(K, rvec, tvec, size, pattern_size=(9, 6), square: float = 0.025) -> np.ndarray:
    """Image of a checkerboard in an arbitrary 3-D pose (rvec, tvec in OpenCV's convention)."""
    cols, rows = pattern_size
    res = square / 30.0
    pad = 30
    tex = np.full(((rows + 1) * 30 + 2 * pad, (cols + 1) * 30 + 2 * pad), 235, np.uint8)
    for j in range(rows + 1):
        for i in range(cols + 1):
            if (i + j) % 2 == 0:
                tex[pad + j * 30:pad + (j + 1) * 30, pad + i * 30:pad + (i + 1) * 30] = 20
    off = (pad + 30 - 0.5) * res
    t2b = np.array([[res, 0.0, -off], [0.0, res, -off], [0.0, 0.0, 1.0]])
    r, _ = cv2.Rodrigues(np.asarray(rvec, float))
    h = np.asarray(K, float) @ np.column_stack([r[:, 0], r[:, 1], np.ravel(tvec)]) @ t2b
    if np.any(np.ravel(tvec)[2] <= 0):
        raise GeometryError("the checkerboard must be in front of the camera (tvec z > 0)")
    return cv2.warpPerspective(tex, h, (int(size[0]), int(size[1])), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=128)


def default_top_view(rig: CameraRig, *, h_ground_to_image=None, origin=(0.40, 0.0),
                     mm_per_px: float = 1.0, half_width: float = 0.18, near: float = 0.36,
                     far: float = 0.66) -> TopView:
    """A top-view window in front of the robot, in the checkerboard frame with origin ``origin``.

    ``near``/``far``/``half_width`` are robot-frame distances, m; the window is expressed
    in the checkerboard frame (``x - origin``), and ``r_c = origin``.
    """
    if h_ground_to_image is None:
        b2r = np.array([[1.0, 0.0, origin[0]], [0.0, 1.0, origin[1]], [0.0, 0.0, 1.0]])
        h_ground_to_image = rig.ground_to_image() @ b2r
    return TopView(np.asarray(h_ground_to_image, float), (near - origin[0], far - origin[0]),
                   (-half_width - origin[1], half_width - origin[1]), mm_per_px, tuple(origin),
                   (rig.width, rig.height))
