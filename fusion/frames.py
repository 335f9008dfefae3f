"""The frame chain: sensor-frame points and directions to the world, with covariance.

Chain (configured in TOML, shipped under ``fusion/configs/``)::

    world (grating floor; x forward, y left, z up)
      -> robot base         pose (x, y, theta) on the floor
      -> winch exit         fixed offset (e_x, e_y) on the base
      -> cable              hanging vertically; the roller's paid-out length d (positive down)
      -> rotation unit      yaw psi about the vertical, sign s, zero psi_0
      -> sensor             fixed mount: offset m and rotation R_m in the rotation-unit frame
      -> elements           ``ultrasound.array`` positions in the sensor frame

A sensor-frame point p maps to

    w = [x, y, z_0 - d] + R_z(theta) [e_x, e_y, 0] + R_z(phi) (m + R_m p),
    phi = theta + psi_0 + s psi.

Its covariance is ``J C J^T`` with ``J = dw / d(x, y, theta, d, psi)`` (3 x 5) and ``C`` the
block-diagonal of the pose covariance (3 x 3), the depth variance and the angle variance
(first-order propagation; :mod:`tests.test_fusion_frames` checks it against Monte Carlo).

Leading dimensions of ``pose`` (..., 3), ``depth`` (...), ``angle`` (...) and the points
(..., 3) broadcast against each other, so one pose serves a whole image and a stack of poses
serves a stack of images.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from ultrasound.validate import finite_array, points as _points
from ultrasound.array import load_probe
from ultrasound.config import TomlChecker, read_toml, shipped_names
from ultrasound.errors import ConfigError, ShapeError

__all__ = ["FrameChain", "load_frame_chain", "available_frame_chains", "config_dir"]


def config_dir() -> Path:
    """Folder of the shipped frame-chain configurations."""
    return Path(__file__).resolve().parent / "configs"


def available_frame_chains() -> list[str]:
    """Names of the shipped frame chains (file stems)."""
    return shipped_names(config_dir())


def _pose(pose):
    p = finite_array("pose", pose, dtype=np.float64)
    if p.ndim < 1 or p.shape[-1] != 3:
        raise ShapeError(f"pose must have shape (..., 3) (x, y in m, theta in rad), got {p.shape}")
    return p


def _cov3(name, c):
    c = finite_array(name, c, dtype=np.float64)
    if c.ndim < 2 or c.shape[-2:] != (3, 3):
        raise ShapeError(f"{name} must have shape (..., 3, 3), got {c.shape}")
    return c


@dataclass(frozen=True)
class FrameChain:
    """The configured chain world -> base -> winch exit -> cable -> rotation unit -> sensor.

    Use :func:`load_frame_chain` to read one from TOML. All lengths in m, angles in rad.

    Attributes
    ----------
    exit_offset : tuple (2,)
        Cable exit on the base (base x forward, y left).
    zero_z : float
        World z of the rotation-unit reference point at zero paid-out length.
    yaw_sign : int
        +1: positive rotation-unit angle is counter-clockwise seen from above; -1: clockwise.
    yaw_zero : float
        Sensor yaw relative to the base x axis at rotation-unit angle 0.
    mount_offset : tuple (3,)
        Sensor origin in the rotation-unit frame.
    mount_rotation : ndarray (3, 3)
        Columns: the sensor X, Y, Z axes in the rotation-unit frame.
    probe_name : str
        Probe whose element positions :meth:`elements_world` places.
    where : str
        Where the configuration came from (for messages).
    """

    exit_offset: tuple
    zero_z: float
    yaw_sign: int
    yaw_zero: float
    mount_offset: tuple
    mount_rotation: np.ndarray
    probe_name: str = "rhinous-dual-4mhz"
    where: str = "<code>"

    def __post_init__(self):
        r = np.asarray(self.mount_rotation, float)
        if r.shape != (3, 3) or not np.allclose(r.T @ r, np.eye(3), atol=1e-9) or np.linalg.det(r) < 0:
            raise ConfigError(f"{self.where}: the sensor mount rotation must be a proper rotation matrix, got {r}")
        if self.yaw_sign not in (1, -1):
            raise ConfigError(f"{self.where}: [rotation] sign = {self.yaw_sign!r} must be 1 or -1")
        object.__setattr__(self, "mount_rotation", r)

    @cached_property
    def probe(self):
        """The probe (``ultrasound.array``) named in the configuration."""
        return load_probe(self.probe_name)

    # ------------------------------------------------------------------ the chain
    def _parts(self, pose, depth, angle):
        pose = _pose(pose)
        d = finite_array("depth", depth, dtype=np.float64)
        a = finite_array("angle", angle, dtype=np.float64)
        th = pose[..., 2]
        phi = th + self.yaw_zero + self.yaw_sign * a
        ct, st = np.cos(th), np.sin(th)
        ex, ey = self.exit_offset
        # cable end (rotation-unit reference point) in the world
        ox = pose[..., 0] + ct * ex - st * ey
        oy = pose[..., 1] + st * ex + ct * ey
        oz = self.zero_z - d
        return np.broadcast_arrays(ox, oy, oz, phi, pose[..., 0], pose[..., 1])

    def sensor_pose(self, pose, depth, angle):
        """World position of the sensor origin (..., 3) and its axes as columns (..., 3, 3).

        Example
        -------
        >>> fc = load_frame_chain()
        >>> o, R = fc.sensor_pose([1.0, 2.0, 0.0], 0.5, 0.0)
        >>> [round(float(v), 3) for v in o], [round(float(v), 3) for v in R[:, 0]]
        ([1.3, 2.0, -0.56], [1.0, 0.0, 0.0])
        """
        ox, oy, oz, phi, _, _ = self._parts(pose, depth, angle)
        c, s = np.cos(phi), np.sin(phi)
        rz = np.zeros(phi.shape + (3, 3))
        rz[..., 0, 0], rz[..., 0, 1], rz[..., 1, 0], rz[..., 1, 1], rz[..., 2, 2] = c, -s, s, c, 1.0
        m = np.asarray(self.mount_offset, float)
        origin = np.stack([ox, oy, oz], axis=-1) + rz @ m
        return origin, rz @ self.mount_rotation

    def _q(self, pts):
        return np.asarray(self.mount_offset, float) + pts @ self.mount_rotation.T

    def to_world(self, points, pose, depth, angle) -> np.ndarray:
        """Map sensor-frame points (..., 3) to the world frame (..., 3), m.

        Parameters
        ----------
        points : array_like (..., 3)
            Sensor-frame positions, m (X range, Y upper array, Z lower array).
        pose : array_like (..., 3)
            Base pose x, y (m), theta (rad) in the world.
        depth : float or array_like (...)
            Paid-out cable length (roller), m, positive down.
        angle : float or array_like (...)
            Rotation-unit angle, rad.

        Example
        -------
        >>> fc = load_frame_chain()
        >>> w = fc.to_world([0.05, 0.0, 0.0], [0.0, 0.0, np.pi / 2], 1.0, 0.0)
        >>> [round(float(v), 3) for v in w]          # base turned left: the range axis points +y
        [0.0, 0.35, -1.06]
        """
        p = _points("points", points)
        q = self._q(p)
        ox, oy, oz, phi, _, _ = self._parts(pose, depth, angle)
        c, s = np.cos(phi), np.sin(phi)
        return np.stack([ox + c * q[..., 0] - s * q[..., 1], oy + s * q[..., 0] + c * q[..., 1],
                         oz + q[..., 2]], axis=-1)

    def to_sensor(self, world_points, pose, depth, angle) -> np.ndarray:
        """Inverse of :meth:`to_world`: world points (..., 3) in the sensor frame (..., 3), m.

        Example
        -------
        >>> fc = load_frame_chain()
        >>> p = np.array([0.04, 0.01, -0.002])
        >>> w = fc.to_world(p, [0.2, -0.1, 0.4], 0.8, 1.1)
        >>> bool(np.allclose(fc.to_sensor(w, [0.2, -0.1, 0.4], 0.8, 1.1), p))
        True
        """
        w = _points("world_points", world_points)
        origin, r = self.sensor_pose(pose, depth, angle)
        return np.einsum("...ji,...j->...i", r, w - origin)

    def directions_to_world(self, directions, pose, depth, angle) -> np.ndarray:
        """Rotate sensor-frame directions (..., 3) into the world (no translation)."""
        d = _points("directions", directions)
        _, _, _, phi, _, _ = self._parts(pose, depth, angle)
        q = d @ self.mount_rotation.T
        c, s = np.cos(phi), np.sin(phi)
        return np.stack([c * q[..., 0] - s * q[..., 1], s * q[..., 0] + c * q[..., 1],
                         np.broadcast_to(q[..., 2], np.broadcast_shapes(q[..., 2].shape, phi.shape))], axis=-1)

    def jacobian(self, points, pose, depth, angle) -> np.ndarray:
        """``d world / d (x, y, theta, depth, angle)`` for each point: (..., 3, 5)."""
        p = _points("points", points)
        q = self._q(p)
        ox, oy, oz, phi, x, y = self._parts(pose, depth, angle)
        c, s = np.cos(phi), np.sin(phi)
        rqx = c * q[..., 0] - s * q[..., 1]            # R_z(phi) q, horizontal part
        rqy = s * q[..., 0] + c * q[..., 1]
        shape = np.broadcast_shapes(rqx.shape, ox.shape)
        j = np.zeros(shape + (3, 5))
        j[..., 0, 0] = 1.0
        j[..., 1, 1] = 1.0
        j[..., 0, 2] = -(oy - y) - rqy
        j[..., 1, 2] = (ox - x) + rqx
        j[..., 2, 3] = -1.0
        j[..., 0, 4] = -self.yaw_sign * rqy
        j[..., 1, 4] = self.yaw_sign * rqx
        return j

    def to_world_cov(self, points, pose, depth, angle, *, pose_cov=None, depth_var=0.0, angle_var=0.0):
        """World positions (..., 3) and their covariance (..., 3, 3), m and m^2.

        Parameters
        ----------
        points, pose, depth, angle
            As in :meth:`to_world`.
        pose_cov : array_like (..., 3, 3), optional
            Covariance of (x, y, theta): m^2, m rad, rad^2. Zero if omitted.
        depth_var : float or array_like (...)
            Variance of the paid-out length, m^2.
        angle_var : float or array_like (...)
            Variance of the rotation-unit angle, rad^2.

        Example
        -------
        >>> fc = load_frame_chain()
        >>> w, c = fc.to_world_cov([0.1, 0, 0], [0, 0, 0], 1.0, 0.0, depth_var=1e-6, angle_var=1e-4)
        >>> round(float(c[2, 2]), 9), round(float(c[1, 1]), 9)     # depth -> z; angle -> y at 0.1 m
        (1e-06, 1e-06)
        """
        w = self.to_world(points, pose, depth, angle)
        j = self.jacobian(points, pose, depth, angle)
        dv = finite_array("depth_var", depth_var, dtype=np.float64)
        av = finite_array("angle_var", angle_var, dtype=np.float64)
        if np.any(dv < 0) or np.any(av < 0):
            raise ShapeError("depth_var and angle_var must be >= 0 (variances, m^2 and rad^2)")
        pc = np.zeros((3, 3)) if pose_cov is None else _cov3("pose_cov", pose_cov)
        shape = np.broadcast_shapes(j.shape[:-2], pc.shape[:-2], dv.shape, av.shape)
        c = np.zeros(shape + (5, 5))
        c[..., :3, :3] = pc
        c[..., 3, 3] = dv
        c[..., 4, 4] = av
        cov = j @ c @ np.swapaxes(j, -1, -2)
        return w, 0.5 * (cov + np.swapaxes(cov, -1, -2))

    def place(self, points, state):
        """World positions and covariances of sensor-frame points measured at ``state``
        (a :class:`fusion.timebase.RigState`): :meth:`to_world_cov` with its fields.

        ``points`` (..., 3) broadcast against the state's leading dimensions.
        """
        return self.to_world_cov(points, state.pose, state.depth, state.angle, pose_cov=state.pose_cov,
                                 depth_var=state.depth_var, angle_var=state.angle_var)

    def directions_to_world_cov(self, directions, pose, depth, angle, *, pose_cov=None, angle_var=0.0):
        """World unit directions (..., 3) and their covariance (..., 3, 3) from the heading and
        rotation-unit uncertainty: ``(var_theta + var_angle) v v^T`` with ``v = e_z x d``."""
        d = self.directions_to_world(directions, pose, depth, angle)
        vth = 0.0 if pose_cov is None else _cov3("pose_cov", pose_cov)[..., 2, 2]
        var = np.asarray(vth, float) + finite_array("angle_var", angle_var, dtype=np.float64)
        v = np.stack([-d[..., 1], d[..., 0], np.zeros_like(d[..., 0])], axis=-1)
        return d, var[..., None, None] * v[..., :, None] * v[..., None, :]

    def elements_world(self, pose, depth, angle, subarray: str | None = None) -> np.ndarray:
        """World positions of the probe's elements (n_el, 3) (all channels, or one sub-array)."""
        pr = self.probe
        pos = pr.positions if subarray is None else pr.subarray(subarray).positions
        return self.to_world(pos, np.asarray(pose, float)[..., None, :], np.asarray(depth, float)[..., None],
                             np.asarray(angle, float)[..., None])


