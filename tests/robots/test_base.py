"""RhinoUS-II base: kinematics, odometry covariance, teleop limits, watchdog (simulated clock)."""

import math

import numpy as np
import pytest

from robots.base import (BaseConfig, DiffDriveOdometry, TeleopMapper, body_twist, load_base_config,
                         wheel_speeds)
from robots.epos2 import objects as od
from robots.errors import LimitError
from robots.sim import BaseSim
from ultrasound.errors import ConfigError, ParameterError

CFG = load_base_config()


def test_shipped_config():
    assert CFG.wheel_diameter == 0.300 and CFG.watchdog_timeout == 0.2
    assert CFG.nodes == (1, 2, 3, 4)


def test_config_errors_name_file_key_and_range(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[base]\nwheel_diameter = -0.3\ntrack_width = 0.6\ngear_ratio = 10.0\ncounts_per_rev = 4096\n")
    with pytest.raises(ConfigError, match=r"bad.toml: \[base\] wheel_diameter = -0.3 m is outside the allowed range \[0.01, 2\] m"):
        load_base_config(p)
    p.write_text("[base]\nwheel_diameter = 0.3\n")
    with pytest.raises(ConfigError, match="track_width is missing"):
        load_base_config(p)
    with pytest.raises(ConfigError, match="unknown robot configuration"):
        load_base_config("no-such-robot")


@pytest.mark.parametrize("v,w", [(0.2, 0.0), (0.0, 1.0), (-0.13, 0.4), (0.3, -0.7)])
def test_twist_wheel_speed_round_trip(v, w):
    vl, vr = wheel_speeds(v, w, 0.6)
    assert vr - vl == pytest.approx(w * 0.6)
    assert body_twist(vl, vr, 0.6) == pytest.approx((v, w), abs=1e-15)


def test_odometry_straight_line_covariance_is_analytic():
    cfg = BaseConfig(k_left=2e-4, k_right=1e-4)
    odo = DiffDriveOdometry(cfg)
    for _ in range(100):
        odo.step(0.01, 0.01)
    s = 1.0
    assert odo.pose == pytest.approx([1.0, 0.0, 0.0], abs=1e-12)
    # x: (k_l + k_r) s / 4; heading: (k_l + k_r) s / b^2
    assert odo.cov[0, 0] == pytest.approx((2e-4 + 1e-4) * s / 4, rel=1e-9)
    assert odo.cov[2, 2] == pytest.approx((2e-4 + 1e-4) * s / 0.6 ** 2, rel=1e-9)
    # lateral variance grows with the heading variance integrated along the path (~ s^3 / 3)
    assert odo.cov[1, 1] == pytest.approx((3e-4 / 0.36) * s ** 3 / 3, rel=0.05)
    assert np.all(np.linalg.eigvalsh(odo.cov) >= -1e-18)


def test_odometry_arc_matches_circle():
    cfg = BaseConfig()
    odo = DiffDriveOdometry(cfg)
    r, b = 0.8, cfg.track_width
    n, dtheta = 400, (math.pi / 2) / 400
    for _ in range(n):
        odo.step((r - b / 2) * dtheta, (r + b / 2) * dtheta)
    x, y, th = odo.pose
    assert th == pytest.approx(math.pi / 2, abs=1e-12)
    assert x == pytest.approx(r, abs=1e-9) and y == pytest.approx(r, abs=1e-9)


def test_teleop_limits_and_deadzone():
    t = TeleopMapper(CFG)
    assert t.target(0.04, -0.03) == (0.0, 0.0)
    assert t.target(1.0, -1.0) == (CFG.max_speed, -CFG.max_yaw_rate)
    vs = [t.update(1.0, 1.0, 0.02) for _ in range(50)]
    v = np.array([p[0] for p in vs])
    w = np.array([p[1] for p in vs])
    assert np.max(np.diff(v)) <= CFG.max_acceleration * 0.02 + 1e-12
    assert np.max(np.diff(w)) <= CFG.max_yaw_acceleration * 0.02 + 1e-12
    assert v[-1] == pytest.approx(CFG.max_speed) and w[-1] == pytest.approx(CFG.max_yaw_rate)
    assert t.update(-1.0, 0.0, 0.02)[0] == pytest.approx(CFG.max_speed - 0.01)   # decelerates, no jump
    with pytest.raises(ParameterError, match="forward"):
        t.update(1.5, 0.0, 0.02)


@pytest.fixture
def sim():
    s = BaseSim(CFG)
    s.base.enable()
    yield s
    s.close()


def test_drive_straight_odometry_matches_truth(sim):
    sim.run(0.2, 0.0, 5.0)
    sim.run(0.0, 0.0, 0.5)
    x, y, th = sim.base.odometry.pose
    assert x == pytest.approx(sim.truth[0], abs=1e-3)
    assert x == pytest.approx(1.0, abs=0.01)       # 0.2 m/s for 5 s, ramps included
    assert abs(y) < 1e-6 and abs(th) < 1e-6
    assert sim.base.odometry.cov[0, 0] == pytest.approx(CFG.k_left * x / 2, rel=0.02)


def test_turn_with_scrubbing_track_shows_heading_error():
    s = BaseSim(CFG, true_track_width=CFG.track_width * 1.05)
    try:
        s.base.enable()
        s.run(0.0, 0.5, math.pi)          # a half turn at 0.5 rad/s
        s.run(0.0, 0.0, 0.5)
        th_odo, th_true = s.base.odometry.pose[2], s.truth[2]
        assert th_odo == pytest.approx(math.pi / 2, rel=0.02)
        # the odometry believes the nominal track: it over-reports the turn by the 5 % scrub
        assert th_true == pytest.approx(th_odo / 1.05, rel=1e-3)
        assert th_odo - th_true == pytest.approx(th_odo * (1 - 1 / 1.05), rel=0.02)
    finally:
        s.close()


def test_command_limits_raise():
    cfg = CFG
    s = BaseSim(cfg)
    try:
        s.base.enable()
        with pytest.raises(LimitError, match=r"v = 0.5 m/s is outside"):
            s.base.command(0.5, 0.0)
        with pytest.raises(LimitError, match="omega"):
            s.base.command(0.0, -3.0)
    finally:
        s.close()


def _target_velocities(sim):
    return [e.values[od.TARGET_VELOCITY] for e in sim.emulators.values()]


def test_watchdog_stops_base_within_bound(sim):
    period = 0.02
    sim.run(0.25, 0.3, 1.0)            # heartbeats keep it going
    assert not sim.base.watchdog_tripped
    assert all(v != 0 for v in _target_velocities(sim))
    t_last = sim.base.last_command_time
    while sim.clock.now() - t_last < 0.5:      # commands stop; the loop keeps running
        sim.clock.sleep(period)
        sim.base.update()
        if sim.base.watchdog_tripped:
            break
    assert sim.base.watchdog_tripped
    assert sim.base.stop_time - t_last <= CFG.watchdog_timeout + period + 1e-9
    assert _target_velocities(sim) == [0, 0, 0, 0]
    # the wheels then come to rest within the deceleration time
    for _ in range(100):
        sim.clock.sleep(period)
        sim.base.update()
    assert all(abs(e.velocity_rpm) < 1.0 for e in sim.emulators.values())
    # a new command re-arms it
    sim.base.command(0.1, 0.0)
    assert not sim.base.watchdog_tripped


def test_watchdog_timeout_is_configurable():
    from dataclasses import replace
    cfg = replace(CFG, watchdog_timeout=0.05)
    s = BaseSim(cfg)
    try:
        s.base.enable()
        s.base.command(0.1, 0.0)
        t0 = s.clock.now()
        while not s.base.watchdog_tripped:
            s.clock.sleep(0.01)
            s.base.update()
        assert s.base.stop_time - t0 <= 0.05 + 0.01 + 1e-9
    finally:
        s.close()


def test_pose_record(sim):
    sim.run(0.1, 0.0, 0.2)
    r = sim.base.pose_record()
    assert r.stream == "wheel_odometry" and r.payload.shape == (12,)
    assert r.payload[0] == pytest.approx(sim.base.odometry.pose[0])
