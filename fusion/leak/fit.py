"""Outlet localisation: the robust sink-model fit with its ellipsoids and the "no outlet" test.

:func:`fit_sink` (0..3 outlets sharing one background; start point :func:`flow_line_intersection`;
solver settings :class:`FitOptions`), its result :class:`SinkFit` with one :class:`Outlet` per
sink, and :func:`ellipse_2d` (the outline of a 2-D marginal of a covariance). How many outlets
the data support is :mod:`fusion.leak.count`. See :mod:`fusion.leak` for the method.

(Over 600 lines: the sink problem, its two solvers, the start search and the result belong to
one fit; the count, which only calls it, lives in ``count.py``.)
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy import optimize, stats

from ultrasound.validate import finite_array, in_range, points, positive
from ultrasound.errors import GeometryError, ParameterError, ShapeError

from .model import LeakData, SharedErrors, _model_k

__all__ = ["flow_line_intersection", "FitOptions", "Outlet", "SinkFit", "fit_sink", "MAX_OUTLETS", "ellipse_2d"]

def flow_line_intersection(data: LeakData, *, wall=None):
    """Weighted least-squares intersection of the flow lines, m.

    Each row defines the line through its position along its direction (the beam for
    an along-beam component, the eigen-direction for a vector component) with weight
    ``value**2 / variance`` (its squared signal-to-noise ratio): into a sink the strong
    components are those whose beams point at the outlet. Solves
    ``[sum w (I - d d^T)] x = sum w (I - d d^T) p``; with ``wall = (point, normal)``
    the point is constrained to that plane.

    Returns
    -------
    point : (3,) ndarray
    condition : float
        Ratio of the largest to the smallest eigenvalue of the normal matrix.

    Raises
    ------
    GeometryError
        If the lines are (nearly) parallel, so they do not define a point.
    """
    w = data.values**2 / data.variances
    if not np.any(w > 0):
        raise GeometryError("all components are zero: the flow lines carry no weight")
    d = data.directions
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A = np.einsum("i,ijk->jk", w, P)
    b = np.einsum("i,ijk,ik->j", w, P, data.positions)
    if wall is not None:
        o, _, T = _wall_frame(wall)
        A2 = T.T @ A @ T
        b2 = T.T @ (b - A @ o)
        ev = np.linalg.eigvalsh(A2)
        cond = float(ev[-1] / max(ev[0], 1e-300))
        if cond > 1e8:
            raise GeometryError(f"the flow lines are parallel in the wall plane (condition {cond:.3g} > 1e8)")
        return o + T @ np.linalg.solve(A2, b2), cond
    ev = np.linalg.eigvalsh(A)
    cond = float(ev[-1] / max(ev[0], 1e-300))
    if cond > 1e8:
        raise GeometryError(f"the flow lines are (nearly) parallel (condition {cond:.3g} > 1e8); "
                            "measure from more bearings")
    return np.linalg.solve(A, b), cond


def _wall_frame(wall):
    try:
        o, nrm = wall
    except (TypeError, ValueError):
        raise ParameterError("wall must be (point (3,), normal (3,)), m") from None
    o = points("wall point", o).reshape(3)
    nrm = points("wall normal", nrm).reshape(3)
    ln = float(np.linalg.norm(nrm))
    if ln < 1e-12:
        raise GeometryError("wall normal has zero length")
    nrm = nrm / ln
    a = np.eye(3)[int(np.argmin(np.abs(nrm)))]
    t1 = np.cross(nrm, a)
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(nrm, t1)
    return o, nrm, np.stack([t1, t2], axis=1)


#: The most outlets one fit holds (:func:`fit_sink`'s ``n_outlets``, :func:`count_outlets`'s ``max_outlets``).
MAX_OUTLETS = 3
#: Least margin (m) of the default search box beyond the gates' box on every side: gates of
#: sensors 100 mm above a floor span only 70 mm in height, and half of that put the floor's
#: outlet on the box's boundary (then read as "outside the box").
SEARCH_PAD = 0.05


def _count(name, value, lo, hi):
    """``value`` as int, raising :class:`ParameterError` unless an integer in [lo, hi]."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
        raise ParameterError(f"{name} = {value!r} is outside the allowed range: an integer in [{lo}, {hi}]")
    return int(value)


@dataclass(frozen=True)
class FitOptions:
    """Solver settings of :func:`fit_sink` and :func:`count_outlets` (the defaults are the tested ones).

    Parameters
    ----------
    loss : {"soft_l1", "huber", "cauchy", "linear"}
        Robust loss on the whitened residuals.
    f_scale : float
        Where the loss turns robust, in standard deviations of a whitened residual.
    n_grid : int
        Points of the grid of start candidates along the search box's longest side, the other
        sides at the same spacing (0..200; 0: none, the first outlet then starts from the
        flow-line intersection alone; a second or third outlet needs the grid). The default
        41 spaces the tank's 1.16 m at 29 mm: a sink's field falls off over about its height
        above the gates, and a coarser grid (7 per axis, 190 mm) left the start of a
        one-outlet fit in the basin of a wrong minimum 140 mm from the outlet.
    max_passes : int
        Re-evaluations of the effective-variance whitening at the current fit (0..100).
    n_starts : int
        Nonlinear fits run per model from the best distinct start candidates (the flow-line
        intersection and the grid points ranked by their linear chi2, at least one grid step
        apart), keeping the lowest robust cost (1..20). One start is enough when the gates
        surround the outlet; gates to one side of it (a survey that has not found it yet) leave
        local minima on the search box's boundary.
    model_error : float
        Relative uncertainty of the sink model itself, in [0, 1]: each row's variance gains
        ``(model_error * sink component)**2`` at the current fit (re-evaluated with the
        effective-variance whitening). 0 (default): the model is exact. The leak map uses
        :data:`fusion.pipeline.MODEL_ERROR` for what is left after the UVP chain's measurement
        model (``docs/leak_map.md``).
    solver : {"lm", "scipy"}
        The built-in Levenberg-Marquardt (IRLS weights, small normal equations) or
        ``scipy.optimize.least_squares`` (trf) on the same residuals, loss and bounds; they
        reach the same minimum, "lm" is 10-100x faster on a loaded machine (scipy's trust
        region takes an SVD of the tall Jacobian every step).

    Raises
    ------
    ParameterError
        An unknown loss or solver, ``f_scale <= 0``, or a count outside its range.
    """

    loss: str = "soft_l1"
    f_scale: float = 2.0
    n_grid: int = 41
    max_passes: int = 4
    solver: str = "lm"
    n_starts: int = 4
    model_error: float = 0.0

    def __post_init__(self):
        _robust_weight(np.zeros(1), self.loss)
        object.__setattr__(self, "f_scale", positive("f_scale", self.f_scale))
        _count("n_grid", self.n_grid, 0, 200)
        _count("max_passes", self.max_passes, 0, 100)
        _count("n_starts", self.n_starts, 1, 20)
        object.__setattr__(self, "model_error", in_range("model_error", self.model_error, 0.0, 1.0))
        if self.solver not in ("lm", "scipy"):
            raise ParameterError(f"solver = {self.solver!r}; choose 'lm' or 'scipy'")


