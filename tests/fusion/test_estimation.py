"""Estimation against simulated truth: fused + smoothed pose and depth beat the raw streams, and the
stated covariances are consistent (NEES)."""

import numpy as np
import pytest
from scipy import stats

from fusion.estimation import (IncrementSource, body_increments, dead_reckon, filter_depth, fuse_base_pose,
                               increment_covariances, source_from_track)
from fusion.timebase import Track
from robots.base import BaseConfig, DiffDriveOdometry
from ultrasound.errors import DataError, ParameterError, ShapeError

DT = 0.1
N = 301
T_NS = np.arange(N, dtype=np.int64) * 100_000_000


def _truth(rng):
    """A smooth drive on the grating: forward speed and yaw rate as random slow sinusoids."""
    t = np.arange(N) * DT
    fine = np.linspace(0, t[-1], (N - 1) * 20 + 1)
    ph = rng.uniform(0, 2 * np.pi, 4)
    v = 0.12 + 0.06 * np.sin(2 * np.pi * fine / 17 + ph[0]) + 0.02 * np.sin(2 * np.pi * fine / 5 + ph[1])
    w = 0.25 * np.sin(2 * np.pi * fine / 13 + ph[2]) + 0.1 * np.sin(2 * np.pi * fine / 4 + ph[3])
    h = fine[1] - fine[0]
    th = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * h)])
    x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] * np.cos(th[1:]) + v[:-1] * np.cos(th[:-1])) * h)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] * np.sin(th[1:]) + v[:-1] * np.sin(th[:-1])) * h)])
    return np.column_stack([x, y, th])[::20]


C_VO = np.array([[4e-6, 1e-6, 0.0], [1e-6, 2e-6, 0.0], [0.0, 0.0, 2.5e-5]])    # 2 mm, 1.4 mm, 0.29 deg
C_ODO = np.diag([9e-6, 1e-6, 4e-6])                                              # 3 mm, 1 mm, 0.11 deg


def _sources(rng, truth):
    inc = body_increments(truth)
    m = inc.shape[0]
    vo = inc + rng.multivariate_normal(np.zeros(3), C_VO, m)
    odo = inc + rng.multivariate_normal(np.zeros(3), C_ODO, m)
    return (IncrementSource("vo.pose", vo, np.tile(C_VO, (m, 1, 1))),
            IncrementSource("wheel_odometry", odo, np.tile(C_ODO, (m, 1, 1))))


@pytest.fixture(scope="module")
def monte_carlo():
    rng = np.random.default_rng(11)
    runs = []
    for _ in range(24):
        truth = _truth(rng)
        vo, odo = _sources(rng, truth)
        est = fuse_base_pose(T_NS, [vo, odo])
        runs.append((truth, vo, odo, est))
    return runs


def _nees(err, cov):
    return np.einsum("ni,nij,nj->n", err, np.linalg.inv(cov), err)


def test_fused_smoothed_pose_beats_raw_streams(monte_carlo):
    e_vo, e_odo, e_filt, e_smooth = [], [], [], []
    for truth, vo, odo, est in monte_carlo:
        pos = lambda p: np.hypot(*(p[:, :2] - truth[:, :2]).T)    # noqa: E731
        e_vo.append(pos(dead_reckon(vo.increments)))
        e_odo.append(pos(dead_reckon(odo.increments)))
        e_filt.append(pos(est.filtered_pose))
        e_smooth.append(pos(est.pose))
    rms = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in
           (("vo", e_vo), ("odo", e_odo), ("filt", e_filt), ("smooth", e_smooth))}
    assert rms["smooth"] < 0.8 * min(rms["vo"], rms["odo"]), rms
    # increments alone carry no absolute information: smoothing cannot move the estimate much
    assert abs(rms["smooth"] - rms["filt"]) < 0.05 * rms["filt"], rms


def test_smoother_carries_an_end_fix_back(monte_carlo):
    """With an absolute fix at the end (the robot back on a known marker), the RTS smoother
    corrects the whole trajectory; the causal filter only the end."""
    e_f, e_s = [], []
    rng = np.random.default_rng(12)
    for truth, vo, odo, _ in monte_carlo[:8]:
        cf = np.diag([1e-6, 1e-6, 1e-5])
        fix = (T_NS[-1], truth[-1] + rng.multivariate_normal(np.zeros(3), cf), cf)
        est = fuse_base_pose(T_NS, [vo, odo], fixes=[fix])
        e_f.append(np.hypot(*(est.filtered_pose[:, :2] - truth[:, :2]).T))
        e_s.append(np.hypot(*(est.pose[:, :2] - truth[:, :2]).T))
        assert est.nis["fixes"][-1] < 20
        err = est.pose[1:] - truth[1:]
        assert np.mean(_nees(err, est.cov[1:])) < 6
    rf, rs = np.sqrt(np.mean(np.square(e_f))), np.sqrt(np.mean(np.square(e_s)))
    assert rs < 0.6 * rf, (rf, rs)


