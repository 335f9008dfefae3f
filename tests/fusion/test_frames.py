"""Frame chain: sensor -> world by hand-worked cases, inverse round trips, and covariance vs Monte Carlo."""

import numpy as np
import pytest

from fusion.frames import FrameChain, available_frame_chains, config_dir, load_frame_chain
from ultrasound.array import load_probe
from ultrasound.errors import ConfigError, DataError, ShapeError


SHIPPED = config_dir() / "rhinous2-frames.toml"


@pytest.fixture(scope="module")
def fc():
    return load_frame_chain()


def test_shipped_chain_loads(fc):
    assert "rhinous2-frames" in available_frame_chains()
    assert fc.exit_offset == (0.3, 0.0) and fc.zero_z == 0.0 and fc.yaw_sign == -1
    assert np.allclose(fc.mount_rotation, np.eye(3))
    assert fc.probe.n_channels == 14


def test_hand_worked_chain(fc):
    # base at (1, 2) heading +y (theta = 90 deg); cable 0.5 m out; rotation unit turned -90 deg
    # (about the downward cable: counter-clockwise from above): the sensor faces -x. A point 0.1 m along sensor X and 0.02 m along sensor Y:
    # winch exit (1, 2.3); sensor origin 0.06 m under the cable end at z = -0.56;
    # sensor X -> world -x, sensor Y -> world -y.
    w = fc.to_world([0.1, 0.02, 0.0], [1.0, 2.0, np.pi / 2], 0.5, -np.pi / 2)
    assert np.allclose(w, [0.9, 2.28, -0.56])
    # the sensor Z axis (the lower sub-array) stays vertical whatever the yaw
    d = fc.directions_to_world([0, 0, 1.0], [1.0, 2.0, 0.7], 0.5, 2.1)
    assert np.allclose(d, [0, 0, 1])


def test_counter_clockwise_sign_and_zero_from_config(tmp_path):
    text = SHIPPED.read_text().replace("sign = -1", "sign = 1")
    text = text.replace("zero = 0.0", "zero = 0.5")
    p = tmp_path / "cw.toml"
    p.write_text(text)
    ccw = load_frame_chain(p)
    assert ccw.yaw_sign == 1 and ccw.yaw_zero == 0.5
    d = ccw.directions_to_world([1.0, 0, 0], [0, 0, 0.0], 0.0, -0.5)     # zero + sign * angle = 0
    assert np.allclose(d, [1, 0, 0])
    d = ccw.directions_to_world([1.0, 0, 0], [0, 0, 0.0], 0.0, np.pi / 2 - 0.5)
    assert np.allclose(d, [0, 1, 0])                                     # counter-clockwise: +y


def test_round_trip_and_broadcasting(fc):
    rng = np.random.default_rng(3)
    pts = rng.normal(0, 0.05, (5, 7, 3))
    poses = rng.normal(0, 1, (5, 1, 3))
    depth = rng.uniform(0, 3, (5, 1))
    ang = rng.uniform(-10, 10, (5, 1))
    w = fc.to_world(pts, poses, depth, ang)
    assert w.shape == (5, 7, 3)
    assert np.allclose(fc.to_sensor(w, poses, depth, ang), pts, atol=1e-12)
    # distances are preserved (rigid chain)
    assert np.allclose(np.linalg.norm(w[:, 1] - w[:, 0], axis=-1), np.linalg.norm(pts[:, 1] - pts[:, 0], axis=-1))
    # one pose per image: element by element equal to the looped version
    for k in range(5):
        assert np.allclose(w[k], fc.to_world(pts[k], poses[k, 0], depth[k, 0], ang[k, 0]))


def test_elements_world_match_probe_geometry(fc):
    pose, depth, ang = [0.4, -0.3, 1.2], 1.7, -0.4
    el = fc.elements_world(pose, depth, ang)
    probe = load_probe("rhinous-dual-4mhz")
    assert el.shape == (14, 3)
    assert np.allclose(el, fc.to_world(probe.positions, pose, depth, ang))
    up = fc.elements_world(pose, depth, ang, "upper")
    # the upper sub-array lies along sensor Y, horizontal: all its elements at one height
    assert np.ptp(up[:, 2]) < 1e-12
    lo = fc.elements_world(pose, depth, ang, "lower")
    # the lower one along sensor Z: vertical, same x-y
    assert np.ptp(lo[:, 0]) < 1e-12 and np.ptp(lo[:, 1]) < 1e-12


