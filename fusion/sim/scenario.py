"""Survey scenarios: the tank, its outlets and debris, the rig, the acquisition and the plan, from TOML.

A scenario file (the shipped ones are in ``fusion/configs/demo/``: ``survey`` for
``rhinous demo``, ``survey-quick`` for ``--quick``) holds these tables, SI units throughout
(station and plan yaws, and the debris yaw, in degrees for readability):

``[survey]``       ``name``, ``seed``, ``water_temperature`` (degC)
``[tank]``         ``size = [x, y]``, ``centre = [x, y]``, ``floor_z`` (world, m)
``[[outlet]]``     zero to three tables: ``position = [x, y]`` on the tank floor (world, m) and
                   ``q`` (m^3/s leaving through it)
``[flow]``         ``background = [x, y, z]`` (m/s, the pump's uniform return current),
                   ``outlet_radius`` (m)
``[debris]``       ``size``, ``centre = [x, y]``, ``yaw`` (deg, about the vertical), ``roughness``,
                   ``seed``
``[rig]``          ``exit_offset``, ``mount_offset``, ``true_wheel_diameter``, ``true_roller_diameter``
``[acquisition]``  UVP and FMC settings (see :func:`load_survey`)
``[errors]``       pose, clock and transport errors of the simulated rig
``[[station]]``    where to stop: ``exit = [x, y]`` (world position of the winch exit), ``depths``,
                   ``yaws`` (deg), ``flow`` (UVP sweep), ``fmc`` (sub-arrays for TFM captures)
``[plan]``         without ``[[station]]`` tables the survey plans its own stations from the
                   tank, the lattice and the reach only (:mod:`fusion.plan`): ``mode = "grid"``
                   or ``"adaptive"``, ``spacing`` (m), ``depths`` (m), ``yaws`` (deg), ``margin`` (m
                   kept between the winch exit and the tank walls), ``lattice_pitch = [x, y]`` and
                   ``lattice_origin = [x, y]`` (m: the grating's opening centres), and for the
                   adaptive plan ``target_sigma`` (m) and ``max_stations``

Every value is checked once here (:class:`~ultrasound.errors.ConfigError` naming the file,
table, key and the allowed range); the survey and the planner take the validated
:class:`SurveyConfig`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from importlib import resources

import numpy as np

from ultrasound.config import TomlChecker, read_toml

from ..plan import Station

__all__ = ["SurveyConfig", "Station", "OutletSpec", "PlanSpec", "load_survey", "MAX_OUTLETS", "PLAN_MODES"]

_CONFIGS = resources.files("fusion") / "configs" / "demo"

#: The most outlets a scenario may hold (and the leak map looks for).
MAX_OUTLETS = 3
#: ``[plan] mode`` choices; "stations" means the ``[[station]]`` tables are the plan.
PLAN_MODES = ("stations", "grid", "adaptive")

#: Input full scale of the simulated pulser-receiver at 0 dB gain, simulator units.
FULL_SCALE = 10.0
#: Default receiver gains (full scale at gain g: ``FULL_SCALE * 10**(-g / 20)`` units). UVP
#: echoes (no spreading: an ideal TGC) peak at 8-19 units in the demo surveys: -10 dB (full
#: scale 31.6 units) puts them at 0.25-0.6 of full scale. The slug's FMC echoes peak at
#: 0.0007-1.07 units: +17 dB (full scale 1.41 units) keeps the strongest at 0.76 of full scale.
UVP_GAIN_DB = -10.0
FMC_GAIN_DB = 17.0


@dataclass(frozen=True)
class OutletSpec:
    """One outlet of a scenario: world position on the tank floor (x, y, m) and flow rate (m^3/s)."""

    position: tuple
    q: float


@dataclass(frozen=True)
class PlanSpec:
    """How the survey chooses its stations (see :mod:`fusion.plan`); lengths in m, yaws in rad."""

    mode: str = "stations"
    spacing: float = 0.2
    depths: tuple = ()
    yaws: tuple = tuple(math.radians(y) for y in (0.0, 90.0, 180.0, 270.0))
    margin: float = 0.08
    lattice_pitch: tuple = (0.105, 0.035)
    lattice_origin: tuple = (0.0, 0.0)
    target_sigma: float = 0.005
    max_stations: int = 12


@dataclass
class SurveyConfig:
    """A validated survey scenario (see :func:`load_survey`); every length in m, angle in rad."""

    name: str
    source: str
    seed: int
    water_temperature: float
    tank_size: tuple
    tank_centre: tuple
    floor_z: float
    outlets: tuple
    background: tuple
    outlet_radius: float
    debris_size: tuple
    debris_centre: tuple
    debris_yaw: float
    debris_roughness: float
    debris_seed: int
    exit_offset: tuple
    mount_offset: tuple
    true_wheel_diameter: float
    true_roller_diameter: float
    acquisition: dict
    errors: dict
    plan: PlanSpec = field(default_factory=PlanSpec)
    stations: list = field(default_factory=list)

    @property
    def c(self) -> float:
        """Speed of sound in the tank's water, m/s."""
        from ultrasound.medium import sound_speed_water
        return float(sound_speed_water(self.water_temperature))

    @property
    def outlet_positions(self) -> np.ndarray:
        """The outlets (n, 3) in the world frame, m (on the tank floor)."""
        return np.array([[o.position[0], o.position[1], self.floor_z] for o in self.outlets]).reshape(-1, 3)

    @property
    def outlet_q(self) -> np.ndarray:
        """The outlets' flow rates (n,), m^3/s."""
        return np.array([o.q for o in self.outlets], dtype=np.float64)

    @property
    def q(self) -> float:
        """Total flow rate through all outlets, m^3/s."""
        return float(self.outlet_q.sum())

    @property
    def tank_bounds(self) -> np.ndarray:
        """``[[x_min, y_min], [x_max, y_max]]`` of the tank footprint (world, m)."""
        c, s = np.asarray(self.tank_centre), np.asarray(self.tank_size)
        return np.array([c - s / 2, c + s / 2])

    def to_dict(self) -> dict:
        """JSON-ready copy (tuples as lists, the plan and stations as tables)."""
        d = {k: v for k, v in self.__dict__.items() if k not in ("stations", "outlets", "plan")}
        d["outlets"] = [o.__dict__ for o in self.outlets]
        d["plan"] = self.plan.__dict__
        d["stations"] = [s.__dict__ for s in self.stations]
        return json.loads(json.dumps(d))