class Outlet(NamedTuple):
    """One fitted outlet of a :class:`SinkFit` (world frame).

    position : (3,) m; cov : (3, 3) m**2 (its marginal covariance; rank 2 in a wall);
    q : flow rate, m**3/s (>= 0, into the outlet); q_std : m**3/s; z_q : q / q_std;
    p_wald : one-sided Wald p-value of q > 0;
    axes : (3,) 1-sigma semi-axes of the position ellipsoid, m, descending;
    axes_dirs : (3, 3) their unit directions as columns;
    at_bound : the position ended on the boundary of the search box (a bearing, not a location).
    """

    position: np.ndarray
    cov: np.ndarray
    q: float
    q_std: float
    z_q: float
    p_wald: float
    axes: np.ndarray
    axes_dirs: np.ndarray
    at_bound: bool

    def mahalanobis(self, point) -> float:
        """Mahalanobis distance of ``point`` (3,) m from the outlet (within the fitted subspace)."""
        return _mahalanobis(point, self.position, self.cov)


def _mahalanobis(point, centre, cov):
    d = points("point", point).reshape(3) - centre
    if not np.all(np.isfinite(d)):
        return math.nan                                             # no outlet (n_outlets = 0)
    return float(math.sqrt(max(d @ np.linalg.pinv(cov, rcond=1e-10, hermitian=True) @ d, 0.0)))


class SinkFit(NamedTuple):
    """Result of :func:`fit_sink`.

    The single-outlet fields (``outlet`` .. ``axes_dirs``, ``z_q``, ``p_wald``, ``init``,
    ``at_bound``) describe ``outlets[0]``, the strongest outlet; with ``n_outlets = 0`` they
    describe no outlet (``q = 0``, ``q_std = 0``, ``z_q = 0``, ``p_wald = 1``, NaN position,
    covariance and axes).

    detected : bool, the model's outlets are significant against the background-only model at
    ``level`` (``p_lr``) and at least one is significant by itself (``p_wald``) and localised
    (its 1-sigma major axis is shorter than the search box); otherwise "no outlet". Whether each
    of several outlets is real is :func:`count_outlets`'s question.
    outlet : (3,) m; q : m**3/s; background : (3,) m/s.
    outlet_cov : (3, 3) m**2; q_std : m**3/s; background_cov : (3, 3) (m/s)**2;
    covariance : full parameter covariance: per outlet (in ``outlets`` order) its position (3, or
    2 in-wall coordinates) and q, then the background (3).
    axes : (3,) 1-sigma semi-axes of the outlet ellipsoid, m, descending;
    axes_dirs : (3, 3) their unit directions as columns.
    z_q : Q / sigma_Q; deviance : 2 (cost0 - cost1) / s**2 against the background-only model
    (same whitening); p_wald : one-sided Wald p-value of outlets[0]; p_lr : likelihood-ratio
    p-value of the deviance (chi2, df = n_outlets (outlet dims + 1)); level : the test level.
    chi2 : whitened residual sum of squares; dof; scale : the sqrt(max(1, chi2 / dof)) applied;
    n_rows; n_outliers (|whitened residual| > 3); init : the start point, (3,) with one outlet,
    (n_outlets, 3) otherwise; init_method ("flow lines", "grid" or "given"; one per outlet joined
    by "+"; "none" without an outlet); model; success; message;
    at_bound : outlets[0] ended on the boundary of the search box (the sink the data want lies
    outside it: treat the position as a bearing, not a location).
    n_outlets : the number of outlets in the model.
    outlets : tuple of :class:`Outlet`, ordered by q descending.
    background_std : (3,) 1-sigma of the background current per world axis (x, y, z), m/s.
    background_constrained : (3,) bool, the data constrain that component: its posterior sigma
    is below half the prior's ``background_sigma`` (below 0.05 m/s without a prior; all False
    when no background is fitted). An unconstrained component is not a measurement of the
    current (its value is the prior's 0, or arbitrary without a prior): never report it.
    """

    detected: bool
    outlet: np.ndarray
    q: float
    background: np.ndarray
    outlet_cov: np.ndarray
    q_std: float
    background_cov: np.ndarray
    covariance: np.ndarray
    axes: np.ndarray
    axes_dirs: np.ndarray
    z_q: float
    deviance: float
    p_wald: float
    p_lr: float
    level: float
    chi2: float
    dof: int
    scale: float
    n_rows: int
    n_outliers: int
    init: np.ndarray
    init_method: str
    model: str
    success: bool
    message: str
    at_bound: bool = False
    n_outlets: int = 1
    outlets: tuple = ()
    background_std: np.ndarray = None
    background_constrained: np.ndarray = None

    def mahalanobis(self, point) -> float:
        """Mahalanobis distance of ``point`` (3,) m from the outlet (within the fitted subspace);
        NaN without an outlet."""
        return _mahalanobis(point, self.outlet, self.outlet_cov)


