"""Top-view VO on synthetic grating-floor drives: accuracy, failure recognition, compensation, GR."""

import numpy as np
import pytest

from robots.vision.grating import Cell, build_mosaic, cells_traversed, detect_cells, grating_rate
from robots.vision.render import CameraRig
from robots.vision.simulate import calibrate_rig, demo_scenario, evaluate
from robots.vision.vo import (VOConfig, cluster_motion, compensate, motion_flag, recognize_failures, run_vo)
from ultrasound.errors import DataError, ParameterError, ShapeError


@pytest.fixture(scope="module")
def top_view():
    tv, rms = calibrate_rig(CameraRig())
    assert rms < 0.3
    return tv


@pytest.fixture(scope="module")
def clean_drive(top_view):
    """1500 mm over the grating in three legs with +20 / -20 deg turns, no injected failure."""
    seq, _ = demo_scenario(turns=True, bridge=False, fast=False)
    res, summary = evaluate(seq, top_view)
    return seq, res, summary


@pytest.fixture(scope="module")
def failure_drive(top_view):
    """1500 mm straight with a fast (dropped-frame) stretch and a plain wooden bridge."""
    seq, injected = demo_scenario()
    res, summary = evaluate(seq, top_view)
    return seq, injected, res, summary


def test_end_point_error_within_40_mm_per_axis(clean_drive):
    seq, res, summary = clean_drive
    err = res.poses[-1] - (seq.poses[-1] - seq.poses[0])
    assert abs(err[0]) <= 0.040 and abs(err[1]) <= 0.040
    assert abs(np.rad2deg(err[2])) < 1.0
    assert summary["failures"] == []
    # the whole path, not only its end, stays close to the truth
    assert np.max(np.linalg.norm(res.poses[:, :2] - seq.poses[:, :2], axis=1)) <= 0.040
    assert np.all(res.n_features >= 250)


def test_motion_patterns_follow_the_drive(clean_drive):
    seq, res, _ = clean_drive
    kinds = np.array([seq.trajectory.motion(t) for t in seq.times])
    turn = kinds == "turn"
    fwd = kinds == "forward"
    assert np.mean(res.pattern[turn] == "rotation") > 0.8
    assert np.mean(res.pattern[fwd][5:] == "translation") > 0.9
    # the lateral velocity of the view centre in a pure rotation is omega x R (Eq. 3.9)
    r = np.hypot(*(res.top_view.centre + res.top_view.r_c))
    assert np.median(np.abs(res.v_lat[turn])) == pytest.approx(np.deg2rad(30) * r, rel=0.1)


def test_failures_recognised_with_cause_and_time_span(failure_drive):
    seq, injected, res, _ = failure_drive
    causes = [s.cause for s in res.spans]
    assert causes == ["low_overlap", "lack_of_features"]
    fast, lack = res.spans
    # low overlap: exactly the frames delivered after dropped frames
    gap = np.flatnonzero(seq.dropped > 0)
    assert fast.t_start == pytest.approx(seq.times[gap[0]])
    assert fast.t_end == pytest.approx(seq.times[gap[-1]])
    # lack of features: covers the time the 300 mm window is wholly on the bridge and no
    # more than the time any of it is
    x0, x1 = injected["bridge"]
    near, far = 0.36, 0.66
    speed = seq.trajectory.speed
    assert lack.t_start <= (x0 - near) / speed and lack.t_end >= (x1 - far) / speed
    assert lack.t_start >= (x0 - far) / speed and lack.t_end <= (x1 - near) / speed


def test_compensation_reduces_end_point_error(failure_drive):
    seq, _, res, summary = failure_drive
    raw = summary["end_point_error_uncompensated"]
    comp = summary["end_point_error_compensated"]
    assert abs(raw["x_m"]) > 0.3          # the failures lose a lot of distance ...
    assert abs(comp["x_m"]) <= 0.040 and abs(comp["y_m"]) <= 0.040   # ... compensation gets it back
    assert np.allclose(seq.poses[-1, :2], [1.5, 0.0])


def test_compensation_raises_grating_rate(failure_drive):
    _, _, _, summary = failure_drive
    low = summary["failures"][0]
    assert low["cause"] == "low_overlap"
    assert low["gr_compensated"] >= low["gr_uncompensated"] + 0.15
    assert low["gr_compensated"] >= 0.8
    assert low["gr_compensated"] >= low["gr_truth"] - 0.05
    lack = summary["failures"][1]
    assert lack["cause"] == "lack_of_features"
    assert lack["gr_compensated"] >= lack["gr_uncompensated"]