def _pair(ck, t, sect, key, lo, hi, default=None):
    v = t.get(key, default)
    if not (isinstance(v, (list, tuple)) and len(v) == 2 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and lo <= x <= hi
            for x in v)):
        raise ck.err(f"[{sect}] {key}", f"= {v!r} must be 2 numbers in [{lo:g}, {hi:g}] m")
    return tuple(float(x) for x in v)


def _angles(ck, t, sect, key, default=None, lim=720.0):
    v = t.get(key, default)
    if not (isinstance(v, list) and v and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                              and math.isfinite(x) and abs(x) <= lim for x in v)):
        raise ck.err(f"[{sect}] {key}", f"= {v!r} must be a non-empty list of angles in [-{lim:g}, {lim:g}] deg")
    return tuple(math.radians(float(x)) for x in v)


def _depths(ck, t, sect, floor_z, default=None):
    v = t.get("depths", default)
    if not (isinstance(v, list) and v and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and 0.01 <= x <= 3.8 for x in v)):
        raise ck.err(f"[{sect}] depths", f"= {v!r} must be a non-empty list of depths in [0.01, 3.8] m")
    for d in v:
        if -d <= floor_z + 0.02:
            raise ck.err(f"[{sect}] depths", f"= {d} m puts the sensor within 20 mm of the tank floor "
                         f"(z = {floor_z} m); the sensor must stay above z = {floor_z + 0.02:g} m")
    return tuple(float(d) for d in v)


