"""``rhinous uvp`` products: the flow map as HDF5 (units as attributes) and its quiver PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .hdf5 import dataset, h5_target
from .png import figure, save_png

__all__ = ["write_hdf5", "quiver_png"]


def write_hdf5(path: Path, fm, truth, meta) -> None:
    """Write the flow map with units as attributes (atomically: temp file, then rename)."""
    units = {"positions": "m", "centroids": "m", "velocity": "m/s", "covariance": "(m/s)^2", "axial": "m/s", "axial_std": "m/s",
             "principal": "m/s", "principal_std": "m/s", "principal_direction": "1", "valid": "bool",
             "flagged": "bool", "condition": "1", "line_index": "1", "theta": "rad"}
    with h5_target(path, "w") as f:
        for k, v in meta.items():
            f.attrs[k] = v
        f.attrs["frame"] = "sensor frame: x range, upper sub-array along y (x-y plane)"
        f.attrs["axial_sign"] = "positive away from the probe"
        for name, unit in units.items():
            dataset(f, name, np.asarray(getattr(fm, name)), unit)
        g = f.create_group("truth")
        for name, unit in (("velocity", "m/s"), ("principal", "m/s"), ("axial", "m/s")):
            dataset(g, name, truth[name], unit)


def quiver_png(path: Path, fm, truth, meta) -> None:
    """Quiver plot (x-y plane, mm) of the measured and true best-determined components."""
    p = fm.centroids * 1e3
    d = fm.principal_direction
    meas = fm.principal[:, None] * d * 1e3
    true = truth["principal"][:, None] * d * 1e3
    ok = fm.valid
    fig, ax = figure((7, 5))
    ref = truth["principal"] if np.all(np.isfinite(truth["principal"])) else fm.principal[ok]
    vmax = (float(np.max(np.abs(ref))) * 1e3 if np.size(ref) else 0.0) or 1.0
    spacing = float(np.median(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 1.0
    scale = vmax / (0.8 * spacing) * 40.0          # the longest arrow spans 0.8 gate spacing
    if np.all(np.isfinite(true)):
        ax.quiver(p[:, 0], p[:, 1], true[:, 0], true[:, 1], color="0.7", angles="xy", scale_units="xy",
                  scale=scale / 40.0, width=0.006, label="truth (component)")
    ax.quiver(p[ok, 0], p[ok, 1], meas[ok, 0], meas[ok, 1], color="C0", angles="xy", scale_units="xy",
              scale=scale / 40.0, width=0.003, label="measured")
    if (~ok).any():
        ax.plot(p[~ok, 0], p[~ok, 1], "x", color="C3", label="invalid gate")
    ax.set_xlabel("x (range) / mm")
    ax.set_ylabel("y / mm")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"UVP {meta['scenario']}: best-determined velocity component (mm/s)")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    save_png(fig, path)
