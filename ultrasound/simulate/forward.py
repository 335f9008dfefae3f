"""Pulse-echo forward model: full-matrix capture and delay-law transmissions.

Physics (linear, homogeneous medium, far field, each element approximated by its centre)
-------------------------------------------------------------------------------------
For transmit element i, receive element j and point scatterer k with reflectivity a_k::

    s_ij(t) = sum_k a_k D_i(k) D_j(k) / (r_ik r_jk) * p_L(t - tau_i - (r_ik + r_jk) / c)

* ``r_ik`` distance element i -> scatterer k (m), ``L = r_ik + r_jk``.
* ``D_i(k) = sinc(w sin(theta) / lambda) cos(theta)``, the baffled-strip far-field
  directivity of element i at the centre frequency (Selfridge et al. 1980), exactly
  :meth:`ultrasound.array.LinearArray.directivity`; ``directivity=False`` sets D = 1.
* ``1 / (r_ik r_jk)``: spherical spreading out and back (``spreading=False`` drops it).
* ``p_L``: the two-way Gaussian tone burst after attenuation over L, see
  :mod:`ultrasound.simulate.pulse` (exact for ``alpha = a f**2``: amplitude, centre
  downshift and pulse lengthening; other power laws: amplitude ``exp(-alpha(f0) L)``).
* ``tau_i``: the firing time of element i (0 for full-matrix capture).

Time convention: t = 0 is the firing of an element with zero delay; sample n is at
``t0 + n / fs``. Data are float32, time last.

Surface scatterers (:class:`~ultrasound.simulate.scene.SurfaceScatterers`, from a triangle
mesh) use the Kirchhoff approximation: facet k with area dA_k, normal n_k and pressure
reflection coefficient R contributes::

    R dA_k / (2 pi c) * (cos_i + cos_j) / 2 * lobe(psi) * D_i D_j / (r_ik r_jk) * d/dt p_L(...)

with ``cos_i = n_k . e_ik`` (e_ik the unit vector from the facet to element i), zero for a
back face (``cos_i <= 0`` or ``cos_j <= 0``), and ``psi`` the angle between n_k and the
bisector of e_ik and e_jk. For a smooth plane this integrates to the image-source echo
``R p(t - 2z/c) / (2 z)`` (the 1/(2 pi c) d/dt factor is what turns the surface integral
into a spherical wave). The roughness lobe ``(1 - f_d) exp(-psi^2 / (2 sigma_r^2)) + f_d cos(psi)``
(sigma_r = roughness in rad, f_d the diffuse fraction) weights facets seen off their
specular direction, so rugged surfaces return weak echoes at oblique incidence.

Noise: white Gaussian noise of standard deviation ``sigma = S / 10**(snr_db / 20)`` where
the signal level ``S`` is the RMS of the noise-free data over the samples whose envelope
(|analytic signal| along time) exceeds 1 % of its global peak.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import hilbert

from ..validate import finite_array, in_range, points, positive
from ..array import DualPlaneArray, LinearArray
from ..errors import DataError, GeometryError, ParameterError, ShapeError
from ..medium import Medium, attenuation_water
from . import _kernels
from .pulse import _n_samples, check_sampling, pulse_sigma_f
from .scene import SurfaceScatterers

__all__ = ["ReceiveWindow", "full_matrix", "transmit", "add_noise", "signal_level"]

#: Largest output the simulator will allocate (float32 values): 2**31 (8 GiB).
MAX_OUTPUT_VALUES = 2**31


@dataclass(frozen=True)
class ReceiveWindow:
    """What every simulated A-scan records: the sound speed, the sampling and the time window.

    Shared by :func:`full_matrix`, :func:`transmit` and :func:`~ultrasound.simulate.ensemble`.
    Validated once, on construction; the Nyquist condition ``fs > 2 f0`` needs the array
    and is checked by the simulator.

    Parameters
    ----------
    c : float
        Speed of sound, m/s, in [100, 10000].
    fs : float
        Sampling rate, Hz (> 0; the simulators need > 2 f0 of the array).
    n_samples : int
        Samples per A-scan, in [1, 2**31 - 1].
    t0 : float
        Time of sample 0, s (finite): sample n is at ``t0 + n / fs`` after the firing of an
        element with zero delay.

    Raises
    ------
    ParameterError
        A value outside its range.

    Examples
    --------
    >>> ReceiveWindow(1480.0, 40e6, 2000)
    ReceiveWindow(c=1480.0, fs=40000000.0, n_samples=2000, t0=0.0)
    >>> ReceiveWindow(1480.0, 40e6, 0)
    Traceback (most recent call last):
    ...
    ultrasound.errors.ParameterError: n_samples = 0 must be an integer in [1, 2**31 - 1]
    """

    c: float
    fs: float
    n_samples: int
    t0: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "c", in_range("c", self.c, 100.0, 10000.0, "m/s"))
        object.__setattr__(self, "fs", positive("fs", self.fs, "Hz"))
        object.__setattr__(self, "n_samples", _n_samples(self.n_samples))
        t0 = float(self.t0)
        if not math.isfinite(t0):
            raise ParameterError(f"t0 = {self.t0!r} s must be finite")
        object.__setattr__(self, "t0", t0)


def _window(window) -> ReceiveWindow:
    if not isinstance(window, ReceiveWindow):
        raise ParameterError(f"window must be a ReceiveWindow(c, fs, n_samples, t0=0.0), "
                             f"got {type(window).__name__}")
    return window


def _k(a, dtype=np.float64):
    """C-contiguous, writeable array for a kernel argument (one numba signature for all inputs)."""
    return np.require(a, dtype=dtype, requirements=["C_CONTIGUOUS", "ALIGNED", "WRITEABLE"])


class _Elements:
    """Flattened element description of a LinearArray or DualPlaneArray."""

    def __init__(self, array):
        if isinstance(array, DualPlaneArray):
            subs = [array.upper, array.lower]
        elif isinstance(array, LinearArray):
            subs = [array]
        else:
            raise GeometryError(f"array must be a LinearArray or DualPlaneArray, got {type(array).__name__}")
        f0s = {float(s.f0) for s in subs}
        bws = {float(s.bandwidth) for s in subs}
        if len(f0s) > 1 or len(bws) > 1:
            raise ParameterError(f"the sub-arrays must share f0 and bandwidth to be simulated together, "
                                 f"got f0 = {sorted(f0s)} Hz, bandwidth = {sorted(bws)}")
        self.f0 = subs[0].f0
        self.bandwidth = subs[0].bandwidth
        self.pos = np.ascontiguousarray(np.concatenate([s.positions for s in subs]), dtype=np.float64)
        self.nrm = np.ascontiguousarray(np.concatenate([s.normals for s in subs]), dtype=np.float64)
        self.ax = np.ascontiguousarray(np.concatenate(
            [np.repeat(np.asarray(s.axis, dtype=np.float64)[None, :], s.n_elements, 0) for s in subs]))
        self.width = np.concatenate([np.full(s.n_elements, float(s.element_width)) for s in subs])
        self.n = self.pos.shape[0]


def _medium(c, medium) -> tuple[float, float, float]:
    """Check the medium against the (validated) c -> (c, alpha_coeff, alpha_power); default water at 20 degC."""
    if medium is None:
        return c, attenuation_water(1.0, 20.0), 2.0
    if not isinstance(medium, Medium):
        raise ParameterError(f"medium must be an ultrasound.medium.Medium or None, "
                             f"got {type(medium).__name__}")
    if abs(medium.c - c) > 1e-9 * c:
        raise ParameterError(f"c = {c:g} m/s disagrees with medium.c = {medium.c:g} m/s; pass the same value")
    return c, float(medium.alpha_coeff), float(medium.alpha_power)


def _scene(scatterers, amplitudes, batched: bool):
    """Validate scatterers -> (positions (S, n, 3), amp (n,), normals (n|1, 3), surface params)."""
    if isinstance(scatterers, SurfaceScatterers):
        if amplitudes is not None:
            raise ParameterError("amplitudes must be None for SurfaceScatterers (their weight is "
                                 "reflection * area)")
        pos = scatterers.positions[None, ...]
        amp = scatterers.reflection * scatterers.areas
        nrm = scatterers.normals
        sig = scatterers.roughness
        inv2s2 = 0.0 if not math.isfinite(sig) else 0.5 / (sig * sig)
        return _k(pos), _k(amp), _k(nrm), True, inv2s2, float(scatterers.diffuse)
    pos = points("scatterers", scatterers)
    if pos.ndim == 2:
        pos = pos[None, ...]
    elif pos.ndim != 3 or not batched:
        allowed = "(n, 3) or (n_shots, n, 3)" if batched else "(n, 3)"
        raise ShapeError(f"scatterers must have shape {allowed} (m), got {pos.shape}")
    n = pos.shape[1]
    if amplitudes is None:
        amp = np.ones(n)
    else:
        amp = finite_array("amplitudes", amplitudes, dtype=np.float64)
        if amp.shape != (n,):
            raise ShapeError(f"amplitudes must have shape ({n},) to match scatterers {pos.shape}, "
                             f"got {amp.shape}")
    return _k(pos), _k(amp), np.zeros((1, 3)), False, 0.0, 0.0


def _check_distances(el: _Elements, pos: np.ndarray):
    """Raise GeometryError if a scatterer sits on an element centre (1/r blows up)."""
    flat = pos.reshape(-1, 3)
    if flat.shape[0] == 0:
        return
    d2 = min(float(np.min(np.sum((flat - p) ** 2, axis=1))) for p in el.pos)
    if d2 < 1e-12:
        raise GeometryError(f"a scatterer lies {math.sqrt(d2):g} m from an element centre; the far-field "
                            f"model needs scatterers at least 1e-6 m (in practice many wavelengths) away")


def _common(array, window, medium, n_sigma):
    el = _Elements(array)
    w = _window(window)
    f0, fs = check_sampling(el.f0, w.fs)
    n, t0 = w.n_samples, w.t0
    c, a_coeff, a_power = _medium(w.c, medium)
    ns = in_range("n_sigma", n_sigma, 1.0, 20.0)
    if a_power == 2.0:
        att_a2, att_fixed = a_coeff, 0.0
    else:
        att_a2, att_fixed = 0.0, a_coeff * f0**a_power
    return el, f0, fs, n, t0, c, att_a2, att_fixed, ns


def _alloc(shape):
    size = int(np.prod(shape, dtype=np.int64))
    if size > MAX_OUTPUT_VALUES:
        raise ParameterError(f"output shape {shape} holds {size} values, more than the limit "
                             f"{MAX_OUTPUT_VALUES} (8 GiB of float32); reduce n_samples or the shot count")
    return np.zeros(shape, dtype=np.float32)


def full_matrix(array, scatterers, amplitudes=None, *, window, medium=None, directivity=True, spreading=True,
                snr_db=None, rng=None, n_sigma=4.0):
    """Simulate full-matrix capture (every transmit x receive pair) of point or surface scatterers.

    Parameters
    ----------
    array : LinearArray or DualPlaneArray
        The probe; a DualPlaneArray contributes its 14 elements, upper first. Its ``f0``
        and ``bandwidth`` set the two-way pulse.
    scatterers : (n, 3) array_like or SurfaceScatterers
        Point positions in the sensor frame, m; or a sampled mesh surface from
        :func:`~ultrasound.simulate.mesh_scatterers` (Kirchhoff model, see module notes).
    amplitudes : (n,) array_like, optional
        Reflectivity of each point (dimensionless, default 1). Must be None for surfaces.
    window : ReceiveWindow
        Speed of sound ``c`` (m/s), sampling rate ``fs`` (Hz, > 2 f0), samples per A-scan
        ``n_samples`` and time of sample 0 ``t0`` (s).
    medium : Medium, optional
        Attenuation model (its ``c`` must equal ``window.c``). Default: fresh water at 20 degC,
        ``alpha = 25.3e-15 f**2`` Np/m. ``Medium(c, 0.0)`` disables attenuation.
    directivity : bool
        Apply the element directivity (default True).
    spreading : bool
        Apply spherical spreading ``1 / (r_i r_j)`` (default True).
    snr_db : float, optional
        Add white Gaussian noise at this SNR (dB) relative to :func:`signal_level`.
    rng : numpy.random.Generator or int, optional
        Noise generator or seed.
    n_sigma : float
        Each echo is written within +- n_sigma envelope standard deviations (1 to 20).

    Returns
    -------
    data : (n_tx, n_rx, n_samples) ndarray of float32
        ``data[i, j]`` is transmit i, receive j; exactly reciprocal (``data[i, j] == data[j, i]``).

    Raises
    ------
    ParameterError, ShapeError, DataError, GeometryError
        With the bad value and the allowed range or shape.

    Examples
    --------
    >>> from ultrasound.array import LinearArray
    >>> from ultrasound.simulate import ReceiveWindow, full_matrix
    >>> a = LinearArray(7, 2.5e-3, 4e6)
    >>> d = full_matrix(a, [[0.03, 0.0, 0.0]], window=ReceiveWindow(c=1480.0, fs=40e6, n_samples=2000))
    >>> d.shape, d.dtype.name
    ((7, 7, 2000), 'float32')
    """
    el, f0, fs, n, t0, c, att_a2, att_fixed, ns = _common(array, window, medium, n_sigma)
    pos, amp, nrm, surface, inv2s2, diffuse = _scene(scatterers, amplitudes, batched=False)
    _check_distances(el, pos)
    out = _alloc((el.n, el.n, n))
    _kernels.fmc_kernel(el.pos, el.nrm, el.ax, el.width, f0 / c, bool(directivity), _k(pos[0]), amp, nrm,
                        surface, inv2s2, diffuse, c, fs, t0, f0, pulse_sigma_f(f0, el.bandwidth),
                        att_a2, att_fixed, bool(spreading), ns, out)
    if snr_db is not None:
        out = add_noise(out, snr_db, rng=rng)
    return out


def transmit(array, delays, scatterers, amplitudes=None, *, window, apodization=None, medium=None,
             directivity=True, spreading=True, snr_db=None, rng=None, n_sigma=4.0):
    """Simulate delay-law shots: element i fires at ``delays[i]`` with weight ``apodization[i]``, all receive.

    By linearity a shot is ``sum_i apodization[i] * FMC[i, j](t - delays[i])``.

    Parameters
    ----------
    array : LinearArray or DualPlaneArray
        The probe (all its elements transmit and receive).
    delays : (n_el,) or (n_shots, n_el) array_like
        Firing times, s (any finite values; negative fires before t = 0).
    scatterers : (n, 3) or (n_shots, n, 3) array_like, or SurfaceScatterers
        Point positions, m: one set for all shots, or one set per shot (e.g. moving
        particles for Doppler). Surfaces are a single set.
    amplitudes : (n,) array_like, optional
        Reflectivity per point (shared by all shots), default 1.
    window, medium, directivity, spreading, snr_db, rng, n_sigma
        As in :func:`full_matrix`.
    apodization : (n_el,) or (n_shots, n_el) array_like, optional
        Transmit weights, default 1.

    Returns
    -------
    data : (n_rx, n_samples) or (n_shots, n_rx, n_samples) ndarray of float32
        2-D when ``delays`` is 1-D and ``scatterers`` is one set; otherwise one row per
        shot, ``n_shots`` taken from whichever of delays/scatterers/apodization is batched
        (batched ones must agree).

    Examples
    --------
    >>> import numpy as np
    >>> from ultrasound.array import LinearArray
    >>> from ultrasound.simulate import ReceiveWindow, transmit
    >>> a = LinearArray(7, 2.5e-3, 4e6)
    >>> d = transmit(a, np.zeros(7), [[0.03, 0.0, 0.0]], window=ReceiveWindow(1480.0, 40e6, 2000))
    >>> d.shape
    (7, 2000)
    """
    el, f0, fs, n, t0, c, att_a2, att_fixed, ns = _common(array, window, medium, n_sigma)
    pos, amp, nrm, surface, inv2s2, diffuse = _scene(scatterers, amplitudes, batched=True)
    batched_scat = (not surface) and np.asarray(scatterers).ndim == 3
    dl = finite_array("delays", delays, dtype=np.float64)
    if dl.ndim not in (1, 2) or dl.shape[-1] != el.n:
        raise ShapeError(f"delays must have shape ({el.n},) or (n_shots, {el.n}) (s), got {dl.shape}")
    if apodization is None:
        ap = np.ones(el.n)
    else:
        ap = finite_array("apodization", apodization, dtype=np.float64)
        if ap.ndim not in (1, 2) or ap.shape[-1] != el.n:
            raise ShapeError(f"apodization must have shape ({el.n},) or (n_shots, {el.n}), got {ap.shape}")
    batched = batched_scat or dl.ndim == 2 or ap.ndim == 2
    counts = {name: m for name, m, is_b in (("scatterers", pos.shape[0], batched_scat),
                                            ("delays", dl.shape[0] if dl.ndim == 2 else 1, dl.ndim == 2),
                                            ("apodization", ap.shape[0] if ap.ndim == 2 else 1, ap.ndim == 2))
              if is_b}
    if len(set(counts.values())) > 1:
        raise ShapeError(f"batched inputs disagree on the number of shots: {counts}")
    n_shots = next(iter(counts.values())) if counts else 1
    if n_shots < 1:
        raise ShapeError(f"need at least one shot, got shot counts {counts}")
    dl2 = dl.reshape(-1, el.n)
    ap2 = ap.reshape(-1, el.n)
    if dl2.shape[0] != ap2.shape[0]:
        # broadcast the single one over the batched one (copies: kernels take writeable arrays)
        m = max(dl2.shape[0], ap2.shape[0])
        dl2 = np.array(np.broadcast_to(dl2, (m, el.n)))
        ap2 = np.array(np.broadcast_to(ap2, (m, el.n)))
    dl2, ap2 = _k(dl2), _k(ap2)
    _check_distances(el, pos)
    out = _alloc((n_shots, el.n, n))
    _kernels.shots_kernel(el.pos, el.nrm, el.ax, el.width, f0 / c, bool(directivity), pos, amp, nrm,
                          surface, inv2s2, diffuse, dl2, ap2, c, fs, t0, f0,
                          pulse_sigma_f(f0, el.bandwidth), att_a2, att_fixed, bool(spreading), ns, out)
    if snr_db is not None:
        out = add_noise(out, snr_db, rng=rng)
    return out if batched else out[0]


def signal_level(data) -> float:
    """RMS of ``data`` over the samples whose envelope exceeds 1 % of the envelope peak.

    The envelope is ``|hilbert(data)|`` along the last (time) axis. This is the signal
    level :func:`add_noise` refers ``snr_db`` to.

    Examples
    --------
    >>> import numpy as np
    >>> t = np.arange(400) / 40e6
    >>> x = np.exp(-((t - 5e-6) / 0.2e-6) ** 2) * np.cos(2 * np.pi * 4e6 * t)
    >>> round(signal_level(x), 2)   # Gaussian burst: about 0.38 of its peak
    0.38
    """
    x = finite_array("data", data)
    if x.ndim < 1 or x.shape[-1] < 1:
        raise ShapeError(f"data must have a time axis (last) of length >= 1, got {x.shape}")
    env = np.abs(hilbert(np.asarray(x, dtype=np.float64), axis=-1))
    peak = float(env.max()) if env.size else 0.0
    if peak == 0.0:
        return 0.0
    mask = env > 0.01 * peak
    return float(np.sqrt(np.mean(np.asarray(x, dtype=np.float64)[mask] ** 2)))


def add_noise(data, snr_db, *, rng=None):
    """Return ``data`` plus white Gaussian noise at ``snr_db`` relative to :func:`signal_level`.

    Parameters
    ----------
    data : ndarray
        Noise-free samples, time last.
    snr_db : float
        Signal-to-noise ratio in dB, -40 to 200: noise sigma = signal_level / 10**(snr_db/20).
    rng : numpy.random.Generator or int, optional

    Returns
    -------
    noisy : ndarray of float32, same shape

    Raises
    ------
    DataError
        If the data hold no signal (level 0), so an SNR cannot be defined.

    Examples
    --------
    >>> import numpy as np
    >>> x = np.zeros((2, 100), np.float32); x[:, 50] = 1.0
    >>> add_noise(x, 20.0, rng=0).shape
    (2, 100)
    """
    snr = in_range("snr_db", snr_db, -40.0, 200.0, "dB")
    level = signal_level(data)
    if level == 0.0:
        raise DataError("the noise-free data are all zero (no echo inside the time window), so snr_db "
                        "has no reference level; widen the window or move the scatterers")
    sigma = level / 10.0 ** (snr / 20.0)
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    noise = gen.standard_normal(np.shape(data), dtype=np.float32) * np.float32(sigma)
    return (np.asarray(data, dtype=np.float32) + noise).astype(np.float32, copy=False)
