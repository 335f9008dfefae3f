"""Writing files safely: the one atomic-write helper and the one rule for output paths.

Every product and metadata file of rhinous (run.json, run.h5, summaries, PNG, VTK, HDF5, UFF,
CSV) is written through :func:`atomic_path`: the writer fills a file in a private temporary
folder (mode 0700, created with ``mkdir``, so no planted symbolic link can be followed) beside
the target, which is flushed to disk and renamed over the target only when the writer returned
without an error; on any error the temporary folder is removed and an existing target is left
as it was. A reader, or a crash at any moment, sees the old file or the new one, never a
mixture. The temporary file keeps the target's name (``.surface.vtp.3f9c2a.tmp/surface.vtp``),
so writers that choose the format from the extension (pyvista, matplotlib) still do.

A write that fails for lack of space or rights (ENOSPC, EDQUOT, EROFS, EACCES, EPERM, EFBIG,
EIO) is raised as one :class:`~acquisition.errors.OutputError` line naming the path and the free
space on its file system (:func:`io_error`).

Where a command may write is decided in one place: :func:`claim_output_file` for a single
output file and :func:`claim_output_dir` for an output folder. An output goes to a new path, or
to one the command itself made (a folder it created holds the marker file
:data:`OUTPUT_MARKER` naming the command); a command never writes over its own input, a journal,
a ``run.json`` or a run file (``run.h5``) of another run, and anything else that exists is
refused in one line unless the user gave ``--force``.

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
>>> claim_output_file(d / "note.txt", command="doc")
Traceback (most recent call last):
...
acquisition.errors.OutputError: output ... exists; give --force to replace it
"""

from __future__ import annotations

import datetime as _dt
import errno
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .errors import OutputError
from .journal import fsync_dir

__all__ = ["atomic_path", "write_text", "write_bytes", "write_json", "io_error", "free_space",
           "claim_output_file", "claim_output_dir", "OutputDir", "OUTPUT_MARKER", "protected_reason",
           "remove_stale_temporaries"]

#: The marker file a command leaves in an output folder it created (JSON naming the command).
OUTPUT_MARKER = ".rhinous-output.json"

#: Commands whose output folders hold the same products, so one may replace the other's files.
OUTPUT_FAMILIES = {"demo": "products", "survey": "products", "process": "products"}

#: errno values reported as "cannot write here" (one line with the free space) instead of a traceback.
IO_ERRNOS = frozenset(getattr(errno, n) for n in ("ENOSPC", "EDQUOT", "EROFS", "EACCES", "EPERM",
                                                  "EFBIG", "EIO") if hasattr(errno, n))
#: How the HDF5 library words the same errors inside an OSError without an errno.
_IO_TEXTS = ("No space left on device", "errno = 28", "Disk quota exceeded", "Read-only file system",
             "Permission denied", "File too large")


def free_space(path) -> str:
    """The free space on the file system holding ``path`` (or its nearest existing parent).

    Returns
    -------
    str
        ``"12.3 MiB free of 20.0 MiB"``, or ``"free space unknown"`` where it cannot be read.
    """
    p = Path(os.path.abspath(path))
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        du = shutil.disk_usage(p)
    except OSError:
        return "free space unknown"
    return f"{_size(du.free)} free of {_size(du.total)}"


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"  # pragma: no cover


def _is_io_error(exc: BaseException) -> bool:
    if not isinstance(exc, OSError) or isinstance(exc, OutputError):
        return False
    return exc.errno in IO_ERRNOS or any(t in str(exc) for t in _IO_TEXTS)