class _Problem:
    """Model, Jacobian and whitening of the sink fit for fixed data and ``n_out`` outlets.

    Parameters: per outlet its position (3, or 2 in-wall coordinates) and q, then the
    background (3 or none), then the ``m`` standardised sources ``z`` of the shared position
    errors, each with a unit Gaussian prior (``m`` extra residual rows): row ``i`` is displaced
    by ``sum_c L_ic z_{col_ic}``. Without ``shared`` these are 3 per pose group: the group's
    gates are displaced by ``A_g z_g`` with ``A_g A_g^T`` the group's mean position covariance.
    What a gate's covariance holds beyond its shared part (and all of an independent gate's)
    enters its variance through the model gradient (effective variance); the outlets share the
    background and the position errors.
    """

    model_error = 0.0          # relative uncertainty of the sinks' share of a row (FitOptions.model_error)

    def __init__(self, data, k, wall, background, r_core, background_sigma=None, shared=None):
        self.d = data
        self.k = k
        self.bg = background
        # weak zero-mean prior on U (3 rows): only the components no beam sees feel it
        self.u_prior = 0.0 if (not background or background_sigma is None) else 1.0 / background_sigma
        self.n_prior = 3 if self.u_prior > 0 else 0
        self.r_core = r_core
        if wall is not None:
            self.o, self.nrm, self.T = _wall_frame(wall)
        else:
            self.o, self.nrm, self.T = np.zeros(3), None, np.eye(3)
        self.n_pos = self.T.shape[1]
        n = data.n
        if shared is None:
            labels = np.unique(data.group[data.group >= 0])
            excess = data.position_cov.copy()
            kk = 3 if labels.size else 0
            cols = np.tile(np.arange(kk), (n, 1))
            load = np.zeros((n, 3, kk))
            for j, g in enumerate(labels):
                i = np.flatnonzero(data.group == g)
                sg = data.position_cov[i].mean(axis=0)
                cols[i] = 3 * j + np.arange(3)
                load[i] = self._sqrt_cov(sg)
                excess[i] = data.position_cov[i] - sg
            self.n_lat = 3 * labels.size
        else:
            cols, load, self.n_lat = shared.columns, shared.loadings, int(shared.n_sources)
            excess = data.position_cov - np.einsum("nik,njk->nij", load, load)
            lam, u = np.linalg.eigh(0.5 * (excess + np.swapaxes(excess, 1, 2)))
            excess = np.einsum("nij,nj,nkj->nik", u, np.maximum(lam, 0.0), u)   # rounding: PSD
        self.cols, self.load = cols, load
        self.excess_sqrt = self._sqrt_cov(0.5 * (excess + np.swapaxes(excess, 1, 2)))
        self.excess_r = np.sqrt(np.maximum(np.trace(excess, axis1=1, axis2=2), 0.0))
        self._layout(1)

    def _layout(self, n_out):
        self.n_out = int(n_out)
        s = self.n_pos + 1
        self.i_u = self.n_out * s                              # first background column
        self.n_main = self.i_u + (3 if self.bg else 0)
        self.n_par = self.n_main + self.n_lat
        self.pos_idx = [np.arange(j * s, j * s + self.n_pos) for j in range(self.n_out)]
        self.q_idx = np.array([j * s + self.n_pos for j in range(self.n_out)], dtype=np.int64)
        self.w = 1.0 / np.sqrt(self.d.variances)

    def with_outlets(self, n_out):
        """The same data and errors with ``n_out`` outlets (plain whitening)."""
        p = copy.copy(self)
        p._layout(n_out)
        return p

    @staticmethod
    def _sqrt_cov(c):
        lam, u = np.linalg.eigh(c)
        return u * np.sqrt(np.maximum(lam, 0.0))[..., None, :]      # A with A A^T = c

    def unpack(self, th):
        """Outlet positions (n_out, 3) m, q (n_out,), U (3,), z."""
        xs = np.array([self.o + self.T @ th[i] for i in self.pos_idx]).reshape(self.n_out, 3)
        qs = th[self.q_idx]
        u = th[self.i_u: self.n_main] if self.bg else np.zeros(3)
        z = th[self.n_main:]
        return xs, qs, u, z

    def offsets(self, z):
        if not self.n_lat:
            return np.zeros((self.d.n, 3))
        return np.einsum("nik,nk->ni", self.load, np.asarray(z).reshape(-1)[self.cols])

    def parts(self, th, r_floor=None):
        """Model values (n,), per outlet d m / d x_j (n, 3) and d m / d q_j (n,)."""
        xs, qs, u, z = self.unpack(th)
        e = self.d.directions
        base = self.d.positions - self.offsets(z)
        lim = self.r_core if r_floor is None else np.maximum(self.r_core, r_floor)
        m = e @ u
        g_x, h_q = [], []
        for x0, q in zip(xs, qs):
            dv = base - x0
            r = np.linalg.norm(dv, axis=1)
            inside = r < lim
            r = np.maximum(r, lim)
            ed = np.einsum("ij,ij->i", e, dv)
            h = -self.k * ed / r**3                                 # model per unit q
            m = q * h + m
            g_x.append(self.k * q * (e / r[:, None] ** 3 - np.where(inside, 0.0, 3.0)[:, None] * ed[:, None] * dv
                                     / r[:, None] ** 5))
            h_q.append(h)
        return m, g_x, h_q

    @staticmethod
    def _sum(gs, n):
        """d m / d (shift of all outlets) = - d m / d (gate position), (n, 3)."""
        if not gs:
            return np.zeros((n, 3))
        g = gs[0]
        for gj in gs[1:]:
            g = g + gj
        return g

    def set_whitening(self, th):
        # gradient with distances floored at twice the position spread (first order fails closer)
        _, g_x, _ = self.parts(th, r_floor=2.0 * self.excess_r)
        b = np.einsum("ij,ijk->ik", self._sum(g_x, self.d.n), self.excess_sqrt)
        var = self.d.variances + np.einsum("ij,ij->i", b, b)
        if self.model_error:
            # the sinks' share of each row (not the background's) is uncertain by this fraction
            m, _, _ = self.parts(th)
            u = th[self.i_u: self.n_main]
            sink = m - (self.d.directions @ u if u.size else 0.0)
            var = var + (self.model_error * sink) ** 2
        self.w = 1.0 / np.sqrt(var)

    def resid(self, th):
        m, _, _ = self.parts(th)
        prior = th[self.i_u: self.n_main] * self.u_prior if self.n_prior else np.zeros(0)
        return np.concatenate([self.w * (m - self.d.values), th[self.n_main:], prior])

    def jac(self, th):
        _, g_x, h_q = self.parts(th)
        n = self.d.n
        J = np.zeros((n + self.n_lat + self.n_prior, self.n_par))
        for j in range(self.n_out):
            J[:n, self.pos_idx[j]] = g_x[j] @ self.T
            J[:n, self.q_idx[j]] = h_q[j]
        if self.bg:
            J[:n, self.i_u: self.n_main] = self.d.directions
        if self.n_lat:
            gz = np.einsum("ij,ijk->ik", self._sum(g_x, n), self.load)
            blk = np.zeros((n, self.n_lat))
            np.add.at(blk, (np.arange(n)[:, None], self.cols), gz)
            J[:n, self.n_main:] = blk
            J[n: n + self.n_lat, self.n_main:] = np.eye(self.n_lat)
        if self.n_prior:
            J[n + self.n_lat:, self.i_u: self.n_main] = self.u_prior * np.eye(3)
        J[:n] *= self.w[:, None]
        return J

    def prior_rows(self, n_cols):
        """Rows (n_prior, n_cols) of the U prior for a linear system [q_1 .. q_m, U] (U last)."""
        P = np.zeros((self.n_prior, n_cols))
        if self.n_prior:
            P[:, n_cols - 3: n_cols] = self.u_prior * np.eye(3)
        return P

    def h(self, x0):
        """Model per unit q of an outlet at ``x0`` (3,) at the measured positions, (n,)."""
        dv = self.d.positions - x0
        r = np.maximum(np.linalg.norm(dv, axis=1), self.r_core)
        return -self.k * np.einsum("ij,ij->i", self.d.directions, dv) / r**3

    def h_many(self, x0s):
        """:meth:`h` of each candidate (n_c, 3) as columns, (n, n_c)."""
        x0s = np.asarray(x0s, dtype=np.float64).reshape(-1, 3)
        p, e = self.d.positions, self.d.directions
        c = p.mean(axis=0)                        # centred: |p - x0|**2 without cancellation
        pc, xc = p - c, x0s - c
        r2 = np.einsum("ij,ij->i", pc, pc)[:, None] + np.einsum("ij,ij->i", xc, xc)[None, :] - 2.0 * (pc @ xc.T)
        r = np.maximum(np.sqrt(np.maximum(r2, 0.0)), self.r_core)
        edv = np.einsum("ij,ij->i", e, pc)[:, None] - e @ xc.T
        return -self.k * edv / r**3

    def linear_qu(self, x0s, fixed=(), chunk=512):
        """Best (q_1 .. q_m >= 0, U) and chi2 with an outlet at each candidate (n_c, 3) in
        turn and the ``fixed`` outlets (m - 1, 3), plain variances. A q that comes out
        negative (a source, not a sink) is set to 0 (most negative first) and the rest re-solved.

        Vectorised over the candidates: the fixed columns (the other outlets and U, with the U
        prior rows) are projected out once, and each candidate's q is the 1-D least squares of
        what is left; candidates where a fixed q would come out negative are re-solved one by
        one (:meth:`_linear_qu_one`)."""
        x0s = np.asarray(x0s, dtype=np.float64).reshape(-1, 3)
        e = self.d.directions
        sw = 1.0 / np.sqrt(self.d.variances)
        y = np.concatenate([self.d.values * sw, np.zeros(self.n_prior)])
        hf = [self.h(np.asarray(x, dtype=np.float64)) for x in fixed]
        nf = len(hf)
        cols = hf + ([e[:, 0], e[:, 1], e[:, 2]] if self.bg else [])
        if cols:
            B = np.concatenate([np.stack(cols, axis=1) * sw[:, None], self.prior_rows(len(cols))])
            Bp = np.linalg.pinv(B)
            beta_y = Bp @ y
            ry = y - B @ beta_y
        else:
            B = Bp = None
            ry = y
        out = np.empty(len(x0s))
        slow = []
        for a in range(0, len(x0s), chunk):
            H = self.h_many(x0s[a:a + chunk]) * sw[:, None]
            H = np.concatenate([H, np.zeros((self.n_prior, H.shape[1]))])
            if B is not None:
                beta_h = Bp @ H
                rh = H - B @ beta_h
            else:
                rh = H
            hh = np.einsum("ic,ic->c", rh, rh)
            hy = rh.T @ ry
            q = np.where(hh > 0, hy / np.where(hh > 0, hh, 1.0), 0.0)
            chi_q = ry @ ry - np.where(q > 0, q * hy, 0.0)
            out[a:a + chunk] = chi_q
            if nf:
                qf = beta_y[:nf, None] - beta_h[:nf] * np.maximum(q, 0.0)[None, :]
                slow.extend((a + np.flatnonzero(np.any(qf < 0, axis=0))).tolist())
        for j in slow:
            out[j] = self._linear_qu_one(x0s[j], hf, sw)
        return out

    def _linear_qu_one(self, x0, hf, sw):
        """:meth:`linear_qu` of one candidate by explicit least squares with the q >= 0 loop."""
        e = self.d.directions
        y = self.d.values * sw
        hq = np.stack(hf + [self.h(x0)], axis=1)
        A = np.concatenate([hq, e], axis=1) if self.bg else hq
        Aw = np.concatenate([A * sw[:, None], self.prior_rows(A.shape[1])])
        yw = np.concatenate([y, np.zeros(self.n_prior)])
        sol, *_ = np.linalg.lstsq(Aw, yw, rcond=None)
        nq = hq.shape[1]
        while nq and np.min(sol[:nq]) < 0:                      # a source, not a sink: q = 0
            drop = int(np.argmin(sol[:nq]))
            Aw = np.delete(Aw, drop, axis=1)
            nq -= 1
            sol = np.linalg.lstsq(Aw, yw, rcond=None)[0] if Aw.shape[1] else np.zeros(0)
        return float(np.sum((yw - Aw @ sol) ** 2)) if Aw.shape[1] else float(np.sum(y**2))


