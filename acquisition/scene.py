"""Scene files for the simulated pulser-receiver: TOML, validated with errors naming file, key, range.

A scene describes the water, the simulated device settings, the transmit sequence and
what is in the tank, in the sensor frame (X range, upper sub-array along Y, lower
along Z; metres, seconds, hertz, radians). Shipped scenes live in
``acquisition/scenes/`` (see :func:`available_scenes`); the keys are documented in
``docs/acquisition.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ultrasound.config import TomlChecker, read_toml
from ultrasound.errors import ConfigError  # noqa: F401  (documented as raised here)

__all__ = ["Scene", "Shot", "load_scene", "available_scenes", "device_defaults", "SCENE_DIR"]

SCENE_DIR = Path(__file__).with_name("scenes")

_DEVICE_KEYS = {  # key: (type, lo, hi, default, unit)
    "fs": (float, 1e6, 200e6, 40e6, "Hz"),
    "n_samples": (int, 16, 65536, 2000, "samples"),
    "prf": (float, 1.0, 20000.0, 1000.0, "Hz"),
    "gain_db": (float, -20.0, 80.0, 20.0, "dB"),
    "t0": (float, 0.0, 1e-3, 0.0, "s"),
    "snr_db": (float, -20.0, 120.0, 40.0, "dB"),
    "full_scale": (float, 1e-6, 1e6, 1.0, "simulator units at 0 dB"),
}


def device_defaults() -> dict:
    """The default ``[device]`` settings (a fresh dict; units as in ``docs/acquisition.md``).

    Example
    -------
    >>> d = device_defaults()
    >>> d["fs"], d["n_samples"], d["gain_db"]
    (40000000.0, 2000, 20.0)
    """
    return {k: v[0](v[3]) for k, v in _DEVICE_KEYS.items()}


@dataclass(frozen=True)
class Shot:
    """One transmit event: which sub-array fires, steering angle (rad), focal range (m or None)."""

    subarray: str = "upper"
    theta: float = 0.0
    focus_range: float | None = None


@dataclass
class Scene:
    """A validated scene (see :func:`load_scene`)."""

    name: str
    source: str
    water_temperature: float = 20.0
    probe: str = "rhinous-dual-4mhz"
    device: dict = field(default_factory=dict)
    allow_grating_lobes: bool = True
    shots: list[Shot] = field(default_factory=lambda: [Shot()])
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    amplitudes: np.ndarray = field(default_factory=lambda: np.zeros(0))
    particles: dict | None = None
    walls: list[dict] = field(default_factory=list)
    winch: dict | None = None
    seed: int = 0
    description: str = ""

    @property
    def c(self) -> float:
        from ultrasound.medium import sound_speed_water
        return float(sound_speed_water(self.water_temperature))

    def to_dict(self) -> dict:
        """JSON-serialisable form (stored in the run metadata)."""
        return {"name": self.name, "source": self.source, "water_temperature_degC": self.water_temperature,
                "c_m_s": self.c, "probe": self.probe, "device": self.device,
                "allow_grating_lobes": self.allow_grating_lobes,
                "shots": [s.__dict__ for s in self.shots], "points": self.points.tolist(),
                "amplitudes": self.amplitudes.tolist(), "particles": self.particles, "walls": self.walls,
                "winch": self.winch, "seed": self.seed}


def available_scenes() -> list[str]:
    """Names of the scenes shipped with the package."""
    return sorted(p.stem for p in SCENE_DIR.glob("*.toml"))


def load_scene(name_or_path) -> Scene:
    """Load and validate a scene from a shipped name (``"demo-tank"``) or a TOML path.

    Raises
    ------
    ConfigError
        Naming the file, the key and the allowed range.

    Example
    -------
    >>> s = load_scene("demo-tank")
    >>> s.probe, s.device["prf"], len(s.shots) > 0
    ('rhinous-dual-4mhz', 1000.0, True)
    """
    doc, src = read_toml(name_or_path, SCENE_DIR, what="scene")
    stem = Path(src).stem
    ck = TomlChecker(src)
    ck.known(doc, "", {"scene", "device", "shot", "point", "particles", "wall", "winch"})
    sc = ck.optional_table(doc, "scene") or {}
    ck.known(sc, "scene", {"name", "description", "water_temperature", "seed"})
    if not isinstance(sc.get("name", stem), str):
        raise ck.err("[scene] name", "must be a string")
    scene = Scene(name=sc.get("name", stem), source=src, description=str(sc.get("description", "")))
    scene.water_temperature = ck.number(sc, "scene", "water_temperature", float, 0.0, 95.0, 20.0, "degC")
    scene.seed = ck.number(sc, "scene", "seed", int, 0, 2**31 - 1, 0)

    dev = ck.optional_table(doc, "device") or {}
    ck.known(dev, "device", set(_DEVICE_KEYS) | {"probe", "allow_grating_lobes"})
    probe = dev.get("probe", "rhinous-dual-4mhz")
    from ultrasound.array import DualPlaneArray, load_probe
    try:
        arr = load_probe(probe)
    except Exception as exc:
        raise ck.err("[device] probe", f"= {probe!r} cannot be loaded: {exc}") from None
    if not isinstance(arr, DualPlaneArray):
        raise ck.err("[device] probe", f"= {probe!r} is not a dual-plane (14-channel) probe")
    scene.probe = probe
    scene.device = {k: ck.number(dev, "device", k, t, lo, hi, d, u) for k, (t, lo, hi, d, u) in _DEVICE_KEYS.items()}
    f0 = max(arr.upper.f0, arr.lower.f0)
    if scene.device["fs"] <= 2 * f0 * (1 + arr.upper.bandwidth / 2):
        raise ck.err("[device] fs", f"= {scene.device['fs']:g} Hz must exceed 2 f_max = "
                     f"{2 * f0 * (1 + arr.upper.bandwidth / 2):g} Hz for probe {probe}")
    if 1.0 / scene.device["prf"] < scene.device["t0"] + scene.device["n_samples"] / scene.device["fs"]:
        raise ck.err("[device] prf", f"= {scene.device['prf']:g} Hz: the pulse period is shorter than the "
                     "record length t0 + n_samples / fs")
    agl = dev.get("allow_grating_lobes", True)
    if not isinstance(agl, bool):
        raise ck.err("[device] allow_grating_lobes", f"= {agl!r} must be true or false")
    scene.allow_grating_lobes = agl

    shots = ck.tables(doc, "shot", [{}])
    if not shots or len(shots) > 256:
        raise ck.err("[[shot]]", "must be a list of 1 to 256 tables")
    scene.shots = []
    for i, s in enumerate(shots):
        sect = f"shot {i}"
        ck.known(s, sect, {"subarray", "theta", "focus_range"})
        sub = s.get("subarray", "upper")
        if sub not in ("upper", "lower", "both"):
            raise ck.err(f"[{sect}] subarray", f"= {sub!r} must be 'upper', 'lower' or 'both'")
        theta = ck.number(s, sect, "theta", float, -math.pi / 2 * 0.99, math.pi / 2 * 0.99, 0.0, "rad")
        fr = ck.number(s, sect, "focus_range", float, 1e-3, 10.0, -1.0, "m") if "focus_range" in s else None
        scene.shots.append(Shot(sub, theta, fr))

    pts = ck.tables(doc, "point")
    pos, amp = [], []
    for i, t in enumerate(pts):
        ck.known(t, f"point {i}", {"position", "amplitude"})
        pos.append(ck.vec3(t, f"point {i}", "position", 5.0))
        amp.append(ck.number(t, f"point {i}", "amplitude", float, 0.0, 1e3, 1.0))
    scene.points = np.array(pos, dtype=np.float64).reshape(-1, 3)
    scene.amplitudes = np.array(amp, dtype=np.float64)
    for i, x in enumerate(scene.points[:, 0]):
        if x < 2e-3:
            raise ck.err(f"[point {i}] position", f"x = {x} m must be >= 0.002 m (in front of the sensor)")

    if (t := ck.optional_table(doc, "particles")) is not None:
        ck.known(t, "particles", {"count", "region_min", "region_max", "velocity", "amplitude"})
        part = {"count": ck.number(t, "particles", "count", int, 1, 100000),
                "region_min": ck.vec3(t, "particles", "region_min", 5.0),
                "region_max": ck.vec3(t, "particles", "region_max", 5.0),
                "velocity": ck.vec3(t, "particles", "velocity", 10.0, (0, 0, 0)),
                "amplitude": ck.number(t, "particles", "amplitude", float, 0.0, 1e3, 0.05)}
        lo, hi = np.array(part["region_min"]), np.array(part["region_max"])
        if np.any(hi <= lo) or lo[0] < 2e-3:
            raise ck.err("[particles] region_min/region_max", f"= {lo.tolist()}/{hi.tolist()} must satisfy "
                         "min < max on every axis and min x >= 0.002 m")
        scene.particles = part

    for i, t in enumerate(ck.tables(doc, "wall")):
        sect = f"wall {i}"
        ck.known(t, sect, {"center", "normal", "size", "spacing"})
        w = {"center": ck.vec3(t, sect, "center", 5.0), "normal": ck.vec3(t, sect, "normal", 1e3),
             "spacing": ck.number(t, sect, "spacing", float, 5e-5, 5e-3, 2.5e-4, "m")}
        size = t.get("size")
        if not (isinstance(size, list) and len(size) == 2 and all(
                isinstance(x, (int, float)) and 1e-3 <= x <= 2.0 for x in size)):
            raise ck.err(f"[{sect}] size", f"= {size!r} must be 2 side lengths in [0.001, 2] m")
        w["size"] = [float(x) for x in size]
        if np.linalg.norm(w["normal"]) == 0:
            raise ck.err(f"[{sect}] normal", "must not be the zero vector")
        if (w["size"][0] * w["size"][1]) / w["spacing"] ** 2 > 2e5:
            raise ck.err(f"[{sect}] spacing", f"= {w['spacing']} m gives more than 200000 samples for size "
                         f"{w['size']} m; use a coarser spacing or a smaller wall")
        scene.walls.append(w)

    if (t := ck.optional_table(doc, "winch")) is not None:
        ck.known(t, "winch", {"speed", "metres_per_count", "rate"})
        scene.winch = {"speed": ck.number(t, "winch", "speed", float, -5.0, 5.0, 0.01, "m/s"),
                       "metres_per_count": ck.number(t, "winch", "metres_per_count", float, 1e-7, 1.0, 1e-4, "m"),
                       "rate": ck.number(t, "winch", "rate", float, 0.1, 10000.0, 100.0, "Hz")}
    if len(scene.points) == 0 and scene.particles is None and not scene.walls:
        raise ck.err("scene", "has nothing in the water: give [[point]], [particles] or [[wall]]")
    return scene
