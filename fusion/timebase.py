"""Time alignment: every stream on the host monotonic clock, then poses at query times.

(About 680 lines, over the project's 600: the clock fit, the latency estimate and the track
that answers "where at time t" share their error types and gap rules, and each is small; a
split by step would spread one contract over three files.)

Three steps, each a plain function of arrays:

1. :func:`fit_clock` fits a device clock to the host clock, ``t_host = offset + (1 + drift)
   t_device``, either as the *lower envelope* of the (device, host) pairs (transport delays
   are non-negative, so the line under all points is the zero-delay clock map; a linear
   programme) or as a robust (soft-L1) line through them.
2. :func:`estimate_latency` finds the fixed latency between two streams that observe one
   shared motion (VO yaw against the rotation-unit angle, winch depth against the range to
   the floor echo) by normalised cross-correlation on a uniform grid, a parabolic sub-sample
   peak and a bounded continuous refinement.
3. :class:`Track` holds one stream on the corrected host time line and interpolates it at
   query times: ``"se2"`` for the base pose (x, y, theta; geodesic on SE(2) between samples,
   theta unwrapped), ``"linear"`` for depth, ``"angle"`` for the rotation-unit angle
   (unwrapped, then linear). A query outside the stream's span or inside a gap longer than
   ``max_gap`` raises :class:`OutOfSpanError` / :class:`GapError`; nothing is extrapolated.
   :class:`Timebase` gathers the tracks by stream name and refuses a missing stream with
   :class:`MissingStreamError` naming it.

Times are int64 ns on the host monotonic clock in the arrays that come from records, and
float seconds in the fitted models (the message says which).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import optimize, signal

from ultrasound.validate import finite_array, positive
from ultrasound.errors import DataError, ParameterError, ShapeError

__all__ = ["RigState", "ClockFit", "fit_clock", "LatencyEstimate", "estimate_latency", "se2_interpolate",
           "Track", "Timebase", "OutOfSpanError", "GapError", "MissingStreamError",
           "TRACK_KINDS"]

#: Interpolation kinds of :class:`Track` and the payload columns they need.
TRACK_KINDS = {"se2": 3, "linear": None, "angle": 1}


class OutOfSpanError(DataError):
    """A query time lies outside a stream's recorded span (no extrapolation)."""


class GapError(DataError):
    """A query time falls inside a gap of a stream longer than the allowed maximum."""


class MissingStreamError(DataError):
    """A stream the processing needs is absent from the recording."""


# ------------------------------------------------------------------------------ clock fit
@dataclass(frozen=True)
class ClockFit:
    """A device clock mapped onto the host clock: ``t_host = offset + (1 + drift) * t_device``.

    Attributes
    ----------
    offset : float
        Host time (s) at device time 0.
    drift : float
        Fractional rate error of the device clock (dimensionless; 1e-6 = 1 ppm).
    residual_std : float
        Robust (MAD) spread of ``t_host - model`` (s): the timestamp jitter.
    n_outliers : int
        Pairs more than 5 robust sigmas above the line (late deliveries).
    method : str
        ``"lower"`` or ``"robust"``.
    """

    offset: float
    drift: float
    residual_std: float
    n_outliers: int
    method: str

    def to_host(self, t_device):
        """Host time (s) of device time(s) ``t_device`` (s)."""
        return self.offset + (1.0 + self.drift) * np.asarray(t_device, float)

    def to_host_ns(self, t_device) -> np.ndarray:
        """Host time (int64 ns) of device time(s) ``t_device`` (s)."""
        return np.round(self.to_host(t_device) * 1e9).astype(np.int64)