def _robust_weight(z, loss):
    if loss == "linear":
        return np.ones_like(z)
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + z)
    if loss == "huber":
        return np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0)))
    if loss == "cauchy":
        return 1.0 / (1.0 + z)
    raise ParameterError(f"loss = {loss!r}; choose 'soft_l1', 'huber', 'cauchy' or 'linear'")


def _rho(z, loss):
    if loss == "linear":
        return z
    if loss == "soft_l1":
        return 2.0 * (np.sqrt(1.0 + z) - 1.0)
    if loss == "huber":
        return np.where(z <= 1.0, z, 2.0 * np.sqrt(np.maximum(z, 1.0)) - 1.0)
    return np.log1p(z)                                              # cauchy


def _cost(r, loss, f_scale):
    """Robust cost ``0.5 f**2 sum rho((r / f)**2)`` (``scipy.optimize.least_squares`` convention)."""
    return 0.5 * f_scale**2 * float(np.sum(_rho((np.asarray(r) / f_scale) ** 2, loss)))


def _scipy(fun, jac, x, lb, ub, loss, f_scale, max_iter=200):
    """The same problem through ``scipy.optimize.least_squares`` (trf); ``(x, converged, message)``."""
    x = np.clip(np.asarray(x, dtype=np.float64), lb, ub)
    on_lb = np.isfinite(lb) & (x <= lb)                             # trf needs a strictly feasible start
    x[on_lb] = lb[on_lb] + 1e-12 * np.maximum(np.abs(lb[on_lb]), 1e-12)
    res = optimize.least_squares(fun, x, jac=jac, bounds=(lb, ub), loss=loss, f_scale=f_scale, x_scale="jac",
                                 method="trf", max_nfev=int(max_iter), ftol=1e-12, xtol=1e-12, gtol=1e-12)
    return res.x, bool(res.status > 0), str(res.message)


