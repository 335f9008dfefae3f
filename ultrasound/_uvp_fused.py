"""Fused numba kernels of the real-time UVP chain (:class:`ultrasound.uvp.LineProcessor`).

Two kernels, both compiled once (``cache=True``):

``chain``
    Two parallel passes in one call. (1) One task per RF row (pulse, receiver), read
    straight from the acquisition dtype (int16 or float32) and only over the samples
    that receiver's gates cover: mix every sample once with the precomputed carrier
    table ``exp(-2j pi f0 t)``, integrate the two-period Hann window at every covered
    sample (a contiguous FIR, which vectorises; the same sums as
    :func:`ultrasound.uvp.gate_iq`) and pick the gates' sub-samples into a small
    (receiver, pulse, gate x sub) IQ cube (7 x 64 x 768 for the benchmark), written
    contiguously (scattered stores with pulses contiguous were 4x slower). The FIR at
    every sample does ~4x the multiply-adds of the sub-samples alone but runs in SIMD;
    8-tap sums picked one by one were 2x slower. (2) One task per (receiver, block of
    gates): remove the regression wall-filter polynomials along slow time and accumulate
    R(0), R(lag) and the fast-time R(1, 0) of the Loupas estimator, every loop along the
    block's sub-samples (contiguous), so it vectorises too.
``estimate``
    One task per gate: Kasai/Loupas frequencies, the variance of each channel, validity,
    and the weighted least-squares vector with covariance, conditioning and principal
    direction: the arithmetic of :func:`ultrasound.uvp.process_line` and
    :func:`ultrasound.vector.solve`, with a 3 x 3 Jacobi eigen-solver in place of
    ``numpy.linalg.eigh``.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

@nb.njit(cache=True, fastmath=True)
def _mix(xr, cr, sr, yre, yim):
    for t in range(xr.shape[0]):
        x = np.float32(xr[t])
        yre[t] = x * cr[t]
        yim[t] = x * sr[t]


@nb.njit(cache=True, fastmath=True)
def _fir8(yre, yim, win, ore, oim, o_n):
    w0, w1, w2, w3 = win[0], win[1], win[2], win[3]
    w4, w5, w6, w7 = win[4], win[5], win[6], win[7]
    for t in range(o_n):
        ore[t] = (w0 * yre[t] + w1 * yre[t + 1] + w2 * yre[t + 2] + w3 * yre[t + 3]
                  + w4 * yre[t + 4] + w5 * yre[t + 5] + w6 * yre[t + 6] + w7 * yre[t + 7])
        oim[t] = (w0 * yim[t] + w1 * yim[t + 1] + w2 * yim[t + 2] + w3 * yim[t + 3]
                  + w4 * yim[t + 4] + w5 * yim[t + 5] + w6 * yim[t + 6] + w7 * yim[t + 7])


@nb.njit(cache=True, fastmath=True)
def _fir(yre, yim, win, ore, oim, o_n):
    for t in range(o_n):
        ore[t] = 0.0
        oim[t] = 0.0
    for s in range(win.shape[0]):
        ws = win[s]
        for t in range(o_n):
            ore[t] += ws * yre[t + s]
            oim[t] += ws * yim[t + s]


@nb.njit(cache=True, fastmath=True)
def row(rf, n, i, lo, hi, rel, cos_t, sin_t, win, iqr, iqi, yre, yim, ore, oim):
    # rel (I, G * M): window starts relative to lo[i]
    a0 = lo[i]
    t_n = hi[i] - a0
    l_n = win.shape[0]
    o_n = t_n - l_n + 1
    _mix(rf[n, i, a0:a0 + t_n], cos_t[a0:a0 + t_n], sin_t[a0:a0 + t_n], yre, yim)
    if l_n == 8:
        _fir8(yre, yim, win, ore, oim, o_n)
    else:
        _fir(yre, yim, win, ore, oim, o_n)
    ri = rel[i]
    outr = iqr[i, n]
    outi = iqi[i, n]
    for j in range(ri.shape[0]):
        k = ri[j]
        outr[j] = ore[k]
        outi[j] = oim[k]


@nb.njit(cache=True, fastmath=True)
def cells(i, g0, g1, m_n, iqr, iqi, qt, lag, r0, rk, r10, rkm, r0m):
    # gates g0..g1-1 of receiver i: columns j = g m_n + m of the (I, N, G * M) cube; every loop
    # runs along j (contiguous), so the wall filter and the correlations vectorise
    n_p = iqr.shape[1]
    p_n = qt.shape[0]
    j0 = g0 * m_n
    jn = (g1 - g0) * m_n
    yre = np.empty((n_p, jn), dtype=np.float32)
    yim = np.empty((n_p, jn), dtype=np.float32)
    for n in range(n_p):
        for j in range(jn):
            yre[n, j] = iqr[i, n, j0 + j]
            yim[n, j] = iqi[i, n, j0 + j]
    cre = np.empty(jn, dtype=np.float32)
    cim = np.empty(jn, dtype=np.float32)
    for p in range(p_n):                                 # regression wall filter: y -= q_p (q_p . y)
        cre[:] = 0.0
        cim[:] = 0.0
        for n in range(n_p):
            qn = qt[p, n]
            for j in range(jn):
                cre[j] += qn * yre[n, j]
                cim[j] += qn * yim[n, j]
        for n in range(n_p):
            qn = qt[p, n]
            for j in range(jn):
                yre[n, j] -= qn * cre[j]
                yim[n, j] -= qn * cim[j]
    a0 = np.zeros(jn, dtype=np.float32)
    akr = np.zeros(jn, dtype=np.float32)
    aki = np.zeros(jn, dtype=np.float32)
    bkr = np.zeros(jn, dtype=np.float32)
    bki = np.zeros(jn, dtype=np.float32)
    for n in range(n_p):
        for j in range(jn):
            a0[j] += yre[n, j] * yre[n, j] + yim[n, j] * yim[n, j]
    for n in range(n_p - lag):                           # conj(x_n) x_{n+lag}
        for j in range(jn):
            akr[j] += yre[n, j] * yre[n + lag, j] + yim[n, j] * yim[n + lag, j]
            aki[j] += yre[n, j] * yim[n + lag, j] - yim[n, j] * yre[n + lag, j]
    for n in range(n_p):                                 # fast time: conj(x_m) x_{m+1}
        for j in range(jn - 1):
            bkr[j] += yre[n, j] * yre[n, j + 1] + yim[n, j] * yim[n, j + 1]
            bki[j] += yre[n, j] * yim[n, j + 1] - yim[n, j] * yre[n, j + 1]
    for gg in range(g1 - g0):
        g = g0 + gg
        s0 = 0.0
        skr = 0.0
        ski = 0.0
        s10r = 0.0
        s10i = 0.0
        for m in range(m_n):
            j = gg * m_n + m
            s0 += a0[j]
            skr += akr[j]
            ski += aki[j]
            if m + 1 < m_n:
                s10r += bkr[j]
                s10i += bki[j]
            rkm[g, i, m] = complex(akr[j], aki[j]) / (n_p - lag)
            r0m[g, i, m] = a0[j] / n_p
        r0[g, i] = s0 / (m_n * n_p)
        rk[g, i] = complex(skr, ski) / (m_n * (n_p - lag))
        r10[g, i] = complex(s10r, s10i) / (max(m_n - 1, 1) * n_p)


@nb.njit(parallel=True, cache=True, fastmath=True)
def chain(rf, lo, hi, rel, g_n, cos_t, sin_t, win, qt, lag, iqr, iqi, r0, rk, r10, rkm, r0m, n_threads):
    # rf (N, I, S) int16/float32; lo, hi (I,) the samples receiver i's windows cover;
    # rel (I, G * M) int64 window starts relative to lo; g_n gates; cos_t, sin_t (S,) float32 mixer; win (L,) float32;
    # qt (P, N) float32 orthonormal wall-filter basis (P may be 0);
    # iqr, iqi (I, N, G * M) float32 scratch: the IQ cube, each RF row's sub-samples contiguous
    n_p, i_n, _ = rf.shape
    m_n = rel.shape[1] // g_n
    # 1) per RF row (pulse, receiver): mix every covered sample once, Hann-integrate at every
    #    covered sample (a contiguous FIR: both loops vectorise), pick the gates' sub-samples
    n_rows = n_p * i_n
    n_ch = max(1, min(n_threads, n_rows))
    t_max = 0
    for i in range(i_n):
        t_max = max(t_max, hi[i] - lo[i])
    for ch in nb.prange(n_ch):                           # one scratch allocation per thread
        yre = np.empty(t_max, dtype=np.float32)
        yim = np.empty(t_max, dtype=np.float32)
        ore = np.empty(t_max, dtype=np.float32)
        oim = np.empty(t_max, dtype=np.float32)
        for task in range(ch * n_rows // n_ch, (ch + 1) * n_rows // n_ch):
            row(rf, task // i_n, task % i_n, lo, hi, rel, cos_t, sin_t, win, iqr, iqi, yre, yim, ore, oim)
    # 2) per (receiver, block of gates): wall filter along slow time and the correlations,
    #    vectorised across the block's sub-samples
    n_bl = max(1, min(4, g_n))
    for task in nb.prange(i_n * n_bl):
        i = task // n_bl
        b = task % n_bl
        cells(i, b * g_n // n_bl, (b + 1) * g_n // n_bl, m_n, iqr, iqi, qt, lag, r0, rk, r10, rkm, r0m)


@nb.njit(cache=True, fastmath=False)
def eig3(a, lam, vec):
    # cyclic Jacobi on a symmetric 3 x 3; lam ascending, vec columns
    m = a.copy()
    for r in range(3):
        for c in range(3):
            vec[r, c] = 1.0 if r == c else 0.0
    scale = abs(m[0, 0]) + abs(m[1, 1]) + abs(m[2, 2]) + 1e-300
    for _ in range(50):
        off = abs(m[0, 1]) + abs(m[0, 2]) + abs(m[1, 2])
        if off <= 1e-17 * scale:
            break
        for pq in range(3):
            p = 0 if pq < 2 else 1
            qq = 1 if pq == 0 else 2
            apq = m[p, qq]
            if apq == 0.0:
                continue
            th = (m[qq, qq] - m[p, p]) / (2.0 * apq)
            t = (1.0 if th >= 0 else -1.0) / (abs(th) + math.sqrt(th * th + 1.0))
            cs = 1.0 / math.sqrt(t * t + 1.0)
            sn = t * cs
            for k in range(3):                       # m <- m J
                mkp = m[k, p]
                mkq = m[k, qq]
                m[k, p] = cs * mkp - sn * mkq
                m[k, qq] = sn * mkp + cs * mkq
            for k in range(3):                       # m <- J^T m
                mpk = m[p, k]
                mqk = m[qq, k]
                m[p, k] = cs * mpk - sn * mqk
                m[qq, k] = sn * mpk + cs * mqk
            for k in range(3):
                vkp = vec[k, p]
                vkq = vec[k, qq]
                vec[k, p] = cs * vkp - sn * vkq
                vec[k, qq] = sn * vkp + cs * vkq
    for k in range(3):
        lam[k] = m[k, k]
    for a_ in range(3):                              # sort ascending (3 elements)
        for b_ in range(2 - a_):
            if lam[b_] > lam[b_ + 1]:
                t = lam[b_]
                lam[b_] = lam[b_ + 1]
                lam[b_ + 1] = t
                for k in range(3):
                    t = vec[k, b_]
                    vec[k, b_] = vec[k, b_ + 1]
                    vec[k, b_ + 1] = t

@nb.njit(parallel=True, cache=True, fastmath=False)
def estimate(r0, rk, r10, rkm, r0m, rows, u, prf, lag, f0, loupas, m_eff, n_pairs, min_coh, max_cond,
             fd, var_fd, rho, f_mean, ch_valid, vel, cov, cond, flagged, valid, axial, axial_std, pdir,
             princ, princ_std):
    g_n, i_n = r0.shape
    m_n = rkm.shape[2]
    kf = prf / (2.0 * math.pi * lag)
    pi2_3 = math.pi * math.pi / 3.0
    for g in nb.prange(g_n):
        nw = np.zeros((3, 3))
        ng = np.zeros((3, 3))
        rhs = np.zeros(3)
        n_use = 0
        for i in range(i_n):
            z = rk[g, i]
            phi = math.atan2(z.imag, z.real)
            f = kf * phi
            fm = f0
            if loupas:
                z1 = r10[g, i]
                fm = f0 + f0 * math.atan2(z1.imag, z1.real) / (2.0 * math.pi)
                if not fm > 0:
                    fm = f0
                f = f * f0 / fm
            p0 = r0[g, i]
            mag = math.sqrt(z.real * z.real + z.imag * z.imag)
            rh = 0.0
            if p0 > 0:
                rh = min(max(mag / p0, 0.0), 1.0)
            rc = min(max(rh, 1e-3), 1.0 - 1e-9)
            v1 = min((1.0 - rc * rc) / (2.0 * rc * rc * max(n_pairs, 1.0)), pi2_3)
            wsum = 0.0
            acc = 0.0
            for m in range(m_n):
                zz = rkm[g, i, m] * z.conjugate()
                dv = math.atan2(zz.imag, zz.real)
                acc += r0m[g, i, m] * dv * dv
                wsum += r0m[g, i, m]
            v2 = min(acc / max(wsum, 1e-300) / max(m_eff, 1.0), pi2_3)
            var = max(v1, v2) * kf * kf
            if loupas:
                var = var * (f0 / fm) ** 2
            fd[g, i] = f
            var_fd[g, i] = var
            rho[g, i] = rh
            f_mean[g, i] = fm
            ok = (rh >= min_coh) and (p0 > 0)
            ch_valid[g, i] = ok
            if ok:
                n_use += 1
                w = 1.0 / var
                for k in range(3):
                    ak = rows[g, i, k]
                    rhs[k] += w * ak * f
                    for l_ in range(3):
                        nw[k, l_] += w * ak * rows[g, i, l_]
                        ng[k, l_] += ak * rows[g, i, l_]
        lam = np.empty(3)
        vec = np.empty((3, 3))
        eig3(ng, lam, vec)
        lmax = lam[2]
        n_dims = 0
        seen = np.zeros(3, dtype=np.bool_)
        for k in range(3):
            seen[k] = lmax > 0 and lam[k] > 1e-9 * lmax
            if seen[k]:
                n_dims += 1
        # project nw on the observed eigenvectors, unit block elsewhere, invert (3 x 3)
        sub = np.zeros((3, 3))
        for a_ in range(3):
            for b_ in range(3):
                if seen[a_] and seen[b_]:
                    s = 0.0
                    for k in range(3):
                        for l_ in range(3):
                            s += vec[k, a_] * nw[k, l_] * vec[l_, b_]
                    sub[a_, b_] = s
                elif a_ == b_:
                    sub[a_, b_] = 1.0
        det = (sub[0, 0] * (sub[1, 1] * sub[2, 2] - sub[1, 2] * sub[2, 1])
               - sub[0, 1] * (sub[1, 0] * sub[2, 2] - sub[1, 2] * sub[2, 0])
               + sub[0, 2] * (sub[1, 0] * sub[2, 1] - sub[1, 1] * sub[2, 0]))
        inv = np.empty((3, 3))
        inv[0, 0] = (sub[1, 1] * sub[2, 2] - sub[1, 2] * sub[2, 1]) / det
        inv[0, 1] = (sub[0, 2] * sub[2, 1] - sub[0, 1] * sub[2, 2]) / det
        inv[0, 2] = (sub[0, 1] * sub[1, 2] - sub[0, 2] * sub[1, 1]) / det
        inv[1, 0] = (sub[1, 2] * sub[2, 0] - sub[1, 0] * sub[2, 2]) / det
        inv[1, 1] = (sub[0, 0] * sub[2, 2] - sub[0, 2] * sub[2, 0]) / det
        inv[1, 2] = (sub[0, 2] * sub[1, 0] - sub[0, 0] * sub[1, 2]) / det
        inv[2, 0] = (sub[1, 0] * sub[2, 1] - sub[1, 1] * sub[2, 0]) / det
        inv[2, 1] = (sub[0, 1] * sub[2, 0] - sub[0, 0] * sub[2, 1]) / det
        inv[2, 2] = (sub[0, 0] * sub[1, 1] - sub[0, 1] * sub[1, 0]) / det
        for a_ in range(3):
            for b_ in range(3):
                s = 0.0
                for k in range(3):
                    if not seen[k]:
                        continue
                    for l_ in range(3):
                        if seen[l_]:
                            s += vec[a_, k] * inv[k, l_] * vec[b_, l_]
                cov[g, a_, b_] = s
        for a_ in range(3):
            s = 0.0
            for b_ in range(3):
                s += cov[g, a_, b_] * rhs[b_]
            vel[g, a_] = s
        lmin = np.inf
        for k in range(3):
            if seen[k] and lam[k] < lmin:
                lmin = lam[k]
        cnd = math.sqrt(lmax / lmin) if n_dims > 0 else np.inf
        cond[g] = cnd
        flagged[g] = (not math.isfinite(cnd)) or cnd > max_cond or n_use < max(n_dims, 2)
        valid[g] = n_use >= min(2, i_n)
        sgn = 1.0
        if vec[0, 2] * u[0] + vec[1, 2] * u[1] + vec[2, 2] * u[2] < 0:
            sgn = -1.0
        ax = 0.0
        pr = 0.0
        va = 0.0
        vp = 0.0
        for a_ in range(3):
            pdir[g, a_] = sgn * vec[a_, 2]
            ax += vel[g, a_] * u[a_]
            pr += vel[g, a_] * pdir[g, a_]
            for b_ in range(3):
                va += u[a_] * cov[g, a_, b_] * u[b_]
                vp += sgn * vec[a_, 2] * cov[g, a_, b_] * sgn * vec[b_, 2]
        axial[g] = ax
        axial_std[g] = math.sqrt(max(va, 0.0))
        princ[g] = pr
        princ_std[g] = math.sqrt(max(vp, 0.0))



def kernels():
    """The compiled kernels ``{"chain", "estimate"}`` (compiled, or loaded from the cache, on first use)."""
    return {"chain": chain, "estimate": estimate}
