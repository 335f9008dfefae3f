"""Reconstruction and localisation metrics (thesis Eqs. 5.2, 5.3 and Section 3.4).

* Accuracy ``Acc = N_acc / N_rec``: share of reconstructed points within ``threshold`` of
  the ground-truth cloud; completeness ``Com = N_com / N_truth``: share of truth points
  within ``threshold`` of the reconstruction (Schops et al. 2017; 20 mm in the thesis).
  Nearest neighbours come from :class:`scipy.spatial.cKDTree`.
* Localisation error rate: end-point error along each axis scaled to mm per 1500 mm of
  travel (the thesis's requirement is 100 mm / 1500 mm).
* A small PLY reader/writer for point clouds (ASCII and binary, x/y/z properties).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ultrasound.errors import ConfigError, DataError, ParameterError, ShapeError
from ultrasound.validate import finite_array, positive

__all__ = ["ReconstructionScore", "accuracy_completeness", "error_rate_per_1500", "read_ply", "write_ply"]


@dataclass
class ReconstructionScore:
    """Acc, Com and the counts behind them at ``threshold`` m."""

    accuracy: float
    completeness: float
    n_acc: int
    n_rec: int
    n_com: int
    n_truth: int
    threshold: float

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def _cloud(name, pts):
    a = finite_array(name, pts, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ShapeError(f"{name} must be an (n, 3) point cloud in m, got shape {a.shape}")
    if a.shape[0] == 0:
        raise DataError(f"{name} is empty: Acc and Com need at least one point in each cloud")
    return a


def accuracy_completeness(reconstruction, truth, threshold: float = 0.02, *,
                          max_scale_ratio: float = 100.0) -> ReconstructionScore:
    """Accuracy (Eq. 5.2) and completeness (Eq. 5.3) of a reconstructed cloud.

    Parameters
    ----------
    reconstruction, truth : array_like (n, 3)
        Point clouds in m, in the same frame.
    threshold : float
        Distance threshold, m (thesis: 0.020).
    max_scale_ratio : float
        If the clouds' extents differ by more than this factor they are taken to be in
        different units (e.g. mm against m) and rejected.

    Returns
    -------
    ReconstructionScore

    Raises
    ------
    DataError
        Empty clouds, NaN, or extents that differ by more than ``max_scale_ratio``.

    Example
    -------
    >>> s = accuracy_completeness([[0, 0, 0], [1, 0, 0]], [[0, 0, 0.01], [0, 2, 0], [0, 3, 0]])
    >>> s.accuracy, round(s.completeness, 4)
    (0.5, 0.3333)
    """
    rec = _cloud("reconstruction", reconstruction)
    tru = _cloud("truth", truth)
    threshold = positive("threshold", threshold, "m")
    ext_r = float(np.linalg.norm(np.ptp(rec, axis=0)))
    ext_t = float(np.linalg.norm(np.ptp(tru, axis=0)))
    if ext_r > 0 and ext_t > 0:
        ratio = max(ext_r, ext_t) / min(ext_r, ext_t)
        if ratio > max_scale_ratio:
            raise DataError(f"the clouds' extents differ by a factor {ratio:.0f} (reconstruction {ext_r:.4g}, "
                            f"truth {ext_t:.4g}); are they in different units (mm vs m)? both must be in m")
    d_rec, _ = cKDTree(tru).query(rec, k=1)
    d_tru, _ = cKDTree(rec).query(tru, k=1)
    n_acc = int(np.count_nonzero(d_rec <= threshold))
    n_com = int(np.count_nonzero(d_tru <= threshold))
    return ReconstructionScore(n_acc / rec.shape[0], n_com / tru.shape[0], n_acc, rec.shape[0], n_com,
                               tru.shape[0], threshold)


def error_rate_per_1500(estimated, truth, *, path_length: float | None = None) -> np.ndarray:
    """End-point error per axis expressed in mm per 1500 mm of travel.

    Parameters
    ----------
    estimated, truth : array_like (..., d)
        Estimated and true end-point displacement (m) per axis.
    path_length : float, optional
        Distance travelled, m (default: norm of the true displacement).

    Returns
    -------
    ndarray (d,)
        ``|estimated - truth| * 1.5 / path_length`` in mm.

    Example
    -------
    >>> error_rate_per_1500([3.0, 0.02], [3.0, 0.0])
    array([ 0., 10.])
    """
    e = finite_array("estimated", estimated, dtype=float)
    t = finite_array("truth", truth, dtype=float)
    if e.shape != t.shape:
        raise ShapeError(f"estimated {e.shape} and truth {t.shape} must have the same shape")
    length = float(np.linalg.norm(t)) if path_length is None else positive("path_length", path_length, "m")
    if length <= 0:
        raise ParameterError("the true displacement is zero; give path_length > 0 m")
    return np.abs(e - t) * (1.5 / length) * 1e3


_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
              "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2",
              "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8"}


def read_ply(path) -> np.ndarray:
    """Vertex positions ``(n, 3)`` of a PLY file (ASCII or binary; x, y, z properties).

    Raises
    ------
    ConfigError
        Missing file or a malformed header.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"point cloud {p} does not exist") from None
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise ConfigError(f"{p} is not a PLY file (no 'ply' magic or 'end_header')")
    header = raw[:end].decode("ascii", "replace").splitlines()
    body = raw[end + len(b"end_header"):]
    body = body[1:] if body.startswith(b"\n") else body[2:] if body.startswith(b"\r\n") else body
    fmt, n_vertex, props, in_vertex = None, None, [], False
    for line in header:
        w = line.split()
        if not w:
            continue
        if w[0] == "format":
            fmt = w[1]
        elif w[0] == "element":
            in_vertex = w[1] == "vertex"
            if in_vertex:
                n_vertex = int(w[2])
            elif n_vertex is None:
                raise ConfigError(f"{p}: element {w[1]} before vertex is not supported")
        elif w[0] == "property" and in_vertex:
            if w[1] == "list":
                raise ConfigError(f"{p}: list properties on vertices are not supported")
            if w[1] not in _PLY_TYPES:
                raise ConfigError(f"{p}: unknown property type {w[1]!r}")
            props.append((w[2], _PLY_TYPES[w[1]]))
    names = [n for n, _ in props]
    if n_vertex is None or not {"x", "y", "z"} <= set(names):
        raise ConfigError(f"{p}: needs a vertex element with x, y, z properties, got {names}")
    if fmt == "ascii":
        rows = body.decode("ascii", "replace").split("\n")[:n_vertex]
        try:
            data = np.array([[float(v) for v in r.split()[:len(props)]] for r in rows], dtype=float)
        except ValueError as exc:
            raise ConfigError(f"{p}: bad vertex line ({exc})") from None
        if data.shape != (n_vertex, len(props)):
            raise ConfigError(f"{p}: expected {n_vertex} vertices of {len(props)} values, got {data.shape}")
        cols = [names.index(c) for c in "xyz"]
        return data[:, cols]
    if fmt not in ("binary_little_endian", "binary_big_endian"):
        raise ConfigError(f"{p}: unknown PLY format {fmt!r}")
    order = "<" if fmt == "binary_little_endian" else ">"
    dt = np.dtype([(n, order + t) for n, t in props])
    if len(body) < dt.itemsize * n_vertex:
        raise ConfigError(f"{p}: file holds {len(body)} bytes of vertex data, {dt.itemsize * n_vertex} expected")
    v = np.frombuffer(body, dtype=dt, count=n_vertex)
    return np.stack([v["x"], v["y"], v["z"]], axis=1).astype(float)


def write_ply(path, points, *, binary: bool = True) -> None:
    """Write an ``(n, 3)`` cloud (m) as PLY (binary little-endian float64 by default)."""
    pts = _cloud("points", points)
    head = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
            f"element vertex {pts.shape[0]}", "property double x", "property double y", "property double z",
            "end_header"]
    with open(path, "wb") as fh:
        fh.write(("\n".join(head) + "\n").encode("ascii"))
        if binary:
            fh.write(pts.astype("<f8").tobytes())
        else:
            fh.write("".join(f"{float(x)!r} {float(y)!r} {float(z)!r}\n" for x, y, z in pts).encode("ascii"))
