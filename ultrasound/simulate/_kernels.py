"""numba kernels of the pulse-echo forward model (internal; the public API is in ``forward``).

Every kernel writes ``out`` rows that belong to exactly one thread (one (tx, rx) pair for
full-matrix capture, one (shot, rx) pair for delay-law shots), so there are no write races.
Per echo only the samples within ``+- n_sigma`` envelope standard deviations of the arrival
time are touched. The pulse ``A exp(-t^2 / (2 s^2)) cos(w t)`` is evaluated analytically at
each sample time with exact recurrences (no sampled pulse is interpolated)::

    g_n = A exp(-t_n^2 / (2 s^2)),   t_{n+1} = t_n + dt
    g_{n+1} = g_n r_n,   r_n = exp(-(2 t_n dt + dt^2) / (2 s^2)),   r_{n+1} = r_n exp(-dt^2 / s^2)
    cos(w t_{n+1}) = 2 cos(w dt) cos(w t_n) - cos(w t_{n-1})      (Chebyshev; same for sin)

in float64 (rounding ~1e-13 relative after a few hundred steps; the chains are
independent, so a sample costs ~4 cycles instead of the ~8 of a complex-phasor recurrence).
The surface variant adds the Kirchhoff time derivative ``g (-t_n / s^2 cos - w sin)``.

Element geometry arrays: ``el_pos``, ``el_nrm``, ``el_ax`` (n_el, 3) and ``el_w`` (n_el,);
directivity ``sinc(w sin(t) / lambda) cos(t)`` (cos clipped at 0), identical to
:meth:`ultrasound.array.LinearArray.directivity`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import prange

from ..jit import njit

__all__ = ["fmc_kernel", "shots_kernel", "element_geometry"]

_TWO_PI = 2.0 * math.pi


@njit(cache=True, inline="always")
def element_geometry(e, px, py, pz, el_pos, el_nrm, el_ax, el_w, inv_lam, use_dir):
    """Distance (m), directivity and unit vector scatterer -> element e."""
    dx = el_pos[e, 0] - px
    dy = el_pos[e, 1] - py
    dz = el_pos[e, 2] - pz
    r = math.sqrt(dx * dx + dy * dy + dz * dz)
    ux = dx / r
    uy = dy / r
    uz = dz / r
    d = 1.0
    if use_dir:
        # direction element -> point is -u
        cos_t = -(ux * el_nrm[e, 0] + uy * el_nrm[e, 1] + uz * el_nrm[e, 2])
        sin_t = -(ux * el_ax[e, 0] + uy * el_ax[e, 1] + uz * el_ax[e, 2])
        if cos_t <= 0.0:
            d = 0.0
        else:
            x = math.pi * el_w[e] * sin_t * inv_lam
            s = 1.0 if x == 0.0 else math.sin(x) / x
            d = s * cos_t
    return r, d, ux, uy, uz


@njit(cache=True, inline="always")
def _add_echo(out, row0, row1, tau, amp, fc, st, t0, fs, n_sigma, deriv):
    """Add ``amp * p(t - tau)`` (or its Kirchhoff derivative) to out[row0, row1, :]."""
    n_samples = out.shape[2]
    half = n_sigma * st
    lo = int(math.ceil((tau - half - t0) * fs))
    hi = int(math.floor((tau + half - t0) * fs))
    if lo < 0:
        lo = 0
    if hi > n_samples - 1:
        hi = n_samples - 1
    if hi < lo:
        return
    dt = 1.0 / fs
    w = _TWO_PI * fc
    inv2s2 = 0.5 / (st * st)
    t = t0 + lo * dt - tau
    # Gaussian: g_n = amp exp(-t_n^2 / (2 s^2)), g_{n+1} = g_n r_n, r_{n+1} = r_n qq
    g = amp * math.exp(-t * t * inv2s2)
    r = math.exp(-(2.0 * t * dt + dt * dt) * inv2s2)
    qq = math.exp(-dt * dt / (st * st))
    # carrier by the Chebyshev recurrence cos(x_{n+1}) = 2 cos(w dt) cos(x_n) - cos(x_{n-1})
    k2 = 2.0 * math.cos(w * dt)
    c1 = math.cos(w * t)
    c0 = math.cos(w * (t - dt))
    if deriv:
        # d/dt [g cos(w t)] = g (-t / s^2) cos(w t) - g w sin(w t)
        s1 = math.sin(w * t)
        s0 = math.sin(w * (t - dt))
        inv_s2 = 1.0 / (st * st)
        for n in range(lo, hi + 1):
            tn = t0 + n * dt - tau
            out[row0, row1, n] += g * (-tn * inv_s2 * c1 - w * s1)
            c2 = k2 * c1 - c0
            s2 = k2 * s1 - s0
            c0 = c1
            c1 = c2
            s0 = s1
            s1 = s2
            g *= r
            r *= qq
    else:
        for n in range(lo, hi + 1):
            out[row0, row1, n] += g * c1
            c2 = k2 * c1 - c0
            c0 = c1
            c1 = c2
            g *= r
            r *= qq


@njit(cache=True, inline="always")
def _pair_weight(surface, nx, ny, nz, uix, uiy, uiz, ujx, ujy, ujz, rough_inv2s2, diffuse):
    """Surface reflection weight for a facet with normal n seen from elements i, j."""
    if not surface:
        return 1.0
    ci = nx * uix + ny * uiy + nz * uiz
    cj = nx * ujx + ny * ujy + nz * ujz
    if ci <= 0.0 or cj <= 0.0:
        return 0.0  # back face for either element
    bx = uix + ujx
    by = uiy + ujy
    bz = uiz + ujz
    bn = math.sqrt(bx * bx + by * by + bz * bz)
    cb = (nx * bx + ny * by + nz * bz) / bn
    if cb > 1.0:
        cb = 1.0
    psi = math.acos(cb)
    lobe = (1.0 - diffuse) * math.exp(-psi * psi * rough_inv2s2) + diffuse * cb
    return 0.5 * (ci + cj) * lobe


@njit(cache=True, inline="always")
def _pulse_params(L, f0, sigma_f, att_a2, att_fixed):
    """Attenuated pulse (amplitude factor, centre frequency, sigma_t) over path length L."""
    beta = 1.0 + 2.0 * att_a2 * L * sigma_f * sigma_f
    amp = math.exp(-att_a2 * L * f0 * f0 / beta - att_fixed * L) / math.sqrt(beta)
    fc = f0 / beta
    st = math.sqrt(beta) / (_TWO_PI * sigma_f)
    return amp, fc, st


@njit(cache=True, inline="always")
def _emit(out, row0, row1, delay, wgt, ri, rj, uix, uiy, uiz, ujx, ujy, ujz, nx, ny, nz, surface,
          rough_inv2s2, diffuse, use_spread, inv_c, f0, sigma_f, att_a2, att_fixed, t0, fs, n_sigma):
    """One scatterer's echo on one (tx, rx) pair, written into out[row0, row1].

    ``wgt`` holds amplitude x apodisation x both directivities; this adds the surface lobe
    (Kirchhoff factor 1 / (2 pi c) and the derivative pulse for surfaces), the spherical
    spreading and the attenuated pulse, arriving at ``delay + (ri + rj) / c``. Both kernels
    call it, so the echo model lives in one place.
    """
    if surface:
        wgt *= _pair_weight(True, nx, ny, nz, uix, uiy, uiz, ujx, ujy, ujz, rough_inv2s2,
                            diffuse) * inv_c / _TWO_PI
        if wgt == 0.0:
            return
    if use_spread:
        wgt /= ri * rj
    L = ri + rj
    pa, fc, st = _pulse_params(L, f0, sigma_f, att_a2, att_fixed)
    _add_echo(out, row0, row1, delay + L * inv_c, wgt * pa, fc, st, t0, fs, n_sigma, surface)


@njit(cache=True, parallel=True)
def fmc_kernel(el_pos, el_nrm, el_ax, el_w, inv_lam, use_dir, scat, amp, nrm, surface,
               rough_inv2s2, diffuse, c, fs, t0, f0, sigma_f, att_a2, att_fixed, use_spread,
               n_sigma, out):
    """Full-matrix capture: out[i, j] += echoes for transmit i, receive j (out zeroed by caller).

    One thread per unordered pair (i <= j); the row is computed once and copied to
    out[j, i], so the data are exactly reciprocal.
    """
    n_el = el_pos.shape[0]
    n_sc = scat.shape[0]
    pi, pj = np.triu_indices(n_el)
    n_pairs = pi.shape[0]
    inv_c = 1.0 / c
    for p in prange(n_pairs):
        i = pi[p]
        j = pj[p]
        for k in range(n_sc):
            a = amp[k]
            if a == 0.0:
                continue
            px = scat[k, 0]
            py = scat[k, 1]
            pz = scat[k, 2]
            ri, di, uix, uiy, uiz = element_geometry(i, px, py, pz, el_pos, el_nrm, el_ax, el_w,
                                                     inv_lam, use_dir)
            if di == 0.0:
                continue
            rj, dj, ujx, ujy, ujz = element_geometry(j, px, py, pz, el_pos, el_nrm, el_ax, el_w,
                                                     inv_lam, use_dir)
            if dj == 0.0:
                continue
            kn = k if surface else 0          # point scatterers pass one dummy normal
            _emit(out, i, j, 0.0, a * di * dj, ri, rj, uix, uiy, uiz, ujx, ujy, ujz,
                  nrm[kn, 0], nrm[kn, 1], nrm[kn, 2], surface, rough_inv2s2, diffuse, use_spread,
                  inv_c, f0, sigma_f, att_a2, att_fixed, t0, fs, n_sigma)
        if j != i:
            for n in range(out.shape[2]):
                out[j, i, n] = out[i, j, n]


@njit(cache=True, parallel=True)
def shots_kernel(el_pos, el_nrm, el_ax, el_w, inv_lam, use_dir, scat, amp, nrm, surface,
                 rough_inv2s2, diffuse, delays, apod, c, fs, t0, f0, sigma_f, att_a2, att_fixed,
                 use_spread, n_sigma, out):
    """Delay-law shots: out[s, j] += sum_i apod[s, i] * echo(tx i fired at delays[s, i], rx j).

    ``scat`` is (n_scat_sets, n, 3) and ``delays``/``apod`` (n_law_sets, n_el); set index
    s is used modulo the set count (1 set broadcasts over shots). One thread per
    (shot, rx) row.
    """
    n_shots = out.shape[0]
    n_rx = out.shape[1]
    n_el = el_pos.shape[0]
    n_sc = scat.shape[1]
    n_scat_sets = scat.shape[0]
    n_law_sets = delays.shape[0]
    inv_c = 1.0 / c
    for row in prange(n_shots * n_rx):
        s = row // n_rx
        j = row - s * n_rx
        ss = s % n_scat_sets
        sl = s % n_law_sets
        for k in range(n_sc):
            a = amp[k]
            if a == 0.0:
                continue
            px = scat[ss, k, 0]
            py = scat[ss, k, 1]
            pz = scat[ss, k, 2]
            rj, dj, ujx, ujy, ujz = element_geometry(j, px, py, pz, el_pos, el_nrm, el_ax, el_w,
                                                     inv_lam, use_dir)
            if dj == 0.0:
                continue
            for i in range(n_el):
                ap = apod[sl, i]
                if ap == 0.0:
                    continue
                ri, di, uix, uiy, uiz = element_geometry(i, px, py, pz, el_pos, el_nrm, el_ax,
                                                         el_w, inv_lam, use_dir)
                if di == 0.0:
                    continue
                kn = k if surface else 0      # point scatterers pass one dummy normal
                _emit(out, s, j, delays[sl, i], ap * a * di * dj, ri, rj, uix, uiy, uiz, ujx, ujy,
                      ujz, nrm[kn, 0], nrm[kn, 1], nrm[kn, 2], surface, rough_inv2s2, diffuse,
                      use_spread, inv_c, f0, sigma_f, att_a2, att_fixed, t0, fs, n_sigma)
