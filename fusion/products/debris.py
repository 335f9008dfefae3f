"""Debris-map products: the volume (``.vti``), the surface (``.vtp``), the ``/debris`` group of
the HDF5 product file and the 3-D render (PNG); :func:`write_products` writes them all."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusion.debris.surface import image_data
from fusion.debris.volume import DebrisVolume
from ultrasound.errors import DataError
from ultrasound.validate import points

from .hdf5 import dataset, h5_target
from .png import pyplot, save_png
from .vtk import pyvista, save_mesh, screenshot

__all__ = ["write_products", "write_map_hdf5", "write_surface_files", "write_vti", "write_vtp", "write_hdf5", "render_png"]


def write_products(out, result, *, h5_path=None, tank_bounds=None, truth_points=None,
                   sensors=None, title: str = "debris surface") -> dict:
    """Write a :class:`fusion.debris.DebrisMap`'s files into folder ``out``.

    ``debris_volume.vti``, ``debris_surface.vtp`` (if the surface is not empty),
    ``debris_surface.png`` (3-D render) and the ``/debris`` group of ``h5_path`` (default
    ``out/products.h5``, added to an existing file; or an open h5py file or group to write
    into). Returns ``{name: path}`` and the renderer.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = {"volume_vti": str(write_vti(result.volume, out / "debris_volume.vti"))}
    written = write_map_hdf5(out / "products.h5" if h5_path is None else h5_path, result)
    files["hdf5"] = str(written) if isinstance(written, Path) else written.file.filename
    files.update(write_surface_files(out, result, tank_bounds=tank_bounds, truth_points=truth_points,
                                     sensors=sensors, title=title))
    return files


def write_map_hdf5(target, result, *, mode: str = "a"):
    """:func:`write_hdf5` of a :class:`fusion.debris.DebrisMap` (volume, surface if not
    empty, scores) into ``target`` (a path or an open h5py group)."""
    return write_hdf5(target, result.volume, result.surface if result.surface.n_points else None,
                      scores=result.scores, mode=mode)


def write_surface_files(out, result, *, tank_bounds=None, truth_points=None, sensors=None,
                        title: str = "debris surface") -> dict:
    """``debris_surface.vtp`` and ``debris_surface.png`` of a :class:`fusion.debris.DebrisMap`
    in folder ``out`` (nothing if its surface is empty); ``{name: path}`` and the renderer."""
    out = Path(out)
    if not result.surface.n_points:
        return {}
    files = {"surface_vtp": str(write_vtp(result.surface, out / "debris_surface.vtp"))}
    files["renderer"] = render_png(out / "debris_surface.png", result.surface, tank_bounds=tank_bounds,
                                   truth=truth_points, sensors=sensors, title=title)
    files["surface_png"] = str(out / "debris_surface.png")
    return files


def write_vti(volume: DebrisVolume, path) -> Path:
    """Write the volume as VTK ImageData (``.vti``; point data mean, maximum, weight, count,
    known, filled; world frame, m), atomically (temporary file, then rename)."""
    return save_mesh(image_data(volume), path, ".vti")


def write_vtp(surface, path) -> Path:
    """Write a surface (pyvista PolyData) or an (n, 3) point cloud (m) as ``.vtp``, atomically."""
    pv = pyvista()
    if not isinstance(surface, pv.PolyData):
        surface = pv.PolyData(points("surface", surface).reshape(-1, 3))
    return save_mesh(surface, path, ".vtp")


