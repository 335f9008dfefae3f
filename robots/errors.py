"""Exception types of the robots package.

All derive from :class:`ultrasound.errors.RhinousError` (so the ``rhinous`` command line
reports them cleanly) and from the matching built-in type. Wire-level failures use
:class:`acquisition.errors.ProtocolError` and :class:`acquisition.errors.TransportTimeout`.
"""

from __future__ import annotations

from ultrasound.errors import ParameterError, RhinousError

__all__ = ["RobotError", "DriveError", "DriveFault", "DriveStateError", "SdoAbort",
           "LimitError", "SlipError", "NoSafePassError"]


class RobotError(RhinousError, RuntimeError):
    """Base class of the errors raised by drives, mechanisms and planners."""


class DriveError(RobotError):
    """A motor controller refused or failed a request."""


class DriveFault(DriveError):
    """The controller is in (or went to) the CiA 402 *fault* state; ``error_code`` holds its code."""

    def __init__(self, message: str, error_code: int = 0):
        super().__init__(message)
        self.error_code = int(error_code)


class DriveStateError(DriveError):
    """The controller is not in the CiA 402 state or mode an operation needs."""


class SdoAbort(DriveError):
    """The controller answered an object access with an abort code (``abort_code``, CiA 301)."""

    def __init__(self, message: str, abort_code: int):
        super().__init__(message)
        self.abort_code = int(abort_code)


class LimitError(ParameterError):
    """A commanded position, depth, speed or joint angle lies outside its configured limit."""


class SlipError(RobotError):
    """Drum-derived and roller-derived cable lengths disagree beyond the slip threshold."""


class NoSafePassError(RobotError):
    """No sensor yaw angle passes the grating lattice with the required clearance."""
