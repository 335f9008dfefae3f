"""BWD arm: transmissions invert exactly, FK/IK round trip, limits, chapter-5 trajectory labels."""

import math

import numpy as np
import pytest

from robots.arm import (BwdArm, BwdTransmission, Rotation, SimpleTransmission, Translation, design_trajectory,
                        load_arm_config, thesis_trajectory)
from robots.errors import LimitError
from ultrasound.errors import ConfigError, GeometryError, ParameterError

CFG = load_arm_config()
ARM = BwdArm(CFG)


def test_config_matches_thesis():
    assert CFG.link_lengths == (0.6, 0.6, 0.6)
    assert [type(t).__name__ for t in CFG.transmissions] == ["SimpleTransmission", "BwdTransmission", "BwdTransmission"]
    assert CFG.transmissions[2].reduction == -270.4


def test_bwd_equation_a5_and_equal_winding():
    t = BwdTransmission(-270.4)
    (mw, mf), (ww, wf), (tw, tf) = t.joint_to_actuator(0.25, 0.5, 2.0)
    assert mw == mf and ww == wf and tw == tf          # ropes never slack
    # Eq. A.5 with D_motor / D_joint = 1 / reduction
    assert (mw + mf) / -270.4 == pytest.approx(0.25, rel=1e-15)
    # virtual work: joint power equals the sum of motor powers
    assert 2.0 * 0.5 == pytest.approx(tw * ww + tf * wf, rel=1e-12)


@pytest.mark.parametrize("q,dq,tau", [(0.3, -0.2, 1.5), (-2.9, 1.0, -0.25), (0.0, 0.0, 0.0), (1e-7, 3.0, 40.0)])
def test_conversions_invert_exactly(q, dq, tau):
    for t in (BwdTransmission(-270.4), SimpleTransmission(100.0)):
        th, om, tm = t.joint_to_actuator(q, dq, tau)
        q2, dq2, tau2 = t.actuator_to_joint(th, om, tm)
        assert q2 == pytest.approx(q, rel=1e-15, abs=1e-300)
        assert dq2 == pytest.approx(dq, rel=1e-15, abs=1e-300)
        assert tau2 == pytest.approx(tau, rel=1e-15, abs=1e-300)


def test_whole_arm_conversions_round_trip():
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.uniform(-2.9, 2.9, 3)
        dq = rng.uniform(-1, 1, 3)
        tau = rng.uniform(-5, 5, 3)
        th, om, tm = ARM.joints_to_motors(q, dq, tau)
        assert th.shape == (5,)
        q2, dq2, tau2 = ARM.motors_to_joints(th, om, tm)
        np.testing.assert_allclose(q2, q, rtol=1e-15, atol=1e-15)
        np.testing.assert_allclose(dq2, dq, rtol=1e-15, atol=1e-15)
        np.testing.assert_allclose(tau2, tau, rtol=1e-14, atol=1e-15)


def test_slack_motors_are_refused():
    t = BwdTransmission(-270.4, slack_tolerance=0.01)
    with pytest.raises(LimitError, match="rope would slack"):
        t.actuator_to_joint((1.0, 1.05))


def test_fk_known_poses():
    assert ARM.fk([0, 0, 0]) == pytest.approx([0.0, 1.8, 0.0], abs=1e-15)
    x, y, phi = ARM.fk([math.pi / 2, 0, 0])
    assert (x, y, phi) == pytest.approx((-1.8, 0.0, math.pi / 2), abs=1e-12)
    x, y, phi = ARM.fk([0, math.pi / 2, -math.pi / 2])
    assert (x, y, phi) == pytest.approx((-0.6, 1.2, 0.0), abs=1e-12)


def test_fk_ik_round_trip_1e9():
    rng = np.random.default_rng(7)
    n = 0
    for _ in range(400):
        q = rng.uniform(-2.9, 2.9, 3)
        if abs(q[1]) < 1e-3:
            continue
        x, y, phi = ARM.fk(q)
        q2 = ARM.ik(x, y, phi, elbow=1 if q[1] > 0 else -1)
        np.testing.assert_allclose(ARM.fk(q2), [x, y, phi], atol=1e-9)
        ang = (q2 - q + math.pi) % (2 * math.pi) - math.pi
        np.testing.assert_allclose(ang, 0, atol=1e-9)
        n += 1
    assert n > 350


