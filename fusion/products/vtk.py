"""VTK products through pyvista: off-screen set-up and the atomic mesh writer."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from acquisition.files import atomic_path
from ultrasound.errors import ParameterError

__all__ = ["pyvista", "save_mesh"]


def pyvista():
    """pyvista, set to render off screen (headless Linux: VTK's EGL window, no X server needed)."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        # headless: VTK's default X window fails with a warning per render; EGL renders off screen
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    import pyvista as pv

    pv.OFF_SCREEN = True
    return pv


def save_mesh(mesh, path, suffix: str | None = None) -> Path:
    """Save a pyvista dataset to ``path`` atomically; ``suffix`` (".vtp", ".vti") is required of
    the path when given (the format follows the suffix)."""
    path = Path(path)
    if suffix is not None and path.suffix != suffix:
        raise ParameterError(f"path {str(path)!r} must end in {suffix}")
    with atomic_path(path) as tmp:
        mesh.save(str(tmp))
    return path


def screenshot(plotter, path) -> str:
    """Render an off-screen ``pyvista.Plotter`` to the PNG ``path`` (written atomically) and close
    it; returns ``"pyvista"``, the renderer name the figures report."""
    try:
        with atomic_path(path) as tmp:
            plotter.screenshot(str(tmp))
    finally:
        plotter.close()
    return "pyvista"
