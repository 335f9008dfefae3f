"""Alignment: every stream of a recording on the host clock, and the rig's state at any time.

:func:`align` -> :class:`Alignment`: the pulser clock fitted onto the host clock
(:func:`fusion.timebase.fit_clock`, lower envelope), the VO latency against the wheel odometry
by cross-correlating the shared motion (:func:`fusion.timebase.estimate_latency`), the base
pose fused from VO and wheel-odometry increments with an RTS smoother
(:func:`fusion.estimation.fuse_base_pose`), the roller depth filtered and cross-checked against
the drum (:func:`fusion.estimation.filter_depth`), the rotation-unit angle unwrapped.

:func:`sensor_poses` -> a :class:`fusion.timebase.RigState` (pose, depth and angle with their
variances) per host time, or a :class:`fusion.stages.Refusal` when the time falls outside a
stream, inside a gap, or while the sensor moved (what a clock offset between streams looks
like: the survey stops to measure). Stages 2 and 3 of :mod:`fusion.pipeline`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from acquisition.runfile import Recording, StreamData
from ultrasound.errors import DataError

from .stages import Refusal
from .timebase import ClockFit, LatencyEstimate, RigState, Track

__all__ = ["Alignment", "align", "sensor_poses", "STILL_SPEED", "STILL_YAW_RATE"]

#: The sensor must be still during an acquisition (the survey stops to measure): above these
#: speeds the acquisition is refused (m/s for the base and the cable, rad/s for the rotation).
STILL_SPEED = 0.005
STILL_YAW_RATE = 0.02



@dataclass
class Alignment:
    """Streams on the host clock: the pulser clock fit, latencies, pose / depth / angle tracks."""

    clock: ClockFit | None               # the pulser clock on the host clock (None without RF streams)
    vo_latency: LatencyEstimate | None   # of vo_pose against wheel_odometry (None: too little motion)
    base: Track                          # se2, with covariance (fused, smoothed)
    odometry: Track                      # se2, the wheel odometry (smooth: the stillness check)
    depth: Track                         # linear, with variance, m
    depth_rate: Track                    # linear, m/s
    yaw: Track                           # angle, rad
    yaw_var: float                       # rad^2
    drum_disagreement: bool
    times: dict                          # stage -> s


def _pose_track(sd: StreamData, name, latency=0.0, max_gap=0.5):
    from .timebase import Track
    pay = sd.payload()
    return Track(name, sd.t_host_ns - int(round(latency * 1e9)), pay[:, :3], kind="se2", max_gap=max_gap,
                 variance=pay[:, 3:12].reshape(-1, 3, 3))


def align(rec: Recording, *, max_gap: float = 0.5, max_lag: float = 0.5, yaw_std: float = 1e-3,
          cov_window: float = 1.0) -> Alignment:
    """Put every stream on the host clock and build the pose, depth and angle tracks.

    Parameters
    ----------
    rec : Recording
    max_gap : float
        Longest sample interval of a pose stream that may be interpolated across, s.
    max_lag : float
        Largest VO latency searched, s.
    yaw_std : float
        1-sigma of the rotation-unit angle, rad (encoder + mount play).
    cov_window : float
        Running-mean window of the step covariances of VO and odometry, s (see
        :func:`fusion.estimation.source_from_track`).

    Returns
    -------
    Alignment
    """
    from .estimation import filter_depth, fuse_base_pose, source_from_track
    from .timebase import Track, estimate_latency, fit_clock

    times = {}
    t0 = time.perf_counter()
    clock = None
    rf = [rec[n] for n in ("uvp_rf", "fmc") if n in rec and len(rec[n])]
    if rf:
        td = np.concatenate([s.t_device for s in rf])
        th = np.concatenate([s.t_host_ns for s in rf])
        if not np.all(np.isfinite(td)):
            raise DataError("the RF records lack device times: the pulser clock cannot be fitted")
        order = np.argsort(td)
        clock = fit_clock(td[order], th[order], method="lower")
    times["clock"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    odo = _pose_track(rec["wheel_odometry"], "wheel_odometry", max_gap=max_gap)
    vo_sd = rec["vo_pose"]
    vo_raw = vo_sd.payload()
    lat = None
    swing = float(np.ptp(odo.values[:, 0]))
    if swing > 0.05:
        t_o = odo.t_ns * 1e-9
        lat = estimate_latency(t_o, odo.values[:, 0], vo_sd.t_host_ns * 1e-9, vo_raw[:, 0], max_lag=max_lag,
                               resolution=5e-3, min_swing_a=0.05, min_swing_b=0.05)
    vo = _pose_track(vo_sd, "vo_pose", latency=0.0 if lat is None else lat.lag, max_gap=max_gap)
    times["latency"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    lo = max(odo.span_ns[0], vo.span_ns[0])
    hi = min(odo.span_ns[1], vo.span_ns[1])
    if hi <= lo:
        raise DataError("vo_pose and wheel_odometry do not overlap in time: their clocks disagree or a "
                        "stream is truncated")
    grid = odo.t_ns[(odo.t_ns >= lo) & (odo.t_ns <= hi)]
    # the grid must not cross a gap of either stream (those times stay unestimated and are refused)
    from .timebase import GapError
    ok = np.ones(grid.size, bool)
    for tr in (odo, vo):
        try:
            tr.at(grid)
        except GapError:
            for i, tq in enumerate(grid):
                try:
                    tr.at(tq)
                except GapError:
                    ok[i] = False
    grid = grid[ok]
    srcs = [source_from_track(tr, grid, cov_window=cov_window) for tr in (vo, odo)]
    est = fuse_base_pose(grid, srcs, start=tuple(vo.at(grid[0])))
    base = est.track("base_pose", max_gap=max_gap)
    times["base_pose"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    wd = rec["winch_depth"]
    wp = wd.payload()
    dep = filter_depth(wd.t_host_ns, wp[:, 0], drum=wp[:, 1])
    depth = Track("winch_depth", dep.t_ns, dep.depth, kind="linear", max_gap=max_gap, variance=dep.variance)
    rate = Track("winch_rate", dep.t_ns, dep.rate, kind="linear", max_gap=max_gap)
    sy = rec["sensor_yaw"]
    yaw = Track("sensor_yaw", sy.t_host_ns, sy.payload()[:, 0], kind="angle", max_gap=max_gap)
    times["depth_yaw"] = time.perf_counter() - t0
    return Alignment(clock, lat, base, odo, depth, rate, yaw, float(yaw_std) ** 2, dep.any_disagreement, times)


def sensor_poses(al: Alignment, t_ns, *, window: float = 0.05):
    """Pose, depth and angle (with variances) at each host time, or the reason it is refused.

    Returns a list with, per time, either a :class:`fusion.timebase.RigState` (``pose (3,),
    pose_cov (3, 3), depth, depth_var, angle, angle_var`` at that time) or a
    :class:`~fusion.stages.Refusal` (``acq`` None) saying why the time cannot be placed: outside
    a stream, inside a gap, or the sensor moving (streams whose clocks disagree).
    """
    from .timebase import GapError, OutOfSpanError
    out = []
    dt = int(window * 1e9)
    for t in np.asarray(t_ns, np.int64).ravel():
        try:
            pose = al.base.at(t)
            cov = al.base.variance_at(t)
            d = float(al.depth.at(t))
            dv = float(al.depth.variance_at(t))
            a = float(al.yaw.at(t))
            v_base = np.linalg.norm(al.odometry.at(t + dt)[:2] - al.odometry.at(t - dt)[:2]) / (2 * window)
            v_cable = abs(float(al.depth_rate.at(t)))
            w = abs(float(al.yaw.at(t + dt)) - float(al.yaw.at(t - dt))) / (2 * window)
        except (OutOfSpanError, GapError) as exc:
            out.append(Refusal(None, f"cannot be placed: {exc}"))
            continue
        if v_base > STILL_SPEED or v_cable > STILL_SPEED or w > STILL_YAW_RATE:
            out.append(Refusal(None, f"the sensor moved during the acquisition (base {v_base * 1e3:.1f} mm/s, "
                               f"cable {v_cable * 1e3:.1f} mm/s, yaw {w:.3f} rad/s; the survey stops to measure, "
                               "so the streams' clocks disagree): refused"))
            continue
        out.append(RigState(t_ns=t, pose=pose, pose_cov=cov, depth=d, depth_var=dv, angle=a, angle_var=al.yaw_var))
    return out
