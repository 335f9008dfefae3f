"""A simulated view of a world-frame mesh (tests, demo): FMC of the surface, TFM envelope."""

from __future__ import annotations

import numpy as np

from ultrasound.errors import GeometryError
from ultrasound.validate import finite_array, points, positive

from .score import View

__all__ = ["crop_faces", "simulate_view"]

def crop_faces(vertices, faces, keep):
    """Faces (and only the vertices they use, renumbered) whose centroid satisfies
    ``keep(centroids)``; ``keep`` maps (m, 3) centroids to an (m,) bool mask."""
    cent = vertices[faces].mean(axis=1)
    f = faces[keep(cent)]
    if f.size == 0:
        return vertices[:0], f
    used, inverse = np.unique(f, return_inverse=True)
    return vertices[used], inverse.reshape(f.shape)


def simulate_view(array, vertices, faces, rotation, translation, *, c: float, lateral, depth,
                  slab: float = 1.5e-3, snr_db: float | None = 30.0, seed: int = 0, backend: str = "numba",
                  fs: float | None = None, coherence: bool = False):
    """Simulate and image one view of a world-frame mesh: FMC (Kirchhoff surface), TFM envelope.

    The mesh is taken to the sensor frame, cropped to the sub-array's elevation slab of
    +-``slab`` m (a 1-D array has no elevation focus: the slab stands for the elevation beam,
    as in :func:`fusion.cli.image.debris_scene`), sampled at lambda/2 with back-face culling
    toward the elements, simulated with :func:`ultrasound.simulate.full_matrix` and imaged with
    :func:`ultrasound.imaging.tfm` on ``array.plane_grid(lateral, depth)`` (envelope; with
    ``coherence=True`` weighted by the coherence factor, which suppresses the grating-lobe
    ghosts of the sparse 7-element sub-arrays).

    Returns
    -------
    envelope : (n_depth, n_lateral) ndarray
    pixels : (n_depth, n_lateral, 3) ndarray
        World positions of the pixels, m.
    view : View
    """
    from ultrasound.imaging import tfm
    from ultrasound.simulate import ReceiveWindow, SurfaceScatterers, full_matrix, mesh_scatterers

    R = finite_array("rotation", rotation, dtype=np.float64)
    t = finite_array("translation", translation, dtype=np.float64).reshape(-1)
    lat = finite_array("lateral", lateral, dtype=np.float64)
    dep = finite_array("depth", depth, dtype=np.float64)
    h = positive("slab", slab, "m")
    cc = positive("c", c, "m/s")
    fs = max(40e6, 8.0 * array.f0) if fs is None else positive("fs", fs, "Hz")
    grid = array.plane_grid(lat, dep)
    pixels = grid @ R.T + t
    view = View(array, R, t, pixels, h)
    v_s = view.to_sensor(points("vertices", vertices))
    origin, axis, normal = (np.asarray(x, dtype=np.float64) for x in (array.origin, array.axis, array.normal))
    elev = np.cross(normal, axis)
    half = 0.5 * (lat.max() - lat.min()) + 1e-3
    mid = 0.5 * (lat.max() + lat.min())

    def in_slab(q, m=0.0):
        return (np.abs((q - origin) @ elev) < h + m) & (np.abs((q - origin) @ axis - mid) < half + m)

    fc = np.asarray(faces, dtype=np.int64)
    vc, fc = crop_faces(v_s, fc, lambda q: in_slab(q, 5e-3))
    lam = array.wavelength(cc)
    r_max = float(np.max(np.linalg.norm(grid - origin, axis=-1))) + 2e-3
    n_samples = int(np.ceil((2.0 * r_max / cc + 4e-6) * fs))
    surface = None
    if fc.shape[0]:
        try:
            s = mesh_scatterers(vc, fc, spacing=lam / 2, visible_from=array.positions)
        except GeometryError:
            s = None
        if s is not None:
            keep = in_slab(s.positions)
            if np.any(keep):
                surface = SurfaceScatterers(s.positions[keep], s.normals[keep], s.areas[keep], s.reflection,
                                            s.roughness, s.diffuse)
    if surface is None:
        # nothing in view: noise only (a far point of zero amplitude keeps the simulator's path)
        fmc = full_matrix(array, (origin + 10.0 * normal)[None, :], [0.0], window=ReceiveWindow(cc, fs, n_samples))
        if snr_db is not None:
            rng = np.random.default_rng(seed)
            fmc = fmc + rng.normal(0.0, 1e-6, fmc.shape).astype(fmc.dtype)
    else:
        fmc = full_matrix(array, surface, window=ReceiveWindow(cc, fs, n_samples), snr_db=snr_db, rng=seed)
    env = tfm(fmc, array, grid, c=cc, fs=fs, envelope=True, backend=backend, coherence=bool(coherence))
    return np.asarray(env, dtype=np.float64), pixels, view
