"""The settings of the UVP chain: one frozen, validated object (:class:`UVPSettings`)."""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, replace

from .. import clutter as _clutter
from .. import doppler as _doppler
from ..validate import in_range, positive
from ..errors import BackendError, ParameterError

#: The choices of each option, in the order the error messages list them.
CLUTTERS = ("regression", "iir", "none")
ESTIMATORS = ("loupas", "kasai")
DEALIAS = (None, "staggered", "eam")
GEOMETRIES = ("volume", "point")
COVARIANCES = ("calibrated", "model")
BACKENDS = ("numba", "numpy")
#: Pooling half-width (gates) of the covariance calibration (:mod:`._covariance`).
CALIBRATION_HALF = 2


def _choice(name, value, allowed, error=ParameterError):
    if value not in allowed:
        raise error(f"{name} = {value!r} is not one of {', '.join(repr(a) for a in allowed)}")
    return value


def _integer(name, value, lo, hi, unit=""):
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) \
            or int(value) != value or not lo <= int(value) <= hi:
        raise ParameterError(f"{name} = {value!r} must be an integer in [{lo}, {hi}]{' ' + unit if unit else ''}")
    return int(value)


@dataclass(frozen=True, kw_only=True)
class UVPSettings:
    """How the UVP chain processes an ensemble: everything but the line, the echoes and the geometry.

    Validated once, on construction (every choice and range; the project's errors name the
    bad value and what is allowed), and read by :func:`~ultrasound.uvp.process_line`,
    :class:`~ultrasound.uvp.LineProcessor`, :func:`~ultrasound.uvp.flow_map` and
    :func:`~ultrasound.uvp.gate_iq`. Frozen: derive variants with :meth:`replace`.

    Parameters
    ----------
    c : float
        Speed of sound, m/s (> 0).
    fs : float
        RF sampling rate, Hz (> 0).
    prf : float, optional
        PRF, Hz (> 0) of a uniform ensemble; required unless ``dealias="staggered"`` (whose
        pulse times are given to :func:`~ultrasound.uvp.process_line`).
    t0 : float
        Time of RF sample 0 relative to the firing, s (finite).
    clutter : {"regression", "iir", "none"}
        Slow-time wall filter.
    cutoff : float, optional
        Wall-filter cut-off, Hz (> 0): sets the regression order (default mean removal,
        order 0); required by ``"iir"``.
    clutter_order : int, optional
        Force the regression order, in [0, 32].
    estimator : {"loupas", "kasai"}
        Loupas (default) scales by the local mean RF frequency of the echoes, Kasai by
        ``f0`` (biased by the attenuation downshift and the pulse spectrum, ~1-4 %).
    lag : int
        Slow-time lag, >= 1 (larger lags for very slow flow: phase per lag grows).
    dealias : {None, "staggered", "eam"}
        Staggered-PRT pair or extended autocorrelation.
    max_fold : int
        Folds the extended autocorrelation searches, in [0, 16].
    min_coherence : float
        Channels with ``|R(lag)| / R(0)`` below this are invalid (noise); in (0, 1).
    max_condition : float
        Vector gates above this conditioning figure are flagged (> 0).
    geometry : {"volume", "point"}
        Doppler sensitivities of the vector fit: measurement-volume averages
        (:func:`~ultrasound.uvp.effective_rows`, default) or the gate-centre directions
        ``e_tx + e_rx``; used where no precomputed ``rows`` are given.
    covariance : {"calibrated", "model"}
        ``"model"``: the weighted least-squares ``(A^T W A)^+`` with independent channel
        errors of the stated variances (2-3 x optimistic in std on simulated speckle,
        docs/uvp.md). ``"calibrated"`` (default): recalibrated per gate against the scatter
        of the fits of the two halves of each gate and of the second differences of
        neighbouring gates, pooled over +-2 gates (:mod:`ultrasound.uvp._covariance`);
        ``axial_std`` and ``principal_std`` follow it. The velocities are the same.
    backend : {"numba", "numpy"}
        Kernels: compiled (default) or the plain numpy reference.

    Raises
    ------
    ParameterError
        A value outside its range or choices (or ``prf`` missing, ``"iir"`` without ``cutoff``).
    BackendError
        An unknown back end.

    Examples
    --------
    >>> s = UVPSettings(prf=2e3, c=1480.0, fs=16e6)
    >>> s.estimator, s.replace(estimator="kasai").estimator
    ('loupas', 'kasai')
    >>> UVPSettings(prf=2e3, c=1480.0, fs=16e6, lag=0)
    Traceback (most recent call last):
    ...
    ultrasound.errors.ParameterError: lag = 0 must be an integer >= 1 (pulses)
    """

    c: float
    fs: float
    prf: float | None = None
    t0: float = 0.0
    clutter: str = "regression"
    cutoff: float | None = None
    clutter_order: int | None = None
    estimator: str = "loupas"
    lag: int = 1
    dealias: str | None = None
    max_fold: int = 2
    min_coherence: float = 0.5
    max_condition: float = 100.0
    geometry: str = "volume"
    covariance: str = "calibrated"
    backend: str = "numba"

    def __post_init__(self):
        put = lambda name, v: object.__setattr__(self, name, v)  # noqa: E731
        put("c", positive("c", self.c, "m/s"))
        put("fs", positive("fs", self.fs, "Hz"))
        _choice("dealias", self.dealias, DEALIAS)
        if self.prf is None and self.dealias != "staggered":
            raise ParameterError("prf = None: give the PRF (Hz, > 0) of the ensemble (only dealias='staggered' "
                                 "takes pulse_times instead)")
        if self.prf is not None:
            put("prf", positive("prf", self.prf, "Hz"))
        t0 = float(self.t0)
        if not math.isfinite(t0):
            raise ParameterError(f"t0 = {self.t0!r} s must be a finite time")
        put("t0", t0)
        _choice("clutter", self.clutter, CLUTTERS)
        if self.cutoff is not None:
            put("cutoff", positive("cutoff", self.cutoff, "Hz"))
        elif self.clutter == "iir":
            raise ParameterError("clutter = 'iir' needs cutoff (Hz)")
        if self.clutter_order is not None:
            put("clutter_order", _integer("clutter_order", self.clutter_order, 0, 32))
        _choice("estimator", self.estimator, ESTIMATORS)
        put("lag", _doppler._lag(self.lag))
        put("max_fold", _integer("max_fold", self.max_fold, 0, 16, "folds"))
        put("min_coherence", in_range("min_coherence", self.min_coherence, 0.0, 1.0, lo_open=True, hi_open=True))
        put("max_condition", positive("max_condition", self.max_condition))
        _choice("geometry", self.geometry, GEOMETRIES)
        _choice("covariance", self.covariance, COVARIANCES)
        _choice("backend", self.backend, BACKENDS, BackendError)

    def replace(self, **changes) -> UVPSettings:
        """A copy with ``changes`` applied (and validated)."""
        return replace(self, **changes)

    def regression_order(self, n_pulses: int, prf: float) -> int:
        """The regression wall filter's order for an ensemble of ``n_pulses`` at ``prf`` (Hz):
        ``clutter_order``, else the largest order whose cut-off is <= ``cutoff``, else 0."""
        if self.clutter_order is not None:
            return self.clutter_order
        if self.cutoff is not None:
            return _clutter.regression_order(self.cutoff, n_pulses, prf=prf)
        return 0

    @property
    def margin(self) -> int:
        """Extra IQ sub-samples on each side of a gate (the extended autocorrelation's search)."""
        return self.max_fold + 1 if self.dealias == "eam" else 0
