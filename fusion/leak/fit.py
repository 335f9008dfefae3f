"""Outlet localisation: the robust sink-model fit with its ellipsoid and the "no outlet" test.

:func:`fit_sink` (start point :func:`flow_line_intersection`), its result :class:`SinkFit`,
and :func:`ellipse_2d` (the outline of a 2-D marginal of its covariance). See
:mod:`fusion.leak` for the method.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy import optimize, stats

from ultrasound.validate import finite_array, in_range, points, positive
from ultrasound.errors import GeometryError, ParameterError, ShapeError

from .model import LeakData, SharedErrors, _model_k

__all__ = ["flow_line_intersection", "SinkFit", "fit_sink", "ellipse_2d"]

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


class SinkFit(NamedTuple):
    """Result of :func:`fit_sink`.

    detected : bool, the sink is significant at ``level`` and localised (its 1-sigma major
    axis is shorter than the search box); otherwise "no outlet" (see ``p_wald``, ``p_lr`` and
    ``axes`` for which).
    outlet : (3,) m; q : m**3/s; background : (3,) m/s.
    outlet_cov : (3, 3) m**2; q_std : m**3/s; background_cov : (3, 3) (m/s)**2;
    covariance : full parameter covariance (outlet 3 or 2 in-wall coordinates, q, background).
    axes : (3,) 1-sigma semi-axes of the outlet ellipsoid, m, descending;
    axes_dirs : (3, 3) their unit directions as columns.
    z_q : Q / sigma_Q; deviance : 2 (cost0 - cost1) against the background-only model;
    p_wald, p_lr : one-sided Wald and likelihood-ratio p-values; level : the test level.
    chi2 : whitened residual sum of squares; dof; scale : the sqrt(max(1, chi2 / dof)) applied;
    n_rows; n_outliers (|whitened residual| > 3); init : (3,) the start point and
    init_method ("flow lines", "grid" or "given"); model; success; message;
    at_bound : the outlet ended on the boundary of the search box (the sink the data
    want lies outside it: treat the position as a bearing, not a location).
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

    def mahalanobis(self, point) -> float:
        """Mahalanobis distance of ``point`` (3,) m from the outlet (within the fitted subspace)."""
        d = points("point", point).reshape(3) - self.outlet
        return float(math.sqrt(max(d @ np.linalg.pinv(self.outlet_cov, rcond=1e-10, hermitian=True) @ d, 0.0)))


