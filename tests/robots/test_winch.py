"""Winch (closed loop on the roller, slip, limits, calibration), rotation unit, lattice planner."""

import math
from dataclasses import replace

import numpy as np
import pytest

from robots.errors import LimitError, NoSafePassError, SlipError
from robots.sim import WinchSim
from robots.winch import (LatticeConfig, calibrate_roller_diameter, load_winch_config, lower_through_lattice,
                          plan_yaw, safe_yaw_intervals, wrap_angle)
from ultrasound.errors import ConfigError, ParameterError

WCFG, RCFG, LCFG = load_winch_config()


def make(slip=0.0, **kw):
    s = WinchSim(WCFG, RCFG, slip=slip, **kw)
    s.winch.enable()
    s.rotation.enable()
    return s


def test_closed_loop_reaches_depth_within_2mm_despite_25_percent_slip():
    s = make(slip=0.25)
    try:
        res = s.winch.lower_to(1.2)
        assert abs(s.cable_length - 1.2) <= 0.002          # against the plant's true length
        assert abs(res.error) <= WCFG.tolerance
        assert res.slip_detected and res.slip_ratio == pytest.approx(0.25, abs=0.005)
        assert res.drum_length == pytest.approx(1.2 / 0.75, rel=0.01)
        assert s.winch.depth_record().metadata["slip_detected"] is True
    finally:
        s.close()


def test_open_loop_drum_only_shows_the_thesis_error():
    s = make(slip=0.25)
    try:
        res = s.winch.lower_to(0.1, closed_loop=False)
        # about 25 mm short per 100 mm commanded, as measured in the thesis
        assert 0.1 - s.cable_length == pytest.approx(0.025, abs=0.001)
        assert res.slip_detected
    finally:
        s.close()


def test_no_slip_no_report_and_raise_on_request():
    s = make(slip=0.0)
    try:
        res = s.winch.lower_to(0.3)
        assert not res.slip_detected and abs(res.slip_ratio) < 0.01
        assert abs(s.cable_length - 0.3) <= 0.002
    finally:
        s.close()
    s = make(slip=0.25)
    try:
        with pytest.raises(SlipError, match="drum says"):
            s.winch.lower_to(0.2, fail_on_slip=True)
    finally:
        s.close()


@pytest.mark.parametrize("depth", [3.9, -0.01, float("nan")])
def test_depth_limits(depth):
    s = make()
    try:
        with pytest.raises(LimitError, match=r"outside \[0, 3.8\] m .*pedestal floor"):
            s.winch.lower_to(depth)
        assert s.drum_emu.values[(0x607A, 0)] == 0          # nothing was commanded
    finally:
        s.close()


def test_roller_calibration_from_known_length():
    true_d = 0.0404
    s = make(true_roller_diameter=true_d)
    try:
        c0 = s.winch.roller.position()
        L0 = s.cable_length
        s.winch.lower_to(0.5)                       # with the wrong (nominal) diameter
        err_before = s.winch.depth() - s.cable_length
        known = s.cable_length - L0                 # e.g. between two marks on the cable
        d = s.winch.calibrate_roller(known, s.winch.roller.position() - c0)
        assert d == pytest.approx(true_d, abs=1e-5)
        s.winch.lower_to(0.8)
        assert abs(err_before) > 0.004
        assert abs(s.cable_length - 0.8) <= 0.001
    finally:
        s.close()
    with pytest.raises(ParameterError):
        calibrate_roller_diameter(0, 1.0, 4096)


def test_rotation_unbounded_wrapped_and_unwrapped():
    s = make()
    try:
        u = s.rotation.rotate_by(3 * 2 * math.pi + 1.0)     # three turns and a radian
        assert u == pytest.approx(6 * math.pi + 1.0, abs=1e-3)
        assert s.rotation.angle() == pytest.approx(1.0, abs=1e-3)
        assert s.sensor_yaw == pytest.approx(u, abs=1e-3)
        u2 = s.rotation.rotate_to(-3.0)                     # shortest way: through +pi
        assert u2 - u == pytest.approx(wrap_angle(-3.0 - 1.0), abs=1e-3) and u2 > u
        rec = s.rotation.angle_record()
        assert rec.payload[1] == pytest.approx(-3.0, abs=1e-3)
    finally:
        s.close()


