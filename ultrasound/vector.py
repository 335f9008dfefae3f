"""Velocity vectors from multi-receiver Doppler shifts: weighted least squares with covariance.

Model (thesis Eq. A.2): the Doppler frequency seen by receive channel ``i`` of a gate is

    f_Di = (f0 / c) (e_tx + e_rx_i) . V

with **both unit vectors pointing from the gate back toward the sensor**: ``e_tx``
toward the transmit aperture (minus the beam direction for a plane wave), ``e_rx_i``
toward receiving element ``i``. A positive ``f_D`` means an approaching scatterer (the
convention of :mod:`ultrasound.doppler`). For a monostatic channel ``e_tx = e_rx = -u``
and ``f_D = -2 f0 (u . V) / c``.

:func:`reconstruct` solves ``A V = f`` with rows ``a_i = (f0 / c)(e_tx + e_rx_i)`` and
weights ``1 / var_i``::

    V = (A^T W A)^+ A^T W f,      Cov(V) = (A^T W A)^+

The pseudo-inverse keeps only the directions the channels see: when all rows lie in a
plane (one linear sub-array) the fit is 2D in that plane and the covariance has no
component across it; with both sub-arrays it is 3D. The **conditioning figure** is
``sqrt(lambda_max / lambda_min)`` of the unweighted geometric matrix ``sum a_i a_i^T``
over the valid channels, i.e. the ratio of the lateral to the axial noise for equal
channel noise (about 40 at 0.1 m for 7 elements at 2.5 mm pitch). Gates above
``max_condition`` (or with fewer valid channels than unknowns) are **flagged**, not
dropped; their vectors and covariances are still returned.

Examples
--------
>>> import numpy as np
>>> from ultrasound.vector import reconstruct
>>> f0, c = 4e6, 1480.0
>>> gate = np.array([0.05, 0.0, 0.0])
>>> elems = np.stack([np.zeros(7), (np.arange(7) - 3) * 2.5e-3, np.zeros(7)], axis=1)
>>> e_rx = (elems - gate) / np.linalg.norm(elems - gate, axis=1, keepdims=True)
>>> e_tx = np.array([-1.0, 0.0, 0.0])
>>> v_true = np.array([0.02, 0.01, 0.0])
>>> fd = f0 / c * (e_tx + e_rx) @ v_true
>>> fit = reconstruct(fd, np.ones(7), e_tx, e_rx, f0=f0, c=c)
>>> np.round(fit.velocity, 6).tolist(), int(fit.n_dims)
([0.02, 0.01, 0.0], 2)
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .validate import finite_array, positive
from .errors import DataError, ParameterError, ShapeError

__all__ = ["VectorFit", "reconstruct", "solve", "design_matrix", "angle_spread", "unit_vectors"]


class VectorFit(NamedTuple):
    """Result of :func:`reconstruct` (shapes for ``n_gates`` leading dims ``...``).

    velocity : (..., 3) m/s, sensor frame.
    covariance : (..., 3, 3) (m/s)**2.
    condition : (...,) conditioning figure (lateral/axial noise ratio), inf if unsolvable.
    flagged : (...,) bool, ill-conditioned or too few valid channels.
    n_dims : (...,) int, dimensions solved (2 in a sub-array's plane, 3 across both).
    residual : (...,) weighted RMS residual (dimensionless chi, ~1 when ``var`` is right).
    """

    velocity: np.ndarray
    covariance: np.ndarray
    condition: np.ndarray
    flagged: np.ndarray
    n_dims: np.ndarray
    residual: np.ndarray


def unit_vectors(frm, to) -> np.ndarray:
    """Unit vectors ``(to - frm) / |to - frm|`` (broadcast, (..., 3))."""
    d = np.asarray(to, dtype=np.float64) - np.asarray(frm, dtype=np.float64)
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    if np.any(n == 0):
        raise ParameterError("a gate coincides with an element position; unit vector undefined")
    return d / n


def _dirs(name, e, shape_ch):
    a = finite_array(name, e, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise ShapeError(f"{name} must have shape (..., 3) or (..., n_channels, 3), got {a.shape}")
    nrm = np.linalg.norm(a, axis=-1)
    if np.any(np.abs(nrm - 1.0) > 1e-6):
        raise ParameterError(f"{name} must hold unit vectors; norms range {nrm.min():.6g}..{nrm.max():.6g}")
    return a


def design_matrix(e_tx, e_rx, *, f0, c) -> np.ndarray:
    """Rows ``(f0 / c)(e_tx + e_rx_i)`` in Hz per (m/s), shape (..., n_channels, 3).

    ``e_tx`` is (..., 3) (one transmit direction per gate) or (..., n_channels, 3).
    """
    f0 = positive("f0", f0, "Hz")
    c = positive("c", c, "m/s")
    rx = _dirs("e_rx", e_rx, None)
    tx = _dirs("e_tx", e_tx, None)
    if tx.ndim == rx.ndim - 1:
        tx = tx[..., None, :]
    try:
        return (f0 / c) * (tx + rx)
    except ValueError:
        raise ShapeError(f"e_tx {tx.shape} and e_rx {rx.shape} do not broadcast; expected e_tx (..., 3) "
                         f"and e_rx (..., n_channels, 3)") from None


def angle_spread(e_rx, valid=None) -> np.ndarray:
    """Largest angle (rad) between the receive directions of a gate's (valid) channels.

    Examples
    --------
    >>> import numpy as np
    >>> e = np.array([[np.cos(a), np.sin(a), 0] for a in np.deg2rad([-5.0, 0.0, 5.0])])
    >>> round(float(np.rad2deg(angle_spread(e))), 6)
    10.0
    """
    e = _dirs("e_rx", e_rx, None)
    cosm = np.einsum("...ik,...jk->...ij", e, e)
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        pair = v[..., :, None] & v[..., None, :]
        cosm = np.where(pair, cosm, 1.0)
    return np.arccos(np.clip(np.min(cosm, axis=(-2, -1)), -1.0, 1.0))


def reconstruct(f_doppler, var, e_tx, e_rx, *, f0, c, max_condition=100.0, valid=None) -> VectorFit:
    """Weighted least-squares velocity vector per gate from per-channel Doppler shifts.

    Parameters
    ----------
    f_doppler : (..., n_channels) array_like
        Doppler frequency per receive channel, Hz (positive = approaching).
    var : (..., n_channels) array_like or float
        Variance of each ``f_doppler`` estimate, Hz**2 (> 0). ``inf`` gives a channel
        zero weight.
    e_tx : (..., 3) or (..., n_channels, 3) array_like
        Unit vector from the gate toward the transmit aperture.
    e_rx : (..., n_channels, 3) array_like
        Unit vectors from the gate toward each receiving element.
    f0 : float
        Centre frequency, Hz.
    c : float
        Speed of sound, m/s.
    max_condition : float
        Gates whose conditioning figure exceeds this are flagged (default 100).
    valid : (..., n_channels) bool array_like, optional
        Channels to use (others get zero weight).

    Returns
    -------
    VectorFit
        ``(velocity, covariance, condition, flagged, n_dims, residual)``; see the class.

    Raises
    ------
    ShapeError
        If the shapes do not match.
    DataError
        If ``var`` holds values <= 0 or NaN.
    """
    return solve(f_doppler, var, design_matrix(e_tx, e_rx, f0=f0, c=c), max_condition=max_condition,
                 valid=valid)


def solve(f_doppler, var, rows, *, max_condition=100.0, valid=None) -> VectorFit:
    """Weighted least squares of ``rows @ V = f_doppler``, the engine of :func:`reconstruct`.

    ``rows`` (..., n_channels, 3) in Hz per (m/s) are the sensitivities ``d f_Di / d V``:
    ``(f0 / c)(e_tx + e_rx_i)`` for a point gate (:func:`design_matrix`), or the
    measurement-volume averages of :func:`ultrasound.uvp.effective_rows`. Other
    arguments and the result as in :func:`reconstruct`.

    Examples
    --------
    >>> import numpy as np
    >>> rows = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    >>> fit = solve(np.array([1.0, 1.0]), np.ones(2), rows)
    >>> fit.velocity.tolist(), int(fit.n_dims)
    ([1.0, 0.5, 0.0], 2)
    """
    f = finite_array("f_doppler", f_doppler, dtype=np.float64)
    if f.ndim < 1:
        raise ShapeError("f_doppler must have a channel axis, shape (..., n_channels)")
    a = finite_array("rows", rows, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise ShapeError(f"rows must have shape (..., n_channels, 3), got {a.shape}")
    try:
        a = np.broadcast_to(a, f.shape + (3,))
    except ValueError:
        raise ShapeError(f"f_doppler {f.shape} does not match the direction vectors {a.shape[:-1]} "
                         f"(expected (..., n_channels))") from None
    v = np.asarray(var, dtype=np.float64)
    if np.any(np.isnan(v)) or np.any(v <= 0):
        raise DataError("var must be > 0 (Hz**2) or inf for an unused channel; got NaN or values <= 0")
    try:
        v = np.broadcast_to(v, f.shape)
    except ValueError:
        raise ShapeError(f"var {v.shape} does not broadcast to f_doppler {f.shape}") from None
    mc = positive("max_condition", max_condition)
    w = 1.0 / v
    use = np.isfinite(v)
    if valid is not None:
        try:
            use = use & np.broadcast_to(np.asarray(valid, dtype=bool), f.shape)
        except ValueError:
            raise ShapeError(f"valid {np.shape(valid)} does not broadcast to f_doppler {f.shape}") from None
    w = np.where(use, w, 0.0)
    # normal equations (…,3,3) and right-hand side (…,3)
    nw = np.einsum("...i,...ik,...il->...kl", w, a, a)
    rhs = np.einsum("...i,...ik,...i->...k", w, a, f)
    ng = np.einsum("...i,...ik,...il->...kl", use.astype(np.float64), a, a)
    # subspace the channels observe: from the (scale-free) geometric matrix
    lam_g, vec_g = np.linalg.eigh(ng)                          # ascending
    lam_max = lam_g[..., -1:]
    seen = lam_g > 1e-9 * np.where(lam_max > 0, lam_max, 1.0)
    seen &= lam_max > 0
    n_dims = np.sum(seen, axis=-1)
    # project the weighted normal matrix on the observed subspace and invert there
    p = vec_g * seen[..., None, :]                              # (…,3,3) columns kept
    nw_sub = np.einsum("...ki,...kl,...lj->...ij", p, nw, p)
    nw_sub = nw_sub + (~seen)[..., :, None] * np.eye(3)       # unit block on unseen directions
    with np.errstate(all="ignore"):
        inv_sub = np.linalg.inv(nw_sub)
        cov = np.einsum("...ik,...kl,...jl->...ij", p, inv_sub, p)
        vel = np.einsum("...ij,...j->...i", cov, rhs)
        lam_min = np.where(seen, lam_g, np.inf).min(axis=-1)
        cond = np.where(n_dims > 0, np.sqrt(lam_g[..., -1] / lam_min), np.inf)
        res = f - np.einsum("...ik,...k->...i", a, vel)
        n_use = use.sum(axis=-1)
        dof = np.maximum(n_use - n_dims, 1)
        chi = np.sqrt(np.sum(w * res**2, axis=-1) / dof)
    flagged = (~np.isfinite(cond)) | (cond > mc) | (n_use < np.maximum(n_dims, 2))
    return VectorFit(vel, cov, cond, flagged, n_dims, chi)
