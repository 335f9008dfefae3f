"""HDF5 product helpers: the one "dataset with units" writer and the target of a product group."""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path

from acquisition.files import atomic_path
from ultrasound.errors import ParameterError

__all__ = ["dataset", "h5_target"]


def dataset(group, name: str, data, units: str, description: str | None = None, **create):
    """Create dataset ``name`` in an open h5py ``group`` with a ``units`` attribute (and a
    ``description`` when given); ``create`` goes to ``create_dataset`` (compression etc.)."""
    d = group.create_dataset(name, data=data, **create)
    d.attrs["units"] = units
    if description is not None:
        d.attrs["description"] = description
    return d


@contextmanager
def h5_target(target, mode: str = "w"):
    """An open h5py file or group to write a product group into.

    ``target`` an open h5py group (or file) is yielded as it is. A path with ``mode="w"`` is a
    new file written to a temporary name and renamed when the block succeeds
    (:func:`acquisition.files.atomic_path`); with ``mode="a"`` the group is added to the file in
    place (created if missing).
    """
    import h5py

    if not isinstance(target, (str, os.PathLike)):
        yield target
        return
    if mode == "w":
        with atomic_path(Path(target)) as tmp, h5py.File(tmp, "w") as f:
            yield f
    elif mode == "a":
        with h5py.File(target, "a") as f:
            yield f
    else:
        raise ParameterError(f"mode = {mode!r}; choose 'a' (add to a product file) or 'w' (new file)")