def load_frame_chain(name_or_path="rhinous2-frames") -> FrameChain:
    """Read a frame chain from a shipped name or a TOML path, checking every value.

    Example
    -------
    >>> fc = load_frame_chain()
    >>> fc.exit_offset, fc.yaw_sign, fc.probe.n_channels
    ((0.3, 0.0), -1, 14)
    """
    s = str(name_or_path)
    doc, where = read_toml(s, config_dir(), what="frame chain", label=f"fusion/configs/{s}.toml")
    ck = TomlChecker(where)
    ck.known(doc, "", {"frames", "winch_exit", "cable", "rotation", "sensor"})
    fr, ex, cb, ro, se = (ck.table(doc, t) for t in ("frames", "winch_exit", "cable", "rotation", "sensor"))
    ck.known(fr, "frames", {"probe"})
    ck.known(ex, "winch_exit", {"offset_x", "offset_y"})
    ck.known(cb, "cable", {"zero_z"})
    ck.known(ro, "rotation", {"sign", "zero"})
    ck.known(se, "sensor", {"offset", "x_axis", "z_axis"})
    probe = ck.string(fr, "frames", "probe", default="rhinous-dual-4mhz")
    try:
        load_probe(probe)
    except ConfigError as exc:
        raise ConfigError(f"{where}: [frames] probe = {probe!r}: {exc}") from None
    exit_offset = (ck.number(ex, "winch_exit", "offset_x", float, -5.0, 5.0, unit="m"),
                   ck.number(ex, "winch_exit", "offset_y", float, -5.0, 5.0, unit="m"))
    zero_z = ck.number(cb, "cable", "zero_z", float, -10.0, 10.0, 0.0, "m")
    sign = ck.number(ro, "rotation", "sign", int, -1, 1, 1)
    if sign == 0:
        raise ConfigError(f"{where}: [rotation] sign = 0 must be 1 or -1")
    zero = ck.number(ro, "rotation", "zero", float, -2 * np.pi, 2 * np.pi, 0.0, "rad")
    off = ck.vec3(se, "sensor", "offset", lim=5.0)
    xa = np.array(ck.vec3(se, "sensor", "x_axis", lim=1.0 + 1e-9))
    za = np.array(ck.vec3(se, "sensor", "z_axis", lim=1.0 + 1e-9))
    if abs(np.linalg.norm(xa) - 1) > 1e-6 or abs(np.linalg.norm(za) - 1) > 1e-6 or abs(xa @ za) > 1e-6:
        raise ConfigError(f"{where}: [sensor] x_axis = {xa.tolist()} and z_axis = {za.tolist()} must be "
                          "orthogonal unit vectors")
    rot = np.column_stack([xa, np.cross(za, xa), za])
    return FrameChain(exit_offset=exit_offset, zero_z=zero_z, yaw_sign=sign, yaw_zero=zero,
                      mount_offset=tuple(off), mount_rotation=rot, probe_name=probe, where=where)