def fit_clock(t_device, t_host_ns, *, method: str = "lower") -> ClockFit:
    """Fit offset and drift of a device clock against the host monotonic clock.

    Parameters
    ----------
    t_device : array_like (n,)
        Device timestamps, s (monotonic, finite).
    t_host_ns : array_like (n,)
        Host arrival timestamps of the same samples, ns.
    method : {"lower", "robust"}
        ``"lower"``: the line below every pair that minimises the summed gap (the zero-delay
        clock map; robust to late deliveries, as transport delay is never negative).
        ``"robust"``: soft-L1 least squares through the pairs (the mean-delay clock map).

    Returns
    -------
    ClockFit

    Raises
    ------
    ShapeError
        Arrays of different length or fewer than 3 pairs.
    DataError
        NaN/inf, or a device clock that does not advance.

    Example
    -------
    >>> td = np.arange(100) * 0.01
    >>> th = np.round((5.0 + td * (1 + 20e-6) + 0.002) * 1e9).astype(np.int64)
    >>> f = fit_clock(td, th)
    >>> round(f.offset, 6), round(f.drift * 1e6, 3)
    (5.002, 20.0)
    """
    if method not in ("lower", "robust"):
        raise ParameterError(f"method = {method!r} must be one of 'lower', 'robust'")
    td = finite_array("t_device", t_device, dtype=np.float64).ravel()
    th_ns = np.asarray(t_host_ns)
    if th_ns.dtype.kind not in "iuf":
        raise DataError(f"t_host_ns must be numeric (ns), got dtype {th_ns.dtype}")
    th_ns = th_ns.ravel()
    if td.size != th_ns.size:
        raise ShapeError(f"t_device has {td.size} samples but t_host_ns has {th_ns.size}; they must match")
    if td.size < 3:
        raise ShapeError(f"fit_clock needs >= 3 (device, host) pairs, got {td.size}")
    span = float(td.max() - td.min())
    if not span > 0:
        raise DataError(f"t_device spans {span} s: the device clock does not advance, cannot fit drift")
    # work relative to the first pair for conditioning (ns are large integers)
    h0 = int(th_ns[0])
    d0 = float(td[0])
    x = td - d0
    y = (th_ns - h0).astype(np.float64) * 1e-9
    if method == "lower":
        # minimise sum(y - a - b x) subject to y - a - b x >= 0: minimise -(n a + b sum x)
        res = optimize.linprog(c=[-x.size, -x.sum()], A_ub=np.column_stack([np.ones_like(x), x]), b_ub=y,
                               bounds=[(None, None), (None, None)], method="highs")
        if not res.success:
            raise DataError(f"lower-envelope clock fit failed: {res.message}")
        a, b = res.x
    else:
        b0, a0 = np.polyfit(x, y, 1)
        r0 = y - (a0 + b0 * x)
        scale = max(1.4826 * float(np.median(np.abs(r0 - np.median(r0)))), 1e-9)
        sol = optimize.least_squares(lambda p: y - p[0] - p[1] * x, [a0, b0], loss="soft_l1", f_scale=scale)
        a, b = sol.x
    r = y - (a + b * x)
    med = float(np.median(r))
    sigma = 1.4826 * float(np.median(np.abs(r - med)))
    n_out = int(np.count_nonzero(r - med > 5.0 * max(sigma, 1e-9)))
    drift = float(b) - 1.0
    offset = h0 * 1e-9 + float(a) - (1.0 + drift) * d0
    return ClockFit(offset=offset, drift=drift, residual_std=sigma, n_outliers=n_out, method=method)


# ------------------------------------------------------------------------------ latency
@dataclass(frozen=True)
class LatencyEstimate:
    """Result of :func:`estimate_latency`.

    Attributes
    ----------
    lag : float
        Latency of stream b relative to stream a, s: b's time stamps are ``lag`` late, so
        ``b(t + lag) ~ a(t)``; subtract ``lag`` from b's times to align it.
    correlation : float
        Normalised correlation at the lag (1 = identical shapes).
    resolution : float
        Grid step used, s.
    overlap : float
        Length of the common span used, s.
    """

    lag: float
    correlation: float
    resolution: float
    overlap: float


def _ncc(a, b):
    a = a - a.mean()
    b = b - b.mean()
    den = math.sqrt(float(a @ a) * float(b @ b))
    return float(a @ b) / den if den > 0 else 0.0