def test_covariance_matches_monte_carlo(fc):
    rng = np.random.default_rng(4)
    pts = np.array([[0.05, 0.0, 0.0], [0.20, 0.03, -0.02], [0.35, -0.05, 0.01]])
    pose = np.array([0.8, -0.4, 0.6])
    depth, ang = 1.2, 0.9
    a = rng.normal(size=(3, 3))
    pcov = a @ a.T * 1e-5 + np.diag([1e-5, 4e-5, 3e-4])   # correlated, ~5 mm, ~1 deg
    dvar, avar = (3e-3) ** 2, (0.02) ** 2
    w, cov = fc.to_world_cov(pts, pose, depth, ang, pose_cov=pcov, depth_var=dvar, angle_var=avar)
    n = 100_000
    ps = rng.multivariate_normal(pose, pcov, n)
    ds = depth + rng.normal(0, np.sqrt(dvar), n)
    an = ang + rng.normal(0, np.sqrt(avar), n)
    ws = fc.to_world(pts[None], ps[:, None], ds[:, None], an[:, None])      # (n, 3, 3)
    for k in range(3):
        mc = np.cov(ws[:, k].T)
        # the mean moves by the second-order term (lever x angle variance / 2, < 0.5 mm here)
        assert np.allclose(ws[:, k].mean(0), w[k], atol=5e-4)
        # first order is good to a few % for 1-degree angles; the sampling error is ~0.5 %
        assert np.allclose(cov[k], mc, rtol=0.05, atol=0.05 * np.max(np.abs(mc)))
    # farther points carry more lateral uncertainty (lever arm of the heading and angle)
    lat = [np.linalg.eigvalsh(cov[k][:2, :2]).max() for k in range(3)]
    assert lat[0] < lat[1] < lat[2]


def test_jacobian_matches_finite_differences(fc):
    pts = np.array([0.12, -0.03, 0.02])
    x0 = np.array([0.5, 0.2, -0.7, 1.4, 2.2])                # x, y, theta, depth, angle
    f = lambda x: fc.to_world(pts, x[:3], x[3], x[4])         # noqa: E731
    j = fc.jacobian(pts, x0[:3], x0[3], x0[4])
    h = 1e-6
    num = np.column_stack([(f(x0 + h * e) - f(x0 - h * e)) / (2 * h) for e in np.eye(5)])
    assert np.allclose(j, num, atol=1e-8)


def test_direction_covariance_is_the_heading_plus_angle_variance(fc):
    d, c = fc.directions_to_world_cov([1.0, 0, 0], [0, 0, 0], 1.0, 0.0,
                                      pose_cov=np.diag([1e-4, 1e-4, 1e-4]), angle_var=3e-4)
    assert np.allclose(d, [1, 0, 0])
    assert c[1, 1] == pytest.approx(4e-4) and abs(c[0, 0]) < 1e-15 and abs(c[2, 2]) < 1e-15


def test_bad_inputs_are_refused(fc):
    with pytest.raises(ShapeError, match=r"\(\.\.\., 3\)"):
        fc.to_world([0.1, 0.0], [0, 0, 0], 1.0, 0.0)
    with pytest.raises(ShapeError, match="pose"):
        fc.to_world([0.1, 0, 0], [0, 0], 1.0, 0.0)
    with pytest.raises(DataError, match="NaN"):
        fc.to_world([0.1, 0, 0], [0, 0, 0], np.nan, 0.0)
    with pytest.raises(ShapeError, match="pose_cov"):
        fc.to_world_cov([0.1, 0, 0], [0, 0, 0], 1.0, 0.0, pose_cov=np.eye(2))
    with pytest.raises(ShapeError, match=">= 0"):
        fc.to_world_cov([0.1, 0, 0], [0, 0, 0], 1.0, 0.0, depth_var=-1.0)


