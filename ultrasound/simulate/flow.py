"""Pulse ensembles of tracer particles advected by known flow fields (the UVP ground truth).

Between pulses the particles move with the flow (classical RK4 on the field, sub-stepped);
each pulse is one shot of :func:`ultrasound.simulate.transmit` with the particles at
their position at that pulse's emission time (the echo travel time, < 1 ms, is far
shorter than the time a particle needs to move a resolution cell, so positions are
frozen during a shot).

Particles are seeded uniformly at random in a box (``region``) at ``density`` per m**3
and advected inside it. Leaving the box through a face brings a particle back through
the opposite face (periodic box), so particles keep **entering and leaving the beam**
at a steady rate; a particle swallowed by a sink (closer than ``r_min`` to the outlet)
or leaving a pipe is re-seeded where the field's ``inflow`` allows (for a sink: the far
side of the box, where the flux that feeds it enters; otherwise anywhere in the box). Make the box larger
than the insonified gates so that re-seeding happens outside them.

Flow fields (``field(points) -> velocities``, m and m/s, sensor frame):

* :class:`Uniform` ``V``.
* :class:`SolidBodyRotation` ``omega (a x (r - r0))``.
* :class:`PoiseuillePipe` ``u_max (1 - rho**2 / R**2)`` along the axis, 0 outside.
* :class:`WallSink` ``Q / (2 pi r**2)`` toward an outlet on a wall (hemispherical sink,
  only on the wall's open side), plus an optional uniform background current.
* :class:`RoundJet` self-similar round jet, centre-line ``U_c = B U_j d / (x - x0)``,
  Gaussian profile of half-width ``S (x - x0)`` (Hussein, Capp & George 1994: B = 5.8,
  S = 0.094); a potential core ``U_j`` for ``x - x0 < B d``.

Examples
--------
>>> import numpy as np
>>> from ultrasound.array import load_probe
>>> from ultrasound.simulate import ensemble, Uniform
>>> arr = load_probe("rhinous-dual-4mhz").upper
>>> ens = ensemble(arr, Uniform([0.05, 0.0, 0.0]), n_pulses=4, prf=2e3, c=1480.0, fs=16e6,
...                n_samples=1200, region=([0.02, -0.01, 0.0075], [0.06, 0.01, 0.0095]),
...                density=2e7, rng=1)
>>> ens.rf.shape, ens.pulse_times.tolist()
((4, 7, 1200), [0.0, 0.0005, 0.001, 0.0015])
"""

from __future__ import annotations

import abc

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..validate import finite_array, in_range, points, positive
from ..array import LinearArray, receive_subarrays
from ..errors import GeometryError, ParameterError, ShapeError
from .forward import signal_level, transmit

__all__ = ["FlowField", "Uniform", "SolidBodyRotation", "PoiseuillePipe", "WallSink", "WallSinks", "RoundJet",
           "Ensemble", "ensemble", "advect", "pulse_times"]


