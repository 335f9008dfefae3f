"""The simulated phased-array pulser-receiver: 14 receive channels, delay laws, PRF, gain, fs.

The embedded default device of rhinous. Each pulse fires one :class:`~acquisition.scene.Shot`
of the scene's transmit sequence (cycled) on the dual-plane probe: the delay law of the
firing sub-array(s) from :func:`ultrasound.steering.delay_law`, the other sub-array
silent, all 14 elements receiving. The RF comes from :func:`ultrasound.simulate.transmit`
for the scene's point reflectors, tracer particles (advected at the scene velocity and
wrapped inside their region) and wall surfaces, plus white noise at ``snr_db``; it is
amplified by ``gain_db`` and quantised to int16 counts with ``full_scale`` simulator
units at 0 dB mapping to 32767.

A device is configured (scene, overrides), armed, and read; :meth:`read` returns one
:class:`~acquisition.records.Record` per pulse with the device time ``pulse / prf``.
"""

from __future__ import annotations

import time

import numpy as np

from ultrasound.errors import ParameterError

from .errors import TransportTimeout
from .records import Record, now_ns
from .scene import Scene, load_scene

__all__ = ["SimulatedArrayDevice", "SimulatedEncoder"]


class SimulatedArrayDevice:
    """The simulated 14-channel pulser-receiver for a scene.

    Parameters
    ----------
    scene : Scene or str
        A loaded scene or a name / path for :func:`~acquisition.scene.load_scene`.
    realtime : bool
        Pace :meth:`read` to the PRF (the simulator is usually slower than 1 kHz; then
        records come as fast as they are computed and ``device time`` still advances
        by 1 / PRF per pulse).
    stream : str
        Stream name of the records (default ``"rf"``).
    **overrides
        Device settings replacing the scene's ``[device]`` values (fs, n_samples, prf,
        gain_db, t0, snr_db, full_scale).

    Example
    -------
    >>> dev = SimulatedArrayDevice("demo-tank", n_samples=500)
    >>> with dev:
    ...     dev.arm(); r = dev.read()
    >>> r.payload.shape, r.payload.dtype.name, r.metadata["shot"]["subarray"]
    ((14, 500), 'int16', 'upper')
    """

    n_channels = 14

    def __init__(self, scene, *, realtime: bool = False, stream: str = "rf", **overrides):
        from ultrasound.array import load_probe

        self.scene: Scene = scene if isinstance(scene, Scene) else load_scene(scene)
        self.settings = dict(self.scene.device)
        self.configure(**overrides)
        self.probe = load_probe(self.scene.probe)
        self.realtime = bool(realtime)
        self.stream = stream
        self.c = self.scene.c
        self._armed = False
        self._closed = False
        self._pulse = 0
        self._rng = np.random.default_rng(self.scene.seed)
        self._laws = [self._law(s) for s in self.scene.shots]
        self._static: dict[int, np.ndarray] = {}
        p = self.scene.particles
        if p is not None:
            lo, hi = np.array(p["region_min"]), np.array(p["region_max"])
            self._p0 = lo + (hi - lo) * self._rng.random((p["count"], 3))
            self._plo, self._phi = lo, hi
        self._surfaces = []
        for w in self.scene.walls:
            from ultrasound.simulate import mesh_scatterers, plane_mesh
            v, f = plane_mesh(w["center"], w["normal"], w["size"])
            self._surfaces.append(mesh_scatterers(v, f, spacing=w["spacing"]))

    # ------------------------------------------------------------------ configuration
    def configure(self, **settings) -> None:
        """Change device settings (same keys and ranges as the scene's ``[device]``)."""
        from .scene import _DEVICE_KEYS
        for k, v in settings.items():
            if v is None:
                continue
            if k not in _DEVICE_KEYS:
                raise ParameterError(f"unknown device setting {k!r}; allowed: {sorted(_DEVICE_KEYS)}")
            typ, lo, hi, _, unit = _DEVICE_KEYS[k]
            if not lo <= v <= hi:
                raise ParameterError(f"{k} = {v!r} {unit} is outside the allowed range [{lo:g}, {hi:g}] {unit}")
            self.settings[k] = typ(v)
        s = self.settings
        if 1.0 / s["prf"] < s["t0"] + s["n_samples"] / s["fs"]:
            raise ParameterError(f"prf = {s['prf']:g} Hz: the pulse period is shorter than the record "
                                 f"(t0 + n_samples / fs = {s['t0'] + s['n_samples'] / s['fs']:g} s)")
        if hasattr(self, "_static"):
            self._static = {}

    def _law(self, shot) -> tuple[np.ndarray, np.ndarray]:
        from ultrasound.steering import delay_law
        delays, apod = np.zeros(14), np.zeros(14)
        for k, sub in enumerate(("upper", "lower")):
            if shot.subarray in (sub, "both"):
                arr = self.probe.subarray(sub)
                delays[7 * k:7 * k + 7] = delay_law(arr, c=self.scene.c, theta=shot.theta,
                                                    focus_range=shot.focus_range,
                                                    allow_grating_lobes=self.scene.allow_grating_lobes)
                apod[7 * k:7 * k + 7] = 1.0
        return delays, apod

    def describe(self) -> dict:
        """Stream description: dtype, shape, units and the device configuration."""
        return {"dtype": "int16", "shape": (self.n_channels, self.settings["n_samples"]), "units": "counts",
                "description": "14-channel RF (upper sub-array channels 0-6, lower 7-13), simulated",
                "attrs": {"device": "sim", "settings": self.settings, "c_m_s": self.c,
                          "volts_per_count": None, "counts_full_scale": 32767,
                          "probe": self.scene.probe, "scene": self.scene.to_dict(),
                          "delay_laws_s": [d.tolist() for d, _ in self._laws],
                          "apodization": [a.tolist() for _, a in self._laws]}}

    # ------------------------------------------------------------------ acquisition
    def arm(self) -> None:
        """Start the pulse clock."""
        if self._closed:
            raise ParameterError("device is closed")
        self._armed = True
        self._t_arm = time.monotonic()

    def _rf(self, k_shot: int, t: float) -> np.ndarray:
        from ultrasound.simulate import add_noise, transmit
        s = self.settings
        delays, apod = self._laws[k_shot]
        kw = dict(c=self.c, fs=s["fs"], n_samples=s["n_samples"], t0=s["t0"], apodization=apod)
        if k_shot not in self._static:
            static = np.zeros((14, s["n_samples"]), np.float64)
            if len(self.scene.points):
                static += transmit(self.probe, delays, self.scene.points, self.scene.amplitudes, **kw)
            for surf in self._surfaces:
                static += transmit(self.probe, delays, surf, **kw)
            self._static[k_shot] = static
        rf = self._static[k_shot].copy()
        p = self.scene.particles
        if p is not None:
            span = self._phi - self._plo
            pos = self._plo + np.mod(self._p0 + np.asarray(p["velocity"]) * t - self._plo, span)
            rf += transmit(self.probe, delays, pos, np.full(len(pos), p["amplitude"]), **kw)
        if s["snr_db"] < 120:
            rf = add_noise(rf, s["snr_db"], rng=self._rng)
        return rf

    def read(self, timeout: float = 5.0) -> Record:
        """The next pulse's record (raises TransportTimeout if not armed within ``timeout``)."""
        if not self._armed:
            raise TransportTimeout("read() before arm(): the simulated device is not pulsing")
        s = self.settings
        k = self._pulse
        t_dev = k / s["prf"]
        if self.realtime:
            wait = self._t_arm + t_dev - time.monotonic()
            if wait > timeout:
                raise TransportTimeout(f"next pulse due in {wait:.3f} s > timeout {timeout} s")
            if wait > 0:
                time.sleep(wait)
        k_shot = k % len(self._laws)
        t_host = now_ns()
        rf = self._rf(k_shot, t_dev)
        counts = np.clip(np.rint(rf * (10 ** (s["gain_db"] / 20) / s["full_scale"] * 32767)), -32768, 32767)
        shot = self.scene.shots[k_shot]
        meta = {"shot_index": k_shot, "shot": {"subarray": shot.subarray, "theta": shot.theta,
                                               "focus_range": shot.focus_range},
                "clipped": int(np.count_nonzero(np.abs(counts) >= 32767))}
        self._pulse += 1
        return Record(self.stream, k, t_host, t_dev, counts.astype(np.int16), meta)

    def disarm(self) -> None:
        self._armed = False

    def close(self) -> None:
        self._armed = False
        self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class SimulatedEncoder:
    """A winch encoder counter: counts = round(speed * t / metres_per_count).

    Example
    -------
    >>> enc = SimulatedEncoder(speed=0.01, metres_per_count=1e-4, rate=100.0)
    >>> [int(enc.read().payload) for _ in range(3)]
    [0, 1, 2]
    """

    def __init__(self, *, speed: float, metres_per_count: float, rate: float, stream: str = "winch"):
        self.speed, self.mpc, self.rate, self.stream = float(speed), float(metres_per_count), float(rate), stream
        self._k = 0

    def describe(self) -> dict:
        return {"dtype": "int64", "shape": (), "units": "counts",
                "description": "winch encoder counter (simulated)",
                "attrs": {"metres_per_count": self.mpc, "rate_hz": self.rate, "speed_m_s": self.speed}}

    def read(self, timeout: float = 1.0) -> Record:
        t = self._k / self.rate
        rec = Record(self.stream, self._k, now_ns(), t, np.int64(round(self.speed * t / self.mpc)))
        self._k += 1
        return rec
