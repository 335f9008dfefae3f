"""Fused numba kernel of the real-time UVP chain (:class:`ultrasound.uvp.LineProcessor`).

One parallel call, :func:`line`, compiled once (``cache=True``), one task per block of
gates (all receivers and pulses of those gates, so every thread runs one block start to
finish and the chain has a single parallel region):

1. Demodulation, per (receiver, pulse) over only the RF samples the block's windows of
   that receiver cover, read straight from the acquisition dtype (int16 or float32). The
   mixer and the two-period Hann window are one complex table
   ``W[s] = w[s] exp(-2j pi f0 s / fs)``: the sub-sample whose window starts at sample
   ``a`` is ``exp(-2j pi f0 (t0 + a / fs)) sum_s W[s] x[a + s]``, the same sum as
   :func:`ultrasound.uvp.gate_iq`. The leading phase factor is constant along slow time,
   so it cancels in R(0) and R(lag); only its ratio between neighbouring sub-samples
   enters the fast-time R(1, 0) of the Loupas estimator, and is applied there, once per
   sub-sample. What is left is a contiguous FIR with fixed taps (vectorises), evaluated
   over the covered samples, and the sub-samples picked from it. Taps of ``W`` that are
   zero to rounding are dropped: for ``fs = 4 f0`` (the shipped 4 MHz probe at 16 MHz) the
   real part has 4 taps and the imaginary part 4, an unrolled stencil, 8 multiply-adds per
   sample instead of 2 (mixing) + 16.
2. Regression wall filter (orthonormal basis ``Q``): the projections ``Q^T y`` are
   accumulated as each pulse's sub-samples are picked, the filtered rows then formed in
   one pass that also accumulates R(0), R(lag) and the fast-time R(1, 0), every loop
   along the block's sub-samples (contiguous, vectorises; the block stays in cache).
3. Per gate of the block: Kasai/Loupas frequencies, the variance of each channel,
   validity, and the weighted least-squares vector with covariance, conditioning and
   principal direction: the arithmetic of :func:`ultrasound.uvp.process_line` and
   :func:`ultrasound.vector.solve`, with a 3 x 3 Jacobi eigen-solver in place of
   ``numpy.linalg.eigh``.

Floating-point flags allow contraction and reassociation but not "no NaN / no inf", so a
non-finite sample still reaches R(0), where :class:`~ultrasound.uvp.LineProcessor` finds it.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

_FM = {"contract", "reassoc", "nsz", "arcp", "afn"}


@nb.njit(cache=True, fastmath=_FM)
def _stencil44(xb, o_n, ri, rv, ii, iv, er, ei):
    # 4 real + 4 imaginary taps (fs = 4 f0), unrolled
    # (shifted views: a loop index plus a runtime offset would need a wrap-around test per load)
    x0, x1, x2, x3 = xb[ri[0]:], xb[ri[1]:], xb[ri[2]:], xb[ri[3]:]
    y0, y1, y2, y3 = xb[ii[0]:], xb[ii[1]:], xb[ii[2]:], xb[ii[3]:]
    v0, v1, v2, v3 = rv[0], rv[1], rv[2], rv[3]
    u0, u1, u2, u3 = iv[0], iv[1], iv[2], iv[3]
    for t in range(o_n):
        er[t] = v0 * x0[t] + v1 * x1[t] + v2 * x2[t] + v3 * x3[t]
        ei[t] = u0 * y0[t] + u1 * y1[t] + u2 * y2[t] + u3 * y3[t]


@nb.njit(cache=True, fastmath=_FM)
def _stencil(xb, o_n, ri, rv, ii, iv, er, ei):
    # any taps: one contiguous pass per tap
    for t in range(o_n):
        er[t] = 0.0
        ei[t] = 0.0
    for k in range(ri.shape[0]):
        xs = xb[ri[k]:]
        v = rv[k]
        for t in range(o_n):
            er[t] += v * xs[t]
    for k in range(ii.shape[0]):
        xs = xb[ii[k]:]
        v = iv[k]
        for t in range(o_n):
            ei[t] += v * xs[t]


@nb.njit(cache=True, fastmath=_FM)
def block(b, rf, bounds, seg_lo, seg_hi, rel, m_n, l_n, ri, rv, ii, iv, qt, lag, dre, dim,
          r0, rk, r10, rkm, r0m, xb, er, ei):
    # gates bounds[b]..bounds[b+1]-1, every receiver: demodulate, wall-filter, correlate
    n_p, i_n, _ = rf.shape
    p_n = qt.shape[0]
    g0 = bounds[b]
    g1 = bounds[b + 1]
    j0 = g0 * m_n
    jn = (g1 - g0) * m_n
    yr = np.empty((n_p, jn), dtype=np.float32)
    yi = np.empty((n_p, jn), dtype=np.float32)
    cr = np.empty((p_n, jn), dtype=np.float32)
    ci = np.empty((p_n, jn), dtype=np.float32)
    a0 = np.empty(jn, dtype=np.float32)
    akr = np.empty(jn, dtype=np.float32)
    aki = np.empty(jn, dtype=np.float32)
    bkr = np.empty(jn, dtype=np.float32)
    bki = np.empty(jn, dtype=np.float32)
    fast = ri.shape[0] == 4 and ii.shape[0] == 4
    for i in range(i_n):
        a = seg_lo[i, b]
        t_n = seg_hi[i, b] - a
        o_n = t_n - l_n + 1
        reli = rel[i, j0:j0 + jn]
        cr[:, :] = 0.0
        ci[:, :] = 0.0
        for n in range(n_p):
            x = rf[n, i, a:a + t_n]
            for t in range(t_n):
                xb[t] = np.float32(x[t])
            if fast:
                _stencil44(xb, o_n, ri, rv, ii, iv, er, ei)
            else:
                _stencil(xb, o_n, ri, rv, ii, iv, er, ei)
            yrn = yr[n]
            yin = yi[n]
            for k in range(jn):
                yrn[k] = er[reli[k]]
                yin[k] = ei[reli[k]]
            for p in range(p_n):                         # projections Q^T y, as the rows arrive
                q = qt[p, n]
                crp = cr[p]
                cip = ci[p]
                for k in range(jn):
                    crp[k] += q * yrn[k]
                    cip[k] += q * yin[k]
        a0[:] = 0.0
        akr[:] = 0.0
        aki[:] = 0.0
        bkr[:] = 0.0
        bki[:] = 0.0
        for n in range(n_p):
            yrn = yr[n]
            yin = yi[n]
            for p in range(p_n):                         # y <- y - Q Q^T y
                q = qt[p, n]
                crp = cr[p]
                cip = ci[p]
                for k in range(jn):
                    yrn[k] -= q * crp[k]
                    yin[k] -= q * cip[k]
            for k in range(jn):
                a0[k] += yrn[k] * yrn[k] + yin[k] * yin[k]
            for k in range(jn - 1):                      # fast time: conj(x_m) x_{m+1}
                bkr[k] += yrn[k] * yrn[k + 1] + yin[k] * yin[k + 1]
                bki[k] += yrn[k] * yin[k + 1] - yin[k] * yrn[k + 1]
            if n >= lag:                                 # slow time: conj(x_{n-lag}) x_n
                ypr = yr[n - lag]
                ypi = yi[n - lag]
                for k in range(jn):
                    akr[k] += ypr[k] * yrn[k] + ypi[k] * yin[k]
                    aki[k] += ypr[k] * yin[k] - ypi[k] * yrn[k]
        for gg in range(g1 - g0):
            g = g0 + gg
            s0 = 0.0
            skr = 0.0
            ski = 0.0
            s10r = 0.0
            s10i = 0.0
            for m in range(m_n):
                k = gg * m_n + m
                s0 += a0[k]
                skr += akr[k]
                ski += aki[k]
                if m + 1 < m_n:                          # the carrier phase step between sub-samples
                    d_r = dre[i, j0 + k]
                    d_i = dim[i, j0 + k]
                    s10r += d_r * bkr[k] - d_i * bki[k]
                    s10i += d_r * bki[k] + d_i * bkr[k]
                rkm[g, i, m] = complex(akr[k], aki[k]) / (n_p - lag)
                r0m[g, i, m] = a0[k] / n_p
            r0[g, i] = s0 / (m_n * n_p)
            rk[g, i] = complex(skr, ski) / (m_n * (n_p - lag))
            r10[g, i] = complex(s10r, s10i) / (max(m_n - 1, 1) * n_p)


@nb.njit(parallel=True, cache=True, fastmath=_FM)
def line(rf, bounds, seg_lo, seg_hi, rel, m_n, l_n, ri, rv, ii, iv, qt, lag, dre, dim, r0, rk, r10, rkm, r0m,
         rows, u, prf, f0, loupas, m_eff, n_pairs, min_coh, max_cond, fd, var_fd, rho, f_mean, ch_valid, vel, cov,
         cond, flagged, valid, axial, axial_std, pdir, princ, princ_std):
    # rf (N, I, S) int16/float32; bounds (B + 1,) gate blocks; seg_lo, seg_hi (I, B) the RF samples block b's
    # windows of receiver i cover; rel (I, G * M) window starts relative to seg_lo of their block; l_n window
    # length; ri, rv / ii, iv (taps, offsets and float32 values) of Re W / Im W; qt (P, N) float32
    # orthonormal wall-filter basis (P may be 0); dre, dim (I, G * M) exp(-2j pi f0 (a_{m+1} - a_m) / fs)
    n_bl = bounds.shape[0] - 1
    t_max = 0
    for i in range(seg_lo.shape[0]):
        for b in range(n_bl):
            t_max = max(t_max, seg_hi[i, b] - seg_lo[i, b])
    for b in nb.prange(n_bl):
        xb = np.empty(t_max, dtype=np.float32)
        er = np.empty(t_max, dtype=np.float32)
        ei = np.empty(t_max, dtype=np.float32)
        ws = np.empty((8, 3, 3))
        block(b, rf, bounds, seg_lo, seg_hi, rel, m_n, l_n, ri, rv, ii, iv, qt, lag, dre, dim,
              r0, rk, r10, rkm, r0m, xb, er, ei)
        for g in range(bounds[b], bounds[b + 1]):
            gate_estimate(g, r0, rk, r10, rkm, r0m, rows, u, prf, lag, f0, loupas, m_eff, n_pairs, min_coh,
                          max_cond, fd, var_fd, rho, f_mean, ch_valid, vel, cov, cond, flagged, valid, axial,
                          axial_std, pdir, princ, princ_std, ws)


# Cephes atan rational approximation (relative error ~1e-16 on [0, 0.66] after reduction)
_AP = (-8.750608600031904122785e-1, -1.615753718733365076637e1, -7.500855792314704667340e1,
       -1.228866684490136173410e2, -6.485021904942025371773e1)
_AQ = (2.485846490142306297962e1, 1.650270098316988542046e2, 4.328810604912902668951e2,
       4.853903996359136964868e2, 1.945506571482613964425e2)


@nb.njit(cache=True, fastmath=False)
def atan2(y, x):
    """``math.atan2`` to rounding (tested), inlined: a third of the libm call's time here."""
    ax = abs(x)
    ay = abs(y)
    if not (ax < math.inf and ay < math.inf) or (ax == 0.0 and ay == 0.0):
        return math.atan2(y, x)                          # inf, NaN, (0, 0): libm's conventions
    swap = ay > ax
    t = ax / ay if swap else ay / ax
    base = 0.0
    extra = 0.0
    if t > 0.66:                                         # atan t = pi/4 + atan((t - 1) / (t + 1))
        base = math.pi / 4.0
        extra = 0.5 * 6.123233995736765886130e-17
        t = (t - 1.0) / (t + 1.0)
    z = t * t
    p = (((_AP[0] * z + _AP[1]) * z + _AP[2]) * z + _AP[3]) * z + _AP[4]
    q = ((((z + _AQ[0]) * z + _AQ[1]) * z + _AQ[2]) * z + _AQ[3]) * z + _AQ[4]
    a = base + (t * (z * p / q) + t + extra)
    if swap:
        a = math.pi / 2.0 - a
    if x < 0:
        a = math.pi - a
    return math.copysign(a, y)


