"""PNG figures: the one matplotlib set-up (the Agg back end, no display needed) used by every
figure of fusion, the atomic PNG writer, and the B-mode image figure."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from acquisition.files import atomic_path

__all__ = ["pyplot", "figure", "save_png", "save_bmode_png"]

#: The figure style of the products: dots per inch of every 2-D figure.
DPI = 110


def pyplot():
    """matplotlib.pyplot on the Agg back end (off screen)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def figure(figsize, *, dpi=DPI, **subplots):
    """A new ``(fig, ax)`` of ``figsize`` inches (``plt.subplots``; ``subplots`` go to it)."""
    return pyplot().subplots(figsize=figsize, dpi=dpi, **subplots)


def save_png(fig, path, **savefig) -> Path:
    """Save ``fig`` as PNG at ``path`` atomically (``savefig`` options go to
    ``Figure.savefig``) and close it, also when saving fails."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", **savefig)
    finally:
        pyplot().close(fig)
    return path


def save_bmode_png(path, db_image, lateral, depth, *, title="", dynamic_range=40.0,
                   truth=None, xlabel="lateral (mm)", ylabel="range (mm)") -> Path:
    """Write a dB image on (depth, lateral) axes in m as a PNG with a colour bar.

    ``truth`` is an optional (n, 2) array of (lateral, depth) points in m drawn as
    markers (the simulator's scatterers or surface).
    """
    lat = np.asarray(lateral) * 1e3
    dep = np.asarray(depth) * 1e3
    fig, ax = figure((6.0, 5.0))
    im = ax.imshow(db_image, extent=(lat[0], lat[-1], dep[-1], dep[0]), cmap="gray",
                   vmin=-dynamic_range, vmax=0.0, aspect="equal", interpolation="nearest")
    if truth is not None and len(truth):
        t = np.asarray(truth) * 1e3
        ax.plot(t[:, 0], t[:, 1], "r+" if len(t) < 50 else "r.", ms=8 if len(t) < 50 else 1.0,
                alpha=0.8, label="truth")
        ax.legend(loc="lower right", fontsize=8)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    fig.colorbar(im, ax=ax, label="dB")
    fig.tight_layout()
    return save_png(fig, path)
