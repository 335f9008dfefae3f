"""What the UVP back ends share: the job, the demodulation plan, the estimators and the result (internal).

Conventions (see :mod:`ultrasound.uvp`): IQ cubes are ``(gate, receiver, sub-sample, pulse)``
complex64; correlations are averaged over pulses and, for the gate, over its sub-samples.
A back end (:mod:`._reference`, :mod:`._numba`) provides ``gate_iq(rf, demod)``,
``correlations(job, iq)`` and ``run(job)``; everything after the correlations is here, in
numpy, once, and :func:`line_result` is the one place a :class:`LineResult` is built.
"""

from __future__ import annotations

import math
from collections import namedtuple
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .. import clutter as _clutter
from .. import doppler as _doppler
from ..validate import finite_array
from ..errors import ConfigError, ParameterError, ShapeError
from ..vector import design_matrix, solve
from ._line import MeasurementLine, _independent_subsamples, _n_sub, check_configuration
from ._rows import effective_rows
from ._settings import CALIBRATION_HALF, UVPSettings


class LineResult(NamedTuple):
    """Everything the chain measured on one measurement line (G gates, I receivers).

    positions (G, 3) m; f_doppler, var_doppler (G, I) Hz, Hz**2 (variance of the mean
    estimate); power (G, I); coherence (G, I); channel_valid (G, I) bool; velocity (G, 3)
    m/s; covariance (G, 3, 3) (m/s)**2; condition (G,); flagged (G,) bool; valid (G,) bool
    (at least two coherent channels, one for a single-element probe); axial (G,) along-beam
    velocity m/s (+ away); axial_std (G,) its standard deviation from the covariance;
    direction (3,) the beam direction; f_mean (G, I) mean RF frequency (Loupas; f0
    otherwise); principal_direction (G, 3) the unit
    direction the channels determine best (the largest eigenvector of ``sum rows rows^T``,
    close to the beam for a narrow beam, close to the array normal for the sparse seed
    probe whatever the steering); principal (G,) the velocity component along it, m/s;
    principal_std (G,) its standard deviation; centroids (G, 3) m, the centre of each
    gate's measurement volume (the nominal ``positions`` with ``geometry="point"``).
    """

    positions: np.ndarray
    f_doppler: np.ndarray
    var_doppler: np.ndarray
    power: np.ndarray
    coherence: np.ndarray
    channel_valid: np.ndarray
    velocity: np.ndarray
    covariance: np.ndarray
    condition: np.ndarray
    flagged: np.ndarray
    valid: np.ndarray
    axial: np.ndarray
    axial_std: np.ndarray
    direction: np.ndarray
    f_mean: np.ndarray
    principal_direction: np.ndarray
    principal: np.ndarray
    principal_std: np.ndarray
    centroids: np.ndarray


class Correlations(NamedTuple):
    """Slow-time correlations of every (gate, receiver): ``r0`` (G, I) R(0); ``rk`` (G, I) R(lag);
    ``r10`` (G, I) the fast-time R(1, 0) between neighbouring sub-samples; ``rkm``, ``r0m``
    (G, I, M) R(lag) and R(0) of each sub-sample."""

    r0: np.ndarray
    rk: np.ndarray
    r10: np.ndarray
    rkm: np.ndarray
    r0m: np.ndarray


#: The per-channel fields of :class:`LineResult` (G gates, I receivers), as the back ends produce them.
Channels = namedtuple("Channels", "f_doppler var_doppler power coherence channel_valid f_mean")
#: The per-gate vector fields of :class:`LineResult`.
Fit = namedtuple("Fit", "velocity covariance condition flagged valid axial axial_std principal_direction principal "
                 "principal_std")


def line_result(line: MeasurementLine, centroids, ch: Channels, fit: Fit) -> LineResult:
    """The :class:`LineResult` of ``line`` from its channel estimates and vector fit."""
    return LineResult(positions=line.positions, direction=np.array(line.direction, dtype=np.float64),
                      centroids=np.array(centroids, dtype=np.float64), **ch._asdict(), **fit._asdict())


def check_settings(settings) -> UVPSettings:
    if not isinstance(settings, UVPSettings):
        raise ParameterError(f"settings must be a UVPSettings, got {type(settings).__name__}")
    return settings


def check_rf(rf, line: MeasurementLine) -> np.ndarray:
    """The RF ensemble as finite float32 ``(n_pulses, line.n_rx, n_samples)``, C-contiguous."""
    x = finite_array("rf", rf)
    if x.ndim != 3 or x.shape[1] != line.n_rx:
        raise ShapeError(f"rf must have shape (n_pulses, {line.n_rx}, n_samples), got {x.shape}")
    return np.ascontiguousarray(x, dtype=np.float32)


