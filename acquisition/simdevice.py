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
:class:`~acquisition.records.Record` per pulse with the device time ``pulse / prf``. Both
devices here implement :class:`acquisition.device.Device`; the RF stream attributes of
:meth:`SimulatedArrayDevice.describe` follow :class:`acquisition.rfstream.RFStreamInfo`.

Besides the scene's cycled shots, an armed device fires on demand, with the same gain,
full scale, int16 quantisation, noise setting, clocks and record metadata:

* :meth:`SimulatedArrayDevice.fire_ensemble`: a UVP pulse ensemble of tracer particles
  moving with any :class:`ultrasound.simulate.FlowField` (``WallSink``, ...), fired by one
  sub-array with a steered / focused, apodised delay law; one record per pulse holding
  that sub-array's 7 receive channels (:func:`ultrasound.simulate.ensemble`);
* :meth:`SimulatedArrayDevice.capture_fmc`: a full-matrix capture (every element of one
  sub-array fires in turn, all 7 receive) of point scatterers or
  :class:`ultrasound.simulate.SurfaceScatterers`; one (7, 7, n) record
  (:func:`ultrasound.simulate.full_matrix`).

Every record's metadata holds ``scale``, the simulator units per count
(``full_scale / 10**(gain_db / 20) / 32767``), and ``clipped``, the samples at full scale.
The device clock is ``clock_offset + (1 + clock_drift) * t`` of the true time ``t`` (the
pulse counter's ``pulse / prf`` or the ``clock`` callable given to the constructor).
"""

from __future__ import annotations

import time

import numpy as np

from ultrasound.errors import ParameterError

from .errors import TransportTimeout
from .records import Record, now_ns
from .scene import Scene, device_defaults, load_scene

__all__ = ["SimulatedArrayDevice", "SimulatedEncoder"]


class SimulatedArrayDevice:
    """The simulated 14-channel pulser-receiver for a scene.

    Parameters
    ----------
    scene : Scene, str or None
        A loaded scene or a name / path for :func:`~acquisition.scene.load_scene`; None
        for a device with nothing to cycle (only :meth:`fire_ensemble` and
        :meth:`capture_fmc`, of what the caller gives them).
    realtime : bool
        Pace :meth:`read` to the PRF (the simulator is usually slower than 1 kHz; then
        records come as fast as they are computed and ``device time`` still advances
        by 1 / PRF per pulse).
    stream : str
        Stream name of the records (default ``"rf"``).
    probe : str, optional
        Probe name or path (dual-plane; default ``"rhinous-dual-4mhz"``), only with ``scene=None``.
    water_temperature : float, optional
        Water temperature in degC (c from Marczak 1997; default 20), only with ``scene=None``.
    clock : callable, optional
        ``clock() -> t`` (s): the true time of the next pulse (e.g. a simulation clock);
        default the pulse counter, ``pulse / prf``.
    host_ns : callable, optional
        ``host_ns(t) -> int``: the host monotonic stamp (ns) of a pulse at true time ``t``
        (e.g. a simulated host clock plus transport delay); default
        :func:`time.monotonic_ns` at the acquisition plus the pulse's offset in it.
    clock_offset, clock_drift : float
        The device clock: ``t_device = clock_offset + (1 + clock_drift) * t`` (s; drift in
        [-0.01, 0.01]).
    rng : numpy.random.Generator or int, optional
        Particles and noise (default: a generator seeded with the scene's ``seed``).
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

    def __init__(self, scene=None, *, realtime: bool = False, stream: str = "rf", probe: str | None = None,
                 water_temperature: float | None = None, clock=None, host_ns=None, clock_offset: float = 0.0,
                 clock_drift: float = 0.0, rng=None, **overrides):
        from ultrasound.array import load_probe

        if scene is None:
            scene = Scene(name="empty", source="<none>", probe=probe or "rhinous-dual-4mhz",
                          water_temperature=20.0 if water_temperature is None else float(water_temperature),
                          shots=[], description="no scene: fire_ensemble / capture_fmc only")
        else:
            scene = scene if isinstance(scene, Scene) else load_scene(scene)
            if probe is not None or water_temperature is not None:
                raise ParameterError("probe and water_temperature come from the scene; give them only "
                                     "without a scene (scene=None)")
        self.scene: Scene = scene
        self.probe = load_probe(self.scene.probe)
        self.settings = {**device_defaults(), **self.scene.device}
        self.configure(**overrides)
        self.realtime = bool(realtime)
        self.stream = stream
        self.c = self.scene.c
        if not (callable(clock) or clock is None) or not (callable(host_ns) or host_ns is None):
            raise ParameterError("clock and host_ns must be callables (clock() -> s, host_ns(t_s) -> ns) or None")
        self._clock, self._host_ns = clock, host_ns
        self.clock_offset = float(clock_offset)
        self.clock_drift = float(clock_drift)
        if not (np.isfinite(self.clock_offset) and -1e-2 <= self.clock_drift <= 1e-2):
            raise ParameterError(f"clock_offset = {clock_offset!r} s must be finite and clock_drift = "
                                 f"{clock_drift!r} in [-0.01, 0.01]")
        self._armed = False
        self._closed = False
        self._pulse = 0
        self._seq: dict[str, int] = {}
        self._rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(
            self.scene.seed if rng is None else rng)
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
        """Change device settings (same keys and ranges as the scene's ``[device]``).

        All-or-nothing: on an error no setting changes.
        """
        from .scene import _DEVICE_KEYS
        new = dict(self.settings)
        for k, v in settings.items():
            if v is None:
                continue
            if k not in _DEVICE_KEYS:
                raise ParameterError(f"unknown device setting {k!r}; allowed: {sorted(_DEVICE_KEYS)}")
            typ, lo, hi, _, unit = _DEVICE_KEYS[k]
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not lo <= v <= hi:
                raise ParameterError(f"{k} = {v!r} {unit} is outside the allowed range [{lo:g}, {hi:g}] {unit}")
            new[k] = typ(v)
        s = new
        if 1.0 / s["prf"] < s["t0"] + s["n_samples"] / s["fs"]:
            raise ParameterError(f"prf = {s['prf']:g} Hz: the pulse period is shorter than the record "
                                 f"(t0 + n_samples / fs = {s['t0'] + s['n_samples'] / s['fs']:g} s)")
        up = self.probe.upper
        f_max = max(up.f0, self.probe.lower.f0) * (1 + up.bandwidth / 2)
        if s["fs"] <= 2 * f_max:
            raise ParameterError(f"fs = {s['fs']:g} Hz must exceed 2 f_max = {2 * f_max:g} Hz for probe "
                                 f"{self.scene.probe}")
        self.settings = new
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
        """Stream description (``Recorder.add_stream`` keywords): dtype, shape, units and attrs.

        ``attrs`` holds the RF stream schema (:class:`acquisition.rfstream.RFStreamInfo`) and
        the device configuration: ``settings`` (every device setting), ``scene``, the delay
        laws and apodizations of the cycled shots.
        """
        from .rfstream import RFStreamInfo
        s = self.settings
        up, lo = self.probe.upper, self.probe.lower
        info = RFStreamInfo(fs_hz=s["fs"], n_channels=self.n_channels, n_samples=s["n_samples"], dtype="int16",
                            t0_s=s["t0"], prf_hz=s["prf"], c_m_s=self.c, f0_hz=up.f0 if up.f0 == lo.f0 else None,
                            channel_order="upper sub-array elements 0-6, lower sub-array elements 0-6 as "
                                          "channels 7-13", probe=self.scene.probe, stream=self.stream,
                            gain_db=s["gain_db"], counts_full_scale=32767, device="sim")
        return {"dtype": "int16", "shape": (self.n_channels, s["n_samples"]), "units": "counts",
                "description": "14-channel RF (upper sub-array channels 0-6, lower 7-13), simulated",
                "attrs": {**info.to_attrs(), "settings": s, "volts_per_count": None,
                          "scene": self.scene.to_dict(),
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
        from ultrasound.simulate import ReceiveWindow, add_noise, transmit
        s = self.settings
        delays, apod = self._laws[k_shot]
        kw = dict(window=ReceiveWindow(self.c, s["fs"], s["n_samples"], s["t0"]), apodization=apod)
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

    # -- clocks, quantiser
    @property
    def scale(self) -> float:
        """Simulator units per count at the present gain: ``full_scale / 10**(gain_db / 20) / 32767``."""
        s = self.settings
        return s["full_scale"] / 10 ** (s["gain_db"] / 20) / 32767.0

    def _quantise(self, rf: np.ndarray) -> tuple[np.ndarray, int]:
        counts = np.clip(np.rint(np.asarray(rf, np.float64) / self.scale), -32768, 32767)
        return counts.astype(np.int16), int(np.count_nonzero(np.abs(counts) >= 32767))

    def _now(self) -> float:
        """The true time of the next pulse, s: the ``clock`` callable, else the pulse counter."""
        return float(self._clock()) if self._clock is not None else self._pulse / self.settings["prf"]

    def _t_device(self, t: float) -> float:
        return self.clock_offset + (1.0 + self.clock_drift) * t

    def _stamp(self, t: float, t_first: float, host_first: int) -> int:
        if self._host_ns is not None:
            return int(self._host_ns(t))
        return host_first + int(round((t - t_first) * 1e9))

    def _next_seq(self, stream: str) -> int:
        k = self._seq.get(stream, 0)
        self._seq[stream] = k + 1
        return k

    def _check_armed(self):
        if not self._armed:
            raise TransportTimeout("the simulated device is not armed (call arm() first): it is not pulsing")

    def read(self, timeout: float = 5.0) -> Record:
        """The next pulse's record (raises TransportTimeout if not armed within ``timeout``)."""
        if not self._armed:
            raise TransportTimeout("read() before arm(): the simulated device is not pulsing")
        if not self._laws:
            raise ParameterError("the device has no scene shots to cycle (scene=None); use fire_ensemble / "
                                 "capture_fmc")
        s = self.settings
        k = self._pulse
        t = self._now()
        if self.realtime:
            wait = self._t_arm + k / s["prf"] - time.monotonic()
            if wait > timeout:
                raise TransportTimeout(f"next pulse due in {wait:.3f} s > timeout {timeout} s")
            if wait > 0:
                time.sleep(wait)
        k_shot = k % len(self._laws)
        t_host = now_ns()
        rf = self._rf(k_shot, t)
        counts, clipped = self._quantise(rf)
        shot = self.scene.shots[k_shot]
        meta = {"shot_index": k_shot, "shot": {"subarray": shot.subarray, "theta": shot.theta,
                                               "focus_range": shot.focus_range},
                "clipped": clipped, "scale": self.scale}
        self._pulse += 1
        t_host = t_host if self._host_ns is None else int(self._host_ns(t))
        return Record(self.stream, self._next_seq(self.stream), t_host, self._t_device(t), counts, meta)

    # ------------------------------------------------------------------ on-demand acquisitions
    def _subarray(self, subarray):
        if subarray not in ("upper", "lower"):
            raise ParameterError(f"subarray = {subarray!r} must be 'upper' or 'lower'")
        return self.probe.subarray(subarray)

    def _noise_db(self):
        snr = self.settings["snr_db"]
        return None if snr >= 120 else snr

    def fire_ensemble(self, field, *, subarray: str = "upper", n_pulses: int, region, density=None,
                      n_particles=None, theta: float = 0.0, focus_range=None, apodization=None,
                      spreading: bool = False, stream: str = "uvp_rf", metadata=None) -> list[Record]:
        """Fire a UVP pulse ensemble at the PRF into tracer particles moving with ``field``.

        The sub-array fires the delay law of :func:`ultrasound.steering.delay_law` (steering
        ``theta``, optional ``focus_range``, transmit ``apodization``; grating lobes allowed
        as the sparse probes need) and its 7 elements receive. The RF is
        :func:`ultrasound.simulate.ensemble` at the device's ``fs``, ``n_samples``, ``t0``,
        ``prf`` and ``snr_db`` (120 = no noise; the SNR of each gate, spreading off by
        default), amplified and quantised like every record of the device.

        Parameters
        ----------
        field : ultrasound.simulate.FlowField
            Velocity field in the sensor frame, m/s.
        subarray : {"upper", "lower"}
            The firing and receiving sub-array.
        n_pulses : int
            Ensemble length (8 to 4096 pulses).
        region : ((3,), (3,)) array_like
            Seeding box corners in the sensor frame, m (periodic for the particles).
        density, n_particles : float or int
            Tracer particles per m**3, or their number (give one).
        theta : float
            Steering angle, rad.
        focus_range : float, optional
            Transmit focus along the beam, m.
        apodization : (7,) array_like, optional
            Transmit weights (default all 1).
        spreading : bool
            Spherical spreading (default False, as after an ideal TGC).
        stream : str
            Stream name of the records (default ``"uvp_rf"``).
        metadata : dict, optional
            Added to every record's metadata (e.g. acquisition index, gates).

        Returns
        -------
        list of Record
            One per pulse: payload (7, n_samples) int16 counts; device time of pulse ``i``
            at ``t + i / prf``; metadata ``pulse``, ``n_pulses``, ``subarray``, ``theta``,
            ``focus_range``, ``apodization``, ``delays_s``, ``scale``, ``clipped``,
            ``gain_db``, ``n_reseeded`` and the given ``metadata``.

        Example
        -------
        >>> from ultrasound.simulate import Uniform
        >>> dev = SimulatedArrayDevice(None, n_samples=1200, fs=20e6, gain_db=0.0, full_scale=5.0)
        >>> dev.arm()
        >>> recs = dev.fire_ensemble(Uniform((0.05, 0.0, 0.0)), n_pulses=8, region=((0.02, -0.01, 0.005),
        ...                          (0.04, 0.01, 0.012)), n_particles=50)
        >>> len(recs), recs[0].payload.shape, recs[1].t_device - recs[0].t_device
        (8, (7, 1200), 0.001)
        """
        from ultrasound.simulate import Firing, PulseTrain, ReceiveWindow, Seeding, ensemble

        self._check_armed()
        arr = self._subarray(subarray)
        n = int(n_pulses) if isinstance(n_pulses, (int, np.integer)) and not isinstance(n_pulses, bool) else -1
        if not 8 <= n <= 4096:
            raise ParameterError(f"n_pulses = {n_pulses!r} must be an integer in [8, 4096]")
        meta_in = dict(metadata or {})
        s = self.settings
        t_first = self._now()
        host_first = now_ns()
        ens = ensemble(arr, field, window=ReceiveWindow(self.c, s["fs"], s["n_samples"], s["t0"]),
                       pulses=PulseTrain(n, prf=s["prf"]),
                       seeding=Seeding(region, density=density, n_particles=n_particles),
                       firing=Firing(theta=theta, focus_range=focus_range, apodization=apodization),
                       snr_db=self._noise_db(), spreading=spreading, rng=self._rng)
        common = {"subarray": subarray, "theta": float(theta),
                  "focus_range": None if focus_range is None else float(focus_range),
                  "apodization": ens.apodization.tolist(), "delays_s": ens.delays.tolist(),
                  "n_pulses": n, "scale": self.scale, "gain_db": s["gain_db"], "n_reseeded": ens.n_reseeded}
        out = []
        for i in range(n):
            counts, clipped = self._quantise(ens.rf[i])
            t = t_first + float(ens.pulse_times[i])
            meta = {**meta_in, **common, "pulse": i, "clipped": clipped}
            out.append(Record(stream, self._next_seq(stream), self._stamp(t, t_first, host_first),
                              self._t_device(t), counts, meta))
        self._pulse += n
        return out

    def capture_fmc(self, scatterers, amplitudes=None, *, subarray: str = "upper", stream: str = "fmc",
                    metadata=None) -> Record:
        """Full-matrix capture of a scene on one sub-array: each of its 7 elements fires in turn.

        The RF is :func:`ultrasound.simulate.full_matrix` (directivity, spreading and water
        attenuation on) at the device's ``fs``, ``n_samples``, ``t0`` and ``snr_db``,
        amplified and quantised like every record of the device. A window with no echo
        (nothing in the scene or nothing in range) has no signal level for ``snr_db`` to
        refer to: it gets receiver noise of 1 count RMS (none at ``snr_db = 120``).

        Parameters
        ----------
        scatterers : (n, 3) array_like, SurfaceScatterers or None
            Point positions in the sensor frame (m) or a sampled surface; None or empty
            for a capture of empty water.
        amplitudes : (n,) array_like, optional
            Point reflectivities (default 1); None for surfaces.
        subarray : {"upper", "lower"}
            The capturing sub-array.
        stream : str
            Stream name (default ``"fmc"``).
        metadata : dict, optional
            Added to the record's metadata.

        Returns
        -------
        Record
            Payload (7, 7, n_samples) int16 counts (transmit, receive, sample); device time of
            the first firing (element ``i`` fires at ``t + i / prf``); metadata
            ``subarray``, ``scale``, ``clipped``, ``gain_db``, ``n_scatterers``, ``echo``
            and the given ``metadata``.

        Example
        -------
        >>> dev = SimulatedArrayDevice(None, fs=20e6, n_samples=1000, gain_db=0.0, full_scale=0.05)
        >>> dev.arm()
        >>> r = dev.capture_fmc([[0.03, 0.0, 0.0085]])
        >>> r.payload.shape, r.payload.dtype.name, r.metadata["echo"]
        ((7, 7, 1000), 'int16', True)
        """
        from ultrasound.simulate import ReceiveWindow, SurfaceScatterers, full_matrix

        self._check_armed()
        arr = self._subarray(subarray)
        s = self.settings
        n_sc = 0 if scatterers is None else len(scatterers) if isinstance(scatterers, SurfaceScatterers) \
            else int(np.prod(np.shape(scatterers)[:-1])) if np.ndim(scatterers) >= 2 else -1
        if n_sc < 0:
            raise ParameterError(f"scatterers must be (n, 3) positions, SurfaceScatterers or None; got shape "
                                 f"{np.shape(scatterers)}")
        t_first = self._now()
        host_first = now_ns()
        shape = (arr.n_elements, arr.n_elements, s["n_samples"])
        window = ReceiveWindow(self.c, s["fs"], s["n_samples"], s["t0"])
        rf = np.zeros(shape) if n_sc == 0 else full_matrix(arr, scatterers, amplitudes, window=window)
        echo = bool(np.any(rf))
        snr = self._noise_db()
        if snr is not None:
            if echo:
                from ultrasound.simulate import add_noise
                rf = add_noise(rf, snr, rng=self._rng)
            else:
                rf = self._rng.standard_normal(shape) * self.scale
        counts, clipped = self._quantise(rf)
        meta = {**dict(metadata or {}), "subarray": subarray, "scale": self.scale, "clipped": clipped,
                "gain_db": s["gain_db"], "n_scatterers": n_sc, "echo": echo}
        rec = Record(stream, self._next_seq(stream), self._stamp(t_first, t_first, host_first),
                     self._t_device(t_first), counts, meta)
        self._pulse += arr.n_elements
        return rec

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
        """The next count (never waits: the counter is simulated)."""
        t = self._k / self.rate
        rec = Record(self.stream, self._k, now_ns(), t, np.int64(round(self.speed * t / self.mpc)))
        self._k += 1
        return rec

    def close(self) -> None:
        """Nothing to release (the Device contract's close)."""
