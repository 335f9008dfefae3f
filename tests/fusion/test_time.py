"""Time alignment: clock fits, latency by cross-correlation, interpolation that refuses to guess."""

import numpy as np
import pytest

from acquisition.records import Record
from fusion.timebase import (ClockFit, GapError, MissingStreamError, OutOfSpanError, Timebase, Track,
                             estimate_latency, fit_clock, se2_interpolate)
from ultrasound.errors import DataError, ParameterError, RhinousError, ShapeError

S = 1_000_000_000


# ------------------------------------------------------------------ clock fit
@pytest.mark.parametrize("method", ["lower", "robust"])
def test_clock_fit_recovers_offset_and_drift_under_delays(method):
    rng = np.random.default_rng(1)
    td = np.sort(rng.uniform(0, 60, 600))                    # device s
    offset, drift = 1234.567891, 35e-6
    delay = rng.exponential(0.0005, td.size)                 # transport delay >= 0
    late = rng.random(td.size) < 0.05
    delay[late] += rng.uniform(0.01, 0.2, late.sum())        # 5 % late deliveries
    th = np.round((offset + (1 + drift) * td + delay) * 1e9).astype(np.int64)
    f = fit_clock(td, th, method=method)
    assert abs(f.drift - drift) < 2e-6
    # the lower envelope is the zero-delay map; the robust line sits at the typical delay
    ref = offset if method == "lower" else offset + np.median(delay)
    assert abs(f.offset - ref) < (2e-5 if method == "lower" else 2e-4)
    assert f.n_outliers >= late.sum() // 2
    mapped = f.to_host_ns(td)
    # lower envelope: no sample arrives before its mapped time (within ns rounding)
    if method == "lower":
        assert np.all(th - mapped >= -2)


def test_clock_fit_refuses_bad_input():
    with pytest.raises(ShapeError, match=">= 3"):
        fit_clock([0.0, 1.0], [0, 1])
    with pytest.raises(ShapeError, match="must match"):
        fit_clock([0.0, 1.0, 2.0], [0, 1])
    with pytest.raises(DataError, match="does not advance"):
        fit_clock([1.0, 1.0, 1.0], [0, 1, 2])
    with pytest.raises(DataError, match="NaN"):
        fit_clock([0.0, np.nan, 2.0], [0, 1, 2])
    with pytest.raises(ParameterError, match="method"):
        fit_clock([0.0, 1.0, 2.0], [0, 1, 2], method="median")


def test_constant_offset_clocks_align_after_fit():
    """Two devices with clocks that disagree by a constant: after the fit both map to host time."""
    td = np.arange(0, 10, 0.01)
    host = 500.0 + td
    fa = fit_clock(td + 3.0, np.round(host * 1e9).astype(np.int64))           # device A ahead by 3 s
    fb = fit_clock(td - 7.25, np.round(host * 1e9).astype(np.int64))          # device B behind
    assert np.max(np.abs(fa.to_host(td + 3.0) - fb.to_host(td - 7.25))) < 1e-6
    assert isinstance(fa, ClockFit)


# ------------------------------------------------------------------ latency
def _yaw_motion(t):
    return 0.6 * np.sin(2 * np.pi * 0.4 * t) + 0.25 * np.sin(2 * np.pi * 0.93 * t + 1.0)


@pytest.mark.parametrize("true_lag", [0.0734, -0.0418, 0.2503])
def test_latency_subsample_accuracy(true_lag):
    rng = np.random.default_rng(2)
    ta = np.arange(0, 30, 1 / 30)                          # VO yaw at 30 Hz
    tb = np.arange(0.003, 30, 1 / 100)                     # rotation-unit angle at 100 Hz, delayed
    xa = _yaw_motion(ta) + rng.normal(0, 0.005, ta.size)
    xb = 3.0 * _yaw_motion(tb - true_lag) + 0.4            # other scale and offset: correlation ignores them
    est = estimate_latency(ta, xa, tb, xb, max_lag=0.5, resolution=0.01)
    assert abs(est.lag - true_lag) < 1e-3                  # a tenth of the 10 ms grid
    assert est.correlation > 0.99


def test_latency_refuses_flat_short_or_unshared_motion():
    t = np.arange(0, 30, 0.01)
    with pytest.raises(DataError, match="swings"):
        estimate_latency(t, np.sin(t), t, np.full_like(t, 2.0))
    with pytest.raises(DataError, match="below the minimum"):
        estimate_latency(t, 0.001 * np.sin(t), t, np.sin(t), min_swing_a=0.01)
    ts = np.arange(0, 1.5, 0.01)
    with pytest.raises(DataError, match="overlap"):
        estimate_latency(ts, np.sin(ts), ts, np.sin(ts))
    # a lag bigger than the window: the peak sits on the edge and is refused
    ramp_a = np.sin(0.5 * t)
    with pytest.raises(DataError, match="edge"):
        estimate_latency(t, ramp_a, t, np.sin(0.5 * (t - 1.5)), max_lag=0.2)
    with pytest.raises(ParameterError, match="resolution"):
        estimate_latency(t, np.sin(t), t, np.sin(t), max_lag=0.01, resolution=0.1)