def test_pose_covariance_is_consistent_nees(monte_carlo):
    """Average NEES over 24 runs x 300 steps inside the chi-square(3) 99 % band of its mean."""
    for which in ("filtered", "smoothed"):
        vals = []
        for truth, _, _, est in monte_carlo:
            p, c = (est.filtered_pose, est.filtered_cov) if which == "filtered" else (est.pose, est.cov)
            err = p[1:] - truth[1:]
            vals.append(_nees(err, c[1:]))
        vals = np.array(vals)                                  # (runs, steps)
        r = vals.shape[0]
        # per-step average over runs: chi2(3 r) / r; 99 % band, allow a few % of steps outside
        lo, hi = stats.chi2.ppf([0.005, 0.995], 3 * r) / r
        per_step = vals.mean(axis=0)
        inside = np.mean((per_step > lo) & (per_step < hi))
        assert inside > 0.9, (which, inside, per_step.mean())
        assert 2.4 < per_step.mean() < 3.6, (which, per_step.mean())


def test_nis_of_agreeing_sources_is_chi2_3(monte_carlo):
    nis = np.concatenate([est.nis["wheel_odometry"] for *_, est in monte_carlo])
    assert 2.7 < np.nanmean(nis) < 3.3


def test_single_source_with_a_weak_prior_is_dead_reckoning():
    rng = np.random.default_rng(5)
    truth = _truth(rng)
    vo, _ = _sources(rng, truth)
    est = fuse_base_pose(T_NS, [vo], accel_std=1e3, yaw_accel_std=1e3, max_speed=1e3, max_yaw_rate=1e3,
                         smooth=False)
    assert np.allclose(est.pose, dead_reckon(vo.increments), atol=2e-6)


def test_gate_rejects_a_vo_jump_and_names_it():
    rng = np.random.default_rng(6)
    truth = _truth(rng)
    vo, odo = _sources(rng, truth)
    bad = vo.increments.copy()
    bad[150] += [0.08, -0.05, 0.3]                             # a VO tracking failure
    vo_bad = IncrementSource("vo.pose", bad, vo.covariances)
    est = fuse_base_pose(T_NS, [vo_bad, odo], gate=16.27)
    assert est.rejected["vo.pose"][150] and est.nis["vo.pose"][150] > 100
    assert np.count_nonzero(est.rejected["vo.pose"]) <= 3
    # a rejected update is a skipped one: the same estimate as without that VO step
    valid = np.ones(N - 1, bool)
    valid[est.rejected["vo.pose"]] = False
    ref = fuse_base_pose(T_NS, [IncrementSource("vo.pose", bad, vo.covariances, valid), odo])
    assert np.allclose(est.pose, ref.pose, atol=1e-12)
    err = np.hypot(*(est.pose[-1, :2] - truth[-1, :2]))
    est_open = fuse_base_pose(T_NS, [vo_bad, odo])
    assert np.hypot(*(est_open.pose[-1, :2] - truth[-1, :2])) > err + 0.02


def test_invalid_steps_are_skipped():
    rng = np.random.default_rng(7)
    truth = _truth(rng)
    vo, odo = _sources(rng, truth)
    valid = np.ones(N - 1, bool)
    valid[100:130] = False                                     # VO lost for 3 s: odometry bridges it
    vo_gap = IncrementSource("vo.pose", vo.increments, vo.covariances, valid)
    est = fuse_base_pose(T_NS, [vo_gap, odo])
    assert np.all(np.isnan(est.nis["vo.pose"][100:130]))
    e = est.pose[-1, :2] - truth[-1, :2]
    assert e @ np.linalg.solve(est.cov[-1, :2, :2], e) < stats.chi2.ppf(0.999, 2)
    # the covariance grows faster where only odometry is fused
    tr = np.trace(est.filtered_cov[:, :2, :2], axis1=1, axis2=2)
    assert (tr[130] - tr[100]) > (tr[100] - tr[70])


