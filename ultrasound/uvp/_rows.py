"""Doppler sensitivities of a measurement line's gates over their measurement volumes."""

from __future__ import annotations

import math

import numpy as np

from ..validate import positive
from ._line import MeasurementLine

__all__ = ["effective_rows"]


def effective_rows(line: MeasurementLine, c, *, n_angles=1201, max_angle=math.radians(80.0),
                   spreading=True, return_centroids=False):
    """Doppler sensitivities ``d f_Di / d V`` of each gate and receiver over its measurement volume.

    A gate of receiver ``i`` is not a point: it is the shell of points whose transmit +
    receive travel time falls in the gate, weighted by the transmitted field and the
    element's directivity. With a wide (unfocused, sparse, grating-lobed) transmit beam
    the receive directivity of an off-centre element pulls its volume toward its own
    axis, which flattens the across-array Doppler slope that carries the lateral
    velocity. For uniformly seeded tracers the Kasai estimate is the power-weighted mean
    Doppler over the shell, so the sensitivity row is (linearised, Re of the cross terms
    of the transmit paths ``e, e'``)::

        a_i = (f0 / c) sum_psi D_i**2 sum_{e,e'} C_ee' (u_e' + u_i)  /  sum_psi D_i**2 sum_{e,e'} C_ee'
        C_ee' = A_e A_e' cos(2 pi f0 (t_e - t_e')) exp(-(t_e - t_e')**2 / (4 sigma_t**2))

    with the shell sampled at the gate range over angles ``psi`` about the transmit
    origin, ``A_e`` the apodised, directive (and, with ``spreading``, 1/r) amplitude of
    transmit element ``e``, ``t_e`` its firing delay plus travel time, ``u`` unit vectors
    from the point toward the elements and ``sigma_t`` the Gaussian pulse envelope width.
    A point gate (:func:`ultrasound.vector.design_matrix`) is the narrow-beam limit.

    The shell is sampled in the transmitting array's plane (the model, like the
    simulator, has no elevation aperture; a thin seeding slab stands for the elevation
    beam). With ``line.receivers`` a :class:`~ultrasound.array.DualPlaneArray`, the
    other sub-array's elements look at that plane from outside it: their ``u_i`` has a
    component across the plane (what makes the fit 3-D) and their ``D_i`` is their own
    sub-array's directivity (its normal, axis and element width). Their gate is not the
    circle of the gate range: for receiver ``r_i`` (17 mm from the transmitting array
    on the seed sensor) the shell is the curve of equal transmit range plus receive path,
    ``rho + |o + rho d(psi) - r_i| = R + |g - r_i|``, sampled at the same angles. (The
    circle, kept for the transmitting array's own elements, misplaces it: measured on
    the seed sensor, the upper receivers' Doppler sensitivity to the velocity across a
    lower-array transmit came out 13 % low.)

    Returns
    -------
    rows : (n_gates, n_rx, 3) ndarray
        Hz per (m/s), for :func:`ultrasound.vector.solve`.
    centroids : (n_gates, 3) ndarray
        Only with ``return_centroids``: the power-weighted centre of each gate's
        measurement volume (all receivers), m. For the sparse seed probe a steered line's
        volume stays near the array axis: this, not the nominal gate, is where it measures.
    """
    a = line.array
    c = positive("c", c, "m/s")
    f0 = float(a.f0)
    sig_f = float(a.bandwidth) * f0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))
    sig_t = 1.0 / (2.0 * math.pi * sig_f)
    delays, ap = line.transmit_law(c)
    tx = np.nonzero(ap)[0]
    psi = np.linspace(-float(max_angle), float(max_angle), int(n_angles))
    u = line.direction
    v = math.cos(line.theta) * np.asarray(a.axis) - math.sin(line.theta) * np.asarray(a.normal)
    dirs = np.cos(psi)[:, None] * u[None, :] + np.sin(psi)[:, None] * v[None, :]        # (P, 3)
    out = np.empty((line.n_gates, line.n_rx, 3))
    cen = np.empty((line.n_gates, 3))
    el = a.positions
    tch = line.transmit_channels
    # the other sub-array's elements (bistatic, out of the transmitting plane): channel, sub-array, element
    cross, off = [], 0
    for sub in line.rx_subarrays:
        if off != int(tch[0]):
            cross.extend((off + k, sub, k) for k in range(sub.n_elements))
        off += sub.n_elements

    def tx_terms(pts):
        d_el = el[None, :, :] - pts[:, None, :]                                           # (P, E, 3)
        r_el = np.linalg.norm(d_el, axis=-1)                                              # (P, E)
        u_el = d_el / r_el[..., None]
        dirv = a.directivity(pts, c)                                                      # (E, P)
        D = dirv.T                                                                        # (P, E)
        amp = ap[None, tx] * D[:, tx] / (r_el[:, tx] if spreading else 1.0)              # (P, T)
        t_e = delays[None, tx] + r_el[:, tx] / c                                          # (P, T)
        dt = t_e[:, :, None] - t_e[:, None, :]                                            # (P, T, T)
        cmat = amp[:, :, None] * amp[:, None, :] * np.cos(2 * np.pi * f0 * dt) * np.exp(-dt**2 / (4 * sig_t**2))
        w_tx = cmat.sum(axis=(1, 2))                                                      # (P,)
        dir_tx = np.einsum("pab,pbk->pk", cmat, u_el[:, tx, :])                          # (P, 3): sum C u_e'
        return D, r_el, u_el, w_tx, dir_tx

    for g, rng_ in enumerate(line.ranges):
        pts = line.origin[None, :] + rng_ * dirs                                          # (P, 3)
        D, r_el, u_el, w_tx, dir_tx = tx_terms(pts)
        rx_w = (D / (r_el if spreading else 1.0)) ** 2                                    # (P, I)
        num = (np.einsum("pi,pk->ik", rx_w, dir_tx)
               + np.einsum("pi,p,pik->ik", rx_w, w_tx, u_el))                           # (I, 3)
        den = np.einsum("pi,p->i", rx_w, w_tx)
        wp = rx_w.sum(axis=1) * w_tx
        if not cross:
            out[g] = (f0 / c) * num / den[:, None]
            cen[g] = (wp @ pts) / wp.sum()
            continue
        out[g, tch] = (f0 / c) * num / den[:, None]
        c_num, c_den = wp @ pts, wp.sum()
        gate = line.positions[g]
        for ch, sub, k in cross:
            # this receiver's shell: transmit range + path to the element = that of the gate centre,
            # rho + |o + rho d - r| = L, i.e. rho = (L**2 - |b|**2) / (2 (L + d.b)), b = o - r
            r_i = line.rx_positions[ch]
            b = line.origin - r_i
            L = rng_ + float(np.linalg.norm(gate - r_i))
            rho = (L * L - float(b @ b)) / (2.0 * (L + dirs @ b))                          # (P,)
            if np.all(np.abs(rho - rng_) <= 1e-12 * rng_):
                # b normal to the transmitting plane (a receiver straight across from the transmit
                # origin, e.g. the lower elements for an upper-array line): the shell is the circle
                p_i, w_i, dir_i = pts, w_tx, dir_tx
            else:
                p_i = line.origin[None, :] + rho[:, None] * dirs                           # (P, 3)
                _, _, _, w_i, dir_i = tx_terms(p_i)
            d_i = r_i[None, :] - p_i
            r_ri = np.linalg.norm(d_i, axis=-1)
            u_i = d_i / r_ri[:, None]
            D_i = sub.directivity(p_i, c)[k]                                              # own normal, axis, width
            w_r = (D_i / (r_ri if spreading else 1.0)) ** 2                               # (P,)
            out[g, ch] = (f0 / c) * (w_r @ dir_i + (w_r * w_i) @ u_i) / float(w_r @ w_i)
            c_num = c_num + (w_r * w_i) @ p_i
            c_den = c_den + float(w_r @ w_i)
        cen[g] = c_num / c_den
    return (out, cen) if return_centroids else out