def estimate_latency(t_a, x_a, t_b, x_b, *, max_lag: float = 0.5, resolution: float = 1e-3,
                     min_swing_a: float = 0.0, min_swing_b: float = 0.0) -> LatencyEstimate:
    """Fixed latency between two streams observing one shared motion, by cross-correlation.

    Both signals are linearly resampled on a uniform grid (``resolution``) over their common
    span, cropped by ``max_lag`` on both sides, normalised, and correlated for every lag in
    ``[-max_lag, max_lag]``; the peak is refined by a parabola through its neighbours and then
    by a bounded scalar maximisation of the normalised correlation with b interpolated at
    continuous lags (sub-sample accuracy).

    Parameters
    ----------
    t_a, x_a : array_like (n_a,)
        Reference stream: times (s, increasing) and 1-D motion signal.
    t_b, x_b : array_like (n_b,)
        Delayed stream, same motion in any units (scale and mean do not matter; the sign does).
    max_lag : float
        Largest latency searched, s (> 0).
    resolution : float
        Grid step, s (> 0, <= max_lag).
    min_swing_a, min_swing_b : float
        Minimum peak-to-peak of each signal in its units; a flatter signal cannot fix a lag.

    Returns
    -------
    LatencyEstimate

    Raises
    ------
    ShapeError, DataError
        Bad arrays, a too-short overlap (< 4 max_lag), a swing below the minimum, or no
        correlation peak inside the window.

    Example
    -------
    >>> t = np.arange(0, 20, 0.01)
    >>> est = estimate_latency(t, np.sin(t), t + 0.0372, np.sin(t), max_lag=0.2)
    >>> round(est.lag, 4)
    0.0372
    """
    max_lag = positive("max_lag", max_lag, "s")
    resolution = positive("resolution", resolution, "s")
    if resolution > max_lag:
        raise ParameterError(f"resolution = {resolution} s must be <= max_lag = {max_lag} s")
    arrs = []
    for nt, nx, tt, xx in (("t_a", "x_a", t_a, x_a), ("t_b", "x_b", t_b, x_b)):
        tt = finite_array(nt, tt, dtype=np.float64).ravel()
        xx = finite_array(nx, xx, dtype=np.float64).ravel()
        if tt.size != xx.size or tt.size < 4:
            raise ShapeError(f"{nt} ({tt.size}) and {nx} ({xx.size}) must have the same length >= 4")
        if np.any(np.diff(tt) <= 0):
            raise DataError(f"{nt} must be strictly increasing")
        arrs.append((tt, xx))
    (ta, xa), (tb, xb) = arrs
    for name, xx, lim in (("x_a", xa, min_swing_a), ("x_b", xb, min_swing_b)):
        swing = float(xx.max() - xx.min())
        if swing <= 0 or swing < lim:
            raise DataError(f"{name} swings {swing:g} peak-to-peak, below the minimum {lim:g}: "
                            "the shared motion is too small to fix a latency")
    lo = max(ta[0], tb[0] - max_lag) + max_lag
    hi = min(ta[-1], tb[-1] - max_lag) - max_lag
    overlap = hi - lo
    if not overlap >= 4 * max_lag:
        raise DataError(f"the streams overlap for {max(overlap, 0.0):.3g} s after cropping by max_lag = "
                        f"{max_lag} s; need >= {4 * max_lag:.3g} s of shared motion")
    m = int(math.floor(overlap / resolution)) + 1
    grid = lo + np.arange(m) * resolution
    ga = np.interp(grid, ta, xa)
    ga = ga - ga.mean()
    sa = ga.std()
    if not sa > 0:
        raise DataError("x_a is constant over the common span")
    ga /= sa
    n_lag = int(math.floor(max_lag / resolution))
    ext = lo + (np.arange(m + 2 * n_lag) - n_lag) * resolution
    gb = np.interp(ext, tb, xb)
    # correlation of ga with gb shifted by k samples, k in [-n_lag, n_lag]
    num = signal.correlate(gb, ga, mode="valid")                # len = 2 n_lag + 1
    c1 = np.concatenate([[0.0], np.cumsum(gb)])
    c2 = np.concatenate([[0.0], np.cumsum(gb * gb)])
    s1 = c1[m:m + num.size] - c1[:num.size]
    s2 = c2[m:m + num.size] - c2[:num.size]
    var = np.maximum(s2 - s1 * s1 / m, 1e-300)
    ncc = num / np.sqrt(var * m)                                # ga has unit variance, zero mean
    k = int(np.argmax(ncc))
    if k == 0 or k == ncc.size - 1:
        raise DataError(f"the correlation peak lies on the edge of the +-{max_lag} s window: "
                        "the latency is larger than max_lag or the signals do not share a motion")
    y0, y1, y2 = ncc[k - 1], ncc[k], ncc[k + 1]
    den = y0 - 2 * y1 + y2
    frac = 0.5 * (y0 - y2) / den if den < 0 else 0.0
    lag0 = (k - n_lag + frac) * resolution

    def neg(lag):
        return -_ncc(ga, np.interp(grid + lag, tb, xb))

    sol = optimize.minimize_scalar(neg, bounds=(lag0 - resolution, lag0 + resolution), method="bounded",
                                   options={"xatol": resolution * 1e-3})
    lag = float(sol.x) if -sol.fun >= -neg(lag0) else float(lag0)
    return LatencyEstimate(lag=lag, correlation=-neg(lag), resolution=resolution, overlap=float(overlap))


