"""Scenarios (fusion.sim.scenario), the planner (fusion.plan) and the survey's 2-D drive."""

import math

import numpy as np
import pytest

from fusion import plan
from fusion.sim import scenario, survey
from ultrasound.errors import ConfigError, GeometryError
from ultrasound.simulate import WallSink, WallSinks

QUICK = (scenario._CONFIGS / "survey-quick.toml").read_text()
HEAD = QUICK[:QUICK.index("[[station]]")]


def _write(tmp_path, text, name="s.toml"):
    f = tmp_path / name
    f.write_text(text)
    return f


def test_shipped_scenarios_hold_one_outlet_at_the_tank_centre():
    for name in ("survey", "survey-quick"):
        cfg = scenario.load_survey(name)
        assert len(cfg.outlets) == 1
        np.testing.assert_allclose(cfg.outlet_positions, [[0.60, 0.0, -0.60]])
        assert cfg.q * 6e4 == pytest.approx(14.0, rel=1e-4)
        assert cfg.plan.mode == "stations" and cfg.debris_yaw == 0.0


def test_outlet_tables_are_checked(tmp_path):
    no_outlet = HEAD[:HEAD.index("\n[[outlet]]\n") + 1] + HEAD[HEAD.index("\n[flow]") + 1:]
    two = HEAD.replace("[flow]", "[[outlet]]\nposition = [0.3, 0.2]\nq = 1e-4\n\n[flow]")
    cfg = scenario.load_survey(_write(tmp_path, two + QUICK[len(HEAD):]))
    np.testing.assert_allclose(cfg.outlet_positions[:, :2], [[0.60, 0.0], [0.3, 0.2]])
    cfg = scenario.load_survey(_write(tmp_path, no_outlet + QUICK[len(HEAD):]))
    assert cfg.outlets == () and cfg.q == 0.0 and cfg.outlet_positions.shape == (0, 3)
    four = HEAD.replace("[flow]", "[[outlet]]\nposition = [0.3, 0.2]\nq = 1e-4\n\n" * 3 + "[flow]")
    with pytest.raises(ConfigError, match=r"\[\[outlet\]\] must be 0 to 3"):
        scenario.load_survey(_write(tmp_path, four + QUICK[len(HEAD):]))
    outside = HEAD.replace("position = [0.60, 0.0]", "position = [1.5, 0.0]")
    with pytest.raises(ConfigError, match=r"\[outlet 0\] position = \[1.5, 0.0\] m is outside the tank"):
        scenario.load_survey(_write(tmp_path, outside + QUICK[len(HEAD):]))
    old = HEAD.replace("[flow]\n", "[flow]\nq = 2e-4\n")
    with pytest.raises(ConfigError, match=r"\[flow\] q is no longer read.*\[\[outlet\]\]"):
        scenario.load_survey(_write(tmp_path, old + QUICK[len(HEAD):]))


def test_plan_mode_must_match_the_station_tables(tmp_path):
    with pytest.raises(ConfigError, match=r"\[plan\] mode = 'grid' plans its own stations"):
        scenario.load_survey(_write(tmp_path, HEAD + '[plan]\nmode = "grid"\n\n' + QUICK[len(HEAD):]))
    cfg = scenario.load_survey(_write(tmp_path, HEAD))           # no stations, no [plan]: a grid
    assert cfg.plan.mode == "grid" and cfg.plan.depths == (0.5,)
    with pytest.raises(ConfigError, match=r"\[plan\] spacing = -1 m is outside"):
        scenario.load_survey(_write(tmp_path, HEAD + "[plan]\nspacing = -1\n"))
    with pytest.raises(ConfigError, match=r"\[plan\] depths = 0.59 m puts the sensor within 20 mm"):
        scenario.load_survey(_write(tmp_path, HEAD + "[plan]\ndepths = [0.59]\n"))


def test_grid_plan_never_reads_the_outlets(tmp_path):
    """Two scenarios that differ only in their outlets get the same plan."""
    a = scenario.load_survey(_write(tmp_path, HEAD + "[plan]\nspacing = 0.3\n", "a.toml"))
    moved = HEAD.replace("position = [0.60, 0.0]", "position = [0.20, -0.25]").replace("q = 2.3333e-4", "q = 1e-4")
    b = scenario.load_survey(_write(tmp_path, moved + "[plan]\nspacing = 0.3\n", "b.toml"))
    sa, sb = survey.planned_stations(a), survey.planned_stations(b)
    assert sa == sb and len(sa) >= 6
    lo, hi = a.tank_bounds
    ex = np.array([s.exit for s in sa])
    assert np.all(ex >= lo + a.plan.margin - 1e-9) and np.all(ex <= hi - a.plan.margin + 1e-9)
    # the whole tank: stations near every wall
    assert ex[:, 0].min() - lo[0] < 0.2 and hi[0] - ex[:, 0].max() < 0.2
    assert ex[:, 1].min() - lo[1] < 0.2 and hi[1] - ex[:, 1].max() < 0.2
    # on lattice openings
    k = (ex - np.array(a.plan.lattice_origin)) / np.array(a.plan.lattice_pitch)
    np.testing.assert_allclose(k, np.round(k), atol=1e-6)
    assert all(s.flow and s.reason.startswith("grid cell") for s in sa)