def _lm(fun, jac, x, lb, ub, loss, f_scale, max_iter=200):
    """Levenberg-Marquardt on the robust cost (IRLS weights), bounds by projection.

    A variable on its bound whose descent direction points outward is held there for that
    step (the others are solved without it).

    Small dense normal equations (no SVD of the tall Jacobian: a threaded LAPACK SVD is
    slow on a loaded machine). Returns ``(x, converged, message)``.
    """
    x = np.clip(np.asarray(x, dtype=np.float64), lb, ub)
    r = fun(x)
    cost = _cost(r, loss, f_scale)
    lam = 1e-3
    for it in range(int(max_iter)):
        J = jac(x)
        w = _robust_weight((r / f_scale) ** 2, loss)
        g = J.T @ (w * r)
        N = J.T @ (w[:, None] * J)
        d = np.maximum(np.diag(N), 1e-300)
        # variables on a bound that the descent pushes outward stay there (active set): solving
        # for them too and clipping afterwards spoils the other variables' step
        act = ((x <= lb) & (g > 0)) | ((x >= ub) & (g < 0))
        while True:
            try:
                if act.any():
                    free = ~act
                    step = np.zeros_like(x)
                    step[free] = -np.linalg.solve((N + lam * np.diag(d))[np.ix_(free, free)], g[free])
                else:
                    step = -np.linalg.solve(N + lam * np.diag(d), g)
            except np.linalg.LinAlgError:
                step = np.zeros_like(x)
            x_new = np.clip(x + step, lb, ub)
            r_new = fun(x_new)
            c_new = _cost(r_new, loss, f_scale) if np.all(np.isfinite(r_new)) else math.inf
            if c_new <= cost:
                break
            lam *= 4.0
            if lam > 1e14:
                return x, True, f"no further decrease after {it} iterations"
        dec = cost - c_new
        moved = np.abs(x_new - x)
        x, r, cost = x_new, r_new, c_new
        lam = max(lam / 3.0, 1e-12)
        if dec <= 1e-12 * max(cost, 1e-300) or np.all(moved * np.sqrt(d) <= 1e-9 * max(math.sqrt(cost), 1e-150)):
            return x, True, f"converged after {it + 1} iterations"
    return x, False, f"stopped after {max_iter} iterations"


class _Setup(NamedTuple):
    """Validated inputs shared by the fits of one data set."""

    data: LeakData
    prob: _Problem
    model: str
    wall: object
    background: bool
    background_sigma: object
    level: float
    opt: FitOptions
    lo: np.ndarray
    hi: np.ndarray
    lb_pos: np.ndarray
    ub_pos: np.ndarray


class _Raw(NamedTuple):
    """One solved model: parameters, its problem (with the final whitening), bounds, start."""

    th: np.ndarray
    prob: _Problem
    lb: np.ndarray
    ub: np.ndarray
    ok: bool
    msg: str
    x_init: np.ndarray
    method: str


def default_search(data: LeakData) -> np.ndarray:
    """The default search box of :func:`fit_sink`: the gates' box grown by half its size, at least
    :data:`SEARCH_PAD` on each side; ``((xmin, ymin, zmin), (xmax, ymax, zmax))`` m, (2, 3)."""
    lo, hi = data.positions.min(axis=0), data.positions.max(axis=0)
    pad = np.maximum(0.5 * (hi - lo), SEARCH_PAD)
    return np.array([lo - pad, hi + pad])


def _setup(data, model, wall, background, background_sigma, level, r_core, search, shared, options):
    if not isinstance(data, LeakData):
        raise ParameterError(f"data must be a LeakData (see leak_data), got {type(data).__name__}")
    k = _model_k(model)
    level = in_range("level", level, 0.0, 0.5, lo_open=True, hi_open=True)
    if options is None:
        options = FitOptions()
    elif not isinstance(options, FitOptions):
        raise ParameterError(f"options must be a FitOptions, got {type(options).__name__}")
    r_core = positive("r_core", r_core, "m")
    if background_sigma is not None:
        background_sigma = positive("background_sigma", background_sigma, "m/s")
    if shared is not None:
        if not isinstance(shared, SharedErrors):
            raise ParameterError(f"shared must be a SharedErrors (see shared_errors), got {type(shared).__name__}")
        if shared.columns.shape[0] != data.n:
            raise ShapeError(f"shared has {shared.columns.shape[0]} rows, data has {data.n}")
    prob = _Problem(data, k, wall, bool(background), r_core, background_sigma, shared)
    prob.model_error = float(options.model_error)
    if search is None:
        lo, hi = default_search(data)
    else:
        box = finite_array("search", search, dtype=np.float64)
        if box.shape != (2, 3) or np.any(box[1] <= box[0]):
            raise ShapeError(f"search must be ((xmin, ymin, zmin), (xmax, ymax, zmax)) in m, got {search!r}")
        lo, hi = box
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    loc = (corners - prob.o) @ prob.T
    return _Setup(data, prob, model, wall, bool(background), background_sigma, level, options, lo, hi,
                  loc.min(axis=0), loc.max(axis=0))


def _check_rows(s, n_out):
    nm = s.prob.with_outlets(n_out).n_main
    if s.data.n <= nm:
        raise ShapeError(f"{s.data.n} components cannot determine {nm} parameters; need more than {nm}")


def _grid(s):
    """The start candidates of the search box (n_grid per axis; projected onto the wall)."""
    prob, lo, hi = s.prob, s.lo, s.hi
    n = _grid_counts(s)
    ax = [np.linspace(lo[i], hi[i], n[i]) for i in range(3)]
    g = np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1).reshape(-1, 3)
    if s.wall is not None:
        g = np.unique(np.round(prob.o + ((g - prob.o) @ prob.T) @ prob.T.T, 12), axis=0)
    return g


