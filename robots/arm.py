"""BWD wire-driven arm: tendon transmissions, kinematics of the 3-DoF horizontal arm, and
the chapter-5 trajectory design for image datasets.

Transmissions (thesis Appendix B). Joint 1 is a *simple* transmission (one motor,
timing belt): ``theta_m = r theta_j``. Joints 2 and 3 are *BWD* transmissions: two motors
on antagonistic tendons, one winding and one feeding,

    theta_j = (D_motor / D_joint) (theta_mw + theta_mf),     D_motor / D_joint = 1 / r,

with ``r = -270.4`` as configured in the thesis. Winding and feeding are kept equal
(``theta_mw = theta_mf = r theta_j / 2``) so the ropes never slack; motor angles that
disagree by more than ``slack_tolerance`` are refused. Torques follow from virtual work.

Kinematics. All joints turn about vertical axes; angles are CCW, the arm points along +Y
(from the base toward the end effector, as in the thesis' chapter 5 frame) when all joint
angles are 0. The end-effector heading ``phi = q1 + q2 + q3`` is measured from +Y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ultrasound.validate import positive
from ultrasound.config import TomlChecker
from ultrasound.errors import ConfigError, GeometryError, ParameterError

from .config import load_config
from .errors import LimitError

__all__ = ["SimpleTransmission", "BwdTransmission", "ArmConfig", "load_arm_config", "BwdArm",
           "Rotation", "Translation", "Motion", "Trajectory", "design_trajectory", "thesis_trajectory"]


@dataclass(frozen=True)
class SimpleTransmission:
    """One motor, one joint: ``theta_m = reduction * theta_j`` (ROS SimpleTransmission)."""

    reduction: float

    n_actuators = 1

    def joint_to_actuator(self, q: float, dq: float = 0.0, tau: float = 0.0):
        """((theta_m,), (omega_m,), (tau_m,)) for a joint position, velocity, torque."""
        r = self.reduction
        return (r * q,), (r * dq,), (tau / r,)

    def actuator_to_joint(self, theta, omega=(0.0,), tau=(0.0,)):
        """(theta_j, omega_j, tau_j) from the motor's."""
        r = self.reduction
        return theta[0] / r, omega[0] / r, tau[0] * r


@dataclass(frozen=True)
class BwdTransmission:
    """Antagonistic tendon pair: ``theta_j = (theta_mw + theta_mf) / reduction``.

    Example
    -------
    >>> t = BwdTransmission(-270.4)
    >>> (mw, mf), _, _ = t.joint_to_actuator(0.1)
    >>> round(mw, 6), round(mf, 6), round(t.actuator_to_joint((mw, mf))[0], 12)
    (-13.52, -13.52, 0.1)
    """

    reduction: float
    slack_tolerance: float = 0.01

    n_actuators = 2

    def joint_to_actuator(self, q: float, dq: float = 0.0, tau: float = 0.0):
        """((theta_mw, theta_mf), (omega_mw, omega_mf), (tau_mw, tau_mf)): equal winding and feeding."""
        r = self.reduction
        th = r * q / 2.0
        om = r * dq / 2.0
        tm = tau / r
        return (th, th), (om, om), (tm, tm)

    def actuator_to_joint(self, theta, omega=(0.0, 0.0), tau=(0.0, 0.0)):
        """(theta_j, omega_j, tau_j); :class:`LimitError` if the two motors disagree (slack rope)."""
        mw, mf = float(theta[0]), float(theta[1])
        if abs(mw - mf) > self.slack_tolerance:
            raise LimitError(f"BWD motors disagree: winding {mw:.4f} rad vs feeding {mf:.4f} rad "
                             f"(|difference| {abs(mw - mf):.4f} > slack tolerance {self.slack_tolerance} rad): "
                             "a rope would slack")
        r = self.reduction
        return (mw + mf) / r, (omega[0] + omega[1]) / r, r * (tau[0] + tau[1]) / 2.0


