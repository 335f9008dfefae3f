"""Leak-map products: the top-view figure (PNG), the 3-D view (PNG), VTK files (.vtp) and the
``/leak_map`` HDF5 group.

(About 860 lines: two figures of several panels each, with their fallbacks, and three writers of
one product; the figures could be split from the writers.)
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np

from fusion.leak import ellipse_2d, sink_velocity
from ultrasound.errors import DataError, ParameterError, ShapeError
from ultrasound.validate import finite_array, points

from .hdf5 import dataset as _ds
from .hdf5 import h5_target
from .png import DPI, pyplot, save_png
from .vtk import pyvista, save_mesh, screenshot

__all__ = ["leak_figure", "save_leak_png", "save_leak_3d_png", "write_gates_vtp", "write_grid_vtp",
           "write_outlets_vtp", "write_leak_hdf5", "fitted_velocity"]

#: L/min per m**3/s.
L_MIN = 6e4
#: At most this many measured components are drawn as arrows (every k-th row beyond it).
MAX_ARROWS = 1500
#: Colours of the fitted outlets 1..3 (q descending).
OUTLET_COLOURS = ("tab:red", "tab:purple", "tab:brown")


# ------------------------------------------------------------------- inputs shared by the figures
def _truth(truth):
    """``truth`` as (outlets (n, 3) m, q (n,) m**3/s or None, background (3,) m/s or None).

    A dict {"outlets", "q", "background"} (q and background optional), or an array of true
    outlet positions ((3,) or (n, 3), m)."""
    if truth is None:
        return np.zeros((0, 3)), None, None
    if not isinstance(truth, dict):
        return points("truth", truth).reshape(-1, 3), None, None
    unknown = set(truth) - {"outlets", "q", "background"}
    if unknown:
        raise ParameterError(f"truth has unknown key(s) {sorted(unknown)}; use 'outlets', 'q', 'background'")
    if "outlets" not in truth:
        raise ParameterError("truth needs 'outlets' ((n, 3) m; n may be 0)")
    xo = points("truth['outlets']", np.asarray(truth["outlets"], dtype=np.float64).reshape(-1, 3))
    q = truth.get("q")
    if q is not None:
        q = finite_array("truth['q']", q, dtype=np.float64).reshape(-1)
        if q.shape != (len(xo),):
            raise ShapeError(f"truth['q'] must hold one flow rate (m^3/s) per true outlet ({len(xo)}), "
                             f"got shape {q.shape}")
    bg = truth.get("background")
    if bg is not None:
        bg = points("truth['background']", bg).reshape(3)
    return xo, q, bg


def _xy(name, a, *, n_min=1):
    """An (m, 2) array of world x-y, m."""
    arr = finite_array(name, a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < n_min:
        raise ShapeError(f"{name} must have shape (m, 2) (world x, y in m; m >= {n_min}), got {arr.shape}")
    return arr


def _tank(tank):
    """``[[x_min, y_min], [x_max, y_max]]`` m, checked, or None."""
    if tank is None:
        return None
    t = finite_array("tank", tank, dtype=np.float64)
    if t.shape != (2, 2) or not np.all(t[1] > t[0]):
        raise ShapeError(f"tank must be [[x_min, y_min], [x_max, y_max]] in m with max > min, got {t.tolist()}")
    return t


def _lattice(lattice):
    """(pitch (2,), origin (2,), opening (2,)) m from ``dict(pitch, origin, opening)``, or None."""
    if lattice is None:
        return None
    if not isinstance(lattice, dict) or set(lattice) != {"pitch", "origin", "opening"}:
        raise ParameterError("lattice must be dict(pitch=(px, py), origin=(ox, oy), opening=(ax, ay)) in m, "
                             f"got {lattice!r}")
    out = []
    for k in ("pitch", "origin", "opening"):
        v = finite_array(f"lattice[{k!r}]", lattice[k], dtype=np.float64).reshape(-1)
        if v.shape != (2,):
            raise ShapeError(f"lattice[{k!r}] must be (x, y) in m, got {lattice[k]!r}")
        if k != "origin" and not np.all(v > 0):
            raise ParameterError(f"lattice[{k!r}] = {v.tolist()} m must be > 0")
        out.append(v)
    return tuple(out)


def fitted_velocity(fit, pts) -> np.ndarray:
    """The fitted field at ``pts`` (..., 3) m: the sum of ``fit``'s sinks
    (:func:`fusion.leak.sink_velocity`, model ``fit.model``) plus its background, m/s."""
    p = points("pts", pts)
    v = np.broadcast_to(np.asarray(fit.background, dtype=np.float64), p.shape).copy()
    for o in fit.outlets:
        v += sink_velocity(p, o.position, o.q, model=fit.model)
    return v


def _q_text(q, q_std=None):
    if q_std is None:
        return f"Q = {q * L_MIN:.2f} L/min"
    return f"Q = {q * L_MIN:.2f} \u00b1 {q_std * L_MIN:.2f} L/min"


def _headline(fit):
    """One line on the outlets and the background current of ``fit``."""
    if not fit.outlets:
        head = "no outlet found (background-only model)"
    elif not fit.detected:
        head = f"no outlet found (the best sink is not significant at level {fit.level:g})"
    else:
        n = len(fit.outlets)
        head = f"{n} outlet{'s' if n > 1 else ''}: " + "; ".join(
            f"{k + 1}: {_q_text(o.q, o.q_std)}" for k, o in enumerate(fit.outlets))
    bg, bs = np.asarray(fit.background) * 1e3, fit.background_std
    con = np.ones(3, bool) if fit.background_constrained is None else np.asarray(fit.background_constrained)
    parts = []
    for i, ax in enumerate("xy"):
        s = "" if bs is None else f" \u00b1 {bs[i] * 1e3:.2f}"
        parts.append(f"{ax} {bg[i]:+.2f}{s}" if con[i] else f"{ax} unconstrained")
    return head, "background current (mm/s): " + ", ".join(parts)


# ------------------------------------------------------------------- top view
def _grid_arrows(grid):
    """Horizontal mean of ``grid`` (count-weighted over its z layers) where both horizontal
    directions are measured: (xy (m, 2) m, v (m, 2) m/s)."""
    c = grid.centres()
    # only voxels whose measured directions include both horizontal ones: elsewhere the
    # horizontal components are unmeasured (0 in the grid), not still water
    cov = np.where(np.isfinite(grid.covariance), grid.covariance, 0.0)
    lam, u = np.linalg.eigh(cov)
    keep = lam > 1e-9 * np.maximum(lam[..., -1:], 1e-300)
    proj = np.einsum("...ik,...k,...jk->...ij", u, keep.astype(np.float64), u)
    horiz = np.linalg.eigvalsh(proj[..., :2, :2])[..., 0] > 0.5
    cnt = np.where(horiz & (grid.counts > 0), grid.counts, 0).astype(np.float64)
    v = np.where(np.isfinite(grid.velocity), grid.velocity, 0.0)
    wsum = cnt.sum(axis=2)
    vx = (v[..., 0] * cnt).sum(axis=2) / np.maximum(wsum, 1)
    vy = (v[..., 1] * cnt).sum(axis=2) / np.maximum(wsum, 1)
    m = wsum > 0
    return c[..., 0, :2][m], np.stack([vx[m], vy[m]], axis=1)


def _openings(lat, box, max_openings=20_000):
    """Lower-left corners (m, 2) and size (2,) of the lattice openings whose centres lie in ``box``."""
    pitch, origin, opening = lat
    lo = np.ceil((box[0] - origin) / pitch).astype(int)
    hi = np.floor((box[1] - origin) / pitch).astype(int)
    n = np.maximum(hi - lo + 1, 0)
    if n[0] * n[1] > max_openings:
        raise ParameterError(f"lattice pitch {pitch.tolist()} m gives {n[0] * n[1]} openings in the drawn area "
                             f"(at most {max_openings}): check its units (m)")
    i, j = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
    c = origin + np.stack([i.ravel(), j.ravel()], axis=1) * pitch
    return c - opening / 2, opening


def _zoom_box(o, others):
    """Half-width (m) of the close-up around outlet ``o``: 4 times its 2-sigma major axis in x-y,
    at least 15 mm, and wide enough for the true outlets within 60 mm."""
    c2 = np.nan_to_num(np.asarray(o.cov)[:2, :2])
    major = 2.0 * math.sqrt(max(float(np.linalg.eigvalsh(c2)[-1]), 0.0))
    h = max(4.0 * major, 0.015)
    for t in others:
        d = float(np.max(np.abs(t[:2] - o.position[:2])))
        if d < 0.06:
            h = max(h, 1.3 * d + 0.004)
    return h


def leak_figure(grid=None, data=None, fit=None, *, truth=None, tank=None, lattice=None, path_xy=None,
                stations=None, title="Leak map (top view)", bounds=None):
    """The top view of the leak map as a matplotlib figure (the one set-up of
    :mod:`fusion.products.png`); :func:`save_leak_png` writes it.

    x forward to the right, y left up, equal aspect, mm. The overview (left) shows the tank
    outline, the grating's openings, the robot's track and the stations (numbered in the
    order visited), the measured components as arrows (their horizontal part, coloured by
    the component's magnitude, mm/s), the streamlines of the fitted field in the horizontal
    plane at the median gate height, each fitted outlet (``+``, with its 1- and 2-sigma x-y
    ellipses) and each true outlet (``x``). One close-up per fitted outlet (right) shows its
    ellipses at a readable scale with its Q and, when a truth is given, the distance and
    Mahalanobis distance (x-y) of the nearest true outlet. The title says how many outlets
    were found ("no outlet found" without one) and the background current with its 1-sigma
    (or "unconstrained" where no beam sees it). One legend for all panels, below them.

    Parameters
    ----------
    grid : fusion.leak.FlowGrid, optional
        Drawn as the arrows (horizontal mean per voxel column, where both horizontal
        directions are measured) only when ``data`` is None.
    data : fusion.leak.LeakData, optional
        The measured components (``positions``, ``directions * values``). Beyond
        :data:`MAX_ARROWS` rows every k-th is drawn (the legend says so).
    fit : fusion.leak.SinkFit, optional
        The fit: its ``outlets`` (0-3), ``background``, ``model``.
    truth : dict or array_like, optional
        ``{"outlets": (n, 3) m, "q": (n,) m**3/s, "background": (3,) m/s}`` (``q`` and
        ``background`` optional; n may be 0), or the true outlet positions (n, 3) or (3,) m.
    tank : (2, 2) array_like, optional
        ``[[x_min, y_min], [x_max, y_max]]``, world m: the outline, and the default bounds.
    lattice : dict, optional
        ``dict(pitch=(px, py), origin=(ox, oy), opening=(ax, ay))`` m: opening centres at
        ``origin + (i px, j py)``, each ``ax`` by ``ay``; drawn over the tank (over the
        stations' box and one pitch around it without a tank).
    path_xy : (m, 2) array_like, optional
        The robot base track (estimated), world x-y in m.
    stations : (k, 2) array_like, optional
        World x-y of the sensor at each station in the order visited, m.
    title : str
        First line of the title.
    bounds : ((x_min, x_max), (y_min, y_max)), optional
        Axes limits of the overview, m (default: the tank, else everything drawn, 5 % margin).

    Returns
    -------
    matplotlib.figure.Figure
        Close it with ``pyplot().close(fig)`` (:func:`save_leak_png` does).

    Raises
    ------
    ShapeError, ParameterError, DataError
        A malformed ``truth``, ``tank``, ``lattice``, ``path_xy``, ``stations`` or ``bounds``.
    """
    from matplotlib.collections import PatchCollection
    from matplotlib.lines import Line2D
    from matplotlib.patches import Rectangle

    t_xyz, t_q, t_bg = _truth(truth)
    tank = _tank(tank)
    lat = _lattice(lattice)
    path_xy = None if path_xy is None else _xy("path_xy", path_xy, n_min=2)
    stations = None if stations is None else _xy("stations", stations)
    outlets = () if fit is None else tuple(fit.outlets)

    # the area drawn
    if bounds is not None:
        b = finite_array("bounds", bounds, dtype=np.float64)
        if b.shape != (2, 2) or not np.all(b[:, 1] > b[:, 0]):
            raise ShapeError(f"bounds must be ((x_min, x_max), (y_min, y_max)) in m, got {b.tolist()}")
        box = b.T.copy()
    elif tank is not None:
        box = tank + np.array([[-1.0], [1.0]]) * 0.03 * (tank[1] - tank[0])
    else:
        pts = [np.zeros((0, 2))]
        if data is not None:
            pts.append(data.positions[:, :2])
        elif grid is not None:
            pts.append(_grid_arrows(grid)[0])
        for a in (path_xy, stations, t_xyz[:, :2], np.array([o.position[:2] for o in outlets]).reshape(-1, 2)):
            if a is not None:
                pts.append(a)
        pts = np.concatenate(pts)
        if len(pts) == 0:
            pts = np.zeros((1, 2))
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        pad = np.maximum(0.05 * (hi - lo), 0.02)
        box = np.stack([lo - pad, hi + pad])
    span = float(np.max(box[1] - box[0]))

    n_zoom = len(outlets)
    half = [_zoom_box(o, t_xyz) for o in outlets]            # close-up half-widths, m
    plt = pyplot()
    fig = plt.figure(figsize=(12.5 if n_zoom else 9.0, 7.2), dpi=DPI, layout="constrained")
    gs = fig.add_gridspec(max(n_zoom, 1), 2 if n_zoom else 1, width_ratios=[2.3, 1] if n_zoom else [1])
    ax = fig.add_subplot(gs[:, 0])
    zooms = [fig.add_subplot(gs[k, 1]) for k in range(n_zoom)]
    panels = [ax] + zooms
    handles = []

    def legend(handle, label):
        handle.set_label(label)
        handles.append(handle)

    if tank is not None:
        t = tank * 1e3
        ax.add_patch(Rectangle(t[0], *(t[1] - t[0]), fill=False, ec="black", lw=1.6, zorder=2))
        legend(Line2D([], [], color="black", lw=1.6), "tank wall")
    if lat is not None:
        if tank is not None:
            area = tank
        else:
            ref = stations if stations is not None else box
            area = np.stack([ref.min(axis=0) - lat[0], ref.max(axis=0) + lat[0]])
        corners, size = _openings(lat, area)
        for a in panels:
            a.add_collection(PatchCollection([Rectangle(c, *(size * 1e3)) for c in corners * 1e3],
                                             facecolor="none", edgecolor="0.82", lw=0.4, zorder=0))
        legend(Rectangle((0, 0), 1, 1, fc="none", ec="0.7", lw=0.6),
               f"grating openings ({size[0] * 1e3:.0f} x {size[1] * 1e3:.0f} mm)")

    # the fitted field's streamlines in the horizontal plane at the median gate height
    z_s = float(np.median(data.positions[:, 2])) if data is not None and data.n else None
    if fit is not None and z_s is None:
        z_s = float(np.mean([o.position[2] for o in outlets])) + 0.05 if outlets else 0.0
    if fit is not None:
        def stream(a, lo, hi, density):
            xs, ys = np.linspace(lo[0], hi[0], 120), np.linspace(lo[1], hi[1], 120)
            X, Y = np.meshgrid(xs, ys)
            V = fitted_velocity(fit, np.stack([X, Y, np.full_like(X, z_s)], axis=-1))
            if np.any(np.hypot(V[..., 0], V[..., 1]) > 0):
                a.streamplot(X * 1e3, Y * 1e3, V[..., 0], V[..., 1], density=density, color="#6cc3d5",
                             linewidth=0.55, arrowsize=0.6, zorder=1)
        stream(ax, box[0], box[1], 1.1)
        for z, o, hw in zip(zooms, outlets, half):
            stream(z, o.position[:2] - hw, o.position[:2] + hw, 0.8)
        legend(Line2D([], [], color="#6cc3d5", lw=0.8),
               f"fitted field, streamlines at z = {z_s * 1e3:.0f} mm (median gate height)")

    # the measured components (or the gridded mean) as arrows coloured by speed
    xy = uv = col = None
    if data is not None and data.n:
        step = max(1, math.ceil(data.n / MAX_ARROWS))
        comp = data.values[:, None] * data.directions
        xy, uv, col = data.positions[::step, :2], comp[::step, :2], np.abs(data.values[::step]) * 1e3
        what = f"measured components ({data.n}" + (f", 1 in {step} drawn)" if step > 1 else ")")
        clabel = "measured component |v| (mm/s)"
    elif grid is not None:
        xy, uv = _grid_arrows(grid)
        col = np.hypot(uv[:, 0], uv[:, 1]) * 1e3
        what, clabel = f"gridded mean field ({len(xy)} columns)", "horizontal mean speed (mm/s)"
    if xy is not None and len(xy):
        h = np.hypot(uv[:, 0], uv[:, 1])
        ref = float(np.percentile(h, 95)) if np.any(h > 0) else 1.0
        vmax = float(np.percentile(col, 98)) if np.any(col > 0) else 1.0
        qv = None
        for a, L in [(ax, 0.035 * span)] + [(z, 0.12 * hw) for z, hw in zip(zooms, half)]:
            s = ref / (1e3 * L)
            qv_a = a.quiver(xy[:, 0] * 1e3, xy[:, 1] * 1e3, uv[:, 0], uv[:, 1], col, cmap="viridis",
                            clim=(0.0, vmax), angles="xy", scale_units="xy", scale=s, pivot="tail",
                            width=0.0022 if a is ax else 0.004, zorder=3)
            qv = qv if qv is not None else qv_a
        fig.colorbar(qv, ax=ax, label=clabel, shrink=0.8, pad=0.01)
        legend(Line2D([], [], ls="none", marker=r"$\rightarrow$", ms=10, color=pyplot().cm.viridis(0.6)),
               what)

    if path_xy is not None:
        ax.plot(path_xy[:, 0] * 1e3, path_xy[:, 1] * 1e3, "-", color="tab:orange", lw=0.9, zorder=4)
        legend(Line2D([], [], color="tab:orange", lw=0.9), "robot track (estimated)")
    if stations is not None:
        s = stations * 1e3
        ax.plot(s[:, 0], s[:, 1], "o", ms=9, mfc="white", mec="tab:orange", mew=1.2, zorder=5)
        for k, (x, y) in enumerate(s):
            ax.text(x, y, str(k + 1), ha="center", va="center", fontsize=6, zorder=6)
        legend(Line2D([], [], ls="none", marker="o", ms=8, mfc="white", mec="tab:orange"),
               f"stations 1-{len(s)} (order visited)")

    # the fitted outlets with their ellipses
    if fit is not None:
        for k, o in enumerate(outlets):
            colour = OUTLET_COLOURS[k % len(OUTLET_COLOURS)]
            c = o.position[:2] * 1e3
            c2 = np.asarray(o.cov)[:2, :2] * 1e6
            for a in panels if not zooms else (ax, zooms[k]):
                a.plot(*c, "+", color=colour, ms=14, mew=2.0, zorder=7)
                for ns, ls in ((1.0, "-"), (2.0, "--")):
                    el = ellipse_2d(c2, ns) + c
                    a.plot(el[:, 0], el[:, 1], ls, color=colour, lw=1.3, zorder=7)
            sig = 2.0 * np.sqrt(np.maximum(np.linalg.eigvalsh(0.5 * (c2 + c2.T)), 0.0))[::-1]
            state = "" if fit.detected else " (not significant)"
            label = (f"outlet {k + 1}{state}: ({c[0]:.0f}, {c[1]:.0f}) mm, {_q_text(o.q, o.q_std)}, "
                     f"2\u03c3 {sig[0]:.1f} x {sig[1]:.1f} mm")
            legend(Line2D([], [], ls="none", marker="+", ms=12, mew=2, color=colour), label)
            ax.annotate(f"{k + 1}", c, xytext=(6, 6), textcoords="offset points", color=colour, fontsize=9,
                        fontweight="bold", zorder=8)
            z = zooms[k]
            hw = half[k]
            z.set_xlim(c[0] - hw * 1e3, c[0] + hw * 1e3)
            z.set_ylim(c[1] - hw * 1e3, c[1] + hw * 1e3)
            text = [f"outlet {k + 1}{state}", _q_text(o.q, o.q_std), f"2\u03c3 ellipse {sig[0]:.1f} x {sig[1]:.1f} mm"]
            if len(t_xyz):
                j = int(np.argmin(np.linalg.norm(t_xyz[:, :2] - o.position[:2], axis=1)))
                d = t_xyz[j, :2] - o.position[:2]
                cxy = np.asarray(o.cov)[:2, :2]
                md = math.sqrt(max(float(d @ np.linalg.pinv(cxy, hermitian=True) @ d), 0.0))
                text.append(f"truth {j + 1}: {np.linalg.norm(d) * 1e3:.1f} mm away, {md:.1f}\u03c3 (x-y)")
            z.text(0.03, 0.97, "\n".join(text), transform=z.transAxes, va="top", ha="left", fontsize=7.5,
                   color=colour, bbox=dict(fc="white", ec=colour, alpha=0.85, lw=0.6), zorder=9)
            z.set_title(f"close-up of outlet {k + 1}", fontsize=8)
            ax.add_patch(Rectangle(c - hw * 1e3, 2 * hw * 1e3, 2 * hw * 1e3, fill=False, ec=colour, lw=0.6,
                                   ls=":", zorder=6))
        if outlets:
            legend(Line2D([], [], color="0.3", lw=1.3), "1\u03c3 ellipse (x-y)")
            legend(Line2D([], [], color="0.3", lw=1.3, ls="--"), "2\u03c3 ellipse (x-y)")
        else:
            legend(Line2D([], [], ls="none"), "no outlet found")

    if len(t_xyz):
        for a in panels:
            a.plot(t_xyz[:, 0] * 1e3, t_xyz[:, 1] * 1e3, "x", color="black", ms=10, mew=2.0, zorder=8)
        lab = "true outlet" + ("s" if len(t_xyz) > 1 else "")
        if t_q is not None:
            lab += ": " + ", ".join(f"{q * L_MIN:.2f}" for q in t_q) + " L/min"
        legend(Line2D([], [], ls="none", marker="x", ms=9, mew=2, color="black"), lab)
    elif truth is not None:
        legend(Line2D([], [], ls="none"), "truth: no outlet")

    ax.set_xlim(box[0, 0] * 1e3, box[1, 0] * 1e3)
    ax.set_ylim(box[0, 1] * 1e3, box[1, 1] * 1e3)
    for a in panels:
        a.set_aspect("equal", adjustable="box")
        a.set_xlabel("x (mm, forward)", fontsize=8)
        a.set_ylabel("y (mm, left)", fontsize=8)
        a.tick_params(labelsize=7)
    lines = [title]
    if fit is not None:
        head, bg = _headline(fit)
        if t_bg is not None:
            bg += f"; truth x {t_bg[0] * 1e3:+.2f}, y {t_bg[1] * 1e3:+.2f}"
        lines += [head, bg]
    fig.suptitle("\n".join(textwrap.fill(s, 130) for s in lines), fontsize=9)
    fig.legend(handles=handles, loc="outside lower center", ncol=2, fontsize=7, frameon=False)
    return fig


def save_leak_png(path, grid=None, data=None, fit=None, *, truth=None, tank=None, lattice=None, path_xy=None,
                  stations=None, title="Leak map (top view)", bounds=None) -> Path:
    """Write the top view of the leak map (:func:`leak_figure`) as a PNG, atomically.

    Parameters
    ----------
    path : path-like
        PNG file.
    grid : fusion.leak.FlowGrid, optional
        Drawn (as arrows) only without ``data``.
    data : fusion.leak.LeakData, optional
        The measured components (world frame, m and m/s).
    fit : fusion.leak.SinkFit, optional
        0-3 outlets, background, model.
    truth : dict or array_like, optional
        ``{"outlets": (n, 3) m, "q": (n,) m**3/s, "background": (3,) m/s}`` or outlet positions.
    tank : (2, 2) array_like, optional
        ``[[x_min, y_min], [x_max, y_max]]``, m.
    lattice : dict, optional
        ``dict(pitch=(px, py), origin=(ox, oy), opening=(ax, ay))``, m.
    path_xy : (m, 2) array_like, optional
        Robot base track (estimated), m.
    stations : (k, 2) array_like, optional
        Sensor x-y per station in the order visited, m.
    title : str
    bounds : ((x_min, x_max), (y_min, y_max)), optional
        Overview limits, m.

    Returns
    -------
    Path
        ``path``.
    """
    fig = leak_figure(grid, data, fit, truth=truth, tank=tank, lattice=lattice, path_xy=path_xy,
                      stations=stations, title=title, bounds=bounds)
    return save_png(fig, path)


# ------------------------------------------------------------------- 3-D view
def _ellipsoid(pv, centre, axes, dirs, n_sigma=2.0, min_axis=5e-4):
    """The ``n_sigma`` ellipsoid (PolyData, m) of semi-axes ``axes`` (1 sigma, m) along the columns
    of ``dirs``; axes below ``min_axis`` (a wall's flat direction) get that thickness to be seen."""
    s = pv.Sphere(radius=1.0, theta_resolution=36, phi_resolution=18)
    a = np.maximum(n_sigma * np.nan_to_num(np.asarray(axes, dtype=np.float64)), min_axis)
    s.points = (np.asarray(s.points) * a) @ np.asarray(dirs, dtype=np.float64).T + centre
    return s


def _thin(data, n_max):
    """Every k-th row of ``data``, at most ``n_max`` of them."""
    return slice(None, None, max(1, math.ceil(data.n / n_max)))


def save_leak_3d_png(path, data, fit, *, truth=None, tank=None, floor_z=None, path_xy=None, stations=None) -> str:
    """A 3-D view of the leak map, rendered off screen (pyvista; matplotlib fallback).

    Left: the whole survey seen from the front left above (x to the right, y away, z up): the
    tank floor (``tank`` at ``floor_z``) with its walls up to the grating (z = 0, or 10 mm above
    the highest gate where that is higher), the robot's track and the numbered stations on the
    grating, the measured components as arrows
    (``directions * values``, coloured by ``|values|``, mm/s; at most 2500, every k-th), each
    fitted outlet's 2-sigma ellipsoid (a wall's flat direction drawn 1 mm thick) and the true
    outlets (black spheres). Right (with outlets): a close-up of the ellipsoids and the truth.

    Parameters
    ----------
    path : path-like
        PNG file, written atomically.
    data : fusion.leak.LeakData
        The measured components.
    fit : fusion.leak.SinkFit or None
        Its ``outlets`` (0-3).
    truth : dict or array_like, optional
        As :func:`leak_figure`.
    tank : (2, 2) array_like, optional
        ``[[x_min, y_min], [x_max, y_max]]`` world m (default: the components' x-y box).
    floor_z : float, optional
        Height of the tank floor, m (default: the lowest outlet, fitted or true, else the
        lowest gate less 20 mm).
    path_xy : (m, 2) array_like, optional
        Robot base track, world x-y m (drawn at z = 0).
    stations : (k, 2) array_like, optional
        Sensor x-y at each station in the order visited, m (drawn at z = 0, numbered).

    Returns
    -------
    str
        ``"pyvista"`` or ``"matplotlib"``: which renderer produced the file (the matplotlib
        fallback, used when VTK cannot render here, says so in its title), as
        :func:`fusion.products.debris.render_png`.

    Raises
    ------
    DataError
        No components to draw.
    """
    path = Path(path)
    if data is None or data.n == 0:
        raise DataError("no components to draw in the 3-D leak view")
    t_xyz = _truth(truth)[0]
    tank = _tank(tank)
    path_xy = None if path_xy is None else _xy("path_xy", path_xy, n_min=2)
    stations = None if stations is None else _xy("stations", stations)
    outlets = () if fit is None else tuple(fit.outlets)
    if tank is None:
        lo, hi = data.positions[:, :2].min(axis=0), data.positions[:, :2].max(axis=0)
        tank = np.stack([lo - 0.03, hi + 0.03])
    if floor_z is None:
        zs = [o.position[2] for o in outlets] + list(t_xyz[:, 2])
        floor_z = min(zs) if zs else float(data.positions[:, 2].min()) - 0.02
    floor_z = float(floor_z)
    z_top = max(0.0, float(data.positions[:, 2].max()) + 0.01)        # the grating (z = 0) or above the gates
    if not math.isfinite(floor_z) or floor_z >= z_top:
        raise ParameterError(f"floor_z = {floor_z!r} m must lie below the gates and the grating (z = {z_top:g} m)")
    sel = _thin(data, 2500)
    pos = data.positions[sel]
    vec = (data.values[:, None] * data.directions)[sel]
    speed = np.abs(data.values[sel]) * 1e3
    span = float(np.max(tank[1] - tank[0]))
    ref = float(np.percentile(np.linalg.norm(vec, axis=1), 95)) or 1.0
    title = "Leak map (3-D)"
    if fit is not None:
        title += ": " + _headline(fit)[0]
    try:
        pv = pyvista()
        n_out = len(outlets)
        shape = f"1|{n_out}" if n_out else (1, 1)
        pl = pv.Plotter(off_screen=True, window_size=(1700, 850) if n_out else (1200, 850), shape=shape,
                        border=False, **({"splitting_position": 0.62} if n_out else {}))
        pl.set_background("white")
        # arrow length proportional to |v| (clipped at twice the 95th percentile, which is 3 % of the tank)
        lengths = np.minimum(np.linalg.norm(vec, axis=1) / ref, 2.0) * 0.03 * span
        arrows = _arrows(pv, pos, vec, lengths, speed)
        floor = pv.Plane(center=(*(tank.mean(axis=0)), floor_z), direction=(0, 0, 1),
                         i_size=float(tank[1, 0] - tank[0, 0]), j_size=float(tank[1, 1] - tank[0, 1]))
        box = pv.Box(bounds=(tank[0, 0], tank[1, 0], tank[0, 1], tank[1, 1], floor_z, z_top))
        ells = [_ellipsoid(pv, o.position, o.axes, o.axes_dirs) for o in outlets]
        clim = (0.0, float(np.percentile(speed, 98)) or 1.0)

        def scene(big, arrows, floor, r_truth):
            pl.add_mesh(floor, color="#d9d4c7", opacity=0.7)
            if arrows.n_points:
                pl.add_mesh(arrows, scalars="speed (mm/s)", cmap="viridis", clim=clim, show_scalar_bar=big,
                            scalar_bar_args=dict(title="measured component speed (mm/s)", color="black",
                                                 vertical=False, position_x=0.25, position_y=0.03, width=0.5,
                                                 height=0.06, title_font_size=14, label_font_size=12))
            for k, e in enumerate(ells):
                pl.add_mesh(e, color=OUTLET_COLOURS[k % 3], opacity=0.6, smooth_shading=True)
            if len(t_xyz):
                pl.add_mesh(pv.PolyData(t_xyz).glyph(geom=pv.Sphere(radius=r_truth), scale=False,
                                                     orient=False), color="black")

        pl.subplot(0) if n_out else pl.subplot(0, 0)
        scene(True, arrows, floor, 0.006)
        pl.add_mesh(box.outline(), color="black", line_width=1.5)
        for k, o in enumerate(outlets):          # a pole from each outlet up to the grating: where to look
            pl.add_mesh(pv.Line(o.position, (o.position[0], o.position[1], z_top)), color=OUTLET_COLOURS[k % 3],
                        line_width=3)
            pl.add_point_labels(np.array([[o.position[0], o.position[1], z_top]]),
                                [f"{k + 1}: {_q_text(o.q, o.q_std)}"], font_size=13, point_size=1,
                                text_color=OUTLET_COLOURS[k % 3], shape_opacity=0.7, always_visible=True)
        if path_xy is not None:
            pl.add_mesh(pv.lines_from_points(np.column_stack([path_xy, np.full(len(path_xy), z_top)])),
                        color="orange", line_width=2)
        if stations is not None:
            sp = np.column_stack([stations, np.full(len(stations), z_top)])
            pl.add_point_labels(sp, [str(k + 1) for k in range(len(sp))], font_size=11, point_size=10,
                                point_color="orange", text_color="black", shape_opacity=0.0,
                                render_points_as_spheres=True, always_visible=True)
        legend = [["components (arrows)", "green"]]
        legend += [[f"outlet {k + 1}, 2-sigma", OUTLET_COLOURS[k % 3]] for k in range(n_out)]
        if len(t_xyz):
            legend.append(["true outlet", "black"])
        if stations is not None:
            legend.append(["stations (order)", "orange"])
        pl.add_legend(legend, bcolor="white", border=True, size=(0.2, 0.04 * len(legend)),
                      loc="upper right", face="rectangle")
        pl.add_text(textwrap.fill(title, 60), position="upper_left", font_size=10, color="black")
        c = np.array([*(tank.mean(axis=0)), 0.5 * (floor_z + z_top)])
        pl.camera_position = [tuple(c + np.array([-0.35, -1.3, 0.9])), tuple(c), (0.0, 0.0, 1.0)]
        pl.reset_camera(bounds=box.bounds)
        pl.camera.zoom(1.1)
        pl.show_axes()
        for k, o in enumerate(outlets):           # a close-up of each outlet's ellipsoid
            pl.subplot(k + 1)
            hw = max(_zoom_box(o, t_xyz), float(np.max(2.0 * np.nan_to_num(o.axes))) * 3.0)
            x, y, z = o.position
            zb = (x - hw, x + hw, y - hw, y + hw, z - 0.2 * hw, z + hw)
            inside = np.all((pos >= np.array(zb[::2])) & (pos <= np.array(zb[1::2])), axis=1)
            near = (_arrows(pv, pos[inside], vec[inside], lengths[inside] * (0.25 * hw / (0.03 * span)), speed[inside])
                    if inside.any() else pv.PolyData())
            # the floor just under the (flat, 1 mm thick in a wall) ellipsoid so that it shows
            scene(False, near, pv.Plane(center=(x, y, floor_z - 6e-4), direction=(0, 0, 1), i_size=2 * hw,
                                        j_size=2 * hw), 0.04 * hw)
            pl.camera_position = [(x - 0.4 * hw, y - 2.2 * hw, z + 1.6 * hw), (x, y, z), (0.0, 0.0, 1.0)]
            pl.reset_camera(bounds=zb)
            pl.show_bounds(bounds=zb, color="black", xtitle="x (m)", ytitle="y (m)", ztitle="z (m)", font_size=8,
                           fmt="%.3f", n_zlabels=2)
            pl.add_text(f"outlet {k + 1}: 2-sigma ellipsoid, {_q_text(o.q, o.q_std)}", font_size=9,
                        color=OUTLET_COLOURS[k % 3])
        return screenshot(pl, path)
    except Exception as exc:  # noqa: BLE001 - any VTK/OpenGL failure falls back to matplotlib
        reason = type(exc).__name__
    fig = pyplot().figure(figsize=(9, 7), dpi=DPI)
    ax = fig.add_subplot(projection="3d")
    ax.quiver(pos[:, 0], pos[:, 1], pos[:, 2], *(vec / ref * 0.03 * span).T, color="tab:green", linewidth=0.5,
              label="components")
    for k, o in enumerate(outlets):
        u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(0, np.pi, 12))
        s = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)], axis=-1)
        e = (s * np.maximum(2.0 * np.nan_to_num(o.axes), 5e-4)) @ np.asarray(o.axes_dirs).T + o.position
        ax.plot_wireframe(e[..., 0], e[..., 1], e[..., 2], color=OUTLET_COLOURS[k % 3], lw=0.5,
                          label=f"outlet {k + 1}: {_q_text(o.q, o.q_std)} (2-sigma)")
    if len(t_xyz):
        ax.scatter(*t_xyz.T, color="black", marker="x", s=40, label="true outlet")
    if stations is not None:
        ax.scatter(stations[:, 0], stations[:, 1], z_top, color="orange", label="stations")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.legend(fontsize=7)
    ax.set_title(f"{title} (matplotlib fallback: pyvista failed with {reason})", fontsize=9)
    save_png(fig, path)
    return "matplotlib"


