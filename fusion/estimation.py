"""Kalman filtering and RTS smoothing of the base pose and the winch depth (filterpy).

Base pose
    The robot's planar pose is estimated on one time grid from *increments*: each source (VO,
    wheel odometry) gives the motion between consecutive grid times in the body frame of the
    earlier pose, ``u_k = [R(theta_{k-1})^T (p_k - p_{k-1}), theta_k - theta_{k-1}]``, with a
    3 x 3 covariance. An increment relates two poses, so the filter state is the current and
    the previous pose ``s_k = [x, y, theta, x', y', theta']`` (a delayed state). The motion
    prior is constant velocity, ``p_k = p_{k-1} + r (p_{k-1} - p_{k-2}) + w`` with ``r =
    dt_k / dt_{k-1}`` and ``w`` from an acceleration bound (linear, so filterpy's
    :meth:`~filterpy.kalman.KalmanFilter.rts_smoother` is exact for it); each increment is an
    EKF update, linearised at the prediction and passed to filterpy's linear update as
    ``z - h(x) + H x``. Theta is continuous (unwrapped) throughout.

Depth
    A constant-velocity filter ``[d, d_dot]`` on the passive-roller depth (white-noise
    acceleration), smoothed by RTS. The
    drum-derived length is the cross-check: a robust (Theil-Sen) line drum = a + b d maps
    the drum onto the smoothed depth (the drum reads long or short by its winding diameter),
    and samples whose residual exceeds ``drum_tolerance`` are flagged (slip, a slack cable).

Each result carries the normalised innovation squared (NIS) of every update, so a caller can
see a source disagreeing with the rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy import stats

from ultrasound.validate import finite_array, positive
from ultrasound.errors import DataError, ParameterError, ShapeError

from .timebase import Track

__all__ = ["body_increments", "increment_covariances", "IncrementSource", "source_from_track",
           "PoseEstimate", "fuse_base_pose", "dead_reckon", "DepthEstimate", "filter_depth"]


# ------------------------------------------------------------------------------ increments
def body_increments(poses) -> np.ndarray:
    """Body-frame increments (n-1, 3) between consecutive poses (n, 3) (theta unwrapped).

    Example
    -------
    >>> p = np.array([[0.0, 0.0, np.pi / 2], [0.0, 0.1, np.pi / 2]])
    >>> [round(float(v), 6) for v in body_increments(p)[0]]     # 0.1 m straight ahead
    [0.1, 0.0, 0.0]
    """
    p = finite_array("poses", poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 2:
        raise ShapeError(f"poses must have shape (n >= 2, 3), got {p.shape}")
    th = np.unwrap(p[:, 2])
    g = np.diff(p[:, :2], axis=0)
    c, s = np.cos(th[:-1]), np.sin(th[:-1])
    return np.column_stack([c * g[:, 0] + s * g[:, 1], -s * g[:, 0] + c * g[:, 1], np.diff(th)])


def increment_covariances(poses, covariances, *, floor: float = 1e-12) -> np.ndarray:
    """Body-frame increment covariances (n-1, 3, 3) from cumulative pose covariances (n, 3, 3).

    For dead-reckoned streams (odometry, VO) ``P_k = F_k P_{k-1} F_k^T + Q_k`` with
    ``F_k = [[1, 0, -dy], [0, 1, dx], [0, 0, 1]]`` (world-frame step dx, dy); this recovers
    ``Q_k`` and rotates it into the body frame of pose k-1.

    A stream whose covariance was not propagated this way gives an indefinite difference: the
    simulated VO states its scale error as the share ``s**2 D D^T`` of the displacement ``D``
    from the start, which shrinks when the robot drives back and rotates when it drives off
    ``D``'s direction (along x after driving across: the step difference is dominated by
    ``s**2 D_y dx`` off the diagonal). Each eigenvalue is therefore replaced by its magnitude
    (at least ``floor``), not clipped: ``|Q_k| >= Q_k``, so the stream dead-reckoned from its
    increments is never more certain than it states (``P^_k >= P_k`` at every step, by
    induction). Clipping a negative eigenvalue to ``floor`` declared that direction exact;
    combined with the odometry's exact lateral step (no side slip) the fused base then stated
    0.2 mm along x where it was 1.4-4 mm off (5-15 sigma) after 2-D drives. Positive
    semi-definite differences (dead-reckoned streams) are returned unchanged.

    Example
    -------
    >>> p = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    >>> c = np.array([np.zeros((3, 3)), np.diag([1e-4, 4e-4, 1e-6])])
    >>> np.round(np.diag(increment_covariances(p, c)[0]), 10).tolist()
    [0.0001, 0.0004, 1e-06]
    """
    p = finite_array("poses", poses, dtype=np.float64)
    c = finite_array("covariances", covariances, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 2:
        raise ShapeError(f"poses must have shape (n >= 2, 3), got {p.shape}")
    if c.shape != (p.shape[0], 3, 3):
        raise ShapeError(f"covariances must have shape ({p.shape[0]}, 3, 3) to match poses, got {c.shape}")
    g = np.diff(p[:, :2], axis=0)
    n = g.shape[0]
    f = np.tile(np.eye(3), (n, 1, 1))
    f[:, 0, 2] = -g[:, 1]
    f[:, 1, 2] = g[:, 0]
    q = c[1:] - f @ c[:-1] @ np.transpose(f, (0, 2, 1))
    th = np.unwrap(p[:, 2])[:-1]
    b = np.zeros((n, 3, 3))
    b[:, 0, 0] = b[:, 1, 1] = np.cos(th)
    b[:, 0, 1] = np.sin(th)
    b[:, 1, 0] = -np.sin(th)
    b[:, 2, 2] = 1.0
    q = b @ q @ np.transpose(b, (0, 2, 1))
    q = 0.5 * (q + np.transpose(q, (0, 2, 1)))
    w, v = np.linalg.eigh(q)
    return (v * np.maximum(np.abs(w), floor)[:, None, :]) @ np.transpose(v, (0, 2, 1))


@dataclass
class IncrementSource:
    """One source of body-frame increments on the estimation grid.

    Attributes
    ----------
    name : str
        e.g. ``"vo.pose"``, ``"wheel_odometry"`` (used in messages and results).
    increments : ndarray (n-1, 3)
        ``[dx, dy, dtheta]`` in the body frame of the earlier pose, m and rad.
    covariances : ndarray (n-1, 3, 3)
    valid : ndarray of bool (n-1,), optional
        Steps this source measured (``False``: no update, e.g. a failed VO frame).
    """

    name: str
    increments: np.ndarray
    covariances: np.ndarray
    valid: np.ndarray | None = None

    def __post_init__(self):
        self.increments = finite_array(f"{self.name} increments", self.increments, dtype=np.float64)
        self.covariances = finite_array(f"{self.name} covariances", self.covariances, dtype=np.float64)
        m = self.increments.shape[0] if self.increments.ndim == 2 else -1
        if self.increments.ndim != 2 or self.increments.shape[1] != 3:
            raise ShapeError(f"{self.name} increments must be (n-1, 3), got {self.increments.shape}")
        if self.covariances.shape != (m, 3, 3):
            raise ShapeError(f"{self.name} covariances must be ({m}, 3, 3), got {self.covariances.shape}")
        if self.valid is None:
            self.valid = np.ones(m, bool)
        self.valid = np.asarray(self.valid, bool)
        if self.valid.shape != (m,):
            raise ShapeError(f"{self.name} valid must be ({m},), got {self.valid.shape}")
        ev = np.linalg.eigvalsh(self.covariances[self.valid]) if self.valid.any() else np.ones((1, 3))
        if np.any(ev <= 0):
            raise DataError(f"{self.name}: {int(np.count_nonzero(np.any(ev <= 0, axis=1)))} increment "
                            "covariance(s) are not positive definite")


def source_from_track(track: Track, t_ns, *, cov_window: float | None = None) -> IncrementSource:
    """Increments of a pose stream (a ``"se2"`` :class:`Track` with cumulative covariances) on
    the grid ``t_ns``: the pose is interpolated on SE(2) at the grid times, the covariance
    linearly, and both differenced (:func:`body_increments`, :func:`increment_covariances`).

    ``cov_window`` (s): replace each step's covariance by its running mean over that window.
    Odometry and VO state a step's variance in proportion to the step's own measured length
    (``k |ds|``); weighting each step by it favours the steps that came out short and biases
    the fused path short (2 % on the demo's drives). The running mean keeps the stated
    uncertainty per unit time but makes a step's weight independent of its own noise.
    """
    if track.kind != "se2":
        raise ParameterError(f"stream {track.name!r} is a {track.kind!r} track; pose increments need 'se2'")
    if track.variance is None or track.variance.shape[1:] != (3, 3):
        raise DataError(f"stream {track.name!r} needs (n, 3, 3) covariances for its increments")
    poses = track.at(t_ns)
    covs = increment_covariances(poses, track.variance_at(t_ns))
    if cov_window is not None:
        from scipy.ndimage import uniform_filter1d

        dt = float(np.median(np.diff(np.asarray(t_ns, dtype=np.float64)))) * 1e-9
        n = max(1, int(round(positive("cov_window", cov_window, "s") / dt)) | 1)
        covs = uniform_filter1d(covs, n, axis=0, mode="nearest") + np.eye(3) * 1e-14
    return IncrementSource(track.name, body_increments(poses), covs)


def dead_reckon(increments, start=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Integrate body-frame increments (m, 3) from ``start``: poses (m+1, 3).

    Example
    -------
    >>> inc = np.array([[1.0, 0, np.pi / 2], [1.0, 0, 0]])
    >>> np.round(dead_reckon(inc), 6).tolist()
    [[0.0, 0.0, 0.0], [1.0, 0.0, 1.570796], [1.0, 1.0, 1.570796]]
    """
    u = finite_array("increments", increments, dtype=np.float64)
    if u.ndim != 2 or u.shape[1] != 3:
        raise ShapeError(f"increments must be (m, 3), got {u.shape}")
    out = np.zeros((u.shape[0] + 1, 3))
    out[0] = np.asarray(start, float)
    for k, (dx, dy, dth) in enumerate(u):
        x, y, th = out[k]
        c, s = np.cos(th), np.sin(th)
        out[k + 1] = [x + c * dx - s * dy, y + s * dx + c * dy, th + dth]
    return out


# ------------------------------------------------------------------------------ base pose
@dataclass
class PoseEstimate:
    """Result of :func:`fuse_base_pose` (theta unwrapped).

    Attributes
    ----------
    t_ns : ndarray (n,)
    pose, cov : ndarray (n, 3), (n, 3, 3)
        The smoothed pose (the filtered one when smoothing was off) and covariance.
    filtered_pose, filtered_cov : ndarray (n, 3), (n, 3, 3)
        The causal (forward) filter's pose and covariance.
    nis : dict[str, ndarray (n-1,)]
        Normalised innovation squared of each source's updates (NaN where not updated);
        chi-square with 3 degrees of freedom when the source agrees with the rest.
    rejected : dict[str, ndarray of bool (n-1,)]
        Updates refused by the gate.
    """

    t_ns: np.ndarray
    pose: np.ndarray
    cov: np.ndarray
    filtered_pose: np.ndarray
    filtered_cov: np.ndarray
    nis: dict
    rejected: dict

    def track(self, name: str = "base_pose", max_gap: float = 1.0) -> Track:
        """The estimate as an ``"se2"`` :class:`Track` (with covariances) for interpolation."""
        return Track(name, self.t_ns, self.pose, kind="se2", max_gap=max_gap, variance=self.cov)


def _grid(t_ns, name="t_ns", n_min=2):
    t = np.asarray(t_ns)
    if t.dtype.kind not in "iu":
        raise DataError(f"{name} must be integer host times in ns, got dtype {t.dtype}")
    t = t.astype(np.int64).ravel()
    if t.size < n_min:
        raise ShapeError(f"{name} has {t.size} samples, need >= {n_min}")
    if np.any(np.diff(t) <= 0):
        raise DataError(f"{name} must be strictly increasing")
    return t, np.diff(t) * 1e-9


def fuse_base_pose(t_ns, sources, *, start=(0.0, 0.0, 0.0), start_cov=None, accel_std: float = 0.5,
                   yaw_accel_std: float = 2.0, max_speed: float = 0.3, max_yaw_rate: float = 1.0,
                   fixes=(), gate: float | None = None, smooth: bool = True) -> PoseEstimate:
    """Fuse body-frame increments of several sources into the base pose; RTS-smooth it.

    Parameters
    ----------
    t_ns : array_like of int (n,)
        Estimation grid, host ns (strictly increasing).
    sources : sequence of IncrementSource
        Each with (n-1) increments on this grid.
    start : (3,)
        Pose at ``t_ns[0]`` (x, y m; theta rad) in the world.
    start_cov : (3, 3), optional
        Its covariance (default 1e-10 on the diagonal: the world is defined by the start).
    accel_std, yaw_accel_std : float
        1-sigma linear (m/s^2) and yaw (rad/s^2) acceleration of the constant-velocity prior
        (defaults: the base's acceleration limits, ``robots/configs/rhinous2-base.toml``).
    max_speed, max_yaw_rate : float
        Bounds (m/s, rad/s) giving the prior's spread on the first step (no velocity yet).
    fixes : sequence of (t_ns, pose (3,), cov (3, 3))
        Absolute pose measurements at grid times (a known marker, the lattice opening the
        winch passed, the start pose re-visited); the smoother carries their correction back
        along the trajectory. Their NIS is reported under ``"fixes"``.
    gate : float, optional
        Refuse an update whose NIS exceeds this (e.g. 16.3 = chi-square(3) at 99.9 %).
    smooth : bool
        Run the RTS smoother (offline processing); else ``pose`` is the filtered pose.

    Returns
    -------
    PoseEstimate

    Example
    -------
    >>> t = np.arange(11) * 100_000_000
    >>> inc = np.tile([0.01, 0.0, 0.0], (10, 1))
    >>> vo = IncrementSource("vo.pose", inc, np.tile(np.eye(3) * 1e-6, (10, 1, 1)))
    >>> est = fuse_base_pose(t, [vo])
    >>> [round(float(v), 4) for v in est.pose[-1]]
    [0.1, 0.0, 0.0]
    """
    t, dt = _grid(t_ns)
    n = t.size
    srcs = list(sources)
    if not srcs:
        raise ParameterError("fuse_base_pose needs at least one increment source, got none")
    for s in srcs:
        if not isinstance(s, IncrementSource):
            raise ParameterError(f"sources must be IncrementSource objects, got {type(s).__name__}")
        if s.increments.shape[0] != n - 1:
            raise ShapeError(f"source {s.name!r} has {s.increments.shape[0]} increments; the grid of {n} "
                             f"times needs {n - 1}")
    accel_std = positive("accel_std", accel_std, "m/s^2")
    yaw_accel_std = positive("yaw_accel_std", yaw_accel_std, "rad/s^2")
    max_speed = positive("max_speed", max_speed, "m/s")
    max_yaw_rate = positive("max_yaw_rate", max_yaw_rate, "rad/s")
    if gate is not None:
        gate = positive("gate", gate)
    p0 = finite_array("start", start, dtype=np.float64).ravel()
    if p0.shape != (3,):
        raise ShapeError(f"start must be (x, y, theta), got shape {p0.shape}")
    c0 = np.eye(3) * 1e-10 if start_cov is None else finite_array("start_cov", start_cov, dtype=np.float64)
    if c0.shape != (3, 3):
        raise ShapeError(f"start_cov must be (3, 3), got {c0.shape}")

    fix_at = {}
    for item in fixes:
        try:
            tf, pf, cf = item
        except (TypeError, ValueError):
            raise ShapeError("each fix must be (t_ns, pose (3,), cov (3, 3))") from None
        k = int(np.searchsorted(t, int(tf)))
        if k >= n or t[k] != int(tf):
            raise DataError(f"fix at t = {int(tf)} ns is not a grid time (grid {t[0]} .. {t[-1]} ns)")
        pf = finite_array("fix pose", pf, dtype=np.float64).ravel()
        cf = finite_array("fix cov", cf, dtype=np.float64)
        if pf.shape != (3,) or cf.shape != (3, 3):
            raise ShapeError(f"a fix needs pose (3,) and cov (3, 3), got {pf.shape} and {cf.shape}")
        if np.any(np.linalg.eigvalsh(0.5 * (cf + cf.T)) <= 0):
            raise DataError(f"the covariance of the fix at {int(tf)} ns is not positive definite")
        fix_at[k] = (pf, cf)
    fix_nis = np.full(n, np.nan)

    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.x = np.concatenate([p0, p0])
    kf.P = np.block([[c0, c0], [c0, c0]])
    xs = np.zeros((n, 6))
    ps = np.zeros((n, 6, 6))
    fs = np.zeros((n, 6, 6))
    qs = np.zeros((n, 6, 6))
    xs[0], ps[0] = kf.x, kf.P
    fs[0] = np.eye(6)
    eye = np.eye(3)
    nis = {s.name: np.full(n - 1, np.nan) for s in srcs}
    rejected = {s.name: np.zeros(n - 1, bool) for s in srcs}
    for k in range(1, n):
        h = dt[k - 1]
        if k == 1:
            f = np.block([[eye, np.zeros((3, 3))], [eye, np.zeros((3, 3))]])
            qd = np.array([max_speed * h, max_speed * h, max_yaw_rate * h]) ** 2
        else:
            r = h / dt[k - 2]
            f = np.block([[(1 + r) * eye, -r * eye], [eye, np.zeros((3, 3))]])
            qd = np.array([accel_std * h * h, accel_std * h * h, yaw_accel_std * h * h]) ** 2
        q = np.zeros((6, 6))
        q[:3, :3] = np.diag(qd)
        kf.predict(F=f, Q=q)
        fs[k], qs[k] = f, q
        for s in srcs:
            if not s.valid[k - 1]:
                continue
            x = kf.x
            c, sn = np.cos(x[5]), np.sin(x[5])
            g = x[:2] - x[3:5]
            hx = np.array([c * g[0] + sn * g[1], -sn * g[0] + c * g[1], x[2] - x[5]])
            hm = np.zeros((3, 6))
            hm[:2, :2] = [[c, sn], [-sn, c]]
            hm[:2, 3:5] = -hm[:2, :2]
            hm[0, 5] = -sn * g[0] + c * g[1]
            hm[1, 5] = -c * g[0] - sn * g[1]
            hm[2, 2], hm[2, 5] = 1.0, -1.0
            z = s.increments[k - 1]
            rz = s.covariances[k - 1]
            y = z - hx
            sy = hm @ kf.P @ hm.T + rz
            d2 = float(y @ np.linalg.solve(sy, y))
            nis[s.name][k - 1] = d2
            if gate is not None and d2 > gate:
                rejected[s.name][k - 1] = True
                continue
            kf.update(z - hx + hm @ x, R=rz, H=hm)
        if k in fix_at:
            pf, cf = fix_at[k]
            hf = np.hstack([eye, np.zeros((3, 3))])
            # the fix's heading on the state's branch of the unwrapped angle
            zf = pf.copy()
            zf[2] = kf.x[2] + np.angle(np.exp(1j * (pf[2] - kf.x[2])))
            y = zf - kf.x[:3]
            fix_nis[k] = float(y @ np.linalg.solve(kf.P[:3, :3] + cf, y))
            kf.update(zf, R=cf, H=hf)
        xs[k], ps[k] = kf.x, kf.P
    if smooth:
        xsm, psm, _, _ = kf.rts_smoother(xs, ps, Fs=fs, Qs=qs, inv=np.linalg.pinv)
    else:
        xsm, psm = xs, ps
    return PoseEstimate(t_ns=t, pose=xsm[:, :3].copy(), cov=psm[:, :3, :3].copy(), filtered_pose=xs[:, :3].copy(),
                        filtered_cov=ps[:, :3, :3].copy(), nis={**nis, "fixes": fix_nis}, rejected=rejected)


# ------------------------------------------------------------------------------ depth
@dataclass
class DepthEstimate:
    """Result of :func:`filter_depth`.

    Attributes
    ----------
    t_ns : ndarray (n,)
    depth, variance, rate : ndarray (n,)
        Smoothed (or filtered) depth (m, positive down), its variance (m^2), its rate (m/s).
    filtered_depth, filtered_variance : ndarray (n,)
        The causal filter's depth and variance.
    nis : ndarray (n,)
        Normalised innovation squared of the roller updates (chi-square, 1 dof).
    drum_scale, drum_offset : float
        The robust line drum = offset + scale * depth (NaN without a drum stream).
    drum_residual : ndarray (n,)
        Drum length minus that line, m (NaN without a drum stream).
    disagreement : ndarray of bool (n,)
        ``|drum_residual| > drum_tolerance``: the drum and the roller disagree (slip).
    """

    t_ns: np.ndarray
    depth: np.ndarray
    variance: np.ndarray
    rate: np.ndarray
    filtered_depth: np.ndarray
    filtered_variance: np.ndarray
    nis: np.ndarray
    drum_scale: float
    drum_offset: float
    drum_residual: np.ndarray
    disagreement: np.ndarray

    @property
    def any_disagreement(self) -> bool:
        return bool(np.any(self.disagreement))

    def track(self, name: str = "depth", max_gap: float = 1.0) -> Track:
        """The smoothed depth as a ``"linear"`` :class:`Track` with variance."""
        return Track(name, self.t_ns, self.depth, kind="linear", max_gap=max_gap, variance=self.variance)


def filter_depth(t_ns, roller, *, roller_std: float = 5e-4, drum=None, drum_tolerance: float = 0.010,
                 accel_std: float = 0.1, max_speed: float = 0.1, smooth: bool = True) -> DepthEstimate:
    """Filter (and RTS-smooth) the roller depth; cross-check it against the drum length.

    Parameters
    ----------
    t_ns : array_like of int (n,)
        Host times of the depth samples, ns.
    roller : array_like (n,)
        Paid-out length from the passive roller, m (positive down).
    roller_std : float
        1-sigma roller noise, m (quantisation of 4096 counts on a 40 mm roller is 31 um;
        the default covers cable stretch and roller creep).
    drum : array_like (n,), optional
        Drum-derived length, m (the cross-check).
    drum_tolerance : float
        Largest allowed |drum residual|, m (default the winch's slip threshold, 10 mm).
    accel_std : float
        1-sigma cable acceleration of the constant-velocity prior, m/s^2.
    max_speed : float
        1-sigma initial cable speed, m/s.
    smooth : bool
        Run the RTS smoother.

    Returns
    -------
    DepthEstimate

    Example
    -------
    >>> t = np.arange(50) * 10_000_000
    >>> est = filter_depth(t, 0.05 * t * 1e-9, drum=0.05 * t * 1e-9)
    >>> round(float(est.depth[-1]), 4), round(float(est.rate[-1]), 3), est.any_disagreement
    (0.0245, 0.05, False)
    """
    t, dt = _grid(t_ns)
    z = finite_array("roller", roller, dtype=np.float64).ravel()
    if z.shape != t.shape:
        raise ShapeError(f"roller has {z.size} samples but t_ns has {t.size}")
    roller_std = positive("roller_std", roller_std, "m")
    accel_std = positive("accel_std", accel_std, "m/s^2")
    max_speed = positive("max_speed", max_speed, "m/s")
    drum_tolerance = positive("drum_tolerance", drum_tolerance, "m")
    n = t.size
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x = np.array([z[0], 0.0])
    kf.P = np.diag([roller_std ** 2, max_speed ** 2])
    kf.H = np.array([[1.0, 0.0]])
    kf.R = np.array([[roller_std ** 2]])
    xs = np.zeros((n, 2))
    ps = np.zeros((n, 2, 2))
    fs = np.zeros((n, 2, 2))
    qs = np.zeros((n, 2, 2))
    nis = np.zeros(n)
    for k in range(n):
        if k == 0:
            fs[0] = np.eye(2)
        else:
            h = dt[k - 1]
            fs[k] = [[1.0, h], [0.0, 1.0]]
            # white-noise acceleration (filterpy's Q_discrete_white_noise, dim=2), written out
            qs[k] = accel_std ** 2 * np.array([[h ** 4 / 4, h ** 3 / 2], [h ** 3 / 2, h ** 2]])
            kf.predict(F=fs[k], Q=qs[k])
        s = float(kf.P[0, 0] + roller_std ** 2)
        nis[k] = (z[k] - kf.x[0]) ** 2 / s
        kf.update(np.array([z[k]]))
        xs[k], ps[k] = kf.x, kf.P
    if smooth:
        xsm, psm, _, _ = kf.rts_smoother(xs, ps, Fs=fs, Qs=qs, inv=np.linalg.inv)
    else:
        xsm, psm = xs, ps
    depth = xsm[:, 0].copy()
    scale = offset = float("nan")
    resid = np.full(n, np.nan)
    bad = np.zeros(n, bool)
    if drum is not None:
        dr = finite_array("drum", drum, dtype=np.float64).ravel()
        if dr.shape != t.shape:
            raise ShapeError(f"drum has {dr.size} samples but t_ns has {t.size}")
        if np.ptp(depth) > 10 * drum_tolerance:
            res = stats.theilslopes(dr, depth)
            scale, offset = float(res.slope), float(res.intercept)
        else:                                   # too little travel to fit a scale: offset only
            scale, offset = 1.0, float(np.median(dr - depth))
        resid = dr - (offset + scale * depth)
        bad = np.abs(resid) > drum_tolerance
    return DepthEstimate(t_ns=t, depth=depth, variance=psm[:, 0, 0].copy(), rate=xsm[:, 1].copy(),
                         filtered_depth=xs[:, 0].copy(), filtered_variance=ps[:, 0, 0].copy(), nis=nis,
                         drum_scale=scale, drum_offset=offset, drum_residual=resid, disagreement=bad)