def test_increment_covariances_recover_the_odometry_model():
    """Wheel odometry (robots.base) propagates k|ds| per side; the increments' covariance recovered
    from its cumulative covariance equals the one-step model computed independently."""
    cfg = BaseConfig()
    odo = DiffDriveOdometry(cfg)
    rng = np.random.default_rng(8)
    dl = rng.uniform(0.005, 0.02, 60)
    dr = dl + rng.uniform(-0.004, 0.004, 60)
    poses, covs = [odo.pose.copy()], [odo.cov.copy()]
    for a, b in zip(dl, dr):
        odo.step(a, b)
        poses.append(odo.pose.copy())
        covs.append(odo.cov.copy())
    poses, covs = np.array(poses), np.array(covs)
    q = increment_covariances(poses, covs)
    b = cfg.track_width
    for k in (0, 17, 59):
        ds, dth = (dl[k] + dr[k]) / 2, (dr[k] - dl[k]) / b
        c, s = np.cos(dth / 2), np.sin(dth / 2)                 # midpoint heading in the body frame
        fu = np.array([[c / 2 - ds * s / (2 * b), c / 2 + ds * s / (2 * b)],
                       [s / 2 + ds * c / (2 * b), s / 2 - ds * c / (2 * b)], [1 / b, -1 / b]])
        ref = fu @ np.diag([cfg.k_right * dr[k], cfg.k_left * dl[k]]) @ fu.T
        assert np.allclose(q[k], ref, rtol=0.02, atol=1e-3 * np.abs(ref).max())
    tr = Track("wheel_odometry", np.arange(61, dtype=np.int64) * 50_000_000, poses, kind="se2", variance=covs)
    src = source_from_track(tr, tr.t_ns)
    assert np.allclose(src.increments, body_increments(poses))


def test_pose_inputs_are_checked():
    inc = np.zeros((3, 3))
    cov = np.tile(np.eye(3) * 1e-6, (3, 1, 1))
    with pytest.raises(ShapeError, match="needs 4"):
        fuse_base_pose(np.arange(5) * 10**8, [IncrementSource("vo.pose", inc, cov)])
    with pytest.raises(ParameterError, match="at least one"):
        fuse_base_pose(np.arange(4) * 10**8, [])
    with pytest.raises(DataError, match="positive definite"):
        IncrementSource("vo.pose", inc, np.zeros((3, 3, 3)))
    with pytest.raises(DataError, match="strictly increasing"):
        fuse_base_pose(np.array([0, 2, 1, 3]) * 10**8, [IncrementSource("vo.pose", inc, cov)])
    with pytest.raises(DataError, match="not a grid time"):
        fuse_base_pose(np.arange(4) * 10**8, [IncrementSource("vo.pose", inc, cov)],
                       fixes=[(5, np.zeros(3), np.eye(3))])
    with pytest.raises(ParameterError, match="'linear' track"):
        source_from_track(Track("winch_depth", np.arange(3), np.zeros(3)), np.arange(3))


# ------------------------------------------------------------------ depth
def test_depth_filter_is_consistent_on_its_own_model():
    """40 independent runs of the filter's own model: NEES and NIS average 1 (chi-square, 1 dof)."""
    rng = np.random.default_rng(9)
    runs, n, h, qa, sr = 40, 200, 0.01, 0.1, 5e-4
    q = qa ** 2 * np.array([[h ** 4 / 4, h ** 3 / 2], [h ** 3 / 2, h ** 2]])
    t = np.arange(n, dtype=np.int64) * 10_000_000
    nees_f, nees_s, nis = [], [], []
    for _ in range(runs):
        x = np.zeros((n, 2))
        x[0] = [0.2, rng.normal(0, 0.1)]
        w = rng.multivariate_normal([0, 0], q, n)
        for k in range(1, n):
            x[k] = [x[k - 1, 0] + h * x[k - 1, 1], x[k - 1, 1]] + w[k]
        z = x[:, 0] + rng.normal(0, sr, n)
        est = filter_depth(t, z, roller_std=sr, accel_std=qa, max_speed=0.1)
        nees_f.append((est.filtered_depth - x[:, 0]) ** 2 / est.filtered_variance)
        nees_s.append((est.depth - x[:, 0]) ** 2 / est.variance)
        nis.append(est.nis[1:])
    lo, hi = stats.chi2.ppf([0.001, 0.999], runs * n) / (runs * n)
    for v in (nees_f, nees_s, nis):
        m = np.mean(v)
        # time-correlated errors: widen the i.i.d. band by 3x
        assert 1 - 3 * (1 - lo) < m < 1 + 3 * (hi - 1), m