def _arrows(pv, pos, vec, lengths, speed):
    """Arrow glyphs (PolyData) at ``pos`` along ``vec`` of ``lengths`` m, point data ``speed (mm/s)``."""
    d = vec / np.maximum(np.linalg.norm(vec, axis=1, keepdims=True), 1e-300)
    cloud = pv.PolyData(np.ascontiguousarray(pos))
    cloud["dir"] = d * lengths[:, None]
    cloud["speed (mm/s)"] = speed
    return cloud.glyph(orient="dir", scale="dir", factor=1.0,
                       geom=pv.Arrow(tip_length=0.3, shaft_radius=0.06, tip_radius=0.15))


# ------------------------------------------------------------------- VTK
def write_gates_vtp(path, data) -> Path:
    """VTK PolyData (.vtp) of the components: points = gates, active vectors = value * direction.

    Point arrays: ``velocity_component`` (m/s), ``direction`` (unit), ``component_vector``
    (m/s, active vectors), ``std`` (m/s), ``group``, ``gate``.
    """
    pv = pyvista()
    if data.n == 0:
        raise ParameterError("no components to write")
    mesh = pv.PolyData(np.ascontiguousarray(data.positions, dtype=np.float64))
    mesh.point_data["velocity_component"] = data.values
    mesh.point_data["direction"] = data.directions
    mesh.point_data["std"] = np.sqrt(data.variances)
    mesh.point_data["group"] = data.group
    mesh.point_data["gate"] = data.gate
    mesh.point_data["component_vector"] = data.values[:, None] * data.directions
    mesh.set_active_vectors("component_vector")
    return save_mesh(mesh, path)