# ------------------------------------------------------------------ interpolation
def test_se2_interpolation_follows_constant_curvature_arcs():
    # truth: driving a circle of radius 0.5 m at constant speed; samples every 0.5 s
    R, w = 0.5, 0.8
    tt = np.arange(0, 10.01, 0.5)
    truth = lambda t: np.stack([R * np.sin(w * t), R * (1 - np.cos(w * t)), w * t], axis=-1)  # noqa: E731
    poses = truth(tt)
    poses[:, 2] = np.angle(np.exp(1j * poses[:, 2]))        # wrapped as a sensor would report it
    tr = Track("vo.pose", np.round(tt * S).astype(np.int64), poses, kind="se2", max_gap=1.0)
    tq = np.linspace(0, 10, 401)
    got = tr.at(np.round(tq * S).astype(np.int64))
    assert np.max(np.abs(got - truth(tq))) < 1e-9          # SE(2) geodesics are exact arcs
    # a linear x-y interpolation would cut the chords: the sagitta is several mm here
    lin = np.column_stack([np.interp(tq, tt, poses[:, 0]), np.interp(tq, tt, poses[:, 1])])
    assert np.max(np.hypot(*(lin - truth(tq)[:, :2]).T)) > 1e-3


def test_se2_interpolate_endpoints():
    p0, p1 = np.array([0.3, -0.2, 3.0]), np.array([0.5, 0.1, 3.4])
    assert np.allclose(se2_interpolate(p0, p1, 0.0), p0)
    assert np.allclose(se2_interpolate(p0, p1, 1.0), p1)


def test_angle_track_unwraps_through_pi():
    t = np.arange(5) * S
    ang = np.array([3.0, 3.1, -3.1, -3.0, -2.9])           # wrapped: crossing +pi
    tr = Track("sensor_yaw", t, ang, kind="angle")
    v = tr.at(int(2.5 * S))
    assert abs(v - (-3.05 + 2 * np.pi)) < 1e-12            # midway, on the unwrapped branch


def test_gap_and_span_are_refused_not_extrapolated():
    t = np.array([0, 1, 2, 5, 6]) * S                      # a 3 s gap between 2 s and 5 s
    tr = Track("winch_depth", t, np.arange(5.0), kind="linear", max_gap=1.5)
    assert float(tr.at(int(1.5 * S))) == pytest.approx(1.5)
    assert float(tr.at(2 * S)) == pytest.approx(2.0)       # the gap's end points are real samples
    with pytest.raises(GapError, match="3.000 s gap.*winch_depth.*max_gap = 1.5"):
        tr.at(np.array([int(1.0 * S), int(3.0 * S)]))
    with pytest.raises(OutOfSpanError, match="outside stream 'winch_depth'"):
        tr.at(int(6.1 * S))
    with pytest.raises(OutOfSpanError, match="never extrapolated"):
        tr.at(-1)
    assert issubclass(GapError, RhinousError) and issubclass(OutOfSpanError, ValueError)


def test_track_validation():
    with pytest.raises(DataError, match="strictly increasing"):
        Track("x", np.array([0, 2, 1]), np.zeros(3))
    with pytest.raises(ShapeError, match=r"\(n, 3\)"):
        Track("vo.pose", np.array([0, 1]), np.zeros((2, 2)), kind="se2")
    with pytest.raises(ParameterError, match="kind"):
        Track("x", np.array([0, 1]), np.zeros(2), kind="cubic")
    with pytest.raises(DataError, match="NaN"):
        Track("x", np.array([0, 1]), np.array([0.0, np.nan]))


