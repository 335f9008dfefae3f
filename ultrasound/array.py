"""Array geometry: linear arrays and the dual-plane sensor, loaded from TOML probe files.

Conventions (thesis Fig. 2.11): the sensor frame has X as the range direction out of
the sensor face, the *upper* sub-array's elements lie along Y (it images the X-Y
plane), the *lower* sub-array's elements lie along Z (it images the X-Z plane).
Positions are ``(n, 3)`` arrays in metres.

Probe files ship in ``ultrasound/probes/``; :func:`load_probe` takes a shipped name
(``"rhinous-dual-4mhz"``) or a path to your own file.

Examples
--------
>>> from ultrasound.array import LinearArray, load_probe
>>> a = LinearArray(n_elements=64, pitch=0.3e-3, f0=5e6)
>>> a.positions.shape
(64, 3)
>>> sensor = load_probe("rhinous-dual-4mhz")
>>> sensor.upper.n_elements, sensor.lower.n_elements
(7, 7)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from .validate import in_range, positive
from .config import TomlChecker, read_toml, shipped_names
from .errors import ConfigError, GeometryError, ParameterError
from .limits import check_allocation

__all__ = ["LinearArray", "DualPlaneArray", "receive_subarrays", "load_probe", "load_recorded_probe", "available_probes"]


def _unit(name: str, v) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise GeometryError(f"{name} must be 3 finite numbers, got {v!r}")
    n = float(np.linalg.norm(a))
    if n < 1e-12:
        raise GeometryError(f"{name} = {v!r} has zero length; give a direction")
    return a / n


@dataclass(frozen=True, eq=False)
class LinearArray:
    """A linear array of identical rectangular elements.

    Parameters
    ----------
    n_elements : int
        Number of elements, 1 to 1024.
    pitch : float
        Centre-to-centre element spacing in m.
    f0 : float
        Centre frequency in Hz.
    element_width : float, optional
        Element width along the array axis in m (default 0.9 * pitch). Sets the
        element directivity.
    bandwidth : float, optional
        Fractional -6 dB bandwidth of the two-way pulse (0 < bw <= 2), default 0.6.
    origin : (3,) array_like, optional
        Position of the array centre in the sensor frame, m.
    axis : (3,) array_like, optional
        Direction along which the elements are laid out (default ``(0, 1, 0)``, the
        sensor-frame Y axis, as for the upper sub-array).
    normal : (3,) array_like, optional
        Direction of the beam axis out of the face (default ``(1, 0, 0)``, the
        sensor-frame range axis). Must be perpendicular to ``axis``.
    name : str, optional
        A label.

    Attributes
    ----------
    positions : (n, 3) ndarray
        Element centres in m.
    normals : (n, 3) ndarray
        Element normals (unit vectors).
    """

    n_elements: int
    pitch: float
    f0: float
    element_width: float | None = None
    bandwidth: float = 0.6
    origin: tuple = (0.0, 0.0, 0.0)
    axis: tuple = (0.0, 1.0, 0.0)
    normal: tuple = (1.0, 0.0, 0.0)
    name: str = "linear"
    positions: np.ndarray = field(init=False, repr=False)
    normals: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        n = self.n_elements
        if isinstance(n, bool) or int(n) != n or not 1 <= int(n) <= 1024:
            raise ParameterError(f"n_elements = {n!r} must be an integer in [1, 1024]")
        object.__setattr__(self, "n_elements", int(n))
        positive("pitch", self.pitch, "m")
        in_range("pitch", self.pitch, 0.0, 0.1, "m", lo_open=True)
        in_range("f0", self.f0, 1e4, 1e9, "Hz")
        width = 0.9 * float(self.pitch) if self.element_width is None else self.element_width
        in_range("element_width", width, 0.0, float(self.pitch) if n > 1 else 0.1, "m", lo_open=True)
        object.__setattr__(self, "element_width", float(width))
        in_range("bandwidth", self.bandwidth, 0.0, 2.0, lo_open=True)
        origin = np.asarray(self.origin, dtype=np.float64).reshape(-1)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise GeometryError(f"origin must be 3 finite numbers in m, got {self.origin!r}")
        ax = _unit("axis", self.axis)
        nv = _unit("normal", self.normal)
        if abs(float(ax @ nv)) > 1e-6:
            raise GeometryError(f"normal {self.normal!r} must be perpendicular to axis {self.axis!r}")
        object.__setattr__(self, "origin", tuple(origin))
        object.__setattr__(self, "axis", tuple(ax))
        object.__setattr__(self, "normal", tuple(nv))
        k = np.arange(self.n_elements) - (self.n_elements - 1) / 2.0
        pos = origin[None, :] + k[:, None] * float(self.pitch) * ax[None, :]
        pos.setflags(write=False)
        nrm = np.repeat(nv[None, :], self.n_elements, axis=0)
        nrm.setflags(write=False)
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "normals", nrm)

    # -- derived quantities -------------------------------------------------
    @property
    def aperture(self) -> float:
        """Effective aperture ``n_elements * pitch`` in m (the D in lambda*z/D)."""
        return self.n_elements * float(self.pitch)

    @property
    def elevation(self) -> np.ndarray:
        """Unit vector normal to the imaging plane (``axis x normal``)."""
        return np.cross(np.asarray(self.axis), np.asarray(self.normal))

    def wavelength(self, c: float) -> float:
        """Wavelength at the centre frequency in m for sound speed ``c`` (m/s)."""
        return positive("c", c, "m/s") / self.f0

    def plane_grid(self, lateral, depth) -> np.ndarray:
        """Points of a rectangular grid in the array's imaging plane.

        Parameters
        ----------
        lateral : 1-D array_like
            Coordinates along the array axis, m, relative to the array centre.
        depth : 1-D array_like
            Coordinates along the beam axis (range), m, from the array face.

        Returns
        -------
        grid : (n_depth, n_lateral, 3) ndarray
            Points in the sensor frame, m.

        Raises
        ------
        ParameterError
            The grid would need more than the allocation limit
            (:func:`ultrasound.limits.check_allocation`).

        Examples
        --------
        >>> a = LinearArray(7, 2.5e-3, 4e6)
        >>> a.plane_grid([0.0, 1e-3], [0.02, 0.03, 0.04]).shape
        (3, 2, 3)
        """
        lat = np.asarray(lateral, dtype=np.float64).reshape(-1)
        dep = np.asarray(depth, dtype=np.float64).reshape(-1)
        check_allocation(2 * dep.size * lat.size * 3 * 8,
                         f"plane grid ({dep.size} depths x {lat.size} lateral positions x 3 float64)")
        o = np.asarray(self.origin)
        return (o[None, None, :]
                + dep[:, None, None] * np.asarray(self.normal)[None, None, :]
                + lat[None, :, None] * np.asarray(self.axis)[None, None, :])

    def to_plane(self, points) -> np.ndarray:
        """Lateral and depth coordinates (m) of sensor-frame ``points`` in this array's plane.

        Returns an ``(..., 2)`` array of (lateral, depth).
        """
        p = np.asarray(points, dtype=np.float64) - np.asarray(self.origin)
        return np.stack([p @ np.asarray(self.axis), p @ np.asarray(self.normal)], axis=-1)

    def directivity(self, points, c: float, frequency: float | None = None) -> np.ndarray:
        """Far-field amplitude directivity of each element toward ``points``.

        Baffled-strip model in the imaging plane, ``sinc(w sin(theta) / lambda) * cos(theta)``
        (Selfridge, Kino & Khuri-Yakub 1980, soft-baffle obliquity factor), with theta the
        angle from the element normal, measured in the plane spanned by ``axis`` and
        ``normal``. Points behind the face get 0.

        Returns an ``(n_elements, ...)`` array (dimensionless, 1 on axis).
        """
        p = np.asarray(points, dtype=np.float64)
        f = self.f0 if frequency is None else frequency
        lam = positive("c", c, "m/s") / positive("frequency", f, "Hz")
        d = p[None, ...] - self.positions.reshape((self.n_elements,) + (1,) * (p.ndim - 1) + (3,))
        r = np.linalg.norm(d, axis=-1)
        r = np.where(r == 0, 1e-30, r)
        cos_t = (d @ np.asarray(self.normal)) / r
        sin_t = (d @ np.asarray(self.axis)) / r
        out = np.sinc(self.element_width * sin_t / lam) * np.clip(cos_t, 0.0, None)
        return out

    def to_dict(self) -> dict:
        """Plain-data description (for TOML/HDF5 metadata)."""
        return {"name": self.name, "n_elements": self.n_elements, "pitch": float(self.pitch),
                "element_width": float(self.element_width), "f0": float(self.f0),
                "bandwidth": float(self.bandwidth), "origin": list(self.origin),
                "axis": list(self.axis), "normal": list(self.normal)}

    def __repr__(self) -> str:  # compact, geometry in mm
        return (f"LinearArray({self.name!r}, n={self.n_elements}, pitch={self.pitch * 1e3:g} mm, "
                f"width={self.element_width * 1e3:g} mm, f0={self.f0 / 1e6:g} MHz)")


@dataclass(frozen=True, eq=False)
class DualPlaneArray:
    """The 2D phased-array sensor: two 7-element linear sub-arrays on one face.

    ``upper`` lies along Y and images the X-Y plane; ``lower`` lies along Z and images
    the X-Z plane. Receive channels are numbered upper 0..n-1, then lower n..2n-1.

    Parameters
    ----------
    upper, lower : LinearArray
        The two sub-arrays, in the sensor frame.
    housing : (3,) tuple of float
        Outer size of the housing along X, Y, Z in m (thesis: 30 x 22 x 34 mm).
    name : str
        A label.
    """

    upper: LinearArray
    lower: LinearArray
    housing: tuple = (0.030, 0.022, 0.034)
    name: str = "dual-plane"

    def __post_init__(self):
        for label, sub in (("upper", self.upper), ("lower", self.lower)):
            if not isinstance(sub, LinearArray):
                raise GeometryError(f"{label} must be a LinearArray, got {type(sub).__name__}")
        h = np.asarray(self.housing, dtype=np.float64).reshape(-1)
        if h.shape != (3,) or np.any(h <= 0):
            raise GeometryError(f"housing must be 3 positive sizes in m, got {self.housing!r}")
        half = h / 2.0
        for label, sub in (("upper", self.upper), ("lower", self.lower)):
            pos = sub.positions
            ext = np.abs(pos[:, 1:]) + 0.5 * sub.element_width * np.abs(np.asarray(sub.axis)[1:])
            if np.any(ext > half[1:] + 1e-9):
                raise GeometryError(f"{label} sub-array extends beyond the housing face "
                                    f"(+-{half[1] * 1e3:g} mm in Y, +-{half[2] * 1e3:g} mm in Z)")

    @property
    def subarrays(self) -> dict:
        """``{"upper": LinearArray, "lower": LinearArray}``."""
        return {"upper": self.upper, "lower": self.lower}

    def subarray(self, which: str) -> LinearArray:
        """The sub-array named ``"upper"`` (X-Y plane) or ``"lower"`` (X-Z plane)."""
        try:
            return self.subarrays[which]
        except KeyError:
            raise ParameterError(f"sub-array {which!r} unknown; choose 'upper' or 'lower'") from None

    @property
    def positions(self) -> np.ndarray:
        """All element centres, upper then lower, ``(n_upper + n_lower, 3)`` in m."""
        return np.concatenate([self.upper.positions, self.lower.positions])

    @property
    def n_channels(self) -> int:
        """Total number of receive channels."""
        return self.upper.n_elements + self.lower.n_elements

    def __repr__(self) -> str:
        return f"DualPlaneArray({self.name!r}, upper={self.upper!r}, lower={self.lower!r})"


def _same_array(a: LinearArray, b: LinearArray) -> bool:
    """The same sub-array: the same object, or the same geometry and pulse (the label aside)."""
    if a is b:
        return True
    da, db = a.to_dict(), b.to_dict()
    da.pop("name")
    db.pop("name")
    return da == db


def receive_subarrays(array: LinearArray, receivers=None) -> tuple[tuple, int]:
    """The receiving sub-arrays of a transmit on ``array``, in receive-channel order.

    Parameters
    ----------
    array : LinearArray
        The transmitting sub-array.
    receivers : LinearArray or DualPlaneArray, optional
        What receives: ``None`` or ``array`` itself (its own elements, the monostatic
        line), or a :class:`DualPlaneArray` one of whose sub-arrays is ``array`` (all its
        elements receive, channels numbered as the acquisition device does: upper
        ``0..n_upper-1``, then lower).

    Returns
    -------
    subarrays : tuple of LinearArray
        The receiving sub-arrays in channel order (``(array,)`` by default).
    offset : int
        Receive channel of the transmitting sub-array's first element.

    Raises
    ------
    ParameterError
        If ``receivers`` is of another type, if ``array`` is not one of its sub-arrays, or
        if the receiving sub-arrays differ in ``f0`` or ``bandwidth`` (Hz, fraction).

    Examples
    --------
    >>> sensor = load_probe("rhinous-dual-4mhz")
    >>> subs, offset = receive_subarrays(sensor.lower, sensor)
    >>> [s.name for s in subs], offset
    (['rhinous-dual-4mhz/upper', 'rhinous-dual-4mhz/lower'], 7)
    """
    if not isinstance(array, LinearArray):
        raise ParameterError(f"the transmitting array must be a LinearArray (one sub-array), "
                             f"got {type(array).__name__}")
    if receivers is None:
        return (array,), 0
    if isinstance(receivers, LinearArray):
        if not _same_array(array, receivers):
            raise ParameterError(f"receivers = {receivers!r} is not the transmitting array {array!r}; a "
                                 f"LinearArray receiver must be the transmitting array itself (give a "
                                 f"DualPlaneArray to receive on both sub-arrays)")
        return (array,), 0
    if not isinstance(receivers, DualPlaneArray):
        raise ParameterError(f"receivers must be None, a LinearArray or a DualPlaneArray, "
                             f"got {type(receivers).__name__}")
    subs = (receivers.upper, receivers.lower)
    if array is subs[0] or (array is not subs[1] and _same_array(array, subs[0])):
        offset = 0
    elif array is subs[1] or _same_array(array, subs[1]):
        offset = subs[0].n_elements
    else:
        raise ParameterError(f"the transmitting array {array!r} is not a sub-array of receivers {receivers!r} "
                             f"(upper or lower); transmit on one of its sub-arrays")
    for sub in subs:
        if float(sub.f0) != float(array.f0) or float(sub.bandwidth) != float(array.bandwidth):
            raise ParameterError(f"receiving sub-array {sub.name!r} has f0 = {sub.f0:g} Hz, bandwidth "
                                 f"{sub.bandwidth:g}; it must equal the transmitting array's f0 = "
                                 f"{array.f0:g} Hz, bandwidth {array.bandwidth:g}")
    return subs, offset


# -- probe files ---------------------------------------------------------------------
_LINEAR_KEYS = {
    "n_elements": (int, 1, 1024, "", None),
    "pitch": (float, 1e-6, 0.1, "m", None),
    "element_width": (float, 1e-6, 0.1, "m", False),
    "f0": (float, 1e4, 1e9, "Hz", None),
    "bandwidth": (float, 0.01, 2.0, "", False),
}


def _linear_from_table(tab: dict, ck: TomlChecker, label: str, name: str) -> LinearArray:
    ck.known(tab, label, set(_LINEAR_KEYS) | {"name", "origin", "axis", "normal"})
    kw = {"name": str(tab.get("name", name))}
    for key, (typ, lo, hi, unit, default) in _LINEAR_KEYS.items():
        v = ck.number(tab, label, key, typ, lo, hi, default, unit)
        if v is not False:
            kw[key] = v
    for key in ("origin", "axis", "normal"):
        if key in tab:
            kw[key] = tuple(ck.vec3(tab, label, key, 1.0))
    try:
        return LinearArray(**kw)
    except (ParameterError, GeometryError) as exc:
        raise ConfigError(f"{ck.where}: [{label}]: {exc}") from None


def _probe_dir():
    return resources.files("ultrasound") / "probes"


def available_probes() -> list[str]:
    """Names of the probe definitions shipped in ``ultrasound/probes/``."""
    return shipped_names(_probe_dir())


def load_probe(name_or_path) -> LinearArray | DualPlaneArray:
    """Load a probe definition from a shipped name or a TOML file path.

    A file has a ``[probe]`` table with ``kind = "linear"`` (and an ``[array]`` table)
    or ``kind = "dual-plane"`` (with ``[upper]``, ``[lower]`` and optional ``[housing]``
    tables). Keys: ``n_elements``, ``pitch`` (m), ``element_width`` (m), ``f0`` (Hz),
    ``bandwidth`` (fraction), ``origin``/``axis``/``normal`` (3 numbers).

    Raises
    ------
    ConfigError
        Naming the file, the key and the allowed range.
    """
    doc, where = read_toml(name_or_path, _probe_dir(), what="probe",
                           label=f"ultrasound/probes/{name_or_path}.toml")
    ck = TomlChecker(where)
    head = ck.table(doc, "probe")
    ck.known(head, "probe", {"name", "kind", "description"})
    kind = ck.string(head, "probe", "kind", ("linear", "dual-plane"))
    name = ck.string(head, "probe", "name", default=Path(where).stem)
    if kind == "linear":
        ck.known(doc, "", {"probe", "array"})
        return _linear_from_table(ck.table(doc, "array"), ck, "array", name)
    ck.known(doc, "", {"probe", "upper", "lower", "housing"})
    subs = {label: _linear_from_table(ck.table(doc, label), ck, label, f"{name}/{label}")
            for label in ("upper", "lower")}
    housing = doc.get("housing", {})
    ck.known(housing, "housing", {"size_x", "size_y", "size_z"})
    size = tuple(ck.number(housing, "housing", k, float, 1e-3, 1.0, d, "m")
                 for k, d in (("size_x", 0.030), ("size_y", 0.022), ("size_z", 0.034)))
    try:
        return DualPlaneArray(subs["upper"], subs["lower"], housing=size, name=name)
    except GeometryError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def load_recorded_probe(name, probe=None) -> LinearArray | DualPlaneArray:
    """The probe a recording names, resolved only among the shipped probes.

    A name stored in a recording (an HDF5 attribute, a stream's JSON) is data, not a path: it is
    never opened as a local file (a crafted run file could otherwise make a command read any
    file). An explicit ``probe`` (a ``--probe`` option: a TOML path or a shipped name) overrides it.

    Parameters
    ----------
    name : str
        The probe name from the recording (a stem of ``ultrasound/probes/*.toml``).
    probe : str or path-like, optional
        The user's explicit probe (:func:`load_probe`), used instead of ``name``.

    Raises
    ------
    ConfigError
        ``name`` is not a shipped probe name (naming it and the shipped ones).
    """
    if probe is not None:
        return load_probe(probe)
    shipped = available_probes()
    if not isinstance(name, str) or name not in shipped:
        raise ConfigError(f"the recording names probe {str(name)[:200]!r}, which is not a shipped probe "
                          f"({', '.join(shipped)}); give the probe file with --probe")
    return load_probe(name)
