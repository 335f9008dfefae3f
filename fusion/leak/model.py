"""Leak-map inputs and the outlet model: world-frame components, shared pose errors, the sink.

:class:`LeakData` holds the components (position, unit direction, measured velocity
component and their variances); :func:`leak_data`, :func:`from_line_result` and
:func:`concat` build it. :class:`SharedErrors` (:func:`shared_errors`) are the position errors
that several rows share (one pose, one rig error). :func:`sink_velocity` is the outlet model
(point or wall sink plus a uniform background). See :mod:`fusion.leak` for the method.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ultrasound.validate import finite_array, points, positive
from ultrasound.errors import DataError, GeometryError, ParameterError, ShapeError

__all__ = ["MODELS", "LeakData", "SharedErrors", "shared_errors", "leak_data", "from_line_result", "concat",
           "sink_velocity"]

MODELS = {"point": 1.0 / (4.0 * math.pi), "wall": 1.0 / (2.0 * math.pi)}


class LeakData(NamedTuple):
    """World-frame velocity components (n rows), see :func:`leak_data`.

    positions (n, 3) m; directions (n, 3) unit; values (n,) m/s (``V . direction``);
    variances (n,) (m/s)**2; position_cov (n, 3, 3) m**2; group (n,) int (rows with
    the same non-negative label share one position error; -1: independent);
    gate (n,) int, the input gate each row came from (the line's gate index from
    :func:`from_line_result`; :func:`concat` offsets it per part); from_vector (n,) bool.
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
    d = leak_data(pos[keep] @ R.T + t, dirs[keep] @ R.T, vals[keep], np.asarray(std)[keep] ** 2,
                  position_cov=pc, group=np.full(int(keep.sum()), int(group)), **kw)
    return d._replace(gate=np.flatnonzero(keep)[d.gate])      # the line's own gate index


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