def test_lattice_openings_refuse_a_tank_without_room():
    with pytest.raises(Exception, match="leaves no room"):
        plan.lattice_openings([[0, 0], [0.1, 0.1]], margin=0.08, pitch=(0.1, 0.03), origin=(0, 0))


def test_next_station_picks_the_most_informative_candidate():
    C = np.diag([1e-4, 1e-6])                      # 10 mm along x, 1 mm along y
    info = [np.diag([0.0, 1e8]), np.diag([1e7, 0.0]), np.diag([1e5, 1e5])]
    k, s = plan.next_station(["a", "b", "c"], info, C)
    # a leaves x at 10 mm; c takes x to 1 / sqrt(1e4 + 1e5) = 3 mm; b takes x to 0.3 mm: y's 1 mm is left
    assert k == 1 and s == pytest.approx(1e-3, rel=1e-9)
    k2, _ = plan.next_station(["a", "b", "c"], info, C, visited=[1])
    assert k2 == 2


def test_wall_sinks_add_up_and_match_one_wall_sink():
    p = np.random.default_rng(0).uniform([-0.2, -0.2, 0.01], [0.2, 0.2, 0.2], (50, 3))
    one = WallSink(2e-4, outlet=(0.01, 0.02, 0.0), wall_normal=(0, 0, 1), background=(1e-3, 0, 0))
    many = WallSinks((2e-4,), ((0.01, 0.02, 0.0),), wall_normal=(0, 0, 1), background=(1e-3, 0, 0))
    np.testing.assert_allclose(many(p), one(p), rtol=1e-14, atol=1e-18)
    two = WallSinks((2e-4, 1e-4), ((0.01, 0.02, 0.0), (-0.1, 0.0, 0.0)), wall_normal=(0, 0, 1))
    a = WallSink(2e-4, outlet=(0.01, 0.02, 0.0), wall_normal=(0, 0, 1))
    b = WallSink(1e-4, outlet=(-0.1, 0.0, 0.0), wall_normal=(0, 0, 1))
    np.testing.assert_allclose(two(p), a(p) + b(p), rtol=1e-12, atol=1e-18)
    with pytest.raises(GeometryError, match="one wall"):
        WallSinks((1e-4, 1e-4), ((0, 0, 0), (0.1, 0, 0.01)), wall_normal=(0, 0, 1))


def test_flow_field_in_the_sensor_frame_is_the_world_field_carried_along():
    cfg = scenario.load_survey("survey-quick")
    cfg.outlets = (scenario.OutletSpec((0.6, 0.0), 2e-4), scenario.OutletSpec((0.3, 0.2), 1e-4))
    R, t = survey.sensor_pose(cfg, (0.2, 0.1, 0.3), 0.45, 1.0)
    p_s = np.random.default_rng(1).uniform(-0.05, 0.05, (20, 3)) + [0.08, 0.0, 0.0]
    v_s = survey.flow_field(cfg, R, t)(p_s)
    v_w = survey.flow_field(cfg)(p_s @ R.T + t)
    np.testing.assert_allclose(v_s @ R.T, v_w, rtol=1e-10, atol=1e-15)


def test_debris_yaw_turns_the_mesh_about_its_centre():
    cfg = scenario.load_survey("survey-quick")
    v0, _ = survey.debris_mesh(cfg)
    cfg.debris_yaw = math.radians(90.0)
    v1, _ = survey.debris_mesh(cfg)
    ext0, ext1 = np.ptp(v0, axis=0), np.ptp(v1, axis=0)
    assert ext0[0] == pytest.approx(ext1[1], rel=1e-9) and ext0[1] == pytest.approx(ext1[0], rel=1e-9)
    assert v1[:, 2].min() == pytest.approx(cfg.floor_z)


def test_survey_drives_across_the_tank_to_an_off_axis_station(tmp_path):
    """The robot turns, drives across and turns back: the exit ends over the station."""
    text = HEAD + """
[[station]]
exit = [0.40, 0.21]
depths = [0.50]
yaws = [0.0]
flow = true
"""
    cfg = scenario.load_survey(_write(tmp_path, text.replace("thetas = [0.0]", "thetas = [0.0]")))
    res = survey.run_survey(cfg, tmp_path / "run")
    with np.load(res.truth_file) as z:
        base = z["acq_base"][0]
    R, t = survey.sensor_pose(cfg, base, 0.0, 0.0)
    exit_xy = np.array([base[0], base[1]]) + np.array([[math.cos(base[2]), -math.sin(base[2])],
                                                       [math.sin(base[2]), math.cos(base[2])]]) @ cfg.exit_offset[:2]
    # odometry drives there; the plant's wheels are 0.5 % larger than nominal, so a few mm off
    assert np.linalg.norm(exit_xy - [0.40, 0.21]) < 0.01
    assert abs(base[2]) < 0.02
    assert res.stations[0].exit == (0.40, 0.21)