@dataclass(frozen=True)
class ArmConfig:
    link_lengths: tuple = (0.6, 0.6, 0.6)
    joint_limits: tuple = ((-170.0, 170.0),) * 3          # deg
    transmissions: tuple = field(default_factory=lambda: (SimpleTransmission(100.0), BwdTransmission(-270.4),
                                                          BwdTransmission(-270.4)))
    motor_counts_per_rev: int = 2048

    @property
    def limits_rad(self) -> np.ndarray:
        return np.radians(np.asarray(self.joint_limits, float))


def load_arm_config(name_or_path="bwd-arm") -> ArmConfig:
    """Read ``[arm]`` and ``[joint1..3]``, checking every value.

    Example
    -------
    >>> cfg = load_arm_config()
    >>> cfg.link_lengths, cfg.transmissions[1].reduction
    ((0.6, 0.6, 0.6), -270.4)
    """
    doc, where = load_config(name_or_path)
    a = doc.get("arm")
    if not isinstance(a, dict):
        raise ConfigError(f"{where}: missing the [arm] table")
    ck = TomlChecker(where)
    ck.known(doc, "", {"arm", "joint1", "joint2", "joint3"})
    ck.known(a, "arm", {"link_lengths", "joint_limits", "slack_tolerance", "motor_counts_per_rev"})
    links = a.get("link_lengths")
    if (not isinstance(links, list) or len(links) != 3
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and 0.01 <= v <= 10 for v in links)):
        raise ConfigError(f"{where}: link_lengths = {links!r} must be 3 numbers in [0.01, 10] m")
    lim = a.get("joint_limits", [[-170.0, 170.0]] * 3)
    try:
        lim_t = tuple((float(lo), float(hi)) for lo, hi in lim)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: joint_limits = {lim!r} must be 3 pairs [lo, hi] in deg") from None
    if len(lim_t) != 3 or not all(-360.0 <= lo < hi <= 360.0 for lo, hi in lim_t):
        raise ConfigError(f"{where}: joint_limits = {lim!r} must be 3 pairs with -360 <= lo < hi <= 360 deg")
    ck = TomlChecker(where)
    slack = ck.number(a, "arm", "slack_tolerance", float, 1e-6, 10.0, 0.01, "rad")
    trans = []
    for j in (1, 2, 3):
        t = doc.get(f"joint{j}")
        w = f"{where} [joint{j}]"
        if not isinstance(t, dict):
            raise ConfigError(f"{where}: missing the [joint{j}] table")
        ck.known(t, f"joint{j}", {"kind", "reduction"})
        r = ck.number(t, f"joint{j}", "reduction", float, -1e5, 1e5)
        if abs(r) < 1e-6:
            raise ConfigError(f"{w}: reduction = {r} must not be 0")
        kind = t.get("kind")
        if kind == "simple":
            trans.append(SimpleTransmission(r))
        elif kind == "bwd":
            trans.append(BwdTransmission(r, slack))
        else:
            raise ConfigError(f"{w}: kind = {kind!r} must be 'simple' or 'bwd'")
    return ArmConfig(tuple(float(v) for v in links), lim_t, tuple(trans),
                     ck.number(a, "arm", "motor_counts_per_rev", int, 1, 1 << 24, 2048))


def _rot90(x, y):
    """Arm frame (zero pose along +Y) -> standard planar frame (zero pose along +x')."""
    return y, -x


