"""Planar rigid-motion helpers (SE(2)) shared by the camera-side methods.

Poses are ``(x, y, theta)`` in m and rad; a pose as a matrix is the 3 x 3 homogeneous
transform of Eq. 3.1 of the thesis. World and robot frames follow the project convention
(x forward, y left, z up; theta counter-clockwise from +x).
"""

from __future__ import annotations

import numpy as np

from ultrasound.errors import ShapeError

__all__ = ["se2", "se2_params", "se2_inverse", "compose", "camera_to_robot_motion",
           "integrate_increments", "fit_rigid_2d"]


def se2(x: float, y: float, theta: float) -> np.ndarray:
    """Homogeneous 3 x 3 matrix of the planar pose ``(x, y, theta)`` (Eq. 3.1).

    Example
    -------
    >>> se2(1.0, 0.0, 0.0) @ [0.0, 0.0, 1.0]
    array([1., 0., 1.])
    """
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def se2_params(m: np.ndarray) -> np.ndarray:
    """``(x, y, theta)`` of a homogeneous planar rigid transform ``m`` (3 x 3 or 2 x 3)."""
    m = np.asarray(m, dtype=float)
    if m.shape not in ((3, 3), (2, 3)):
        raise ShapeError(f"a planar transform must be 3 x 3 or 2 x 3, got {m.shape}")
    return np.array([m[0, 2], m[1, 2], np.arctan2(m[1, 0], m[0, 0])])


def se2_inverse(m: np.ndarray) -> np.ndarray:
    """Inverse of a 3 x 3 planar rigid transform."""
    r = m[:2, :2]
    out = np.eye(3)
    out[:2, :2] = r.T
    out[:2, 2] = -r.T @ m[:2, 2]
    return out


def compose(pose: np.ndarray, inc: np.ndarray) -> np.ndarray:
    """Pose ``pose`` (x, y, theta) followed by the body-frame increment ``inc`` (dx, dy, dtheta)."""
    x, y, th = pose
    dx, dy, dth = inc
    c, s = np.cos(th), np.sin(th)
    return np.array([x + c * dx - s * dy, y + s * dx + c * dy, th + dth])


def camera_to_robot_motion(inc_cam, r_c) -> np.ndarray:
    """Convert a planar motion of the top-view (camera) frame into the robot's motion.

    The top-view frame has its origin at ``r_c`` (m) in the robot frame and axes parallel to
    the robot's (the thesis mounts the camera so that R_c is along the robot's longitudinal
    axis and theta_c = theta_r). With ``T`` the translation by ``r_c``, the robot increment is
    ``T C T^-1`` (the rotation is unchanged, the translation gains ``(I - A) r_c``).

    Parameters
    ----------
    inc_cam : array_like, shape (..., 3)
        Increments ``(dx, dy, dtheta)`` of the top-view frame, in m and rad.
    r_c : array_like, shape (2,)
        Position of the top-view frame origin in the robot frame, m.

    Returns
    -------
    ndarray, shape (..., 3)
        Robot increments ``(dx, dy, dtheta)`` in the robot frame at the earlier time.

    Example
    -------
    >>> camera_to_robot_motion([0.0, 0.1, 0.0], [0.3, 0.0])  # pure translation is unchanged
    array([0. , 0.1, 0. ])
    """
    inc = np.asarray(inc_cam, dtype=float)
    r = np.asarray(r_c, dtype=float)
    if inc.shape[-1] != 3 or r.shape != (2,):
        raise ShapeError(f"inc_cam must be (..., 3) and r_c (2,), got {inc.shape} and {r.shape}")
    c, s = np.cos(inc[..., 2]), np.sin(inc[..., 2])
    out = inc.copy()
    out[..., 0] = inc[..., 0] + (1.0 - c) * r[0] + s * r[1]
    out[..., 1] = inc[..., 1] - s * r[0] + (1.0 - c) * r[1]
    return out


def integrate_increments(increments, start=(0.0, 0.0, 0.0), inc_cov=None, start_cov=None):
    """Chain body-frame increments into a trajectory, with first-order covariance propagation.

    Parameters
    ----------
    increments : array_like, shape (n, 3)
        Increment of frame k relative to frame k-1 (row 0 is usually zero), m and rad.
    start : array_like, shape (3,)
        Pose of frame 0.
    inc_cov : array_like, shape (n, 3, 3), optional
        Covariance of each increment.
    start_cov : array_like, shape (3, 3), optional
        Covariance of the start pose (default zero).

    Returns
    -------
    poses : ndarray, shape (n, 3)
    cov : ndarray, shape (n, 3, 3)

    Example
    -------
    >>> p, _ = integrate_increments([[0, 0, 0], [1, 0, np.pi / 2], [1, 0, 0]])
    >>> np.round(p[-1], 6)
    array([1.      , 1.      , 1.570796])
    """
    inc = np.asarray(increments, dtype=float)
    if inc.ndim != 2 or inc.shape[1] != 3:
        raise ShapeError(f"increments must have shape (n, 3), got {inc.shape}")
    n = inc.shape[0]
    q = np.zeros((n, 3, 3)) if inc_cov is None else np.asarray(inc_cov, dtype=float)
    poses = np.zeros((n, 3))
    cov = np.zeros((n, 3, 3))
    pose = np.asarray(start, dtype=float)
    p = np.zeros((3, 3)) if start_cov is None else np.asarray(start_cov, dtype=float)
    for k in range(n):
        th = pose[2]
        c, s = np.cos(th), np.sin(th)
        dx, dy, _ = inc[k]
        f = np.array([[1.0, 0.0, -s * dx - c * dy], [0.0, 1.0, c * dx - s * dy], [0.0, 0.0, 1.0]])
        g = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        pose = compose(pose, inc[k])
        p = f @ p @ f.T + g @ q[k] @ g.T
        poses[k] = pose
        cov[k] = p
    return poses, cov


