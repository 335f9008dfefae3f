"""A run's products written all-or-nothing: a staging folder, then one commit with a manifest last.

:func:`product_set` gives the writers a private staging folder inside the output folder
(``DIR/.process.<random>.partial``, same file system); nothing in ``DIR`` changes while the
stages run. On success :meth:`ProductSet.commit` (1) removes the old manifest and the old
``summary.json``, so the old set no longer reads as complete, (2) removes the old set's files
that the new set lacks, (3) renames each new file into ``DIR`` (the summary last), (4) writes the
manifest :data:`MANIFEST` (every file's size and SHA-256) last of all. On any error, or a kill,
the staging folder is removed (or, after a kill, by the next run of a products command) and
``DIR`` is as it was. A reader checks a set with :func:`check_products`: without a manifest, or
with a file whose size or hash disagrees, the set is incomplete: a killed run never leaves a set
that reads as complete, nor one that mixes old and new products.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

from acquisition.errors import FormatError, OutputError
from acquisition.files import OUTPUT_MARKER, claim_output_dir, write_json
from acquisition.journal import fsync_dir

__all__ = ["MANIFEST", "ProductSet", "product_set", "check_products", "check_names"]

#: The manifest of a complete product set, written last.
MANIFEST = "products.json"
#: Files of a product folder that are never part of a set.
_NOT_PRODUCTS = {MANIFEST, OUTPUT_MARKER}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class ProductSet:
    """The staging folder of one product set (see :func:`product_set`).

    Attributes
    ----------
    out : acquisition.files.OutputDir
        The claimed output folder.
    folder : pathlib.Path
        The staging folder the writers write into (flat: file names only).
    """

    def __init__(self, out, folder: Path):
        self.out, self.folder = out, folder

    def commit(self, *, last: str = "summary.json") -> dict:
        """Move the staged files into the output folder, ``last`` after the others, then write the
        manifest; returns the manifest's ``files`` (``{name: {"bytes", "sha256"}}``)."""
        staged = sorted(p.name for p in self.folder.iterdir())
        for name in staged:
            if not (self.folder / name).is_file() or (self.folder / name).is_symlink():
                raise OutputError(f"product {self.folder / name} is not a plain file; a product set holds files only")
        check_names(self.out, staged)                 # refuses a file the command may not replace
        files = {n: {"bytes": (self.folder / n).stat().st_size, "sha256": _sha256(self.folder / n)} for n in staged}
        dst = self.out.path
        old = _manifest_files(dst)
        for name in (MANIFEST, last):                 # the old set stops reading as complete
            if (dst / name).is_file() and not (dst / name).is_symlink():
                (dst / name).unlink()
        fsync_dir(dst)
        for name in old:
            if name not in files and name not in _NOT_PRODUCTS and (dst / name).is_file():
                (dst / name).unlink()
        for name in sorted(staged, key=lambda n: n == last):
            os.replace(self.folder / name, dst / name)
        fsync_dir(dst)
        write_json(dst / MANIFEST, {"schema": "rhinous.products.manifest", "command": self.out.command,
                                    "files": files})
        return files


@contextmanager
def product_set(out, *, command: str, force: bool = False, names=()):
    """Claim output folder ``out`` for ``command`` and yield a :class:`ProductSet` staging folder.

    Parameters
    ----------
    out : path or acquisition.files.OutputDir
        The output folder (claimed with :func:`acquisition.files.claim_output_dir` if a path).
    command : str
        The command writing the set (``"process"``, ``"demo"``, ``"survey"``).
    force : bool
        ``--force``: replace files in a folder the command did not create.
    names : sequence of str
        The files the set may hold, checked (:meth:`acquisition.files.OutputDir.file`) before
        anything runs, so a refusal comes first, not after the processing.

    Yields
    ------
    ProductSet
        Write every product into ``.folder``; the block's successful end commits the set.
    """
    od = out if hasattr(out, "file") else claim_output_dir(out, command=command, force=force)
    check_names(od, names)
    for stale in od.path.glob(".*.partial"):          # staging folders of a killed run
        if stale.is_dir() and not stale.is_symlink() and stale.name.split(".")[1] in ("process", "demo", "survey"):
            shutil.rmtree(stale, ignore_errors=True)
    folder = Path(tempfile.mkdtemp(prefix=f".{command}.", suffix=".partial", dir=od.path))
    ps = ProductSet(od, folder)
    try:
        yield ps
        ps.commit()
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def check_names(out, names) -> None:
    """Check that the products ``names`` may be written into the claimed folder ``out``
    (:meth:`acquisition.files.OutputDir.file`); a file an earlier set listed in the folder's
    manifest was made by a products command and may be replaced, also in a folder it did not create.

    Raises
    ------
    OutputError
        Naming the first file that may not be replaced.
    """
    own = _manifest_files(out.path)
    for name in names:
        p = out.path / name
        if name in own and p.is_file() and not p.is_symlink():
            continue
        out.file(name)


def _manifest_files(folder: Path) -> dict:
    m = folder / MANIFEST
    if not m.is_file():
        return {}
    try:
        doc = json.loads(m.read_text(encoding="utf-8"))
        files = doc.get("files", {}) if isinstance(doc, dict) else {}
        return files if isinstance(files, dict) else {}
    except (OSError, ValueError):
        return {}


def check_products(folder) -> dict:
    """Check that ``folder`` holds a complete product set; returns the manifest's ``files``.

    Raises
    ------
    FormatError
        The manifest is missing (the set was never completed, or its run was killed), or a file
        it lists is missing or differs in size or SHA-256 (a mixture of sets), naming the file.
    """
    folder = Path(folder)
    m = folder / MANIFEST
    if not m.is_file():
        raise FormatError(f"{folder} holds no complete product set: {MANIFEST} is missing "
                          "(the run that wrote it did not finish)")
    try:
        doc = json.loads(m.read_text(encoding="utf-8"))
        files = doc["files"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise FormatError(f"{m} is not a product manifest: {exc}") from None
    for name, d in files.items():
        p = folder / name
        if not p.is_file():
            raise FormatError(f"{folder}: product {name} listed in {MANIFEST} is missing")
        if p.stat().st_size != d["bytes"] or _sha256(p) != d["sha256"]:
            raise FormatError(f"{folder}: product {name} is not the one {MANIFEST} lists (a mixture of sets)")
    return files
