"""The record: the unit of data every device yields and the recorder persists.

A record carries the stream name, a sequence number, the host monotonic timestamp in
ns, the device timestamp in s when the device has one (``None`` otherwise), the
payload as a numpy array and a small JSON-serialisable metadata dict.
"""

from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass, field

import numpy as np

from ultrasound.errors import ParameterError, ShapeError

from .errors import RecordingError

__all__ = ["Record", "check_stream_name", "STREAM_NAME_RE", "now_ns"]

#: Allowed stream names: 1-64 characters, letters, digits, ``_`` and ``-``, not starting with ``-``.
STREAM_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_-]{0,63}$")

#: Payload dtypes a record may carry (no objects, no strings, no structured arrays).
_ALLOWED_KINDS = "biufc"


def now_ns() -> int:
    """Host monotonic clock in ns (:func:`time.monotonic_ns`)."""
    return time.monotonic_ns()


def check_stream_name(name: str) -> str:
    """Return ``name`` if it is a valid stream name, else raise :class:`ParameterError`."""
    if not isinstance(name, str) or not STREAM_NAME_RE.match(name):
        raise ParameterError(f"stream name {name!r} is invalid: use 1-64 characters from "
                             "[A-Za-z0-9_-], not starting with '-'")
    return name


@dataclass(frozen=True)
class Record:
    """One timestamped measurement of one stream.

    Parameters
    ----------
    stream : str
        Stream name (see :data:`STREAM_NAME_RE`), e.g. ``"rf"`` or ``"lidar"``.
    seq : int
        Sequence number within the stream, >= 0, increasing.
    t_host_ns : int
        Host monotonic time of the measurement in ns (:func:`time.monotonic_ns`).
    t_device : float or None
        Device timestamp in s when the device has a clock, else ``None``.
    payload : numpy.ndarray
        The data (numeric dtype; any shape, fixed within a stream).
    metadata : dict
        JSON-serialisable extra information (settings in force, flags).

    Example
    -------
    >>> import numpy as np
    >>> r = Record("enc", 0, 123, None, np.array([42], np.int64))
    >>> r.payload.tolist()
    [42]
    """

    stream: str
    seq: int
    t_host_ns: int
    t_device: float | None
    payload: np.ndarray
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        check_stream_name(self.stream)
        if int(self.seq) != self.seq or self.seq < 0 or self.seq >= 2**63:
            raise ParameterError(f"seq = {self.seq!r} must be an integer in [0, 2**63)")
        if int(self.t_host_ns) != self.t_host_ns or abs(self.t_host_ns) >= 2**63:
            raise ParameterError(f"t_host_ns = {self.t_host_ns!r} must be an int64 in ns")
        if self.t_device is not None:
            td = float(self.t_device)
            if td != td or td in (float("inf"), float("-inf")):
                raise ParameterError(f"t_device = {self.t_device!r} s must be finite or None")
        p = self.payload
        if not isinstance(p, np.ndarray):
            p = np.asarray(p)
            object.__setattr__(self, "payload", p)
        if p.dtype.kind not in _ALLOWED_KINDS:
            raise ShapeError(f"payload of stream {self.stream!r} has dtype {p.dtype}; "
                             "only numeric (bool, int, uint, float, complex) payloads are recorded")
        if not isinstance(self.metadata, dict):
            raise ParameterError(f"metadata must be a dict, got {type(self.metadata).__name__}")

    def metadata_json(self) -> str:
        """The metadata as compact JSON (raises :class:`RecordingError` if not serialisable)."""
        try:
            return json.dumps(self.metadata, separators=(",", ":"), allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise RecordingError(f"metadata of record {self.stream}#{self.seq} is not "
                                 f"JSON-serialisable: {exc}") from None