def write_grid_vtp(path, grid) -> Path:
    """VTK PolyData (.vtp) of the gridded mean field: one point per voxel with data.

    Point arrays: ``velocity`` (m/s, active vectors; unmeasured components 0),
    ``counts``, ``rank``, ``speed_std`` (m/s, sqrt of the covariance trace).
    """
    pv = pyvista()
    m = grid.counts > 0
    if not m.any():
        raise ParameterError("the grid holds no measurements")
    mesh = pv.PolyData(np.ascontiguousarray(grid.centres()[m], dtype=np.float64))
    mesh.point_data["velocity"] = np.nan_to_num(grid.velocity[m])
    mesh.point_data["counts"] = grid.counts[m]
    mesh.point_data["rank"] = grid.rank[m]
    mesh.point_data["speed_std"] = np.sqrt(np.maximum(np.trace(grid.covariance[m], axis1=1, axis2=2), 0.0))
    mesh.set_active_vectors("velocity")
    return save_mesh(mesh, path)


#: ``kind`` codes of :func:`write_outlets_vtp`.
KIND_OUTLET, KIND_ELLIPSOID, KIND_TRUTH = 0, 1, 2


def write_outlets_vtp(path, fit, *, truth=None) -> Path:
    """VTK PolyData (.vtp) of the fitted outlets, their 2-sigma ellipsoids and the true outlets.

    One file for ParaView (threshold on ``kind`` to separate them): each fitted outlet is a
    vertex at its position (``kind`` 0), its 2-sigma ellipsoid a closed triangle surface
    (``kind`` 1; a wall's flat direction drawn 1 mm thick), each true outlet a vertex
    (``kind`` 2). Point and cell arrays: ``kind``, ``outlet`` (index in ``fit.outlets``, or
    in the truth for ``kind`` 2), ``q`` and ``q_std`` (m^3/s; the true q for ``kind`` 2 where
    known, else NaN; q_std NaN). Field data: ``n_outlets``, ``detected``, ``background``
    (m/s), ``background_std`` (m/s), ``model``. With no outlet and no truth the file holds no
    points (a valid, empty PolyData).

    Parameters
    ----------
    path : path-like
        Ends in ``.vtp``; written atomically.
    fit : fusion.leak.SinkFit
    truth : dict or array_like, optional
        As :func:`leak_figure`.

    Returns
    -------
    Path
    """
    pv = pyvista()
    t_xyz, t_q, _ = _truth(truth)
    parts = []

    def add(mesh, kind, idx, q, q_std):
        n, m = mesh.n_points, mesh.n_cells
        for data, cnt in ((mesh.point_data, n), (mesh.cell_data, m)):
            data["kind"] = np.full(cnt, kind, np.int32)
            data["outlet"] = np.full(cnt, idx, np.int32)
            data["q"] = np.full(cnt, q, np.float64)
            data["q_std"] = np.full(cnt, q_std, np.float64)
        parts.append(mesh)

    for k, o in enumerate(fit.outlets):
        add(pv.PolyData(np.asarray(o.position, dtype=np.float64)[None]), KIND_OUTLET, k, o.q, o.q_std)
        add(_ellipsoid(pv, o.position, o.axes, o.axes_dirs).triangulate(), KIND_ELLIPSOID, k, o.q, o.q_std)
    for j, x in enumerate(t_xyz):
        add(pv.PolyData(x[None]), KIND_TRUTH, j, math.nan if t_q is None else float(t_q[j]), math.nan)
    mesh = pv.merge(parts, merge_points=False) if parts else pv.PolyData()
    mesh.field_data["n_outlets"] = np.array([len(fit.outlets)])
    mesh.field_data["detected"] = np.array([int(bool(fit.detected))])
    mesh.field_data["background"] = np.asarray(fit.background, dtype=np.float64)
    if fit.background_std is not None:
        mesh.field_data["background_std"] = np.asarray(fit.background_std, dtype=np.float64)
    mesh.field_data["model"] = np.array([fit.model])
    return save_mesh(mesh, path, ".vtp")