def resolve_rows(line: MeasurementLine, settings: UVPSettings, rows):
    """``(rows, centroids)``: the given sensitivities (``rows`` or ``(rows, centroids)``) or those of
    ``settings.geometry``; ``rows`` float64 broadcastable to ``(G, I, 3)``, centroids ``(G, 3)`` m."""
    centroids = None
    if rows is None:
        if settings.geometry == "volume":
            rows, centroids = effective_rows(line, settings.c, return_centroids=True)
        else:
            rows = design_matrix(line.e_tx(), line.e_rx(), f0=float(line.array.f0), c=settings.c)
    elif isinstance(rows, tuple):
        rows, centroids = rows
    r = finite_array("rows", rows, dtype=np.float64)
    shape = (line.n_gates, line.n_rx, 3)
    try:
        np.broadcast_to(r, shape)
    except ValueError:
        raise ShapeError(f"rows must broadcast to {shape}, got {r.shape}") from None
    return r, np.asarray(line.positions if centroids is None else centroids, dtype=np.float64)


# -- gated quadrature demodulation ------------------------------------------------------

class Demodulation(NamedTuple):
    """Where and how each IQ sub-sample is taken: ``start`` (G, I, M) first RF sample of each
    window, ``length`` samples per window, ``cos_t``, ``sin_t`` (n_samples,) float32 mixer."""

    start: np.ndarray
    length: int
    cos_t: np.ndarray
    sin_t: np.ndarray


def gate_starts(line, *, c, fs, t0, n_sub):
    """First RF sample index of each sub-window, (n_gates, n_rx, n_sub), and the window length.

    Windows start on the grid ``step * k`` (``step = round(fs / f0)``, k integer), the
    gate's ``n_sub`` consecutive grid points centred on its two-way time.

    Each IQ sub-sample is a Hann-weighted sum over two carrier periods: the window's
    zeros at 2 f0 +- f0/2 keep the image of the mixing out (a one-period boxcar leaks it
    at -15 dB for a 60 % band pulse, which biases slow velocities low by several %).
    """
    f0 = float(line.array.f0)
    step = int(round(fs / f0))                                # sub-sample spacing, samples
    length = 2 * step
    tg = line.gate_times(c)                                   # (G, I)
    centre = (tg - float(t0)) * fs                            # fractional sample
    # every window starts on the grid step * k (k integer), so that all gates of a receiver share
    # one sub-sample grid (the real-time kernel demodulates each grid point once, see
    # ultrasound.uvp._fused); the gate's sub-samples are the n_sub grid points centred on it
    # (within half a carrier period of the exact centre)
    k0 = np.round((centre - length / 2.0) / step - (n_sub - 1) / 2.0).astype(np.int64)
    start = step * (k0[..., None] + np.arange(n_sub))
    return start, length


def _mixer(n_samples, fs, f0, t0):
    t = float(t0) + np.arange(int(n_samples)) / fs
    ph = 2.0 * np.pi * f0 * t
    return np.cos(ph).astype(np.float32), (-np.sin(ph)).astype(np.float32)


def window(length):
    w = np.sin(np.pi * (np.arange(length) + 0.5) / length) ** 2       # periodic Hann
    return (w * (2.0 / w.sum())).astype(np.float32)                   # |iq| = envelope


def gate_windows(line: MeasurementLine, settings: UVPSettings, n_samples: int, margin: int = 0):
    """``(start (G, I, M), length)`` of every gate's sub-sample windows; :class:`ConfigError` if
    they leave the record of ``n_samples``."""
    n_sub = _n_sub(line, float(line.array.f0), settings.c) + 2 * int(margin)
    start, length = gate_starts(line, c=settings.c, fs=settings.fs, t0=settings.t0, n_sub=n_sub)
    if start.min() < 0 or start.max() + length > n_samples:
        raise ConfigError(f"the gates need RF samples {int(start.min())}..{int(start.max() + length)}, the record "
                          f"has 0..{n_samples}; move the gates, change t0 or record longer")
    return start, length


def demodulation(line: MeasurementLine, settings: UVPSettings, n_samples: int, margin: int = 0) -> Demodulation:
    """The :class:`Demodulation` of ``line`` for a record of ``n_samples`` RF samples."""
    start, length = gate_windows(line, settings, n_samples, margin)
    cos_t, sin_t = _mixer(n_samples, settings.fs, float(line.array.f0), settings.t0)
    return Demodulation(start, length, cos_t, sin_t)


