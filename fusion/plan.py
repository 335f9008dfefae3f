"""Survey planning: where the robot stops, from the tank, the lattice and its reach only.

A real survey does not know where the leak is, so a plan may read only what the robot
knows before it measures (the tank's footprint, the grating's opening centres, the margin
the winch exit keeps from the walls) and, for the adaptive plan, the measurements made so far
(the current leak map). It never reads a scenario's truth: the functions here take no
outlet, no flow rate and no debris.

:func:`lattice_openings`  opening centres of the grating inside the reach (world x, y, m)
:func:`grid_stations`     a coarse grid of openings over the whole tank, visited row by row
                          (serpentine, so the robot does not drive back across the tank)
:func:`predicted_information`  the Fisher information a planned sweep would add about an
                          outlet fitted so far (its gates' model gradients, only where the
                          predicted speed along the beam is above the detection limit)
:func:`next_station`      the adaptive step: the opening whose planned UVP sweep shrinks the
                          outlet's 1-sigma major axis most (see its docstring)
:func:`farthest_opening`  before any outlet is detected: the opening farthest from every
                          station visited (space filling)

:class:`Station` is one stop: winch exit (world x, y), depths, yaws, what to acquire, and why
it was chosen.

Example
-------
>>> import numpy as np
>>> st = grid_stations(np.array([[0.02, -0.36], [1.18, 0.36]]), spacing=0.4, margin=0.08,
...                    pitch=(0.105, 0.035), origin=(0.0, 0.0), depths=(0.5,), yaws=(0.0,))
>>> len(st), [round(v, 3) for v in st[0].exit], st[0].reason
(12, [0.105, -0.28], 'grid cell 1/12 (row 1, column 1)')
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ultrasound.errors import ParameterError
from ultrasound.validate import positive

__all__ = ["Station", "lattice_openings", "grid_stations", "next_station", "predicted_information",
           "farthest_opening"]


@dataclass(frozen=True)
class Station:
    """One stop of the robot: winch exit (world x, y, m), depths (m), yaws (rad), what to acquire.

    ``reason`` says why the station was chosen (a scenario's table, a grid cell, or what the
    adaptive planner expected it to add).
    """

    exit: tuple
    depths: tuple
    yaws: tuple
    flow: bool = False
    fmc: tuple = ()
    reason: str = "[[station]] table"


def _bounds(bounds) -> np.ndarray:
    b = np.asarray(bounds, dtype=np.float64)
    if b.shape != (2, 2) or not np.all(np.isfinite(b)) or np.any(b[1] <= b[0]):
        raise ParameterError(f"bounds must be [[x_min, y_min], [x_max, y_max]] in m with max > min, got {bounds!r}")
    return b


def lattice_openings(bounds, *, margin, pitch, origin) -> np.ndarray:
    """Centres (n, 2) of the grating's openings inside ``bounds`` shrunk by ``margin`` (m).

    Openings sit at ``origin + (i pitch_x, j pitch_y)``; rows of equal y are consecutive,
    x ascending within a row.
    """
    b = _bounds(bounds)
    m = float(margin)
    if m < 0:
        raise ParameterError(f"margin = {margin!r} m must be >= 0")
    px, py = (positive("pitch", v, "m") for v in pitch)
    ox, oy = (float(v) for v in origin)
    lo, hi = b[0] + m, b[1] - m
    if np.any(hi < lo):
        raise ParameterError(f"margin = {m:g} m leaves no room in a tank of {(b[1] - b[0]).tolist()} m")
    ix = np.arange(math.ceil((lo[0] - ox) / px - 1e-9), math.floor((hi[0] - ox) / px + 1e-9) + 1)
    iy = np.arange(math.ceil((lo[1] - oy) / py - 1e-9), math.floor((hi[1] - oy) / py + 1e-9) + 1)
    if ix.size == 0 or iy.size == 0:
        raise ParameterError(f"no lattice opening (pitch {px:g} x {py:g} m) lies within {m:g} m of the walls")
    gx, gy = np.meshgrid(ox + ix * px, oy + iy * py, indexing="xy")
    return np.column_stack([gx.ravel(), gy.ravel()])


def grid_stations(bounds, *, spacing, margin, pitch, origin, depths, yaws, label="grid cell") -> list[Station]:
    """A coarse grid of UVP stations over the whole tank, on lattice openings.

    Cell centres are spread evenly over the reach (``bounds`` shrunk by ``margin``) at about
    ``spacing`` (m) in x and y, each snapped to its nearest opening; the rows are visited in
    a serpentine (x ascending in the first row, descending in the next).

    Parameters
    ----------
    bounds : (2, 2) array_like
        ``[[x_min, y_min], [x_max, y_max]]`` of the tank footprint, world frame, m.
    spacing : float
        Target distance between neighbouring stations, m.
    margin : float
        Distance the winch exit keeps from the walls, m.
    pitch, origin : (2,) array_like
        The lattice: opening centres at ``origin + (i pitch_x, j pitch_y)``, m.
    depths, yaws : sequence of float
        Depths (m below the grating) and sensor yaws (rad) of every station.

    Returns
    -------
    list of Station
    """
    b = _bounds(bounds)
    s = positive("spacing", spacing, "m")
    ops = lattice_openings(b, margin=margin, pitch=pitch, origin=origin)
    lo, hi = b[0] + float(margin), b[1] - float(margin)
    axes = []
    for k in range(2):
        n = max(1, int(math.ceil((hi[k] - lo[k]) / s - 1e-9)) + 1)
        axes.append(np.linspace(lo[k], hi[k], n) if n > 1 else np.array([0.5 * (lo[k] + hi[k])]))
    cells = []
    for r, y in enumerate(axes[1]):
        xs = axes[0] if r % 2 == 0 else axes[0][::-1]
        for x in xs:
            j = int(np.argmin(np.hypot(ops[:, 0] - x, ops[:, 1] - y)))
            c = (round(float(ops[j, 0]), 9), round(float(ops[j, 1]), 9))
            col = int(np.flatnonzero(axes[0] == x)[0]) + 1
            if all(c != e for e, _, _ in cells):
                cells.append((c, r + 1, col))
    n = len(cells)
    return [Station(c, tuple(float(d) for d in depths), tuple(float(y) for y in yaws), flow=True,
                    reason=f"{label} {i + 1}/{n} (row {r}, column {col})") for i, (c, r, col) in enumerate(cells)]


def next_station(candidates, info_rows, outlet_cov, *, visited=(), floor_fraction=1e-9):
    """The adaptive step: the candidate whose predicted information shrinks the outlet most.

    For each candidate station ``k``, ``info_rows[k]`` is the Fisher information (p, p) its
    planned acquisitions add about the outlet's position (the first 2 or 3 parameters), predicted
    at the current fit: ``J_k^T W_k J_k`` with ``J_k`` the model's gradient for the planned
    gates and beams and ``W_k`` their predicted inverse variances. The posterior covariance
    after adding it is ``(C^-1 + I_k)^-1``; the chosen station minimises its largest eigenvalue
    (the outlet's 1-sigma major axis squared).

    Parameters
    ----------
    candidates : sequence
        The candidate stations (any objects; one is returned).
    info_rows : sequence of (p, p) arrays
        Predicted information of each candidate about the outlet position (m^-2).
    outlet_cov : (p, p) array_like
        The current outlet covariance, m^2.
    visited : sequence of int
        Indices of candidates already measured (skipped).

    Returns
    -------
    index : int
        Into ``candidates``.
    major_sigma : float
        Predicted 1-sigma major axis after the station, m.

    Raises
    ------
    ParameterError
        When every candidate has been visited.
    """
    C = np.asarray(outlet_cov, dtype=np.float64)
    p = C.shape[0]
    lam, u = np.linalg.eigh(0.5 * (C + C.T))
    lam = np.maximum(lam, floor_fraction * max(float(lam[-1]), 1e-300))
    Ci = (u / lam) @ u.T
    best, best_s = -1, math.inf
    skip = set(int(v) for v in visited)
    for k, inf in enumerate(info_rows):
        if k in skip:
            continue
        post = np.linalg.inv(Ci + np.asarray(inf, dtype=np.float64).reshape(p, p))
        s = math.sqrt(max(float(np.linalg.eigvalsh(0.5 * (post + post.T))[-1]), 0.0))
        if s < best_s:
            best, best_s = k, s
    if best < 0:
        raise ParameterError(f"all {len(candidates)} candidate stations have been visited")
    return best, best_s


def predicted_information(positions, directions, *, outlet, q, background, variance, v_detect, k):
    """Fisher information (3, 3), m^-2, that planned gates would add about a fitted outlet.

    For a sink ``-k q (x - x0) / |x - x0|**3`` plus the background ``U``, each planned gate at
    ``p`` measuring along ``e`` adds ``g g^T / variance`` with ``g = d(e . V)/d x0``, but only
    when its predicted component ``|e . V(p)|`` reaches ``v_detect`` (m/s): slower gates fall
    below the wall filter and measure nothing (the survey's UVP reports them invalid).

    Parameters
    ----------
    positions, directions : (n, 3) array_like
        Planned gate centres (m) and unit measurement directions, world frame.
    outlet : (3,) array_like
        The current fit's outlet, m.
    q : float
        Its flow rate, m^3/s.
    background : (3,) array_like
        The fitted background current, m/s.
    variance : float
        Predicted variance of one gate's component, (m/s)^2.
    v_detect : float
        Smallest component the chain measures, m/s.
    k : float
        The sink model's constant (1 / (2 pi) for a wall sink).
    """
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    e = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    d = p - np.asarray(outlet, dtype=np.float64).reshape(3)
    r = np.maximum(np.linalg.norm(d, axis=1), 2e-3)
    ed = np.einsum("ij,ij->i", e, d)
    m = -k * q * ed / r**3 + e @ np.asarray(background, dtype=np.float64).reshape(3)
    seen = np.isfinite(m) & (np.abs(m) >= float(v_detect))
    g = k * q * (e / r[:, None] ** 3 - 3.0 * ed[:, None] * d / r[:, None] ** 5)
    g = g[seen]
    return g.T @ g / positive("variance", variance, "(m/s)^2")


def farthest_opening(candidates, visited_xy) -> tuple[int, float]:
    """Index of the candidate (n, 2) farthest from every visited station (m, 2), and that distance (m)."""
    c = np.asarray(candidates, dtype=np.float64).reshape(-1, 2)
    v = np.asarray(visited_xy, dtype=np.float64).reshape(-1, 2)
    if v.size == 0:
        return 0, math.inf
    dist = np.min(np.linalg.norm(c[:, None, :] - v[None, :, :], axis=2), axis=1)
    j = int(np.argmax(dist))
    return j, float(dist[j])