@pytest.fixture(scope="module")
def lowering():
    """Winch lowering in three 0.1 m steps at 0.05 m/s with 0.5 s accelerations, 100 Hz."""
    rng = np.random.default_rng(10)
    t = np.arange(0, 20, 0.01)
    v = np.zeros_like(t)
    for t0 in (1.0, 8.0, 14.0):
        ramp = np.clip((t - t0) / 0.5, 0, 1) * np.clip((t0 + 2.5 - t) / 0.5, 0, 1)
        v += 0.05 * ramp
    d = 0.3 + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * 0.01)])
    roller = d + rng.normal(0, 5e-4, t.size)
    slip = np.clip((t - 15.0) * 0.02, 0, 0.03)                 # the drum slips 30 mm from 15 s on
    drum = 1.04 * d - 0.01 + slip + rng.normal(0, 2e-4, t.size)
    return np.round(t * 1e9).astype(np.int64), d, roller, drum, slip


def test_depth_smoothing_beats_the_raw_roller(lowering):
    t, d, roller, drum, _ = lowering
    est = filter_depth(t, roller, roller_std=5e-4, drum=drum)
    raw = np.sqrt(np.mean((roller - d) ** 2))
    smooth = np.sqrt(np.mean((est.depth - d) ** 2))
    filt = np.sqrt(np.mean((est.filtered_depth - d) ** 2))
    assert smooth < 0.6 * raw and smooth < filt, (raw, filt, smooth)
    assert np.mean((est.depth - d) ** 2 / est.variance) < 2.0     # not over-confident on the real profile


def test_drum_cross_check_flags_slip_only(lowering):
    t, d, roller, drum, slip = lowering
    est = filter_depth(t, roller, drum=drum, drum_tolerance=0.010)
    assert est.drum_scale == pytest.approx(1.04, abs=0.01)
    assert not np.any(est.disagreement[slip == 0])
    assert np.all(est.disagreement[slip > 0.015])
    agree = filter_depth(t, roller, drum=drum - slip)
    assert not agree.any_disagreement


def test_depth_inputs_are_checked(lowering):
    t, _, roller, drum, _ = lowering
    with pytest.raises(ShapeError, match="roller has 3"):
        filter_depth(t, roller[:3])
    with pytest.raises(ShapeError, match="drum has"):
        filter_depth(t, roller, drum=drum[:-1])
    with pytest.raises(DataError, match="NaN"):
        filter_depth(t, np.where(np.arange(t.size) == 5, np.nan, roller))
    with pytest.raises(ParameterError, match="roller_std"):
        filter_depth(t, roller, roller_std=0.0)
    with pytest.raises(DataError, match="integer host times"):
        filter_depth(t * 1e-9, roller)


def test_covariance_window_removes_the_short_step_bias():
    """Odometry that states each step's variance in proportion to its own measured length
    weights the steps that came out short more, so the fused path comes out short; averaging
    the step covariances over a window (source_from_track(cov_window=...)) removes that."""
    from fusion.estimation import fuse_base_pose, source_from_track
    from fusion.timebase import Track

    rng = np.random.default_rng(5)
    n, dt, step, k = 400, 0.1, 0.02, 1.8e-3                 # 0.2 m/s; 6 mm (30 %) noise per step
    meas = step + np.sqrt(k * step) * rng.standard_normal(n - 1)
    x = np.concatenate([[0.0], np.cumsum(meas)])
    poses = np.column_stack([x, np.zeros(n), np.zeros(n)])
    var = np.concatenate([[0.0], np.cumsum(k * np.abs(meas))])
    cov = np.zeros((n, 3, 3))
    cov[:, 0, 0] = var
    cov[:, 1, 1] = 1e-3 * var
    cov[:, 2, 2] = 1e-4 * var
    t_ns = (np.arange(n) * dt * 1e9).astype(np.int64)
    track = Track("odo", t_ns, poses, kind="se2", variance=cov)
    raw = fuse_base_pose(t_ns, [source_from_track(track, t_ns)]).pose[-1, 0]
    smoothed = fuse_base_pose(t_ns, [source_from_track(track, t_ns, cov_window=1.0)]).pose[-1, 0]
    truth_len = x[-1]                                          # the measured path, unbiased
    assert raw < truth_len - 0.01 * truth_len                  # > 1 % short without the window
    assert abs(smoothed - truth_len) < abs(raw - truth_len) / 3