def _distinct(cands, chi, m, min_dist):
    """Indices of the ``m`` lowest-chi2 candidates, each at least ``min_dist`` from those before."""
    order = np.argsort(chi, kind="stable")
    keep = []
    for i in order:
        if all(np.linalg.norm(cands[i] - cands[j]) >= min_dist for j in keep):
            keep.append(int(i))
            if len(keep) == m:
                break
    return keep


def _grid_counts(s):
    """Points per axis of the start grid: ``n_grid`` along the search box's longest side, the
    other sides at (about) the same spacing, at least 2 each."""
    ext = s.hi - s.lo
    step = float(np.max(ext)) / max(int(s.opt.n_grid) - 1, 1)
    return [max(2, int(math.ceil(e / step - 1e-9)) + 1) if int(s.opt.n_grid) > 1 else 1 for e in ext]


def _grid_step(s):
    n = _grid_counts(s)
    return float(np.min([(s.hi[i] - s.lo[i]) / max(n[i] - 1, 1) for i in range(3)]))


def _first_starts(s):
    """Starts of a one-outlet fit: the flow-line intersection (when it is at least as good as
    the best grid point, it leads) and the best distinct points of the grid of linear fits."""
    cands, labels = [], []
    try:
        x_lines, _ = flow_line_intersection(s.data, wall=s.wall)
        cands.append(x_lines)
        labels.append("flow lines")
    except GeometryError:
        pass
    if s.opt.n_grid:
        g = _grid(s)
        cands.extend(g)
        labels.extend(["grid"] * len(g))
    if not cands:
        raise GeometryError("no start point: the flow lines are parallel and n_grid = 0")
    cands = np.asarray(cands)
    chi = s.prob.linear_qu(cands)
    best = int(np.argmin(chi))
    if labels[0] == "flow lines" and chi[0] <= chi[best] * (1 + 1e-9) + 1e-12:
        best = 0
    chi = chi.copy()
    chi[best] = -np.inf
    out = [(cands[i], labels[i]) for i in _distinct(cands, chi, int(s.opt.n_starts), 0.99 * _grid_step(s))]
    if int(s.opt.n_starts) > 1:
        # the sink is fastest next to the outlet: the gate with the strongest component (in its
        # standard deviations), moved onto the search box's face on the downstream side of it
        i = int(np.argmax(np.abs(s.data.values) / np.sqrt(s.data.variances)))
        p = s.prob
        x = np.clip(s.data.positions[i], s.lo, s.hi)
        if s.wall is not None:
            x = p.o + p.T @ (p.T.T @ (x - p.o))
        else:
            v = s.data.values[i] * s.data.directions[i]
            k = int(np.argmax(np.abs(v)))
            x[k] = s.lo[k] if v[k] < 0 else s.hi[k]     # downstream along the flow's main axis
        start = (x, "strongest gate")
        if len(out) < int(s.opt.n_starts):
            out.append(start)              # never in place of the leading start
        else:
            out[-1] = start
    return out


def _next_starts(s, fixed):
    """Starts of one more outlet beside the ``fixed`` ones (m, 3): the grid points where the
    linear (q_1 .. q_m+1, U) fit with the others fixed leaves the least chi2, distinct."""
    if not s.opt.n_grid:
        raise GeometryError(f"no start point for outlet {len(fixed) + 1}: n_grid = 0 (give init or n_grid > 0)")
    g = _grid(s)
    chi = s.prob.linear_qu(g, fixed=fixed)
    return [g[i] for i in _distinct(g, chi, int(s.opt.n_starts), 0.99 * _grid_step(s))]


def _best(s, raws):
    """The solved model with the lowest robust cost (the first of equals: the leading start)."""
    if len(raws) == 1:
        return raws[0]
    costs = [_cost(r.prob.resid(r.th), s.opt.loss, s.opt.f_scale) for r in raws]
    return raws[int(np.argmin(costs))]


def _solve(s, n_out, x_starts, method, z_start=None):
    """Fit the ``n_out``-outlet model from the starts (n_out, 3) m; q, U solved linearly there."""
    data, opt = s.data, s.opt
    prob = s.prob.with_outlets(n_out)
    solve = _lm if opt.solver == "lm" else _scipy
    loss, f_scale = opt.loss, opt.f_scale
    xs = np.asarray(x_starts, dtype=np.float64).reshape(n_out, 3)

    def to_local(x):
        return prob.T.T @ (np.asarray(x, dtype=np.float64) - prob.o)

    # initial q_j, U at the starts (linear)
    e = data.directions
    hq = [prob.h(x) for x in xs]
    A = np.stack(hq, axis=1) if hq else np.zeros((data.n, 0))
    if s.background:
        A = np.concatenate([A, e], axis=1)
    sw = 1.0 / np.sqrt(data.variances)
    if A.shape[1]:
        sol = np.linalg.lstsq(np.concatenate([A * sw[:, None], prob.prior_rows(A.shape[1])]),
                              np.concatenate([data.values * sw, np.zeros(prob.n_prior)]), rcond=None)[0]
    else:
        sol = np.zeros(0)
    pieces = []
    for j, x in enumerate(xs):
        pieces += [to_local(x) if s.wall is not None else x, [max(sol[j], 0.0)]]
    z0 = np.zeros(prob.n_lat) if z_start is None else np.asarray(z_start, dtype=np.float64)
    th = np.concatenate(pieces + [sol[n_out:], z0])
    qi = prob.q_idx
    q_scale = max(float(np.max(np.abs(th[qi]))) if n_out else 0.0, 1e-6)
    th[qi] = np.maximum(th[qi], 1e-3 * q_scale)

    npar, nm = prob.n_par, prob.n_main
    lb = np.full(npar, -np.inf)
    ub = np.full(npar, np.inf)
    lb[qi] = 0.0
    pad = 1e-6 * (s.ub_pos - s.lb_pos)
    for pi in prob.pos_idx:
        lb[pi], ub[pi] = s.lb_pos, s.ub_pos
        th[pi] = np.clip(th[pi], s.lb_pos + pad, s.ub_pos - pad)
    pos_all = np.concatenate(prob.pos_idx) if n_out else np.zeros(0, dtype=np.int64)
    ok, msg = False, "not run"
    if prob.n_lat:                     # first without the pose offsets: a fast, well-conditioned start
        prob.set_whitening(th)
        zf = th[nm:]
        th[:nm], _, _ = solve(lambda t: prob.resid(np.concatenate([t, zf])),
                              lambda t: prob.jac(np.concatenate([t, zf]))[:, :nm], th[:nm], lb[:nm],
                              ub[:nm], loss, f_scale)
    for _ in range(int(opt.max_passes)):
        prob.set_whitening(th)
        x_new, ok, msg = solve(prob.resid, prob.jac, th, lb, ub, loss, f_scale)
        step = np.abs(x_new - th)
        th = x_new
        if np.all(step[pos_all] < 1e-5) and np.all(step[qi] < 1e-4 * q_scale):
            break
    prob.set_whitening(th)
    return _Raw(th, prob, lb, ub, bool(ok), msg, xs, method)