class BwdArm:
    """Kinematics and joint/motor conversions of the 3-DoF horizontal BWD arm.

    Example
    -------
    >>> arm = BwdArm(load_arm_config())
    >>> [round(float(v), 9) + 0.0 for v in arm.fk([0, 0, 0])]
    [0.0, 1.8, 0.0]
    >>> q = arm.ik(0.3, 1.2, 0.2); [round(float(v), 9) + 0.0 for v in arm.fk(q)]
    [0.3, 1.2, 0.2]
    """

    def __init__(self, config: ArmConfig):
        self.cfg = config
        self.L = np.asarray(config.link_lengths, float)

    # --- limits and conversions -------------------------------------------------------------
    def check_limits(self, q) -> np.ndarray:
        q = np.asarray(q, float)
        if q.shape != (3,) or not np.all(np.isfinite(q)):
            raise ParameterError(f"joint angles must be 3 finite numbers (rad), got {q!r}")
        lim = self.cfg.limits_rad
        bad = [(i + 1, math.degrees(q[i]), *self.cfg.joint_limits[i]) for i in range(3)
               if not lim[i, 0] - 1e-12 <= q[i] <= lim[i, 1] + 1e-12]
        if bad:
            j, v, lo, hi = bad[0]
            raise LimitError(f"joint {j} = {v:.3f} deg is outside its limits [{lo:g}, {hi:g}] deg")
        return q

    def joints_to_motors(self, q, dq=(0.0, 0.0, 0.0), tau=(0.0, 0.0, 0.0)):
        """Motor angles, speeds and torques (5 each: m1, m2w, m2f, m3w, m3f) in rad, rad/s, N m."""
        th, om, tm = [], [], []
        for t, qj, dqj, tj in zip(self.cfg.transmissions, q, dq, tau):
            a, b, c = t.joint_to_actuator(float(qj), float(dqj), float(tj))
            th += a
            om += b
            tm += c
        return np.array(th), np.array(om), np.array(tm)

    def motors_to_joints(self, theta, omega=None, tau=None):
        """Joint angles, speeds and torques from the 5 motor values (slack checked)."""
        theta = np.asarray(theta, float)
        n = sum(t.n_actuators for t in self.cfg.transmissions)
        if theta.shape != (n,):
            raise ParameterError(f"motor angles must have shape ({n},), got {theta.shape}")
        omega = np.zeros(n) if omega is None else np.asarray(omega, float)
        tau = np.zeros(n) if tau is None else np.asarray(tau, float)
        q, dq, tq, k = [], [], [], 0
        for t in self.cfg.transmissions:
            s = slice(k, k + t.n_actuators)
            a, b, c = t.actuator_to_joint(theta[s], omega[s], tau[s])
            q.append(a)
            dq.append(b)
            tq.append(c)
            k += t.n_actuators
        return np.array(q), np.array(dq), np.array(tq)

    def motors_to_counts(self, theta) -> np.ndarray:
        """Motor angles (rad) -> encoder quadrature counts (rounded)."""
        return np.round(np.asarray(theta, float) * self.cfg.motor_counts_per_rev / (2 * math.pi)).astype(np.int64)

    # --- kinematics ------------------------------------------------------------------------------
    def joint_positions(self, q) -> np.ndarray:
        """(4, 2) positions of the base, joint 2, joint 3 and the end effector (m)."""
        q = np.asarray(q, float)
        phi = np.cumsum(q)
        steps = np.stack([-self.L * np.sin(phi), self.L * np.cos(phi)], axis=1)
        return np.vstack([np.zeros(2), np.cumsum(steps, axis=0)])

    def fk(self, q) -> np.ndarray:
        """End-effector pose ``(x, y, phi)`` (m, m, rad) for joint angles ``q`` (rad)."""
        q = np.asarray(q, float)
        p = self.joint_positions(q)[-1]
        return np.array([p[0], p[1], float(np.sum(q))])

    def ik(self, x: float, y: float, phi: float, elbow: int = 1, check: bool = True) -> np.ndarray:
        """Joint angles reaching pose ``(x, y, phi)``; ``elbow = +1 / -1`` picks the branch.

        Raises :class:`GeometryError` when the wrist is out of reach, :class:`LimitError`
        when the solution breaks a joint limit.
        """
        if elbow not in (1, -1):
            raise ParameterError(f"elbow = {elbow!r} must be +1 or -1")
        L1, L2, L3 = self.L
        wx, wy = x + L3 * math.sin(phi), y - L3 * math.cos(phi)
        u, v = _rot90(wx, wy)
        d2 = u * u + v * v
        c2 = (d2 - L1 * L1 - L2 * L2) / (2 * L1 * L2)
        if c2 > 1 + 1e-12 or c2 < -1 - 1e-12:
            raise GeometryError(f"pose ({x:.4f}, {y:.4f}) m, phi {math.degrees(phi):.2f} deg is out of reach: "
                                f"wrist at {math.sqrt(d2):.4f} m, reachable [{abs(L1 - L2):.4f}, {L1 + L2:.4f}] m")
        c2 = max(-1.0, min(1.0, c2))
        q2 = elbow * math.acos(c2)
        q1 = math.atan2(v, u) - math.atan2(L2 * math.sin(q2), L1 + L2 * math.cos(q2))
        q1 = (q1 + math.pi) % (2 * math.pi) - math.pi
        q3 = phi - q1 - q2
        q3 = (q3 + math.pi) % (2 * math.pi) - math.pi
        q = np.array([q1, q2, q3])
        return self.check_limits(q) if check else q