def _brute_force_ok(psi, offset, g, c):
    """Corner test: all four rotated corners inside the opening shrunk by the clearance."""
    a, b = g.sensor_length / 2, g.sensor_width / 2
    corners = np.array([[a, b], [a, -b], [-a, b], [-a, -b]])
    rot = np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]])
    p = corners @ rot.T + np.asarray(offset)
    return bool(np.all(np.abs(p[:, 0]) <= g.opening_x / 2 - c) and np.all(np.abs(p[:, 1]) <= g.opening_y / 2 - c))


@pytest.mark.parametrize("offset,c", [((0, 0), 0.0), ((0, 0), 0.002), ((0.01, 0.002), 0.001),
                                      ((0.03, 0.0), 0.002), ((0.0, 0.0), 0.0)])
def test_planner_matches_corner_brute_force(offset, c):
    ivs = safe_yaw_intervals(offset, LCFG, c)
    for psi in np.linspace(-math.pi / 2, math.pi / 2, 2001):
        inside = any(lo <= psi <= hi for lo, hi in ivs)
        near = any(min(abs(psi - lo), abs(psi - hi)) < 1e-6 for lo, hi in ivs)
        if not near:
            assert inside == _brute_force_ok(psi, offset, LCFG, c), (psi, ivs)


def test_planner_analytic_centered_case():
    # centred, no clearance: 34|sin| + 22|cos| <= 30  ->  |psi| <= asin(30/R) - atan2(22, 34)
    R = math.hypot(34, 22)
    psi_max = math.asin(30 / R) - math.atan2(22, 34)
    (lo, hi), = safe_yaw_intervals((0, 0), LCFG, 0.0)
    assert hi == pytest.approx(psi_max, abs=1e-12) and lo == pytest.approx(-psi_max, abs=1e-12)
    assert math.degrees(psi_max) == pytest.approx(14.89, abs=0.01)
    # a square opening large enough for any yaw
    big = LatticeConfig(opening_x=0.1, opening_y=0.1)
    assert safe_yaw_intervals((0, 0), big, 0.0) == [(-math.pi / 2, math.pi / 2)]


@pytest.mark.parametrize("offset,c", [((0, 0), 0.005), ((0, 0.005), 0.002), ((0.04, 0), 0.002)])
def test_planner_refuses_impossible_cases(offset, c):
    assert safe_yaw_intervals(offset, LCFG, c) == []
    with pytest.raises(NoSafePassError, match="lowering refused"):
        plan_yaw(0.0, offset, LCFG, c)


def test_plan_yaw_picks_nearest_including_the_pi_shift():
    hi = safe_yaw_intervals((0, 0), LCFG, 0.0)[0][1]
    assert plan_yaw(0.1, (0, 0), LCFG, 0.0) == pytest.approx(0.1)          # already safe: stay
    assert plan_yaw(math.radians(40), (0, 0), LCFG, 0.0) == pytest.approx(hi)
    assert plan_yaw(math.radians(170), (0, 0), LCFG, 0.0) == pytest.approx(math.radians(170))


def test_lowering_through_lattice_turns_first_and_refuses_without_moving():
    s = make()
    try:
        s.rotation.rotate_to(math.radians(60))
        yaw, res = lower_through_lattice(s.winch, s.rotation, 0.2, (0.0, 0.0), LCFG)
        assert abs(math.degrees(yaw)) <= 14.9
        assert s.rotation.angle() == pytest.approx(yaw, abs=2e-3)
        assert abs(s.cable_length - 0.2) <= 0.002
        q = s.drum_emu.position_qc
        tight = replace(LCFG, clearance=0.006)
        with pytest.raises(NoSafePassError):
            lower_through_lattice(s.winch, s.rotation, 0.5, (0.0, 0.0), tight)
        assert s.drum_emu.position_qc == pytest.approx(q, abs=1)
    finally:
        s.close()


def test_winch_config_errors(tmp_path):
    p = tmp_path / "w.toml"
    p.write_text("[winch]\n[rotation]\n[lattice]\n")
    with pytest.raises(ConfigError, match="drum_node is missing"):
        load_winch_config(p)