def _cost_with(s, raw, w):
    """Robust cost of ``raw``'s model refitted with the row whitening ``w`` held fixed."""
    prob = copy.copy(raw.prob)
    prob.w = w
    solve = _lm if s.opt.solver == "lm" else _scipy
    th, _, _ = solve(prob.resid, prob.jac, raw.th, raw.lb, raw.ub, s.opt.loss, s.opt.f_scale)
    return _cost(prob.resid(th), s.opt.loss, s.opt.f_scale)


def _result(s, raw) -> SinkFit:
    """The statistics of a solved model: covariance, tests, outlets (ordered by q), background."""
    data, prob, th = s.data, raw.prob, raw.th
    loss, f_scale = s.opt.loss, s.opt.f_scale
    n, nm, n_out = data.n, prob.n_main, prob.n_out
    rw = prob.resid(th)
    J = prob.jac(th)
    w = _robust_weight((rw / f_scale) ** 2, loss)
    dof = n - nm                                  # the offsets' prior rows match their parameters
    chi2 = float(np.sum(w * rw**2))
    s2 = max(1.0, chi2 / dof)
    colnorm = np.sqrt(np.einsum("i,ij,ij->j", w, J, J))
    colnorm = np.where(colnorm > 0, colnorm, 1.0)
    Js = J / colnorm
    # directions the data do not determine get a huge variance (eigenvalue floored), never zero
    lam_n, u_n = np.linalg.eigh(Js.T @ (w[:, None] * Js))
    lam_n = np.maximum(lam_n, 1e-12 * max(float(lam_n[-1]), 1e-300))
    cov = (u_n / lam_n) @ u_n.T / np.outer(colnorm, colnorm)
    cov = (cov * s2)[:nm, :nm]
    cost1 = _cost(rw, loss, f_scale)
    # background-only model with the same whitening (linear, robust; no position dependence)
    e = data.directions
    y = -prob.w * data.values
    if s.background:
        E = np.concatenate([prob.w[:, None] * e, prob.prior_rows(4)[:, 1:]])
        y0 = np.concatenate([y, np.zeros(prob.n_prior)])
        u0, _, _ = _lm(lambda u: E @ u + y0, lambda u: E, np.zeros(3), np.full(3, -np.inf), np.full(3, np.inf),
                       loss, f_scale)
        cost0 = _cost(E @ u0 + y0, loss, f_scale)
    else:
        cost0 = _cost(y, loss, f_scale)
    dev = max(2.0 * (cost0 - cost1) / s2, 0.0) if n_out else 0.0
    xs, qs, u, _ = prob.unpack(th)
    p_lr = float(stats.chi2.sf(dev, df=n_out * (prob.n_pos + 1))) if n_out else 1.0
    T = prob.T
    box = float(np.max(s.hi - s.lo))
    outlets = []
    for j in range(n_out):
        iq, ip = prob.q_idx[j], prob.pos_idx[j]
        q = float(qs[j])
        q_std = float(math.sqrt(max(cov[iq, iq], 0.0)))
        z_q = float(q / q_std) if q_std > 0 else (math.inf if q > 0 else 0.0)
        ocov = T @ cov[np.ix_(ip, ip)] @ T.T
        lam, vec = np.linalg.eigh(ocov)
        order = np.argsort(lam)[::-1]
        at_b = bool(np.any(np.isclose(th[ip], s.lb_pos, rtol=0, atol=1e-6) |
                           np.isclose(th[ip], s.ub_pos, rtol=0, atol=1e-6)))
        outlets.append(Outlet(xs[j], ocov, q, q_std, z_q, float(stats.norm.sf(z_q)),
                              np.sqrt(np.maximum(lam[order], 0.0)), vec[:, order], at_b))
    rank = sorted(range(n_out), key=lambda j: -outlets[j].q)              # stable: q descending
    if rank != list(range(n_out)):
        perm = np.concatenate([np.append(prob.pos_idx[j], prob.q_idx[j]) for j in rank]
                              + [np.arange(prob.i_u, nm)]).astype(np.int64)
        cov = cov[np.ix_(perm, perm)]
        outlets = [outlets[j] for j in rank]
        x_init = raw.x_init[rank]
        method = "+".join(np.asarray(raw.method.split("+"))[rank])
    else:
        x_init, method = raw.x_init, raw.method
    bcov = cov[prob.i_u:, prob.i_u:] if s.background else np.zeros((3, 3))
    b_std = np.sqrt(np.maximum(np.diag(bcov), 0.0))
    ref = s.background_sigma if s.background_sigma is not None else 0.1
    b_ok = (b_std < 0.5 * ref) if s.background else np.zeros(3, bool)
    # significant, and localised: the 1-sigma ellipsoid is smaller than the search box
    detected = bool(p_lr < s.level and any(o.q > 0 and o.p_wald < s.level and o.axes[0] < box for o in outlets))
    n_outl = int(np.sum(np.abs(rw[:n]) > 3.0))
    if n_out:
        o = outlets[0]
        single = (o.position, o.q, o.cov, o.q_std, o.axes, o.axes_dirs, o.z_q, o.p_wald, o.at_bound)
        init = x_init[0] if n_out == 1 else x_init
    else:
        nan3 = np.full(3, np.nan)
        single = (nan3, 0.0, np.full((3, 3), np.nan), 0.0, nan3.copy(), np.full((3, 3), np.nan), 0.0, 1.0, False)
        init, method = np.zeros((0, 3)), "none"
    x0, q, ocov, q_std, axes, axes_dirs, z_q, p_wald, at_bound = single
    return SinkFit(detected, x0, q, np.asarray(u, dtype=np.float64), ocov, q_std, bcov, cov, axes, axes_dirs, z_q,
                   float(dev), p_wald, p_lr, s.level, chi2, int(dof), float(math.sqrt(s2)), n, n_outl,
                   np.asarray(init, dtype=np.float64), method, s.model, raw.ok, raw.msg, at_bound, n_out,
                   tuple(outlets), b_std, b_ok)


