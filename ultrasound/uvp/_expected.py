"""What the UVP chain reads in a known, non-uniform flow: measurement volume and wall filter."""

from __future__ import annotations

import math

import numpy as np

from .. import clutter as _clutter
from ..errors import ParameterError
from ._line import MeasurementLine
from ._rows import effective_rows
from ._settings import UVPSettings

__all__ = ["expected_principal"]


def _shell(line, c, rng_, dirs, spreading):
    """Points of the gate at range ``rng_`` (P, 3), the power weight of every (receiver, point)
    (I, P, normalised per receiver) and each point's Doppler sensitivity (I, P, 3) Hz per (m/s):
    the monostatic shell of :func:`~ultrasound.uvp.effective_rows`, point by point."""
    a = line.array
    f0 = float(a.f0)
    sig_f = float(a.bandwidth) * f0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))
    sig_t = 1.0 / (2.0 * math.pi * sig_f)
    delays, ap = line.transmit_law(c)
    tx = np.nonzero(ap)[0]
    pts = line.origin[None, :] + rng_ * dirs
    d_el = a.positions[None, :, :] - pts[:, None, :]
    r_el = np.linalg.norm(d_el, axis=-1)
    u_el = d_el / r_el[..., None]
    D = a.directivity(pts, c).T
    amp = ap[None, tx] * D[:, tx] / (r_el[:, tx] if spreading else 1.0)
    t_e = delays[None, tx] + r_el[:, tx] / c
    dt = t_e[:, :, None] - t_e[:, None, :]
    cmat = amp[:, :, None] * amp[:, None, :] * np.cos(2 * np.pi * f0 * dt) * np.exp(-dt**2 / (4 * sig_t**2))
    w_tx = np.clip(cmat.sum(axis=(1, 2)), 0.0, None)                                   # (P,)
    u_tx = np.einsum("pab,pbk->pk", cmat, u_el[:, tx, :]) / np.maximum(w_tx, 1e-300)[:, None]
    w = ((D / (r_el if spreading else 1.0)) ** 2).T * w_tx[None, :]                      # (I, P)
    w = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    sens = (f0 / c) * (u_tx[None, :, :] + u_el.transpose(1, 0, 2))                       # (I, P, 3)
    return pts, w, sens