# -- one ensemble through the general chain ---------------------------------------------

@dataclass(frozen=True)
class Job:
    """One RF ensemble of one line, checked, with everything the back ends need.

    ``rf`` (N, I, S) finite float32; ``prf`` the effective PRF, Hz (``1 / T1`` of a staggered
    ensemble); ``times``, ``t1``, ``t2`` the staggered pulse times and intervals, s (else None);
    ``q`` (N, P) the orthonormal regression wall-filter basis (P = 0 without one); ``rows``,
    ``centroids`` the vector fit's sensitivities and measurement-volume centres.
    """

    rf: np.ndarray
    line: MeasurementLine
    settings: UVPSettings
    demod: Demodulation
    prf: float
    times: np.ndarray | None
    t1: float | None
    t2: float | None
    q: np.ndarray
    rows: np.ndarray
    centroids: np.ndarray


def _staggered_times(pulse_times, n_p):
    times = finite_array("pulse_times", pulse_times, dtype=np.float64).reshape(-1)
    if times.shape != (n_p,):
        raise ShapeError(f"pulse_times must have shape ({n_p},), got {times.shape}")
    d = np.diff(times)
    t1, t2 = float(np.mean(d[0::2])), float(np.mean(d[1::2]))
    if np.any(np.abs(d[0::2] - t1) > 1e-9 + 1e-6 * t1) or np.any(np.abs(d[1::2] - t2) > 1e-9 + 1e-6 * t2):
        raise ParameterError("pulse_times must alternate two intervals T1, T2 for staggered dealiasing")
    return times, t1, t2


def make_job(rf, line: MeasurementLine, settings: UVPSettings, *, pulse_times=None, rows=None, check=True) -> Job:
    """Check one ensemble against ``line`` and ``settings`` and set up its :class:`Job`."""
    s = check_settings(settings)
    if not isinstance(line, MeasurementLine):
        raise ParameterError(f"line must be a MeasurementLine, got {type(line).__name__}")
    x = check_rf(rf, line)
    n_p = x.shape[0]
    times = t1 = t2 = None
    if s.dealias == "staggered":
        if pulse_times is None:
            raise ParameterError("dealias='staggered' needs pulse_times (s) with alternating intervals T1, T2")
        times, t1, t2 = _staggered_times(pulse_times, n_p)
        prf, prf_check = 1.0 / t1, 1.0 / min(t1, t2)      # gates must fit in the shorter interval
    else:
        if pulse_times is not None:
            raise ParameterError("pulse_times is only used with dealias='staggered'; give prf")
        prf = prf_check = s.prf
    if check:
        check_configuration(line, prf=prf_check, c=s.c, fs=s.fs, n_samples=x.shape[-1], n_pulses=n_p, t0=s.t0,
                            cutoff=s.cutoff, clutter=s.clutter, margin=s.margin)
    demod = demodulation(line, s, x.shape[-1], s.margin)
    if s.clutter == "regression":
        prf_eq = (n_p - 1) / (times[-1] - times[0]) if times is not None else prf
        q = _clutter.regression_basis(n_p, s.regression_order(n_p, prf_eq), prf=prf_eq, times=times)
    else:
        q = np.zeros((n_p, 0))
    r, centroids = resolve_rows(line, s, rows)
    return Job(x, line, s, demod, prf, times, t1, t2, q, r, centroids)


def wall_filter(job: Job, iq):
    """The numpy wall filter of an IQ cube (float32 arithmetic, as it is stored)."""
    s = job.settings
    if s.clutter == "iir":
        return _clutter.iir_highpass(iq, prf=job.prf, cutoff=s.cutoff, axis=-1).astype(np.complex64)
    if s.clutter == "regression":
        q = job.q
        return (iq - (iq @ q.astype(np.float32)) @ q.T.astype(np.float32)).astype(np.complex64)
    return iq


def _spread_var(rkm, r0m, rk, m_eff, prf, lag):
    """Variance (Hz**2) of the gate's Doppler estimate from the scatter of its sub-sample phases.

    Sub-samples a pulse length apart see different scatterers; the power-weighted spread of
    their lag phases about the gate's phase, divided by the number of independent ones,
    measures the speckle (geometric broadening) error that slow-time coherence does not show.
    """
    dev = np.angle(rkm * np.conj(rk)[..., None])
    w = r0m
    wsum = np.maximum(w.sum(axis=-1), 1e-300)
    var_phi = np.sum(w * dev**2, axis=-1) / wsum / max(m_eff, 1.0)
    var_phi = np.minimum(var_phi, math.pi**2 / 3.0)
    return var_phi * (prf / (2.0 * math.pi * lag)) ** 2


