"""Fused numba kernel of the real-time UVP chain (:class:`ultrasound.uvp.LineProcessor`).

One parallel call, :func:`line` (entered through :func:`run`; its arguments grouped in the
namedtuples :class:`Plan`, ``Correlations``, :class:`Model`, ``Channels``, ``Fit`` and
:class:`Calibration`), compiled once (``cache=True``), one task per block of up
to 64 gates (all receivers and pulses of those gates, so every thread runs one block start
to finish and the chain has a single parallel region):

1. Demodulation on a sub-sample grid. Every IQ window starts on an RF sample ``step * k``
   (``step = round(fs / f0)``, the carrier period; :func:`ultrasound.uvp._common.gate_starts`), so
   the gates of one receiver share one grid of windows and each grid point is demodulated
   once: per (receiver, pulse) the block's RF samples are read once from the acquisition
   dtype (int16 or float32), then one FIR with the complex table
   ``W[s] = w[s] exp(-2j pi f0 s / fs)`` (two-period Hann window times the carrier) is
   evaluated at stride ``step``. The carrier phase of each window's start,
   ``exp(-2j pi f0 (t0 + step k / fs))``, is constant along slow time, so it cancels in R(0)
   and R(lag); between grid neighbours it is the constant ``exp(-2j pi f0 step / fs)``
   (1 for ``fs = 4 f0``), applied once to the fast-time R(1, 0) of the Loupas estimator.
   Taps of ``W`` that are zero to rounding are dropped: for ``fs = 4 f0`` (the shipped
   4 MHz probe at 16 MHz) 4 real and 4 imaginary taps, an unrolled stencil.
2. Regression wall filter (orthonormal basis ``Q``): the projections ``Q^T y`` four pulses
   per pass, the filtered rows in one pass per pulse, then R(0), R(lag) and R(1, 0) per
   grid point (four pulses per pass), each gate summing its ``n_sub`` grid points.
3. Per block, the channel pass (:func:`channel_estimates`: Kasai/Loupas frequencies, the
   variance of each channel, coherence, validity) over the block's (gate, receiver) pairs,
   one store per loop with a branch-free :func:`atan2`, so that it vectorises; then per gate
   (:func:`gate_fit`) the weighted least-squares vector with covariance, conditioning and
   principal direction: the arithmetic of :func:`ultrasound.uvp.process_line` and
   :func:`ultrasound.vector.solve`, with the eigen-decomposition of the all-valid geometry
   computed once per line and the 3 x 3 Jacobi solver of :mod:`ultrasound.uvp._covariance` for gates
   with invalid channels.

Floating-point flags of the demodulation and correlation loops allow contraction and
reassociation but not "no NaN / no inf", so a non-finite sample still reaches R(0), where
:class:`~ultrasound.uvp.LineProcessor` finds it. The estimator runs without fast-math, so
it equals the numpy chain to rounding.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba as nb
import numpy as np

from ..jit import njit
from ._common import Channels, Correlations, Fit
from ._settings import CALIBRATION_HALF
from ._covariance import (calibrate_finish, eig_sym3, gate_stds, prepare_difference, prepare_gate,
                          split_gate_covariance)

_FM = {"contract", "reassoc", "nsz", "arcp", "afn"}


class Plan(NamedTuple):
    """The demodulation and wall filter of one line (set up once by LineProcessor).

    ``bounds`` (B + 1,) the gate blocks; ``k_lo``, ``k_hi`` (I, B) the grid points block b's gates of
    receiver i use (window k starts at RF sample ``step * k``, ``l_n`` samples long); ``k0`` (I, G) the
    first grid point of each gate, ``m_n`` its sub-samples; ``ri``, ``rv`` / ``ii``, ``iv`` the taps
    (offsets and float32 values) of Re W / Im W; ``qt`` (P, N) float32 orthonormal wall-filter basis
    (P may be 0); ``lag``; ``ph_r + 1j ph_i = exp(-2j pi f0 step / fs)``."""

    bounds: np.ndarray
    k_lo: np.ndarray
    k_hi: np.ndarray
    k0: np.ndarray
    m_n: int
    step: int
    l_n: int
    ri: np.ndarray
    rv: np.ndarray
    ii: np.ndarray
    iv: np.ndarray
    qt: np.ndarray
    lag: int
    ph_r: float
    ph_i: float


class Model(NamedTuple):
    """The estimator and the vector fit: ``rows`` (G, I, 3) Hz per (m/s); ``lam_all``, ``vec_all`` the
    eigen-decomposition of ``sum_i rows rows^T`` (all channels valid); ``u`` (3,) the beam; ``prf``,
    ``f0`` Hz; ``loupas``; ``m_eff`` independent sub-samples; ``n_pairs`` pulse pairs x ``m_eff``;
    ``min_coh``, ``max_cond`` the validity and conditioning limits."""

    rows: np.ndarray
    lam_all: np.ndarray
    vec_all: np.ndarray
    u: np.ndarray
    prf: float
    f0: float
    loupas: bool
    m_eff: float
    n_pairs: float
    min_coh: float
    max_cond: float


class Calibration(NamedTuple):
    """Covariance recalibration (:mod:`._covariance`): ``on``; ``half`` the pooling half-width, gates;
    ``split`` (G, 3, 3), ``have_split`` (G,), ``root``, ``inv_root``, ``k_split`` (G, 3, 3) work arrays;
    ``cov_cal`` (G, 3, 3) (or (1, 3, 3) when off) receives the calibrated covariances."""

    on: bool
    half: int
    split: np.ndarray
    have_split: np.ndarray
    root: np.ndarray
    inv_root: np.ndarray
    k_split: np.ndarray
    cov_cal: np.ndarray


@njit(cache=True, fastmath=_FM)
def _grid44(xb, k_n, rv, iv, yr, yi, n):
    # step 4 (fs = 4 f0): Re W on samples 0, 2, 4, 6 and Im W on 1, 3, 5, 7 of each window, unrolled
    v0, v1, v2, v3 = rv[0], rv[1], rv[2], rv[3]
    u0, u1, u2, u3 = iv[0], iv[1], iv[2], iv[3]
    for k in range(k_n):
        b = 4 * k
        yr[n, k] = v0 * xb[b] + v1 * xb[b + 2] + v2 * xb[b + 4] + v3 * xb[b + 6]
        yi[n, k] = u0 * xb[b + 1] + u1 * xb[b + 3] + u2 * xb[b + 5] + u3 * xb[b + 7]


@njit(cache=True, fastmath=_FM)
def _grid(xb, k_n, step, ri, rv, ii, iv, yr, yi, n):
    # any step and taps: window k starts at sample step * k of xb
    for k in range(k_n):
        b = step * k
        sr = np.float32(0.0)
        for t in range(ri.shape[0]):
            sr += rv[t] * xb[b + ri[t]]
        si = np.float32(0.0)
        for t in range(ii.shape[0]):
            si += iv[t] * xb[b + ii[t]]
        yr[n, k] = sr
        yi[n, k] = si


@njit(cache=True, fastmath=_FM)
def _project(qt, p, y, k_n, c):
    # c[p, :k_n] = sum_n qt[p, n] y[n, :k_n], four pulses per pass (a quarter of the accumulator traffic)
    n_p = y.shape[0]
    for k in range(k_n):
        c[p, k] = 0.0
    n4 = n_p - n_p % 4
    for n in range(0, n4, 4):
        q0, q1, q2, q3 = qt[p, n], qt[p, n + 1], qt[p, n + 2], qt[p, n + 3]
        for k in range(k_n):
            c[p, k] += q0 * y[n, k] + q1 * y[n + 1, k] + q2 * y[n + 2, k] + q3 * y[n + 3, k]
    for n in range(n4, n_p):
        q0 = qt[p, n]
        for k in range(k_n):
            c[p, k] += q0 * y[n, k]


@njit(cache=True, fastmath=_FM)
def _subtract(qt, n, c, k_n, y):
    # y[n, :k_n] -= sum_p qt[p, n] c[p, :k_n], one pass for up to three basis vectors
    p_n = qt.shape[0]
    p = 0
    while p < p_n:
        if p + 3 <= p_n:
            q0, q1, q2 = qt[p, n], qt[p + 1, n], qt[p + 2, n]
            for k in range(k_n):
                y[n, k] -= q0 * c[p, k] + q1 * c[p + 1, k] + q2 * c[p + 2, k]
            p += 3
        else:
            q0 = qt[p, n]
            for k in range(k_n):
                y[n, k] -= q0 * c[p, k]
            p += 1


@njit(cache=True, fastmath=_FM)
def _correlate(yr, yi, k_n, lag, acc):
    # per grid point k < k_n, over the pulses: acc[0] = sum |y|^2, acc[1] + 1j acc[2] = sum conj(y_{n-lag}) y_n,
    # acc[3] + 1j acc[4] = sum conj(y_k) y_{k+1} (fast time); four pulses per pass
    n_p = yr.shape[0]
    for j in range(5):
        for k in range(k_n):
            acc[j, k] = 0.0
    n4 = n_p - n_p % 4
    for n in range(0, n4, 4):
        for k in range(k_n):
            acc[0, k] += (yr[n, k] * yr[n, k] + yi[n, k] * yi[n, k] + yr[n + 1, k] * yr[n + 1, k]
                          + yi[n + 1, k] * yi[n + 1, k] + yr[n + 2, k] * yr[n + 2, k] + yi[n + 2, k] * yi[n + 2, k]
                          + yr[n + 3, k] * yr[n + 3, k] + yi[n + 3, k] * yi[n + 3, k])
        for k in range(k_n - 1):
            acc[3, k] += (yr[n, k] * yr[n, k + 1] + yi[n, k] * yi[n, k + 1]
                          + yr[n + 1, k] * yr[n + 1, k + 1] + yi[n + 1, k] * yi[n + 1, k + 1]
                          + yr[n + 2, k] * yr[n + 2, k + 1] + yi[n + 2, k] * yi[n + 2, k + 1]
                          + yr[n + 3, k] * yr[n + 3, k + 1] + yi[n + 3, k] * yi[n + 3, k + 1])
        for k in range(k_n - 1):
            acc[4, k] += (yr[n, k] * yi[n, k + 1] - yi[n, k] * yr[n, k + 1]
                          + yr[n + 1, k] * yi[n + 1, k + 1] - yi[n + 1, k] * yr[n + 1, k + 1]
                          + yr[n + 2, k] * yi[n + 2, k + 1] - yi[n + 2, k] * yr[n + 2, k + 1]
                          + yr[n + 3, k] * yi[n + 3, k + 1] - yi[n + 3, k] * yr[n + 3, k + 1])
    for n in range(n4, n_p):
        for k in range(k_n):
            acc[0, k] += yr[n, k] * yr[n, k] + yi[n, k] * yi[n, k]
        for k in range(k_n - 1):
            acc[3, k] += yr[n, k] * yr[n, k + 1] + yi[n, k] * yi[n, k + 1]
        for k in range(k_n - 1):
            acc[4, k] += yr[n, k] * yi[n, k + 1] - yi[n, k] * yr[n, k + 1]
    n_l = n_p - lag                                      # pairs (n, n + lag)
    n4 = n_l - n_l % 4
    for n in range(0, n4, 4):
        m = n + lag
        for k in range(k_n):
            acc[1, k] += (yr[n, k] * yr[m, k] + yi[n, k] * yi[m, k]
                          + yr[n + 1, k] * yr[m + 1, k] + yi[n + 1, k] * yi[m + 1, k]
                          + yr[n + 2, k] * yr[m + 2, k] + yi[n + 2, k] * yi[m + 2, k]
                          + yr[n + 3, k] * yr[m + 3, k] + yi[n + 3, k] * yi[m + 3, k])
        for k in range(k_n):
            acc[2, k] += (yr[n, k] * yi[m, k] - yi[n, k] * yr[m, k]
                          + yr[n + 1, k] * yi[m + 1, k] - yi[n + 1, k] * yr[m + 1, k]
                          + yr[n + 2, k] * yi[m + 2, k] - yi[n + 2, k] * yr[m + 2, k]
                          + yr[n + 3, k] * yi[m + 3, k] - yi[n + 3, k] * yr[m + 3, k])
    for n in range(n4, n_l):
        m = n + lag
        for k in range(k_n):
            acc[1, k] += yr[n, k] * yr[m, k] + yi[n, k] * yi[m, k]
        for k in range(k_n):
            acc[2, k] += yr[n, k] * yi[m, k] - yi[n, k] * yr[m, k]


@njit(cache=True, fastmath=_FM)
def block(b, rf, plan, corr, work):
    # gates bounds[b]..bounds[b+1]-1, every receiver: demodulate the block's grid points, wall-filter,
    # correlate per grid point, then sum each gate's n_sub grid points into corr (Correlations);
    # work = (xb, yr, yi, cr, ci, acc) the block's scratch
    bounds, k_lo, k_hi, k0, m_n, step, l_n, ri, rv, ii, iv, qt, lag, ph_r, ph_i = plan
    r0, rk, r10, rkm, r0m = corr
    xb, yr, yi, cr, ci, acc = work
    n_p, i_n, _ = rf.shape
    p_n = qt.shape[0]
    g0 = bounds[b]
    g1 = bounds[b + 1]
    fast = step == 4 and ri.shape[0] == 4 and ii.shape[0] == 4 and ri[0] == 0 and ri[1] == 2 and \
        ri[2] == 4 and ri[3] == 6 and ii[0] == 1 and ii[1] == 3 and ii[2] == 5 and ii[3] == 7
    for i in range(i_n):
        kl = k_lo[i, b]
        k_n = k_hi[i, b] - kl
        a = step * kl
        t_n = step * (k_n - 1) + l_n
        for n in range(n_p):
            x = rf[n, i, a:a + t_n]                      # a view: a non-negative index vectorises
            for t in range(t_n):
                xb[t] = np.float32(x[t])
            if fast:
                _grid44(xb, k_n, rv, iv, yr, yi, n)
            else:
                _grid(xb, k_n, step, ri, rv, ii, iv, yr, yi, n)
        for p in range(p_n):                             # projections Q^T y
            _project(qt, p, yr, k_n, cr)
            _project(qt, p, yi, k_n, ci)
        if p_n > 0:
            for n in range(n_p):                         # y <- y - Q Q^T y
                _subtract(qt, n, cr, k_n, yr)
                _subtract(qt, n, ci, k_n, yi)
        _correlate(yr, yi, k_n, lag, acc)
        for g in range(g0, g1):
            k = k0[i, g] - kl
            s0 = 0.0
            skr = 0.0
            ski = 0.0
            s10r = 0.0
            s10i = 0.0
            for m in range(m_n):
                s0 += acc[0, k + m]
                skr += acc[1, k + m]
                ski += acc[2, k + m]
                if m + 1 < m_n:
                    s10r += acc[3, k + m]
                    s10i += acc[4, k + m]
                rkm[g, i, m] = complex(acc[1, k + m], acc[2, k + m]) / (n_p - lag)
                r0m[g, i, m] = acc[0, k + m] / n_p
            r0[g, i] = s0 / (m_n * n_p)
            rk[g, i] = complex(skr, ski) / (m_n * (n_p - lag))
            # the carrier phase step between grid neighbours, exp(-2j pi f0 step / fs)
            r10[g, i] = complex(ph_r * s10r - ph_i * s10i, ph_r * s10i + ph_i * s10r) / (max(m_n - 1, 1) * n_p)


@njit(parallel=True, cache=True, fastmath=_FM)
def line(rf, plan, corr, model, ch, fit, cal):
    # rf (N, I, S) int16/float32; plan (Plan) the demodulation and wall filter; corr (Correlations), ch
    # (Channels), fit (Fit) the outputs; model (Model) the estimator and vector fit. cal (Calibration): if
    # cal.on, recalibrate the covariances into cal.cov_cal (ultrasound.uvp._covariance: the split-gate estimate
    # per gate in the first parallel pass, the line passes in two more), axial_std / princ_std following them
    bounds, k_lo, k_hi, k0, m_n, step, l_n, ri, rv, ii, iv, qt, lag, ph_r, ph_i = plan
    r0, rk, r10, rkm, r0m = corr
    rows, lam_all, vec_all, u, prf, f0, loupas, m_eff, n_pairs, min_coh, max_cond = model
    fd, var_fd, _power, rho, ch_valid, f_mean = ch
    vel, cov, cond, flagged, valid, axial, axial_std, pdir, princ, princ_std = fit
    calib, half, split, have_split, root, inv_root, k_split, cov_cal = cal
    n_bl = bounds.shape[0] - 1
    n_p = rf.shape[0]
    k_max = 0
    for i in range(k_lo.shape[0]):
        for b in range(n_bl):
            k_max = max(k_max, k_hi[i, b] - k_lo[i, b])
    i_n = rf.shape[1]
    g_n = r0.shape[0]
    b_max = 0
    for b in range(n_bl):
        b_max = max(b_max, bounds[b + 1] - bounds[b])
    r0f = r0.reshape(g_n * i_n)                      # flat (gate, receiver) views for the channel pass
    rkf = rk.reshape(g_n * i_n)
    r10f = r10.reshape(g_n * i_n)
    rkmf = rkm.reshape((g_n * i_n, m_n))
    r0mf = r0m.reshape((g_n * i_n, m_n))
    fdf = fd.reshape(g_n * i_n)
    varf = var_fd.reshape(g_n * i_n)
    rhof = rho.reshape(g_n * i_n)
    fmf = f_mean.reshape(g_n * i_n)
    okf = ch_valid.reshape(g_n * i_n)
    for b in nb.prange(n_bl):
        sp_a = np.empty(b_max * i_n)
        sp_w = np.empty(b_max * i_n)
        xb = np.empty(step * k_max + l_n, dtype=np.float32)
        yr = np.empty((n_p, k_max), dtype=np.float32)
        yi = np.empty((n_p, k_max), dtype=np.float32)
        cr = np.empty((qt.shape[0], k_max), dtype=np.float32)
        ci = np.empty((qt.shape[0], k_max), dtype=np.float32)
        acc = np.empty((5, k_max), dtype=np.float32)
        ws = np.empty((8, 3, 3))
        nw, ng, vec, sub, inv, t_, em = ws[0], ws[1], ws[3], ws[4], ws[5], ws[6], ws[7]
        rhs, lam, seen = ws[2, 0], ws[2, 1], ws[2, 2]
        block(b, rf, plan, corr, (xb, yr, yi, cr, ci, acc))
        j0 = bounds[b] * i_n
        j1 = bounds[b + 1] * i_n
        channel_estimates(j0, j1, (r0f, rkf, r10f, rkmf, r0mf), model, lag, (fdf, varf, r0f, rhof, okf, fmf),
                          sp_a, sp_w)
        kf = prf / (2.0 * math.pi * lag)
        for g in range(bounds[b], bounds[b + 1]):
            gate_fit(g, ch, model, fit, (nw, ng, rhs, lam, seen, vec, sub, inv, t_, em))
            have_split[g] = False
            if calib:
                if valid[g]:
                    have_split[g] = split_gate_covariance(rkm[g], rk[g], f_mean[g], var_fd[g], ch_valid[g],
                                                          rows[g], cov[g], kf, f0, loupas, split[g])
                prepare_gate(g, cov, split, have_split, valid, root, inv_root, k_split, ws)
    if calib:                                        # the neighbours' part, then pool: one more parallel pass
        for b in nb.prange(n_bl):
            ws = np.empty((8, 3, 3))
            g0 = bounds[b]
            g1 = bounds[b + 1]
            lo = max(0, g0 - half)                       # second differences this block's pools need (local)
            hi = min(g_n, g1 + half)
            kd = np.empty((hi - lo, 3, 3))
            hd = np.empty(hi - lo, dtype=np.bool_)
            for g in range(lo, hi):
                prepare_difference(g, vel, cov, valid, kd, hd, ws, lo)
            for g in range(g0, g1):
                calibrate_finish(g, cov, have_split, valid, half, cov_cal, root, k_split, kd, hd, ws, lo)
                gate_stds(g, cov_cal, u, pdir, axial_std, princ_std)


# Cephes atan rational approximation (relative error ~1e-16 on [0, 0.66] after reduction)
_AP = (-8.750608600031904122785e-1, -1.615753718733365076637e1, -7.500855792314704667340e1,
       -1.228866684490136173410e2, -6.485021904942025371773e1)
_AQ = (2.485846490142306297962e1, 1.650270098316988542046e2, 4.328810604912902668951e2,
       4.853903996359136964868e2, 1.945506571482613964425e2)


@njit(cache=True, fastmath=False, inline="always")
def atan2(y, x):
    """``math.atan2`` to rounding (tested, every quadrant, signed zeros, inf and NaN), branch-free.

    Selects instead of branches, so that a loop over channels calling it vectorises."""
    ax = abs(x)
    ay = abs(y)
    mx = max(ax, ay)
    mn = min(ax, ay)
    t = mn / mx if mx > 0.0 else 0.0
    t = 1.0 if ax == ay and mx > 0.0 else t               # also inf / inf
    big = t > 0.66                                       # atan t = pi/4 + atan((t - 1) / (t + 1))
    t2 = (t - 1.0) / (t + 1.0) if big else t
    base = math.pi / 4.0 if big else 0.0
    extra = 0.5 * 6.123233995736765886130e-17 if big else 0.0
    z = t2 * t2
    p = (((_AP[0] * z + _AP[1]) * z + _AP[2]) * z + _AP[3]) * z + _AP[4]
    q = ((((z + _AQ[0]) * z + _AQ[1]) * z + _AQ[2]) * z + _AQ[3]) * z + _AQ[4]
    a = base + (t2 * (z * p / q) + t2 + extra)
    a = math.pi / 2.0 - a if ay > ax else a
    a = math.pi - a if math.copysign(1.0, x) < 0.0 else a
    a = math.copysign(a, y)
    return a if (x == x and y == y) else x + y


@njit(cache=True, fastmath=False)
def channel_estimates(j0, j1, corr, model, lag, ch, acc, wsum):
    # channels j0..j1-1 of the flattened (gate, receiver) arrays corr (r0, rk, r10, rkm, r0m) and ch (f_doppler,
    # var_doppler, power, coherence, channel_valid, f_mean): Kasai/Loupas frequency, variance, coherence,
    # validity (the arithmetic of process_line). One store target per loop, branch-free bodies: every loop
    # vectorises. acc, wsum (>= j1 - j0,) float64 scratch
    r0, rk, r10, rkm, r0m = corr
    prf, f0, loupas, m_eff, n_pairs, min_coh = model[4], model[5], model[6], model[7], model[8], model[9]
    fd, var_fd, _power, rho, ch_valid, f_mean = ch
    m_n = rkm.shape[1]
    kf = prf / (2.0 * math.pi * lag)
    pi2_3 = math.pi * math.pi / 3.0
    n_j = j1 - j0
    for j in range(n_j):
        acc[j] = 0.0
        wsum[j] = 0.0
    for m in range(m_n):                             # speckle: the sub-sample lag phases about the gate's
        for j in range(n_j):
            zz = rkm[j0 + j, m] * rk[j0 + j].conjugate()
            dv = atan2(zz.imag, zz.real)
            acc[j] += r0m[j0 + j, m] * dv * dv
        for j in range(n_j):
            wsum[j] += r0m[j0 + j, m]
    if loupas:
        for j in range(j0, j1):
            z1 = r10[j]
            fm = f0 + f0 * atan2(z1.imag, z1.real) / (2.0 * math.pi)
            f_mean[j] = fm if fm > 0 else f0
        for j in range(j0, j1):
            z = rk[j]
            fd[j] = kf * atan2(z.imag, z.real) * f0 / f_mean[j]
    else:
        for j in range(j0, j1):
            f_mean[j] = f0
        for j in range(j0, j1):
            z = rk[j]
            fd[j] = kf * atan2(z.imag, z.real)
    for j in range(j0, j1):
        z = rk[j]
        p0 = r0[j]
        mag = math.sqrt(z.real * z.real + z.imag * z.imag)
        rho[j] = min(max(mag / p0, 0.0), 1.0) if p0 > 0 else 0.0
    for j in range(j0, j1):
        rc = min(max(rho[j], 1e-3), 1.0 - 1e-9)
        v1 = min((1.0 - rc * rc) / (2.0 * rc * rc * max(n_pairs, 1.0)), pi2_3)
        v2 = min(acc[j - j0] / max(wsum[j - j0], 1e-300) / max(m_eff, 1.0), pi2_3)
        var = max(v1, v2) * kf * kf
        if loupas:
            var = var * ((f0 / f_mean[j]) * (f0 / f_mean[j]))
        var_fd[j] = var
    for j in range(j0, j1):
        ch_valid[j] = (rho[j] >= min_coh) and (r0[j] > 0)


@njit(cache=True, fastmath=False)
def gate_fit(g, ch, model, fit, scratch):
    # gate g: WLS vector over the valid channels of ch (Channels), covariance, conditioning (the arithmetic of
    # ultrasound.vector.solve) into fit (Fit); scratch = (nw, ng, rhs, lam, seen, vec, sub, inv, t_, em):
    # (3, 3) / (3,) float64 views made once per block (a view per gate costs a reference count each)
    fd, var_fd, _power, _rho, ch_valid, _f_mean = ch
    rows, lam_all, vec_all, u = model[0], model[1], model[2], model[3]
    max_cond = model[10]
    vel, cov, cond, flagged, valid, axial, axial_std, pdir, princ, princ_std = fit
    nw, ng, rhs, lam, seen, vec, sub, inv, t_, em = scratch
    i_n = fd.shape[1]
    nw[:, :] = 0.0
    ng[:, :] = 0.0
    rhs[:] = 0.0
    n_use = 0
    for i in range(i_n):
        if ch_valid[g, i]:
            n_use += 1
            w = 1.0 / var_fd[g, i]
            f = fd[g, i]
            for k in range(3):
                ak = rows[g, i, k]
                rhs[k] += w * ak * f
                for l_ in range(3):
                    nw[k, l_] += w * ak * rows[g, i, l_]
                    ng[k, l_] += ak * rows[g, i, l_]
    if n_use == i_n:                                 # every channel valid: the line's geometry, solved once
        for k in range(3):
            lam[k] = lam_all[g, k]
            for l_ in range(3):
                vec[k, l_] = vec_all[g, k, l_]
    else:
        eig_sym3(ng, lam, vec, em)
    lmax = lam[2]
    n_dims = 0
    for k in range(3):
        seen[k] = 1.0 if (lmax > 0 and lam[k] > 1e-9 * lmax) else 0.0
        if seen[k] > 0:
            n_dims += 1
    # project nw on the observed eigenvectors (V^T nw V as two 3 x 3 products), unit block elsewhere, invert
    for k in range(3):
        for b_ in range(3):
            s = 0.0
            for l_ in range(3):
                s += nw[k, l_] * vec[l_, b_]
            t_[k, b_] = s
    for a_ in range(3):
        for b_ in range(3):
            if seen[a_] > 0 and seen[b_] > 0:
                s = 0.0
                for k in range(3):
                    s += vec[k, a_] * t_[k, b_]
                sub[a_, b_] = s
            else:
                sub[a_, b_] = 1.0 if a_ == b_ else 0.0
    det = (sub[0, 0] * (sub[1, 1] * sub[2, 2] - sub[1, 2] * sub[2, 1])
           - sub[0, 1] * (sub[1, 0] * sub[2, 2] - sub[1, 2] * sub[2, 0])
           + sub[0, 2] * (sub[1, 0] * sub[2, 1] - sub[1, 1] * sub[2, 0]))
    inv[0, 0] = (sub[1, 1] * sub[2, 2] - sub[1, 2] * sub[2, 1]) / det
    inv[0, 1] = (sub[0, 2] * sub[2, 1] - sub[0, 1] * sub[2, 2]) / det
    inv[0, 2] = (sub[0, 1] * sub[1, 2] - sub[0, 2] * sub[1, 1]) / det
    inv[1, 0] = (sub[1, 2] * sub[2, 0] - sub[1, 0] * sub[2, 2]) / det
    inv[1, 1] = (sub[0, 0] * sub[2, 2] - sub[0, 2] * sub[2, 0]) / det
    inv[1, 2] = (sub[0, 2] * sub[1, 0] - sub[0, 0] * sub[1, 2]) / det
    inv[2, 0] = (sub[1, 0] * sub[2, 1] - sub[1, 1] * sub[2, 0]) / det
    inv[2, 1] = (sub[0, 1] * sub[2, 0] - sub[0, 0] * sub[2, 1]) / det
    inv[2, 2] = (sub[0, 0] * sub[1, 1] - sub[0, 1] * sub[1, 0]) / det
    for a_ in range(3):                              # cov = V inv V^T over the observed directions
        for l_ in range(3):
            s = 0.0
            if seen[l_] > 0:
                for k in range(3):
                    if seen[k] > 0:
                        s += vec[a_, k] * inv[k, l_]
            t_[a_, l_] = s
    for a_ in range(3):
        for b_ in range(3):
            s = 0.0
            for l_ in range(3):
                s += t_[a_, l_] * vec[b_, l_]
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


def run(rf, plan: Plan, model: Model, calibrate: bool, work) -> tuple[Channels, Fit]:
    """The fused chain on one ensemble ``rf`` (N, I, S) int16 or float32, C-contiguous.

    ``work`` = ``(rk, r10, rkm, r0m, split, have_split, root, inv_root, k_split)``, the correlations and
    calibration arrays a caller keeps between ensembles (not returned). Returns the channel estimates and
    the vector fit; ``power`` (R(0)) holds NaN or inf where a gate window does.
    """
    G, I, _ = model.rows.shape
    rk, r10, rkm, r0m, split, have_split, root, inv_root, k_split = work
    corr = Correlations(r0=np.empty((G, I)), rk=rk, r10=r10, rkm=rkm, r0m=r0m)
    ch = Channels(f_doppler=np.empty((G, I)), var_doppler=np.empty((G, I)), power=corr.r0,
                  coherence=np.empty((G, I)), channel_valid=np.empty((G, I), dtype=np.bool_),
                  f_mean=np.empty((G, I)))
    fit = Fit(velocity=np.empty((G, 3)), covariance=np.empty((G, 3, 3)), condition=np.empty(G),
              flagged=np.empty(G, dtype=np.bool_), valid=np.empty(G, dtype=np.bool_), axial=np.empty(G),
              axial_std=np.empty(G), principal_direction=np.empty((G, 3)), principal=np.empty(G),
              principal_std=np.empty(G))
    cal = Calibration(on=bool(calibrate), half=CALIBRATION_HALF, split=split, have_split=have_split, root=root,
                      inv_root=inv_root, k_split=k_split, cov_cal=np.empty((G, 3, 3) if calibrate else (1, 3, 3)))
    line(rf, plan, corr, model, ch, fit, cal)
    if calibrate:
        fit = fit._replace(covariance=cal.cov_cal)
    return ch, fit