def _kabsch(src: np.ndarray, dst: np.ndarray):
    """Least-squares rotation + translation with ``dst ~ A src + b`` (Eq. 3.3)."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    sxx = np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])
    sxy = np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    th = np.arctan2(sxy, sxx)
    c, s = np.cos(th), np.sin(th)
    rot = np.array([[c, -s], [s, c]])
    return th, md - rot @ ms


def fit_rigid_2d(src, dst, *, threshold: float, n_hypotheses: int = 300,
                 min_inliers: int = 6, rng=None):
    """Robust planar rigid fit (rotation + translation, no scale) of Eq. 3.3.

    Two-point RANSAC hypotheses, then least squares (closed-form Procrustes) on the inliers,
    iterated twice.

    Parameters
    ----------
    src, dst : array_like, shape (n, 2)
        Corresponding points; the model is ``dst = A src + b``.
    threshold : float
        Inlier distance, same unit as the points.
    n_hypotheses : int
        Number of RANSAC samples.
    min_inliers : int
        Fewer inliers than this is a failed fit.
    rng : numpy.random.Generator, optional

    Returns
    -------
    params : ndarray (3,) or None
        ``(bx, by, theta)`` of the transform, None when the fit failed.
    inliers : ndarray of bool, shape (n,)
    cov : ndarray (3, 3) or None
        Covariance of ``params`` from the inlier residuals.

    Example
    -------
    >>> src = np.random.default_rng(0).uniform(-1, 1, (50, 2))
    >>> p, inl, _ = fit_rigid_2d(src, src + [0.1, 0.0], threshold=1e-3)
    >>> np.round(p, 6) + 0.0
    array([0.1, 0. , 0. ])
    """
    src = np.asarray(src, dtype=float)
    dst = np.asarray(dst, dtype=float)
    n = src.shape[0]
    none = (None, np.zeros(n, dtype=bool), None)
    if n < max(2, min_inliers):
        return none
    rng = np.random.default_rng(0) if rng is None else rng
    i = rng.integers(0, n, n_hypotheses)
    j = rng.integers(0, n, n_hypotheses)
    keep = i != j
    i, j = i[keep], j[keep]
    vs = src[j] - src[i]
    vd = dst[j] - dst[i]
    th = np.arctan2(vd[:, 1], vd[:, 0]) - np.arctan2(vs[:, 1], vs[:, 0])
    c, s = np.cos(th), np.sin(th)
    bx = dst[i, 0] - (c * src[i, 0] - s * src[i, 1])
    by = dst[i, 1] - (s * src[i, 0] + c * src[i, 1])
    px = c[:, None] * src[None, :, 0] - s[:, None] * src[None, :, 1] + bx[:, None]
    py = s[:, None] * src[None, :, 0] + c[:, None] * src[None, :, 1] + by[:, None]
    err2 = (px - dst[None, :, 0]) ** 2 + (py - dst[None, :, 1]) ** 2
    counts = np.count_nonzero(err2 < threshold ** 2, axis=1)
    if counts.size == 0:
        return none
    inl = err2[int(np.argmax(counts))] < threshold ** 2
    th_b = 0.0
    b = np.zeros(2)
    for _ in range(3):
        if np.count_nonzero(inl) < min_inliers:
            return none
        th_b, b = _kabsch(src[inl], dst[inl])
        c, s = np.cos(th_b), np.sin(th_b)
        pred = src @ np.array([[c, s], [-s, c]]) + b
        inl = np.sum((pred - dst) ** 2, axis=1) < threshold ** 2
    m = int(np.count_nonzero(inl))
    if m < min_inliers:
        return none
    c, s = np.cos(th_b), np.sin(th_b)
    res = src[inl] @ np.array([[c, s], [-s, c]]) + b - dst[inl]
    sigma2 = max(float(np.sum(res ** 2)) / max(2 * m - 3, 1), 1e-12)
    centred = src[inl] - src[inl].mean(axis=0)
    spread = max(float(np.sum(centred ** 2)), 1e-12)
    var_th = sigma2 / spread
    # the translation is referred to the origin; its variance gains the lever arm of the centroid
    mc = src[inl].mean(axis=0)
    dmc = np.array([-s * mc[0] - c * mc[1], c * mc[0] - s * mc[1]])
    cov = np.zeros((3, 3))
    cov[:2, :2] = np.eye(2) * sigma2 / m + np.outer(dmc, dmc) * var_th
    cov[:2, 2] = cov[2, :2] = -dmc * var_th
    cov[2, 2] = var_th
    return np.array([b[0], b[1], th_b]), inl, cov
