"""PNG figures rendered off-screen with matplotlib (the Agg back end, no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def save_bmode_png(path, db_image, lateral, depth, *, title="", dynamic_range=40.0,
                   truth=None, xlabel="lateral (mm)", ylabel="range (mm)") -> Path:
    """Write a dB image on (depth, lateral) axes in m as a PNG with a colour bar.

    ``truth`` is an optional (n, 2) array of (lateral, depth) points in m drawn as
    markers (the simulator's scatterers or surface).
    """
    plt = _pyplot()
    lat = np.asarray(lateral) * 1e3
    dep = np.asarray(depth) * 1e3
    fig, ax = plt.subplots(figsize=(6.0, 5.0), dpi=110)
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
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
