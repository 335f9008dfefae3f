"""Pulse ensembles of tracer particles advected by known flow fields (the UVP ground truth).

Between pulses the particles move with the flow (classical RK4 on the field, sub-stepped);
each pulse is one shot of :func:`ultrasound.simulate.transmit` with the particles at
their position at that pulse's emission time (the echo travel time, < 1 ms, is far
shorter than the time a particle needs to move a resolution cell, so positions are
frozen during a shot).

The ensemble is described by small frozen, validated records: :class:`ReceiveWindow` (sound
speed and sampling), :class:`PulseTrain` (pulse count and timing), :class:`Seeding` (the tracer
cloud) and :class:`Firing` (the transmit law).

Particles are seeded uniformly at random in a box (``Seeding.region``) at ``density`` per m**3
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
>>> from ultrasound.simulate import PulseTrain, ReceiveWindow, Seeding, Uniform, ensemble
>>> arr = load_probe("rhinous-dual-4mhz").upper
>>> ens = ensemble(arr, Uniform([0.05, 0.0, 0.0]), window=ReceiveWindow(c=1480.0, fs=16e6, n_samples=1200),
...                pulses=PulseTrain(4, prf=2e3),
...                seeding=Seeding(([0.02, -0.01, 0.0075], [0.06, 0.01, 0.0095]), density=2e7), rng=1)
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
from ..limits import check_allocation
from .forward import ReceiveWindow, signal_level, transmit

__all__ = ["FlowField", "Uniform", "SolidBodyRotation", "PoiseuillePipe", "WallSink", "WallSinks", "RoundJet",
           "PulseTrain", "Seeding", "Firing", "Ensemble", "ensemble", "advect", "pulse_times"]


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


def _integer(name, value, lo, hi=None):
    """``value`` as int, raising ParameterError unless an integer in [lo, hi]."""
    ok = not isinstance(value, bool) and isinstance(value, (int, np.integer, float, np.floating)) \
        and math.isfinite(value) and int(value) == value and int(value) >= lo and (hi is None or int(value) <= hi)
    if not ok:
        allowed = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"
        raise ParameterError(f"{name} = {value!r} must be {allowed}")
    return int(value)


@dataclass(frozen=True)
class PulseTrain:
    """The pulse timing of an ensemble: ``n_pulses`` at a uniform ``prf`` or staggered.

    Parameters
    ----------
    n_pulses : int
        Ensemble length, >= 1.
    prf : float, optional
        Pulse repetition frequency, Hz (> 0), of a uniform ensemble.
    stagger : (float, float), optional
        Staggered intervals ``(T1, T2)``, s (> 0): T1, T2, T1, ... Give ``prf`` or ``stagger``.

    Raises
    ------
    ParameterError
        A bad count or interval, or neither or both of ``prf`` and ``stagger``.

    Examples
    --------
    >>> PulseTrain(4, prf=1e3).times.tolist()
    [0.0, 0.001, 0.002, 0.003]
    >>> PulseTrain(4, stagger=(1e-3, 2e-3)).times.tolist()
    [0.0, 0.001, 0.003, 0.004]
    """

    n_pulses: int
    prf: float | None = None
    stagger: tuple | None = None

    def __post_init__(self):
        object.__setattr__(self, "n_pulses", _integer("n_pulses", self.n_pulses, 1))
        if (self.prf is None) == (self.stagger is None):
            raise ParameterError(f"give exactly one of prf (Hz) or stagger = (T1, T2) (s), got prf = {self.prf!r}, "
                                 f"stagger = {self.stagger!r}")
        if self.prf is not None:
            object.__setattr__(self, "prf", positive("prf", self.prf, "Hz"))
        else:
            st = tuple(self.stagger) if np.ndim(self.stagger) == 1 else ()
            if len(st) != 2:
                raise ParameterError(f"stagger = {self.stagger!r} must be two intervals (T1, T2) in s")
            object.__setattr__(self, "stagger", (positive("T1", st[0], "s"), positive("T2", st[1], "s")))

    @property
    def times(self) -> np.ndarray:
        """Emission times (s), ``(n_pulses,)``, the first at 0 (:func:`pulse_times`)."""
        return pulse_times(self.n_pulses, prf=self.prf, stagger=self.stagger)


@dataclass(frozen=True)
class Seeding:
    """The tracer cloud: a box of particles, periodic for the flow.

    Parameters
    ----------
    region : ((3,), (3,)) array_like
        Corners ``(min, max)`` of the seeding box in the sensor frame, m; max > min on every axis.
    density : float, optional
        Particles per m**3 (> 0), rounded to a count over the box volume.
    n_particles : int, optional
        Number of particles (give this or ``density``).
    max_particles : int
        The largest particle count allowed (default 200 000), a guard against a density
        given in the wrong unit.

    Raises
    ------
    ShapeError
        ``region`` is not two 3-vectors.
    ParameterError
        Unordered corners, neither or both of ``density`` and ``n_particles``, a count
        outside ``[1, max_particles]``.

    Examples
    --------
    >>> Seeding(([0.0, 0.0, 0.0], [0.01, 0.01, 0.01]), density=2e9).count       # a 1 cm cube
    2000
    >>> Seeding(([0.0, 0.0, 0.0], [0.01, 0.01, 0.01]), density=2e12)
    Traceback (most recent call last):
    ...
    ultrasound.errors.ParameterError: the seeding gives 2000000 particles; allowed 1..200000 (box volume 1e-06 m^3)
    """

    region: tuple
    density: float | None = None
    n_particles: int | None = None
    max_particles: int = 200_000

    def __post_init__(self):
        reg = finite_array("region", self.region, dtype=np.float64)
        if reg.shape != (2, 3):
            raise ShapeError(f"region must be ((xmin, ymin, zmin), (xmax, ymax, zmax)) in m, got shape "
                             f"{reg.shape}: {self.region!r}")
        if np.any(reg[1] <= reg[0]):
            raise ParameterError(f"region = {self.region!r}: the max corner must exceed the min corner on every "
                                 f"axis (x, y, z)")
        object.__setattr__(self, "region", (tuple(reg[0].tolist()), tuple(reg[1].tolist())))
        cap = _integer("max_particles", self.max_particles, 1)
        object.__setattr__(self, "max_particles", cap)
        if (self.density is None) == (self.n_particles is None):
            raise ParameterError(f"give exactly one of density (particles/m^3) or n_particles, got density = "
                                 f"{self.density!r}, n_particles = {self.n_particles!r}")
        if self.density is not None:
            object.__setattr__(self, "density", positive("density", self.density, "1/m^3"))
            n = int(round(self.density * self.volume))
        else:
            n = _integer("n_particles", self.n_particles, 1)
            object.__setattr__(self, "n_particles", n)
        if not 1 <= n <= cap:
            raise ParameterError(f"the seeding gives {n} particles; allowed 1..{cap} "
                                 f"(box volume {self.volume:.3g} m^3)")

    @property
    def lo(self) -> np.ndarray:
        """The min corner, (3,) m."""
        return np.array(self.region[0])

    @property
    def hi(self) -> np.ndarray:
        """The max corner, (3,) m."""
        return np.array(self.region[1])

    @property
    def volume(self) -> float:
        """Box volume, m**3."""
        return float(np.prod(self.hi - self.lo))

    @property
    def count(self) -> int:
        """The number of particles."""
        return int(round(self.density * self.volume)) if self.n_particles is None else self.n_particles


@dataclass(frozen=True)
class Firing:
    """The transmit of every pulse of an ensemble: a steered (optionally focused, apodized) law
    of all elements, or one single element.

    The same description as :class:`ultrasound.uvp.MeasurementLine` ``theta``, ``focus_range``,
    ``apodization`` and ``transmit_element``.

    Parameters
    ----------
    theta : float
        Steering angle, rad, in (-pi/2, pi/2) (grating lobes allowed: the 2.5 mm pitch
        probes are sparse). Ignored with ``element``.
    focus_range : float, optional
        Focus at this range (m, > 0) from the array centre along the beam.
    apodization : (n_el,) array_like, optional
        Transmit weights >= 0 (not all zero) of the steered law, default all 1; e.g. a Hann
        taper, which suppresses the edge waves of a short-pulse aperture.
    element : int, optional
        Fire this single element (index >= 0) instead of a steered law; excludes
        ``focus_range`` and ``apodization``.

    Raises
    ------
    ParameterError
        A value out of range, or ``element`` with ``focus_range`` or ``apodization``.

    Examples
    --------
    >>> from ultrasound.array import LinearArray
    >>> delays, apod = Firing(element=2).transmit_law(LinearArray(4, 2.5e-3, 4e6), c=1480.0)
    >>> delays.tolist(), apod.tolist()
    ([0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0])
    """

    theta: float = 0.0
    focus_range: float | None = None
    apodization: tuple | None = None
    element: int | None = None

    def __post_init__(self):
        object.__setattr__(self, "theta", in_range("theta", self.theta, -math.pi / 2, math.pi / 2, "rad",
                                                   lo_open=True, hi_open=True))
        if self.element is not None:
            if self.focus_range is not None:
                raise ParameterError("focus_range needs the steered (all-element) transmit; drop element")
            if self.apodization is not None:
                raise ParameterError("apodization applies to the steered (all-element) transmit; drop element")
            object.__setattr__(self, "element", _integer("element", self.element, 0))
        if self.focus_range is not None:
            object.__setattr__(self, "focus_range", positive("focus_range", self.focus_range, "m"))
        if self.apodization is not None:
            ap = finite_array("apodization", self.apodization, dtype=np.float64)
            if ap.ndim != 1 or np.any(ap < 0) or not np.any(ap > 0):
                raise ShapeError(f"apodization must be one weight >= 0 per element, not all zero; got shape "
                                 f"{ap.shape}")
            object.__setattr__(self, "apodization", tuple(ap.tolist()))

    def transmit_law(self, array, c) -> tuple[np.ndarray, np.ndarray]:
        """``(delays (n_el,) s, apodization (n_el,))`` of this firing on ``array`` at sound speed ``c`` (m/s)."""
        n = array.n_elements
        if self.element is not None:
            if self.element >= n:
                raise ParameterError(f"element = {self.element!r} must be an integer in [0, {n - 1}]")
            apod = np.zeros(n)
            apod[self.element] = 1.0
            return np.zeros(n), apod
        from ..steering import delay_law
        delays = delay_law(array, c=c, theta=self.theta, focus_range=self.focus_range, allow_grating_lobes=True)
        if self.apodization is None:
            return delays, np.ones(n)
        if len(self.apodization) != n:
            raise ShapeError(f"apodization must be {n} weights >= 0, not all zero; got {len(self.apodization)}")
        return delays, np.array(self.apodization)


def _expect(name, value, cls):
    if not isinstance(value, cls):
        raise ParameterError(f"{name} must be a {cls.__name__}, got {type(value).__name__}")
    return value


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


def ensemble(array, field: FlowField, *, window: ReceiveWindow, pulses: PulseTrain, seeding: Seeding,
             firing: Firing = Firing(), snr_db=None, noise_only=False, spreading=False, substeps=2, rng=None,
             receivers=None) -> Ensemble:
    """Simulate an RF pulse ensemble of tracer particles moving with ``field``.

    Parameters
    ----------
    array : LinearArray
        The transmitting (sub-)array; by default all its elements receive.
    field : FlowField
        Velocity field (m/s) in the sensor frame.
    window : ReceiveWindow
        Speed of sound (m/s), sampling rate (Hz), samples per pulse, time of sample 0 (s).
    pulses : PulseTrain
        Ensemble length and pulse timing (uniform PRF or staggered).
    seeding : Seeding
        The tracer cloud: box (periodic for the particles) and particle density or count.
    firing : Firing
        The transmit law of every pulse (default: all elements, broadside plane wave).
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

    Raises
    ------
    ParameterError
        Besides bad arguments: the particle tracks or the RF would need more than the
        allocation limit (:func:`ultrasound.limits.check_allocation`), checked before
        anything is allocated.

    Returns
    -------
    Ensemble
        ``rf`` is ``(n_pulses, n_rx, n_samples)``; ``delays`` and ``apodization`` are the
        transmit law of ``array`` (its ``n_el`` elements).

    Examples
    --------
    >>> from ultrasound.array import load_probe
    >>> sensor = load_probe("rhinous-dual-4mhz")
    >>> ens = ensemble(sensor.upper, Uniform([0.05, 0.0, 0.02]), window=ReceiveWindow(1480.0, 16e6, 1500),
    ...                pulses=PulseTrain(4, prf=2e3),
    ...                seeding=Seeding(([0.04, -0.01, 0.0075], [0.06, 0.01, 0.0095]), density=2e7),
    ...                rng=1, receivers=sensor)
    >>> ens.rf.shape, ens.delays.shape
    ((4, 14, 1500), (7,))
    """
    if not isinstance(array, LinearArray):
        raise GeometryError(f"array must be a LinearArray (one sub-array), got {type(array).__name__}")
    subs, offset = receive_subarrays(array, receivers)
    if not isinstance(field, FlowField):
        raise ParameterError(f"field must be a FlowField (Uniform, SolidBodyRotation, ...), got {type(field).__name__}")
    window = _expect("window", window, ReceiveWindow)
    pulses = _expect("pulses", pulses, PulseTrain)
    seeding = _expect("seeding", seeding, Seeding)
    firing = _expect("firing", firing, Firing)
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    n_t, n_p = pulses.n_pulses, seeding.count
    n_rx = sum(s.n_elements for s in subs)
    check_allocation(n_t * n_p * 3 * 8, f"particle positions ({n_t} pulses x {n_p} particles x 3 float64)")
    check_allocation(n_t * n_rx * window.n_samples * 4 * 3,
                     f"RF ensemble ({n_t} pulses x {n_rx} channels x {window.n_samples} samples float32, "
                     "with noise and its working copies)")
    times = pulses.times
    lo, hi = seeding.lo, seeding.hi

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
    delays, apod = firing.transmit_law(array, window.c)
    if len(subs) == 1:
        rf = transmit(array, delays, pos, amps, window=window, apodization=apod, spreading=spreading)
    else:                                       # the other sub-array is silent, every element receives
        tch = slice(offset, offset + array.n_elements)
        d_all, a_all = np.zeros(n_rx), np.zeros(n_rx)
        d_all[tch], a_all[tch] = delays, apod
        rf = transmit(receivers, d_all, pos, amps, window=window, apodization=a_all, spreading=spreading)
    sigma = 0.0
    if snr_db is not None or noise_only:
        level = signal_level(rf)
        snr = 20.0 if snr_db is None else in_range("snr_db", snr_db, -40.0, 200.0, "dB")
        sigma = level / 10.0 ** (snr / 20.0)
        noise = gen.standard_normal(rf.shape, dtype=np.float32) * np.float32(sigma)
        rf = noise if noise_only else (rf + noise).astype(np.float32, copy=False)
    return Ensemble(rf, times, np.asarray(delays, dtype=np.float64), apod, first, float(sigma), n_res)