# --- trajectory design (chapter 5) ------------------------------------------------------------

@dataclass(frozen=True)
class Rotation:
    """A pure single-joint rotation from ``start`` to ``stop`` (rad) at ``speed`` rad/s.

    ``start = "previous"`` orients the first view of this rotation like the first view of
    the previous rotation (same end-effector heading), so the two overlap.
    """

    joint: int
    start: float | str
    stop: float
    speed: float


@dataclass(frozen=True)
class Translation:
    """A rapid Cartesian move of the end effector by ``(dx, dy)`` m, heading kept (a transition)."""

    dx: float
    dy: float


@dataclass(frozen=True)
class Motion:
    """One labelled motion: ``label`` is "rotation" or "transition"."""

    label: str
    description: str
    t_start: float
    t_stop: float
    joint: int | None


@dataclass
class Trajectory:
    """Samples ``t`` (n,), ``q`` (n, 3), ``pose`` (n, 3: x, y, phi), ``labels`` (n,), ``motion`` (n,) index.

    The samples of motion ``k`` are those with ``motion == k``; they lie in
    ``(t_start, t_stop]`` (the sample at ``t_start`` ends the previous motion; sample 0,
    the start pose, is given to the first motion).
    """

    t: np.ndarray
    q: np.ndarray
    pose: np.ndarray
    labels: np.ndarray
    motion: np.ndarray
    motions: list

    def as_dict(self) -> dict:
        return {"duration_s": float(self.t[-1]) if len(self.t) else 0.0, "n_samples": int(len(self.t)),
                "motions": [m.__dict__ for m in self.motions]}


def _profile(distance: float, vmax: float, acc: float, rate: float) -> np.ndarray:
    """Fractions 0..1 along a trapezoidal (or triangular) profile, sampled at ``rate`` Hz."""
    D = abs(distance)
    if D == 0:
        return np.array([1.0])
    ta = vmax / acc
    if acc * ta * ta >= D:        # triangular
        ta = math.sqrt(D / acc)
        vmax = acc * ta
        T = 2 * ta
    else:
        T = 2 * ta + (D - acc * ta * ta) / vmax
    n = max(1, int(math.ceil(T * rate)))
    t = np.linspace(0, T, n + 1)[1:]
    s = np.where(t < ta, 0.5 * acc * t ** 2,
                 np.where(t <= T - ta, 0.5 * acc * ta ** 2 + vmax * (t - ta),
                          D - 0.5 * acc * (T - t) ** 2))
    return np.clip(s / D, 0.0, 1.0)


