"""Honest per-gate covariance of the UVP velocity vector: split-gate and neighbouring-gate calibration.

The weighted least-squares covariance ``Sigma_g = (A^T W A)^+`` of :func:`ultrasound.vector.solve`
assumes independent channel errors of the stated variances. Measured on simulated ensembles
(docs/uvp.md, "Covariance calibration") it is 2-3 times optimistic in standard deviation: the
receivers of one transmit see the same speckle, so their Doppler errors are correlated with a
smooth pattern across the aperture that the residuals of the fit cannot show (the chi^2 per
degree of freedom of the dense probe is 0.4, not > 1), and the pulse pairs of one ensemble are
not independent. This module measures the error of the fitted vector directly, from two kinds
of replicas of the same velocity that the chain already has, and recalibrates ``Sigma_g``:

* **split gate**: the two halves of a gate's IQ sub-samples (``rkm``) are fitted separately
  with the gate's own weights and rows; ``(V_A - V_B)(V_A - V_B)^T / 4`` estimates the
  covariance of the full-gate vector, cross-channel correlation included. It misses error
  that both halves share (a correlation length of the order of the gate: the sparse seed
  probe's wide shell).
* **neighbouring gates**: the second difference ``D = V_{g-1} - 2 V_g + V_{g+1}`` of
  independent speckle realizations of a smooth flow has covariance
  ``Sigma_{g-1} + 4 Sigma_g + Sigma_{g+1}`` if the stated covariances are right. It sees every
  error source, but flow curvature inflates it and errors shared by neighbouring gates
  deflate it.

Each is pooled over ``+-half`` gates relative to the stated covariance (whitened by
``Sigma^-1/2``), giving 3 x 3 correction matrices ``K_split`` and ``K_diff``; the reported
covariance is ``Sigma^1/2 K Sigma^1/2`` with ``K = K_split + pos(K_diff - K_split)``, the
smallest correction that covers both (``pos`` keeps the positive eigenvalues): each is a
lower bound under its own assumption. A gate that pools fewer than :data:`MIN_REPLICAS` = 3
replicas (one beside invalid gates) has a rank-deficient ``K`` that would state zero variance
along the directions no replica saw; there ``K = I + pos(K - I)``: never below the stated
covariance. The point estimate is not changed.

Everything here is compiled with ``njit(cache=True)`` on scalars and small arrays, with no
``numpy.linalg`` (a 3 x 3 Jacobi eigen-solver instead), so the fused real-time kernel
(:mod:`ultrasound.uvp._fused`) can call the same functions as the numpy reference chain
(:func:`ultrasound.uvp.process_line`):

* per gate, once its ``cov`` is known: :func:`split_gate_covariance` (no allocation);
* per line, after all gates: :func:`calibrate_line` (work arrays from :func:`line_work`),
  then :func:`line_stds` for ``axial_std`` and ``principal_std``.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from ..jit import njit

#: Replicas (split halves + second differences) a gate's pooled correction needs to be full rank;
#: with fewer, the correction is floored at the stated covariance (:func:`calibrate_finish`).
MIN_REPLICAS = 3

__all__ = ["split_gate_covariance", "calibrate_line", "calibrate_prepare", "prepare_gate", "prepare_difference",
           "calibrate_finish", "line_work", "gate_stds", "line_stds", "eig_sym3"]


@njit(cache=True)
def eig_sym3(a, lam, vec, m):
    """Eigen-decomposition of a symmetric 3 x 3 ``a`` (cyclic Jacobi): ``lam`` (3,) ascending,
    ``vec`` (3, 3) eigenvectors as columns; ``m`` (3, 3) scratch. ``a`` is not modified."""
    for r in range(3):
        for c in range(3):
            m[r, c] = 0.5 * (a[r, c] + a[c, r])
            vec[r, c] = 1.0 if r == c else 0.0
    scale = abs(m[0, 0]) + abs(m[1, 1]) + abs(m[2, 2]) + abs(m[0, 1]) + abs(m[0, 2]) + abs(m[1, 2]) + 1e-300
    for _ in range(60):
        off = abs(m[0, 1]) + abs(m[0, 2]) + abs(m[1, 2])
        if off <= 1e-16 * scale:
            break
        for pq in range(3):
            p = 0 if pq < 2 else 1
            q = 1 if pq == 0 else 2
            apq = m[p, q]
            if apq == 0.0:
                continue
            th = (m[q, q] - m[p, p]) / (2.0 * apq)
            t = (1.0 if th >= 0 else -1.0) / (abs(th) + math.sqrt(th * th + 1.0))
            cs = 1.0 / math.sqrt(t * t + 1.0)
            sn = t * cs
            for k in range(3):
                mkp = m[k, p]
                mkq = m[k, q]
                m[k, p] = cs * mkp - sn * mkq
                m[k, q] = sn * mkp + cs * mkq
            for k in range(3):
                mpk = m[p, k]
                mqk = m[q, k]
                m[p, k] = cs * mpk - sn * mqk
                m[q, k] = sn * mpk + cs * mqk
            for k in range(3):
                vkp = vec[k, p]
                vkq = vec[k, q]
                vec[k, p] = cs * vkp - sn * vkq
                vec[k, q] = sn * vkp + cs * vkq
    for k in range(3):
        lam[k] = m[k, k]
    for i in range(3):                               # sort ascending
        for j in range(2 - i):
            if lam[j] > lam[j + 1]:
                t = lam[j]
                lam[j] = lam[j + 1]
                lam[j + 1] = t
                for k in range(3):
                    t = vec[k, j]
                    vec[k, j] = vec[k, j + 1]
                    vec[k, j + 1] = t


@njit(cache=True, inline="always")
def _psd_roots(a, root, inv_root, lam, vec, m):
    """``root = a^1/2`` and ``inv_root = (a^+)^1/2`` of a symmetric PSD 3 x 3 (eigenvalues below
    1e-9 of the largest count as zero: the directions the fit does not see)."""
    eig_sym3(a, lam, vec, m)
    lmax = max(lam[2], 0.0)
    s0 = s1 = s2 = 0.0                                   # sqrt of the seen eigenvalues, 0 elsewhere
    i0 = i1 = i2 = 0.0
    if lmax > 0 and lam[0] > 1e-9 * lmax:
        s0 = math.sqrt(lam[0])
        i0 = 1.0 / s0
    if lmax > 0 and lam[1] > 1e-9 * lmax:
        s1 = math.sqrt(lam[1])
        i1 = 1.0 / s1
    if lmax > 0 and lam[2] > 1e-9 * lmax:
        s2 = math.sqrt(lam[2])
        i2 = 1.0 / s2
    for r in range(3):
        for c in range(3):
            p0 = vec[r, 0] * vec[c, 0]
            p1 = vec[r, 1] * vec[c, 1]
            p2 = vec[r, 2] * vec[c, 2]
            root[r, c] = p0 * s0 + p1 * s1 + p2 * s2
            inv_root[r, c] = p0 * i0 + p1 * i1 + p2 * i2


@njit(cache=True)
def split_gate_covariance(rkm, rk, f_mean, var, valid, rows, cov, kf, f0, loupas, out):
    """Covariance of one gate's vector from the fits of the two halves of its sub-samples.

    Parameters
    ----------
    rkm : (I, M) complex
        Lag-``k`` correlation of each receiver's sub-samples (as ``process_line`` and the fused
        kernel accumulate it; any common scale).
    rk : (I,) complex
        The gate's lag-``k`` correlation (the mean of ``rkm`` over sub-samples). Not needed by the
        arithmetic (the half-gate phase difference ``arg(z_A conj(z_B))`` is relative already);
        kept in the signature so that callers pass the gate's full correlation set.
    f_mean : (I,) float
        Mean RF frequency of the echoes, Hz (Loupas; ignored unless ``loupas``).
    var : (I,) float
        Variance of each channel's Doppler frequency, Hz**2 (the weights of the fit).
    valid : (I,) bool
        Channels used by the fit.
    rows : (I, 3) float
        Doppler sensitivities, Hz per (m/s).
    cov : (3, 3) float
        The fit's covariance ``(A^T W A)^+``, (m/s)**2.
    kf : float
        ``PRF / (2 pi lag)``, Hz per rad.
    f0 : float
        Centre frequency, Hz.
    loupas : bool
        Frequencies were scaled by ``f0 / f_mean`` (the Loupas estimator).
    out : (3, 3) float
        Receives ``(V_A - V_B)(V_A - V_B)^T / 4`` in (m/s)**2.

    Returns
    -------
    bool
        False (and ``out`` zero) when the gate has fewer than 2 sub-samples or no valid channel.
    """
    i_n, m_n = rkm.shape
    h = m_n // 2
    r0_ = 0.0
    r1_ = 0.0
    r2_ = 0.0
    n_use = 0
    for i in range(i_n):
        if not valid[i] or m_n < 2:
            continue
        n_use += 1
        za = 0.0 + 0.0j
        zb = 0.0 + 0.0j
        for m in range(h):
            za += rkm[i, m]
        for m in range(h, m_n):
            zb += rkm[i, m]
        p = za * zb.conjugate()
        dphi = math.atan2(p.imag, p.real)                                   # phase of half A - half B
        s = kf
        if loupas:
            fm = f_mean[i]
            if fm > 0:
                s = kf * f0 / fm
        df = s * dphi / var[i]                                            # w_i (f_A - f_B)
        r0_ += df * rows[i, 0]
        r1_ += df * rows[i, 1]
        r2_ += df * rows[i, 2]
    if n_use == 0:
        for a in range(3):
            for b in range(3):
                out[a, b] = 0.0
        return False
    d0 = cov[0, 0] * r0_ + cov[0, 1] * r1_ + cov[0, 2] * r2_                 # V_A - V_B = cov A^T W (f_A - f_B)
    d1 = cov[1, 0] * r0_ + cov[1, 1] * r1_ + cov[1, 2] * r2_
    d2 = cov[2, 0] * r0_ + cov[2, 1] * r1_ + cov[2, 2] * r2_
    out[0, 0] = 0.25 * d0 * d0
    out[0, 1] = 0.25 * d0 * d1
    out[0, 2] = 0.25 * d0 * d2
    out[1, 0] = 0.25 * d1 * d0
    out[1, 1] = 0.25 * d1 * d1
    out[1, 2] = 0.25 * d1 * d2
    out[2, 0] = 0.25 * d2 * d0
    out[2, 1] = 0.25 * d2 * d1
    out[2, 2] = 0.25 * d2 * d2
    return True


def line_work(n_gates):
    """Work arrays for :func:`calibrate_line` on ``n_gates`` gates (allocate once per line set-up)."""
    g = int(n_gates)
    return (np.empty((g, 3, 3)), np.empty((g, 3, 3)), np.empty((g, 3, 3)), np.empty((g, 3, 3)),
            np.empty(g, dtype=np.bool_), np.empty((8, 3, 3)))


@njit(cache=True, inline="always")
def _whiten(w, a, out):
    # out = w a w^T (w symmetric), as two 3 x 3 products (54 multiply-adds, not 729)
    t00 = a[0, 0] * w[0, 0] + a[0, 1] * w[0, 1] + a[0, 2] * w[0, 2]          # t = a w^T
    t01 = a[0, 0] * w[1, 0] + a[0, 1] * w[1, 1] + a[0, 2] * w[1, 2]
    t02 = a[0, 0] * w[2, 0] + a[0, 1] * w[2, 1] + a[0, 2] * w[2, 2]
    t10 = a[1, 0] * w[0, 0] + a[1, 1] * w[0, 1] + a[1, 2] * w[0, 2]
    t11 = a[1, 0] * w[1, 0] + a[1, 1] * w[1, 1] + a[1, 2] * w[1, 2]
    t12 = a[1, 0] * w[2, 0] + a[1, 1] * w[2, 1] + a[1, 2] * w[2, 2]
    t20 = a[2, 0] * w[0, 0] + a[2, 1] * w[0, 1] + a[2, 2] * w[0, 2]
    t21 = a[2, 0] * w[1, 0] + a[2, 1] * w[1, 1] + a[2, 2] * w[1, 2]
    t22 = a[2, 0] * w[2, 0] + a[2, 1] * w[2, 1] + a[2, 2] * w[2, 2]
    for r in range(3):
        out[r, 0] = w[r, 0] * t00 + w[r, 1] * t10 + w[r, 2] * t20
        out[r, 1] = w[r, 0] * t01 + w[r, 1] * t11 + w[r, 2] * t21
        out[r, 2] = w[r, 0] * t02 + w[r, 1] * t12 + w[r, 2] * t22


@njit(cache=True, inline="always")
def prepare_gate(g, cov, split, have_split, usable, root, inv_root, k_split, ws):
    """The part of :func:`calibrate_prepare` that needs gate ``g`` only: the roots of ``cov[g]`` and
    the whitened split estimate ``k_split[g]``."""
    _psd_roots(cov[g], root[g], inv_root[g], ws[0, 0], ws[1], ws[2])
    if usable[g] and have_split[g]:
        _whiten(inv_root[g], split[g], k_split[g])


@njit(cache=True, inline="always")
def prepare_difference(g, vel, cov, usable, k_diff, have_diff, ws, d_off=0):
    """The part of :func:`calibrate_prepare` that needs the neighbours: the whitened outer product of
    the second difference centred on gate ``g``, into ``k_diff[g - d_off]``, ``have_diff[g - d_off]``
    (``d_off``: a caller's local buffer starting at gate ``d_off``)."""
    g_n = vel.shape[0]
    lam = ws[0, 0]
    vec = ws[1]
    m = ws[2]
    sd = ws[3]
    wd = ws[4]
    dummy = ws[5]
    j = g - d_off
    have_diff[j] = False
    if 0 < g < g_n - 1 and usable[g - 1] and usable[g] and usable[g + 1]:
        for r in range(3):
            for c in range(3):
                sd[r, c] = cov[g - 1, r, c] + 4.0 * cov[g, r, c] + cov[g + 1, r, c]
        _psd_roots(sd, dummy, wd, lam, vec, m)
        for r in range(3):
            s = 0.0
            for c in range(3):
                s += wd[r, c] * (vel[g - 1, c] - 2.0 * vel[g, c] + vel[g + 1, c])
            lam[r] = s
        for r in range(3):
            for c in range(3):
                k_diff[j, r, c] = lam[r] * lam[c]
        have_diff[j] = True


@njit(cache=True, inline="always")
def calibrate_prepare(g, vel, cov, split, have_split, usable, root, inv_root, k_split, k_diff, have_diff, ws):
    """First pass of :func:`calibrate_line` for gate ``g`` (independent between gates: may run in
    parallel, one ``ws`` (8, 3, 3) per thread): the roots of ``cov[g]``, the whitened split estimate
    ``k_split[g]`` and the whitened outer product of the second difference centred on ``g``
    (:func:`prepare_gate`, then :func:`prepare_difference`)."""
    prepare_gate(g, cov, split, have_split, usable, root, inv_root, k_split, ws)
    prepare_difference(g, vel, cov, usable, k_diff, have_diff, ws)


@njit(cache=True, inline="always")
def calibrate_finish(g, cov, have_split, usable, half, out, root, k_split, k_diff, have_diff, ws, d_off=0):
    """Second pass of :func:`calibrate_line` for gate ``g`` (after :func:`calibrate_prepare` of every
    gate; independent between gates): pool over ``g - half .. g + half`` and write ``out[g]``.
    ``k_diff``, ``have_diff`` are indexed ``gate - d_off`` (a caller's local buffer)."""
    g_n = cov.shape[0]
    if not usable[g]:
        out[g] = cov[g]
        return
    lam = ws[0, 0]
    vec = ws[1]
    m = ws[2]
    sd = ws[3]
    kb = ws[6]
    kd = ws[7]
    nb_ = 0
    nd_ = 0
    for r in range(3):
        for c in range(3):
            kb[r, c] = 0.0
            kd[r, c] = 0.0
    for j in range(max(0, g - half), min(g_n, g + half + 1)):
        if usable[j] and have_split[j]:
            nb_ += 1
            for r in range(3):
                for c in range(3):
                    kb[r, c] += k_split[j, r, c]
        if have_diff[j - d_off]:
            nd_ += 1
            for r in range(3):
                for c in range(3):
                    kd[r, c] += k_diff[j - d_off, r, c]
    if nb_ == 0 and nd_ == 0:
        out[g] = cov[g]
        return
    for r in range(3):
        for c in range(3):
            kb[r, c] = kb[r, c] / nb_ if nb_ > 0 else 0.0
            kd[r, c] = kd[r, c] / nd_ if nd_ > 0 else 0.0
    if nd_ > 0:
        # K = K_split + pos(K_diff - K_split): covers both
        for r in range(3):
            for c in range(3):
                m[r, c] = kd[r, c] - kb[r, c]
        eig_sym3(m, lam, vec, sd)
        for r in range(3):
            for c in range(3):
                s = 0.0
                for k in range(3):
                    if lam[k] > 0:
                        s += vec[r, k] * lam[k] * vec[c, k]
                kb[r, c] += s
    if nb_ + nd_ < MIN_REPLICAS:
        # fewer replicas than dimensions (a gate beside invalid ones): K has rank nb_ + nd_ < 3 and
        # would state zero variance along the directions no replica saw (a principal std of
        # 0.02 mm/s beside 0.4 mm/s on the same noise-level line). Floor it at the stated
        # covariance there: K = I + pos(K - I).
        for r in range(3):
            for c in range(3):
                m[r, c] = kb[r, c] - (1.0 if r == c else 0.0)
        eig_sym3(m, lam, vec, sd)
        for r in range(3):
            for c in range(3):
                s = 1.0 if r == c else 0.0
                for k in range(3):
                    if lam[k] > 0:
                        s += vec[r, k] * lam[k] * vec[c, k]
                kb[r, c] = s
    _whiten(root[g], kb, out[g])


@njit(cache=True)
def calibrate_line(vel, cov, split, have_split, usable, half, out, root, inv_root, k_split, k_diff, have_diff, ws):
    """Recalibrate the covariances of one line's gates (see the module docstring).

    Parameters
    ----------
    vel : (G, 3) float
        Fitted velocities, m/s.
    cov : (G, 3, 3) float
        Their stated covariances ``(A^T W A)^+``, (m/s)**2.
    split : (G, 3, 3) float
        :func:`split_gate_covariance` of each gate (ignored where ``have_split`` is False).
    have_split : (G,) bool
        Gates whose split estimate exists.
    usable : (G,) bool
        Gates with a vector (``LineResult.valid``); the others keep ``cov``.
    half : int
        Pool over gates ``g - half .. g + half`` (2 in :func:`ultrasound.uvp.process_line`).
    out : (G, 3, 3) float
        The calibrated covariances, (m/s)**2 (may not alias ``cov``).
    root, inv_root, k_split, k_diff : (G, 3, 3) float; have_diff : (G,) bool; ws : (8, 3, 3) float
        Work arrays (:func:`line_work`).

    Notes
    -----
    Where a gate's window has neither a split estimate nor a second difference, ``out = cov``.
    The two loops are :func:`calibrate_prepare` and :func:`calibrate_finish` over the gates; a
    parallel caller may run each loop in ``prange`` with one ``ws`` per thread.
    """
    g_n = vel.shape[0]
    for g in range(g_n):
        calibrate_prepare(g, vel, cov, split, have_split, usable, root, inv_root, k_split, k_diff, have_diff, ws)
    for g in range(g_n):
        calibrate_finish(g, cov, have_split, usable, half, out, root, k_split, k_diff, have_diff, ws)


@njit(cache=True, inline="always")
def gate_stds(g, cov, u, pdir, axial_std, principal_std):
    """``axial_std[g] = sqrt(u^T cov_g u)`` and ``principal_std[g] = sqrt(p_g^T cov_g p_g)`` (m/s)."""
    va = 0.0
    vp = 0.0
    for a in range(3):
        for b in range(3):
            va += u[a] * cov[g, a, b] * u[b]
            vp += pdir[g, a] * cov[g, a, b] * pdir[g, b]
    axial_std[g] = math.sqrt(max(va, 0.0))
    principal_std[g] = math.sqrt(max(vp, 0.0))


@njit(cache=True)
def line_stds(cov, u, pdir, axial_std, principal_std):
    """:func:`gate_stds` of every gate."""
    for g in range(cov.shape[0]):
        gate_stds(g, cov, u, pdir, axial_std, principal_std)