# ------------------------------------------------------------------- HDF5
def write_leak_hdf5(target, data=None, grid=None, fit=None, *, truth=None, group="leak_map"):
    """Write the leak map into an HDF5 file (path) or an open h5py group, under ``group``.

    Layout (documented in ``docs/format.md``, "Products"): ``/leak_map`` with
    ``components/`` (positions, directions, values, std, group, gate, position_cov),
    ``grid/`` (origin, spacing, counts, velocity, covariance, rank), ``outlet/`` (the fit:
    attributes detected, n_outlets, q, q_std, z_q, p_wald, p_lr, level, model, ...; datasets
    position, covariance, axes, axes_dirs of the strongest outlet (NaN without one),
    background, background_cov, background_std, background_constrained, init; ``truth`` (3,)
    when exactly one true outlet), ``outlets/`` (every fitted outlet, q descending: positions
    (n, 3) m, cov (n, 3, 3) m^2, q (n,) m^3/s, q_std (n,) m^3/s, z_q, p_wald, axes (n, 3) m,
    axes_dirs (n, 3, 3), at_bound; n may be 0) and ``truth/`` (outlets (n, 3) m, q (n,) m^3/s
    and background (3,) m/s where given). Every dataset has a ``units`` attribute. A path is
    written to a temporary file and renamed when complete.

    Parameters
    ----------
    target : path-like or h5py.Group
    data : fusion.leak.LeakData, optional
    grid : fusion.leak.FlowGrid, optional
    fit : fusion.leak.SinkFit, optional
    truth : dict or array_like, optional
        As :func:`leak_figure`.
    group : str

    Returns
    -------
    Path or h5py.Group
        The file written, or the new group of an open ``target``.
    """
    t_xyz, t_q, t_bg = _truth(truth)

    def fill(root):
        if group in root:
            del root[group]
        g = root.create_group(group)
        g.attrs["schema"] = "rhinous.leak_map"
        g.attrs["version"] = 2
        g.attrs["frame"] = "world (grating floor; x forward, y left, z up)"
        if data is not None:
            c = g.create_group("components")
            _ds(c, "positions", data.positions, "m", "component positions (n, 3)")
            _ds(c, "directions", data.directions, "1", "unit directions (n, 3)")
            _ds(c, "values", data.values, "m/s", "velocity component V . direction (n,)")
            _ds(c, "std", np.sqrt(data.variances), "m/s", "standard deviation of values (n,)")
            _ds(c, "group", data.group, "1", "pose label; rows sharing a label share one position error (-1: none)")
            _ds(c, "gate", data.gate, "1", "input gate index of each row")
            _ds(c, "position_cov", data.position_cov, "m^2", "gate position covariance (n, 3, 3)")
        if grid is not None:
            s = g.create_group("grid")
            _ds(s, "origin", grid.origin, "m", "grid corner (3,)")
            _ds(s, "spacing", grid.spacing, "m", "voxel size (3,)")
            _ds(s, "counts", grid.counts, "1", "components per voxel (nx, ny, nz)")
            _ds(s, "velocity", grid.velocity, "m/s", "least-squares mean vector per voxel (nx, ny, nz, 3)")
            _ds(s, "covariance", grid.covariance, "(m/s)^2", "its covariance (nx, ny, nz, 3, 3)")
            _ds(s, "rank", grid.rank, "1", "directions measured per voxel")
        if fit is not None:
            o = g.create_group("outlet")
            for k in ("detected", "n_outlets", "q", "q_std", "z_q", "deviance", "p_wald", "p_lr", "level", "chi2",
                      "dof", "scale", "n_rows", "n_outliers", "model", "init_method", "success"):
                o.attrs[k] = getattr(fit, k)
            o.attrs["q_units"] = "m^3/s"
            _ds(o, "position", fit.outlet, "m", "strongest estimated outlet (3,); NaN without an outlet")
            _ds(o, "covariance", fit.outlet_cov, "m^2", "its 1-sigma covariance (3, 3)")
            _ds(o, "axes", fit.axes, "m", "1-sigma ellipsoid semi-axes, descending (3,)")
            _ds(o, "axes_dirs", fit.axes_dirs, "1", "ellipsoid axis directions as columns (3, 3)")
            _ds(o, "background", fit.background, "m/s", "uniform background current (3,)")
            _ds(o, "background_cov", fit.background_cov, "(m/s)^2", "its covariance (3, 3)")
            if fit.background_std is not None:
                _ds(o, "background_std", fit.background_std, "m/s", "1-sigma of the background per axis (3,)")
            if fit.background_constrained is not None:
                _ds(o, "background_constrained", np.asarray(fit.background_constrained, bool), "1",
                    "the data constrain this background component (3,); else never report it")
            _ds(o, "init", np.asarray(fit.init, dtype=np.float64), "m", "start point(s) of the fit")
            if len(t_xyz) == 1:
                _ds(o, "truth", t_xyz[0], "m", "true outlet (3,)")
            outs = fit.outlets
            a = g.create_group("outlets")
            a.attrs["n_outlets"] = len(outs)
            a.attrs["order"] = "q descending"
            _ds(a, "positions", np.array([x.position for x in outs]).reshape(-1, 3), "m", "outlet positions (n, 3)")
            _ds(a, "cov", np.array([x.cov for x in outs]).reshape(-1, 3, 3), "m^2",
                "1-sigma position covariance per outlet (n, 3, 3)")
            _ds(a, "q", np.array([x.q for x in outs], dtype=np.float64), "m^3/s", "flow rate into each outlet (n,)")
            _ds(a, "q_std", np.array([x.q_std for x in outs], dtype=np.float64), "m^3/s", "its 1-sigma (n,)")
            _ds(a, "z_q", np.array([x.z_q for x in outs], dtype=np.float64), "1", "q / q_std (n,)")
            _ds(a, "p_wald", np.array([x.p_wald for x in outs], dtype=np.float64), "1",
                "one-sided Wald p-value of q > 0 (n,)")
            _ds(a, "axes", np.array([x.axes for x in outs]).reshape(-1, 3), "m",
                "1-sigma ellipsoid semi-axes, descending (n, 3)")
            _ds(a, "axes_dirs", np.array([x.axes_dirs for x in outs]).reshape(-1, 3, 3), "1",
                "ellipsoid axis directions as columns (n, 3, 3)")
            _ds(a, "at_bound", np.array([bool(x.at_bound) for x in outs], dtype=bool), "1",
                "the outlet ended on the search box (a bearing, not a location) (n,)")
        if truth is not None:
            t = g.create_group("truth")
            _ds(t, "outlets", t_xyz, "m", "true outlet positions (n, 3)")
            if t_q is not None:
                _ds(t, "q", t_q, "m^3/s", "true flow rate per outlet (n,)")
            if t_bg is not None:
                _ds(t, "background", t_bg, "m/s", "true background current (3,)")
        return g

    with h5_target(target, "w") as root:
        g = fill(root)
    return g if root is target else Path(target)