def test_ik_errors():
    with pytest.raises(GeometryError, match="out of reach"):
        ARM.ik(0.0, 2.5, 0.0)
    with pytest.raises(LimitError, match="joint 1"):
        ARM.ik(0.0, -1.8, math.pi)          # straight backwards needs q1 = 180 deg > 170
    with pytest.raises(ParameterError):
        ARM.ik(0.0, 1.0, 0.0, elbow=0)
    with pytest.raises(LimitError, match=r"joint 2 = 175.000 deg"):
        ARM.check_limits(np.radians([0, 175, 0]))


def test_config_errors(tmp_path):
    p = tmp_path / "a.toml"
    p.write_text("[arm]\nlink_lengths = [0.6, 0.6]\n")
    with pytest.raises(ConfigError, match="link_lengths"):
        load_arm_config(p)
    p.write_text("[arm]\nlink_lengths = [0.6, 0.6, 0.6]\n[joint1]\nkind='gear'\nreduction=2.0\n")
    with pytest.raises(ConfigError, match="kind"):
        load_arm_config(p)


def test_thesis_trajectory_labels_and_pure_rotations():
    tr = thesis_trajectory()
    assert [m.label for m in tr.motions] == ["transition", "rotation", "transition", "transition",
                                             "transition", "rotation"]
    # contiguous, increasing motion times; every sample labelled by its motion
    for a, b in zip(tr.motions, tr.motions[1:]):
        assert a.t_stop == pytest.approx(b.t_start) and a.t_stop > a.t_start
    assert set(tr.labels) == {"rotation", "transition"}
    for k, m in enumerate(tr.motions):
        sel = tr.motion == k
        assert np.all(tr.labels[sel] == m.label)
        assert tr.t[sel].min() >= m.t_start - 1e-9 and tr.t[sel].max() <= m.t_stop + 1e-9
        if m.label == "rotation":
            qs = tr.q[sel]
            moving = np.ptp(qs, axis=0) > 1e-12
            assert moving.tolist() == [False, False, True]          # one joint only
    rot1, rot2 = [m for m in tr.motions if m.label == "rotation"]
    q_r1 = tr.q[tr.motion == tr.motions.index(rot1)]
    assert math.degrees(q_r1[-1, 2]) == pytest.approx(160.0)
    assert math.degrees(q_r1[0, 2]) == pytest.approx(-160.0, abs=0.1)
    # the translation transition is a straight -Y line of 600 mm, heading kept
    k = [i for i, m in enumerate(tr.motions) if m.description.startswith("translate")][0]
    pose = tr.pose[tr.motion == k]
    p_before = tr.pose[np.where(tr.motion == k)[0][0] - 1]
    assert pose[-1, 1] - p_before[1] == pytest.approx(-0.6, abs=1e-9)
    np.testing.assert_allclose(pose[:, 0], p_before[0], atol=1e-9)
    np.testing.assert_allclose(pose[:, 2], p_before[2], atol=1e-9)


def test_start_previous_overlaps_views():
    plan = [Rotation(3, math.radians(-60), math.radians(60), math.radians(20)),
            Translation(0.0, -0.3),
            Rotation(3, "previous", math.radians(80), math.radians(20))]
    tr = design_trajectory(ARM, [0.0, 0.0, 0.0], plan, rate=20)
    rots = [i for i, m in enumerate(tr.motions) if m.label == "rotation"]
    first1 = np.where(tr.motion == rots[0])[0][0]
    h1 = tr.pose[first1 - 1, 2]         # samples of a motion lie in (t_start, t_stop]
    first2 = np.where(tr.motion == rots[1])[0][0]
    h2 = tr.pose[first2 - 1, 2]         # the pose the second rotation starts from
    assert h2 == pytest.approx(h1, abs=1e-9)


def test_trajectory_refuses_joint_limit():
    with pytest.raises(LimitError):
        design_trajectory(ARM, [0, 0, 0], [Rotation(3, 0.0, math.radians(175), 0.2)])