def design_trajectory(arm: BwdArm, q0, plan, *, rate: float = 50.0, rapid_speed: float = math.radians(30.0),
                      rapid_linear_speed: float = 0.1, acceleration: float = math.radians(60.0),
                      linear_acceleration: float = 0.2, recentre: bool = True) -> Trajectory:
    """Overlapping pure single-joint rotations joined by rapid transitions, every sample labelled.

    Parameters
    ----------
    arm : BwdArm
    q0 : (3,) joint angles at the start (rad)
    plan : sequence of Rotation and Translation
        Rotations are recorded; before each, the rotating joint moves rapidly to its start
        angle (transition); after each rotation followed by a translation, the joint first
        returns to 0 (``recentre``), then the end effector translates in a straight line
        (transition, IK on the elbow branch of the present pose).
    rate : float
        Sample rate, Hz.

    Returns
    -------
    Trajectory

    Example
    -------
    >>> tr = thesis_trajectory()
    >>> [m.label for m in tr.motions]
    ['transition', 'rotation', 'transition', 'transition', 'transition', 'rotation']
    """
    rate = positive("rate", rate, "Hz")
    q = arm.check_limits(q0).copy()
    ts, qs, labels, idx = [np.zeros(1)], [q[None, :].copy()], ["transition"], [0]
    motions: list[Motion] = []
    t = 0.0
    first_heading = None

    def add(label, desc, joint, fracs, q_of):
        nonlocal t, q
        t_start = t
        k = len(motions)
        n = len(fracs)
        dt = 1.0 / rate
        for i, f in enumerate(fracs):
            qq = q_of(f)
            qs.append(qq[None, :])
            ts.append(np.array([t + (i + 1) * dt]))
            labels.append(label)
            idx.append(k)
        t = t + n * dt
        q = qs[-1][0].copy()
        motions.append(Motion(label, desc, round(t_start, 9), round(t, 9), joint))

    def rotate(joint, target, speed, label, desc):
        j = joint - 1
        start_q = q.copy()
        dist = target - start_q[j]
        if abs(dist) < 1e-12:
            return
        fr = _profile(dist, speed, acceleration, rate)

        def q_of(f):
            qq = start_q.copy()
            qq[j] = start_q[j] + f * dist
            return qq
        arm.check_limits(q_of(1.0))
        add(label, desc, joint, fr, q_of)

    prev_start_heading = None
    for step in plan:
        if isinstance(step, Rotation):
            if step.joint not in (1, 2, 3):
                raise ParameterError(f"rotation joint = {step.joint!r} must be 1, 2 or 3")
            speed = positive("rotation speed", step.speed, "rad/s")
            if step.start == "previous":
                if prev_start_heading is None:
                    raise ParameterError("start='previous' needs an earlier rotation")
                others = float(np.sum(q)) - q[step.joint - 1]
                start = float(np.arctan2(np.sin(prev_start_heading - others), np.cos(prev_start_heading - others)))
            else:
                start = float(step.start)
            rotate(step.joint, start, rapid_speed, "transition", f"J{step.joint} to rotation start")
            prev_start_heading = float(np.sum(q))
            if first_heading is None:
                first_heading = prev_start_heading
            rotate(step.joint, float(step.stop), speed, "rotation",
                   f"J{step.joint} {math.degrees(start):.1f} -> {math.degrees(step.stop):.1f} deg")
            last_joint = step.joint
        elif isinstance(step, Translation):
            if recentre and motions and motions[-1].label == "rotation":
                rotate(last_joint, 0.0, rapid_speed, "transition", f"J{last_joint} back to centre")
            p0 = arm.fk(q)
            dist = math.hypot(step.dx, step.dy)
            if dist == 0:
                continue
            fr = _profile(dist, rapid_linear_speed, linear_acceleration, rate)
            elbow = 1 if q[1] >= 0 else -1
            arm.ik(p0[0] + step.dx, p0[1] + step.dy, p0[2], elbow)     # end pose reachable and in limits

            def q_of(f, p0=p0, step=step, elbow=elbow):
                return arm.ik(p0[0] + f * step.dx, p0[1] + f * step.dy, p0[2], elbow)
            add("transition", f"translate ({step.dx:+.3f}, {step.dy:+.3f}) m", None, fr, q_of)
        else:
            raise ParameterError(f"plan steps must be Rotation or Translation, got {step!r}")
    q_all = np.vstack(qs)
    pose = np.array([arm.fk(qq) for qq in q_all])
    motion = np.array(idx)
    return Trajectory(np.concatenate(ts), q_all, pose, np.array(labels), motion, motions)


def thesis_trajectory(arm: BwdArm | None = None, *, rotation_speed: float = math.radians(10.0),
                      rate: float = 20.0) -> Trajectory:
    """The chapter-5 design: J3 -160 -> +160 deg; J3 to centre, -Y 600 mm, J3 to start; J3 -90 -> +90 deg.

    Angular speeds are not given in the text available here; 10 deg/s for the rotations
    and 30 deg/s / 0.1 m/s for the transitions are this project's choices.
    """
    arm = arm or BwdArm(load_arm_config())
    plan = [Rotation(3, math.radians(-160), math.radians(160), rotation_speed),
            Translation(0.0, -0.6),
            Rotation(3, math.radians(-90), math.radians(90), rotation_speed)]
    return design_trajectory(arm, [0.0, 0.0, 0.0], plan, rate=rate)