def _estimate_var(rho, n_pairs, prf, lag):
    """Variance (Hz**2) of the mean Doppler estimate from the lag coherence and the pair count."""
    r = np.clip(rho, 1e-3, 1.0 - 1e-9)
    var_phi = (1.0 - r**2) / (2.0 * r**2 * np.maximum(n_pairs, 1.0))
    var_phi = np.minimum(var_phi, math.pi**2 / 3.0)          # uniform phase at worst
    return var_phi * (prf / (2.0 * math.pi * lag)) ** 2


def chain(job: Job, iq, correlations) -> LineResult:
    """The chain from the demodulated ``iq`` (G, I, M, N) of ``job`` to its :class:`LineResult`;
    ``correlations(job, iq)`` (the back end's) filters and correlates for the lag-k estimators."""
    s, line = job.settings, job.line
    f0 = float(line.array.f0)
    G, I, M, N = iq.shape
    k = s.lag
    f_mean = np.full((G, I), f0)
    split = None
    if s.dealias is None:
        corr = correlations(job, iq)
        r0, rk, rkm = corr.r0, corr.rk, corr.rkm
        fd = job.prf * np.angle(rk) / (2.0 * math.pi * k)
        if s.estimator == "loupas":
            f_mean = f0 + f0 * np.angle(corr.r10) / (2.0 * math.pi)
            f_mean = np.where(f_mean > 0, f_mean, f0)
            fd = fd * f0 / f_mean            # f0/c (e_tx+e_rx).V at the echoes' mean frequency
        rho = _doppler.coherence(r0, rk)
        m_eff = _independent_subsamples(line, s.c, M)
        var_fd = np.maximum(_estimate_var(rho, (N - k) * m_eff, job.prf, k),
                            _spread_var(rkm, corr.r0m, rk, m_eff, job.prf, k))
        if s.estimator == "loupas":
            var_fd = var_fd * (f0 / f_mean) ** 2
        split = (rkm, rk, f_mean, job.prf / (2.0 * math.pi * k), f0, s.estimator == "loupas")
    else:
        iq = wall_filter(job, iq)
        mg = s.margin
        core = iq[:, :, mg:M - mg, :] if mg else iq
        if s.dealias == "staggered":
            est = _doppler.staggered_autocorrelation(core, t1=job.t1, t2=job.t2, f0=f0, c=s.c, axis=-1, average=-2)
            r0 = est.power
            i_a = np.arange(0, N - 1, 2)
            ra = np.mean(np.conj(core[..., i_a]) * core[..., i_a + 1], axis=(-2, -1))
            rho = _doppler.coherence(r0, ra)
            var_fd = _estimate_var(rho, i_a.size * M / 2.0, 1.0 / job.t1, 1)
        else:  # eam
            est = _doppler.extended_autocorrelation(iq, prf=job.prf, f0=f0, c=s.c, fs=f0, lag=k, max_fold=s.max_fold,
                                                    axis=-1, fast_axis=-2, margin=mg)
            r0, rk = _doppler.lag_correlation(core, k, axis=-1, average=-2)
            rho = _doppler.coherence(r0, rk)
            var_fd = _estimate_var(rho, (N - k) * M / 2.0, job.prf, k)
        fd = -2.0 * f0 * est.velocity / s.c
    ch = Channels(f_doppler=fd, var_doppler=var_fd, power=r0, coherence=rho,
                  channel_valid=(rho >= s.min_coherence) & (r0 > 0), f_mean=f_mean)
    return line_result(line, job.centroids, ch, vector_fit(line, s, job.rows, ch, split))


