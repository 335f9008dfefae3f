"""The debris map against its truth: views (pose and slab of an image), truth samples of a mesh,
the insonified part of the truth, and accuracy / completeness (thesis Eqs. 5.2, 5.3)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ultrasound.errors import DataError, GeometryError, ParameterError, ShapeError
from ultrasound.validate import finite_array, in_range, points, positive

__all__ = ["View", "yaw_pose", "truth_samples", "insonified_truth", "score_surface"]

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
