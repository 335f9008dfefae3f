"""Checks that an output path given on the command line can be used at all.

:func:`usable_out` is called by each command before it does any work, so a path that cannot
work (a file where a folder is meant, a path inside a file, a missing parent folder of an
output file, a folder that cannot be written) is one line naming the path instead of a
traceback after minutes of processing. Whether an existing output may be replaced is a
separate rule, kept with the writers.
"""

from __future__ import annotations

import os
from pathlib import Path

from ultrasound.errors import ParameterError

__all__ = ["usable_out"]

_KINDS = ("dir", "file")


def usable_out(path, kind: str = "dir", *, option: str = "--out") -> Path:
    """Refuse an output path that cannot be used; returns it as a :class:`~pathlib.Path`.

    Parameters
    ----------
    path : str or path-like
        The output the user gave.
    kind : {"dir", "file"}
        ``"dir"``: a folder the command writes into; it may exist (as a folder) or not, and
        missing parent folders are created by the command, so the nearest existing ancestor
        must be a writable folder. ``"file"``: a file the command writes; its parent folder
        must exist and be writable, and the path must not be a folder.
    option : str
        The option's name, for the message.

    Returns
    -------
    path : Path

    Raises
    ------
    ParameterError
        Naming the path and why it is unusable: it is a file (``kind="dir"``) or a folder
        (``kind="file"``), one of its parents is a file, the parent folder of a file is
        missing, or the folder that would hold it is not writable.

    Examples
    --------
    >>> import tempfile
    >>> d = Path(tempfile.mkdtemp())
    >>> (d / "f").write_text("x")
    1
    >>> usable_out(d / "new" / "run") == d / "new" / "run"
    True
    >>> usable_out(d / "f" / "run")
    Traceback (most recent call last):
    ...
    ultrasound.errors.ParameterError: --out ... is inside ..., which is a file, not a folder
    """
    if kind not in _KINDS:
        raise ParameterError(f"usable_out kind = {kind!r}; choose one of {', '.join(_KINDS)}")
    p = Path(path)
    if str(path) == "":
        raise ParameterError(f"{option} is empty; give a {'folder' if kind == 'dir' else 'file'} path")
    if p.exists():
        if kind == "dir" and not p.is_dir():
            raise ParameterError(f"{option} {str(p)!r} is a file, not a folder; give a folder path")
        if kind == "file" and p.is_dir():
            raise ParameterError(f"{option} {str(p)!r} is a folder; give a file path")
    parent = p.absolute().parent
    if kind == "file" and not parent.exists():
        first = _first_existing(parent)
        if not first.is_dir():
            raise ParameterError(f"{option} {str(p)!r} is inside {str(first)!r}, which is a file, not a folder")
        raise ParameterError(f"{option} {str(p)!r}: the folder {str(parent)!r} does not exist; create it first")
    holder = p.absolute() if kind == "dir" and p.is_dir() else _first_existing(parent)
    if not holder.is_dir():
        raise ParameterError(f"{option} {str(p)!r} is inside {str(holder)!r}, which is a file, not a folder")
    if not os.access(holder, os.W_OK | os.X_OK):
        raise ParameterError(f"{option} {str(p)!r}: the folder {str(holder)!r} is not writable")
    return p


def _first_existing(p: Path) -> Path:
    """``p`` or its nearest ancestor that exists (a file or a folder)."""
    while not p.exists() and p != p.parent:
        p = p.parent
    return p