def vector_fit(line: MeasurementLine, s: UVPSettings, rows, ch: Channels, split) -> Fit:
    """Weighted least-squares vectors of every gate, their (calibrated) covariances and principal
    components (:func:`ultrasound.vector.solve`, :func:`calibrated_covariance`)."""
    ch_valid = ch.channel_valid
    G, I = ch_valid.shape
    fit = solve(ch.f_doppler, ch.var_doppler, rows, max_condition=s.max_condition, valid=ch_valid)
    u = line.direction
    valid = ch_valid.sum(axis=1) >= min(2, I)
    rows_b = np.broadcast_to(np.asarray(rows, dtype=np.float64), (G, I, 3))
    cov = fit.covariance
    if s.covariance == "calibrated":
        cov = calibrated_covariance(fit.velocity, cov, valid, rows_b, ch.var_doppler, ch_valid, split)
    ng = np.einsum("gi,gik,gil->gkl", ch_valid.astype(np.float64), rows_b, rows_b)
    _, evec = np.linalg.eigh(ng)
    pdir = evec[..., :, -1]
    pdir = pdir * np.where(pdir @ u < 0, -1.0, 1.0)[:, None]
    return Fit(velocity=fit.velocity, covariance=cov, condition=fit.condition, flagged=fit.flagged, valid=valid,
               axial=fit.velocity @ u, axial_std=np.sqrt(np.maximum(np.einsum("i,gij,j->g", u, cov, u), 0.0)),
               principal_direction=pdir, principal=np.einsum("gk,gk->g", fit.velocity, pdir),
               principal_std=np.sqrt(np.maximum(np.einsum("gi,gij,gj->g", pdir, cov, pdir), 0.0)))


def calibrated_covariance(velocity, covariance, valid, rows, var, channel_valid, split=None, *, half=CALIBRATION_HALF):
    """Recalibrate the stated covariances of one line's vectors (the numpy reference of the fused kernel).

    See :mod:`ultrasound.uvp._covariance`: per gate, the covariance of the fits of the two halves
    of its sub-samples (``split``) and the second differences of neighbouring gates' vectors,
    each pooled over ``+-half`` gates relative to the stated covariance.

    Parameters
    ----------
    velocity : (G, 3) array_like
        Fitted velocities, m/s.
    covariance : (G, 3, 3) array_like
        Their stated covariances ``(A^T W A)^+``, (m/s)**2.
    valid : (G,) bool array_like
        Gates with a vector; the others keep their covariance.
    rows : (G, I, 3) array_like
        Doppler sensitivities of the fit, Hz per (m/s).
    var : (G, I) array_like
        Channel variances the fit weighted with, Hz**2.
    channel_valid : (G, I) bool array_like
        Channels the fit used.
    split : tuple, optional
        ``(rkm (G, I, M), rk (G, I), f_mean (G, I) Hz, kf = PRF / (2 pi lag) Hz/rad, f0 Hz, loupas)``
        for the split-gate estimate; without it only neighbouring gates are used.
    half : int
        Pooling half-width, gates.

    Returns
    -------
    (G, 3, 3) ndarray
        Calibrated covariances, (m/s)**2.
    """
    from . import _covariance as _cv
    vel = np.ascontiguousarray(velocity, dtype=np.float64)
    cov = np.ascontiguousarray(covariance, dtype=np.float64)
    G = vel.shape[0]
    if vel.shape != (G, 3) or cov.shape != (G, 3, 3):
        raise ShapeError(f"velocity (G, 3) and covariance (G, 3, 3) expected, got {vel.shape} and {cov.shape}")
    usable = np.ascontiguousarray(np.broadcast_to(np.asarray(valid, dtype=bool), (G,)))
    if isinstance(half, bool) or int(half) != half or int(half) < 0:
        raise ParameterError(f"half = {half!r} must be an integer >= 0 (gates)")
    sp = np.zeros((G, 3, 3))
    have = np.zeros(G, dtype=np.bool_)
    if split is not None:
        rkm, rk, f_mean, kf, f0, loupas = split
        rkm = np.ascontiguousarray(rkm, dtype=np.complex128)
        rk = np.ascontiguousarray(rk, dtype=np.complex128)
        fm = np.ascontiguousarray(np.broadcast_to(f_mean, rk.shape), dtype=np.float64)
        rw = np.ascontiguousarray(np.broadcast_to(rows, rk.shape + (3,)), dtype=np.float64)
        vr = np.ascontiguousarray(np.broadcast_to(var, rk.shape), dtype=np.float64)
        cv = np.ascontiguousarray(np.broadcast_to(channel_valid, rk.shape), dtype=np.bool_)
        if rkm.ndim != 3 or rkm.shape[:2] != (G, rk.shape[1]) or rk.shape[0] != G:
            raise ShapeError(f"rkm (G, I, M) and rk (G, I) expected for G = {G}, got {rkm.shape} and {rk.shape}")
        for g in range(G):
            if usable[g]:
                have[g] = _cv.split_gate_covariance(rkm[g], rk[g], fm[g], vr[g], cv[g], rw[g], cov[g], float(kf),
                                                    float(f0), bool(loupas), sp[g])
    out = np.empty_like(cov)
    _cv.calibrate_line(vel, cov, sp, have, usable, int(half), out, *_cv.line_work(G))
    return out