# ------------------------------------------------------------------------------ SE(2)
def _se2_log(dx, dy, dth):
    """se(2) twist (vx, vy, w) of the relative motion (dx, dy, dth) expressed in the start frame."""
    small = np.abs(dth) < 1e-9
    th = np.where(small, 1.0, dth)
    a = np.where(small, 1.0 - dth ** 2 / 6.0, np.sin(th) / th)
    b = np.where(small, dth / 2.0, (1.0 - np.cos(th)) / th)
    det = a * a + b * b
    vx = (a * dx + b * dy) / det
    vy = (-b * dx + a * dy) / det
    return vx, vy, dth


def _se2_exp(vx, vy, w):
    small = np.abs(w) < 1e-9
    ws = np.where(small, 1.0, w)
    a = np.where(small, 1.0 - w ** 2 / 6.0, np.sin(ws) / ws)
    b = np.where(small, w / 2.0, (1.0 - np.cos(ws)) / ws)
    return a * vx - b * vy, b * vx + a * vy, w


def se2_interpolate(p0, p1, alpha):
    """Geodesic interpolation on SE(2) between poses ``p0`` and ``p1`` (..., 3).

    ``alpha`` in [0, 1] (broadcast); theta is taken as given (unwrap first), so
    ``alpha = 1`` returns ``p1`` exactly and the path is a constant-curvature arc.

    Example
    -------
    >>> p = se2_interpolate(np.array([0.0, 0, 0]), np.array([1.0, 1.0, np.pi / 2]), 0.5)
    >>> [round(float(v), 4) for v in p]     # half way round the quarter circle of radius 1
    [0.7071, 0.2929, 0.7854]
    """
    p0 = np.asarray(p0, float)
    p1 = np.asarray(p1, float)
    alpha = np.asarray(alpha, float)
    c, s = np.cos(p0[..., 2]), np.sin(p0[..., 2])
    gx, gy = p1[..., 0] - p0[..., 0], p1[..., 1] - p0[..., 1]
    dx, dy = c * gx + s * gy, -s * gx + c * gy             # relative motion in p0's frame
    vx, vy, w = _se2_log(dx, dy, p1[..., 2] - p0[..., 2])
    ex, ey, ew = _se2_exp(alpha * vx, alpha * vy, alpha * w)
    return np.stack([p0[..., 0] + c * ex - s * ey, p0[..., 1] + s * ex + c * ey, p0[..., 2] + ew], axis=-1)


