"""UVP: measurement lines, range gates and the chain from RF ensembles to velocity vectors.

Chain (per measurement line, one transmit per pulse, all elements of the sub-array
receive, or with ``MeasurementLine(..., receivers=dual_plane_array)`` all 14 elements of
both sub-arrays, which makes the vector fit 3-D)::

    RF (n_pulses, n_rx, n_samples)
      -> gated quadrature demodulation: for gate g and receiver i, ``n_sub`` IQ samples
         ``round(fs / f0)`` RF samples (one carrier period) apart, each the RF mixed with
         exp(-2j pi f0 t) and summed with a two-period Hann window (it nulls the 2 f0
         image), centred within half a period on the two-way time of the gate for that
         receiver (transmit path + gate -> element i); the windows start on the grid
         ``round(fs / f0) * k``, which all gates share
      -> slow-time wall filter (regression or IIR, cut-off in Hz)
      -> Kasai / Loupas / staggered-PRT / extended autocorrelation per (gate, receiver),
         R averaged over the gate's sub-samples
      -> validity (coherence |R(k)| / R(0) >= min_coherence) per channel
      -> weighted least-squares vector per gate (:func:`ultrasound.vector.reconstruct`), its
         covariance recalibrated against the scatter of half-gate fits and of neighbouring
         gates (:func:`calibrated_covariance`, :mod:`ultrasound.uvp._covariance`)

Velocities: sensor frame, m/s; ``axial`` is the along-beam component, positive away
from the probe.

Physical limits: :func:`nyquist_velocity` ``c PRF / (4 f0)``, :func:`max_depth`
``c / (2 PRF)``, their product ``c**2 / (8 f0)``. :func:`check_configuration` raises
:class:`~ultrasound.errors.ConfigError` for a PRF too high for the deepest gate, a gate
shorter than the pulse, an ensemble too short for the wall-filter cut-off, or gates
outside the recorded samples.

Layout (as :mod:`ultrasound.imaging`): :class:`UVPSettings` (``_settings.py``) holds every
option, validated once; :func:`process_line` checks one ensemble into a ``Job``
(``_common.py``, with the estimators, the vector fit and the one place a :class:`LineResult`
is built) and hands it to its back end's ``run(job)``: ``_reference.py`` (numpy, the
reference) or ``_numba.py``; :class:`LineProcessor` (``_processor.py``) sets one line up
once and runs the fused kernel (``_fused.py``, with ``_covariance.py``) per ensemble.
Measurement lines and the physical limits are in ``_line.py``, the measurement-volume
sensitivities in ``_rows.py``.

Examples
--------
>>> from ultrasound.uvp import nyquist_velocity, max_depth
>>> round(nyquist_velocity(4e3, 4e6, 1480.0), 4), round(max_depth(4e3, 1480.0), 4)
(0.37, 0.185)
>>> round(nyquist_velocity(4e3, 4e6, 1480.0) * max_depth(4e3, 1480.0), 6)   # c**2 / (8 f0)
0.06845
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..errors import BackendError, ParameterError, ShapeError
from ._common import LineResult, calibrated_covariance, check_rf, check_settings, demodulation, make_job
from ._line import (MeasurementLine, check_configuration, depth_velocity_product, max_depth, max_prf,
                    nyquist_velocity, pulse_length)
from ._processor import LineProcessor
from ._rows import effective_rows
from ._expected import expected_principal
from ._settings import BACKENDS, UVPSettings

__all__ = ["nyquist_velocity", "max_depth", "max_prf", "depth_velocity_product", "pulse_length",
           "MeasurementLine", "check_configuration", "gate_iq", "LineResult", "process_line",
           "FlowMap", "flow_map", "effective_rows", "expected_principal", "LineProcessor", "calibrated_covariance", "UVPSettings",
           "BACKENDS"]


def _backend(name):
    """The back-end module (``gate_iq``, ``correlations``, ``run``) of ``backend=name``."""
    if name == "numba":
        try:
            from . import _numba as mod
        except ImportError as exc:  # pragma: no cover - numba is a dependency
            raise BackendError(f"backend 'numba' needs numba: {exc}") from None
        return mod
    if name == "numpy":
        from . import _reference
        return _reference
    raise BackendError(f"backend = {name!r} is not one of {', '.join(repr(b) for b in BACKENDS)}")


def gate_iq(rf, line: MeasurementLine, settings: UVPSettings, *, margin=0):
    """Gated quadrature demodulation of an RF ensemble along ``line``.

    Parameters
    ----------
    rf : (n_pulses, n_rx, n_samples) array_like
        RF per pulse and receiver (``n_rx`` = ``line.n_rx``: the sub-array's elements, or
        all the receivers' in their channel order).
    line : MeasurementLine
    settings : UVPSettings
        Uses ``c`` (m/s), ``fs`` (Hz), ``t0`` (s) and ``backend``.
    margin : int
        Extra sub-samples on each side of each gate (for the EAM search).

    Returns
    -------
    iq : (n_gates, n_rx, n_sub + 2 margin, n_pulses) complex64
        Sub-samples spaced ``round(fs / f0)`` RF samples (one carrier period ``1 / f0``
        when ``fs / f0`` is an integer), each ``sum w rf exp(-2j pi f0 t)`` over two periods
        (``L = 2 round(fs / f0)`` samples) with a Hann window ``w`` scaled so that ``|iq|`` is
        the echo envelope. Windows start on RF samples ``round(fs / f0) * k``: the gate's
        sub-samples are the grid points centred on its two-way time (within half a period).
    fs_sub : float
        Sub-sample rate (Hz), ``fs / (fs / f0) = f0``.
    """
    s = check_settings(settings)
    x = check_rf(rf, line)
    iq = _backend(s.backend).gate_iq(x, demodulation(line, s, x.shape[-1], int(margin)))
    return iq, float(line.array.f0)


def process_line(rf, line: MeasurementLine, settings: UVPSettings, *, pulse_times=None, rows=None,
                 check=True) -> LineResult:
    """Run the UVP chain on one RF ensemble of a measurement line.

    Parameters
    ----------
    rf : (n_pulses, n_rx, n_samples) array_like
        RF ensemble (time last), e.g. :func:`ultrasound.simulate.ensemble` ``.rf``.
    line : MeasurementLine
    settings : UVPSettings
        PRF, sound speed, sampling, wall filter, estimator, dealiasing, validity, geometry,
        covariance and back end (``backend="numba"``: compiled demodulation and regression
        filter + correlations; ``"numpy"``: the reference).
    pulse_times : (n_pulses,) array_like, optional
        Pulse times (s) of a staggered ensemble (intervals T1, T2, T1, ...); needs
        ``settings.dealias="staggered"``.
    rows : (n_gates, n_rx, 3) array_like or (rows, centroids), optional
        Precomputed sensitivities (e.g. ``effective_rows(line, c, return_centroids=True)``
        reused over ensembles); default: those of ``settings.geometry``.
    check : bool
        Run :func:`check_configuration` first.

    Returns
    -------
    LineResult

    Examples
    --------
    >>> import numpy as np
    >>> from ultrasound.array import load_probe
    >>> line = MeasurementLine(load_probe("rhinous-dual-4mhz").upper, first_gate=0.03, n_gates=4,
    ...                        gate_length=1.5e-3, gate_spacing=2e-3)
    >>> rf = np.random.default_rng(0).standard_normal((16, 7, 1200))
    >>> res = process_line(rf, line, UVPSettings(prf=2e3, c=1480.0, fs=16e6, geometry="point", backend="numpy"))
    >>> res.velocity.shape, bool(res.valid.any())      # white noise: never reported as flow
    ((4, 3), False)
    """
    job = make_job(rf, line, settings, pulse_times=pulse_times, rows=rows, check=check)
    return _backend(job.settings.backend).run(job)


class FlowMap(NamedTuple):
    """A steering sweep: velocity vectors with covariances at gate positions (sensor frame).

    positions (n, 3) m; velocity (n, 3) m/s; covariance (n, 3, 3) (m/s)**2; axial (n,) m/s
    along each gate's beam (+ away); axial_std (n,); valid (n,) bool; flagged (n,) bool;
    condition (n,); line_index (n,) int; theta (n,) rad of the gate's line;
    principal_direction (n, 3), principal (n,), principal_std (n,): the best-measured
    component (see :class:`LineResult`); centroids (n, 3) m, measurement-volume centres.
    """

    positions: np.ndarray
    velocity: np.ndarray
    covariance: np.ndarray
    axial: np.ndarray
    axial_std: np.ndarray
    valid: np.ndarray
    flagged: np.ndarray
    condition: np.ndarray
    line_index: np.ndarray
    theta: np.ndarray
    principal_direction: np.ndarray
    principal: np.ndarray
    principal_std: np.ndarray
    centroids: np.ndarray


def flow_map(ensembles, lines, settings: UVPSettings) -> FlowMap:
    """Process one RF ensemble per measurement line and stack the gates into a :class:`FlowMap`.

    Parameters
    ----------
    ensembles : sequence of (n_pulses, n_rx, n_samples) array_like
        One RF ensemble per line (time last; each checked as by :func:`process_line`: shape
        and finite samples).
    lines : sequence of MeasurementLine
    settings : UVPSettings
        Where the fused chain runs them (:meth:`LineProcessor.runs`: ``backend="numba"``,
        regression or no wall filter, no dealiasing), each ensemble goes through a
        :class:`LineProcessor` of its line, whose results equal :func:`process_line` to
        float32 rounding (the seed probe's ill-conditioned lateral velocity within 1e-3 of
        its stated std; docs/install.md); otherwise (``"iir"``, dealiasing, ``backend="numpy"``)
        through :func:`process_line`.

    Returns
    -------
    FlowMap
    """
    s = check_settings(settings)
    ens = list(ensembles)
    lns = list(lines)
    if len(ens) != len(lns) or not lns:
        raise ShapeError(f"need one ensemble per line, got {len(ens)} ensembles for {len(lns)} lines")
    if LineProcessor.runs(s):
        res = []
        for e, ln in zip(ens, lns):
            if not isinstance(ln, MeasurementLine):
                raise ParameterError(f"line must be a MeasurementLine, got {type(ln).__name__}")
            x = check_rf(e, ln)
            res.append(LineProcessor(ln, s, n_samples=x.shape[2], n_pulses=x.shape[0])(x))
    else:
        res = [process_line(e, ln, s) for e, ln in zip(ens, lns)]
    cat = {name: np.concatenate([getattr(r, name) for r in res])
           for name in FlowMap._fields if name not in ("line_index", "theta")}
    return FlowMap(line_index=np.concatenate([np.full(ln.n_gates, i) for i, ln in enumerate(lns)]),
                   theta=np.concatenate([np.full(ln.n_gates, ln.theta) for ln in lns]), **cat)
