"""The RF stream schema: what every RF writer states about its stream and every reader needs.

An RF stream's records carry sample arrays with the time axis last (``(..., n_channels,
n_samples)``). How to turn those samples into ranges and velocities (sampling rate, first
sample time, PRF, speed of sound, centre frequency, probe, channel order) is stated once
per stream, in the stream attributes (``/streams/<name>`` ``attrs_json`` of the run file,
see ``docs/format.md``), by :meth:`RFStreamInfo.to_attrs`; readers get it back with
:meth:`RFStreamInfo.from_attrs` (or :meth:`acquisition.runfile.StreamView.rf_info`).

Writers: the simulated array device (:meth:`acquisition.SimulatedArrayDevice.describe`),
the un0rick driver (:meth:`acquisition.Un0rick.describe`) and the simulated survey
(``fusion.sim.survey``). Readers: ``rhinous uvp RECORDING`` (``fusion.cli.uvp``), the survey
pipeline (``fusion.pipeline.read_recording``) and the UFF export (``acquisition.uff``).

Attribute names (schema version :data:`RF_SCHEMA_VERSION`, key ``rf_schema``): ``fs_hz``,
``t0_s``, ``prf_hz``, ``c_m_s``, ``f0_hz``, ``n_channels``, ``n_samples``,
``channel_order``, ``dtype``, ``probe``, ``stream``, ``gain_db``, ``counts_full_scale``,
``device``; ``None`` (JSON null) where the writer does not know the value (un0rick:
the transducer and the medium are not the board's).

Recordings written before the schema are read too (:meth:`RFStreamInfo.from_attrs`):
the survey's streams used the same flat names without ``rf_schema``; ``rhinous acquire``
wrote the device settings as ``settings.fs``, ``settings.t0``, ``settings.prf`` and
``settings.gain_db``; ``n_channels``, ``n_samples`` and ``dtype`` then come from the
stream's payload shape and dtype.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from ultrasound.errors import ParameterError
from ultrasound.validate import positive

from .errors import FormatError

__all__ = ["RFStreamInfo", "RF_SCHEMA_VERSION"]

#: Version of the RF stream attributes written by :meth:`RFStreamInfo.to_attrs`.
RF_SCHEMA_VERSION = 1

#: Attributes of the pre-schema ``rhinous acquire`` recordings: new name -> key in ``settings``.
_LEGACY_SETTINGS = {"fs_hz": "fs", "t0_s": "t0", "prf_hz": "prf", "gain_db": "gain_db"}


def _optional_positive(name: str, value) -> float | None:
    """:func:`ultrasound.validate.positive`, or None for a value the stream does not state."""
    return None if value is None else positive(name, value)


@dataclass(frozen=True)
class RFStreamInfo:
    """How to read the samples of one RF stream (SI units).

    One per stream, stated once in its attributes: :meth:`to_attrs` writes them and
    :meth:`from_attrs` reads them back, in this layout or a pre-schema one.

    Attributes
    ----------
    fs_hz : float
        Sampling rate, Hz.
    n_channels : int
        Receive channels per record (the second-to-last payload axis).
    n_samples : int
        Samples per channel (the last payload axis).
    dtype : str
        Payload dtype (numpy name, e.g. ``"int16"``).
    t0_s : float
        Time of the first sample after the transmit, s.
    prf_hz : float or None
        Pulse repetition frequency, Hz (None: not a pulse train, e.g. single captures).
    c_m_s : float or None
        Speed of sound the device was set up for, m/s.
    f0_hz : float or None
        Transmit centre frequency, Hz.
    channel_order : str
        Which element each channel is, in payload order (text, as the device states it).
    probe : str or None
        Probe name or path (:func:`ultrasound.array.load_probe`).
    stream : str or None
        Stream name.
    gain_db : float or None
        Receive gain, dB (None where the gain is a curve, e.g. the un0rick TGC).
    counts_full_scale : int or None
        The largest magnitude of a sample count.
    device : str
        The writer (``"sim"``, ``"un0rick"``, ``"acquisition.SimulatedArrayDevice"``, ...).

    Example
    -------
    >>> info = RFStreamInfo(fs_hz=20e6, n_channels=14, n_samples=2000, dtype="int16", c_m_s=1482.0)
    >>> a = info.to_attrs(); a["fs_hz"], a["rf_schema"]
    (20000000.0, 1)
    >>> RFStreamInfo.from_attrs(a) == info
    True
    >>> RFStreamInfo.from_attrs({"settings": {"fs": 20e6, "t0": 0.0}}, dtype="int16", shape=(14, 2000)).fs_hz
    20000000.0
    """

    fs_hz: float
    n_channels: int
    n_samples: int
    dtype: str
    t0_s: float = 0.0
    prf_hz: float | None = None
    c_m_s: float | None = None
    f0_hz: float | None = None
    channel_order: str = ""
    probe: str | None = None
    stream: str | None = None
    gain_db: float | None = None
    counts_full_scale: int | None = None
    device: str = ""

    def __post_init__(self):
        fs = _optional_positive("fs_hz", self.fs_hz)
        if fs is None:
            raise ParameterError("fs_hz = None: the sampling rate of an RF stream is required")
        object.__setattr__(self, "fs_hz", fs)
        for name in ("prf_hz", "c_m_s", "f0_hz"):
            object.__setattr__(self, name, _optional_positive(name, getattr(self, name)))
        for name in ("n_channels", "n_samples"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ParameterError(f"{name} = {v!r} must be an integer >= 1")
            object.__setattr__(self, name, int(v))
        try:
            dt = np.dtype(self.dtype)
        except TypeError:
            raise ParameterError(f"dtype = {self.dtype!r} is not a numpy dtype") from None
        if dt.kind not in "iuf":
            raise ParameterError(f"dtype = {self.dtype!r}: RF samples are integers or floats")
        object.__setattr__(self, "dtype", dt.name)
        t0 = float(self.t0_s)
        if not (math.isfinite(t0) and t0 >= 0):
            raise ParameterError(f"t0_s = {self.t0_s!r} s must be finite and >= 0")
        object.__setattr__(self, "t0_s", t0)
        if self.gain_db is not None:
            object.__setattr__(self, "gain_db", float(self.gain_db))
        if self.counts_full_scale is not None:
            object.__setattr__(self, "counts_full_scale", int(self.counts_full_scale))

    def to_attrs(self) -> dict:
        """The stream attributes (JSON-serialisable dict, with ``rf_schema``)."""
        return {**asdict(self), "rf_schema": RF_SCHEMA_VERSION}

    @classmethod
    def from_attrs(cls, attrs: dict, *, dtype=None, shape=None, stream: str | None = None,
                   source: str = "") -> "RFStreamInfo":
        """Read the schema from stream attributes (this version's, or a pre-schema recording's).

        Parameters
        ----------
        attrs : dict
            The stream attributes; keys outside the schema are ignored.
        dtype, shape : optional
            The stream's payload dtype and shape, used where ``attrs`` lacks ``dtype``,
            ``n_channels`` or ``n_samples`` (recordings written before the schema).
        stream : str, optional
            The stream name, where ``attrs`` lacks ``stream``.
        source : str
            Named in error messages (e.g. ``"run.h5: /streams/rf"``).

        Raises
        ------
        acquisition.FormatError
            A required attribute (``fs_hz``, or ``settings.fs`` in the old ``rhinous acquire``
            layout) is missing, naming it, or a value is out of range; a newer ``rf_schema``.
        """
        where = f"{source}: " if source else ""
        if not isinstance(attrs, dict):
            raise FormatError(f"{where}RF stream attributes are {type(attrs).__name__}, not a dict")
        version = attrs.get("rf_schema")
        if version is not None and version != RF_SCHEMA_VERSION:
            raise FormatError(f"{where}rf_schema = {version!r}; this reader handles version {RF_SCHEMA_VERSION}")
        settings = attrs.get("settings") if isinstance(attrs.get("settings"), dict) else {}
        vals = {}
        for f in fields(cls):
            if f.name in attrs:
                vals[f.name] = attrs[f.name]
            elif f.name in _LEGACY_SETTINGS and _LEGACY_SETTINGS[f.name] in settings:
                vals[f.name] = settings[_LEGACY_SETTINGS[f.name]]
        if "fs_hz" not in vals:
            raise FormatError(f"{where}RF stream attribute 'fs_hz' is missing (nor is there a legacy "
                              "'settings.fs'): the sampling rate is required")
        shp = None if shape is None else tuple(int(s) for s in shape)
        if shp is not None and len(shp) >= 2:
            vals.setdefault("n_channels", shp[-2])
        if shp is not None and len(shp) >= 1:
            vals.setdefault("n_samples", shp[-1])
        if dtype is not None:
            vals.setdefault("dtype", np.dtype(dtype).name)
        if stream is not None:
            vals.setdefault("stream", stream)
        missing = [k for k in ("n_channels", "n_samples", "dtype") if k not in vals]
        if missing:
            raise FormatError(f"{where}RF stream attribute{'s' if len(missing) > 1 else ''} "
                              f"{', '.join(map(repr, missing))} missing (and no payload shape / dtype given)")
        try:
            return cls(**vals)
        except (ParameterError, TypeError, ValueError) as exc:
            raise FormatError(f"{where}RF stream attributes are invalid: {exc}") from None

    def require(self, *names: str, source: str = "") -> "RFStreamInfo":
        """Return self if every named attribute is known, else raise FormatError naming the missing.

        Example
        -------
        >>> RFStreamInfo(fs_hz=20e6, n_channels=7, n_samples=100, dtype="int16").require("c_m_s")
        Traceback (most recent call last):
        ...
        acquisition.errors.FormatError: RF stream attribute 'c_m_s' is missing (None); needed here
        """
        missing = [n for n in names if getattr(self, n) is None]
        if missing:
            where = f"{source}: " if source else ""
            raise FormatError(f"{where}RF stream attribute{'s' if len(missing) > 1 else ''} "
                              f"{', '.join(map(repr, missing))} {'are' if len(missing) > 1 else 'is'} "
                              "missing (None); needed here")
        return self