def test_mosaic_from_truth_has_regular_cells(clean_drive, top_view):
    seq, _, _ = clean_drive
    idx = np.arange(0, 70)
    m = build_mosaic(seq.frames, seq.poses, top_view, step=3, frame_indices=idx)
    cells = detect_cells(m)
    regular = [c for c in cells if c.regular]
    assert grating_rate(cells) > 0.8
    # regular openings measure 94 mm x 24 mm and sit on the 100 mm x 30 mm lattice
    sizes = np.array([c.size for c in regular])
    assert np.allclose(np.median(sizes, axis=0), [0.024, 0.094], atol=0.004)
    cx = np.array([c.centre[0] for c in regular])
    frac = np.mod(cx - 0.006 - 0.047, 0.100)
    assert np.all(np.minimum(frac, 0.1 - frac) < 0.008)
    assert cells_traversed(cells, seq.poses[idx]) > 0


def test_pose_stream_records(failure_drive):
    _, _, res, _ = failure_drive
    stream = res.pose_stream()
    recs = list(stream.records())
    assert len(recs) == res.times.size
    r = recs[-1]
    assert r.stream == "vo.pose" and r.seq == res.times.size - 1
    assert r.payload.shape == (3,) and r.covariance.shape == (3, 3)
    assert r.host_time_ns == int(round(res.times[-1] * 1e9))
    assert np.all(np.linalg.eigvalsh(r.covariance) >= -1e-15)
    # the position uncertainty grows along the drive, fastest over the failed stretches
    tr = np.trace(res.covariance[:, :2, :2], axis1=1, axis2=2)
    assert tr[-1] > tr[1] > 0
    growth = np.diff(tr, prepend=0.0)
    fast = res.spans[0]
    assert np.all(growth[fast.first:fast.last + 1] > 10 * np.max(growth[1:fast.first]))


def test_motion_flag_thesis_examples():
    ft, kind = motion_flag([0.03, 16.09], [20.15, -0.13])   # Fig. 3.9: (v_x, v_y)
    assert ft[0] == pytest.approx(1 - 0.03 / 20.15) and kind[0] == "translation"
    assert ft[1] == pytest.approx(1 - 0.13 / 16.09) and kind[1] == "rotation"
    ft, _ = motion_flag([1.0], [1.0])
    assert ft[0] == 0.0


def test_clustering_and_cluster_average_compensation():
    v_long = np.array([0.2, 0.2, 0.21, 5.0, 0.19, 0.0, 0.01, 0.0])
    v_lat = np.array([0.0, 0.0, 0.0, 3.0, 0.0, 0.3, 0.3, 0.31])
    failed = np.array([0, 0, 0, 1, 0, 0, 0, 0], bool)
    pat, cl = cluster_motion(v_lat, v_long, failed)
    assert list(pat) == ["translation"] * 5 + ["rotation"] * 3
    assert list(cl) == [0, 0, 0, 0, 0, 1, 1, 1]
    inc = np.stack([v_long, v_lat, np.zeros(8)], 1) * 0.1
    dt = np.full(8, 0.1)
    dt[3] = 0.3
    out, cov = compensate(inc, dt, failed, cl)
    assert out[3] == pytest.approx([np.mean([0.2, 0.2, 0.21, 0.19]) * 0.3, 0.0, 0.0])
    assert np.array_equal(out[~failed], inc[~failed])


def test_recognize_failures_merges_and_labels():
    f = np.array([900, 900, 100, 900, 120, 900, 900, 900, 900, 900])
    r = np.array([1, .6, .5, .5, .6, .5, .6, .1, .6, .6])
    cause, spans = recognize_failures(np.arange(10) * 0.1, f, r, merge_gap=1)
    assert [(s.cause, s.first, s.last) for s in spans] == [("lack_of_features", 2, 5), ("low_overlap", 7, 7)]
    assert spans[0].t_start == pytest.approx(0.2) and spans[0].t_end == pytest.approx(0.5)
    with pytest.raises(ShapeError):
        recognize_failures([0, 1], [1], [1, 1])


def test_bad_inputs(top_view):
    with pytest.raises(ParameterError):
        VOConfig(min_features=5000)
    with pytest.raises(ParameterError):
        VOConfig(min_match_ratio=1.5)
    frame = np.zeros((720, 1280), np.uint8)
    with pytest.raises(DataError, match="later"):
        run_vo([frame, frame], [0.0, 0.0], top_view)
    with pytest.raises(ShapeError):
        run_vo([frame, frame], [0.0], top_view)
    with pytest.raises(DataError):
        grating_rate([])
    assert grating_rate([Cell(np.zeros(2), (0.024, 0.094), 0.002, True)] * 3
                        + [Cell(np.zeros(2), (0.01, 0.05), 0.001, False)]) == 0.75