@pytest.mark.parametrize("old,new,msg", [
    ("offset_x = 0.30", "offset_x = 9.0", r"offset_x = 9.0 m is outside the allowed range \[-5, 5\]"),
    ("sign = -1", "sign = 0", "sign = 0 must be 1 or -1"),
    ("z_axis = [0.0, 0.0, 1.0]", "z_axis = [0.0, 1.0, 1.0]", "z_axis"),
    ("z_axis = [0.0, 0.0, 1.0]", "z_axis = [1.0, 0.0, 0.0]", "orthogonal"),
    ('probe = "rhinous-dual-4mhz"', 'probe = "no-such-probe"', "no-such-probe"),
    ("[cable]", "[cable]\nlength = 2", "unknown key"),
])
def test_config_errors_name_file_and_key(tmp_path, old, new, msg):
    text = SHIPPED.read_text()
    assert old in text
    p = tmp_path / "bad.toml"
    p.write_text(text.replace(old, new))
    with pytest.raises(ConfigError, match=msg) as ei:
        load_frame_chain(p)
    assert "bad.toml" in str(ei.value)


def test_frame_chain_refuses_improper_mount():
    with pytest.raises(ConfigError, match="rotation matrix"):
        FrameChain((0, 0), 0.0, 1, 0.0, (0, 0, 0), np.diag([1.0, 1.0, -1.0]))


def test_rig_state_places_a_scatterer_within_its_covariance(fc):
    """End to end on simulated truth: a fixed world scatterer seen from a moving rig, the streams
    stamped with a latency (yaw 60 ms late) and noise; aligned tracks + the chain put it back
    within its propagated covariance, and skipping the latency correction misplaces it."""
    from fusion.timebase import Timebase, Track

    rng = np.random.default_rng(21)
    S = 1_000_000_000
    t = np.arange(0, 20, 0.05)
    t_ns = np.round(t * S).astype(np.int64)
    truth_pose = np.column_stack([0.02 * t, 0.01 * np.sin(0.3 * t), 0.05 * np.sin(0.2 * t)])
    truth_depth = 0.5 + 0.02 * t
    truth_ang = 1.5 * np.sin(1.0 * t)
    scat = np.array([0.55, 0.05, -0.7])
    pc = np.diag([4e-6, 4e-6, 1e-5])
    sd, sa = 1e-3, 2e-3
    pose_meas = truth_pose + rng.multivariate_normal(np.zeros(3), pc, t.size)
    tb = Timebase([
        Track("base_pose", t_ns, pose_meas, kind="se2", variance=np.tile(pc, (t.size, 1, 1))),
        Track("depth", t_ns, truth_depth + rng.normal(0, sd, t.size), variance=np.full(t.size, sd ** 2)),
        Track("sensor_yaw", t_ns + 60_000_000, truth_ang + rng.normal(0, sa, t.size), kind="angle").shifted(0.06),
    ])
    tq = np.round(np.arange(1, 19, 0.5) * S).astype(np.int64)
    # what the sensor measured (sensor-frame position of the scatterer) at the query times
    tqs = tq * 1e-9
    tp = np.column_stack([0.02 * tqs, 0.01 * np.sin(0.3 * tqs), 0.05 * np.sin(0.2 * tqs)])
    p_sensor = fc.to_sensor(scat, tp, 0.5 + 0.02 * tqs, 1.5 * np.sin(1.0 * tqs))
    st = tb.rig_state(tq, angle_std=sa)
    w, cov = fc.place(p_sensor, st)
    d2 = np.einsum("ni,nij,nj->n", w - scat, np.linalg.inv(cov), w - scat)
    # interpolated noisy samples: the propagated covariance must not be over-confident
    assert np.mean(d2) < 3 * 1.5 and np.mean(d2 < 16.3) > 0.97
    late = Timebase([tb["base_pose"], tb["depth"],
                     Track("sensor_yaw", t_ns + 60_000_000, tb["sensor_yaw"].values, kind="angle")])
    w_late, _ = fc.place(p_sensor, late.rig_state(tq, angle_std=sa))
    assert np.sqrt(np.mean(np.sum((w_late - scat) ** 2, -1))) > 2 * np.sqrt(np.mean(np.sum((w - scat) ** 2, -1)))
    with pytest.raises(DataError, match="carries no variance: give angle_std"):
        tb.rig_state(tq)