class _Problem:
    """Model, Jacobian and whitening of the sink fit for fixed data.

    Parameters: outlet (3, or 2 in-wall coordinates), q, background (3 or none), then the
    ``m`` standardised sources ``z`` of the shared position errors, each with a unit
    Gaussian prior (``m`` extra residual rows): row ``i`` is displaced by
    ``sum_c L_ic z_{col_ic}``. Without ``shared`` these are 3 per pose group: the group's gates
    are displaced by ``A_g z_g`` with ``A_g A_g^T`` the group's mean position covariance.
    What a gate's covariance holds beyond its shared part (and all of an independent gate's)
    enters its variance through the model gradient (effective variance).
    """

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
        self.n_main = self.n_pos + 1 + (3 if background else 0)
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
        self.n_par = self.n_main + self.n_lat
        self.excess_sqrt = self._sqrt_cov(0.5 * (excess + np.swapaxes(excess, 1, 2)))
        self.excess_r = np.sqrt(np.maximum(np.trace(excess, axis1=1, axis2=2), 0.0))
        self.w = 1.0 / np.sqrt(data.variances)

    @staticmethod
    def _sqrt_cov(c):
        lam, u = np.linalg.eigh(c)
        return u * np.sqrt(np.maximum(lam, 0.0))[..., None, :]      # A with A A^T = c

    def unpack(self, th):
        x0 = self.o + self.T @ th[: self.n_pos]
        q = th[self.n_pos]
        u = th[self.n_pos + 1: self.n_main] if self.bg else np.zeros(3)
        z = th[self.n_main:]
        return x0, q, u, z

    def offsets(self, z):
        if not self.n_lat:
            return np.zeros((self.d.n, 3))
        return np.einsum("nik,nk->ni", self.load, np.asarray(z).reshape(-1)[self.cols])

    def parts(self, th, r_floor=None):
        """Model values (n,), d m / d x0 (n, 3), d m / d q (n,)."""
        x0, q, u, z = self.unpack(th)
        e = self.d.directions
        dv = self.d.positions - self.offsets(z) - x0
        r = np.linalg.norm(dv, axis=1)
        lim = self.r_core if r_floor is None else np.maximum(self.r_core, r_floor)
        inside = r < lim
        r = np.maximum(r, lim)
        ed = np.einsum("ij,ij->i", e, dv)
        h = -self.k * ed / r**3                                     # model per unit q
        m = q * h + e @ u
        g_x0 = self.k * q * (e / r[:, None] ** 3 - np.where(inside, 0.0, 3.0)[:, None] * ed[:, None] * dv
                             / r[:, None] ** 5)
        return m, g_x0, h

    def set_whitening(self, th):
        # gradient with distances floored at twice the position spread (first order fails closer)
        _, g_x0, _ = self.parts(th, r_floor=2.0 * self.excess_r)
        b = np.einsum("ij,ijk->ik", g_x0, self.excess_sqrt)
        self.w = 1.0 / np.sqrt(self.d.variances + np.einsum("ij,ij->i", b, b))

    def resid(self, th):
        m, _, _ = self.parts(th)
        prior = th[self.n_pos + 1: self.n_main] * self.u_prior if self.n_prior else np.zeros(0)
        return np.concatenate([self.w * (m - self.d.values), th[self.n_main:], prior])

    def jac(self, th):
        _, g_x0, h = self.parts(th)
        n = self.d.n
        J = np.zeros((n + self.n_lat + self.n_prior, self.n_par))
        J[:n, : self.n_pos] = g_x0 @ self.T
        J[:n, self.n_pos] = h
        if self.bg:
            J[:n, self.n_pos + 1: self.n_main] = self.d.directions
        if self.n_lat:
            gz = np.einsum("ij,ijk->ik", g_x0, self.load)
            blk = np.zeros((n, self.n_lat))
            np.add.at(blk, (np.arange(n)[:, None], self.cols), gz)
            J[:n, self.n_main:] = blk
            J[n: n + self.n_lat, self.n_main:] = np.eye(self.n_lat)
        if self.n_prior:
            J[n + self.n_lat:, self.n_pos + 1: self.n_main] = self.u_prior * np.eye(3)
        J[:n] *= self.w[:, None]
        return J

    def prior_rows(self, n_cols):
        """Rows (n_prior, n_cols) of the U prior for a linear system [q, U] (q column first)."""
        P = np.zeros((self.n_prior, n_cols))
        if self.n_prior:
            P[:, 1:4] = self.u_prior * np.eye(3)
        return P

    def linear_qu(self, x0s):
        """Best (q >= 0, U) and chi2 at fixed candidate outlets (n_c, 3), plain variances."""
        e, p = self.d.directions, self.d.positions
        sw = 1.0 / np.sqrt(self.d.variances)
        y = self.d.values * sw
        out = np.empty(len(x0s))
        for j, x0 in enumerate(x0s):
            dv = p - x0
            r = np.maximum(np.linalg.norm(dv, axis=1), self.r_core)
            h = -self.k * np.einsum("ij,ij->i", e, dv) / r**3
            A = np.concatenate([h[:, None], e], axis=1) if self.bg else h[:, None]
            Aw = np.concatenate([A * sw[:, None], self.prior_rows(A.shape[1])])
            yw = np.concatenate([y, np.zeros(self.n_prior)])
            sol, *_ = np.linalg.lstsq(Aw, yw, rcond=None)
            if sol[0] < 0:                                          # a source, not a sink: q = 0
                Aw = Aw[:, 1:]
                sol = np.linalg.lstsq(Aw, yw, rcond=None)[0]
            out[j] = np.sum((yw - Aw @ sol) ** 2) if Aw.shape[1] else np.sum(y**2)
        return out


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
        while True:
            try:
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