def _inside_tank(ck, cfg, sect, key, xy, margin=0.0):
    lo, hi = cfg.tank_bounds
    if not (np.all(np.asarray(xy) >= lo + margin - 1e-12) and np.all(np.asarray(xy) <= hi - margin + 1e-12)):
        raise ck.err(f"[{sect}] {key}", f"= {list(xy)} m is outside the tank floor x in [{lo[0] + margin:g}, "
                     f"{hi[0] - margin:g}], y in [{lo[1] + margin:g}, {hi[1] - margin:g}] m")


def load_survey(name_or_path="survey") -> SurveyConfig:
    """Load and check a survey scenario TOML (shipped names: ``survey``, ``survey-quick``).

    Raises
    ------
    ConfigError
        Naming the file, table, key and the allowed range.

    Example
    -------
    >>> cfg = load_survey("survey-quick")
    >>> cfg.tank_size, round(cfg.q * 60e3, 3), len(cfg.outlets), len(cfg.stations) > 0
    ((1.16, 0.72), 14.0, 1, True)
    """
    doc, where = read_toml(name_or_path, _CONFIGS, what="survey", label=None)
    ck = TomlChecker(where)
    ck.known(doc, "", {"survey", "tank", "flow", "outlet", "debris", "rig", "acquisition", "errors", "station",
                       "plan"})
    sv, tk, fl, db = (ck.table(doc, s) for s in ("survey", "tank", "flow", "debris"))
    rg, aq, er = (ck.table(doc, s) for s in ("rig", "acquisition", "errors"))
    ck.known(sv, "survey", {"name", "seed", "water_temperature"})
    ck.known(tk, "tank", {"size", "centre", "floor_z"})
    if "q" in fl:
        raise ck.err("[flow] q", "is no longer read: give each outlet as an [[outlet]] table with "
                     "position = [x, y] (m, on the tank floor) and q (m^3/s)")
    ck.known(fl, "flow", {"background", "outlet_radius"})
    ck.known(db, "debris", {"size", "centre", "yaw", "roughness", "seed"})
    ck.known(rg, "rig", {"exit_offset", "mount_offset", "true_wheel_diameter", "true_roller_diameter"})

    cfg = SurveyConfig(
        name=ck.string(sv, "survey", "name", default="survey"), source=where,
        seed=ck.number(sv, "survey", "seed", int, 0, 2**31 - 1, 0),
        water_temperature=ck.number(sv, "survey", "water_temperature", float, 0.0, 95.0, 20.0, "degC"),
        tank_size=_pair(ck, tk, "tank", "size", 0.1, 20.0), tank_centre=_pair(ck, tk, "tank", "centre", -20.0, 20.0),
        floor_z=ck.number(tk, "tank", "floor_z", float, -3.8, -0.05, None, "m"),
        outlets=(),
        background=tuple(ck.vec3(fl, "flow", "background", 1.0, (0.0, 0.0, 0.0))),
        outlet_radius=ck.number(fl, "flow", "outlet_radius", float, 1e-3, 0.1, 5e-3, "m"),
        debris_size=tuple(ck.vec3(db, "debris", "size", 1.0)),
        debris_centre=_pair(ck, db, "debris", "centre", -20.0, 20.0),
        debris_yaw=math.radians(ck.number(db, "debris", "yaw", float, -360.0, 360.0, 0.0, "deg")),
        debris_roughness=ck.number(db, "debris", "roughness", float, 0.0, 0.01, 2e-3, "m"),
        debris_seed=ck.number(db, "debris", "seed", int, 0, 2**31 - 1, 0),
        exit_offset=tuple(ck.vec3(rg, "rig", "exit_offset", 2.0)),
        mount_offset=tuple(ck.vec3(rg, "rig", "mount_offset", 0.5)),
        true_wheel_diameter=ck.number(rg, "rig", "true_wheel_diameter", float, 0.05, 1.0, 0.3, "m"),
        true_roller_diameter=ck.number(rg, "rig", "true_roller_diameter", float, 0.005, 0.5, 0.04, "m"),
        acquisition={}, errors={})
    if any(s <= 0 for s in cfg.debris_size):
        raise ck.err("[debris] size", f"= {list(cfg.debris_size)} must be 3 positive lengths in m")
    _inside_tank(ck, cfg, "debris", "centre", cfg.debris_centre)

    ots = ck.tables(doc, "outlet")
    if len(ots) > MAX_OUTLETS:
        raise ck.err("[[outlet]]", f"must be 0 to {MAX_OUTLETS} tables, got {len(ots)}")
    outlets = []
    for i, t in enumerate(ots):
        sect = f"outlet {i}"
        ck.known(t, sect, {"position", "q"})
        pos = _pair(ck, t, sect, "position", -20.0, 20.0)
        _inside_tank(ck, cfg, sect, "position", pos)
        outlets.append(OutletSpec(pos, ck.number(t, sect, "q", float, 0.0, 0.1, None, "m^3/s")))
    cfg.outlets = tuple(outlets)

    a = {
        "probe": ck.string(aq, "acquisition", "probe", default="rhinous-dual-4mhz"),
        "fs": ck.number(aq, "acquisition", "fs", float, 2e6, 200e6, 16e6, "Hz"),
        "prf": ck.number(aq, "acquisition", "prf", float, 10.0, 20e3, 1e3, "Hz"),
        "n_pulses": ck.number(aq, "acquisition", "n_pulses", int, 8, 4096, 64),
        "density": ck.number(aq, "acquisition", "density", float, 1e6, 1e11, 2e8, "1/m^3"),
        "snr_db": ck.number(aq, "acquisition", "snr_db", float, -10.0, 120.0, 20.0, "dB"),
        "first_gate": ck.number(aq, "acquisition", "first_gate", float, 5e-3, 1.0, 0.03, "m"),
        "gate_spacing": ck.number(aq, "acquisition", "gate_spacing", float, 2e-4, 0.1, 4e-3, "m"),
        "gate_length": ck.number(aq, "acquisition", "gate_length", float, 2e-4, 0.1, 3e-3, "m"),
        "fmc_fs": ck.number(aq, "acquisition", "fmc_fs", float, 2e6, 200e6, 20e6, "Hz"),
        "fmc_snr_db": ck.number(aq, "acquisition", "fmc_snr_db", float, -10.0, 120.0, 30.0, "dB"),
        "fmc_slab": ck.number(aq, "acquisition", "fmc_slab", float, 2e-4, 0.02, 1.5e-3, "m"),
        "fmc_half_width": ck.number(aq, "acquisition", "fmc_half_width", float, 5e-3, 0.2, 0.03, "m"),
        "fmc_image_half_width": ck.number(aq, "acquisition", "fmc_image_half_width", float, 2e-3, 0.2, 0.012, "m"),
        "gain_db": ck.number(aq, "acquisition", "gain_db", float, -20.0, 80.0, UVP_GAIN_DB, "dB"),
        "fmc_gain_db": ck.number(aq, "acquisition", "fmc_gain_db", float, -20.0, 80.0, FMC_GAIN_DB, "dB"),
    }
    ck.known(aq, "acquisition", set(a) | {"thetas"})
    th = aq.get("thetas", [0.0])
    if not (isinstance(th, list) and th and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                 and abs(x) <= 0.6 for x in th)):
        raise ck.err("[acquisition] thetas", f"= {th!r} must be a non-empty list of angles in [-0.6, 0.6] rad")
    a["thetas"] = [float(x) for x in th]
    cfg.acquisition = a
    e = {
        "vo_scale": ck.number(er, "errors", "vo_scale", float, -0.2, 0.2, 0.0),
        "vo_heading_walk": ck.number(er, "errors", "vo_heading_walk", float, 0.0, 0.5, 0.0, "rad/sqrt(m)"),
        "vo_noise": ck.number(er, "errors", "vo_noise", float, 0.0, 0.1, 0.0, "m/sqrt(m)"),
        "vo_rate": ck.number(er, "errors", "vo_rate", float, 1.0, 200.0, 20.0, "Hz"),
        "pose_rate": ck.number(er, "errors", "pose_rate", float, 1.0, 500.0, 20.0, "Hz"),
        "device_clock_offset": ck.number(er, "errors", "device_clock_offset", float, -1e6, 1e6, 0.0, "s"),
        "device_clock_drift": ck.number(er, "errors", "device_clock_drift", float, -1e-3, 1e-3, 0.0),
    }
    ck.known(er, "errors", set(e) | {"host_latency"})
    e["host_latency"] = _pair(ck, er, "errors", "host_latency", 0.0, 1.0) if "host_latency" in er else (0.0, 0.0)
    if e["host_latency"][1] < e["host_latency"][0]:
        raise ck.err("[errors] host_latency", f"= {list(e['host_latency'])} must be [min, max] with min <= max")
    cfg.errors = e

    sts = ck.tables(doc, "station")
    for i, t in enumerate(sts):
        sect = f"station {i}"
        ck.known(t, sect, {"exit", "depths", "yaws", "flow", "fmc"})
        fmc = t.get("fmc", [])
        if not (isinstance(fmc, list) and all(s in ("upper", "lower") for s in fmc)):
            raise ck.err(f"[{sect}] fmc", f"= {fmc!r} must list sub-arrays 'upper' / 'lower'")
        flow = t.get("flow", False)
        if not isinstance(flow, bool):
            raise ck.err(f"[{sect}] flow", f"= {flow!r} must be true or false")
        ex = _pair(ck, t, sect, "exit", -20.0, 20.0)
        cfg.stations.append(Station(ex, _depths(ck, t, sect, cfg.floor_z), _angles(ck, t, sect, "yaws"),
                                    flow, tuple(fmc)))
    cfg.plan = _plan(ck, doc.get("plan"), cfg, bool(sts))
    return cfg


