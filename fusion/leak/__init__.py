"""The leak map: world-frame flow measurements, a gridded mean flow field, and the outlet.

Input is a set of **components** in the world frame (the grating floor, x forward, y
left, z up), independent of how they were measured: for each gate its position ``p_i``
(m), a unit direction ``e_i`` and the measured velocity component ``v_i = V(p_i) . e_i``
(m/s) with its variance, plus the covariance of ``p_i`` from the frame chain. A UVP
gate's along-beam velocity is one component; a full vector ``V`` with covariance ``C``
(:func:`ultrasound.vector.reconstruct`) is expanded into the components along the
eigenvectors of ``C`` (values ``u_k . V``, variances ``lambda_k``; directions the fit did
not solve, ``lambda_k`` zero to rounding, are dropped), which carries exactly the same
Gaussian information.

Outlet model (:func:`sink_velocity`): a point sink ``Q / (4 pi r**2)`` or a wall
(hemispherical) sink ``Q / (2 pi r**2)`` toward the outlet ``x0``, plus a uniform
background current ``U``::

    V(x) = -k Q (x - x0) / |x - x0|**3 + U,   k = 1 / (4 pi) (point) or 1 / (2 pi) (wall)

:func:`fit_sink` fits ``(x0, Q, U)`` to the components by robust nonlinear least
squares (Levenberg-Marquardt with IRLS weights of a soft-L1 loss on normalised residuals;
the cost is ``scipy.optimize.least_squares``'s).
The position uncertainty of each gate enters its measurement variance through the
model's spatial gradient, ``var_i + g_i^T S_i g_i`` with ``g_i = grad (e_i . V)(p_i)``
(effective-variance weighting, re-evaluated at the current fit); gates that share one
pose (``group``) share one position error, so their errors are correlated and are
whitened together. The fit starts from the weighted least-squares intersection of the
flow lines (:func:`flow_line_intersection`) and, as a guard, from the best point of a
coarse grid on which ``(Q, U)`` are solved linearly. Its covariance is
``s**2 (J^T W J)^-1`` (``W`` the robust weights, ``s**2 = max(1, chi2 / dof)``, so a
misfit widens the ellipse and never narrows it). "No outlet" is reported
(``detected = False``) unless ``Q`` passes both a one-sided Wald test ``Q / sigma_Q >
z(level)`` and a likelihood-ratio (deviance) test against the background-only model
at ``level``.

Examples
--------
>>> import numpy as np
>>> from fusion.leak import leak_data, sink_velocity, fit_sink
>>> rng = np.random.default_rng(0)
>>> p = rng.uniform([-0.15, -0.15, 0.03], [0.15, 0.15, 0.2], (300, 3))
>>> e = rng.normal(size=(300, 3)); e /= np.linalg.norm(e, axis=1, keepdims=True)
>>> x0, q = np.array([0.02, -0.01, 0.0]), 14e-3 / 60
>>> v = np.einsum("ij,ij->i", sink_velocity(p, x0, q, model="wall"), e)
>>> fit = fit_sink(leak_data(p, e, v, np.full(300, 1e-8)), model="wall")
>>> bool(fit.detected), (np.round(fit.outlet, 4) + 0.0).tolist(), round(fit.q * 6e4, 2)
(True, [0.02, -0.01, 0.0], 14.0)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy import optimize, stats

from ultrasound._validate import finite_array, in_range, points, positive
from ultrasound.errors import DataError, GeometryError, ParameterError, ShapeError

__all__ = ["LeakData", "SharedErrors", "shared_errors", "leak_data", "from_line_result", "concat", "sink_velocity",
           "flow_line_intersection", "SinkFit", "fit_sink", "FlowGrid", "grid_flow", "ellipse_2d",
           "save_leak_png", "write_gates_vtp", "write_grid_vtp", "write_leak_hdf5"]

MODELS = {"point": 1.0 / (4.0 * math.pi), "wall": 1.0 / (2.0 * math.pi)}


class LeakData(NamedTuple):
    """World-frame velocity components (n rows), see :func:`leak_data`.

    positions (n, 3) m; directions (n, 3) unit; values (n,) m/s (``V . direction``);
    variances (n,) (m/s)**2; position_cov (n, 3, 3) m**2; group (n,) int (rows with
    the same non-negative label share one position error; -1: independent);
    gate (n,) int, the input gate each row came from; from_vector (n,) bool.
    """

    positions: np.ndarray
    directions: np.ndarray
    values: np.ndarray
    variances: np.ndarray
    position_cov: np.ndarray
    group: np.ndarray
    gate: np.ndarray
    from_vector: np.ndarray

    @property
    def n(self) -> int:
        """Number of component rows."""
        return int(self.values.shape[0])


class SharedErrors(NamedTuple):
    """Position errors that several rows share, to first order (see :func:`shared_errors`).

    columns (n, k) int: the ``k`` sources each row depends on (indices into ``n_sources``);
    loadings (n, 3, k) m: row ``i`` is displaced by ``loadings[i] @ z[columns[i]]`` where the
    sources ``z`` are independent standard normal; n_sources: their number.
    """

    columns: np.ndarray
    loadings: np.ndarray
    n_sources: int


def shared_errors(columns, loadings, n_sources=None) -> SharedErrors:
    """Validate shared position-error loadings for :func:`fit_sink`.

    Parameters
    ----------
    columns : (n, k) int array_like
        For each component row the indices of the ``k`` error sources it depends on
        (distinct within a row).
    loadings : (n, 3, k) array_like
        Displacement of the row's position per unit of each source, m: the row sits at
        ``p_i + loadings[i] @ z[columns[i]]`` with ``z ~ N(0, I)``. The shared part of the
        row's position covariance is ``loadings[i] @ loadings[i].T``.
    n_sources : int, optional
        Number of sources (default ``columns.max() + 1``).

    Returns
    -------
    SharedErrors

    Examples
    --------
    >>> import numpy as np
    >>> se = shared_errors([[0], [0]], np.full((2, 3, 1), 1e-3))   # two rows, one 1 mm shift
    >>> se.n_sources, se.loadings.shape
    (1, (2, 3, 1))
    """
    c = np.asarray(columns)
    if c.ndim != 2 or c.dtype.kind not in "iu":
        raise ShapeError(f"columns must be (n, k) integers (source indices), got {c.shape} {c.dtype}")
    n, k = c.shape
    L = finite_array("loadings", loadings, dtype=np.float64)
    if L.shape != (n, 3, k):
        raise ShapeError(f"loadings must have shape ({n}, 3, {k}) (m per unit source), got {L.shape}")
    m = int(c.max()) + 1 if c.size else 0
    if n_sources is not None:
        if int(n_sources) < m:
            raise ParameterError(f"n_sources = {n_sources} but columns refer to source {m - 1}")
        m = int(n_sources)
    if c.size and c.min() < 0:
        raise ParameterError("columns must be >= 0 (source indices)")
    if k > 1 and np.any(np.diff(np.sort(c, axis=1), axis=1) == 0):
        raise ParameterError("a row lists the same source twice in columns")
    return SharedErrors(c.astype(np.int64), L, m)


def _cov_stack(name, c, n):
    a = finite_array(name, c, dtype=np.float64)
    if a.shape == (3, 3):
        a = np.broadcast_to(a, (n, 3, 3))
    if a.shape != (n, 3, 3):
        raise ShapeError(f"{name} must have shape ({n}, 3, 3) or (3, 3) (m**2 / (m/s)**2), got {a.shape}")
    if not np.allclose(a, np.swapaxes(a, -1, -2), rtol=1e-6, atol=1e-18):
        raise DataError(f"{name} must be symmetric covariance matrices")
    if np.any(np.linalg.eigvalsh(a)[..., 0] < -1e-9 * np.maximum(np.trace(a, axis1=-2, axis2=-1), 1e-300)):
        raise DataError(f"{name} has negative eigenvalues: not a covariance")
    return np.ascontiguousarray(a)


def leak_data(positions, directions, velocity, variance, *, position_cov=None, group=None, vectors=None,
              vector_cov=None, rank_tol=1e-6) -> LeakData:
    """Validate world-frame gate measurements and turn them into :class:`LeakData` rows.

    Parameters
    ----------
    positions : (n, 3) array_like
        Gate positions in the world frame, m.
    directions : (n, 3) array_like
        Beam directions (normalised here); ``velocity`` is ``V . e``.
    velocity : (n,) array_like
        Measured along-beam velocities, m/s.
    variance : (n,) array_like or float
        Their variances, (m/s)**2, > 0.
    position_cov : (n, 3, 3) or (3, 3) array_like, optional
        Covariance of each gate position from the frame chain, m**2 (default 0).
    group : (n,) int array_like, optional
        Pose label: gates with the same label >= 0 share one position error (the pose's);
        -1 or None: independent errors.
    vectors, vector_cov : (n, 3), (n, 3, 3) array_like, optional
        Full velocity vectors (m/s) with covariances ((m/s)**2). When given they replace
        the along-beam values of the same gates (they come from the same channels);
        rows with a NaN vector keep the along-beam value.
    rank_tol : float
        Vector-covariance eigenvalues below 1e-10 of the largest (the zero variance a
        pseudo-inverse gives the directions it did not solve) and those above
        ``1 / rank_tol`` times the smallest kept one are directions the vector does not
        measure; they are dropped.

    Returns
    -------
    LeakData

    Raises
    ------
    ShapeError, DataError, GeometryError
        Mismatched shapes; NaN/inf, non-positive variances; zero-length directions.

    Examples
    --------
    >>> import numpy as np
    >>> d = leak_data([[0.1, 0.0, 0.2]], [[2.0, 0.0, 0.0]], [0.01], [1e-6])
    >>> d.directions.tolist(), d.n
    ([[1.0, 0.0, 0.0]], 1)
    """
    p = points("positions", positions).reshape(-1, 3)
    n = p.shape[0]
    if n == 0:
        raise ShapeError("positions is empty: need at least one gate")
    e = points("directions", directions).reshape(-1, 3)
    if e.shape != (n, 3):
        raise ShapeError(f"directions must have shape ({n}, 3), got {e.shape}")
    norm = np.linalg.norm(e, axis=1)
    if np.any(norm < 1e-12):
        raise GeometryError(f"directions has {int(np.sum(norm < 1e-12))} zero-length row(s); give unit vectors")
    e = e / norm[:, None]
    v = finite_array("velocity", velocity, dtype=np.float64).reshape(-1)
    if v.shape != (n,):
        raise ShapeError(f"velocity must have shape ({n},) (m/s), got {v.shape}")
    var = np.broadcast_to(finite_array("variance", variance, dtype=np.float64), (n,)).astype(np.float64)
    if np.any(var <= 0):
        raise DataError(f"variance must be > 0 (m/s)**2; {int(np.sum(var <= 0))} value(s) are not")
    pc = np.zeros((n, 3, 3)) if position_cov is None else _cov_stack("position_cov", position_cov, n)
    if group is None:
        grp = np.full(n, -1, dtype=np.int64)
    else:
        g = np.asarray(group)
        if g.shape != (n,) or g.dtype.kind not in "iu":
            raise ShapeError(f"group must be ({n},) integers (pose labels, -1 = independent), got "
                             f"{g.shape} {g.dtype}")
        grp = g.astype(np.int64)
        if np.any(grp < -1):
            raise ParameterError("group labels must be >= 0, or -1 for independent gates")
    rows = [(p, e, v, var, pc, grp, np.arange(n), np.zeros(n, bool))]
    if (vectors is None) != (vector_cov is None):
        raise ParameterError("give vectors and vector_cov together")
    if vectors is not None:
        vec = np.asarray(vectors, dtype=np.float64).reshape(-1, 3)
        if vec.shape != (n, 3):
            raise ShapeError(f"vectors must have shape ({n}, 3) (m/s), got {vec.shape}")
        has = np.all(np.isfinite(vec), axis=1)
        cv = np.asarray(vector_cov, dtype=np.float64)
        if cv.shape != (n, 3, 3):
            raise ShapeError(f"vector_cov must have shape ({n}, 3, 3) ((m/s)**2), got {cv.shape}")
        has &= np.all(np.isfinite(cv), axis=(1, 2))
        idx = np.flatnonzero(has)
        if idx.size:
            lam, u = np.linalg.eigh(0.5 * (cv[idx] + np.swapaxes(cv[idx], 1, 2)))
            # a pseudo-inverse covariance is 0 (to rounding) across the directions it did not solve
            seen = lam > 1e-10 * np.maximum(lam[:, -1:], 1e-300)
            lam_min = np.where(seen, lam, np.inf).min(axis=1, keepdims=True)
            keep = seen & (lam <= lam_min / rank_tol)
            gi, ki = np.nonzero(keep)
            src = idx[gi]
            dirs = np.swapaxes(u, 1, 2)[gi, ki]                     # eigenvectors as rows
            vals = np.einsum("ij,ij->i", dirs, vec[src])
            rows[0] = tuple(a[~has] for a in rows[0])
            rows.append((p[src], dirs, vals, lam[gi, ki], pc[src], grp[src], src, np.ones(src.size, bool)))
    cat = [np.concatenate([r[k] for r in rows]) for k in range(8)]
    return LeakData(*cat)


def concat(datas) -> LeakData:
    """Stack several :class:`LeakData` (e.g. one per sensor pose) into one."""
    ds = list(datas)
    if not ds:
        raise ShapeError("concat needs at least one LeakData")
    off = 0
    gates = []
    for d in ds:
        gates.append(d.gate + off)
        off += int(d.gate.max()) + 1 if d.n else 0
    out = [np.concatenate([getattr(d, f) for d in ds]) for f in LeakData._fields]
    out[LeakData._fields.index("gate")] = np.concatenate(gates)
    return LeakData(*out)


def from_line_result(result, rotation, translation, *, position_cov=None, group=-1, component="axial",
                     use_vectors=False, only_valid=True) -> LeakData:
    """Place one UVP line's gates (:class:`ultrasound.uvp.LineResult`) in the world frame.

    Parameters
    ----------
    result : ultrasound.uvp.LineResult
        Sensor-frame result of :func:`ultrasound.uvp.process_line`.
    rotation : (3, 3) array_like
        World-from-sensor rotation matrix.
    translation : (3,) array_like
        Sensor origin in the world frame, m (``p_world = R p_sensor + t``).
    position_cov : (G, 3, 3) or (3, 3) array_like, optional
        World-frame gate position covariance from the frame chain, m**2.
    group : int
        Pose label shared by all these gates (-1: independent errors).
    component : {"axial", "principal"}
        Along the line direction (``axial``) or the best-measured direction
        (``principal``, for sparse probes whose axial component is poorly determined).
    use_vectors : bool
        Also pass the full vectors and their covariances (they replace the components).
    only_valid : bool
        Keep only gates with ``result.valid``.

    Returns
    -------
    LeakData
    """
    R = finite_array("rotation", rotation, dtype=np.float64)
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise GeometryError(f"rotation must be a proper 3x3 rotation matrix, got {R.tolist()}")
    t = points("translation", translation).reshape(3)
    pos = result.centroids if result.centroids is not None else result.positions
    G = pos.shape[0]
    if component == "axial":
        dirs = np.broadcast_to(np.asarray(result.direction, dtype=np.float64), (G, 3))
        vals, std = result.axial, result.axial_std
    elif component == "principal":
        dirs, vals, std = result.principal_direction, result.principal, result.principal_std
    else:
        raise ParameterError(f"component = {component!r}; choose 'axial' or 'principal'")
    keep = np.asarray(result.valid, bool) if only_valid else np.ones(G, bool)
    keep &= np.asarray(std) > 0
    if not keep.any():
        raise DataError("no valid gate with a positive standard deviation on this line")
    pc = None
    if position_cov is not None:
        pc = _cov_stack("position_cov", position_cov, G)[keep]
    kw = {}
    if use_vectors:
        kw = dict(vectors=result.velocity[keep] @ R.T,
                  vector_cov=np.einsum("ij,gjk,lk->gil", R, result.covariance[keep], R))
    return leak_data(pos[keep] @ R.T + t, dirs[keep] @ R.T, vals[keep], np.asarray(std)[keep] ** 2,
                     position_cov=pc, group=np.full(int(keep.sum()), int(group)), **kw)


def _model_k(model):
    if model not in MODELS:
        raise ParameterError(f"model = {model!r}; choose 'point' (Q / 4 pi r^2) or 'wall' (Q / 2 pi r^2)")
    return MODELS[model]


def sink_velocity(pts, outlet, q, background=(0.0, 0.0, 0.0), *, model="point", r_core=1e-3) -> np.ndarray:
    """Velocity (m/s) of a point or wall sink plus a uniform background at ``pts``.

    Parameters
    ----------
    pts : (..., 3) array_like
        Points, m.
    outlet : (3,) array_like
        Outlet position, m.
    q : float
        Sink flow rate, m**3/s (>= 0; the flow points toward the outlet).
    background : (3,) array_like
        Uniform current, m/s.
    model : {"point", "wall"}
        ``Q / (4 pi r**2)`` or ``Q / (2 pi r**2)`` (hemisphere on a wall).
    r_core : float
        Distances below this (m) are clipped to it (the outlet's size).

    Returns
    -------
    (..., 3) ndarray

    Examples
    --------
    >>> v = sink_velocity([[0.1, 0.0, 0.0]], [0, 0, 0], 2 * 3.141592653589793 * 0.01, model="wall")
    >>> np.round(v, 6).tolist()
    [[-1.0, 0.0, 0.0]]
    """
    p = points("pts", pts)
    x0 = points("outlet", outlet).reshape(3)
    u = points("background", background).reshape(3)
    k = _model_k(model)
    d = p - x0
    r = np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), positive("r_core", r_core, "m"))
    return -k * float(q) * d / r**3 + u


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


class FlowGrid(NamedTuple):
    """Gridded mean flow (voxel centres ``origin + (i + 0.5) * spacing``).

    origin (3,) m (grid corner); spacing (3,) m; shape (nx, ny, nz);
    counts (nx, ny, nz) int, rows per voxel; velocity (nx, ny, nz, 3) m/s, the
    weighted least-squares mean vector of the voxel's components (NaN where no
    direction is measured; components not measured are 0 with ``rank`` < 3);
    covariance (nx, ny, nz, 3, 3) (m/s)**2; rank (nx, ny, nz) int, directions measured.
    """

    origin: np.ndarray
    spacing: np.ndarray
    shape: tuple
    counts: np.ndarray
    velocity: np.ndarray
    covariance: np.ndarray
    rank: np.ndarray

    def centres(self) -> np.ndarray:
        """Voxel centres, (nx, ny, nz, 3) m."""
        ax = [self.origin[i] + (np.arange(self.shape[i]) + 0.5) * self.spacing[i] for i in range(3)]
        return np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1)


def grid_flow(data: LeakData, spacing, *, bounds=None, top_view=False, rank_tol=1e-3,
              max_voxels=4_000_000) -> FlowGrid:
    """Grid the components into voxels: counts and least-squares mean vectors.

    In each voxel ``V = N^+ b`` with ``N = sum e e^T / var``, ``b = sum e v / var``
    (the pseudo-inverse keeps the directions whose eigenvalue exceeds ``rank_tol`` times
    the largest), ``Cov = N^+``. Gate position errors are not folded in here (the grid
    is a display of the local field).

    Parameters
    ----------
    data : LeakData
    spacing : float or (3,) array_like
        Voxel size, m.
    bounds : ((3,), (3,)) array_like, optional
        Grid box, m (default: the rows' box, one voxel added).
    top_view : bool
        One layer in z spanning the whole box (a 2-D map for the top view).
    rank_tol : float
        Relative eigenvalue threshold of the per-voxel solve.
    max_voxels : int
        Refuse grids larger than this.

    Returns
    -------
    FlowGrid

    Examples
    --------
    >>> import numpy as np
    >>> d = leak_data([[0.01, 0.01, 0.0]] * 2, [[1, 0, 0], [0, 1, 0]], [0.1, 0.2], [1e-4, 1e-4])
    >>> g = grid_flow(d, 0.02, bounds=([0, 0, -0.01], [0.04, 0.04, 0.01]))
    >>> g.shape, int(g.counts[0, 0, 0]), np.round(g.velocity[0, 0, 0], 3).tolist()
    ((2, 2, 1), 2, [0.1, 0.2, 0.0])
    """
    if not isinstance(data, LeakData):
        raise ParameterError(f"data must be a LeakData, got {type(data).__name__}")
    sp = np.broadcast_to(finite_array("spacing", spacing, dtype=np.float64), (3,)).astype(np.float64)
    if np.any(sp <= 0):
        raise ParameterError(f"spacing = {sp.tolist()} m must be > 0")
    if bounds is None:
        lo = data.positions.min(axis=0) - 0.5 * sp
        hi = data.positions.max(axis=0) + 0.5 * sp
    else:
        b = finite_array("bounds", bounds, dtype=np.float64)
        if b.shape != (2, 3) or np.any(b[1] <= b[0]):
            raise ShapeError(f"bounds must be ((xmin, ymin, zmin), (xmax, ymax, zmax)) with max > min, got {bounds!r}")
        lo, hi = b
    if top_view:
        sp = sp.copy()
        sp[2] = hi[2] - lo[2]
    shape = tuple(int(max(1, math.ceil((hi[i] - lo[i]) / sp[i] - 1e-9))) for i in range(3))
    nvox = shape[0] * shape[1] * shape[2]
    if nvox > max_voxels:
        raise ParameterError(f"the grid has {nvox} voxels (shape {shape}); allowed up to {max_voxels}: "
                             "use a coarser spacing or smaller bounds")
    ijk = np.floor((data.positions - lo) / sp).astype(np.int64)
    ok = np.all((ijk >= 0) & (ijk < np.asarray(shape)), axis=1)
    flat = np.ravel_multi_index(tuple(ijk[ok].T), shape)
    e = data.directions[ok]
    wv = 1.0 / data.variances[ok]
    counts = np.bincount(flat, minlength=nvox)
    N = np.zeros((nvox, 3, 3))
    bvec = np.zeros((nvox, 3))
    np.add.at(N, flat, wv[:, None, None] * e[:, :, None] * e[:, None, :])
    np.add.at(bvec, flat, (wv * data.values[ok])[:, None] * e)
    vel = np.full((nvox, 3), np.nan)
    cov = np.full((nvox, 3, 3), np.nan)
    rank = np.zeros(nvox, dtype=np.int64)
    has = counts > 0
    if has.any():
        lam, u = np.linalg.eigh(N[has])
        keep = lam > rank_tol * lam[:, -1:]
        inv = np.where(keep, 1.0 / np.where(keep, lam, 1.0), 0.0)
        Np = np.einsum("nij,nj,nkj->nik", u, inv, u)
        vel[has] = np.einsum("nij,nj->ni", Np, bvec[has])
        cov[has] = Np
        rank[has] = keep.sum(axis=1)
    return FlowGrid(np.asarray(lo, dtype=np.float64), sp, shape, counts.reshape(shape),
                    vel.reshape(shape + (3,)), cov.reshape(shape + (3, 3)), rank.reshape(shape))


# ---------------------------------------------------------------- product writers
from fusion._leak_io import save_leak_png, write_gates_vtp, write_grid_vtp, write_leak_hdf5  # noqa: E402