def _vec3(name, v) -> np.ndarray:
    a = finite_array(name, v, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise ShapeError(f"{name} must be 3 numbers (x, y, z), got {np.shape(v)}")
    return a


def _unit3(name, v) -> np.ndarray:
    a = _vec3(name, v)
    n = float(np.linalg.norm(a))
    if n < 1e-12:
        raise GeometryError(f"{name} = {v!r} has zero length; give a direction")
    return a / n


class FlowField(abc.ABC):
    """Base class: a steady velocity field ``V(points)`` in m/s, points (..., 3) in m."""

    def __call__(self, pts) -> np.ndarray:
        return self.velocity(points("points", pts))

    @abc.abstractmethod
    def velocity(self, p: np.ndarray) -> np.ndarray:
        """Velocity (..., 3) in m/s at the validated points ``p`` (..., 3) in m."""

    def inside(self, p: np.ndarray) -> np.ndarray:
        """Where particles may live (default everywhere)."""
        return np.ones(p.shape[:-1], dtype=bool)

    def inflow(self, p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Where re-seeded particles may appear (default: anywhere in the domain)."""
        return self.inside(p)


@dataclass(frozen=True)
class Uniform(FlowField):
    """Uniform flow ``V`` (3,) m/s."""

    v: tuple

    def __post_init__(self):
        object.__setattr__(self, "v", tuple(_vec3("v", self.v)))

    def velocity(self, p):
        return np.broadcast_to(np.asarray(self.v), p.shape).copy()


@dataclass(frozen=True)
class SolidBodyRotation(FlowField):
    """Rigid rotation at ``omega`` rad/s about the axis through ``center`` along ``axis``."""

    omega: float
    center: tuple = (0.0, 0.0, 0.0)
    axis: tuple = (0.0, 0.0, 1.0)

    def __post_init__(self):
        in_range("omega", self.omega, -1e4, 1e4, "rad/s")
        object.__setattr__(self, "center", tuple(_vec3("center", self.center)))
        object.__setattr__(self, "axis", tuple(_unit3("axis", self.axis)))

    def velocity(self, p):
        return float(self.omega) * np.cross(np.asarray(self.axis), p - np.asarray(self.center))


@dataclass(frozen=True)
class PoiseuillePipe(FlowField):
    """Laminar pipe flow ``u_max (1 - rho**2 / R**2)`` along ``axis``; particles only inside."""

    u_max: float
    radius: float
    center: tuple = (0.0, 0.0, 0.0)
    axis: tuple = (0.0, 1.0, 0.0)

    def __post_init__(self):
        in_range("u_max", self.u_max, -100.0, 100.0, "m/s")
        positive("radius", self.radius, "m")
        object.__setattr__(self, "center", tuple(_vec3("center", self.center)))
        object.__setattr__(self, "axis", tuple(_unit3("axis", self.axis)))

    def _rho2(self, p):
        d = p - np.asarray(self.center)
        along = d @ np.asarray(self.axis)
        return np.sum(d * d, axis=-1) - along**2

    def velocity(self, p):
        prof = np.clip(1.0 - self._rho2(p) / float(self.radius) ** 2, 0.0, None)
        return float(self.u_max) * prof[..., None] * np.asarray(self.axis)

    def inside(self, p):
        return self._rho2(p) < float(self.radius) ** 2

    @property
    def flow_rate(self) -> float:
        """Volume flow ``pi R**2 u_max / 2`` in m**3/s."""
        return math.pi * float(self.radius) ** 2 * float(self.u_max) / 2.0


@dataclass(frozen=True)
class WallSink(FlowField):
    """Outlet on a wall: speed ``q / (2 pi r**2)`` toward ``outlet``, plus ``background``.

    ``wall_normal`` points from the wall into the water; the field (and particles) live
    on that side only. ``r_min`` (m) is the outlet radius: particles closer are swallowed.
    """

    q: float
    outlet: tuple = (0.0, 0.0, 0.0)
    wall_normal: tuple = (1.0, 0.0, 0.0)
    background: tuple = (0.0, 0.0, 0.0)
    r_min: float = 5e-3

    def __post_init__(self):
        in_range("q", self.q, 0.0, 1.0, "m^3/s")
        positive("r_min", self.r_min, "m")
        object.__setattr__(self, "outlet", tuple(_vec3("outlet", self.outlet)))
        object.__setattr__(self, "wall_normal", tuple(_unit3("wall_normal", self.wall_normal)))
        object.__setattr__(self, "background", tuple(_vec3("background", self.background)))

    def velocity(self, p):
        d = p - np.asarray(self.outlet)
        r = np.linalg.norm(d, axis=-1, keepdims=True)
        r = np.maximum(r, float(self.r_min))
        v = -float(self.q) / (2.0 * math.pi * r**2) * d / r
        return v + np.asarray(self.background)

    def inside(self, p):
        d = p - np.asarray(self.outlet)
        return (d @ np.asarray(self.wall_normal) > 0) & (np.linalg.norm(d, axis=-1) > float(self.r_min))

    def inflow(self, p, lo, hi):
        """Swallowed particles come back in the far field: beyond 90 % of the box's largest
        distance from the outlet (the flux that feeds the sink enters there)."""
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        r_far = float(np.max(np.linalg.norm(corners - np.asarray(self.outlet), axis=1)))
        far = np.linalg.norm(p - np.asarray(self.outlet), axis=-1) > 0.9 * r_far
        return self.inside(p) & far

    @staticmethod
    def speed(q, r):
        """Sink speed ``q / (2 pi r**2)`` (m/s) at distance ``r`` (m) for flow rate ``q`` (m**3/s)."""
        return float(q) / (2.0 * math.pi * np.asarray(r, dtype=np.float64) ** 2)


@dataclass(frozen=True)
class WallSinks(FlowField):
    """Several outlets on one wall: the sum of :class:`WallSink` fields plus ``background``.

    ``outlets`` (n, 3) m and ``q`` (n,) m^3/s; every outlet lies on the wall through
    ``outlets[0]`` with normal ``wall_normal`` (pointing into the water). With one outlet the
    velocity is :class:`WallSink`'s. Swallowed particles come back beyond 90 % of the box's
    largest distance from its nearest outlet.

    Example
    -------
    >>> f = WallSinks(q=(1e-4, 1e-4), outlets=((-0.1, 0.0, 0.0), (0.1, 0.0, 0.0)), wall_normal=(0, 0, 1))
    >>> v = f([[0.0, 0.0, 0.05]])          # the x components cancel midway
    >>> abs(float(v[0, 0])) < 1e-15, float(v[0, 2]) < 0
    (True, True)
    """

    q: tuple
    outlets: tuple
    wall_normal: tuple = (1.0, 0.0, 0.0)
    background: tuple = (0.0, 0.0, 0.0)
    r_min: float = 5e-3

    def __post_init__(self):
        qs = finite_array("q", self.q, dtype=np.float64).reshape(-1)
        xs = finite_array("outlets", self.outlets, dtype=np.float64).reshape(-1, 3)
        if qs.size == 0 or xs.shape[0] != qs.size:
            raise ShapeError(f"need one flow rate per outlet and at least one outlet: got {qs.size} q for "
                             f"{xs.shape[0]} outlets")
        for v in qs:
            in_range("q", float(v), 0.0, 1.0, "m^3/s")
        positive("r_min", self.r_min, "m")
        object.__setattr__(self, "q", tuple(float(v) for v in qs))
        object.__setattr__(self, "outlets", tuple(tuple(float(c) for c in x) for x in xs))
        object.__setattr__(self, "wall_normal", tuple(_unit3("wall_normal", self.wall_normal)))
        object.__setattr__(self, "background", tuple(_vec3("background", self.background)))
        n = np.asarray(self.wall_normal)
        off = (xs - xs[0]) @ n
        if np.any(np.abs(off) > 1e-9):
            raise GeometryError(f"the outlets must lie on one wall: offsets {off.tolist()} m along its normal")

    def velocity(self, p):
        v = np.broadcast_to(np.asarray(self.background), p.shape).copy()
        for q, x0 in zip(self.q, self.outlets):
            d = p - np.asarray(x0)
            r = np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), float(self.r_min))
            v -= q / (2.0 * math.pi * r**2) * d / r
        return v

    def _nearest(self, p):
        return np.min(np.stack([np.linalg.norm(p - np.asarray(x0), axis=-1) for x0 in self.outlets]), axis=0)

    def inside(self, p):
        d = p - np.asarray(self.outlets[0])
        return (d @ np.asarray(self.wall_normal) > 0) & (self._nearest(p) > float(self.r_min))

    def inflow(self, p, lo, hi):
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        r_far = float(np.max(self._nearest(corners)))
        return self.inside(p) & (self._nearest(p) > 0.9 * r_far)


@dataclass(frozen=True)
class RoundJet(FlowField):
    """Self-similar round jet from a nozzle of ``diameter`` at ``origin`` along ``direction``."""

    u_jet: float
    diameter: float
    origin: tuple = (0.0, 0.0, 0.0)
    direction: tuple = (1.0, 0.0, 0.0)
    b: float = 5.8
    spread: float = 0.094
    x0: float = 0.0

    def __post_init__(self):
        in_range("u_jet", self.u_jet, 0.0, 100.0, "m/s")
        positive("diameter", self.diameter, "m")
        positive("b", self.b)
        positive("spread", self.spread)
        object.__setattr__(self, "origin", tuple(_vec3("origin", self.origin)))
        object.__setattr__(self, "direction", tuple(_unit3("direction", self.direction)))

    def velocity(self, p):
        e = np.asarray(self.direction)
        d = p - np.asarray(self.origin)
        x = d @ e
        rho = np.linalg.norm(d - x[..., None] * e, axis=-1)
        xe = np.maximum(x - float(self.x0), 1e-9)
        uc = np.minimum(float(self.u_jet), float(self.b) * float(self.u_jet) * float(self.diameter) / xe)
        half = np.maximum(float(self.spread) * xe, float(self.diameter) / 2.0)
        u = uc * np.exp(-math.log(2.0) * (rho / half) ** 2)
        u = np.where(x > 0, u, 0.0)
        return u[..., None] * e


def advect(field: FlowField, p, dt, *, substeps=1) -> np.ndarray:
    """Move points ``p`` (..., 3) m through ``field`` for ``dt`` s with RK4 in ``substeps`` steps."""
    x = points("p", p).copy()
    h = float(dt) / int(substeps)
    for _ in range(int(substeps)):
        k1 = field.velocity(x)
        k2 = field.velocity(x + 0.5 * h * k1)
        k3 = field.velocity(x + 0.5 * h * k2)
        k4 = field.velocity(x + h * k3)
        x += h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def pulse_times(n_pulses, *, prf=None, stagger=None) -> np.ndarray:
    """Emission times (s) of ``n_pulses``: uniform at ``prf`` or staggered intervals.

    ``stagger = (T1, T2)`` gives the intervals T1, T2, T1, ... (s).

    Examples
    --------
    >>> pulse_times(4, prf=1e3).tolist()
    [0.0, 0.001, 0.002, 0.003]
    >>> pulse_times(4, stagger=(1e-3, 2e-3)).tolist()
    [0.0, 0.001, 0.003, 0.004]
    """
    n = int(n_pulses)
    if n < 1 or n != n_pulses:
        raise ParameterError(f"n_pulses = {n_pulses!r} must be an integer >= 1")
    if stagger is None:
        return np.arange(n) / positive("prf", prf, "Hz")
    t1, t2 = (positive("T1", stagger[0], "s"), positive("T2", stagger[1], "s"))
    steps = np.tile([t1, t2], n)[: n - 1]
    return np.concatenate([[0.0], np.cumsum(steps)])


class Ensemble(NamedTuple):
    """A simulated pulse ensemble.

    rf : (n_pulses, n_rx, n_samples) float32, the received RF per pulse.
    pulse_times : (n_pulses,) s.
    delays : (n_el,) s, apodization : (n_el,), the transmit law.
    particles : (n_particles, 3) m, positions at the first pulse.
    noise_sigma : float, the RMS of the added noise (0 without noise).
    n_reseeded : int, particles re-seeded (swallowed by a sink or left a pipe).
    """

    rf: np.ndarray
    pulse_times: np.ndarray
    delays: np.ndarray
    apodization: np.ndarray
    particles: np.ndarray
    noise_sigma: float
    n_reseeded: int


def ensemble(array, field: FlowField, *, n_pulses, c, fs, n_samples, region, density=None,
             n_particles=None, prf=None, stagger=None, t0=0.0, theta=0.0, transmit_element=None,
             focus_range=None, apodization=None, snr_db=None, noise_only=False, spreading=False, substeps=2, rng=None,
             max_particles=200_000, receivers=None) -> Ensemble:
    """Simulate an RF pulse ensemble of tracer particles moving with ``field``.

    Parameters
    ----------
    array : LinearArray
        The transmitting (sub-)array; by default all its elements receive.
    field : FlowField
        Velocity field (m/s) in the sensor frame.
    n_pulses : int
        Ensemble length.
    c, fs, n_samples, t0 : float, float, int, float
        Speed of sound (m/s), sampling rate (Hz), samples per pulse, time of sample 0 (s).
    region : ((3,), (3,)) array_like
        Corners (min, max) of the seeding box, m (periodic for the particles).
    density : float, optional
        Particles per m**3 (give this or ``n_particles``).
    n_particles : int, optional
        Number of particles.
    prf : float, optional
        PRF in Hz (uniform pulses), or ``stagger = (T1, T2)`` in s.
    theta : float
        Steering angle (rad) of the transmit plane wave (``allow_grating_lobes``: the
        2.5 mm pitch probes are sparse). Ignored with ``transmit_element``.
    focus_range : float, optional
        Focus the steered transmit at this range (m) from the array centre along the
        beam (as :class:`ultrasound.uvp.MeasurementLine` ``focus_range``).
    apodization : (n_el,) array_like, optional
        Transmit weights of the steered law (default all 1); e.g. a Hann taper, which
        suppresses the edge waves of a short-pulse aperture.
    transmit_element : int, optional
        Fire this single element instead of a steered law.
    snr_db : float, optional
        Add white noise with sigma = signal level / 10**(snr_db/20) (signal level as in
        :func:`ultrasound.simulate.signal_level`, over the whole ensemble).
    noise_only : bool
        Return only the noise (at the level the echoes would have set); for checking
        that noise is never reported as flow.
    spreading : bool
        Spherical spreading 1/(r r). Default False, so that ``snr_db`` is the SNR of
        every gate (as after an ideal time-gain compensation).
    substeps : int
        RK4 sub-steps per inter-pulse interval.
    rng : numpy.random.Generator or int, optional
        Seeding and noise.
    receivers : LinearArray or DualPlaneArray, optional
        What receives (default ``array``). A :class:`~ultrasound.array.DualPlaneArray`
        having ``array`` as a sub-array receives on all its elements, upper then lower
        (the acquisition device's channel order), each with its own sub-array's
        directivity; the other sub-array stays silent on transmit. As
        :class:`ultrasound.uvp.MeasurementLine` ``receivers``; anything else raises
        :class:`~ultrasound.errors.ParameterError`.

    Returns
    -------
    Ensemble
        ``rf`` is ``(n_pulses, n_rx, n_samples)``; ``delays`` and ``apodization`` are the
        transmit law of ``array`` (its ``n_el`` elements).

    Examples
    --------
    >>> from ultrasound.array import load_probe
    >>> sensor = load_probe("rhinous-dual-4mhz")
    >>> ens = ensemble(sensor.upper, Uniform([0.05, 0.0, 0.02]), n_pulses=4, prf=2e3, c=1480.0, fs=16e6,
    ...                n_samples=1500, region=([0.04, -0.01, 0.0075], [0.06, 0.01, 0.0095]), density=2e7,
    ...                rng=1, receivers=sensor)
    >>> ens.rf.shape, ens.delays.shape
    ((4, 14, 1500), (7,))
    """
    if not isinstance(array, LinearArray):
        raise GeometryError(f"array must be a LinearArray (one sub-array), got {type(array).__name__}")
    subs, offset = receive_subarrays(array, receivers)
    if not isinstance(field, FlowField):
        raise ParameterError(f"field must be a FlowField (Uniform, SolidBodyRotation, ...), got {type(field).__name__}")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    times = pulse_times(n_pulses, prf=prf, stagger=stagger)
    reg = finite_array("region", region, dtype=np.float64)
    if reg.shape != (2, 3) or np.any(reg[1] <= reg[0]):
        raise ShapeError(f"region must be ((xmin, ymin, zmin), (xmax, ymax, zmax)) with max > min, got {region!r}")
    lo, hi = reg[0], reg[1]
    vol = float(np.prod(hi - lo))
    if (density is None) == (n_particles is None):
        raise ParameterError("give exactly one of density (particles/m^3) or n_particles")
    n_p = int(round(positive("density", density, "1/m^3") * vol)) if n_particles is None else int(n_particles)
    if not 1 <= n_p <= int(max_particles):
        raise ParameterError(f"the seeding gives {n_p} particles; allowed 1..{int(max_particles)} "
                             f"(box volume {vol:.3g} m^3)")

    def seed(k, where):
        out = np.empty((0, 3))
        tries = 0
        while out.shape[0] < k:
            cand = lo + (hi - lo) * gen.random((4 * (k - out.shape[0]) + 64, 3))
            out = np.concatenate([out, cand[where(cand)]])
            tries += cand.shape[0]
            if out.shape[0] == 0 and tries > 1e6:
                raise GeometryError("the flow field's domain does not intersect the seeding region")
        return out[:k]

    p = seed(n_p, field.inside)
    first = p.copy()
    pos = np.empty((times.size, n_p, 3))
    pos[0] = p
    n_res = 0
    for i in range(1, times.size):
        p = advect(field, p, times[i] - times[i - 1], substeps=substeps)
        p = lo + np.mod(p - lo, hi - lo)                       # periodic box
        gone = ~field.inside(p)
        if np.any(gone):
            p[gone] = seed(int(gone.sum()), lambda q: field.inflow(q, lo, hi))
            n_res += int(gone.sum())
        pos[i] = p
    amps = 0.5 + gen.random(n_p)                                # scattering strengths
    if transmit_element is None:
        from ..steering import delay_law
        delays = delay_law(array, c=c, theta=theta, focus_range=focus_range, allow_grating_lobes=True)
        if apodization is None:
            apod = np.ones(array.n_elements)
        else:
            apod = finite_array("apodization", apodization, dtype=np.float64).reshape(-1)
            if apod.shape != (array.n_elements,) or np.any(apod < 0) or not np.any(apod > 0):
                raise ShapeError(f"apodization must be {array.n_elements} weights >= 0, not all zero; "
                                 f"got shape {np.shape(apodization)}")
    else:
        if focus_range is not None:
            raise ParameterError("focus_range needs the steered (all-element) transmit; drop transmit_element")
        if apodization is not None:
            raise ParameterError("apodization applies to the steered (all-element) transmit; drop transmit_element")
        e = int(transmit_element)
        if e != transmit_element or not 0 <= e < array.n_elements:
            raise ParameterError(f"transmit_element = {transmit_element!r} must be an integer in "
                                 f"[0, {array.n_elements - 1}]")
        delays = np.zeros(array.n_elements)
        apod = np.zeros(array.n_elements)
        apod[e] = 1.0
    if len(subs) == 1:
        rf = transmit(array, delays, pos, amps, c=c, fs=fs, n_samples=n_samples, t0=t0, apodization=apod,
                      spreading=spreading)
    else:                                       # the other sub-array is silent, every element receives
        n_rx = sum(s.n_elements for s in subs)
        tch = slice(offset, offset + array.n_elements)
        d_all, a_all = np.zeros(n_rx), np.zeros(n_rx)
        d_all[tch], a_all[tch] = delays, apod
        rf = transmit(receivers, d_all, pos, amps, c=c, fs=fs, n_samples=n_samples, t0=t0, apodization=a_all,
                      spreading=spreading)
    sigma = 0.0
    if snr_db is not None or noise_only:
        level = signal_level(rf)
        snr = 20.0 if snr_db is None else in_range("snr_db", snr_db, -40.0, 200.0, "dB")
        sigma = level / 10.0 ** (snr / 20.0)
        noise = gen.standard_normal(rf.shape, dtype=np.float32) * np.float32(sigma)
        rf = noise if noise_only else (rf + noise).astype(np.float32, copy=False)
    return Ensemble(rf, times, np.asarray(delays, dtype=np.float64), apod, first, float(sigma), n_res)