# ------------------------------------------------------------------------------ tracks
@dataclass
class Track:
    """One stream on the host time line, interpolated at query times.

    Parameters
    ----------
    name : str
        Stream name (used in every error message).
    t_ns : array_like of int (n,)
        Host monotonic times, ns (already corrected: see :meth:`shifted`, :meth:`from_device_clock`).
    values : array_like (n,) or (n, k)
        ``"se2"``: (n, 3) poses x, y (m), theta (rad); ``"angle"``: (n,) rad; ``"linear"``: (n,)
        or (n, k).
    kind : {"se2", "linear", "angle"}
    max_gap : float
        Longest interval between two samples that may be interpolated across, s.
    variance : array_like, optional
        Per-sample variance (n,) / (n, k), or (n, 3, 3) covariances for ``"se2"``;
        interpolated linearly (the larger neighbour's share grows with alpha).
    gaps : array_like (m, 2), optional
        Recorded gaps (``t_start_ns``, ``t_end_ns``), e.g. the run file's gap table: a query
        strictly inside one is refused whatever ``max_gap`` says.

    Example
    -------
    >>> tr = Track("winch_depth", np.array([0, 10**9, 2 * 10**9]), np.array([0.0, 0.1, 0.3]),
    ...            kind="linear", max_gap=2.0)
    >>> float(tr.at(1_500_000_000))
    0.2
    """

    name: str
    t_ns: np.ndarray
    values: np.ndarray
    kind: str = "linear"
    max_gap: float = 1.0
    variance: np.ndarray | None = None
    gaps: np.ndarray | None = None
    _unwrapped: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        if self.kind not in TRACK_KINDS:
            raise ParameterError(f"kind = {self.kind!r} for stream {self.name!r} must be one of "
                                 f"{', '.join(TRACK_KINDS)}")
        self.max_gap = positive(f"max_gap of stream {self.name!r}", self.max_gap, "s")
        t = np.asarray(self.t_ns)
        if t.dtype.kind not in "iu":
            if t.dtype.kind == "f" and np.all(np.isfinite(t)):
                t = np.round(t).astype(np.int64)
            else:
                raise DataError(f"t_ns of stream {self.name!r} must be integer ns, got dtype {t.dtype}")
        t = t.astype(np.int64).ravel()
        v = finite_array(f"values of stream {self.name!r}", self.values, dtype=np.float64)
        if v.shape[:1] != t.shape:
            raise ShapeError(f"stream {self.name!r}: values have shape {v.shape}, expected ({t.size}, ...) "
                             "to match t_ns")
        if self.kind == "se2" and (v.ndim != 2 or v.shape[1] != 3):
            raise ShapeError(f"stream {self.name!r}: se2 values must be (n, 3) (x, y, theta), got {v.shape}")
        if self.kind == "angle" and v.ndim != 1:
            raise ShapeError(f"stream {self.name!r}: angle values must be (n,), got {v.shape}")
        if t.size < 2:
            raise ShapeError(f"stream {self.name!r} has {t.size} sample(s); interpolation needs >= 2")
        if np.any(np.diff(t) <= 0):
            bad = int(np.argmax(np.diff(t) <= 0))
            raise DataError(f"stream {self.name!r}: t_ns must be strictly increasing, sample {bad + 1} "
                            f"({t[bad + 1]} ns) is not after sample {bad} ({t[bad]} ns)")
        self.t_ns = t
        self.values = v
        if self.variance is not None:
            var = finite_array(f"variance of stream {self.name!r}", self.variance, dtype=np.float64)
            if var.shape[:1] != t.shape:
                raise ShapeError(f"stream {self.name!r}: variance has shape {var.shape}, expected ({t.size}, ...)")
            self.variance = var
        g = np.zeros((0, 2), np.int64) if self.gaps is None else np.asarray(self.gaps)
        if g.size == 0:
            g = np.zeros((0, 2), np.int64)
        if g.ndim != 2 or g.shape[1] != 2 or g.dtype.kind not in "iu":
            raise ShapeError(f"gaps of stream {self.name!r} must be (m, 2) integer ns (start, end), got "
                             f"{g.shape} {g.dtype}")
        self.gaps = g.astype(np.int64)
        u = v.copy()
        if self.kind == "se2":
            u[:, 2] = np.unwrap(v[:, 2])
        elif self.kind == "angle":
            u = np.unwrap(v)
        self._unwrapped = u

    # -- construction helpers
    @classmethod
    def from_records(cls, records, kind="linear", *, columns=None, variance_columns=None, max_gap=1.0,
                     latency=0.0, clock=None):
        """Build a track from :class:`acquisition.records.Record`-like objects of one stream.

        ``columns`` selects payload columns (e.g. ``slice(0, 3)`` for a pose, ``0`` for the
        roller depth); ``variance_columns`` the variance columns (for ``"se2"`` nine columns,
        a row-major 3 x 3 covariance, e.g. ``slice(3, 12)`` of a ``wheel_odometry`` record);
        ``latency`` (s) is subtracted from the host times; with ``clock`` (a
        :class:`ClockFit`) the device times are mapped to the host clock instead.
        """
        recs = list(records)
        if not recs:
            raise MissingStreamError("no records given: the stream is empty")
        names = {r.stream for r in recs}
        if len(names) != 1:
            raise DataError(f"records of several streams given ({', '.join(sorted(names))}); pass one stream")
        name = names.pop()
        pay = np.stack([np.asarray(r.payload, float).ravel() for r in recs])
        if clock is not None:
            if any(r.t_device is None for r in recs):
                raise DataError(f"stream {name!r}: a clock fit was given but some records have no device time")
            t = clock.to_host_ns([r.t_device for r in recs])
        else:
            t = np.array([r.t_host_ns for r in recs], np.int64)
        vals = pay if columns is None else pay[:, columns]
        var = cls._variance_cols(name, pay, kind, variance_columns)
        return cls(name, t - int(round(latency * 1e9)), vals, kind=kind, max_gap=max_gap, variance=var)

    @staticmethod
    def _variance_cols(name, pay, kind, variance_columns):
        if variance_columns is None:
            return None
        var = pay[:, variance_columns]
        if kind == "se2":
            if var.ndim != 2 or var.shape[1] != 9:
                raise ShapeError(f"stream {name!r}: an se2 covariance needs 9 columns (row-major 3 x 3), "
                                 f"variance_columns selected {var.shape[1:] or 1}")
            var = var.reshape(-1, 3, 3)
        return var

    @classmethod
    def from_view(cls, view, kind="linear", *, columns=None, variance_columns=None, max_gap=1.0, latency=0.0,
                  clock=None):
        """Build a track from a run file's stream (:class:`acquisition.runfile.StreamView`, or any
        object with ``name`` and ``read(key)`` for ``"data"``, ``"t_host_ns"``, ``"t_device"``,
        ``"gaps"``); the recorded gaps are refused on query. Arguments as :meth:`from_records`.
        """
        name = view.name
        if len(view) == 0:
            raise MissingStreamError(f"stream {name!r} is empty in the recording")
        data = np.asarray(view.read("data"), float)
        pay = data.reshape(data.shape[0], -1)
        if clock is not None:
            td = np.asarray(view.read("t_device"), float)
            if not np.all(np.isfinite(td)):
                raise DataError(f"stream {name!r}: a clock fit was given but some records have no device time")
            t = clock.to_host_ns(td)
        else:
            t = np.asarray(view.read("t_host_ns"), np.int64)
        shift = int(round(latency * 1e9))
        gt = view.read("gaps")
        gaps = np.column_stack([gt["t_start_ns"], gt["t_end_ns"]]).astype(np.int64) - shift if len(gt) else None
        vals = pay if columns is None else pay[:, columns]
        var = cls._variance_cols(name, pay, kind, variance_columns)
        return cls(name, t - shift, vals, kind=kind, max_gap=max_gap, gaps=gaps, variance=var)

    def shifted(self, latency: float) -> "Track":
        """A copy with ``latency`` s subtracted from the time stamps (undoing a fixed delay)."""
        d = int(round(float(latency) * 1e9))
        return Track(self.name, self.t_ns - d, self.values, kind=self.kind, max_gap=self.max_gap,
                     variance=self.variance, gaps=self.gaps - d)

    @property
    def span_ns(self) -> tuple[int, int]:
        """First and last host time, ns."""
        return int(self.t_ns[0]), int(self.t_ns[-1])

    # -- queries
    def _locate(self, tq):
        tq = np.asarray(tq)
        if tq.dtype.kind not in "iuf":
            raise DataError(f"query times for stream {self.name!r} must be numeric ns, got dtype {tq.dtype}")
        if tq.dtype.kind == "f":
            if not np.all(np.isfinite(tq)):
                raise DataError(f"query times for stream {self.name!r} hold NaN or inf")
            tq = np.round(tq).astype(np.int64)
        tq = tq.astype(np.int64)
        t0, t1 = self.span_ns
        out = (tq < t0) | (tq > t1)
        if np.any(out):
            bad = int(tq[out].flat[0])
            raise OutOfSpanError(f"query time {bad} ns is outside stream {self.name!r}'s span "
                                 f"[{t0}, {t1}] ns ({np.count_nonzero(out)} of {tq.size} queries); "
                                 "positions are never extrapolated")
        i = np.clip(np.searchsorted(self.t_ns, tq, side="right") - 1, 0, self.t_ns.size - 2)
        gap = (self.t_ns[i + 1] - self.t_ns[i]) * 1e-9
        exact = (tq == self.t_ns[i]) | (tq == self.t_ns[i + 1])
        bad = (gap > self.max_gap) & ~exact
        if np.any(bad):
            j = int(np.flatnonzero(bad.ravel())[0])
            raise GapError(f"query time {int(tq.ravel()[j])} ns falls in a {gap.ravel()[j]:.3f} s gap of "
                           f"stream {self.name!r} (from {int(self.t_ns[i.ravel()[j]])} ns), longer than "
                           f"max_gap = {self.max_gap} s ({np.count_nonzero(bad)} of {tq.size} queries)")
        if self.gaps.shape[0]:
            inside = (tq[..., None] > self.gaps[:, 0]) & (tq[..., None] < self.gaps[:, 1])
            if np.any(inside):
                j = int(np.flatnonzero(inside.any(axis=-1).ravel())[0])
                gs, ge = self.gaps[int(np.argmax(inside.reshape(-1, self.gaps.shape[0])[j]))]
                raise GapError(f"query time {int(tq.ravel()[j])} ns falls in the recorded gap "
                               f"[{gs}, {ge}] ns of stream {self.name!r} "
                               f"({np.count_nonzero(inside.any(axis=-1))} of {tq.size} queries)")
        alpha = (tq - self.t_ns[i]) / (self.t_ns[i + 1] - self.t_ns[i]).astype(np.float64)
        return i, alpha

    def at(self, t_ns):
        """Value(s) at host time(s) ``t_ns`` (ns); angles come back unwrapped.

        Returns shape ``t_ns.shape + value_shape``.
        """
        i, a = self._locate(t_ns)
        u = self._unwrapped
        if self.kind == "se2":
            return se2_interpolate(u[i], u[i + 1], a)
        a = a.reshape(a.shape + (1,) * (u.ndim - 1))
        return (1.0 - a) * u[i] + a * u[i + 1]

    def variance_at(self, t_ns):
        """Interpolated variance / covariance at ``t_ns`` (requires ``variance``)."""
        if self.variance is None:
            raise DataError(f"stream {self.name!r} carries no variance")
        i, a = self._locate(t_ns)
        a = a.reshape(a.shape + (1,) * (self.variance.ndim - 1))
        return (1.0 - a) * self.variance[i] + a * self.variance[i + 1]