def fit_sink(data: LeakData, *, model="point", wall=None, background=True, background_sigma=0.1,
             loss="soft_l1", f_scale=2.0, level=0.01, r_core=2e-3, init=None, n_grid=7, search=None,
             max_passes=4, solver="lm", shared=None) -> SinkFit:
    """Locate an outlet by robust nonlinear least squares of a sink model.

    Parameters
    ----------
    data : LeakData
        World-frame components (:func:`leak_data`, :func:`from_line_result`, :func:`concat`).
    model : {"point", "wall"}
        Point sink ``Q / (4 pi r**2)`` or wall sink ``Q / (2 pi r**2)``.
    wall : (point (3,), normal (3,)), optional
        Constrain the outlet to this plane (a floor or wall; m). Without it the outlet
        is free in 3-D.
    background : bool
        Fit a uniform background current ``U`` (3 components).
    background_sigma : float or None
        Standard deviation (m/s) of a weak zero-mean prior on each component of ``U``
        (default 0.1 m/s, far above any current in still vessel water). It only matters
        for components that no beam sees: they stay at 0 with this uncertainty instead
        of running off to arbitrary values. None: no prior.
    loss : {"soft_l1", "huber", "cauchy", "linear"}
        Robust loss on the whitened residuals (``f_scale`` in standard deviations).
    level : float
        Test level of the "no outlet" decision (0 < level < 0.5).
    r_core : float
        Outlet core radius, m: the model speed is clipped inside it.
    init : (3,) array_like, optional
        Start point (skips the flow-line intersection and the grid).
    n_grid : int
        Points per axis of the guard grid of start candidates (0: none).
    search : ((3,), (3,)) array_like, optional
        Box for the guard grid and the bounds of the outlet, m (default: the gates' box
        grown by half its size). An outlet found on its boundary means the outlet is
        outside it (``at_bound``).
    max_passes : int
        Re-evaluations of the effective-variance whitening at the current fit.
    solver : {"lm", "scipy"}
        The built-in Levenberg-Marquardt (IRLS weights, small normal equations) or
        ``scipy.optimize.least_squares`` (trf) on the same residuals, loss and bounds;
        they reach the same minimum, "lm" is 10-100x faster on a loaded machine (scipy's
        trust region takes an SVD of the tall Jacobian every step).
    shared : SharedErrors, optional
        The rows' shared position errors as loadings on independent standard-normal sources
        (:func:`shared_errors`), fitted as nuisance parameters with unit priors; what
        ``data.position_cov`` holds beyond ``L L^T`` enters each row's variance through the
        model gradient. Replaces the pose groups' shared translation (``data.group`` is then
        only a label). Use it when the errors are not one translation per group: a heading
        error's lever arm, or one pose error shared by (or correlated between) several groups.

    Returns
    -------
    SinkFit

    Raises
    ------
    ShapeError
        Fewer components than parameters.
    """
    if not isinstance(data, LeakData):
        raise ParameterError(f"data must be a LeakData (see leak_data), got {type(data).__name__}")
    k = _model_k(model)
    level = in_range("level", level, 0.0, 0.5, lo_open=True, hi_open=True)
    f_scale = positive("f_scale", f_scale)
    r_core = positive("r_core", r_core, "m")
    _robust_weight(np.zeros(1), loss)
    if solver not in ("lm", "scipy"):
        raise ParameterError(f"solver = {solver!r}; choose 'lm' or 'scipy'")
    _solve = _lm if solver == "lm" else _scipy
    if background_sigma is not None:
        background_sigma = positive("background_sigma", background_sigma, "m/s")
    if shared is not None:
        if not isinstance(shared, SharedErrors):
            raise ParameterError(f"shared must be a SharedErrors (see shared_errors), got {type(shared).__name__}")
        if shared.columns.shape[0] != data.n:
            raise ShapeError(f"shared has {shared.columns.shape[0]} rows, data has {data.n}")
    prob = _Problem(data, k, wall, bool(background), r_core, background_sigma, shared)
    n, npar = data.n, prob.n_par
    if n <= prob.n_main:
        raise ShapeError(f"{n} components cannot determine {prob.n_main} parameters; need more than {prob.n_main}")

    # ---- start point: flow-line intersection, guarded by a coarse grid of linear fits
    def to_local(x):
        return prob.T.T @ (np.asarray(x, dtype=np.float64) - prob.o)

    if search is None:
        lo, hi = data.positions.min(axis=0), data.positions.max(axis=0)
        span = np.maximum(hi - lo, 0.02)
        lo, hi = lo - 0.5 * span, hi + 0.5 * span
    else:
        box = finite_array("search", search, dtype=np.float64)
        if box.shape != (2, 3) or np.any(box[1] <= box[0]):
            raise ShapeError(f"search must be ((xmin, ymin, zmin), (xmax, ymax, zmax)) in m, got {search!r}")
        lo, hi = box
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    loc = (corners - prob.o) @ prob.T
    lb_pos, ub_pos = loc.min(axis=0), loc.max(axis=0)

    if init is not None:
        x_init = points("init", init).reshape(3)
        if wall is not None:
            x_init = prob.o + prob.T @ to_local(x_init)
        method = "given"
    else:
        cands, labels = [], []
        try:
            x_lines, _ = flow_line_intersection(data, wall=wall)
            cands.append(x_lines)
            labels.append("flow lines")
        except GeometryError:
            pass
        if n_grid:
            ax = [np.linspace(lo[i], hi[i], int(n_grid)) for i in range(3)]
            g = np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1).reshape(-1, 3)
            if wall is not None:
                g = np.unique(np.round(prob.o + ((g - prob.o) @ prob.T) @ prob.T.T, 12), axis=0)
            cands.extend(g)
            labels.extend(["grid"] * len(g))
        if not cands:
            raise GeometryError("no start point: the flow lines are parallel and n_grid = 0")
        chi = prob.linear_qu(np.asarray(cands))
        best = int(np.argmin(chi))
        if labels[0] == "flow lines" and chi[0] <= chi[best] * (1 + 1e-9) + 1e-12:
            best = 0
        x_init, method = np.asarray(cands[best]), labels[best]
    # initial q, U at x_init (linear)
    e = data.directions
    dv = data.positions - x_init
    r = np.maximum(np.linalg.norm(dv, axis=1), r_core)
    h = -k * np.einsum("ij,ij->i", e, dv) / r**3
    A = np.concatenate([h[:, None], e], axis=1) if background else h[:, None]
    sw = 1.0 / np.sqrt(data.variances)
    sol = np.linalg.lstsq(np.concatenate([A * sw[:, None], prob.prior_rows(A.shape[1])]),
                          np.concatenate([data.values * sw, np.zeros(prob.n_prior)]), rcond=None)[0]
    th = np.concatenate([to_local(x_init) if wall is not None else x_init, [max(sol[0], 0.0)], sol[1:],
                         np.zeros(prob.n_lat)])
    q_scale = max(abs(th[prob.n_pos]), 1e-6)
    th[prob.n_pos] = max(th[prob.n_pos], 1e-3 * q_scale)

    lb = np.full(npar, -np.inf)
    ub = np.full(npar, np.inf)
    lb[prob.n_pos] = 0.0
    lb[: prob.n_pos], ub[: prob.n_pos] = lb_pos, ub_pos
    pad = 1e-6 * (ub_pos - lb_pos)
    th[: prob.n_pos] = np.clip(th[: prob.n_pos], lb_pos + pad, ub_pos - pad)
    ok, msg = False, "not run"
    nm = prob.n_main
    if prob.n_lat:                     # first without the pose offsets: a fast, well-conditioned start
        prob.set_whitening(th)
        z0 = th[nm:]
        th[:nm], _, _ = _solve(lambda t: prob.resid(np.concatenate([t, z0])),
                               lambda t: prob.jac(np.concatenate([t, z0]))[:, :nm], th[:nm], lb[:nm],
                               ub[:nm], loss, f_scale)
    for _ in range(int(max_passes)):
        prob.set_whitening(th)
        x_new, ok, msg = _solve(prob.resid, prob.jac, th, lb, ub, loss, f_scale)
        step = np.abs(x_new - th)
        th = x_new
        if np.all(step[: prob.n_pos] < 1e-5) and step[prob.n_pos] < 1e-4 * q_scale:
            break
    prob.set_whitening(th)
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
    y = -prob.w * data.values
    if background:
        E = np.concatenate([prob.w[:, None] * e, prob.prior_rows(4)[:, 1:]])
        y0 = np.concatenate([y, np.zeros(prob.n_prior)])
        u0, _, _ = _lm(lambda u: E @ u + y0, lambda u: E, np.zeros(3), np.full(3, -np.inf), np.full(3, np.inf),
                       loss, f_scale)
        cost0 = _cost(E @ u0 + y0, loss, f_scale)
    else:
        cost0 = _cost(y, loss, f_scale)
    dev = max(2.0 * (cost0 - cost1) / s2, 0.0)
    x0, q, u, _ = prob.unpack(th)
    iq = prob.n_pos
    q_std = float(math.sqrt(max(cov[iq, iq], 0.0)))
    z_q = float(q / q_std) if q_std > 0 else (math.inf if q > 0 else 0.0)
    p_wald = float(stats.norm.sf(z_q))
    p_lr = float(stats.chi2.sf(dev, df=prob.n_pos + 1))
    T = prob.T
    ocov = T @ cov[: prob.n_pos, : prob.n_pos] @ T.T
    bcov = cov[iq + 1:, iq + 1:] if background else np.zeros((3, 3))
    lam, vec = np.linalg.eigh(ocov)
    order = np.argsort(lam)[::-1]
    axes = np.sqrt(np.maximum(lam[order], 0.0))
    # significant, and localised: the 1-sigma ellipsoid is smaller than the search box
    detected = bool(q > 0 and p_wald < level and p_lr < level and axes[0] < float(np.max(hi - lo)))
    return SinkFit(detected, x0, float(q), np.asarray(u, dtype=np.float64), ocov, q_std, bcov, cov, axes,
                   vec[:, order], z_q, float(dev), p_wald, p_lr, level, chi2, int(dof), float(math.sqrt(s2)), n,
                   int(np.sum(np.abs(rw[:n]) > 3.0)), np.asarray(x_init, dtype=np.float64), method, model,
                   bool(ok), msg, bool(np.any(np.isclose(th[: prob.n_pos], lb_pos, rtol=0, atol=1e-6) |
                                              np.isclose(th[: prob.n_pos], ub_pos, rtol=0, atol=1e-6))))


def ellipse_2d(cov, n_sigma=1.0, n_points=73):
    """Outline (n_points, 2) of the ``n_sigma`` ellipse of a 2x2 covariance, centred on 0."""
    c = finite_array("cov", cov, dtype=np.float64)
    if c.shape != (2, 2):
        raise ShapeError(f"cov must be 2x2, got {c.shape}")
    lam, u = np.linalg.eigh(0.5 * (c + c.T))
    t = np.linspace(0.0, 2.0 * math.pi, int(n_points))
    circ = np.stack([np.cos(t), np.sin(t)], axis=1) * np.sqrt(np.maximum(lam, 0.0)) * float(n_sigma)
    return circ @ u.T
