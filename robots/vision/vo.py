"""Top-view visual odometry with feature-tracking-failure compensation (thesis chapter 3).

Pipeline per frame: warp to the metric top view (:class:`~robots.vision.calibration.TopView`),
ORB features, sequential matching with the previous frame, robust planar rigid fit (Eq. 3.3),
conversion of the camera motion into the robot's with the offset R_c, integration.

Quality and compensation:

* F_n = features extracted, R_n = matched / extracted (Eq. 3.5); frames with F_n below
  ``min_features`` fail for *lack of features*, frames with R_n below ``min_match_ratio`` for
  *low overlap* (Table 3.2); consecutive failed frames form a :class:`FailureSpan`.
* Motion pattern per frame from the top-view centre's velocity (v_lat, v_long) by Eq. 3.11:
  F_t = 1 - min(|v_lat|, |v_long|) / max(...); F_t >= 0.90 is *translation* if |v_long| >=
  |v_lat| and *rotation* otherwise, else *mixed*. Runs of one pattern form clusters; failed
  frames inherit the pattern of the preceding good frame.
* A failed frame's motion is replaced by the average velocity of the good frames of its
  cluster times its own frame interval (Section 3.3.4).

Axis names: the thesis's top-view v_x (horizontal) is our lateral v_lat (robot y) and its
v_y (longitudinal) is our v_long (robot x).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ._cv import cv2
import numpy as np

from ultrasound.errors import DataError, ParameterError, ShapeError
from ultrasound.validate import in_range

from .calibration import TopView
from .geometry import camera_to_robot_motion, fit_rigid_2d, integrate_increments

__all__ = ["VOConfig", "FailureSpan", "FrameMeasurement", "VisualOdometry", "VOResult",
           "recognize_failures", "motion_flag", "cluster_motion", "compensate", "PoseRecord",
           "PoseStream", "run_vo"]

LACK_OF_FEATURES = "lack_of_features"
LOW_OVERLAP = "low_overlap"


@dataclass
class VOConfig:
    """Settings of the top-view VO.

    Parameters
    ----------
    n_features : int
        Most ORB features extracted per frame.
    min_features : int
        F_n threshold: fewer features is a *lack of features* failure (thesis default 250).
    min_match_ratio : float
        R_n threshold: a lower matching rate is a *low overlap* failure.
    inlier_px : float
        Inlier distance of the rigid fit, top-view pixels.
    ft_threshold : float
        F_t at or above which a frame is pure translation / pure rotation (Eq. 3.11; 0.90).
    merge_gap : int
        Failed stretches of one cause separated by at most this many good frames are merged.
    fast_threshold : int
        ORB FAST threshold, grey levels.
    n_hypotheses, min_inliers : int
        RANSAC samples and the fewest inliers of a valid fit.
    subpixel : bool
        Refine key points to sub-pixel accuracy (integer FAST positions bias the
        few-pixel shifts between frames).
    n_levels : int
        ORB pyramid levels. The top view is metric, so there is no scale change to cover;
        a single level avoids the pyramid's coordinate rounding (measured on the synthetic
        drive: distance bias +1.4 % with 4 levels, +0.5 % with 1).
    """

    n_features: int = 1000
    min_features: int = 250
    min_match_ratio: float = 0.25
    inlier_px: float = 2.0
    ft_threshold: float = 0.90
    merge_gap: int = 2
    fast_threshold: int = 20
    n_hypotheses: int = 300
    min_inliers: int = 8
    subpixel: bool = True
    n_levels: int = 1

    def __post_init__(self):
        if int(self.n_features) < 10:
            raise ParameterError(f"n_features = {self.n_features} must be >= 10")
        if not 0 <= int(self.min_features) <= int(self.n_features):
            raise ParameterError(f"min_features = {self.min_features} must be in [0, n_features = {self.n_features}]")
        in_range("min_match_ratio", self.min_match_ratio, 0.0, 1.0)
        in_range("ft_threshold", self.ft_threshold, 0.0, 1.0)
        in_range("inlier_px", self.inlier_px, 0.1, 50.0, "px")
        if not 1 <= int(self.n_levels) <= 8:
            raise ParameterError(f"n_levels = {self.n_levels} must be in [1, 8]")
        if int(self.min_inliers) < 3:
            raise ParameterError(f"min_inliers = {self.min_inliers} must be >= 3")


@dataclass
class FailureSpan:
    """A stretch of frames with a feature-tracking failure and its cause (cf. Table 3.2)."""

    cause: str
    first: int
    last: int
    t_start: float
    t_end: float

    def as_dict(self) -> dict:
        return {"cause": self.cause, "first_frame": self.first, "last_frame": self.last,
                "t_start_s": self.t_start, "t_end_s": self.t_end}


@dataclass
class FrameMeasurement:
    """What the VO measured on one frame (relative to the previous one)."""

    t: float
    n_features: int
    n_matched: int
    ratio: float
    fit_ok: bool
    inc_cam: np.ndarray
    cov_cam: np.ndarray
    keypoints: np.ndarray = field(repr=False)
    matched: np.ndarray = field(repr=False)


class VisualOdometry:
    """Streaming top-view VO: feed frames one at a time with :meth:`process`.

    Parameters
    ----------
    top_view : TopView
        Calibration (homography, window, R_c).
    config : VOConfig, optional

    Example
    -------
    >>> vo = VisualOdometry(tv)                                  # doctest: +SKIP
    >>> meas = [vo.process(f, t) for f, t in zip(frames, times)]  # doctest: +SKIP
    """

    def __init__(self, top_view: TopView, config: VOConfig | None = None):
        self.tv = top_view
        self.cfg = VOConfig() if config is None else config
        self.orb = cv2.ORB_create(nfeatures=int(self.cfg.n_features), scaleFactor=1.2, nlevels=int(self.cfg.n_levels),
                                  edgeThreshold=15, patchSize=15, fastThreshold=int(self.cfg.fast_threshold))
        self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
        self._prev = None
        self._t_prev = None
        self._rng = np.random.default_rng(0)

    def reset(self) -> None:
        """Forget the previous frame."""
        self._prev = None
        self._t_prev = None

    def features(self, top: np.ndarray):
        """ORB key points (n, 2 px) and descriptors of a top-view image."""
        kps, desc = self.orb.detectAndCompute(top, self.tv.mask)
        pts = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 2)
        if self.cfg.subpixel and pts.shape[0]:
            # FAST corners sit on the integer grid of their pyramid level; the quantisation
            # biases small frame-to-frame shifts, so refine them to sub-pixel accuracy
            crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 10, 0.01)
            ref = cv2.cornerSubPix(top, pts.reshape(-1, 1, 2).copy(), (3, 3), (-1, -1), crit).reshape(-1, 2)
            ok = np.all(np.abs(ref - pts) < 2.0, axis=1)
            pts[ok] = ref[ok]
        return pts.astype(float), desc

    def process(self, frame: np.ndarray, t: float) -> FrameMeasurement:
        """Measure the motion between the previous frame and ``frame`` taken at ``t`` s."""
        t = float(t)
        if self._t_prev is not None and not t > self._t_prev:
            raise DataError(f"frame time {t} s must be later than the previous frame's {self._t_prev} s")
        top = self.tv.warp(frame)
        pts, desc = self.features(top)
        n = pts.shape[0]
        zero, big = np.zeros(3), np.zeros((3, 3))
        if self._prev is None:
            meas = FrameMeasurement(t, n, n, 1.0, True, zero, big, pts, np.zeros(0, int))
        else:
            ppts, pdesc = self._prev
            fit_ok, inc, cov, n_in, matched = False, zero, big, 0, np.zeros(0, int)
            if desc is not None and pdesc is not None and n >= 3 and len(ppts) >= 3:
                matches = self.matcher.match(desc, pdesc)
                if len(matches) >= 3:
                    qi = np.array([m.queryIdx for m in matches])
                    ti = np.array([m.trainIdx for m in matches])
                    src = self.tv.pixels_to_ground(pts[qi])
                    dst = self.tv.pixels_to_ground(ppts[ti])
                    p, inl, c = fit_rigid_2d(src, dst, threshold=self.cfg.inlier_px * self.tv.scale,
                                             n_hypotheses=self.cfg.n_hypotheses,
                                             min_inliers=self.cfg.min_inliers, rng=self._rng)
                    if p is not None:
                        fit_ok, inc, cov, n_in, matched = True, p, c, int(np.count_nonzero(inl)), qi[inl]
            meas = FrameMeasurement(t, n, n_in, n_in / n if n else 0.0, fit_ok, inc, cov, pts, matched)
        self._prev = (pts, desc)
        self._t_prev = t
        return meas


def recognize_failures(times, n_features, ratio, *, min_features: int = 250,
                       min_match_ratio: float = 0.25, merge_gap: int = 2, fit_ok=None):
    """Label frames with a feature-tracking failure and group them into spans (Sec. 3.3.2).

    Parameters
    ----------
    times : array_like (n,)
        Frame times, s.
    n_features : array_like (n,)
        F_n; a frame lacks features when it or its predecessor has fewer than
        ``min_features`` (the pair cannot be matched reliably).
    ratio : array_like (n,)
        R_n (Eq. 3.5).
    min_features, min_match_ratio : thresholds
    merge_gap : int
        Spans of one cause separated by at most this many good frames merge.
    fit_ok : array_like of bool, optional
        Frames whose rigid fit failed count as *low overlap* when F_n is adequate.

    Returns
    -------
    cause : ndarray of str (n,)
        ``""``, ``"lack_of_features"`` or ``"low_overlap"`` per frame (after merging).
    spans : list of FailureSpan

    Example
    -------
    >>> c, s = recognize_failures([0, 1, 2, 3, 4], [500, 100, 500, 500, 500], [1, .9, .1, .8, .1])
    >>> [(x.cause, x.first, x.last) for x in s]
    [('lack_of_features', 1, 2), ('low_overlap', 4, 4)]
    """
    t = np.asarray(times, float)
    f = np.asarray(n_features, float)
    r = np.asarray(ratio, float)
    if not (t.shape == f.shape == r.shape) or t.ndim != 1:
        raise ShapeError(f"times, n_features and ratio must be (n,) alike, got {t.shape}, {f.shape}, {r.shape}")
    cause = np.full(t.shape, "", dtype=object)
    # a pair of frames lacks features when either of them does (Sec. 3.3.1)
    f_pair = np.minimum(f, np.concatenate([f[:1], f[:-1]])) if f.size else f
    lack = f_pair < min_features
    low = (~lack) & (r < min_match_ratio)
    if fit_ok is not None:
        low |= (~lack) & ~np.asarray(fit_ok, bool)
    if t.size:
        low[0] = False  # frame 0 has no predecessor
    cause[lack] = LACK_OF_FEATURES
    cause[low] = LOW_OVERLAP
    for kind in (LACK_OF_FEATURES, LOW_OVERLAP):
        idx = np.flatnonzero(cause == kind)
        for a, b in zip(idx[:-1], idx[1:]):
            if 1 < b - a <= merge_gap + 1 and np.all(cause[a + 1:b] == ""):
                cause[a + 1:b] = kind
    spans = []
    k = 0
    n = t.size
    while k < n:
        if cause[k]:
            j = k
            while j + 1 < n and cause[j + 1] == cause[k]:
                j += 1
            spans.append(FailureSpan(str(cause[k]), k, j, float(t[k]), float(t[j])))
            k = j + 1
        else:
            k += 1
    return cause.astype(str), spans


def motion_flag(v_lat, v_long):
    """Motion-pattern flag F_t of Eq. 3.11 and the pattern name per frame.

    Parameters
    ----------
    v_lat, v_long : array_like
        Lateral (thesis v_x) and longitudinal (thesis v_y) velocity of the top-view centre.

    Returns
    -------
    ft : ndarray
        ``1 - min(|v_lat|, |v_long|) / max(|v_lat|, |v_long|)``; 1 where both are zero.
    kind : ndarray of str
        ``"translation"`` (|v_long| >= |v_lat|) or ``"rotation"`` (|v_lat| > |v_long|).

    Example
    -------
    >>> ft, kind = motion_flag([0.03], [20.15])   # thesis Fig. 3.9, left
    >>> round(float(ft[0]), 4), str(kind[0])
    (0.9985, 'translation')
    """
    a = np.abs(np.asarray(v_lat, float))
    b = np.abs(np.asarray(v_long, float))
    hi = np.maximum(a, b)
    lo = np.minimum(a, b)
    with np.errstate(invalid="ignore", divide="ignore"):
        ft = np.where(hi > 0, 1.0 - lo / np.where(hi > 0, hi, 1.0), 1.0)
    kind = np.where(b >= a, "translation", "rotation")
    return ft, kind


def cluster_motion(v_lat, v_long, failed, *, ft_threshold: float = 0.90, still_speed: float = 1e-3):
    """Cluster frames into runs of one motion pattern (Sec. 3.3.3).

    Parameters
    ----------
    v_lat, v_long : array_like (n,)
        Velocity of the top-view centre, m/s.
    failed : array_like of bool (n,)
        Failed frames take the pattern of the preceding good frame (the following one at
        the start).
    ft_threshold : float
        Eq. 3.11 threshold.
    still_speed : float
        Below this speed (m/s) a frame is ``"still"``.

    Returns
    -------
    pattern : ndarray of str (n,)
        ``translation``, ``rotation``, ``mixed`` or ``still``.
    cluster : ndarray of int (n,)
        Cluster index, increasing along the sequence.
    """
    v_lat = np.asarray(v_lat, float)
    v_long = np.asarray(v_long, float)
    failed = np.asarray(failed, bool)
    ft, kind = motion_flag(v_lat, v_long)
    pat = np.where(ft >= ft_threshold, kind, "mixed").astype(object)
    pat[np.hypot(v_lat, v_long) < still_speed] = "still"
    good = np.flatnonzero(~failed)
    if good.size == 0:
        pat[:] = "mixed"
    else:
        for k in np.flatnonzero(failed):
            before = good[good < k]
            pat[k] = pat[before[-1]] if before.size else pat[good[good > k][0]]
    cluster = np.zeros(pat.size, int)
    for k in range(1, pat.size):
        cluster[k] = cluster[k - 1] + (pat[k] != pat[k - 1])
    return pat.astype(str), cluster


def compensate(increments, dt, failed, cluster, *, neighbours: int = 15):
    """Replace failed frames' increments by their cluster's average velocity (Sec. 3.3.4).

    Parameters
    ----------
    increments : array_like (n, 3)
        Robot increments (dx, dy, dtheta) per frame.
    dt : array_like (n,)
        Frame intervals, s.
    failed : array_like of bool (n,)
    cluster : array_like of int (n,)
    neighbours : int
        When a cluster has no good frame, the nearest this many good frames are averaged.

    Returns
    -------
    out : ndarray (n, 3)
        Increments with the failed frames replaced.
    vel_cov : ndarray (n, 3, 3)
        Sample covariance of the averaged velocities (zero for good frames).

    Example
    -------
    >>> inc = np.array([[0, 0, 0], [.01, 0, 0], [0, 0, 0], [.01, 0, 0]])
    >>> out, _ = compensate(inc, [0, 1, 1, 1], [0, 0, 1, 0], [0, 0, 0, 0])
    >>> out[2]
    array([0.01, 0.  , 0.  ])
    """
    inc = np.array(increments, dtype=float)
    dt = np.asarray(dt, float)
    failed = np.asarray(failed, bool)
    cluster = np.asarray(cluster, int)
    n = inc.shape[0]
    vel = np.zeros_like(inc)
    ok = dt > 0
    vel[ok] = inc[ok] / dt[ok, None]
    good = ~failed & ok
    vel_cov = np.zeros((n, 3, 3))
    good_idx = np.flatnonzero(good)
    for c in np.unique(cluster[failed]):
        members = np.flatnonzero((cluster == c) & good)
        if members.size == 0 and good_idx.size:
            first = np.flatnonzero(cluster == c)[0]
            members = good_idx[np.argsort(np.abs(good_idx - first))[:neighbours]]
        if members.size == 0:
            continue
        mean = vel[members].mean(axis=0)
        cov = np.cov(vel[members].T) if members.size > 1 else np.zeros((3, 3))
        for k in np.flatnonzero((cluster == c) & failed):
            inc[k] = mean * dt[k]
            vel_cov[k] = cov
    return inc, vel_cov


@dataclass
class PoseRecord:
    """One robot pose in the project's record form.

    ``payload`` is ``[x, y, theta]`` (m, m, rad), ``covariance`` its 3 x 3 covariance.
    """

    stream: str
    seq: int
    host_time_ns: int
    device_time: float
    payload: np.ndarray
    covariance: np.ndarray
    metadata: dict


@dataclass
class PoseStream:
    """A VO pose stream as arrays; :meth:`records` yields one :class:`PoseRecord` per frame.

    Attributes
    ----------
    stream : str
    times : ndarray (n,)
        Device (frame) time, s.
    host_time_ns : ndarray of int64 (n,)
        Host monotonic time of each frame, ns (from the frame times unless given).
    poses : ndarray (n, 3)
        Robot pose (x, y, theta) in the VO's map frame (robot pose at frame 0), m and rad.
    covariance : ndarray (n, 3, 3)
    metadata : dict
    """

    stream: str
    times: np.ndarray
    host_time_ns: np.ndarray
    poses: np.ndarray
    covariance: np.ndarray
    metadata: dict

    def records(self):
        for k in range(self.times.size):
            yield PoseRecord(self.stream, k, int(self.host_time_ns[k]), float(self.times[k]),
                             self.poses[k].copy(), self.covariance[k].copy(), dict(self.metadata))


@dataclass
class VOResult:
    """Everything one VO run produced (arrays per frame)."""

    times: np.ndarray
    n_features: np.ndarray
    n_matched: np.ndarray
    ratio: np.ndarray
    fit_ok: np.ndarray
    inc_cam: np.ndarray
    inc_raw: np.ndarray
    inc: np.ndarray
    cause: np.ndarray
    spans: list
    v_lat: np.ndarray
    v_long: np.ndarray
    pattern: np.ndarray
    cluster: np.ndarray
    poses_raw: np.ndarray
    poses: np.ndarray
    covariance: np.ndarray
    top_view: TopView
    config: VOConfig

    @property
    def failed(self) -> np.ndarray:
        return self.cause != ""

    def pose_stream(self, *, stream: str = "vo.pose", compensated: bool = True, host_time_ns=None) -> PoseStream:
        """The trajectory as a :class:`PoseStream`."""
        host = (np.round(self.times * 1e9).astype(np.int64) if host_time_ns is None
                else np.asarray(host_time_ns, np.int64))
        return PoseStream(stream, self.times.copy(), host, (self.poses if compensated else self.poses_raw).copy(),
                          self.covariance.copy(),
                          {"frame": "vo_map", "units": "m, m, rad", "compensated": bool(compensated),
                           "r_c_m": list(self.top_view.r_c), "mm_per_px": self.top_view.mm_per_px})


def run_vo(frames, times, top_view: TopView, config: VOConfig | None = None, *,
           start=(0.0, 0.0, 0.0)) -> VOResult:
    """Run the top-view VO with failure recognition and compensation over a sequence.

    Parameters
    ----------
    frames : iterable of ndarray
        Camera frames (grey or BGR) of the calibrated size.
    times : array_like (n,)
        Frame times, s, strictly increasing.
    top_view : TopView
    config : VOConfig, optional
    start : (x, y, theta)
        Robot pose at the first frame.

    Returns
    -------
    VOResult

    Example
    -------
    >>> res = run_vo(seq.frames, seq.times, tv)   # doctest: +SKIP
    >>> res.poses[-1]                              # doctest: +SKIP
    """
    cfg = VOConfig() if config is None else config
    times = np.asarray(times, float)
    if times.ndim != 1:
        raise ShapeError(f"times must be (n,), got {times.shape}")
    vo = VisualOdometry(top_view, cfg)
    meas = []
    for k, frame in enumerate(frames):
        if k >= times.size:
            raise ShapeError(f"more frames than times ({times.size})")
        meas.append(vo.process(frame, times[k]))
    if len(meas) != times.size:
        raise ShapeError(f"{len(meas)} frames but {times.size} times")
    if not meas:
        raise DataError("no frames to process")
    nf = np.array([m.n_features for m in meas])
    nm = np.array([m.n_matched for m in meas])
    ratio = np.array([m.ratio for m in meas])
    fit_ok = np.array([m.fit_ok for m in meas])
    inc_cam = np.array([m.inc_cam for m in meas])
    cov_cam = np.array([m.cov_cam for m in meas])
    r_c = np.asarray(top_view.r_c)
    inc_raw = camera_to_robot_motion(inc_cam, r_c)
    # covariance of the robot increment: Jacobian of camera_to_robot_motion w.r.t. (bx, by, th)
    jac = np.zeros((times.size, 3, 3))
    th = inc_cam[:, 2]
    jac[:, 0, 0] = jac[:, 1, 1] = jac[:, 2, 2] = 1.0
    jac[:, 0, 2] = np.sin(th) * r_c[0] + np.cos(th) * r_c[1]
    jac[:, 1, 2] = -np.cos(th) * r_c[0] + np.sin(th) * r_c[1]
    cov_raw = jac @ cov_cam @ np.transpose(jac, (0, 2, 1))
    dt = np.diff(times, prepend=times[0])
    cause, spans = recognize_failures(times, nf, ratio, min_features=cfg.min_features,
                                      min_match_ratio=cfg.min_match_ratio, merge_gap=cfg.merge_gap,
                                      fit_ok=fit_ok)
    failed = cause != ""
    # velocity of the top-view centre (the thesis's "camera centre") in the previous frame's axes
    c = top_view.centre
    ct, st = np.cos(th), np.sin(th)
    moved = np.stack([ct * c[0] - st * c[1] + inc_cam[:, 0], st * c[0] + ct * c[1] + inc_cam[:, 1]], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        vel = np.where(dt[:, None] > 0, (moved - c) / np.where(dt > 0, dt, 1.0)[:, None], 0.0)
    v_long, v_lat = vel[:, 0], vel[:, 1]
    pattern, cluster = cluster_motion(v_lat, v_long, failed, ft_threshold=cfg.ft_threshold)
    inc, vel_cov = compensate(inc_raw, dt, failed, cluster)
    q = cov_raw.copy()
    q[failed] = vel_cov[failed] * (dt[failed] ** 2)[:, None, None]
    q_raw = cov_raw.copy()
    q_raw[failed] += q[failed] + np.einsum("ni,nj->nij", inc[failed] - inc_raw[failed], inc[failed] - inc_raw[failed])
    poses_raw, _ = integrate_increments(inc_raw, start, q_raw)
    poses, cov = integrate_increments(inc, start, q)
    return VOResult(times, nf, nm, ratio, fit_ok, inc_cam, inc_raw, inc, cause, spans, v_lat, v_long,
                    pattern, cluster, poses_raw, poses, cov, top_view, cfg)