def expected_principal(line: MeasurementLine, velocity, settings: UVPSettings, *, n_pulses, spreading=False,
                       n_angles=601, max_angle=math.radians(80.0)):
    """The principal component the UVP chain reads, on average, in a known steady flow.

    A gate is not a point and its slow-time signal is wall-filtered: the chain's component is
    not ``principal_direction . V(centroid)``. Each tracer in the gate's measurement volume
    returns a tone at its own Doppler ``a_i(p) . V(p)`` with power ``w_i(p)`` (the volume
    weights of :func:`~ultrasound.uvp.effective_rows`); the expected lag-``k`` correlation of
    receiver ``i`` is the power-weighted sum over the volume of the correlations of those
    tones after the chain's regression wall filter, its phase the channel's Doppler, and the
    gate's vector the least-squares fit of those Dopplers on the chain's rows (all channels
    valid, equal weights). Two effects make it differ from the point value: the volume
    average of a non-uniform field (a 1/r**2 sink field read 15 % low 20 mm from the outlet),
    and the wall filter acting on the Doppler spread that a flow across the wide beam of a
    sparse probe gives (each look angle of the volume sees the lateral velocity): with the
    Doppler inside the filter's stop band (an order-0 regression filter of 32 pulses at
    1 kHz cuts at 14 Hz, 2.6 mm/s at 4 MHz) the mean frequency of what passes is pushed away
    from zero, by up to 2 x for 1-2 mm/s along the beam under 3-4 mm/s across it. Tracer
    motion through the volume during the ensemble (speckle decorrelation) is neglected.

    Parameters
    ----------
    line : MeasurementLine
        The line; its own sub-array receives (no ``receivers``).
    velocity : callable
        ``velocity(points (..., 3) m) -> (..., 3) m/s``, the flow in the sensor frame (e.g. an
        :class:`ultrasound.simulate.FlowField`).
    settings : UVPSettings
        The chain's settings (``c``, ``prf``, ``lag``, ``clutter`` ``"regression"`` or
        ``"none"``, ``cutoff`` / ``clutter_order``).
    n_pulses : int
        Ensemble length (sets the regression order from the cut-off, as the chain does).
    spreading : bool
        Spherical spreading in the volume weights: False (default) for records after an
        ideal time-gain compensation, as the simulated device records them.
    n_angles : int
        Samples of each gate's shell over ``+-max_angle`` (rad) about the line.

    Returns
    -------
    principal : (n_gates,) ndarray
        Expected component along ``principal_direction``, m/s.
    principal_direction : (n_gates, 3) ndarray
        The chain's principal direction (largest eigenvector of ``sum rows rows^T``), unit.

    Raises
    ------
    ParameterError
        Bistatic receivers, an IIR filter, dealiasing, a bad ``n_pulses`` or a ``velocity``
        that does not return (..., 3) finite values.

    Examples
    --------
    >>> from ultrasound.array import load_probe
    >>> from ultrasound.simulate import Uniform
    >>> line = MeasurementLine(load_probe("rhinous-dual-4mhz").upper, first_gate=0.04, n_gates=2)
    >>> s = UVPSettings(prf=1e3, c=1480.0, fs=16e6, cutoff=14.0)
    >>> v, e = expected_principal(line, Uniform((0.003, 0.0, 0.0)), s, n_pulses=32)
    >>> np.round(v * 1e3, 2).tolist()          # a 16 Hz tone through mean removal: +2 %
    [3.07, 3.07]
    """
    if not isinstance(line, MeasurementLine):
        raise ParameterError(f"line must be a MeasurementLine, got {type(line).__name__}")
    if line.receivers is not None and line.n_rx != line.array.n_elements:
        raise ParameterError("expected_principal models the transmitting sub-array's own receivers; "
                             "the line has bistatic receivers")
    if not isinstance(settings, UVPSettings):
        raise ParameterError(f"settings must be a UVPSettings, got {type(settings).__name__}")
    if settings.clutter not in ("regression", "none") or settings.dealias is not None:
        raise ParameterError(f"clutter = {settings.clutter!r}, dealias = {settings.dealias!r}: expected_principal "
                             f"models the regression or no wall filter, without dealiasing")
    if isinstance(n_pulses, bool) or int(n_pulses) != n_pulses or int(n_pulses) <= settings.lag:
        raise ParameterError(f"n_pulses = {n_pulses!r} must be an integer > lag = {settings.lag}")
    n = int(n_pulses)
    c, prf, lag = settings.c, settings.prf, settings.lag
    if settings.clutter == "regression":
        q = _clutter.regression_basis(n, settings.regression_order(n, prf), prf=prf)
    else:
        q = np.zeros((n, 0))
    rows = effective_rows(line, c)
    lam, vec = np.linalg.eigh(np.einsum("gik,gil->gkl", rows, rows))
    pdir = vec[:, :, -1]
    pdir = pdir * np.where(pdir @ line.direction < 0, -1.0, 1.0)[:, None]
    psi = np.linspace(-float(max_angle), float(max_angle), int(n_angles))
    v = math.cos(line.theta) * np.asarray(line.array.axis) - math.sin(line.theta) * np.asarray(line.array.normal)
    dirs = np.cos(psi)[:, None] * line.direction[None, :] + np.sin(psi)[:, None] * v[None, :]
    t = np.arange(n) / prf
    out = np.empty(line.n_gates)
    for g, rng_ in enumerate(line.ranges):
        pts, w, sens = _shell(line, c, rng_, dirs, spreading)
        vel = np.asarray(velocity(pts), dtype=np.float64)
        if vel.shape != pts.shape or not np.all(np.isfinite(vel)):
            raise ParameterError(f"velocity(points {pts.shape}) must return finite (..., 3) m/s, got {vel.shape}")
        fd = np.einsum("ipk,pk->ip", sens, vel)                                          # Hz
        z = np.exp(2j * np.pi * fd[..., None] * t)                                         # (I, P, N)
        z = z - (z @ q) @ q.T
        r = np.mean(z[..., lag:] * np.conj(z[..., :-lag]), axis=-1)
        f = np.angle(np.sum(w * r, axis=1)) * prf / (2.0 * np.pi * lag)                   # (I,) Hz
        out[g] = pdir[g] @ np.linalg.lstsq(rows[g], f, rcond=None)[0]
    return out, pdir
