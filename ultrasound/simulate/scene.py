"""Scene geometry for the simulator: triangle meshes sampled into surface scatterers.

* :func:`plane_mesh` a flat rectangle (two triangles), e.g. a flat reflector or a floor.
* :func:`debris_slug` a rugged closed mesh about 100 mm x 40 mm, like the slug the
  thesis used as mock fuel debris (Appendix A), deterministic for a seed.
* :func:`mesh_scatterers` samples any triangle mesh at about ``spacing`` into a
  :class:`SurfaceScatterers` record (positions, outward normals, facet areas, and the
  reflection parameters) that :func:`~ultrasound.simulate.full_matrix` and
  :func:`~ultrasound.simulate.transmit` accept in place of point scatterers.

Meshes are ``(vertices (n_v, 3) m, faces (n_f, 3) int)``; a face's normal is
``(v1 - v0) x (v2 - v0)`` normalised, i.e. counter-clockwise winding seen from the side
the normal points to (outward for the closed meshes made here).

Reflection coefficient (normal incidence, pressure): ``R = (Z2 - Z1) / (Z2 + Z1)`` with
``Z1`` the water impedance (1.48 MRayl at 20 degC: 998 kg/m^3 x 1482 m/s) and ``Z2`` the
debris impedance. Typical values: concrete 8-10 MRayl, steel 45 MRayl, solidified corium
(UO2/ZrO2 melt with porosity) about 20-30 MRayl; the default is 20 MRayl (R = 0.86).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..validate import finite_array, in_range, points, positive
from ..errors import GeometryError, ParameterError, ShapeError

__all__ = ["SurfaceScatterers", "mesh_scatterers", "plane_mesh", "debris_slug",
           "reflection_coefficient", "Z_WATER", "Z_DEBRIS_DEFAULT"]

#: Characteristic impedance of water at 20 degC, Rayl (kg m^-2 s^-1).
Z_WATER = 1.48e6
#: Default debris impedance, Rayl (solidified corium / dense concrete range 8-30 MRayl).
Z_DEBRIS_DEFAULT = 20e6


def reflection_coefficient(z_debris: float = Z_DEBRIS_DEFAULT, z_water: float = Z_WATER) -> float:
    """Normal-incidence pressure reflection coefficient ``(Z2 - Z1) / (Z2 + Z1)``.

    Examples
    --------
    >>> round(reflection_coefficient(20e6), 3)
    0.862
    """
    z2 = in_range("z_debris", z_debris, 1.0, 1e9, "Rayl")
    z1 = in_range("z_water", z_water, 1.0, 1e9, "Rayl")
    return (z2 - z1) / (z2 + z1)


@dataclass(frozen=True, eq=False)
class SurfaceScatterers:
    """A sampled reflecting surface.

    Attributes
    ----------
    positions : (n, 3) ndarray
        Sample points in the sensor frame, m.
    normals : (n, 3) ndarray
        Outward unit normals.
    areas : (n,) ndarray
        Area each sample stands for, m^2.
    reflection : float
        Pressure reflection coefficient R (-1 to 1).
    roughness : float
        Width sigma_r (rad) of the Gaussian specular lobe; ``inf`` for a smooth surface.
    diffuse : float
        Fraction (0 to 1) of the diffuse ``cos(psi)`` floor in the lobe.
    """

    positions: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    reflection: float = 0.862
    roughness: float = 0.3
    diffuse: float = 0.05

    def __post_init__(self):
        pos = points("positions", self.positions)
        nrm = points("normals", self.normals)
        area = finite_array("areas", self.areas, dtype=np.float64)
        if pos.ndim != 2 or nrm.shape != pos.shape or area.shape != pos.shape[:1]:
            raise ShapeError(f"positions (n, 3), normals (n, 3) and areas (n,) must agree, got "
                             f"{pos.shape}, {nrm.shape}, {area.shape}")
        if np.any(area < 0):
            raise ParameterError(f"areas must be >= 0 m^2, got min {float(area.min()):g}")
        norm = np.linalg.norm(nrm, axis=-1)
        if np.any(np.abs(norm - 1.0) > 1e-6):
            raise GeometryError("normals must be unit vectors; got lengths from "
                                f"{float(norm.min()):g} to {float(norm.max()):g}")
        object.__setattr__(self, "positions", np.ascontiguousarray(pos))
        object.__setattr__(self, "normals", np.ascontiguousarray(nrm))
        object.__setattr__(self, "areas", np.ascontiguousarray(area))
        object.__setattr__(self, "reflection", in_range("reflection", self.reflection, -1.0, 1.0))
        r = float(self.roughness)
        if not (r == math.inf or (math.isfinite(r) and r > 0)):
            raise ParameterError(f"roughness = {self.roughness!r} rad must be > 0 (or inf for smooth)")
        object.__setattr__(self, "roughness", r)
        object.__setattr__(self, "diffuse", in_range("diffuse", self.diffuse, 0.0, 1.0))

    def __len__(self) -> int:
        return self.positions.shape[0]

    @property
    def total_area(self) -> float:
        """Sum of the sample areas, m^2."""
        return float(self.areas.sum())


def _mesh(vertices, faces):
    v = points("vertices", vertices)
    if v.ndim != 2:
        raise ShapeError(f"vertices must have shape (n_v, 3), got {v.shape}")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or f.dtype.kind not in "iu":
        raise ShapeError(f"faces must be an integer array of shape (n_f, 3), got {f.shape} {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
        raise ShapeError(f"faces index vertices 0..{v.shape[0] - 1}, got indices "
                         f"{int(f.min())}..{int(f.max())}")
    return v, f.astype(np.int64)


def mesh_scatterers(vertices, faces, *, spacing, z_debris=Z_DEBRIS_DEFAULT, reflection=None,
                    roughness=0.3, diffuse=0.05, z_water=Z_WATER, visible_from=None,
                    height_jitter=0.0, seed=0, max_samples=20_000_000) -> SurfaceScatterers:
    """Sample a triangle mesh into surface scatterers at about ``spacing``.

    Each face is split into ``m**2`` congruent sub-triangles, ``m = ceil(longest edge /
    spacing)``, and one sample is placed at each sub-triangle's centroid with its area
    (so the areas sum exactly to the mesh area). Deterministic.

    Spacing: ``spacing`` is the sub-triangle edge (about 2.3 samples per spacing**2). The
    coherent (Kirchhoff) sum over this lattice is alias-free at every angle for
    ``spacing <= c / (sqrt(3) f_max)`` with ``f_max ~ f0 (1 + bw)`` the top of the pulse
    band (0.36 lambda at bw = 0.6); use ``lambda / 4``, or ``lambda / 2`` where only
    near-normal facets matter (a 12 mm plate's normal echo changes by < 0.1 % from lambda/4
    to lambda/2, its 40 deg tilted echo by 8 %). Cost grows as area / spacing**2: the
    100 x 40 x 30 mm slug is 7e6 samples at lambda/2 for 8 MHz even with ``visible_from``.

    Parameters
    ----------
    vertices : (n_v, 3) array_like
        Vertex positions, m, sensor frame.
    faces : (n_f, 3) int array_like
        Vertex indices, counter-clockwise seen from outside (normal side).
    spacing : float
        Target sample spacing, m (> 0).
    z_debris : float
        Debris impedance, Rayl (default 20 MRayl); sets ``R`` unless ``reflection`` given.
    reflection : float, optional
        Pressure reflection coefficient, overrides ``z_debris``.
    roughness : float
        Specular lobe width, rad (default 0.3 rad = 17 deg); ``inf`` = smooth (pure Kirchhoff).
    diffuse : float
        Diffuse (cos) floor fraction, 0 to 1 (default 0.05).
    z_water : float
        Water impedance, Rayl (default 1.48 MRayl).
    visible_from : (m, 3) array_like, optional
        Element positions (m): faces whose front side faces none of them are dropped
        (back-face culling; it is not an occlusion test).
    height_jitter : float
        RMS displacement (m) of each sample along its normal, Gaussian, default 0: a random
        phase screen for roughness finer than the mesh. By the Kirchhoff (Ament) result the
        coherent normal-incidence echo drops by ``exp(-2 k^2 h^2)`` (k = 2 pi / lambda) and
        the lost energy returns as incoherent speckle at all angles.
    seed : int
        Seed of the jitter (the sampling itself is deterministic).
    max_samples : int
        Refuse (ParameterError) to make more samples than this (default 2e7, about 1.1 GB).

    Returns
    -------
    SurfaceScatterers

    Examples
    --------
    >>> v, f = plane_mesh((0.03, 0, 0), (-1, 0, 0), (0.01, 0.01))
    >>> s = mesh_scatterers(v, f, spacing=1e-3)
    >>> round(s.total_area * 1e4, 6), len(s)
    (1.0, 450)
    """
    v, f = _mesh(vertices, faces)
    h = positive("spacing", spacing, "m")
    jit = in_range("height_jitter", height_jitter, 0.0, 1.0, "m")
    R = reflection_coefficient(z_debris, z_water) if reflection is None else reflection
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(p1 - p0, p2 - p0)
    dbl_area = np.linalg.norm(cross, axis=-1)
    keep = dbl_area > 1e-18
    p0, p1, p2, cross, dbl_area = p0[keep], p1[keep], p2[keep], cross[keep], dbl_area[keep]
    normal = cross / dbl_area[:, None]
    if visible_from is not None:
        eye = points("visible_from", visible_from).reshape(-1, 3)
        centroid = (p0 + p1 + p2) / 3.0
        facing = np.einsum("fk,fek->fe", normal, eye[None, :, :] - centroid[:, None, :]) > 0.0
        keep = facing.any(axis=1)
        p0, p1, p2, normal, dbl_area = p0[keep], p1[keep], p2[keep], normal[keep], dbl_area[keep]
    edge = np.max(np.stack([np.linalg.norm(p1 - p0, axis=-1), np.linalg.norm(p2 - p1, axis=-1),
                            np.linalg.norm(p0 - p2, axis=-1)]), axis=0)
    m_face = np.maximum(1, np.ceil(edge / h - 1e-9)).astype(np.int64)
    total = int((m_face**2).sum())
    if total > int(max_samples):
        raise ParameterError(f"spacing = {h:g} m gives {total} samples, more than max_samples = "
                             f"{int(max_samples)}; use a coarser spacing, cull with visible_from, "
                             f"or raise max_samples")
    pos_out, nrm_out, area_out = [], [], []
    for m in np.unique(m_face):
        sel = m_face == m
        # barycentric (u, w) of sub-triangle centroids: up (a+1/3, b+1/3), down (a+2/3, b+2/3)
        a, b = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
        a, b = a.ravel(), b.ravel()
        up = a + b <= m - 1
        dn = a + b <= m - 2
        uu = np.concatenate([a[up] + 1.0 / 3.0, a[dn] + 2.0 / 3.0]) / m
        ww = np.concatenate([b[up] + 1.0 / 3.0, b[dn] + 2.0 / 3.0]) / m
        q0, q1, q2 = p0[sel], p1[sel], p2[sel]
        pts = (q0[:, None, :] + uu[None, :, None] * (q1 - q0)[:, None, :]
               + ww[None, :, None] * (q2 - q0)[:, None, :])
        pos_out.append(pts.reshape(-1, 3))
        nrm_out.append(np.repeat(normal[sel], uu.size, axis=0))
        area_out.append(np.repeat(0.5 * dbl_area[sel] / (m * m), uu.size))
    if not pos_out:
        raise GeometryError("the mesh has no face with non-zero area (facing visible_from, if given)")
    pos, nrm = np.concatenate(pos_out), np.concatenate(nrm_out)
    if jit > 0.0:
        pos = pos + np.random.default_rng(seed).normal(0.0, jit, pos.shape[0])[:, None] * nrm
    return SurfaceScatterers(pos, nrm, np.concatenate(area_out),
                             reflection=R, roughness=roughness, diffuse=diffuse)


def _frame(normal, up):
    n = np.asarray(normal, dtype=np.float64).reshape(-1)
    if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) < 1e-12:
        raise GeometryError(f"normal must be a non-zero 3-vector, got {normal!r}")
    n = n / np.linalg.norm(n)
    if up is None:
        up = (0.0, 0.0, 1.0) if abs(n[2]) < 0.9 else (0.0, 1.0, 0.0)
    u = np.asarray(up, dtype=np.float64).reshape(-1)
    if u.shape != (3,) or not np.all(np.isfinite(u)):
        raise GeometryError(f"up must be a 3-vector, got {up!r}")
    u = u - (u @ n) * n
    if np.linalg.norm(u) < 1e-9:
        raise GeometryError(f"up {up!r} must not be parallel to normal {normal!r}")
    u = u / np.linalg.norm(u)
    return n, np.cross(u, n), u  # normal, first in-plane axis (s), second (u): s x u = n


def plane_mesh(center, normal, size, *, up=None):
    """A flat rectangle as two triangles whose normal is ``normal``.

    Parameters
    ----------
    center : (3,) array_like
        Centre of the rectangle, m.
    normal : (3,) array_like
        Direction of the reflecting side (e.g. ``(-1, 0, 0)`` to face a sensor at the origin
        looking along +X).
    size : (2,) array_like
        Side lengths (m) along the two in-plane axes: ``cross(up, normal)`` and ``up``.
    up : (3,) array_like, optional
        Second in-plane direction (projected onto the plane); default sensor Z (or Y if the
        normal is close to Z).

    Returns
    -------
    vertices : (4, 3) ndarray, faces : (2, 3) ndarray of int

    Examples
    --------
    >>> v, f = plane_mesh((0.05, 0, 0), (-1, 0, 0), (0.02, 0.02))
    >>> v.shape, f.shape
    ((4, 3), (2, 3))
    """
    c = points("center", center).reshape(-1)
    if c.shape != (3,):
        raise ShapeError(f"center must have shape (3,), got {np.shape(center)}")
    sz = finite_array("size", size, dtype=np.float64).reshape(-1)
    if sz.shape != (2,) or np.any(sz <= 0):
        raise ParameterError(f"size must be 2 positive lengths in m, got {size!r}")
    n, s, u = _frame(normal, up)
    hs, hu = 0.5 * sz[0] * s, 0.5 * sz[1] * u
    v = np.stack([c - hs - hu, c + hs - hu, c + hs + hu, c - hs + hu])
    faces = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64)
    return v, faces


def debris_slug(size=(0.10, 0.04, 0.03), *, position=(0.08, 0.0, 0.0), roughness=2e-3,
                correlation=8e-3, n_lon=96, n_lat=48, seed=0):
    """A rugged closed mesh resembling the thesis's mock fuel debris (slug, about 100 x 40 mm).

    An ellipsoid with semi-axes ``size / 2`` whose surface is displaced along its radius by
    a smooth random relief: a sum of random-phase 3-D cosine waves of wavelengths near
    ``correlation``, scaled to an RMS height of ``roughness``. Deterministic for a seed.

    Parameters
    ----------
    size : (3,) array_like
        Overall extents along sensor X, Y, Z, m (default 100 x 40 x 30 mm with the long side
        along X; rotate the vertices for other orientations).
    position : (3,) array_like
        Centre of the slug, m.
    roughness : float
        RMS height of the relief, m (default 2 mm; 0 gives a smooth ellipsoid).
    correlation : float
        Typical wavelength of the relief, m (default 8 mm).
    n_lon, n_lat : int
        Longitude and latitude divisions (>= 8, >= 4).
    seed : int
        Random seed of the relief.

    Returns
    -------
    vertices : (n_v, 3) ndarray, faces : (n_f, 3) ndarray of int
        A closed, outward-wound triangle mesh.

    Examples
    --------
    >>> v, f = debris_slug(seed=1)
    >>> v.shape[1], f.shape[1]
    (3, 3)
    """
    sz = finite_array("size", size, dtype=np.float64).reshape(-1)
    if sz.shape != (3,) or np.any(sz <= 0) or np.any(sz > 10.0):
        raise ParameterError(f"size must be 3 lengths in (0, 10] m, got {size!r}")
    pos = points("position", position).reshape(-1)
    if pos.shape != (3,):
        raise ShapeError(f"position must have shape (3,), got {np.shape(position)}")
    rough = in_range("roughness", roughness, 0.0, 0.25 * float(sz.min()), "m")
    corr = positive("correlation", correlation, "m")
    for name, val, lo in (("n_lon", n_lon, 8), ("n_lat", n_lat, 4)):
        if isinstance(val, bool) or int(val) != val or not lo <= int(val) <= 4096:
            raise ParameterError(f"{name} = {val!r} must be an integer in [{lo}, 4096]")
    n_lon, n_lat = int(n_lon), int(n_lat)
    rng = np.random.default_rng(seed)
    half = 0.5 * sz
    lat = np.linspace(0.0, math.pi, n_lat + 1)[1:-1]           # interior rings
    lon = np.linspace(0.0, 2.0 * math.pi, n_lon, endpoint=False)
    th, ph = np.meshgrid(lat, lon, indexing="ij")
    dirs = np.stack([np.cos(th), np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph)], axis=-1).reshape(-1, 3)
    dirs = np.concatenate([[[1.0, 0.0, 0.0]], dirs, [[-1.0, 0.0, 0.0]]])  # poles along X
    base = dirs * half[None, :]
    if rough > 0:
        n_waves = 48
        k = rng.standard_normal((n_waves, 3))
        k *= (2.0 * math.pi / corr) * rng.uniform(0.7, 1.3, n_waves)[:, None] / np.linalg.norm(k, axis=1)[:, None]
        phase = rng.uniform(0.0, 2.0 * math.pi, n_waves)
        h = np.cos(base @ k.T + phase[None, :]).sum(axis=1)
        h *= rough / max(float(np.sqrt(np.mean(h**2))), 1e-30)
        # displace along the ellipsoid normal
        nrm = base / (half[None, :] ** 2)
        nrm /= np.linalg.norm(nrm, axis=1)[:, None]
        base = base + h[:, None] * nrm
    verts = base + pos[None, :]
    faces = []
    ring = lambda r, j: 1 + r * n_lon + (j % n_lon)  # noqa: E731
    n_ring = n_lat - 1
    last = verts.shape[0] - 1
    for j in range(n_lon):
        faces.append((0, ring(0, j), ring(0, j + 1)))
    for r in range(n_ring - 1):
        for j in range(n_lon):
            a, b, c2, d = ring(r, j), ring(r, j + 1), ring(r + 1, j), ring(r + 1, j + 1)
            faces.append((a, c2, d))
            faces.append((a, d, b))
    for j in range(n_lon):
        faces.append((last, ring(n_ring - 1, j + 1), ring(n_ring - 1, j)))
    faces = np.asarray(faces, dtype=np.int64)
    # orient outward: flip if the signed volume is negative
    p0, p1, p2 = verts[faces[:, 0]] - pos, verts[faces[:, 1]] - pos, verts[faces[:, 2]] - pos
    if np.einsum("ij,ij->i", p0, np.cross(p1, p2)).sum() < 0:
        faces = faces[:, [0, 2, 1]]
    return verts, faces