def write_hdf5(path, volume: DebrisVolume, surface=None, *, scores: dict | None = None,
               group: str = "debris", mode: str = "a"):
    """Write the debris map into an HDF5 product file (layout in ``docs/format.md``, "Products").

    ``/<group>/volume/{mean,maximum,weight,count,known,filled}`` (x, y, z voxel order) with
    attributes ``origin_m``, ``spacing_m``, ``frame = "world"``; ``/<group>/surface/vertices``
    (n, 3) m and ``faces`` (m, 3) int; scores as JSON-like attributes of ``/<group>/scores``.
    An existing ``/<group>`` is replaced. ``path`` is a file (returned) or an open h5py file
    or group (the new group is returned). With ``mode="w"`` a file is written to a temporary
    name and renamed, so a crash leaves no half-written file.
    """
    with h5_target(path, mode) as f:
        if group in f:
            del f[group]
        g = f.create_group(group)
        g.attrs["frame"] = "world"
        vg = g.create_group("volume")
        gr = volume.grid
        vg.attrs["origin_m"] = np.asarray(gr.origin)
        vg.attrs["spacing_m"] = gr.spacing
        vg.attrs["shape"] = np.asarray(gr.shape)
        vg.attrs["axis_order"] = "x, y, z"
        for name, data, unit in (("mean", volume.mean, "envelope"), ("maximum", volume.maximum, "envelope"),
                                 ("weight", volume.weight, "1"), ("count", volume.count, "pixels"),
                                 ("known", volume.known, "bool"), ("filled", volume.filled, "bool")):
            dataset(vg, name, data, unit, compression="gzip", compression_opts=4)
        if surface is not None:
            sg = g.create_group("surface")
            pts = np.asarray(surface.points, dtype=np.float64)
            faces = (np.asarray(surface.regular_faces, dtype=np.int64) if surface.n_cells
                     else np.zeros((0, 3), np.int64))
            dataset(sg, "vertices", pts, "m")
            dataset(sg, "faces", faces, "vertex index")
        if scores:
            sc = g.create_group("scores")
            for key, val in scores.items():
                sub = sc.create_group(key)
                for k2, v2 in val.items():
                    sub.attrs[k2] = v2
                sub.attrs["threshold_units"] = "m"
    return g if f is path else Path(path)


def render_png(path, surface, *, tank_bounds=None, truth=None, sensors=None, title: str = "debris surface"):
    """A 3-D render of the debris surface in the tank, off-screen (pyvista; matplotlib fallback).

    Parameters
    ----------
    path : path-like
        PNG file.
    surface : pyvista.PolyData
        The isosurface (world frame, m).
    tank_bounds : (6,) sequence, optional
        (xmin, xmax, ymin, ymax, zmin, zmax) of the tank, m, drawn as a wire box.
    truth : (n, 3) array_like, optional
        Truth points drawn faintly.
    sensors : (m, 3) array_like, optional
        Sensor positions drawn as red dots.
    title : str

    Returns
    -------
    str
        ``"pyvista"`` or ``"matplotlib"``: which renderer produced the file (the matplotlib
        fallback says so in the title).
    """
    path = Path(path)
    if surface.n_points == 0:
        raise DataError("the surface is empty: nothing to render")
    try:
        pv = pyvista()
        pl = pv.Plotter(off_screen=True, window_size=(1400, 700), shape=(1, 2))
        pl.set_background("white")
        # left: the tank with the sensors and the debris; right: a close-up of the surface
        for col in (0, 1):
            pl.subplot(0, col)
            pl.add_mesh(surface, color="#b5651d", smooth_shading=True)
            if truth is not None:
                pl.add_points(np.asarray(truth, dtype=np.float64).reshape(-1, 3), color="grey", point_size=2,
                              opacity=0.25)
            if sensors is not None:
                pl.add_points(np.asarray(sensors, dtype=np.float64).reshape(-1, 3), color="red", point_size=8,
                              render_points_as_spheres=True)
            if col == 0 and tank_bounds is not None:
                pl.add_mesh(pv.Box(bounds=tuple(float(b) for b in tank_bounds)).outline(), color="black")
            pl.show_axes()
            pl.camera_position = "iso"
            if col == 1:
                pl.reset_camera(bounds=surface.bounds)
                pl.show_bounds(bounds=surface.bounds, color="black", xtitle="x (m)", ytitle="y (m)",
                               ztitle="z (m)", font_size=8, fmt="%.3f")
        pl.subplot(0, 0)
        pl.add_text(title, font_size=11, color="black")
        pl.subplot(0, 1)
        pl.add_text("close-up (brown: isosurface, grey: truth)", font_size=9, color="black")
        return screenshot(pl, path)
    except Exception as exc:  # noqa: BLE001 - any VTK/OpenGL failure falls back to matplotlib
        reason = type(exc).__name__
    pts = np.asarray(surface.points)
    tri = np.asarray(surface.regular_faces) if surface.n_cells else None
    fig = pyplot().figure(figsize=(8, 6))
    ax = fig.add_subplot(projection="3d")
    if tri is not None and tri.size:
        ax.plot_trisurf(pts[:, 0], pts[:, 1], pts[:, 2], triangles=tri, color="#b5651d")
    else:
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=1)
    if sensors is not None:
        s = np.asarray(sensors).reshape(-1, 3)
        ax.scatter(s[:, 0], s[:, 1], s[:, 2], color="red")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(f"{title} (matplotlib fallback: pyvista failed with {reason})")
    save_png(fig, path, dpi=100)
    return "matplotlib"