def io_error(path, exc: OSError, what: str = "write") -> OutputError:
    """The one-line error for a failed write of ``path``: the OS's reason and the free space.

    Parameters
    ----------
    path : path
        The file that could not be written.
    exc : OSError
        What the OS (or h5py) raised.
    what : str
        The operation, for the message ("write", "create", ...).

    Returns
    -------
    OutputError
        ``cannot write PATH: No space left on device (12.0 KiB free of 20.0 MiB); ...``, with the
        errno of ``exc``.
    """
    reason = exc.strerror if getattr(exc, "strerror", None) else str(exc).splitlines()[0]
    if exc.errno is None:
        for t in _IO_TEXTS:
            if t in str(exc):
                reason = "No space left on device" if t == "errno = 28" else t
                break
    err = OutputError(f"cannot {what} {path}: {reason} ({free_space(path)}); nothing was written under "
                      "that name")
    err.errno = exc.errno if exc.errno is not None else (errno.ENOSPC if "errno = 28" in str(exc) else None)
    return err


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
        Where to write: ``path``'s name in a new private folder (mode 0700) beside ``path``, so
        no symbolic link planted under a guessable name is ever followed. The writer may create,
        reopen or replace this file; only its state at the end of the block counts.

    Raises
    ------
    OutputError
        The folder is not writable or the disk is full (:func:`io_error`: the path and the free
        space); the temporary folder is removed and ``path`` is as it was.
    """
    path = Path(path)
    try:
        tmpdir = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    except OSError as exc:
        if _is_io_error(exc):
            raise io_error(path, exc, "create a file in the folder of") from None
        raise
    tmp = tmpdir / path.name
    try:
        try:
            yield tmp
            if durable:
                fd = os.open(tmp, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
            os.replace(tmp, path)
            if durable:
                fsync_dir(path.parent)
        except OSError as exc:
            if _is_io_error(exc):
                raise io_error(path, exc) from None
            raise
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)


def remove_stale_temporaries(path) -> list[Path]:
    """Remove the temporary folders that :func:`atomic_path` left beside ``path`` when its process
    was killed (``.NAME.<random>.tmp``, private folders); returns what was removed.

    Only a command that is about to write ``path`` again calls this (``rhinous recover`` before
    rebuilding ``run.h5``): a writer still running on ``path`` would lose its temporary.
    """
    path = Path(path)
    gone = []
    for d in path.parent.glob(f".{path.name}.*.tmp"):
        if d.is_dir() and not d.is_symlink() and (d.stat().st_mode & 0o077) == 0:
            shutil.rmtree(d, ignore_errors=True)
            gone.append(d)
    return gone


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


# ------------------------------------------------------------------------------ output paths
def _is_run_dir(p: Path) -> bool:
    return (p / "journal").is_dir() and (p / "run.json").is_file()


def _is_run_file(p: Path) -> bool:
    """An HDF5 file whose root says ``schema = rhinous.run`` (read from its header only)."""
    try:
        with open(p, "rb") as fh:
            if fh.read(8) != b"\x89HDF\r\n\x1a\n":
                return False
        import h5py
        with h5py.File(p, "r") as f:
            return str(f.attrs.get("schema", "")) == "rhinous.run"
    except (OSError, ImportError):
        return False


def protected_reason(path) -> str | None:
    """Why ``path`` must never be written by a command, or None.

    A journal (anything inside a run directory's ``journal/`` folder, or a ``.rjl`` segment), a
    run directory's ``run.json``, and a run directory itself are protected; so is an existing
    run file (``run.h5``: an HDF5 file with ``schema = "rhinous.run"``), which only ``--force``
    (or the run's own finalisation, see :func:`claim_output_file`) may replace.

    Returns
    -------
    str or None
        ``"a journal"``, ``"a run's run.json"``, ``"a run directory"``, ``"a run file"`` or None.
    """
    p = Path(os.path.abspath(path))
    if p.suffix == ".rjl":
        return "a journal"
    for anc in p.parents:
        if anc.name == "journal" and _is_run_dir(anc.parent):
            return "a journal"
    if p.name == "journal" and _is_run_dir(p.parent):
        return "a journal"
    if p.name == "run.json" and (p.parent / "journal").is_dir():
        return "a run's run.json"
    if p.is_dir() and _is_run_dir(p):
        return "a run directory"
    if p.is_file() and _is_run_file(p):
        return "a run file"
    return None


def _same(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.abspath(a) == os.path.abspath(b)


def claim_output_file(path, *, command: str, inputs=(), force: bool = False, own_run_file: bool = False) -> Path:
    """Check that ``command`` may write the file ``path``; returns it as a Path.

    Parameters
    ----------
    path : path
        The output file.
    command : str
        The command, for messages (``"export-uff"``).
    inputs : sequence of path
        The command's inputs: ``path`` may be none of them, even with ``force``.
    force : bool
        Replace an existing file (``--force``); never a journal, a ``run.json`` or an input.
    own_run_file : bool
        ``path`` is the run file that this run's journals make (``rhinous recover`` in place):
        it may replace an existing run file without ``force``.

    Raises
    ------
    OutputError
        One line naming ``path`` and why: it is an input, a journal, a run's ``run.json``, a
        folder, a symbolic link, a run file (without ``force``), an existing file (without
        ``force``), or its folder is missing.
    """
    p = Path(path)
    for inp in inputs:
        if inp is not None and _same(p, Path(inp)):
            raise OutputError(f"rhinous {command}: output {p} is the command's own input; choose another --out")
    if p.is_symlink():
        raise OutputError(f"output {p} is a symbolic link; rhinous never writes through a link, choose another --out")
    if not p.parent.is_dir():
        raise OutputError(f"output {p}: folder {p.parent} does not exist")
    if p.is_dir():
        raise OutputError(f"output {p} is a folder; give a file name")
    why = protected_reason(p)
    if why in ("a journal", "a run's run.json", "a run directory"):
        raise OutputError(f"output {p} is {why}; rhinous {command} never writes over it, choose another --out")
    if why == "a run file" and not (force or own_run_file):
        raise OutputError(f"output {p} is a run file of a recording; give --force to replace it, or another --out")
    if p.exists() and not (force or own_run_file and why == "a run file"):
        raise OutputError(f"output {p} exists; give --force to replace it")
    return p


class OutputDir:
    """An output folder claimed by a command (see :func:`claim_output_dir`).

    Attributes
    ----------
    path : pathlib.Path
        The folder.
    command : str
        The command writing into it.
    owned : bool
        True when the folder was created by this command (or an empty one adopted), or its marker
        names a command of the same family: its files may be replaced.
    force : bool
        ``--force`` was given: existing files may be replaced even where not owned.
    """

    def __init__(self, path: Path, command: str, owned: bool, force: bool):
        self.path, self.command, self.owned, self.force = path, command, owned, force

    def file(self, name: str) -> Path:
        """The path of output ``name`` in the folder, refused (:class:`OutputError`) where it exists
        and the folder is not the command's own (without ``force``), or it is a journal or a run
        file."""
        p = self.path / name
        if p.is_symlink():
            raise OutputError(f"output {p} is a symbolic link; rhinous never writes through a link")
        why = protected_reason(p)
        if why is not None and not (why == "a run file" and self.force):
            raise OutputError(f"output {p} is {why}; rhinous {self.command} never writes over it, choose another --out")
        if p.exists() and not (self.owned or self.force):
            raise OutputError(f"output {p} exists in a folder rhinous {self.command} did not create; "
                              "give --force to replace it, or another --out")
        return p

    def may_replace(self, name: str) -> bool:
        """Whether sub-folder ``name`` (e.g. a simulated recording ``run``) was made by a command of
        this family (its own marker) so that it may be deleted and made again; raises
        :class:`OutputError` where it exists and was not (without ``force``)."""
        p = self.path / name
        if not os.path.lexists(p):
            return False
        if p.is_symlink() or not p.is_dir():
            raise OutputError(f"output {p} exists and is not a folder rhinous {self.command} made; "
                              "move it away or choose another --out")
        if _marker_family(p) == OUTPUT_FAMILIES.get(self.command, self.command) or self.force:
            return True
        what = "holds a recording" if (p / "journal").is_dir() or (p / "run.h5").exists() else "exists"
        raise OutputError(f"output {p} {what} that rhinous {self.command} did not make; it is never deleted: "
                          "move it away, choose another --out, or give --force to replace it")

    def mark(self, sub: str | None = None) -> None:
        """Write the marker naming the command into the folder (or its sub-folder ``sub``)."""
        write_marker(self.path if sub is None else self.path / sub, self.command)


def write_marker(folder, command: str) -> Path:
    """Write :data:`OUTPUT_MARKER` into ``folder``: ``{"command", "family", "created_utc"}``."""
    return write_json(Path(folder) / OUTPUT_MARKER,
                      {"command": command, "family": OUTPUT_FAMILIES.get(command, command),
                       "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat()})


def _marker_family(folder: Path) -> str | None:
    m = folder / OUTPUT_MARKER
    if m.is_symlink() or not m.is_file():
        return None
    try:
        doc = json.loads(m.read_text(encoding="utf-8"))
        return str(doc["family"]) if isinstance(doc, dict) and "family" in doc else None
    except (OSError, ValueError):
        return None


def claim_output_dir(path, *, command: str, force: bool = False, mark: bool = True) -> OutputDir:
    """Create or check the output folder ``path`` of ``command``.

    A missing folder is created (with its parents) and marked (:data:`OUTPUT_MARKER`); an empty
    one is adopted and marked; one whose marker names a command of the same family
    (:data:`OUTPUT_FAMILIES`) is the command's own. Any other existing folder may receive new
    files only (:meth:`OutputDir.file` refuses to replace one without ``force``).

    Parameters
    ----------
    path : path
        The output folder.
    command : str
        The command (``"process"``, ``"uvp"``, ...).
    force : bool
        ``--force``: existing files (not journals, not run files' inputs) may be replaced.
    mark : bool
        Write the marker into a folder the command creates (False for run directories, whose
        journal marks them).

    Raises
    ------
    OutputError
        ``path`` is a file, a journal or a run directory, or cannot be created (with the free space).
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"output folder {p} is a file; give a folder")
    why = protected_reason(p)
    if why is not None:
        raise OutputError(f"output folder {p} is {why}; rhinous {command} never writes into it, choose another --out")
    for anc in p.parents:
        if anc.exists() and not anc.is_dir():
            raise OutputError(f"output folder {p}: {anc} is a file, not a folder")
    if not p.exists():
        try:
            p.mkdir(parents=True)
        except OSError as exc:
            if _is_io_error(exc) or isinstance(exc, FileExistsError):
                raise io_error(p, exc, "create the folder") from None
            raise
        owned = True
    elif not any(p.iterdir()):
        owned = True
    else:
        owned = _marker_family(p) == OUTPUT_FAMILIES.get(command, command)
    out = OutputDir(p, command, owned, force)
    if owned and mark and _marker_family(p) is None:
        out.mark()
    return out
