"""Exception types of the acquisition package.

They all derive from :class:`ultrasound.errors.RhinousError` (so the ``rhinous`` command
line reports them cleanly) and from the matching built-in type.
"""

from __future__ import annotations

from ultrasound.errors import RhinousError

__all__ = ["AcquisitionError", "TransportError", "TransportTimeout", "DeviceUnplugged",
           "ProtocolError", "RecordingError", "FormatError", "OutputError"]


class AcquisitionError(RhinousError, RuntimeError):
    """Base class of the errors raised by devices, transports and the recorder."""


class TransportError(AcquisitionError, OSError):
    """A byte transport failed (port missing, closed, or an OS-level I/O error)."""


class TransportTimeout(TransportError, TimeoutError):
    """A blocking transport or device call did not complete within its timeout."""


class DeviceUnplugged(TransportError):
    """The device went away (USB unplug, pseudo-terminal or virtual link closed)."""


class ProtocolError(AcquisitionError, ValueError):
    """A frame on the wire is malformed, truncated or fails its checksum."""


class RecordingError(AcquisitionError):
    """The recorder cannot accept or persist a record (closed, bad stream, disk error)."""


class FormatError(AcquisitionError, ValueError):
    """A journal segment or HDF5 run file is corrupted, truncated or of another schema."""


class OutputError(AcquisitionError, OSError):
    """An output path is refused (it would write over an input, a journal, a run file or a folder
    the command did not create) or writing it failed (disk full, read-only, permission denied)."""
