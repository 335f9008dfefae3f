"""The debris map against its truth: views (pose and slab of an image), truth samples of a mesh,
the insonified part of the truth, and accuracy / completeness (thesis Eqs. 5.2, 5.3).

Two completeness figures, not to be confused:

* :func:`surface_coverage` (the primary one): the share of the truth's whole sensor-facing
  surface (faces whose unit normal has z > ``min_normal_z``, for a survey from above), sampled
  uniformly by area, with a reconstructed point within the threshold; with the covered area,
  the largest connected covered patch and accuracy against the whole true surface.
* :func:`score_surface` with an ``insonified`` mask (:func:`insonified_truth`): the
  "completeness of what was insonified", i.e. of the truth samples the views happened to see.
  It says how well the seen parts were imaged, never how much of the object was mapped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ultrasound.errors import DataError, GeometryError, ParameterError, ShapeError
from ultrasound.validate import finite_array, in_range, points, positive

__all__ = ["View", "yaw_pose", "truth_samples", "area_samples", "insonified_truth", "score_surface",
           "surface_coverage", "SCORE_THRESHOLDS"]

#: Distance thresholds of the debris scores, m (2, 5, 10 and 20 mm).
SCORE_THRESHOLDS = (0.002, 0.005, 0.010, 0.020)

@dataclass(frozen=True, eq=False)
class View:
    """One image's acquisition geometry, for :func:`insonified_truth`.

    Attributes
    ----------
    array : ultrasound.array.LinearArray
        The sub-array that made the image, in the sensor frame.
    rotation : (3, 3) ndarray
        Sensor-to-world rotation (world = rotation @ sensor + translation).
    translation : (3,) ndarray
        Sensor origin in the world frame, m.
    pixels : (..., 3) ndarray
        World positions of the image pixels, m.
    half_thickness : float
        Elevation half-thickness of the imaged slice, m (a 1-D array does not focus in
        elevation; use the elevation beam half-width, or the simulator's slab).
    """

    array: object
    rotation: np.ndarray
    translation: np.ndarray
    pixels: np.ndarray
    half_thickness: float

    def __post_init__(self):
        R = finite_array("rotation", self.rotation, dtype=np.float64)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise GeometryError(f"rotation must be a proper 3x3 rotation matrix, got {R.tolist()}")
        t = finite_array("translation", self.translation, dtype=np.float64).reshape(-1)
        if t.shape != (3,):
            raise ShapeError(f"translation must have shape (3,), got {np.shape(self.translation)}")
        px = points("pixels", self.pixels).reshape(-1, 3)
        if px.shape[0] == 0:
            raise DataError("pixels is empty")
        object.__setattr__(self, "rotation", R)
        object.__setattr__(self, "translation", t)
        object.__setattr__(self, "pixels", px)
        object.__setattr__(self, "half_thickness", positive("half_thickness", self.half_thickness, "m"))

    def to_sensor(self, pts) -> np.ndarray:
        """World points (..., 3) -> sensor frame."""
        return (np.asarray(pts, dtype=np.float64) - self.translation) @ self.rotation

    @property
    def element_positions(self) -> np.ndarray:
        """The sub-array's element positions in the world frame, (n, 3) m."""
        return self.array.positions @ self.rotation.T + self.translation


def yaw_pose(yaw: float, position) -> tuple[np.ndarray, np.ndarray]:
    """Sensor-to-world rotation and translation of a sensor hanging level, turned by ``yaw`` rad.

    Sensor X (range) points along world ``(cos yaw, sin yaw, 0)``, sensor Z stays world up.

    Example
    -------
    >>> R, t = yaw_pose(np.pi / 2, (0, 0, -0.3))
    >>> np.round(R @ [1, 0, 0], 6).tolist(), t.tolist()
    ([0.0, 1.0, 0.0], [0.0, 0.0, -0.3])
    """
    a = float(yaw)
    if not math.isfinite(a):
        raise ParameterError(f"yaw = {yaw!r} rad must be finite")
    c, s = math.cos(a), math.sin(a)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    t = points("position", position).reshape(-1)
    if t.shape != (3,):
        raise ShapeError(f"position must have shape (3,), got {np.shape(position)}")
    return R, t


def truth_samples(vertices, faces, *, spacing: float = 1e-3):
    """Sample a truth mesh (world frame) into points and outward normals about ``spacing`` apart.

    Uses :func:`ultrasound.simulate.mesh_scatterers` (deterministic centroid sampling).

    Returns
    -------
    points, normals : (n, 3) ndarray

    Example
    -------
    >>> from ultrasound.simulate import plane_mesh
    >>> p, n = truth_samples(*plane_mesh((0, 0, 0), (0, 0, 1), (0.01, 0.01)), spacing=2e-3)
    >>> p.shape, n[0].tolist()
    ((128, 3), [0.0, 0.0, 1.0])
    """
    from ultrasound.simulate import mesh_scatterers

    s = mesh_scatterers(vertices, faces, spacing=positive("spacing", spacing, "m"))
    return s.positions, s.normals


def insonified_truth(truth_points, truth_normals, views, *, c: float, max_incidence: float = math.radians(30.0),
                     directivity_min: float = 0.5, occlusion_bin: float = math.radians(1.0),
                     occlusion_tolerance: float = 3e-3) -> np.ndarray:
    """Which truth surface samples the survey insonifies (the reference of completeness).

    A sample counts if, for at least one view, all of these hold:

    1. in the imaged region: within ``view.half_thickness`` (elevation slice) of one of the
       view's pixels (so inside the image's lateral and range extent as well);
    2. facing the array: the angle between its outward normal and the direction to the
       sub-array centre is at most ``max_incidence`` (front-facing, not grazing);
    3. within the element directivity: the largest one-way element directivity
       (:meth:`~ultrasound.array.LinearArray.directivity`, at ``f0``) toward it is at least
       ``directivity_min`` (0.5 = -6 dB one way, -12 dB two way);
    4. not occluded: among the view's in-region samples in the same angular bin (width
       ``occlusion_bin`` rad, seen from the sub-array centre in its imaging plane), its range is
       within ``occlusion_tolerance`` m of the nearest one (the first surface along the beam).

    Parameters
    ----------
    truth_points, truth_normals : (n, 3) array_like
        Truth surface samples and outward unit normals, world frame (:func:`truth_samples`).
    views : sequence of View
    c : float
        Speed of sound, m/s.

    Returns
    -------
    ndarray of bool, (n,)

    Example
    -------
    >>> from ultrasound.array import load_probe
    >>> a = load_probe("rhinous-dual-4mhz").upper
    >>> R, t = yaw_pose(0.0, (0, 0, 0))
    >>> px = a.plane_grid(np.linspace(-0.01, 0.01, 41), np.linspace(0.03, 0.05, 41))
    >>> v = View(a, R, t, px, 1.5e-3)
    >>> pts = np.array([[0.04, 0.0, 0.0085], [0.04, 0.0, 0.02], [0.04, 0.0, 0.0085]])
    >>> nrm = np.array([[-1.0, 0, 0], [-1.0, 0, 0], [1.0, 0, 0]])
    >>> insonified_truth(pts, nrm, [v], c=1480.0).tolist()
    [True, False, False]
    """
    from scipy.spatial import cKDTree

    p = points("truth_points", truth_points)
    nrm = points("truth_normals", truth_normals)
    if p.ndim != 2 or nrm.shape != p.shape:
        raise ShapeError(f"truth_points and truth_normals must both be (n, 3), got {p.shape}, {nrm.shape}")
    cc = positive("c", c, "m/s")
    max_inc = in_range("max_incidence", max_incidence, 0.0, math.pi / 2, "rad")
    dmin = in_range("directivity_min", directivity_min, 0.0, 1.0)
    obin = in_range("occlusion_bin", occlusion_bin, 1e-6, math.pi / 4, "rad")
    otol = positive("occlusion_tolerance", occlusion_tolerance, "m")
    views = list(views)
    if not views:
        raise DataError("no views: nothing is insonified")
    out = np.zeros(p.shape[0], dtype=bool)
    cos_max = math.cos(max_inc)
    for k, v in enumerate(views):
        if not isinstance(v, View):
            raise ParameterError(f"views[{k}] must be a View, got {type(v).__name__}")
        d, _ = cKDTree(v.pixels).query(p, k=1, distance_upper_bound=v.half_thickness)
        region = np.isfinite(d)
        if not np.any(region):
            continue
        idx = np.flatnonzero(region)
        ps = v.to_sensor(p[idx])
        arr = v.array
        centre = arr.positions.mean(axis=0)
        los = centre - ps
        rng = np.linalg.norm(los, axis=1)
        ns = nrm[idx] @ v.rotation
        facing = np.einsum("ij,ij->i", ns, los) >= cos_max * rng
        direc = arr.directivity(ps, cc).max(axis=0) >= dmin
        ang = np.arctan2((ps - centre) @ np.asarray(arr.axis), (ps - centre) @ np.asarray(arr.normal))
        b = np.floor(ang / obin).astype(np.int64)
        b -= b.min()
        nearest = np.full(int(b.max()) + 1, np.inf)
        np.minimum.at(nearest, b, rng)
        visible = rng <= nearest[b] + otol
        out[idx[facing & direc & visible]] = True
    return out


def score_surface(reconstruction, truth_points, insonified=None, *, thresholds=(0.02, 0.005)) -> dict:
    """Accuracy and completeness of a reconstructed surface (thesis Eqs. 5.2, 5.3).

    Accuracy is the share of reconstructed points within the threshold of the whole truth
    surface; completeness the share of the insonified truth samples (``insonified`` mask, default
    all) within the threshold of the reconstruction. Uses
    :func:`robots.vision.metrics.accuracy_completeness`.

    Returns
    -------
    dict
        ``{"20mm": {"accuracy", "completeness", "n_rec", "n_truth", "threshold"}, "5mm": ...}``
        keyed by the threshold in mm.

    Example
    -------
    >>> t = np.array([[0.0, 0, 0], [0.0, 0.1, 0]])
    >>> s = score_surface([[0.0, 0, 0.001]], t, thresholds=(0.005,))
    >>> s["5mm"]["accuracy"], s["5mm"]["completeness"]
    (1.0, 0.5)
    """
    from robots.vision.metrics import accuracy_completeness

    tru = points("truth_points", truth_points)
    if tru.ndim != 2:
        raise ShapeError(f"truth_points must be (n, 3), got {tru.shape}")
    ins = np.ones(tru.shape[0], dtype=bool) if insonified is None else np.asarray(insonified)
    if ins.shape != (tru.shape[0],) or ins.dtype != bool:
        raise ShapeError(f"insonified must be a bool mask of shape ({tru.shape[0]},), got {ins.shape} {ins.dtype}")
    if not np.any(ins):
        raise DataError("no insonified truth sample: completeness is undefined")
    out = {}
    for th in thresholds:
        a = accuracy_completeness(reconstruction, tru, th)
        cmp = accuracy_completeness(reconstruction, tru[ins], th)
        out[f"{th * 1e3:g}mm"] = {"accuracy": a.accuracy, "completeness": cmp.completeness,
                                  "n_rec": a.n_rec, "n_truth": cmp.n_truth, "threshold": float(th)}
    return out


def _mesh(vertices, faces):
    v = points("vertices", vertices)
    if v.ndim != 2 or v.shape[0] < 3:
        raise ShapeError(f"vertices must be (n >= 3, 3) m, got shape {v.shape}")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0 or f.dtype.kind not in "iu":
        raise ShapeError(f"faces must be a non-empty (m, 3) integer array, got shape {f.shape} {f.dtype}")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise DataError(f"faces index vertices {int(f.min())}..{int(f.max())}, outside 0..{v.shape[0] - 1}")
    return v, f.astype(np.int64)


def area_samples(vertices, faces, *, density: float = 1e6, min_normal_z: float | None = None,
                 seed: int = 0):
    """Points sampled uniformly by area on a triangle mesh (all faces, or those facing up).

    The number of samples is ``round(area * density)`` (at least one); each picks a face with
    probability proportional to its area and a uniform point on it (seeded
    :func:`numpy.random.default_rng`, so the same mesh always gives the same samples).

    Parameters
    ----------
    vertices : (n, 3) array_like
        Mesh vertices, m.
    faces : (m, 3) array_like of int
        Triangles (vertex indices); outward normals by the right-hand rule.
    density : float
        Samples per m^2 (1e6: one per mm^2, mean spacing 1 mm).
    min_normal_z : float, optional
        Keep only faces whose unit normal has z > ``min_normal_z`` (in [-1, 1)); default all.
    seed : int
        Seed of the sampler.

    Returns
    -------
    points, normals : (k, 3) ndarray
        Samples (m) and the unit normals of their faces.
    area : float
        Area of the sampled faces, m^2.

    Example
    -------
    >>> from ultrasound.simulate import plane_mesh
    >>> p, n, a = area_samples(*plane_mesh((0, 0, 0), (0, 0, 1), (0.01, 0.02)), density=1e6)
    >>> p.shape, round(a, 9), n[0].tolist()
    ((200, 3), 0.0002, [0.0, 0.0, 1.0])
    """
    v, f = _mesh(vertices, faces)
    dens = positive("density", density, "1/m^2")
    tri = v[f]
    cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    dbl = np.linalg.norm(cr, axis=1)
    keep = dbl > 0.0
    if min_normal_z is not None:
        zmin = in_range("min_normal_z", min_normal_z, -1.0, 1.0, hi_open=True)
        keep &= cr[:, 2] > zmin * dbl
    if not np.any(keep):
        raise DataError(f"no face of positive area{'' if min_normal_z is None else f' with normal z > {min_normal_z:g}'}"
                        " to sample")
    tri, cr, dbl = tri[keep], cr[keep], dbl[keep]
    area = 0.5 * float(dbl.sum())
    n = max(1, int(round(area * dens)))
    rng = np.random.default_rng(int(seed))
    k = rng.choice(tri.shape[0], size=n, p=dbl / dbl.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    pts = ((1 - r1)[:, None] * tri[k, 0] + (r1 * (1 - r2))[:, None] * tri[k, 1]
           + (r1 * r2)[:, None] * tri[k, 2])
    return pts, cr[k] / dbl[k, None], area


def surface_coverage(reconstruction, vertices, faces, *, thresholds=SCORE_THRESHOLDS, min_normal_z: float = 0.3,
                     density: float = 1e6, accuracy_density: float = 4e6, covered_threshold: float = 5e-3,
                     link: float = 2.0, seed: int = 0) -> dict:
    """Completeness of the whole sensor-facing truth surface, accuracy against the whole surface.

    * ``completeness_mm[t]``: share of the sensor-facing truth surface (faces with unit normal
      z > ``min_normal_z``: seen from above), sampled uniformly by area at ``density``
      (:func:`area_samples`), that has a reconstructed point within ``t``; it equals the covered
      share of that area to sampling accuracy (binomial, about ``sqrt(p (1 - p) / n)``).
    * ``accuracy_mm[t]``: share of the reconstructed points within ``t`` of the whole true
      surface (every face), sampled at ``accuracy_density``; the distance to the nearest sample
      exceeds the distance to the surface by at most about one sample spacing
      (``accuracy_density ** -0.5``, 0.5 mm at 4e6 / m^2).
    * ``covered_area_m2``: the sensor-facing area within ``covered_threshold`` of the
      reconstruction (``completeness`` there times ``top_area_m2``).
    * ``largest_component_share``: the largest connected patch of that covered area as a share of
      ``top_area_m2``; covered samples are connected when closer than ``link`` sample spacings
      (``link / sqrt(density)`` m), components by :func:`scipy.sparse.csgraph.connected_components`.

    Parameters
    ----------
    reconstruction : (n, 3) array_like
        Reconstructed surface points (e.g. the isosurface vertices), world frame, m.
    vertices, faces
        The truth mesh, world frame (vertices in m, faces (m, 3) vertex indices).
    thresholds : sequence of float
        Distance thresholds, m (keys of the result in mm, ``"2"``, ``"5"``, ...).
    min_normal_z : float
        Sensor-facing faces have unit normal z above this (0.3: within about 73 deg of up).
    density, accuracy_density : float
        Samples per m^2 of the sensor-facing surface and of the whole surface.
    covered_threshold : float
        Distance that counts a surface sample as covered for the area and components, m.
    link : float
        Connection radius of the components, in mean sample spacings (``1 / sqrt(density)``).
        The samples are random, so 2 (about 12 neighbours on average): at 1.5 (7 neighbours)
        covered samples come off as fragments along the patch edges (a half-covered 20 x 20 mm
        plate: 3 components, largest 0.72 of 0.755 covered; at 2: one, 0.755). A corner sample
        can still come off alone (about 1 in 1600 on a fully covered 40 x 40 mm plate).
    seed : int
        Seed of :func:`area_samples`.

    Returns
    -------
    dict
        ``completeness_mm``, ``accuracy_mm`` (dicts keyed by the threshold in mm as a string),
        ``covered_area_m2``, ``top_area_m2``, ``largest_component_share``, ``n_components``,
        ``covered_threshold_m``, ``n_top_samples``, ``n_rec``, ``min_normal_z``.

    Example
    -------
    >>> from ultrasound.simulate import plane_mesh
    >>> v, f = plane_mesh((0, 0, 0), (0, 0, 1), (0.02, 0.02))
    >>> rec = np.stack(np.meshgrid(np.arange(-10, 0.5, 0.5) * 1e-3, np.arange(-10, 10.5, 0.5) * 1e-3,
    ...                            [0.0], indexing="ij"), -1).reshape(-1, 3)   # the half x < 0
    >>> s = surface_coverage(rec, v, f)
    >>> round(s["completeness_mm"]["2"], 1), round(s["completeness_mm"]["5"], 1), s["accuracy_mm"]["2"]
    (0.6, 0.8, 1.0)
    >>> s["n_components"], s["largest_component_share"] == s["completeness_mm"]["5"]
    (1, True)
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    rec = points("reconstruction", reconstruction)
    if rec.ndim != 2 or rec.shape[0] == 0:
        raise DataError(f"reconstruction must be a non-empty (n, 3) point cloud in m, got shape {rec.shape}")
    ths = [positive("threshold", t, "m") for t in thresholds]
    if not ths:
        raise ParameterError("thresholds is empty: give at least one distance, m")
    cth = positive("covered_threshold", covered_threshold, "m")
    lk = positive("link", link, "sample spacings")
    dens = positive("density", density, "1/m^2")
    top, _, top_area = area_samples(vertices, faces, density=dens, min_normal_z=min_normal_z, seed=seed)
    allp, _, _ = area_samples(vertices, faces, density=accuracy_density, seed=seed + 1)
    d_top, _ = cKDTree(rec).query(top, k=1)
    d_rec, _ = cKDTree(allp).query(rec, k=1)
    key = [f"{t * 1e3:g}" for t in ths]
    covered = d_top <= cth
    n_top = top.shape[0]
    largest, n_comp = 0, 0
    if np.any(covered):
        cp = top[covered]
        pairs = cKDTree(cp).query_pairs(lk / math.sqrt(dens), output_type="ndarray")
        g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(cp.shape[0],) * 2)
        n_comp, lab = connected_components(g, directed=False)
        largest = int(np.bincount(lab).max())
    return {"completeness_mm": {k: float(np.mean(d_top <= t)) for k, t in zip(key, ths)},
            "accuracy_mm": {k: float(np.mean(d_rec <= t)) for k, t in zip(key, ths)},
            "covered_area_m2": float(covered.mean()) * top_area, "top_area_m2": top_area,
            "largest_component_share": largest / n_top, "n_components": int(n_comp),
            "covered_threshold_m": cth, "n_top_samples": int(n_top), "n_rec": int(rec.shape[0]),
            "min_normal_z": float(min_normal_z)}
