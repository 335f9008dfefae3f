"""Where numba's compiled-kernel caches of rhinous go (out of the installed package tree).

numba's ``cache=True`` writes its index (``*.nbi``) and object files (``*.nbc``) next to the
source, in ``__pycache__``. For an installed package that is ``site-packages/ultrasound/...``:
``pip uninstall`` does not know those files, leaves them behind, and the left-over
``site-packages/ultrasound/`` then imports as a namespace package that shadows a later
editable install (``ImportError: cannot import name 'RhinousError' from 'ultrasound'``).

So rhinous puts the caches of its own kernels (every file under its four packages) in a
per-user cache folder instead, :func:`cache_dir`:

1. ``$RHINOUS_CACHE_DIR/numba`` if ``RHINOUS_CACHE_DIR`` is set;
2. else the platform's user cache folder: ``$XDG_CACHE_HOME/rhinous/numba`` (default
   ``~/.cache/rhinous/numba``) on Linux, ``~/Library/Caches/rhinous/numba`` on macOS,
   ``%LOCALAPPDATA%\\rhinous\\Cache\\numba`` on Windows;
3. if that folder cannot be written, ``<tempdir>/rhinous-<user>/numba``.

A user who sets numba's own ``NUMBA_CACHE_DIR`` (or ``NUMBA_CACHE_LOCATOR_CLASSES``) keeps
numba's behaviour: that setting wins. Inside the folder, each source folder has its own
sub-folder named after its absolute path (numba's scheme), so an editable checkout and an
installed copy never share entries, and numba's index (source hash and numba version)
recompiles whatever is stale. The source hash is of the kernel's file *and* of every source it
may call (its package and those below it in the import order, :func:`_layer_stamp`): numba's
own hash sees the kernel's file only, so an edited callee in another file (the fused UVP
kernel's covariance calibration) would otherwise keep its old machine code. Deleting the folder is always safe (:func:`clear_cache`,
``rhinous info --clear-cache``): the next run compiles again (tens of seconds).

Kernels are deterministic whether they were compiled in this process or loaded from the
cache: the cache holds the same machine code. What can differ between runs is the thread
count of a parallel reduction (the summation order), which moves results by float32
rounding only; see ``docs/install.md``.

:func:`install` is called by ``import ultrasound`` before any kernel module is imported.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path

#: The packages whose kernels are cached in :func:`cache_dir` (the project's four).
PACKAGES = ("ultrasound", "acquisition", "robots", "fusion")
_ROOT = Path(__file__).resolve().parent.parent


def _user_cache_home() -> Path:
    if sys.platform == "win32":
        base = os.environ.get("LOCALAPPDATA") or str(Path.home() / "AppData" / "Local")
        return Path(base) / "rhinous" / "Cache"
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Caches" / "rhinous"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "rhinous"


#: Folders already probed for writing (the probe runs once per folder, not once per kernel).
_probed: dict[Path, bool] = {}


def _writable(path: Path) -> bool:
    if path not in _probed:
        try:
            path.mkdir(parents=True, exist_ok=True)
            tempfile.TemporaryFile(dir=path).close()
            _probed[path] = True
        except OSError:
            _probed[path] = False
    return _probed[path]


def cache_dir() -> Path:
    """The folder that holds rhinous's numba caches (created if missing; see the module doc).

    Returns
    -------
    pathlib.Path
        ``$RHINOUS_CACHE_DIR/numba``, else the user cache folder, else a per-user folder
        in the temporary directory. If numba's own ``NUMBA_CACHE_DIR`` is set, numba uses
        that instead and this folder stays empty.

    Examples
    --------
    >>> from ultrasound.jit import cache_dir
    >>> cache_dir().name
    'numba'
    """
    env = os.environ.get("RHINOUS_CACHE_DIR")
    first = Path(env).expanduser() / "numba" if env else _user_cache_home() / "numba"
    if _writable(first):
        return first
    user = os.environ.get("USER") or os.environ.get("USERNAME") or str(getattr(os, "getuid", lambda: 0)())
    return Path(tempfile.gettempdir()) / f"rhinous-{user}" / "numba"


def clear_cache() -> tuple[Path, int]:
    """Delete rhinous's numba cache folder; returns ``(folder, number of files removed)``."""
    d = cache_dir()
    n = sum(1 for p in d.rglob("*") if p.is_file()) if d.exists() else 0
    shutil.rmtree(d, ignore_errors=True)
    return d, n


