"""The simulated tank survey behind ``rhinous demo``: scene, robot drive, winch, acquisition, recording.

(About 810 lines: the simulated rig, its 2-D drive, the acquisitions and the adaptive plan's
on-line leak map share the survey's state; the scenario file moved to ``scenario.py``. The live
mapping (about 120 lines) could become its own module when the debris issue adds its planner.)

:func:`run_survey` plays a survey configured in TOML (``fusion/configs/demo/survey.toml``;
:func:`load_survey`) on the project's simulated robots and writes a real recording with
:class:`acquisition.Recorder`, plus the ground truth beside it:

* the scene in the world frame (the grating floor, x forward, y left, z up; origin at the
  robot's start pose): a tank with an outlet at the centre of its bottom through which
  ``q`` m^3/s leave (:class:`ultrasound.simulate.WallSink` plus the pump's uniform return
  current), and a rugged slug (:func:`ultrasound.simulate.debris_slug`) resting on the floor;
* the robot (:class:`robots.sim.BaseSim`, emulated EPOS2 drives, real odometry) drives on the
  grating to each station; a VO-like pose stream (distance scale error, heading random walk,
  white noise, growing covariance) is derived from its true path;
* at each station the rotation unit aligns the sensor with the lattice opening and the winch
  lowers it (:func:`robots.winch.lower_through_lattice` on :class:`robots.sim.WinchSim`);
  below the grating the sensor turns to each survey yaw and depth and acquires, through the
  simulated pulser-receiver :class:`acquisition.SimulatedArrayDevice`, UVP pulse ensembles
  (one measurement line per steering angle, :meth:`~acquisition.SimulatedArrayDevice.fire_ensemble`
  with the flow field carried into the sensor frame) and full-matrix captures for TFM
  (:meth:`~acquisition.SimulatedArrayDevice.capture_fmc` of the slug's surface within the
  sub-array's insonified slice), then it comes back up before the robot moves on; the device
  applies its receiver gain (``gain_db`` for UVP, ``fmc_gain_db`` for FMC; full scale
  :data:`FULL_SCALE` simulator units at 0 dB) and int16 quantisation, and stamps the records;
* every record carries the host monotonic time (simulated: ``HOST_T0_NS`` + simulated time);
  the RF records also carry the pulser's own clock (offset and drift) and arrive with a
  random transport delay.

Streams (payloads; all with units in the stream attributes):

``uvp_rf``          int16 (7, n) counts, one record per pulse; metadata: acquisition index,
                    pulse, sub-array, steering angle, gates, counts scale (simulator units
                    per count) and the device's transmit law, gain and clipped samples.
``fmc``             int16 (7, 7, n) counts, one full-matrix capture per record (metadata
                    as above, plus the number of surface samples).
``vo_pose``         float64 (12,): x, y, theta (m, m, rad) then the 3 x 3 covariance.
``wheel_odometry``  float64 (12,): as :meth:`robots.base.RhinoBase.pose_record`.
``winch_depth``     float64 (2,): roller depth, drum length (m), as ``Winch.depth_record``.
``sensor_yaw``      float64 (2,): unwrapped, wrapped (rad), as ``RotationUnit.angle_record``
                    (about the cable, z down).

The truth is written to ``truth.npz`` + ``truth.json`` in the run directory: outlet, flow
rate and current, the slug mesh, the surface samples each capture insonified (world frame),
and per acquisition the true base pose, cable length and yaw.

Simplifications (stated, not hidden): the tank floor is anechoic in the captures (only
the slug echoes); each station is at a lattice opening's centre; the receiver gain is fixed
per mode (no time-gain control: the weakest FMC echoes of the quick survey peak at a few
tens of counts (the full survey's weakest: 17), above the 1-count quantisation step).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from acquisition.files import atomic_path, write_json

from ..plan import Station, grid_stations
from .scenario import _CONFIGS, FULL_SCALE, SurveyConfig, load_survey

__all__ = ["SurveyConfig", "Station", "load_survey", "run_survey", "sensor_pose", "SurveyResult",
           "HOST_T0_NS", "STREAMS", "debris_mesh", "planned_stations", "flow_field"]

#: Host monotonic time of simulated time 0, ns (an arbitrary, realistic-looking origin).
HOST_T0_NS = 5_000_000_000_000
#: The adaptive plan's live rig state: the roller depth and rotation-unit angle standard
#: deviations the robot assumes on line (m, rad).
LIVE_DEPTH_STD = 5e-4
LIVE_ANGLE_STD = 1e-3
#: The streams a survey recording holds.
STREAMS = ("uvp_rf", "fmc", "vo_pose", "wheel_odometry", "winch_depth", "sensor_yaw")

# ------------------------------------------------------------------------------ geometry (truth)
def _rz(phi: float) -> np.ndarray:
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


#: Sensor axes in the rotation-unit frame: the face looks down (sensor x = -z), the upper
#: sub-array's axis (sensor y) is the rotation unit's x.
R_SENSOR_IN_ROT = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])


def sensor_pose(cfg: SurveyConfig, base_pose, depth: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """World rotation and origin of the sensor frame: ``p_world = R @ p_sensor + t``.

    The chain of the simulated rig (the truth the processing is checked against): the
    base at ``(x, y, theta)``; the rotation unit at ``exit_offset`` on the base, lowered by
    ``depth`` (the cable hangs vertically); its yaw turns about the cable pointing *down*
    (the robots' convention, so +yaw is clockwise seen from above); the sensor at
    ``mount_offset`` in the rotation-unit frame, face down.

    Example
    -------
    >>> cfg = load_survey("survey-quick")
    >>> R, t = sensor_pose(cfg, (0.0, 0.0, 0.0), 0.5, 0.0)
    >>> np.round(R @ [1.0, 0.0, 0.0], 6).tolist(), np.round(t, 4).tolist()
    ([0.0, 0.0, -1.0], [0.325, 0.0, -0.5])
    """
    x, y, th = (float(v) for v in base_pose)
    rb = _rz(th)
    ex = np.array([x, y, 0.0]) + rb @ np.asarray(cfg.exit_offset)
    rot_origin = ex - np.array([0.0, 0.0, float(depth)])
    rr = rb @ _rz(-float(yaw))
    return rr @ R_SENSOR_IN_ROT, rot_origin + rr @ np.asarray(cfg.mount_offset)


def debris_mesh(cfg: SurveyConfig) -> tuple[np.ndarray, np.ndarray]:
    """The slug's closed mesh in the world frame (long side along x turned by ``[debris] yaw``,
    resting on the floor)."""
    from ultrasound.simulate import debris_slug
    v, f = debris_slug(size=cfg.debris_size, position=(0.0, 0.0, 0.0), roughness=cfg.debris_roughness,
                       seed=cfg.debris_seed)
    if cfg.debris_yaw:
        v = v @ _rz(cfg.debris_yaw).T
    v = v + np.array([cfg.debris_centre[0], cfg.debris_centre[1], cfg.floor_z - v[:, 2].min()])
    return v, f


def flow_field(cfg: SurveyConfig, R=None, t=None):
    """The scenario's flow field in the frame ``p_world = R @ p + t`` (default: the world frame).

    Its outlets (:class:`ultrasound.simulate.WallSink` for one, :class:`~ultrasound.simulate.WallSinks`
    for several; with none a zero sink at the tank centre keeps the floor as the wall) plus the
    uniform background current.
    """
    from ultrasound.simulate import WallSink, WallSinks
    R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
    t = np.zeros(3) if t is None else np.asarray(t, dtype=np.float64)
    wall = tuple(R.T @ np.array([0.0, 0.0, 1.0]))
    bg = tuple(R.T @ np.asarray(cfg.background))
    xs = cfg.outlet_positions
    if xs.shape[0] == 0:
        xs = np.array([[cfg.tank_centre[0], cfg.tank_centre[1], cfg.floor_z]])
        qs = np.zeros(1)
    else:
        qs = cfg.outlet_q
    local = (xs - t) @ R
    if local.shape[0] == 1:
        return WallSink(float(qs[0]), outlet=tuple(local[0]), wall_normal=wall, background=bg, r_min=cfg.outlet_radius)
    return WallSinks(tuple(qs), tuple(map(tuple, local)), wall_normal=wall, background=bg, r_min=cfg.outlet_radius)


def planned_stations(cfg: SurveyConfig) -> list[Station]:
    """The stations the survey visits before any measurement: the scenario's ``[[station]]``
    tables, or the grid of :func:`fusion.plan.grid_stations` (``[plan] mode = "grid"``; the
    adaptive plan's coarse pass) from the tank, the lattice and the margin only."""
    if cfg.plan.mode == "stations":
        return list(cfg.stations)
    p = cfg.plan
    return grid_stations(cfg.tank_bounds, spacing=p.spacing, margin=p.margin, pitch=p.lattice_pitch,
                         origin=p.lattice_origin, depths=p.depths, yaws=p.yaws,
                         label="grid cell" if p.mode == "grid" else "coarse pass cell")


# ------------------------------------------------------------------------------ simulated rig
class _Sampler:
    """A plant on the simulation clock: records the truth and the pose streams at fixed rates."""

    def __init__(self, survey, base_sim, winch_sim):
        self.s = survey
        self.base_sim, self.winch_sim = base_sim, winch_sim
        self.dt = 1.0 / survey.cfg.errors["pose_rate"]
        self.next = 0.0
        self.rows = []          # t, truth x y th, cable, yaw, odo(12), roller, drum, yaw_meas
        w = winch_sim
        self._drum0 = w.drum_emu.position_qc
        self._rot0 = None

    def advance_to(self, t: float) -> None:
        while t >= self.next - 1e-12:
            self._sample(self.next)
            self.next += self.dt

    def _sample(self, t):
        b, w = self.base_sim, self.winch_sim
        if self._rot0 is None:
            self._rot0 = w.rot_emu.position_qc
        odo = np.concatenate([b.base.odometry.pose, b.base.odometry.cov.ravel()])
        wc = w.cfg
        roller = math.floor(w._roller_counts()) * math.pi * wc.roller_diameter / wc.roller_counts_per_rev
        drum = (w.drum_emu.position_qc - self._drum0) / wc.drum_counts_per_metre
        yaw = (w.rot_emu.position_qc - self._rot0) / w.rcfg.counts_per_rad
        self.rows.append(np.concatenate([[t], b.truth, [w.cable_length, w.sensor_yaw], odo, [roller, drum, yaw]]))


@dataclass
class SurveyResult:
    """What :func:`run_survey` wrote: the run file, the truth files, counts and times (s)."""

    run_dir: Path
    run_file: Path
    truth_file: Path
    n_uvp: int
    n_fmc: int
    records: int
    times: dict
    clipped_records: int = 0
    stations: tuple = ()
    plan_notes: tuple = ()


def _vo_track(t, truth, err, rng):
    """VO-like poses from the true path: a distance scale error, and per step of length ``d`` a
    heading error ``N(0, h**2 d)`` and a position error ``N(0, p**2 d)`` along and across (random
    walks in travelled distance: VO does not drift while the robot stands still). The covariance
    is the running sum of the step variances carried through the heading error (first order),
    plus the scale error's share ``scale**2 D D^T`` (``D`` the displacement from the start)."""
    n = t.size
    d = np.r_[0.0, np.linalg.norm(np.diff(truth[:, :2], axis=0), axis=1)]
    dth = np.r_[0.0, np.diff(np.unwrap(truth[:, 2]))]
    h2, p2 = err["vo_heading_walk"] ** 2, err["vo_noise"] ** 2
    est = np.zeros((n, 3))
    est[0] = truth[0]
    cov = np.zeros((n, 3, 3))
    cov[0] = np.eye(3) * 1e-12
    f = 1.0 + err["vo_scale"]
    for k in range(1, n):
        c, s = math.cos(truth[k - 1, 2]), math.sin(truth[k - 1, 2])
        dx, dy = truth[k, 0] - truth[k - 1, 0], truth[k, 1] - truth[k - 1, 1]
        fwd, lat = c * dx + s * dy, -s * dx + c * dy
        e_fwd, e_lat, e_th = rng.standard_normal(3) * np.sqrt([p2 * d[k], p2 * d[k], h2 * d[k]])
        h = est[k - 1, 2] + 0.5 * dth[k]
        bx, by = f * fwd + e_fwd, f * lat + e_lat
        ch, sh = math.cos(h), math.sin(h)
        est[k, 0] = est[k - 1, 0] + ch * bx - sh * by
        est[k, 1] = est[k - 1, 1] + sh * bx + ch * by
        est[k, 2] = est[k - 1, 2] + dth[k] + e_th
        # P <- F P F^T + G Q G^T for the increment (bx, by) applied at heading h
        F = np.array([[1.0, 0.0, -sh * bx - ch * by], [0.0, 1.0, ch * bx - sh * by], [0.0, 0.0, 1.0]])
        G = np.array([[ch, -sh, 0.0], [sh, ch, 0.0], [0.0, 0.0, 1.0]])
        Q = np.diag([p2 * d[k], p2 * d[k], h2 * d[k]])
        cov[k] = F @ cov[k - 1] @ F.T + G @ Q @ G.T
    # the scale error is a bias on the whole displacement: its variance (scale * D)(scale * D)^T
    disp = est[:, :2] - est[0, :2]
    sc = max(abs(err["vo_scale"]), 1e-4)
    out = cov.copy()
    out[:, :2, :2] += sc**2 * disp[:, :, None] * disp[:, None, :]
    return est, out


class _Survey:
    def __init__(self, cfg: SurveyConfig, run_dir: Path, progress):
        from acquisition import Recorder, SimulatedArrayDevice
        from acquisition.progress import as_progress
        from robots.base import load_base_config
        from robots.clock import SimClock
        from robots.sim import BaseSim, WinchSim
        from robots.winch import load_winch_config
        from ultrasound.array import load_probe

        self.cfg = cfg
        self.stations = planned_stations(cfg)
        self.progress = as_progress(progress)
        self.bar = None               # the survey stage while it runs: one count per acquisition
        self.rng = np.random.default_rng(cfg.seed)
        self.probe = load_probe(cfg.acquisition["probe"])
        self.c = cfg.c
        self.clock = SimClock(max_step=0.002)
        bcfg = load_base_config()
        self.base_sim = BaseSim(bcfg, true_wheel_diameter=cfg.true_wheel_diameter, clock=self.clock)
        wcfg, rcfg, self.lattice = load_winch_config(str(_CONFIGS / "winch.toml"))
        self.winch_sim = WinchSim(wcfg, rcfg, true_roller_diameter=cfg.true_roller_diameter, clock=self.clock)
        self.sampler = _Sampler(self, self.base_sim, self.winch_sim)
        from ..frames import load_frame_chain
        from ..pipeline import DEFAULT_FRAMES
        self.chain = load_frame_chain(DEFAULT_FRAMES)        # the processing's frame chain (plans on line)
        self.plan_notes = []
        self.clock.register(self.sampler)
        a = cfg.acquisition
        self.n_uvp_samples = self._uvp_samples()
        self.n_fmc_samples, self.fmc_t0 = self._fmc_window()
        meta = {"survey": cfg.to_dict(), "simulated": True, "host_t0_ns": HOST_T0_NS,
                "world_frame": "grating floor: x forward, y left, z up; origin at the robot's start pose",
                "sensor_mount": "face down: sensor x = -z; sensor y = rotation-unit x; yaw about the cable (z down)"}
        e = cfg.errors
        # the pulser-receiver: its clock runs on the simulation clock with the configured offset
        # and drift; its records reach the host after a random transport delay
        self.device = SimulatedArrayDevice(
            None, probe=a["probe"], water_temperature=cfg.water_temperature, clock=self.clock.now,
            host_ns=lambda t: self.host_ns(t + self.latency()), clock_offset=e["device_clock_offset"],
            clock_drift=e["device_clock_drift"], rng=self.rng, prf=a["prf"], full_scale=FULL_SCALE)
        self.uvp_settings = dict(fs=a["fs"], n_samples=self.n_uvp_samples, t0=0.0, snr_db=a["snr_db"],
                                 gain_db=a["gain_db"])
        self.fmc_settings = dict(fs=a["fmc_fs"], n_samples=self.n_fmc_samples, t0=self.fmc_t0,
                                 snr_db=a["fmc_snr_db"], gain_db=a["fmc_gain_db"])
        for st in (self.uvp_settings, self.fmc_settings):      # refuse a bad setting before recording
            self.device.configure(**st)
        self.device.arm()
        self.rec = Recorder(run_dir, metadata=meta, fsync_every=256, fsync_interval=0.5)
        from acquisition import RFStreamInfo
        up, lo = self.probe.upper, self.probe.lower
        common = dict(n_channels=7, dtype="int16", prf_hz=a["prf"], c_m_s=self.c, probe=a["probe"],
                      f0_hz=up.f0 if up.f0 == lo.f0 else None, counts_full_scale=32767,
                      device="acquisition.SimulatedArrayDevice")
        uvp = RFStreamInfo(fs_hz=a["fs"], n_samples=self.n_uvp_samples, t0_s=0.0, gain_db=a["gain_db"],
                           stream="uvp_rf", channel_order="elements 0-6 of the firing sub-array (record "
                                                          "metadata 'subarray')", **common)
        fmc = RFStreamInfo(fs_hz=a["fmc_fs"], n_samples=self.n_fmc_samples, t0_s=self.fmc_t0,
                           gain_db=a["fmc_gain_db"], stream="fmc",
                           channel_order="receive elements 0-6 of the capturing sub-array, payload (transmit, "
                                         "receive, sample) (record metadata 'subarray')", **common)
        self.rec.add_stream("uvp_rf", dtype="i2", shape=(7, self.n_uvp_samples), units="counts",
                            description="UVP RF of the firing sub-array, one record per pulse",
                            attrs={**uvp.to_attrs(), "n_pulses": a["n_pulses"], "device_clock": "pulser (s)"})
        self.rec.add_stream("fmc", dtype="i2", shape=(7, 7, self.n_fmc_samples), units="counts",
                            description="full-matrix capture (tx, rx, sample) of one sub-array",
                            attrs={**fmc.to_attrs(), "half_width_m": a["fmc_half_width"],
                                   "image_half_width_m": a["fmc_image_half_width"],
                                   "slab_m": a["fmc_slab"], "device_clock": "pulser (s)"})
        pose_units = "x, y (m), theta (rad), then the 3 x 3 covariance row-major (m^2, m rad, rad^2)"
        self.rec.add_stream("vo_pose", dtype="f8", shape=(12,), units=pose_units,
                            description="visual-odometry base pose, grating frame")
        self.rec.add_stream("wheel_odometry", dtype="f8", shape=(12,), units=pose_units,
                            description="wheel odometry base pose, grating frame")
        self.rec.add_stream("winch_depth", dtype="f8", shape=(2,), units="m",
                            description="[depth from the passive roller, cable length from the drum]; "
                                        "positive down from the grating")
        self.rec.add_stream("sensor_yaw", dtype="f8", shape=(2,), units="rad",
                            description="rotation-unit angle [unwrapped, wrapped], about the cable (z down)")
        self.live = [] if cfg.plan.mode == "adaptive" else None   # (UVPLine, RigState) as the robot knows them
        self._processors = {}
        self.acqs = []            # truth per acquisition
        self.insonified = []
        self.n_uvp = self.n_fmc = 0
        self.clipped_records = 0
        from ..stages import Stopwatch
        self.sw = Stopwatch()           # "uvp", "fmc", "live_map" and the whole "survey", s

    # -- windows
    def _gate_max(self, depth):
        a = self.cfg.acquisition
        h = (self.cfg.floor_z + depth) * -1.0    # sensor height above the floor, m
        n = int((h - 0.015 - a["first_gate"]) // a["gate_spacing"]) + 1
        return max(1, n)

    def _all_depths(self):
        return [d for s in self.stations for d in s.depths] + list(self.cfg.plan.depths)

    def _uvp_samples(self):
        a = self.cfg.acquisition
        hmax = max(-(self.cfg.floor_z + d) for d in self._all_depths())
        return int(math.ceil((2 * (hmax + 0.01) / self.c + 6e-6) * a["fs"]))

    def _fmc_window(self):
        a = self.cfg.acquisition
        v, _ = debris_mesh(self.cfg)
        top = float(v[:, 2].max())
        ds = [d for s in self.stations if s.fmc for d in s.depths] or [0.5]
        r_min = min(-d - top for d in ds) - 0.01
        r_max = max(-d - self.cfg.floor_z for d in ds) + 0.005
        r_max = math.hypot(r_max, a["fmc_half_width"] + 0.01)
        t0 = max(0.0, 2 * r_min / self.c - 2e-6)
        return int(math.ceil((2 * r_max / self.c + 4e-6 - t0) * a["fmc_fs"])), t0

    # -- clocks
    def host_ns(self, t):
        return HOST_T0_NS + int(round(t * 1e9))

    def device_time(self, t):
        e = self.cfg.errors
        return e["device_clock_offset"] + (1.0 + e["device_clock_drift"]) * t

    def latency(self):
        lo, hi = self.cfg.errors["host_latency"]
        return float(self.rng.uniform(lo, hi))

    # -- motion
    def drive_to(self, x_target: float):
        """Drive straight along x until the odometry says the base is at ``x_target``."""
        base = self.base_sim.base
        for _ in range(20000):
            err = x_target - base.odometry.pose[0]
            if abs(err) < 5e-4:
                break
            v = float(np.clip(1.5 * err, -0.2, 0.2))
            if abs(v) < 0.01:
                v = math.copysign(0.01, err)
            base.command(v, 0.0)
            self.clock.sleep(0.02)
            base.heartbeat()
            base.update()
        base.command(0.0, 0.0)
        for _ in range(25):
            self.clock.sleep(0.02)
            base.heartbeat()
            base.update()

    def _step(self, v, omega):
        base = self.base_sim.base
        base.command(v, omega)
        self.clock.sleep(0.02)
        base.heartbeat()
        base.update()

    def _settle(self):
        base = self.base_sim.base
        base.command(0.0, 0.0)
        for _ in range(25):
            self.clock.sleep(0.02)
            base.heartbeat()
            base.update()

    def turn_to(self, heading: float):
        """Turn on the spot until the odometry heading is ``heading`` (rad)."""
        base = self.base_sim.base
        for _ in range(20000):
            err = math.remainder(heading - base.odometry.pose[2], 2 * math.pi)
            if abs(err) < 5e-4:
                break
            w = float(np.clip(2.0 * err, -0.6, 0.6))
            if abs(w) < 0.03:
                w = math.copysign(0.03, err)
            self._step(0.0, w)
        self._settle()

    def drive_across_to(self, y_target: float):
        """Drive (heading +-90 deg) until the odometry says the base is at ``y_target``, steering
        to hold the heading."""
        base = self.base_sim.base
        h = math.copysign(math.pi / 2, y_target - base.odometry.pose[1])
        for _ in range(20000):
            err = (y_target - base.odometry.pose[1]) * math.copysign(1.0, h)
            if abs(err) < 5e-4:
                break
            v = float(np.clip(1.5 * err, -0.2, 0.2))
            if abs(v) < 0.01:
                v = math.copysign(0.01, err)
            w = float(np.clip(2.0 * math.remainder(h - base.odometry.pose[2], 2 * math.pi), -0.3, 0.3))
            self._step(v, w)
        self._settle()

    def go_to(self, exit_xy):
        """Put the winch exit over ``exit_xy`` (world, m) with the base at heading 0: across the
        tank first (turn, drive, turn back) when the exit is off the current line, then along x."""
        cfg = self.cfg
        base = self.base_sim.base
        by = exit_xy[1] - cfg.exit_offset[1]
        if abs(by - base.odometry.pose[1]) > 2e-3:
            self.turn_to(math.copysign(math.pi / 2, by - base.odometry.pose[1]))
            self.drive_across_to(by)
            self.turn_to(0.0)
        self.drive_to(exit_xy[0] - cfg.exit_offset[0])

    def truth_state(self):
        return self.base_sim.truth.copy(), float(self.winch_sim.cable_length), float(self.winch_sim.sensor_yaw)

    # -- acquisitions
    def acquire_uvp(self, station_index, sub_name):
        a = self.cfg.acquisition
        base, cable, yaw = self.truth_state()
        R, t = sensor_pose(self.cfg, base, cable, yaw)
        sub = self.probe.subarray(sub_name)
        # the flow field in the sensor frame (rigid motion of the outlet, the floor normal, the current)
        field = flow_field(self.cfg, R, t)
        h = -(self.cfg.floor_z - t[2])
        n_gates = self._gate_max(-t[2])
        o, ax, nr = np.asarray(sub.origin), np.asarray(sub.axis), np.asarray(sub.normal)
        el = np.cross(nr, ax)
        corners = []
        for rng_ in (0.015, min(h - 0.003, a["first_gate"] + n_gates * a["gate_spacing"] + 0.01)):
            for lat in (-0.035, 0.035):
                for e in (-0.0015, 0.0015):
                    corners.append(o + rng_ * nr + lat * ax + e * el)
        corners = np.array(corners)
        region = (corners.min(axis=0), corners.max(axis=0))
        self.device.configure(**self.uvp_settings)
        for theta in a["thetas"]:
            t_start = self.clock.now()
            acq = len(self.acqs)
            line = {"first_gate": a["first_gate"], "gate_spacing": a["gate_spacing"],
                    "gate_length": a["gate_length"], "n_gates": n_gates}
            with self.sw("uvp"):
                recs = self.device.fire_ensemble(field, subarray=sub_name, n_pulses=a["n_pulses"], region=region,
                                                 density=a["density"], theta=theta, stream="uvp_rf",
                                                 metadata={"acq": acq, "station": station_index, "line": line})
            for r in recs:
                self._check_clipped(r)
                self.rec.append(r)
            if self.live is not None:
                with self.sw("live_map"):
                    self._map_live(acq, station_index, recs)
            self.acqs.append({"kind": "uvp", "acq": acq, "station": station_index, "subarray": sub_name,
                              "theta": theta, "t_start": t_start, "base": base.tolist(), "cable": cable,
                              "yaw": yaw, "n_gates": n_gates})
            self.n_uvp += 1
            self.bar.update()
            self.clock.sleep(a["n_pulses"] / a["prf"])

    def acquire_fmc(self, station_index, sub_name, mesh):
        from ultrasound.simulate import SurfaceScatterers, mesh_scatterers
        a = self.cfg.acquisition
        base, cable, yaw = self.truth_state()
        R, t = sensor_pose(self.cfg, base, cable, yaw)
        sub = self.probe.subarray(sub_name)
        o, ax, nr = np.asarray(sub.origin), np.asarray(sub.axis), np.asarray(sub.normal)
        el = np.cross(nr, ax)
        v = (mesh[0] - t) @ R                      # world -> sensor
        faces = mesh[1]
        cent = v[faces].mean(axis=1)
        near = (np.abs((cent - o) @ el) < a["fmc_slab"] + 4e-3) & (np.abs((cent - o) @ ax) < a["fmc_half_width"] + 4e-3)
        t_start = self.clock.now()
        surf = None
        acq = len(self.acqs)
        with self.sw("fmc"):
            if np.any(near):
                lam = sub.wavelength(self.c)
                surf = mesh_scatterers(v, faces[near], spacing=lam / 2, visible_from=sub.positions)
                p = surf.positions
                keep = (np.abs((p - o) @ el) < a["fmc_slab"]) & (np.abs((p - o) @ ax) < a["fmc_half_width"])
                surf = SurfaceScatterers(p[keep], surf.normals[keep], surf.areas[keep], surf.reflection,
                                         surf.roughness, surf.diffuse)
            self.device.configure(**self.fmc_settings)
            rec = self.device.capture_fmc(surf if surf is not None and len(surf) else None, subarray=sub_name,
                                          stream="fmc", metadata={"acq": acq, "station": station_index})
            if surf is not None and len(surf):
                self.insonified.append(np.column_stack([surf.positions @ R.T + t, np.full(len(surf), acq)]))
        self._check_clipped(rec)
        self.rec.append(rec)
        self.acqs.append({"kind": "fmc", "acq": acq, "station": station_index, "subarray": sub_name,
                          "t_start": t_start, "base": base.tolist(), "cable": cable, "yaw": yaw})
        self.n_fmc += 1
        self.bar.update()
        self.clock.sleep(7.0 / self.cfg.acquisition["prf"])

    def _check_clipped(self, r):
        """Count (and say) records the receiver saturated: the gain is too high for them."""
        if r.metadata["clipped"]:
            self.clipped_records += 1
            if self.clipped_records == 1:
                self.progress.warn(f"warning: {r.stream} record {r.seq} has {r.metadata['clipped']} samples at full "
                              f"scale (gain {r.metadata['gain_db']:g} dB); lower [acquisition] "
                              f"{'gain_db' if r.stream == 'uvp_rf' else 'fmc_gain_db'}")

    # -- the survey
    def run(self):
        with self.sw("survey"):
            self._run()
        t = self.sw.times
        self.times = {"robots": t["survey"] - sum(t.get(k, 0.0) for k in ("uvp", "fmc", "live_map")),
                      "uvp": t.get("uvp", 0.0), "fmc": t.get("fmc", 0.0)}
        if "live_map" in t:
            self.times["live_map"] = t["live_map"]
        self.write_pose_streams()

    def _run(self):
        cfg = self.cfg
        self.base_sim.base.enable()
        self.winch_sim.winch.enable()
        self.winch_sim.rotation.enable()
        self.clock.sleep(0.5)
        mesh = debris_mesh(cfg) if any(s.fmc for s in self.stations) else None
        n_acq = sum(self._n_acq(s) for s in self.stations)
        p = cfg.plan
        if p.mode == "adaptive":      # at most this many: the plan may stop early
            n_acq += max(0, p.max_stations - len(self.stations)) * self._n_acq(Station((0, 0), p.depths, p.yaws, True))
        what = f"{len(self.stations)} stations" if p.mode != "adaptive" else \
            f"{len(self.stations)} + up to {max(0, p.max_stations - len(self.stations))} adaptive stations"
        with self.progress.stage(f"survey of {what}", total=n_acq, unit="acquisition") as bar:
            self.bar = bar
            for k, st in enumerate(self.stations):
                self.visit(k, st, mesh)
            if p.mode == "adaptive":
                self.adapt(mesh)
        self.clock.sleep(0.5)

    def _n_acq(self, st):
        return len(st.depths) * len(st.yaws) * ((len(self.cfg.acquisition["thetas"]) if st.flow else 0) + len(st.fmc))

    def visit(self, k, st, mesh):
        """Drive to station ``k``, lower, acquire at every depth and yaw, and come back up."""
        from robots.winch import lower_through_lattice, plan_yaw
        self.bar.note(f"station {k + 1}/{len(self.stations)} at exit ({st.exit[0]:.3f}, {st.exit[1]:.3f}) m: "
                      f"{len(st.depths)} depth(s) x {len(st.yaws)} yaw(s){', UVP' if st.flow else ''}"
                      f"{', FMC ' + '+'.join(st.fmc) if st.fmc else ''}")
        self.go_to(st.exit)
        w, rot = self.winch_sim.winch, self.winch_sim.rotation
        # a station sits at a lattice opening's centre (offset 0): align, then lower
        lower_through_lattice(w, rot, st.depths[0], (0.0, 0.0), self.lattice)
        for d in st.depths:
            w.lower_to(d)
            for yaw in st.yaws:
                rot.rotate_to(yaw)
                self.clock.sleep(0.3)          # let the sensor settle
                if st.flow:
                    self.acquire_uvp(k, "upper")
                for sub in st.fmc:
                    self.acquire_fmc(k, sub, mesh)
                self.clock.sleep(0.3)          # still while the data are read out
        # back up through the lattice before the robot moves on
        rot.rotate_to(plan_yaw(rot.angle(), (0.0, 0.0), self.lattice))
        w.lower_to(0.0)

    # -- the adaptive plan: the robot maps the flow as it goes, from what it knows itself
    def _map_live(self, acq, station_index, recs):
        """Process one ensemble as the robot would on line: the UVP chain, and the rig state from
        its own wheel odometry, roller depth and rotation-unit angle (never the truth)."""
        from ..pipeline import uvp_ensemble
        from ..stages import UVPLine
        from ..timebase import RigState
        m0 = recs[0].metadata
        rf = np.stack([r.payload for r in recs]).astype(np.float32)
        rf *= np.array([r.metadata["scale"] for r in recs], np.float32)[:, None, None]
        a = self.cfg.acquisition
        line, res, settings = uvp_ensemble(rf, m0, self.probe, self._processors, fs=a["fs"], prf=a["prf"], c=self.c,
                                           t0=0.0)
        base = self.base_sim.base
        w, rot = self.winch_sim.winch, self.winch_sim.rotation
        t_ns = self.host_ns(self.clock.now())
        ps = RigState(t_ns=t_ns, pose=base.odometry.pose.copy(), pose_cov=base.odometry.cov.copy(),
                      depth=float(w.depth()), depth_var=LIVE_DEPTH_STD**2, angle=float(rot.angle_unwrapped()),
                      angle_var=LIVE_ANGLE_STD**2)
        self.live.append((UVPLine(acq=acq, t_ns=t_ns, line=line, result=res, subarray=m0["subarray"],
                                  station=station_index, settings=settings, n_pulses=int(rf.shape[0])), ps))

    def _live_fit(self):
        """The leak map of the live lines (:func:`fusion.pipeline.leak_map`); None without a flow."""
        from ultrasound.errors import RhinousError
        from ..pipeline import leak_map
        try:
            lk = leak_map([u for u, _ in self.live], [p for _, p in self.live], self.chain, model="wall",
                          tank=np.asarray(self.cfg.tank_bounds)[:, :2], floor_z=self.cfg.floor_z)
        except RhinousError:
            return None, None
        return lk.fit, lk.data

    def _templates(self):
        """Sensor-frame gate centres and beam direction of each line shape measured so far."""
        out = {}
        for u, ps in self.live:
            res = u.result
            pos = res.centroids if res.centroids is not None else res.positions
            out[(round(float(ps.depth), 2), float(u.line.theta))] = (np.asarray(pos), np.asarray(res.direction))
        return out

    def _information(self, exit_xy, fit, templates, variance, v_detect):
        from ..leak.model import MODELS
        from ..plan import predicted_information
        p = self.cfg.plan
        base = (exit_xy[0] - self.cfg.exit_offset[0], exit_xy[1] - self.cfg.exit_offset[1], 0.0)
        pos, dirs = [], []
        for d in p.depths:
            for yaw in p.yaws:
                origin, R = self.chain.sensor_pose(base, d, yaw)
                for th in self.cfg.acquisition["thetas"]:
                    tpl = templates.get((round(float(d), 2), float(th)))
                    if tpl is None:
                        continue
                    pos.append(tpl[0] @ np.asarray(R).T + origin)
                    dirs.append(np.broadcast_to(np.asarray(R) @ tpl[1], tpl[0].shape))
        if not pos:
            return np.zeros((3, 3))
        return predicted_information(np.concatenate(pos), np.concatenate(dirs), outlet=fit.outlet, q=fit.q,
                                     background=fit.background, variance=variance, v_detect=v_detect,
                                     k=MODELS["wall"])

    def adapt(self, mesh):
        """After the coarse pass: choose each next station from the live leak map until the
        outlet's 1-sigma major axis is below ``[plan] target_sigma`` or ``max_stations`` are done.

        Once some line has measured a flow toward a sink (the live fit's ``Q > 0``, significant
        or not yet), the next station is the lattice opening whose planned sweep shrinks the
        outlet's major axis most at the current estimate (:func:`fusion.plan.next_station` on
        :func:`fusion.plan.predicted_information`: the live gates' median variance, and gates
        predicted slower than 5 of their standard deviations measure nothing); before that, the
        opening farthest from every station visited. Reads the plan, the tank, the rig and the
        live data only.
        """
        from ..plan import lattice_openings
        p = self.cfg.plan
        ops = lattice_openings(self.cfg.tank_bounds, margin=p.margin, pitch=p.lattice_pitch, origin=p.lattice_origin)
        self.plan_notes = []
        while True:
            st = self.choose_next(ops)
            if st is None:
                return
            self.stations.append(st)
            self.visit(len(self.stations) - 1, st, mesh)

    def choose_next(self, ops):
        """The adaptive plan's next station among the lattice openings ``ops`` (n, 2), or None to
        stop (the reason goes to ``plan_notes``). Reads the plan, the tank, the rig and the live
        data only (a test checks that it never touches the scenario's outlets or current)."""
        from ..plan import farthest_opening, next_station
        p = self.cfg.plan
        fit, data = self._live_fit()
        major = float(fit.axes[0]) if fit is not None and fit.detected else math.inf
        if major <= p.target_sigma:
            self.plan_notes.append(f"stopped after {len(self.stations)} stations: the outlet's 1-sigma major axis "
                                   f"{major * 1e3:.1f} mm is below the target {p.target_sigma * 1e3:.1f} mm")
            return None
        if len(self.stations) >= p.max_stations:
            self.plan_notes.append(f"stopped at max_stations = {p.max_stations}: the outlet's 1-sigma major axis "
                                   + (f"is {major * 1e3:.1f} mm" if math.isfinite(major) else "is undefined "
                                      "(no outlet detected)") + f" (target {p.target_sigma * 1e3:.1f} mm)")
            return None
        visited = np.array([s.exit for s in self.stations]).reshape(-1, 2)
        free = np.flatnonzero(np.min(np.linalg.norm(ops[:, None, :] - visited[None], axis=2), axis=1) > 1e-6)
        if free.size == 0:
            self.plan_notes.append("stopped: every lattice opening in reach has been visited")
            return None
        if fit is None or not fit.q > 0 or not np.all(np.isfinite(fit.outlet_cov)):
            j, dist = farthest_opening(ops[free], visited)
            reason = (f"adaptive: no flow toward an outlet yet; the opening farthest from every station visited "
                      f"({dist * 1e3:.0f} mm)")
        else:                    # plan on the best estimate so far, detected or not yet
            std = np.sqrt(data.variances)
            var, v_det = float(np.median(std) ** 2), 5.0 * float(np.median(std))
            tpl = self._templates()
            infos = [self._information(ops[i], fit, tpl, var, v_det) for i in free]
            j, s_pred = next_station(free, infos, fit.outlet_cov)
            now = (f"the outlet's 1-sigma major axis is {major * 1e3:.1f} mm" if math.isfinite(major) else
                   f"an outlet not yet significant near ({fit.outlet[0]:.3f}, {fit.outlet[1]:.3f}) m, 1-sigma "
                   f"major axis {float(fit.axes[0]) * 1e3:.0f} mm")
            reason = f"adaptive: {now}; {s_pred * 1e3:.1f} mm predicted after this station"
        return Station(tuple(round(float(v), 9) for v in ops[free[j]]), p.depths, p.yaws, flow=True, reason=reason)

    def write_pose_streams(self):
        from acquisition import Record
        rows = np.array(self.sampler.rows)
        t = rows[:, 0]
        truth = rows[:, 1:4]
        vo, vo_cov = _vo_track(t, truth, self.cfg.errors, self.rng)
        # VO frames at their own rate (a subset of the sampler's ticks)
        step = max(1, int(round(self.cfg.errors["pose_rate"] / self.cfg.errors["vo_rate"])))
        for j, i in enumerate(range(0, t.size, step)):
            self.rec.append(Record("vo_pose", j, self.host_ns(t[i]), None,
                                   np.concatenate([vo[i], vo_cov[i].ravel()]), {}))
        for i in range(t.size):
            ns = self.host_ns(t[i])
            self.rec.append(Record("wheel_odometry", i, ns, None, rows[i, 6:18].copy(), {}))
            self.rec.append(Record("winch_depth", i, ns, None, rows[i, 18:20].copy(), {}))
            self.rec.append(Record("sensor_yaw", i, ns, None,
                                   np.array([rows[i, 20], math.remainder(rows[i, 20], 2 * math.pi)]), {}))
        self.truth_track = {"t_host_ns": np.array([self.host_ns(v) for v in t], np.int64), "base": truth,
                            "cable": rows[:, 4], "yaw": rows[:, 5], "vo": vo}


def _station_dict(k, st):
    return {"index": k, "exit_m": list(st.exit), "depths_m": list(st.depths),
            "yaws_deg": [round(math.degrees(y), 6) for y in st.yaws], "flow": st.flow, "fmc": list(st.fmc),
            "reason": st.reason}


def run_survey(cfg, run_dir, *, progress=None) -> SurveyResult:
    """Play a survey on the simulated robots and record it (``run_dir/run.h5`` + truth).

    Parameters
    ----------
    cfg : SurveyConfig or str
        A loaded survey or a name / path for :func:`load_survey`.
    run_dir : path
        New run directory (it must not hold a journal yet).
    progress : acquisition.progress.Progress or callable, optional
        One stage counting the acquisitions (UVP lines and captures; the current station is
        the bar's note), and the receiver-saturation warning. A ``progress(message)`` callable
        gets the lines; None: silent (the warning still goes to stderr).

    Returns
    -------
    SurveyResult

    Example
    -------
    >>> res = run_survey("survey-quick", "/tmp/demo-run")     # doctest: +SKIP
    >>> res.run_file.name                                      # doctest: +SKIP
    'run.h5'
    """
    cfg = cfg if isinstance(cfg, SurveyConfig) else load_survey(cfg)
    run_dir = Path(run_dir)
    sv = _Survey(cfg, run_dir, progress or (lambda m: None))
    ok = False
    try:
        sv.run()
        ok = True
    finally:
        sv.base_sim.close()
        sv.winch_sim.close()
        report = sv.rec.close(finalize=ok)
    t0 = time.perf_counter()
    mesh = debris_mesh(cfg)
    ins = np.concatenate(sv.insonified) if sv.insonified else np.zeros((0, 4))
    acq = sv.acqs
    truth_file = run_dir / "truth.npz"
    with atomic_path(truth_file) as tmp:
        np.savez_compressed(
            tmp, outlets=cfg.outlet_positions, outlet_q=cfg.outlet_q, q=np.float64(cfg.q),
            background=np.asarray(cfg.background),
            debris_vertices=mesh[0], debris_faces=mesh[1], insonified=ins[:, :3], insonified_acq=ins[:, 3].astype(int),
            acq_index=np.array([a["acq"] for a in acq], int),
            acq_base=np.array([a["base"] for a in acq]).reshape(-1, 3),
            acq_cable=np.array([a["cable"] for a in acq]), acq_yaw=np.array([a["yaw"] for a in acq]),
            track_t_host_ns=sv.truth_track["t_host_ns"], track_base=sv.truth_track["base"],
            track_cable=sv.truth_track["cable"], track_yaw=sv.truth_track["yaw"])
    write_json(run_dir / "truth.json", {
        "survey": cfg.to_dict(),
        "outlets": [{"position_m": x.tolist(), "q_m3_s": float(q)} for x, q in zip(cfg.outlet_positions, cfg.outlet_q)],
        "q_m3_s": cfg.q, "stations": [_station_dict(k, st) for k, st in enumerate(sv.stations)],
        "plan_notes": list(sv.plan_notes),
        "background_m_s": list(cfg.background), "acquisitions": acq,
        "device_clock": {"offset_s": cfg.errors["device_clock_offset"], "drift": cfg.errors["device_clock_drift"]},
        "units": "m, s, rad; poses (x, y, theta) in the world (grating) frame"}, indent=1)
    times = {**sv.times, "truth": time.perf_counter() - t0}
    return SurveyResult(run_dir, report.out, truth_file, sv.n_uvp, sv.n_fmc, report.records, times,
                        sv.clipped_records, tuple(sv.stations), tuple(sv.plan_notes))
