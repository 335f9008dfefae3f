"""The stated limit on one working allocation, checked before allocating.

A size that comes from the user (an ensemble length, an image grid, a dataset length declared
in a file) is turned into the bytes it would need and compared with
:data:`MAX_ALLOCATION_BYTES` before any array is made, so an absurd size is a
:class:`~ultrasound.errors.ParameterError` naming the size and the limit instead of a
``MemoryError`` (or the machine swapping) after minutes.

The limit is 16 GiB unless the environment variable ``RHINOUS_MAX_ALLOCATION_GIB`` sets
another (a positive number of GiB), read at each check.

Examples
--------
>>> check_allocation(1000 * 14 * 2000 * 4, "RF ensemble (1000 pulses x 14 x 2000 float32)")
112000000
>>> check_allocation(10**8 * 3780 * 3 * 8, "particle positions (1e8 pulses x 3780 x 3)")
Traceback (most recent call last):
...
ultrasound.errors.ParameterError: particle positions (1e8 pulses x 3780 x 3) needs 8.25 TiB, above the limit of 16 GiB on one allocation (RHINOUS_MAX_ALLOCATION_GIB)
"""

from __future__ import annotations

import math
import os

from .errors import ParameterError

__all__ = ["MAX_ALLOCATION_BYTES", "max_allocation_bytes", "check_allocation", "format_bytes"]

#: Default limit on one working allocation, bytes (16 GiB).
MAX_ALLOCATION_BYTES = 16 * 1024**3


def max_allocation_bytes() -> int:
    """The limit in force: ``RHINOUS_MAX_ALLOCATION_GIB`` (GiB) if set, else :data:`MAX_ALLOCATION_BYTES`.

    Raises
    ------
    ParameterError
        The environment variable is not a positive finite number.
    """
    env = os.environ.get("RHINOUS_MAX_ALLOCATION_GIB", "").strip()
    if not env:
        return MAX_ALLOCATION_BYTES
    try:
        gib = float(env)
    except ValueError:
        gib = math.nan
    if not (math.isfinite(gib) and gib > 0):
        raise ParameterError(f"RHINOUS_MAX_ALLOCATION_GIB = {env!r} must be a positive number of GiB")
    return int(gib * 1024**3)


def format_bytes(n: float) -> str:
    """``n`` bytes in binary units, e.g. ``format_bytes(3 * 1024**3) == '3 GiB'``."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"):
        if abs(n) < 1024 or unit == "EiB":
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} EiB"  # pragma: no cover


def check_allocation(nbytes, what: str) -> int:
    """Refuse an allocation of ``nbytes`` above the limit; returns ``nbytes`` as an int.

    Parameters
    ----------
    nbytes : int or float
        Bytes the operation would allocate (a product of user-given sizes; may exceed any
        machine's memory, or be NaN/inf when a size was).
    what : str
        What would be allocated, with the sizes that lead to it, for the message.

    Returns
    -------
    nbytes : int

    Raises
    ------
    ParameterError
        ``nbytes`` is negative, not finite, or above :func:`max_allocation_bytes`.
    """
    n = float(nbytes)
    if not math.isfinite(n) or n < 0:
        raise ParameterError(f"{what}: the size {nbytes!r} bytes must be finite and >= 0")
    limit = max_allocation_bytes()
    if n > limit:
        raise ParameterError(f"{what} needs {format_bytes(n)}, above the limit of {format_bytes(limit)} on one "
                             "allocation (RHINOUS_MAX_ALLOCATION_GIB)")
    return int(nbytes)
