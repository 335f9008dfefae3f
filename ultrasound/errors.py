"""Exception types shared by every rhinous package.

All errors raised on bad input derive from :class:`RhinousError`, so a caller can
catch the project's own failures without catching programming errors. Each
concrete type also derives from the matching built-in (``ValueError``,
``TypeError``) so that generic code keeps working.

Messages name the offending value and the allowed range or shape, e.g.::

    ParameterError: fs = 5e6 Hz must be > 2 * f0 = 8e6 Hz (Nyquist)
"""

from __future__ import annotations

__all__ = [
    "RhinousError",
    "ParameterError",
    "ShapeError",
    "DataError",
    "GeometryError",
    "GratingLobeError",
    "ConfigError",
    "BackendError",
    "MissingExtraError",
]


class RhinousError(Exception):
    """Base class of every error the project raises on purpose."""


class ParameterError(RhinousError, ValueError):
    """A scalar parameter is outside its physically or numerically allowed range."""


class ShapeError(RhinousError, ValueError):
    """An array has the wrong number of dimensions or the wrong length on an axis."""


class DataError(RhinousError, ValueError):
    """Sample data is unusable (NaN, inf, wrong dtype kind)."""


class GeometryError(RhinousError, ValueError):
    """A geometric configuration cannot work (e.g. an image point behind the array)."""


class GratingLobeError(GeometryError):
    """A delay law would put a grating lobe inside the visible region."""


class ConfigError(RhinousError, ValueError):
    """A configuration file is missing a key, has a wrong type or an out-of-range value."""


class BackendError(RhinousError, RuntimeError):
    """A compute back end is unknown or cannot run on this machine."""


class MissingExtraError(RhinousError, ImportError):
    """An optional dependency is not installed; the message names the extra that brings it,
    e.g. ``pip install 'rhinous[vision]'`` for OpenCV."""