def _fits(s, n_max, init=None, zero=False):
    """Solved models with 1 (0 if ``zero`` or ``n_max = 0``) .. ``n_max`` outlets in turn (a
    generator), each started from the one before.

    ``init`` (n_max, 3): given starts for the ``n_max``-outlet model (only that one is solved).
    """
    if init is not None:
        _check_rows(s, n_max)
        yield _solve(s, n_max, init, "+".join(["given"] * n_max))
        return
    prev = None
    for n_out in range(0 if (zero or n_max == 0) else 1, n_max + 1):
        _check_rows(s, n_out)
        if n_out == 0:
            raw = _solve(s, 0, np.zeros((0, 3)), "none")
        elif n_out == 1:
            raw = _best(s, [_solve(s, 1, x[None], method) for x, method in _first_starts(s)])
        else:
            fixed = prev.prob.unpack(prev.th)[0]
            raw = _best(s, [_solve(s, n_out, np.concatenate([fixed, x[None]]), prev.method + "+grid",
                                   z_start=prev.th[prev.prob.n_main:]) for x in _next_starts(s, fixed)])
        prev = raw
        yield raw


def fit_sink(data: LeakData, *, n_outlets=1, model="point", wall=None, background=True, background_sigma=0.1,
             level=0.01, r_core=2e-3, init=None, search=None, shared=None, options=None) -> SinkFit:
    """Locate outlets by robust nonlinear least squares of a sum of sinks plus a background.

    The model is ``V(x) = sum_j -k Q_j (x - x_j) / |x - x_j|**3 + U`` with ``n_outlets``
    sinks ``(x_j, Q_j >= 0)`` sharing one background current ``U`` and the shared
    position-error sources (see :mod:`fusion.leak`). With more than one outlet the fit
    starts from the fit with one outlet fewer, the new one at the point of the search grid
    where the linear fit of (Q_1 .. Q_k, U) with the other positions fixed leaves the least
    chi2. How many outlets the data support is :func:`count_outlets`'s question.

    Parameters
    ----------
    data : LeakData
        World-frame components (:func:`leak_data`, :func:`from_line_result`, :func:`concat`).
    n_outlets : int
        Number of sinks in the model, 0 (background only) .. 3.
    model : {"point", "wall"}
        Point sink ``Q / (4 pi r**2)`` or wall sink ``Q / (2 pi r**2)``.
    wall : (point (3,), normal (3,)), optional
        Constrain every outlet to this plane (a floor or wall; m). Without it the outlets
        are free in 3-D.
    background : bool
        Fit a uniform background current ``U`` (3 components).
    background_sigma : float or None
        Standard deviation (m/s) of a weak zero-mean prior on each component of ``U``
        (default 0.1 m/s, far above any current in still vessel water). It only matters
        for components that no beam sees: they stay at 0 with this uncertainty instead
        of running off to arbitrary values (``background_constrained`` says which). None: no prior.
    level : float
        Test level of the "no outlet" decision (0 < level < 0.5).
    r_core : float
        Outlet core radius, m: the model speed is clipped inside it.
    init : (3,) or (n_outlets, 3) array_like, optional
        Start points, m (skips the flow-line intersection and the grid).
    search : ((3,), (3,)) array_like, optional
        Box for the start grid and the bounds of the outlets, m (default: the gates' box
        grown by half its size, at least SEARCH_PAD = 50 mm on each side). An outlet found on its boundary means the outlet is
        outside it (``at_bound``).
    shared : SharedErrors, optional
        The rows' shared position errors as loadings on independent standard-normal sources
        (:func:`shared_errors`), fitted as nuisance parameters with unit priors; what
        ``data.position_cov`` holds beyond ``L L^T`` enters each row's variance through the
        model gradient. Replaces the pose groups' shared translation (``data.group`` is then
        only a label). Use it when the errors are not one translation per group: a heading
        error's lever arm, or one pose error shared by (or correlated between) several groups.
    options : FitOptions, optional
        Loss, ``f_scale``, start grid, whitening passes and solver (default ``FitOptions()``).

    Returns
    -------
    SinkFit
        With ``n_outlets = 1`` the numbers are those of the one-outlet fit this function
        always made.

    Raises
    ------
    ParameterError
        ``n_outlets`` outside 0..3, a bad ``level``, ``model``, ``r_core`` or ``background_sigma``.
    ShapeError
        Fewer components than parameters; ``init`` of the wrong shape.
    GeometryError
        No start point (parallel flow lines and ``n_grid = 0``).
    """
    n_outlets = _count("n_outlets", n_outlets, 0, MAX_OUTLETS)
    s = _setup(data, model, wall, background, background_sigma, level, r_core, search, shared, options)
    x_init = None
    if init is not None and n_outlets:
        x_init = points("init", init)
        if x_init.size != 3 * n_outlets:
            raise ShapeError(f"init must be {n_outlets} point(s) (3,) in m, got shape {x_init.shape}")
        x_init = x_init.reshape(n_outlets, 3)
        if wall is not None:
            p = s.prob
            x_init = np.array([p.o + p.T @ (p.T.T @ (x - p.o)) for x in x_init])
    raw = None
    for raw in _fits(s, n_outlets, x_init):
        pass
    return _result(s, raw)


def ellipse_2d(cov, n_sigma=1.0, n_points=73):
    """Outline (n_points, 2) of the ``n_sigma`` ellipse of a 2x2 covariance, centred on 0."""
    c = finite_array("cov", cov, dtype=np.float64)
    if c.shape != (2, 2):
        raise ShapeError(f"cov must be 2x2, got {c.shape}")
    lam, u = np.linalg.eigh(0.5 * (c + c.T))
    t = np.linspace(0.0, 2.0 * math.pi, int(n_points))
    circ = np.stack([np.cos(t), np.sin(t)], axis=1) * np.sqrt(np.maximum(lam, 0.0)) * float(n_sigma)
    return circ @ u.T