def _ours(py_file: str) -> bool:
    try:
        rel = Path(py_file).resolve().relative_to(_ROOT)
    except (ValueError, OSError):
        return False
    return len(rel.parts) > 1 and rel.parts[0] in PACKAGES


_stamps: dict = {}


def _layer_stamp(py_file: str) -> bytes:
    """SHA-256 of the sources (path, mtime, size) of ``py_file``'s package and of every package
    below it in the import order (``ultrasound`` <- ``acquisition`` <- ``robots`` <- ``fusion``):
    everything a kernel in that file may call. Re-read when any of those files changes."""
    import hashlib
    top = Path(py_file).resolve().relative_to(_ROOT).parts[0]
    files = []
    for pkg in PACKAGES[:PACKAGES.index(top) + 1]:
        for f in sorted((_ROOT / pkg).rglob("*.py")):
            st = f.stat()
            files.append((f.relative_to(_ROOT).as_posix(), st.st_mtime_ns, st.st_size))
    key = tuple(files)
    if key not in _stamps:
        h = hashlib.sha256()
        for rel, _, _ in files:
            h.update(rel.encode())
            h.update((_ROOT / rel).read_bytes())
        _stamps.clear()
        _stamps[key] = h.digest()
    return _stamps[key]


def _locator_class():
    from numba.core import caching
    base = getattr(caching, "UserProvidedCacheLocator", None) or caching._UserProvidedCacheLocator

    class RhinousCacheLocator(base):
        """numba cache locator: rhinous's own source files -> :func:`cache_dir`."""

        def __init__(self, py_func, py_file):
            self._py_file = py_file
            self._lineno = py_func.__code__.co_firstlineno
            self._cache_path = str(cache_dir() / self.get_suitable_cache_subpath(py_file))

        def get_source_stamp(self):
            # numba's own stamp covers the kernel's file only: a kernel that calls a kernel of
            # another file (the fused UVP kernel calls _covariance's) would keep running the
            # callee's old machine code after an edit of that file (numba issue 6845). The
            # stamp of every source the kernel may call (its package and the ones below it in
            # the import order) closes that hole.
            return (super().get_source_stamp(), _layer_stamp(self._py_file))

        @classmethod
        def from_function(cls, py_func, py_file):
            if not _ours(py_file):
                return None
            # numba's source-file mixin: checks the file exists and the folder is writable
            return super(base, cls).from_function(py_func, py_file)

    return RhinousCacheLocator


_installed = False


def install() -> None:
    """Put rhinous's kernels' numba caches in :func:`cache_dir` (idempotent; numba imported lazily).

    The locator goes right after numba's ``NUMBA_CACHE_DIR`` locator, so that setting, when
    given, still wins; files outside the four packages keep numba's default locators.
    """
    global _installed
    if _installed:
        return
    try:
        from numba.core import caching
    except ImportError:  # pragma: no cover - numba is a dependency
        return
    impl = getattr(caching, "CacheImpl", None) or caching._CacheImpl
    classes = impl._locator_classes
    loc = _locator_class()
    if not any(getattr(c, "__name__", "") == loc.__name__ for c in classes):
        classes.insert(1, loc)
    _installed = True


def njit(*args, **kwargs):
    """``numba.njit`` with rhinous's cache location (:func:`install` first); same arguments.

    Every kernel in the four packages is decorated through this, so its ``cache=True`` files
    land in :func:`cache_dir`, never in the installed package (``tests`` check it).
    """
    install()
    import numba
    return numba.njit(*args, **kwargs)