def test_fused_base_pose_covers_its_error_after_2d_drives(tmp_path):
    """Four off-axis stations (turn on the spot, drive across, turn back, drive along x; seeded):
    at every acquisition the fused base pose (VO + wheel odometry, as the pipeline aligns them)
    is within 3 stated sigma of the true pose on each axis, and its (x, y, theta) Mahalanobis
    distance is inside chi2(3) at 99.9 %. Checked against the plant's true pose. When the
    increment covariances clipped the VO's indefinite step differences (its scale share
    s^2 D D^T after a drive across) the first acquisition stated 0.3 mm along x and erred by
    4.6 sigma (Mahalanobis^2 34.5)."""
    from scipy import stats

    from fusion.alignment import align, sensor_poses
    from fusion.pipeline import read_recording

    text = HEAD + "".join(f"\n[[station]]\nexit = [{x:.2f}, {y:.2f}]\ndepths = [0.50]\nyaws = [0.0]\nflow = true\n"
                          for x, y in [(0.40, 0.21), (0.70, 0.21), (0.70, -0.20), (0.45, -0.20)])
    res = survey.run_survey(scenario.load_survey(_write(tmp_path, text)), tmp_path / "run")
    with read_recording(res.run_file) as rec:
        al = align(rec)
        sd = rec["uvp_rf"]
        acq = np.array([m["acq"] for m in sd.metadata])
        order = np.unique(acq)
        # each ensemble's middle pulse through the pulser clock fit, as fusion.pipeline places it
        t_ns = [al.clock.to_host_ns(sd.t_device[np.flatnonzero(acq == a)][int(np.sum(acq == a)) // 2]) for a in order]
    with np.load(res.truth_file) as z:
        true = dict(zip(z["acq_index"].tolist(), z["acq_base"]))
    est = sensor_poses(al, t_ns)
    assert len(est) == 4
    bound = stats.chi2.ppf(0.999, 3)
    for a, e in zip(order, est):
        d = np.asarray(e.pose) - true[int(a)]
        z_axes = d / np.sqrt(np.diag(e.pose_cov))
        m2 = float(d @ np.linalg.solve(e.pose_cov, d))
        assert np.all(np.abs(z_axes) <= 3.0) and m2 <= bound, (int(a), d, z_axes, m2)
        assert np.all(np.abs(d[:2]) < 0.01)                           # and the error stays small


class _NoTruth:
    """The scenario as the planner may see it: reading an outlet, the current or the debris fails."""

    FORBIDDEN = {"outlets", "outlet_positions", "outlet_q", "q", "background", "debris_size", "debris_centre",
                 "debris_yaw", "debris_seed", "debris_roughness", "seed"}

    def __init__(self, cfg):
        object.__setattr__(self, "_cfg", cfg)

    def __getattr__(self, name):
        if name in self.FORBIDDEN:
            raise AssertionError(f"the planner read the scenario's truth ({name})")
        return getattr(self._cfg, name)


def _adaptive(tmp_path, outlet, name):
    text = HEAD.replace("position = [0.60, 0.0]", f"position = [{outlet[0]}, {outlet[1]}]")
    return scenario.load_survey(_write(tmp_path, text + """
[plan]
mode = "adaptive"
spacing = 0.6
yaws = [0.0]
max_stations = 8
target_sigma = 0.002
""", name))


def test_adaptive_plan_reads_only_the_live_data(tmp_path, monkeypatch):
    """The coarse pass is the same for two scenarios that differ only in the outlet; each next
    station is chosen with the scenario's truth out of reach; the stations say why they were chosen."""
    chosen = []
    orig = survey._Survey.choose_next

    def guarded(self, ops):
        cfg = self.cfg
        self.cfg = _NoTruth(cfg)
        try:
            st = orig(self, ops)
        finally:
            self.cfg = cfg
        chosen.append(st)
        return st

    monkeypatch.setattr(survey._Survey, "choose_next", guarded)
    a = survey.run_survey(_adaptive(tmp_path, (0.35, 0.15), "a.toml"), tmp_path / "a")
    b_cfg = _adaptive(tmp_path, (0.85, -0.2), "b.toml")
    assert survey.planned_stations(b_cfg) == list(a.stations[:6])        # the coarse pass
    assert len(a.stations) <= 8 and a.plan_notes and a.plan_notes[0].startswith("stopped")
    assert len(chosen) == len(a.stations) - 6 + 1                        # one call per step and one to stop
    assert all(s.reason.startswith("coarse pass") for s in a.stations[:6])
    assert all(s.reason.startswith("adaptive:") for s in a.stations[6:])
    # the recording's truth lists the stations in the order visited with their reasons
    import json
    t = json.loads((tmp_path / "a" / "truth.json").read_text())
    assert [s["reason"] for s in t["stations"]] == [s.reason for s in a.stations]