def test_track_from_records_with_latency_and_clock():
    recs = [Record("winch_depth", k, 10 * S + k * S // 10, 100.0 + k * 0.1, np.array([0.01 * k, 0.011 * k]), {})
            for k in range(20)]
    tr = Track.from_records(recs, "linear", columns=0, latency=0.05)
    assert tr.t_ns[0] == 10 * S - 50_000_000
    assert float(tr.at(tr.t_ns[3])) == pytest.approx(0.03)
    clock = fit_clock([r.t_device for r in recs], [r.t_host_ns for r in recs])
    tr2 = Track.from_records(recs, "linear", columns=0, clock=clock)
    assert np.all(np.abs(tr2.t_ns - np.array([r.t_host_ns for r in recs])) < 1000)
    odo = [Record("wheel_odometry", k, k * S, None, np.concatenate([[0.1 * k, 0.0, 0.0], np.eye(3).ravel() * k]), {})
           for k in range(5)]
    tro = Track.from_records(odo, "se2", columns=slice(0, 3), variance_columns=slice(3, 12))
    assert np.allclose(tro.variance_at(int(2.5 * S)), 2.5 * np.eye(3))
    with pytest.raises(ShapeError, match="9 columns"):
        Track.from_records(odo, "se2", columns=slice(0, 3), variance_columns=slice(3, 6))
    with pytest.raises(DataError, match="several streams"):
        Track.from_records(recs + [Record("sensor_yaw", 0, 0, None, np.zeros(2), {})])


def test_timebase_names_missing_streams():
    t = np.arange(3) * S
    tb = Timebase([Track("winch_depth", t, np.zeros(3)), Track("sensor_yaw", t + S, np.zeros(3), kind="angle")])
    with pytest.raises(MissingStreamError, match="'vo.pose', 'wheel_odometry' are missing"):
        tb.require("winch_depth", "vo.pose", "wheel_odometry")
    with pytest.raises(MissingStreamError, match="'vo.pose' is missing.*present: sensor_yaw, winch_depth"):
        tb["vo.pose"]
    assert tb.common_span_ns() == (S, 2 * S)
    with pytest.raises(DataError, match="added twice"):
        tb.add(Track("winch_depth", t, np.zeros(3)))


def test_shifted_track_undoes_a_latency():
    """A stream stamped 80 ms late, corrected by its estimated latency, lands on the truth."""
    t = np.arange(0, 20, 0.01)
    truth = _yaw_motion(t)
    late = Track("sensor_yaw", np.round((t + 0.08) * S).astype(np.int64), truth, kind="angle")
    est = estimate_latency(t, truth, late.t_ns * 1e-9, late.values, max_lag=0.3, resolution=0.005)
    fixed = late.shifted(est.lag)
    tq = np.round(np.arange(1, 19, 0.37) * S).astype(np.int64)
    assert np.max(np.abs(fixed.at(tq) - _yaw_motion(tq * 1e-9))) < 2e-3


def test_tracks_from_a_recording_refuse_its_gaps_and_align_offset_clocks(tmp_path):
    """Through the real recorder and run file: the recorded gap is refused, and a stream whose
    device clock runs 3.5 s ahead lands on the host time line after the clock fit."""
    from acquisition.recorder import Recorder
    from acquisition.runfile import open_run

    host0 = 50 * S
    with Recorder(tmp_path / "run") as rec:
        rec.add_stream("winch_depth", dtype="f8", shape=(2,), units="m")
        rec.add_stream("sensor_yaw", dtype="f8", shape=(2,), units="rad")
        for k in range(200):
            th = host0 + k * 10_000_000
            if 80 <= k < 120:
                continue                                           # the winch link dropped 0.4 s
            rec.append(Record("winch_depth", k, th, None, np.array([0.001 * k, 0.001 * k]), {}))
        rec.add_gap("winch_depth", host0 + 79 * 10_000_000, host0 + 120 * 10_000_000, "link lost")
        for k in range(200):
            th = host0 + k * 10_000_000 + 2_000_000                # 2 ms transport delay
            rec.append(Record("sensor_yaw", k, th, 3.5 + 50.0 + k * 0.01, np.array([0.01 * k, 0.01 * k]), {}))
    run = open_run(tmp_path / "run" / "run.h5")
    try:
        depth = Track.from_view(run["winch_depth"], "linear", columns=0, max_gap=1.0)
        assert float(depth.at(host0 + 505_000_000)) == pytest.approx(0.0505)
        with pytest.raises(GapError, match="recorded gap.*winch_depth"):
            depth.at(host0 + 1_000_000_000)                        # max_gap alone would allow it
        view = run["sensor_yaw"]
        clock = fit_clock(view.read("t_device"), view.read("t_host_ns"))
        yaw = Track.from_view(view, "angle", columns=0, clock=clock)
        # a constant transport delay is indistinguishable from a clock offset (it stays in the
        # offset; estimate_latency against a shared motion is what removes it)
        assert clock.offset == pytest.approx(-3.5 + 0.002, abs=1e-6) and abs(clock.drift) < 1e-9
        assert np.all(np.abs(yaw.t_ns - (host0 + np.arange(200) * 10_000_000 + 2_000_000)) < 1_000)
        assert float(yaw.at(host0 + 1_007_000_000)) == pytest.approx(1.005, abs=1e-6)
    finally:
        run.close()


def test_latency_of_the_winch_depth_against_the_floor_echo_range():
    """The range to the floor echo falls as the depth rises: pass -range (the sign matters)."""
    rng = np.random.default_rng(3)
    t_echo = np.arange(0, 40, 0.05)                            # one range per 20 Hz ultrasound frame
    t_winch = np.arange(0, 40, 0.01)                           # winch_depth at 100 Hz, stamped 35 ms late
    depth = lambda t: 1.0 + 0.05 * np.sin(2 * np.pi * t / 6.0) + 0.02 * np.sin(2 * np.pi * t / 2.3)  # noqa: E731
    rng_to_floor = 3.8 - depth(t_echo) + rng.normal(0, 2e-4, t_echo.size)
    est = estimate_latency(t_echo, -rng_to_floor, t_winch + 0.035, depth(t_winch), max_lag=0.5,
                           resolution=0.005, min_swing_a=0.008, min_swing_b=0.008)
    assert abs(est.lag - 0.035) < 1e-3
    # the wrong polarity puts the best (least negative) correlation on the window's edge: refused
    with pytest.raises(DataError, match="edge"):
        estimate_latency(t_echo, rng_to_floor, t_winch + 0.035, depth(t_winch), max_lag=0.5, resolution=0.005)
