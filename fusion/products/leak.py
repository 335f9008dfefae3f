"""Leak-map products: top-view PNG, VTK vectors (.vtp) and the ``/leak_map`` HDF5 group."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

from fusion.leak.fit import ellipse_2d
from ultrasound.errors import ParameterError

from .hdf5 import dataset as _ds
from .hdf5 import h5_target
from .png import figure, save_png
from .vtk import pyvista, save_mesh

__all__ = ["save_leak_png", "write_gates_vtp", "write_grid_vtp", "write_leak_hdf5"]


def save_leak_png(path, grid=None, data=None, fit=None, *, truth=None, title="Leak map (top view)",
                  bounds=None) -> Path:
    """Top-view PNG of the leak map (matplotlib Agg), x forward to the right, y left up.

    Draws the gridded mean field as a quiver (``grid``, a :class:`fusion.leak.FlowGrid`;
    horizontal components averaged over its z layers, count-weighted, in the voxels where
    both horizontal directions are measured), the gate positions
    (``data``), the estimated outlet with its 1- and 2-sigma ellipses (marginal x-y
    covariance of ``fit``, or "no outlet" in the title) and the true outlet ``truth``
    (3,) m when given. ``bounds`` ((xmin, xmax), (ymin, ymax)) in m sets the axes.
    """
    fig, ax = figure((7.0, 5.5))
    if data is not None:
        p = data.positions * 1e3
        ax.plot(p[:, 0], p[:, 1], ".", color="0.6", ms=1.5, label=f"gates ({data.n} components)")
    if grid is not None:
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
        if m.any():
            sp = np.hypot(vx[m], vy[m]) * 1e3
            q = ax.quiver(c[..., 0, 0][m] * 1e3, c[..., 0, 1][m] * 1e3, vx[m], vy[m], sp, cmap="viridis",
                          angles="xy", pivot="mid")
            fig.colorbar(q, ax=ax, label="horizontal mean speed (mm/s)")
    if fit is not None:
        o = fit.outlet * 1e3
        c2 = fit.outlet_cov[:2, :2] * 1e6
        lab = "outlet estimate" if fit.detected else "best sink (not significant)"
        ax.plot(o[0], o[1], "r+", ms=12, mew=2, label=lab)
        for ns, ls in ((1.0, "-"), (2.0, "--")):
            el = ellipse_2d(c2, ns) + o[:2]
            ax.plot(el[:, 0], el[:, 1], "r" + ls, lw=1.2, label=f"{ns:g}-sigma")
        if not fit.detected:
            title = f"{title}: no outlet (Q not significant at {fit.level:g})"
        else:
            title = f"{title}: Q = {fit.q * 6e4:.2f} +- {fit.q_std * 6e4:.2f} L/min"
    if truth is not None:
        t = np.asarray(truth, dtype=np.float64).reshape(3) * 1e3
        ax.plot(t[0], t[1], "kx", ms=10, mew=2, label="true outlet")
    if bounds is not None:
        (x0, x1), (y0, y1) = bounds
        ax.set_xlim(x0 * 1e3, x1 * 1e3)
        ax.set_ylim(y0 * 1e3, y1 * 1e3)
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm, forward)")
    ax.set_ylabel("y (mm, left)")
    ax.set_title(textwrap.fill(title, 70), fontsize=9)
    ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    return save_png(fig, path)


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


def write_leak_hdf5(target, data=None, grid=None, fit=None, *, truth=None, group="leak_map"):
    """Write the leak map into an HDF5 file (path) or an open h5py group, under ``group``.

    Layout (documented in ``docs/format.md``, "Products"): ``/leak_map`` with
    ``components/`` (positions, directions, values, std, group, gate), ``grid/`` (origin,
    spacing, counts, velocity, covariance, rank) and ``outlet/`` (attributes detected,
    q, q_std, z_q, p_wald, p_lr, level, model; datasets position, covariance, axes,
    axes_dirs, background, background_cov, truth). Every dataset has a ``units`` attribute.
    A path is written to a temporary file and renamed when complete.
    """
    def fill(root):
        if group in root:
            del root[group]
        g = root.create_group(group)
        g.attrs["schema"] = "rhinous.leak_map"
        g.attrs["version"] = 1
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
            for k in ("detected", "q", "q_std", "z_q", "deviance", "p_wald", "p_lr", "level", "chi2", "dof",
                      "scale", "n_rows", "n_outliers", "model", "init_method", "success"):
                o.attrs[k] = getattr(fit, k)
            o.attrs["q_units"] = "m^3/s"
            _ds(o, "position", fit.outlet, "m", "estimated outlet (3,)")
            _ds(o, "covariance", fit.outlet_cov, "m^2", "outlet 1-sigma covariance (3, 3)")
            _ds(o, "axes", fit.axes, "m", "1-sigma ellipsoid semi-axes, descending (3,)")
            _ds(o, "axes_dirs", fit.axes_dirs, "1", "ellipsoid axis directions as columns (3, 3)")
            _ds(o, "background", fit.background, "m/s", "uniform background current (3,)")
            _ds(o, "background_cov", fit.background_cov, "(m/s)^2", "its covariance (3, 3)")
            _ds(o, "init", fit.init, "m", "start point of the fit (3,)")
            if truth is not None:
                _ds(o, "truth", np.asarray(truth, dtype=np.float64).reshape(3), "m", "true outlet (3,)")
        return g

    with h5_target(target, "w") as root:
        g = fill(root)
    return g if root is target else Path(target)
