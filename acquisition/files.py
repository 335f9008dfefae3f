"""Writing a file so that it is never seen half-written: the one atomic-write helper.

Every product and metadata file of rhinous (run.json, run.h5, summaries, PNG, VTK, HDF5, UFF,
CSV) is written through :func:`atomic_path`: the writer fills a temporary file in the same
folder, which is flushed to disk and renamed over the target only when the writer returned
without an error; on any error the temporary file is removed and an existing target is left
as it was. A reader, or a crash at any moment, sees the old file or the new one, never a
mixture. The temporary name keeps the target's suffix (``.surface.3f9c2a.tmp.vtp``), so
writers that choose the format from the extension (pyvista, matplotlib) still do.

``acquisition`` is the lowest layer that writes files; ``robots`` and ``fusion`` use this.

Examples
--------
>>> import tempfile, pathlib
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> write_text(d / "note.txt", "hello\\n").read_text()
'hello\\n'
>>> with atomic_path(d / "note.txt") as tmp:
...     _ = tmp.write_text("half")
...     raise RuntimeError("writer failed")
Traceback (most recent call last):
...
RuntimeError: writer failed
>>> (d / "note.txt").read_text(), sorted(p.name for p in d.iterdir())
('hello\\n', ['note.txt'])
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .journal import fsync_dir

__all__ = ["atomic_path", "write_text", "write_bytes", "write_json"]


@contextmanager
def atomic_path(path, *, durable: bool = True) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; renamed onto ``path`` if the block succeeds.

    Parameters
    ----------
    path : str or os.PathLike
        The file to create or replace. Its folder must exist.
    durable : bool
        Flush the file and the folder to disk before and after the rename (default True);
        False for large scratch products where a crash may lose the file but never half-write it.

    Yields
    ------
    pathlib.Path
        Where to write (same folder and suffix as ``path``). The writer may create, reopen
        or replace this file; only its state at the end of the block counts.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{secrets.token_hex(3)}.tmp{path.suffix}")
    try:
        yield tmp
        if durable:
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
        if durable:
            fsync_dir(path.parent)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes(path, data: bytes, *, durable: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically (:func:`atomic_path`); returns ``path``."""
    with atomic_path(path, durable=durable) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path, text: str, *, durable: bool = True) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns ``path``."""
    return write_bytes(path, text.encode("utf-8"), durable=durable)


def write_json(path, obj, *, durable: bool = True, **dumps) -> Path:
    """Write ``obj`` as JSON (``indent=2`` unless ``dumps`` says otherwise; ``dumps`` go to
    :func:`json.dumps`) to ``path`` atomically, ending in a newline; returns ``path``."""
    return write_text(path, json.dumps(obj, **{"indent": 2, **dumps}) + "\n", durable=durable)
