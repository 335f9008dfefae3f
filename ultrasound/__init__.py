"""rhinous.ultrasound: pure computation on ultrasonic array data (no file, device or network I/O).

Modules
-------
array     linear arrays and the dual-plane sensor; probe definitions from TOML
medium    speed of sound and attenuation of water
steering  phased-array delay laws (steer, focus), grating-lobe checks
signal    band-pass, IQ demodulation, envelope, TGC, log compression (time axis last)
simulate  pulse-echo forward model: point scatterers, debris meshes, full-matrix capture
imaging   delay-and-sum imaging: TFM, SAFT, sector scans (numpy / numba / opencl back ends)
errors    the project's exception types

The shared base every package uses (public, documented): ``errors`` (the exception types),
``validate`` (input checks returning the value or raising an error that names the value and
its allowed range), ``config`` (TOML files: ``read_toml``, ``TomlChecker``, ``setting``) and
``__version__``.

Nothing here imports from acquisition, robots or fusion.
"""

from ._version import __version__
from .errors import (BackendError, ConfigError, DataError, GeometryError, GratingLobeError, MissingExtraError,
                     ParameterError, RhinousError, ShapeError)

__all__ = ["__version__", "RhinousError", "ParameterError", "ShapeError", "DataError",
           "GeometryError", "GratingLobeError", "ConfigError", "BackendError", "MissingExtraError"]