@nb.njit(cache=True, fastmath=False)
def eig3(a, lam, vec, m):
    # cyclic Jacobi on a symmetric 3 x 3; lam ascending, vec columns; m (3, 3) scratch
    m[:, :] = a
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


@nb.njit(cache=True, fastmath=False)
def gate_estimate(g, r0, rk, r10, rkm, r0m, rows, u, prf, lag, f0, loupas, m_eff, n_pairs, min_coh, max_cond,
                  fd, var_fd, rho, f_mean, ch_valid, vel, cov, cond, flagged, valid, axial, axial_std, pdir,
                  princ, princ_std, ws):
    # gate g: Kasai/Loupas per channel, variances, validity, WLS vector, covariance, conditioning;
    # ws (8, 3, 3) float64 scratch (no allocation per gate)
    i_n = r0.shape[1]
    m_n = rkm.shape[2]
    kf = prf / (2.0 * math.pi * lag)
    pi2_3 = math.pi * math.pi / 3.0
    nw = ws[0]
    ng = ws[1]
    rhs = ws[2, 0]
    nw[:, :] = 0.0
    ng[:, :] = 0.0
    rhs[:] = 0.0
    n_use = 0
    for i in range(i_n):
        z = rk[g, i]
        phi = atan2(z.imag, z.real)
        f = kf * phi
        fm = f0
        if loupas:
            z1 = r10[g, i]
            fm = f0 + f0 * atan2(z1.imag, z1.real) / (2.0 * math.pi)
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
            dv = atan2(zz.imag, zz.real)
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
    lam = ws[2, 1]
    vec = ws[3]
    eig3(ng, lam, vec, ws[4])
    lmax = lam[2]
    n_dims = 0
    seen = ws[2, 2]                                  # 1.0: an observed direction
    for k in range(3):
        seen[k] = 1.0 if (lmax > 0 and lam[k] > 1e-9 * lmax) else 0.0
        if seen[k] > 0:
            n_dims += 1
    # project nw on the observed eigenvectors, unit block elsewhere, invert (3 x 3)
    sub = ws[5]
    sub[:, :] = 0.0
    for a_ in range(3):
        for b_ in range(3):
            if seen[a_] > 0 and seen[b_] > 0:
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
    inv = ws[6]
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
                if seen[k] == 0:
                    continue
                for l_ in range(3):
                    if seen[l_] > 0:
                        s += vec[a_, k] * inv[k, l_] * vec[b_, l_]
            cov[g, a_, b_] = s
    for a_ in range(3):
        s = 0.0
        for b_ in range(3):
            s += cov[g, a_, b_] * rhs[b_]
        vel[g, a_] = s
    lmin = np.inf
    for k in range(3):
        if seen[k] > 0 and lam[k] < lmin:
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
    """The compiled kernel ``{"line"}`` (compiled, or loaded from the cache, on first use)."""
    return {"line": line}