def _plan(ck, pl, cfg, has_stations) -> PlanSpec:
    if pl is None:
        if has_stations:
            return PlanSpec(mode="stations")
        pl = {"mode": "grid"}
    ck.known(pl, "plan", {"mode", "spacing", "depths", "yaws", "margin", "lattice_pitch", "lattice_origin",
                          "target_sigma", "max_stations"})
    mode = ck.string(pl, "plan", "mode", PLAN_MODES, "stations" if has_stations else "grid")
    if mode == "stations" and not has_stations:
        raise ck.err("[plan] mode", "= 'stations' needs [[station]] tables; or choose 'grid' or 'adaptive'")
    if mode != "stations" and has_stations:
        raise ck.err("[plan] mode", f"= {mode!r} plans its own stations: remove the [[station]] tables "
                     "(the planner must not be told where to look)")
    span = float(min(cfg.tank_size))
    default_depth = round(-cfg.floor_z - 0.10, 6)      # 100 mm above the floor
    p = PlanSpec(
        mode=mode,
        spacing=ck.number(pl, "plan", "spacing", float, 0.02, 20.0, 0.2, "m"),
        depths=_depths(ck, pl, "plan", cfg.floor_z, [default_depth]),
        yaws=_angles(ck, pl, "plan", "yaws", [0.0, 90.0, 180.0, 270.0]),
        margin=ck.number(pl, "plan", "margin", float, 0.0, span / 2, 0.08, "m"),
        lattice_pitch=_pair(ck, pl, "plan", "lattice_pitch", 1e-3, 10.0, [0.105, 0.035]),
        lattice_origin=_pair(ck, pl, "plan", "lattice_origin", -20.0, 20.0, [0.0, 0.0]),
        target_sigma=ck.number(pl, "plan", "target_sigma", float, 1e-4, 1.0, 0.005, "m"),
        max_stations=ck.number(pl, "plan", "max_stations", int, 1, 200, 12))
    return p
