"""The real-time UVP chain of one measurement line: :class:`LineProcessor` (set up once, run per ensemble)."""

from __future__ import annotations

import numpy as np

from .. import clutter as _clutter
from ..errors import ConfigError, DataError, ParameterError, ShapeError
from ._common import LineResult, check_settings, gate_windows, line_result, resolve_rows, window
from ._line import MeasurementLine, _independent_subsamples, check_configuration
from ._settings import UVPSettings

#: Gates per task of the fused kernel.
BLOCK_GATES = 64
#: The wall filters the fused kernel runs (no dealiasing either; :func:`~ultrasound.uvp.process_line` runs the rest).
FUSED_CLUTTERS = ("regression", "none")


class LineProcessor:
    """The UVP chain of one measurement line, set up once and run on every ensemble (real time).

    Precomputes, for a fixed line, settings, record length and ensemble length, everything
    that does not depend on the echoes: the gate windows of every receiver (in blocks of
    up to 64 gates), the demodulation table ``w[s] exp(-2j pi f0 s / fs)`` (two-period Hann
    window times the carrier, as :func:`~ultrasound.uvp.gate_iq`, with the carrier phase of
    each window's start factored out), the regression wall-filter basis and the vector-fit
    sensitivities (:func:`~ultrasound.uvp.effective_rows`). Calling it on an RF ensemble runs
    one fused, parallel numba kernel (see :mod:`ultrasound.uvp._fused`), one task per gate
    block: gated demodulation straight from the acquisition dtype (int16 or float32) over the
    samples the block's gates cover only, wall filter and correlations, then estimator,
    validity and the weighted least-squares vector of each of the block's gates. The result
    equals :func:`~ultrasound.uvp.process_line` with the same settings to float32 rounding
    (the seed probe's ill-conditioned lateral velocity within 1e-3 of its stated std;
    ``backend="numpy"`` runs exactly that chain, the reference).

    Parameters
    ----------
    line : MeasurementLine
    settings : UVPSettings
        Uniform PRF (``prf``), ``clutter`` ``"regression"`` or ``"none"``, no ``dealias``
        (:func:`~ultrasound.uvp.process_line` runs the others).
    n_samples, n_pulses : int
        RF samples per pulse and pulses per ensemble the processor will be called with.
    rows : (n_gates, n_rx, 3) array_like or (rows, centroids), optional
        Precomputed sensitivities (default: those of ``settings.geometry``).

    Raises
    ------
    ParameterError
        Settings the fused chain does not run (``"iir"``, dealiasing), bad counts.
    ConfigError
        The line, PRF and record do not fit (:func:`~ultrasound.uvp.check_configuration`).

    Examples
    --------
    >>> import numpy as np
    >>> from ultrasound.array import load_probe
    >>> from ultrasound.uvp import MeasurementLine, UVPSettings
    >>> line = MeasurementLine(load_probe("rhinous-dual-4mhz").upper, first_gate=0.03, n_gates=4,
    ...                        gate_length=1.5e-3, gate_spacing=2e-3)
    >>> settings = UVPSettings(prf=2e3, c=1480.0, fs=16e6, geometry="point")
    >>> proc = LineProcessor(line, settings, n_samples=1200, n_pulses=16)
    >>> rf = np.random.default_rng(0).integers(-2000, 2000, (16, 7, 1200)).astype(np.int16)
    >>> res = proc(rf)
    >>> res.velocity.shape, bool(res.valid.any())      # white noise: never reported as flow
    ((4, 3), False)
    """

    def __init__(self, line: MeasurementLine, settings: UVPSettings, *, n_samples, n_pulses, rows=None):
        if not isinstance(line, MeasurementLine):
            raise ParameterError(f"line must be a MeasurementLine, got {type(line).__name__}")
        s = check_settings(settings)
        if s.clutter not in FUSED_CLUTTERS:
            raise ParameterError(f"clutter = {s.clutter!r}; LineProcessor runs 'regression' or 'none' "
                                 f"(use process_line for 'iir')")
        if s.dealias is not None:
            raise ParameterError(f"dealias = {s.dealias!r}; LineProcessor runs None (use process_line)")
        for name, v in (("n_samples", n_samples), ("n_pulses", n_pulses)):
            if isinstance(v, bool) or int(v) != v or int(v) < 1:
                raise ParameterError(f"{name} = {v!r} must be a positive integer")
        self.line = line
        self.n_samples, self.n_pulses = int(n_samples), int(n_pulses)
        if s.lag >= self.n_pulses:
            raise ConfigError(f"lag = {s.lag} needs more than {s.lag} pulses, got n_pulses = {self.n_pulses}")
        check_configuration(line, prf=s.prf, c=s.c, fs=s.fs, n_samples=self.n_samples, n_pulses=self.n_pulses,
                            t0=s.t0, cutoff=s.cutoff, clutter=s.clutter)
        f0 = float(line.array.f0)
        if s.clutter == "regression":
            self.clutter_order = s.regression_order(self.n_pulses, s.prf)
            q = _clutter.regression_basis(self.n_pulses, self.clutter_order, prf=s.prf)
            s = s.replace(clutter_order=self.clutter_order)        # what the numpy back end reruns
        else:
            self.clutter_order = None
            q = np.zeros((self.n_pulses, 0))
        self.settings = s
        start, length = gate_windows(line, s, self.n_samples)
        self.samples_used = (int(start.min()), int(start.max() + length))
        self._start = np.ascontiguousarray(start.transpose(1, 0, 2))            # (I, G, M)
        self._length = length
        rows, self._centroids = resolve_rows(line, s, rows)
        self._rows = np.ascontiguousarray(np.broadcast_to(rows, (line.n_gates, line.n_rx, 3)))
        self._plan = self._demodulation_plan(start, length, f0, q)
        self._model = self._fit_model(start.shape[2], f0)
        self._work = None

    @staticmethod
    def runs(settings: UVPSettings) -> bool:
        """Whether ``settings`` run on the fused kernel: ``backend="numba"``, ``clutter`` "regression"
        or "none", no ``dealias`` (with ``backend="numpy"`` a LineProcessor runs the numpy reference).

        Examples
        --------
        >>> s = UVPSettings(prf=2e3, c=1480.0, fs=16e6)
        >>> LineProcessor.runs(s), LineProcessor.runs(s.replace(clutter="iir", cutoff=40.0))
        (True, False)
        """
        s = check_settings(settings)
        return s.backend == "numba" and s.clutter in FUSED_CLUTTERS and s.dealias is None

    def _demodulation_plan(self, start, length, f0, q):
        from ._fused import Plan
        s = self.settings
        G_, I_, M_ = start.shape
        step = length // 2                                # gate_starts' grid: windows start at step * k
        # demodulation table W[s] = w[s] exp(-2j pi f0 s / fs) (see ultrasound.uvp._fused); taps zero to
        # rounding (half of them for fs = 4 f0) are dropped
        w_c = window(length).astype(np.float64) * np.exp(-2j * np.pi * f0 * np.arange(length) / s.fs)
        tol = 1e-6 * float(np.abs(w_c).max())
        ri = np.flatnonzero(np.abs(w_c.real) > tol)
        ii = np.flatnonzero(np.abs(w_c.imag) > tol)
        # gate blocks (one thread task each) and the grid points each block's gates of each receiver use
        n_bl = max(1, -(-G_ // BLOCK_GATES))
        bounds = (np.arange(n_bl + 1) * G_) // n_bl
        k0 = np.ascontiguousarray(self._start[:, :, 0] // step)                   # (I, G)
        k_lo = np.empty((I_, n_bl), dtype=np.int64)
        k_hi = np.empty((I_, n_bl), dtype=np.int64)
        for b in range(n_bl):
            k_lo[:, b] = k0[:, bounds[b]:bounds[b + 1]].min(axis=1)
            k_hi[:, b] = k0[:, bounds[b]:bounds[b + 1]].max(axis=1) + M_
        ph = np.exp(-2j * np.pi * f0 * step / s.fs)    # carrier phase step between grid neighbours
        return Plan(bounds=bounds.astype(np.int64), k_lo=k_lo, k_hi=k_hi, k0=k0, m_n=int(M_), step=int(step),
                    l_n=int(length), ri=ri.astype(np.int64), rv=w_c.real[ri].astype(np.float32),
                    ii=ii.astype(np.int64), iv=w_c.imag[ii].astype(np.float32),
                    qt=np.ascontiguousarray(q.T, dtype=np.float32), lag=s.lag, ph_r=float(ph.real),
                    ph_i=float(ph.imag))

    def _fit_model(self, n_sub, f0):
        from ._fused import Model
        s = self.settings
        # eigen-decomposition of sum_i rows rows^T with every channel valid (the common case), once per line
        lam, vec = np.linalg.eigh(np.einsum("gik,gil->gkl", self._rows, self._rows))
        m_eff = _independent_subsamples(self.line, s.c, n_sub)
        return Model(rows=self._rows, lam_all=np.ascontiguousarray(lam), vec_all=np.ascontiguousarray(vec),
                     u=np.ascontiguousarray(self.line.direction, dtype=np.float64), prf=s.prf, f0=f0,
                     loupas=s.estimator == "loupas", m_eff=m_eff, n_pairs=(self.n_pulses - s.lag) * m_eff,
                     min_coh=s.min_coherence, max_cond=s.max_condition)

    def __call__(self, rf) -> LineResult:
        """Process one RF ensemble ``(n_pulses, n_rx, n_samples)`` (int16, or floats) into a :class:`LineResult`.

        Raises
        ------
        ShapeError
            If ``rf`` does not have the configured shape.
        DataError
            If a sample inside a gate window is NaN or infinite (samples outside the
            gates are not read).
        """
        line = self.line
        G, I, M = line.n_gates, line.n_rx, self._plan.m_n
        shape = (self.n_pulses, I, self.n_samples)
        x = np.asarray(rf)
        if x.shape != shape:
            raise ShapeError(f"rf must have shape {shape} (n_pulses, n_rx, n_samples) as configured, got {x.shape}")
        if self.settings.backend == "numpy":
            from . import _reference
            from ._common import make_job
            return _reference.run(make_job(np.asarray(x, dtype=np.float32), line, self.settings,
                                           rows=(self._rows, self._centroids), check=False))
        if x.dtype != np.int16 and x.dtype != np.float32:
            if not (np.issubdtype(x.dtype, np.number) and not np.iscomplexobj(x)):
                raise DataError(f"rf must hold real numbers (int16 or float32 preferred), got dtype {x.dtype}")
            x = x.astype(np.float32)
        if not x.flags.c_contiguous:
            x = np.ascontiguousarray(x)
        from . import _fused
        if self._work is None:                 # correlations and calibration work, not returned: kept
            from ._covariance import line_work
            root, inv_root, k_split = line_work(G)[:3]
            self._work = (np.empty((G, I), dtype=np.complex128), np.empty((G, I), dtype=np.complex128),
                          np.empty((G, I, M), dtype=np.complex128), np.empty((G, I, M)),
                          np.empty((G, 3, 3)), np.empty(G, dtype=np.bool_), root, inv_root, k_split)
        ch, fit = _fused.run(x, self._plan, self._model, self.settings.covariance == "calibrated", self._work)
        r0 = ch.power
        if not np.isfinite(r0).all():
            g, i = np.argwhere(~np.isfinite(r0))[0]
            raise DataError(f"rf holds NaN or inf inside gate {g} of receiver {i} (samples "
                            f"{int(self._start[i, g].min())}..{int(self._start[i, g].max()) + self._length})")
        return line_result(line, self._centroids, ch, fit)