@dataclass(frozen=True)
class RigState:
    """Pose chain inputs at query times, ready for :meth:`fusion.frames.FrameChain.to_world_cov`.

    Attributes
    ----------
    t_ns : ndarray (...)
    pose : ndarray (..., 3)
        Base x, y (m), theta (rad, unwrapped).
    pose_cov : ndarray (..., 3, 3)
    depth, depth_var : ndarray (...)
        Paid-out length (m, positive down) and its variance (m^2).
    angle, angle_var : ndarray (...)
        Rotation-unit angle (rad, unwrapped) and its variance (rad^2).
    """

    t_ns: np.ndarray
    pose: np.ndarray
    pose_cov: np.ndarray
    depth: np.ndarray
    depth_var: np.ndarray
    angle: np.ndarray
    angle_var: np.ndarray


class Timebase:
    """The aligned pose streams of one run, by name.

    Example
    -------
    >>> tb = Timebase([Track("winch_depth", np.array([0, 10**9]), np.array([0.0, 1.0]))])
    >>> float(tb.at("winch_depth", 250_000_000))
    0.25
    >>> tb.at("sensor_yaw", 0)
    Traceback (most recent call last):
    ...
    fusion.timebase.MissingStreamError: stream 'sensor_yaw' is missing from the recording (present: winch_depth)
    """

    def __init__(self, tracks=()):
        self.tracks: dict[str, Track] = {}
        for tr in tracks:
            self.add(tr)

    def add(self, track: Track) -> None:
        if track.name in self.tracks:
            raise DataError(f"stream {track.name!r} added twice")
        self.tracks[track.name] = track

    def require(self, *names: str) -> None:
        """Raise :class:`MissingStreamError` naming every absent stream."""
        missing = [n for n in names if n not in self.tracks]
        if missing:
            raise MissingStreamError(f"stream{'s' if len(missing) > 1 else ''} "
                                     f"{', '.join(repr(m) for m in missing)} "
                                     f"{'are' if len(missing) > 1 else 'is'} missing from the recording "
                                     f"(present: {', '.join(sorted(self.tracks)) or 'none'})")

    def __getitem__(self, name: str) -> Track:
        self.require(name)
        return self.tracks[name]

    def __contains__(self, name: str) -> bool:
        return name in self.tracks

    def at(self, name: str, t_ns):
        """Interpolated value of stream ``name`` at host time(s) ``t_ns``."""
        return self[name].at(t_ns)

    def rig_state(self, t_ns, *, pose: str = "base_pose", depth: str = "depth", angle: str = "sensor_yaw",
                  depth_std: float | None = None, angle_std: float | None = None) -> RigState:
        """Base pose, depth and rotation angle with their (co)variances at host time(s) ``t_ns``.

        The pose track must carry (n, 3, 3) covariances (e.g. :meth:`fusion.estimation.PoseEstimate.track`).
        Depth and angle variances come from their tracks, or from ``depth_std`` (m) / ``angle_std``
        (rad) for tracks without one; neither given for a track without variance is an error
        (no silent zero uncertainty).

        Example
        -------
        >>> t = np.array([0, 10**9])
        >>> tb = Timebase([Track("base_pose", t, np.zeros((2, 3)), kind="se2", variance=np.zeros((2, 3, 3))),
        ...                Track("depth", t, np.array([1.0, 2.0]), variance=np.full(2, 1e-6)),
        ...                Track("sensor_yaw", t, np.zeros(2), kind="angle")])
        >>> st = tb.rig_state(500_000_000, angle_std=1e-3)
        >>> float(st.depth), float(st.angle_var)
        (1.5, 1e-06)
        """
        self.require(pose, depth, angle)
        tp, td, ta = self.tracks[pose], self.tracks[depth], self.tracks[angle]
        if tp.kind != "se2" or tp.variance is None or tp.variance.shape[1:] != (3, 3):
            raise DataError(f"stream {pose!r} must be an se2 track with (n, 3, 3) covariances for rig_state")
        out = {}
        for key, tr, std, unit in (("depth", td, depth_std, "m"), ("angle", ta, angle_std, "rad")):
            val = tr.at(t_ns)
            if val.ndim != np.ndim(t_ns):
                raise ShapeError(f"stream {tr.name!r} must be scalar per sample for rig_state, got {tr.values.shape}")
            if tr.variance is not None:
                var = tr.variance_at(t_ns)
            elif std is not None:
                var = np.full(val.shape, positive(f"{key}_std", std, unit) ** 2)
            else:
                raise DataError(f"stream {tr.name!r} carries no variance: give {key}_std ({unit})")
            out[key], out[key + "_var"] = val, var
        tq = np.asarray(t_ns)
        return RigState(t_ns=tq, pose=tp.at(tq), pose_cov=tp.variance_at(tq), **out)

    def common_span_ns(self, *names: str) -> tuple[int, int]:
        """The host-time interval covered by every named stream (all streams if none named)."""
        names = names or tuple(self.tracks)
        self.require(*names)
        lo = max(self.tracks[n].span_ns[0] for n in names)
        hi = min(self.tracks[n].span_ns[1] for n in names)
        if hi < lo:
            raise OutOfSpanError(f"streams {', '.join(names)} do not overlap in time")
        return lo, hi
