"""Processing of a survey recording: read the run file, align the streams, UVP + TFM, fusion products.

(About 810 lines: it holds the stages of ``rhinous process`` in the order they run, each a
function of the typed records of :mod:`fusion.stages`; alignment lives in
:mod:`fusion.alignment` (re-exported here) and the products are written by
:mod:`fusion.products`. The leak stage's placement, measurement model and summary (about 250
lines) are the next to move, into ``fusion/leak/``, when the debris issue rewrites its stage.)

Stages, each a function of arrays and records (the run file is read once, by
:func:`read_recording`):

1. :func:`read_recording` -> :class:`acquisition.runfile.Recording`: every stream's host /
   device times, metadata and stream attributes (the RF ones with their
   :class:`acquisition.RFStreamInfo`); payloads stay in the file until a stage asks for them. A
   stream the processing needs and the file lacks is refused
   (:class:`fusion.timebase.MissingStreamError`).
2. :func:`align` -> :class:`Alignment`: the pulser clock fitted onto the host clock
   (:func:`fusion.timebase.fit_clock`, lower envelope), the VO latency against the wheel
   odometry by cross-correlating the shared motion (:func:`fusion.timebase.estimate_latency`),
   the base pose fused from VO and wheel-odometry increments with an RTS smoother
   (:func:`fusion.estimation.fuse_base_pose`), the roller depth filtered and cross-checked
   against the drum (:func:`fusion.estimation.filter_depth`), the rotation-unit angle unwrapped.
3. :func:`sensor_poses` -> the pose, depth and angle (with variances) of every acquisition at
   its host time (a :class:`fusion.timebase.RigState`, or a :class:`~fusion.stages.Refusal`); acquisitions whose time falls outside a stream or inside a gap, or during
   which the sensor moved (which is what a clock offset between streams looks like: the survey
   stops to measure), are *refused* and listed with the reason, never placed.
4. :func:`process_uvp` (a :class:`ultrasound.uvp.LineProcessor` per line, run on its ensembles) and
   :func:`process_fmc` (:func:`ultrasound.imaging.tfm` per capture), in the sensor frame.
5. :func:`leak_map` (world-frame components through :class:`fusion.frames.FrameChain` with
   position covariance, :func:`fusion.leak.fit_sink`, :func:`fusion.leak.grid_flow`) and
   :func:`debris_products` (:func:`fusion.debris.debris_map`).

:func:`process_run` chains them, writes the products (``products.h5``, VTK, PNG) and returns
the summary; when the recording has a ``truth.npz`` beside it (a simulated survey), the
summary also holds the errors against the truth, for the estimated poses and for the exact
(true) poses.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from acquisition.progress import as_progress
from acquisition.runfile import Recording, StreamData, open_recording
from ultrasound.errors import DataError, ParameterError

from .alignment import Alignment, align, sensor_poses
from .stages import DebrisProducts, LeakMap, Refusal, Stopwatch, TFMImage, UVPLine
from .timebase import RigState

__all__ = ["Recording", "StreamData", "read_recording", "RF_REQUIRED", "Alignment", "align", "sensor_poses",
           "process_uvp", "uvp_ensemble", "process_fmc", "leak_map", "debris_products", "process_run", "REQUIRED",
           "DEFAULT_FRAMES", "Refusal", "UVPLine", "TFMImage", "LeakMap", "DebrisProducts"]

#: Streams the processing needs (the RF ones only when present: a run may hold flow or shape only).
REQUIRED = ("vo_pose", "wheel_odometry", "winch_depth", "sensor_yaw")
#: Frame chain of the demo rig.
DEFAULT_FRAMES = str(Path(__file__).resolve().parent / "configs" / "demo" / "frames.toml")

# ------------------------------------------------------------------------------ reading
#: RF schema attributes (acquisition.RFStreamInfo) each RF stream must state for the stages.
RF_REQUIRED = {"uvp_rf": ("c_m_s", "prf_hz"), "fmc": ("c_m_s",)}


def read_recording(path) -> Recording:
    """Open a run file (``run.h5`` or its run directory) and read every stream's times and metadata.

    The run is read through :func:`acquisition.runfile.open_recording`: RF streams carry their
    :class:`acquisition.RFStreamInfo` (``rec[name].rf``) and their ``attrs`` hold its names,
    for recordings written with the RF schema and before it alike.

    Raises
    ------
    acquisition.FormatError
        Not a readable run file, or an RF stream lacks an attribute of :data:`RF_REQUIRED`
        (named in the message).
    fusion.timebase.MissingStreamError
        One of :data:`REQUIRED` is absent, or neither ``uvp_rf`` nor ``fmc`` is present.

    Example
    -------
    >>> with read_recording("demo/run/run.h5") as rec:          # doctest: +SKIP
    ...     print(len(rec["uvp_rf"]), rec["uvp_rf"].rf.prf_hz)
    """
    from acquisition import FormatError

    from .timebase import MissingStreamError

    rec = open_recording(path)
    try:
        missing = rec.missing(*REQUIRED) or ([] if "uvp_rf" in rec or "fmc" in rec else ["uvp_rf"])
        if missing:
            raise MissingStreamError(f"{rec.path}: stream{'s' if len(missing) > 1 else ''} "
                                     f"{', '.join(map(repr, missing))} missing from the recording "
                                     f"(present: {', '.join(sorted(rec.streams)) or 'none'})")
        for name, need in RF_REQUIRED.items():
            if name in rec:
                where = f"{rec.path}: /streams/{name}"
                if rec[name].rf is None:
                    raise FormatError(f"{where}: RF stream attribute 'fs_hz' is missing (no RF stream schema)")
                rec[name].rf.require(*need, source=where)
        return rec
    except BaseException:
        rec.close()
        raise


# ------------------------------------------------------------------------------ sensor-frame stages
def _groups(sd: StreamData):
    acq = np.array([m.get("acq", -1) for m in sd.metadata])
    out = {}
    for i, a in enumerate(acq):
        out.setdefault(int(a), []).append(i)
    return out


def _probe(rec: Recording, sd: StreamData):
    from ultrasound.array import load_recorded_probe
    return load_recorded_probe(sd.attrs.get("probe", "rhinous-dual-4mhz"))


def uvp_ensemble(rf, meta, probe, processors, *, fs, prf, c, t0=0.0, backend="numba"):
    """One ensemble through the UVP chain: ``(MeasurementLine, LineResult)`` in the sensor frame.

    ``rf`` (n_pulses, 7, n_samples) float32 in simulator units (counts times the record's
    scale), ``meta`` the first record's metadata (``subarray``, ``theta``, ``line``), ``probe``
    the stream's probe; ``processors`` is a dict the caller keeps across ensembles (one
    :class:`ultrasound.uvp.LineProcessor` per distinct line and ensemble shape). The settings are
    the pipeline's: regression wall filter at 0.45 PRF / n_pulses, no dealiasing. Used by
    :func:`process_uvp` and by a survey that maps the flow while it goes (the adaptive plan).
    Returns ``(line, result, settings)``.
    """
    from ultrasound.uvp import LineProcessor, MeasurementLine, UVPSettings
    ln = meta["line"]
    key = (meta["subarray"], meta["theta"], ln["first_gate"], ln["gate_spacing"], ln["gate_length"], ln["n_gates"],
           rf.shape)
    if key not in processors:
        line = MeasurementLine(probe.subarray(meta["subarray"]), theta=meta["theta"], first_gate=ln["first_gate"],
                               gate_spacing=ln["gate_spacing"], gate_length=ln["gate_length"], n_gates=ln["n_gates"])
        n_p = rf.shape[0]
        settings = UVPSettings(prf=prf, c=c, fs=fs, t0=t0, cutoff=max(1.0, 0.45 * prf / n_p), backend=backend)
        processors[key] = LineProcessor(line, settings, n_samples=rf.shape[2], n_pulses=n_p)
    proc = processors[key]
    return proc.line, proc(rf), proc.settings


def process_uvp(rec: Recording, al: Alignment, *, backend: str = "numba", progress=None) -> list:
    """Run the UVP chain on every ensemble of ``uvp_rf``.

    ``progress`` (:class:`acquisition.progress.Progress`, a ``callback(message)`` or None)
    counts the ensembles.

    Returns a list with a :class:`~fusion.stages.UVPLine` per ensemble (sensor frame), or a
    :class:`~fusion.stages.Refusal` for an ensemble that lost pulses or whose pulse times are
    not uniform at the PRF.

    Each distinct line (sub-array, steering, gates) and ensemble shape is set up once as a
    :class:`ultrasound.uvp.LineProcessor` (the measurement-volume sensitivities are most of a
    line's cost) and run on every ensemble of it: the same results as
    :func:`ultrasound.uvp.process_line` with these settings (regression wall filter, no
    dealiasing) within the documented compiled-kernel tolerance (docs/install.md). A NaN or inf
    is refused (DataError) only where a gate reads it.
    """
    if "uvp_rf" not in rec:
        return []
    sd = rec["uvp_rf"]
    probe = _probe(rec, sd)
    fs, prf, c = sd.attrs["fs_hz"], sd.attrs["prf_hz"], sd.attrs["c_m_s"]
    t0 = sd.attrs.get("t0_s", 0.0)
    out = []
    processors = {}
    groups = sorted(_groups(sd).items())
    for acq, idx in as_progress(progress).iter(groups, "UVP ensembles", unit="ensemble"):
        meta = [sd.metadata[i] for i in idx]
        m0 = meta[0]
        n_exp = int(m0.get("n_pulses", len(idx)))
        pulses = [m["pulse"] for m in meta]
        if len(idx) != n_exp or pulses != list(range(n_exp)):
            out.append(Refusal(acq, f"ensemble {acq} has {len(idx)} of {n_exp} pulses "
                               "(records lost or out of order): refused"))
            continue
        td = sd.t_device[idx]
        if np.any(np.abs(np.diff(td) - 1.0 / prf) > 0.05 / prf):
            out.append(Refusal(acq, f"ensemble {acq}: pulse times are not uniform at the PRF"))
            continue
        rf = sd.payload(slice(idx[0], idx[-1] + 1)).astype(np.float32)
        rf *= np.array([m["scale"] for m in meta], np.float32)[:, None, None]
        line, res, settings = uvp_ensemble(rf, m0, probe, processors, fs=fs, prf=prf, c=c, t0=t0, backend=backend)
        t_mid = al.clock.to_host_ns(td[len(td) // 2]) if al.clock is not None else sd.t_host_ns[idx[len(idx) // 2]]
        out.append(UVPLine(acq=acq, t_ns=int(t_mid), line=line, result=res, subarray=m0["subarray"],
                           station=m0.get("station", -1), settings=settings, n_pulses=int(rf.shape[0])))
    return out


def process_fmc(rec: Recording, al: Alignment, *, backend: str = "numba", lateral_step=None,
                depth_step=None, half_width=None, progress=None) -> list:
    """TFM (envelope, coherence-weighted) of every full-matrix capture of ``fmc``.

    The image spans ``half_width`` m either side of the sub-array centre (default the stream's
    ``image_half_width_m``, else 12 mm: about the 17.5 mm aperture, beyond which the sparse
    7-element array's side and grating lobes of a bright echo dominate) and the recorded ranges.
    ``progress`` (as :func:`process_uvp`) counts the captures.

    Returns a list of :class:`~fusion.stages.TFMImage` (``image`` (n_depth, n_lateral),
    ``grid`` (n_depth, n_lateral, 3) sensor-frame pixel positions, m).
    """
    from ultrasound.imaging import tfm

    if "fmc" not in rec:
        return []
    sd = rec["fmc"]
    probe = _probe(rec, sd)
    fs, c, t0 = sd.attrs["fs_hz"], sd.attrs["c_m_s"], sd.attrs.get("t0_s", 0.0)
    n = sd.view.data.shape[-1]
    out = []
    for i, m in as_progress(progress).iter(list(enumerate(sd.metadata)), "TFM images", unit="capture"):
        sub = probe.subarray(m["subarray"])
        lam = sub.wavelength(c)
        r_lo = max(0.005, c * t0 / 2 + 2e-3)
        r_hi = c * (t0 + n / fs) / 2 - 3e-3
        hw = float(half_width if half_width is not None else sd.attrs.get("image_half_width_m", 0.012))
        lat = np.arange(-hw, hw + 1e-12, lateral_step or lam / 2)
        dep = np.arange(r_lo, r_hi, depth_step or lam / 4)
        grid = sub.plane_grid(lat, dep)
        data = sd.payload(i).astype(np.float32) * np.float32(m["scale"])
        env = tfm(data, sub, grid, c=c, fs=fs, t0=t0, envelope=True, coherence=True, backend=backend)
        t = al.clock.to_host_ns(sd.t_device[i]) if al.clock is not None else sd.t_host_ns[i]
        out.append(TFMImage(acq=int(m.get("acq", i)), t_ns=int(t), subarray=m["subarray"], image=env, grid=grid,
                            station=m.get("station", -1), slab=float(sd.attrs.get("slab_m", 1.5e-3))))
    return out


# ------------------------------------------------------------------------------ world-frame products
def _place(chain, items, poses):
    """Pair sensor-frame items with their :class:`RigState`; split off the refused ones."""
    placed, refused = [], []
    for it, ps in zip(items, poses):
        if isinstance(ps, Refusal):
            refused.append(Refusal(it.acq, ps.reason))
        else:
            placed.append((it, ps))
    return placed, refused


def _shared_pose_errors(chain, lines, *, rank_tol=1e-8):
    """First-order loadings (:class:`fusion.leak.SharedErrors`) of the rig's errors on the rows.

    ``lines``: ``(LeakData, RigState, t_ns)`` per placed line, in the row order of their
    concatenation. The base pose comes from increments only (VO and wheel odometry, no
    absolute fix), so its error is a random walk along the drive: between consecutive
    acquisitions ``e_b = F e_a + w`` with ``F`` the SE(2) transport of a pose error from
    pose ``a`` to pose ``b`` and ``Cov w = S_b - F Cov(e_a) F^T`` (clipped at 0): acquisitions
    made while the robot stands still share one base error, and those of nearby stations are
    strongly correlated. The joint covariance of the base errors of all acquisitions is
    factored (eigen-directions above ``rank_tol`` of the largest) into shared sources; each
    row's loading is its base-pose Jacobian (:meth:`fusion.frames.FrameChain.jacobian`) times
    that factor. The depth error is shared by consecutive acquisitions at the same depth
    (the cable stood still; within 3 sigma), the rotation-unit angle error is per
    acquisition.
    """
    from .leak import shared_errors

    order = sorted(range(len(lines)), key=lambda i: lines[i][2])
    n_a = len(lines)
    # joint covariance of the base errors (x, y, theta) at the acquisitions, in time order
    S = [np.asarray(lines[i][1].pose_cov, dtype=np.float64) for i in order]
    P = [np.asarray(lines[i][1].pose, dtype=np.float64) for i in order]
    big = np.zeros((3 * n_a, 3 * n_a))
    big[:3, :3] = S[0]
    for k in range(1, n_a):
        F = np.array([[1.0, 0.0, -(P[k][1] - P[k - 1][1])], [0.0, 1.0, P[k][0] - P[k - 1][0]], [0.0, 0.0, 1.0]])
        prev = big[:3 * k, 3 * (k - 1):3 * k]                 # Cov(e_j, e_{k-1}), j < k
        carried = F @ prev[3 * (k - 1):] @ F.T
        lam, u = np.linalg.eigh(0.5 * (S[k] + S[k].T) - carried)
        big[:3 * k, 3 * k:3 * k + 3] = prev @ F.T
        big[3 * k:3 * k + 3, :3 * k] = (prev @ F.T).T
        big[3 * k:3 * k + 3, 3 * k:3 * k + 3] = carried + (u * np.maximum(lam, 0.0)) @ u.T
    lam, u = np.linalg.eigh(0.5 * (big + big.T))
    keep = lam > rank_tol * max(float(lam[-1]), 1e-300)
    B = u[:, keep] * np.sqrt(lam[keep])                      # big ~ B B^T
    r = B.shape[1]
    # depth sources: runs of consecutive acquisitions at one depth
    dep_src = np.zeros(n_a, dtype=np.int64)
    d_first, cur = None, -1
    for k, i in enumerate(order):
        d, sd = float(lines[i][1].depth), math.sqrt(float(lines[i][1].depth_var))
        if d_first is None or abs(d - d_first) > max(3.0 * sd, 1e-6):
            cur += 1
            d_first = d
        dep_src[k] = cur
    n_dep = cur + 1
    cols, loads = [None] * n_a, [None] * n_a
    for k, i in enumerate(order):
        data, ps = lines[i][0], lines[i][1]
        pose, depth, angle = ps.pose, ps.depth, ps.angle
        J = chain.jacobian(chain.to_sensor(data.positions, pose, depth, angle), pose, depth, angle)
        loads[i] = np.concatenate([J[:, :, :3] @ B[3 * k:3 * k + 3],
                                   J[:, :, 3:4] * math.sqrt(float(ps.depth_var)),
                                   J[:, :, 4:5] * math.sqrt(float(ps.angle_var))], axis=2)
        c = np.concatenate([np.arange(r), [r + dep_src[k], r + n_dep + k]])
        cols[i] = np.broadcast_to(c, (data.n, c.size))
    return shared_errors(np.concatenate(cols), np.concatenate(loads), r + n_dep + n_a)


#: Prior standard deviation (m/s) of each component of the background current in the leak map:
#: ten times the pump's return current of the thesis's tank (1 mm/s) and twice the largest the
#: coverage benchmark draws. Components no beam sees stay at 0 with this sigma and are reported
#: unconstrained; with 0.1 m/s the vertical-only beams of the quick survey let U_x run to -0.2 m/s
#: through the beams' small tilts and pull the outlet onto the search box's boundary.
BACKGROUND_SIGMA = 0.01
#: Relative uncertainty of the sink model for a UVP gate (``fusion.leak.FitOptions.model_error``),
#: left after the chain's measurement model (``measurement="chain"``). Full demo (64 pulses),
#: exact poses: 0 finds a spurious second outlet (top-view Mahalanobis 6.1, chi2/dof 1.8); 0.05:
#: 0.21 mm, Mahalanobis 0.85 top view / 1.23 in 3-D; 0.15: 0.14 mm, 0.36 / 0.52, chi2/dof 0.04
#: (conservative there). The quick survey's steered lines need 0.15: with 0.05 an off-centre
#: survey finds a spurious second outlet and its U_z is 12.8 sigma off (docs/leak_map.md).
MODEL_ERROR = 0.15
#: A found outlet farther than this (m) from a true one is not that outlet (summary matching).
MATCH_RADIUS = 0.1
#: Refits of the leak map with the UVP chain's measurement model evaluated at the previous fit.
CHAIN_PASSES = 2


def leak_map(uvp, poses, chain, *, component="principal", model="wall", level=0.01, progress=None,
             pose_errors="shared", max_outlets=3, measurement="chain", tank=None, floor_z=None):
    """World-frame components of every placed UVP line, the outlet fit and the gridded field.

    Parameters
    ----------
    uvp : list of UVPLine
        From :func:`process_uvp`, without its refusals.
    poses : list of RigState or Refusal
        One entry per ``uvp`` item (:func:`sensor_poses`).
    chain : fusion.frames.FrameChain
    component : {"principal", "axial"}
        Which measured component goes into the fit (the sparse seed probe determines the
        principal one; see ``docs/uvp.md``).
    model : {"wall", "point"}
    progress : acquisition.progress.Progress or callable, optional
        Counts the lines placed in the world frame, then says the fit.
    pose_errors : {"shared", "per_acquisition"}
        How the rig's position errors enter the fit. ``"shared"``: as the errors of the base
        pose, depth and rotation angle they are, with each gate's first-order lever arm; one
        base error for the acquisitions of a stop, correlated along the drive
        (:func:`_shared_pose_errors`). ``"per_acquisition"``: one independent translation per
        acquisition (its gates' mean position covariance) plus per-gate effective variance;
        it understates the outlet covariance when many acquisitions share one stop (the full
        demo: 16 per station; see ``docs/leak_map.md``).
    max_outlets : int
        The most outlets :func:`fusion.leak.count_outlets` looks for (0 to 3; its rule decides
        how many the data support).
    measurement : {"chain", "point"}
        What a gate is taken to read. ``"point"``: the field at its centroid along its principal
        direction. ``"chain"`` (default): that plus what the UVP chain adds in the fitted field
        (:func:`ultrasound.uvp.expected_principal`: the measurement volume through the wall
        filter, which reads the slow flows of a leak up to 2 x high across a wide beam), refit
        :data:`CHAIN_PASSES` times (``LeakMap.correction``).
    tank : ((x0, y0), (x1, y1)) array_like, optional
        The vessel's floor footprint in the world frame, m: the outlets are searched over it
        (x, y; z over the gates' extent grown by half, as without it). Without it the search
        box is the gates' extent grown by half in every axis (:func:`fusion.leak.fit_sink`),
        which on a survey that has not surrounded the outlet reaches past the walls: a
        one-outlet fit of 743 L/min outside the tank was the lowest cost there.
    floor_z : float, optional
        World z of the vessel's floor, m: with ``model="wall"`` the outlets lie on it (two
        position parameters each, :func:`fusion.leak.fit_sink`'s ``wall``). Without it an
        outlet's z is free, and Q trades off against it: a survey that has not surrounded the
        outlet put it 31 mm under the floor at twice its flow (at the search box's boundary,
        so not counted), where on the floor it is found 17 mm off at 14.8 +- 1.0 L/min.

    Returns
    -------
    LeakMap
        ``data``, ``fit``, ``grid``, ``refused`` (the lines that could not be placed) and
        ``no_flow`` (placed lines without a single valid gate); when no line has a valid gate,
        ``fit`` is None: no outlet.
    """
    from .leak import FitOptions, concat, count_outlets, from_line_result, grid_flow
    from .leak.fit import default_search

    if pose_errors not in ("shared", "per_acquisition"):
        raise ParameterError(f"pose_errors = {pose_errors!r}; choose 'shared' or 'per_acquisition'")
    if measurement not in ("chain", "point"):
        raise ParameterError(f"measurement = {measurement!r}; choose 'chain' or 'point'")
    placed, refused = _place(chain, uvp, poses)
    if not placed:
        raise DataError("no UVP acquisition could be placed in the world: "
                        + "; ".join(f"{r.acq}: {r.reason}" for r in refused[:3]))
    datas, lines, frames, no_flow = [], [], [], []
    prog = as_progress(progress)
    for it, ps in prog.iter(placed, "leak map: lines to the world frame", unit="line"):
        res = it.result
        origin, R = chain.sensor_pose(ps.pose, ps.depth, ps.angle)
        _, cov = chain.place(res.centroids, ps)
        try:
            datas.append(from_line_result(res, R, origin, position_cov=cov, group=it.acq, component=component))
            lines.append((datas[-1], ps, it.t_ns))
            frames.append((it, np.asarray(origin), np.asarray(R)))
        except DataError:
            no_flow.append(it.acq)               # every gate invalid: noise, no measurable flow
    if not datas:
        # placed, but no gate saw a flow (all channels incoherent): there is no outlet to find
        return LeakMap(None, None, None, refused, no_flow)
    data = concat(datas)
    search = None
    if tank is not None:
        fp = np.asarray(tank, dtype=np.float64)
        if fp.shape != (2, 2) or not np.all(np.isfinite(fp)) or np.any(fp[1] <= fp[0]):
            raise ParameterError(f"tank must be ((x0, y0), (x1, y1)) in m with x0 < x1, y0 < y1; got {tank!r}")
        search = default_search(data)
        search[:, :2] = fp
    wall = None
    if floor_z is not None and model == "wall":
        fz = float(floor_z)
        if not math.isfinite(fz):
            raise ParameterError(f"floor_z = {floor_z!r} must be a finite world z, m")
        wall = ((0.0, 0.0, fz), (0.0, 0.0, 1.0))
    shared = _shared_pose_errors(chain, lines) if pose_errors == "shared" else None
    prog.log(f"leak map: counting and fitting outlets (0 to {max_outlets}) to {len(datas)} lines")

    def count_on(d):
        return count_outlets(d, max_outlets=max_outlets, model=model, wall=wall, level=level, shared=shared,
                             search=search,
                             background_sigma=BACKGROUND_SIGMA, options=FitOptions(model_error=MODEL_ERROR))

    count = count_on(data)
    correction = np.zeros(data.n)
    for _ in range(CHAIN_PASSES if measurement == "chain" else 0):
        if not count.fit.outlets:
            break
        prog.log("leak map: what the UVP chain reads in the fitted field (measurement model), refit")
        correction = np.concatenate([_chain_correction(d, f, count.fit) for d, f in zip(datas, frames)])
        count = count_on(data._replace(values=data.values - correction))
    grid = grid_flow(data, 0.02, top_view=True)
    return LeakMap(data, count.fit, grid, refused, no_flow, count, correction)


def _chain_correction(data, frame, fit):
    """Per component row of one line's ``data``: what the UVP chain reads in ``fit``'s field
    (:func:`ultrasound.uvp.expected_principal`: the gate's measurement volume through the wall
    filter) minus the point model the fit uses (the field at the gate's centroid along its
    principal direction), m/s. ``frame`` is ``(UVPLine, origin, R)`` of the line's sensor pose;
    a line processed without its settings gets no correction."""
    from ultrasound.uvp import expected_principal

    from .leak import sink_velocity

    it, origin, R = frame
    if it.settings is None or not it.n_pulses:
        return np.zeros(data.n)
    bg = np.asarray(fit.background, dtype=np.float64)

    def v_sensor(p):
        w = np.asarray(p) @ R.T + origin
        v = np.broadcast_to(bg, w.shape).copy()
        for o in fit.outlets:
            v += sink_velocity(w, o.position, o.q, model=fit.model)
        return v @ R

    expected, _ = expected_principal(it.line, v_sensor, it.settings, n_pulses=it.n_pulses)
    g, res = data.gate, it.result
    return expected[g] - np.einsum("ij,ij->i", res.principal_direction[g], v_sensor(res.centroids[g]))


#: Isosurface level of the debris map as a fraction of the robust maximum: -10 dB. The sparse
#: seed probe (7 elements at 6.8 wavelengths pitch) leaves grating and side lobes of a bright
#: facet at -12 to -18 dB beside it even with the coherence factor; at the -20 dB default of
#: :func:`fusion.debris.surface_level` they become surface (5 mm accuracy 0.79 on the quick
#: survey, 0.98 at -10 dB with unchanged completeness).
LEVEL_FRACTION = 0.3


def debris_products(fmc, poses, chain, *, truth=None, c=None, views_truth=None, truth_mesh=None, spacing=1e-3,
                    level_fraction=LEVEL_FRACTION, progress=None):
    """Compound every placed TFM image into the world voxel grid; surface; scores against a truth.

    ``truth_mesh`` is ``(vertices, faces)`` of the truth (world frame, m): the primary scores,
    accuracy against its whole surface and completeness of its whole upward-facing surface
    (:func:`fusion.debris.surface_coverage`). ``truth`` is ``(points, normals)`` samples of the
    truth surface and ``views_truth`` the :class:`fusion.debris.View` of each image at its true
    pose: the secondary ``completeness_insonified``, of the part they insonify. All optional.
    ``progress`` (as :func:`leak_map`) counts the images placed, then says the compounding.
    """
    from .debris import debris_map, image_weight

    placed, refused = _place(chain, fmc, poses)
    if not placed:
        raise DataError("no TFM image could be placed in the world: "
                        + "; ".join(f"{r.acq}: {r.reason}" for r in refused[:3]))
    imgs, pix, w = [], [], []
    prog = as_progress(progress)
    for it, ps in prog.iter(placed, "debris map: images to the world frame", unit="image"):
        g = it.grid
        _, cov = chain.place(g[g.shape[0] // 2, g.shape[1] // 2], ps)
        imgs.append(it.image)
        pix.append(chain.to_world(g, ps.pose, ps.depth, ps.angle))
        w.append(image_weight(None, cov, resolution=spacing))
    views = None
    if views_truth is not None:
        placed_acq = {it.acq for it, _ in placed}
        views = [v for a, v in views_truth if a in placed_acq]
    prog.log(f"debris map: compounding {len(imgs)} images, surface, scores")
    m = debris_map(imgs, pix, w, spacing=spacing, truth=truth, truth_mesh=truth_mesh, views=views, c=c,
                   level_fraction=level_fraction)
    return DebrisProducts(m, refused, len(imgs))


# ------------------------------------------------------------------------------ the whole run
def _truth(run_dir: Path):
    f = run_dir / "truth.npz"
    if not f.exists():
        return None
    with np.load(f) as z:
        return {k: z[k] for k in z.files}


def _true_poses(truth, items):
    """Exact poses (:class:`RigState` as :func:`sensor_poses`, zero variances) of acquisitions from the truth."""
    index = {int(a): k for k, a in enumerate(truth["acq_index"])}
    out = []
    for it in items:
        k = index.get(int(it.acq))
        if k is None:
            out.append(Refusal(it.acq, "no truth for this acquisition"))
            continue
        out.append(RigState(t_ns=it.t_ns, pose=truth["acq_base"][k], pose_cov=np.eye(3) * 1e-14,
                            depth=float(truth["acq_cable"][k]), depth_var=1e-14, angle=float(truth["acq_yaw"][k]),
                            angle_var=1e-14))
    return out


def _outlet_summary(o) -> dict:
    return {"position_m": o.position.tolist(), "cov_m2": np.asarray(o.cov).tolist(), "q_m3_s": float(o.q),
            "q_l_min": float(o.q) * 6e4, "q_std_l_min": float(o.q_std) * 6e4, "z_q": float(o.z_q),
            "p_wald": float(o.p_wald), "sigma_axes_mm": (np.asarray(o.axes) * 1e3).tolist(),
            "sigma_xyz_mm": (np.sqrt(np.maximum(np.diag(o.cov), 0.0)) * 1e3).tolist(), "at_bound": bool(o.at_bound)}


def _against_truth(o, x, q=None) -> dict:
    err = o.position - x
    cxy = np.asarray(o.cov)[:2, :2]
    mxy = float(math.sqrt(max(err[:2] @ np.linalg.pinv(cxy, hermitian=True) @ err[:2], 0.0)))
    s = {"error_mm": float(np.linalg.norm(err) * 1e3), "error_xyz_mm": (err * 1e3).tolist(),
         "mahalanobis_3d": float(o.mahalanobis(x)), "mahalanobis_xy": mxy,
         # the top-view ellipse of the leak-map PNG: the x-y marginal at 2 sigma
         "within_2_sigma": bool(mxy <= 2.0)}
    if q is not None:
        s["q_error_l_min"] = float(o.q - q) * 6e4
    return s


def _fit_summary(fit, truth=None, count=None):
    """The leak summary: every outlet found (q descending) and, with a truth (``outlets`` (n, 3),
    ``outlet_q`` (n,), ``background``), each matched to a true outlet (least total distance; a pair
    farther apart than :data:`MATCH_RADIUS` is no match: a false outlet and a missed one).
    The flat keys (``outlet_m``, ``error_mm``, ...) repeat the strongest outlet's figures."""
    outs = list(fit.outlets)
    bstd = fit.background_std if fit.background_std is not None else np.full(3, np.nan)
    s = {"detected": bool(fit.detected and outs), "n_outlets": len(outs),
         "outlets": [_outlet_summary(o) for o in outs],
         "background_m_s": fit.background.tolist(), "background_std_m_s": np.asarray(bstd).tolist(),
         "background_constrained": [bool(v) for v in (fit.background_constrained
                                                      if fit.background_constrained is not None else [False] * 3)],
         "p_lr": float(fit.p_lr), "n_rows": int(fit.n_rows), "chi2_per_dof": float(fit.chi2 / max(fit.dof, 1))}
    if count is not None:
        s["count_reason"] = count.reason
        s["count_steps"] = [{"n_outlets": int(st.n_outlets), "p_lr": float(st.p_lr), "accepted": bool(st.accepted),
                             "reason": st.reason} for st in count.steps]
    if outs:
        s.update({"outlet_m": outs[0].position.tolist(), "q_m3_s": float(outs[0].q),
                  "q_l_min": float(outs[0].q) * 6e4, "q_std_l_min": float(outs[0].q_std) * 6e4,
                  "z_q": float(outs[0].z_q), "p_wald": float(outs[0].p_wald),
                  "sigma_axes_mm": s["outlets"][0]["sigma_axes_mm"], "sigma_xyz_mm": s["outlets"][0]["sigma_xyz_mm"]})
    if truth is not None:
        from scipy.optimize import linear_sum_assignment
        xs, qs = np.asarray(truth["outlets"]).reshape(-1, 3), np.asarray(truth["outlet_q"]).reshape(-1)
        bg = np.asarray(truth["background"], dtype=np.float64)
        s["truth"] = {"outlets": [{"position_m": x.tolist(), "q_l_min": float(q) * 6e4} for x, q in zip(xs, qs)],
                      "background_m_s": bg.tolist()}
        s["background_error_sigma"] = [float(abs(b - t) / sd) if sd > 0 else None
                                       for b, t, sd in zip(fit.background, bg, bstd)]
        missed = list(range(len(xs)))
        if outs and len(xs):
            D = np.linalg.norm(np.array([o.position for o in outs])[:, None, :] - xs[None], axis=2)
            rows, cols = linear_sum_assignment(D)
            for i, j in zip(rows, cols):
                if D[i, j] > MATCH_RADIUS:
                    continue               # not that outlet: a false one, and the true one missed
                s["outlets"][i].update({"truth_index": int(j), **_against_truth(outs[i], xs[j], qs[j])})
                missed.remove(int(j))
        s["missed_truth"] = missed
        s["false_outlets"] = [i for i, o in enumerate(s["outlets"]) if "truth_index" not in o]
        if outs and "truth_index" in s["outlets"][0]:
            o0 = s["outlets"][0]
            s.update({k: o0[k] for k in ("error_mm", "error_xyz_mm", "mahalanobis_3d", "mahalanobis_xy",
                                          "within_2_sigma")})
    return s


def _product_path(path, out) -> str:
    """How a product names a file: a shipped config by its package-relative name
    (``fusion/configs/demo/frames.toml``), a file inside ``out`` relative to ``out``, anything
    else as given. Products hold no machine paths of the install."""
    p, pkg = Path(path).resolve(), Path(__file__).resolve().parent
    for base, prefix in ((pkg, pkg.name + "/"), (Path(out).resolve(), "")):
        try:
            return prefix + p.relative_to(base).as_posix()
        except ValueError:
            pass
    return str(path)


#: The files a processed run may write into its output folder (with ``summary.json`` from the
#: command): what :func:`fusion.products.productset.product_set` checks before the stages run.
PRODUCT_FILES = ("products.h5", "leak_map.png", "leak_map_3d.png", "leak_gates.vtp", "leak_grid.vtp",
                 "leak_outlets.vtp", "debris_volume.vti", "debris_surface.vtp", "debris_surface.png",
                 "summary.json")


def process_run(run, out, *, frames=DEFAULT_FRAMES, backend: str = "numba", progress=None,
                exact_poses: bool = True, into=None) -> dict:
    """Process a recording end to end and write the products into ``out``.

    Parameters
    ----------
    run : path
        ``run.h5`` or its run directory (a ``truth.npz`` beside it enables the error figures).
    out : path
        Output folder: ``products.h5`` (leak map and debris map), ``leak_map.png``,
        ``leak_map_3d.png``, ``leak_gates.vtp``, ``leak_grid.vtp``, ``leak_outlets.vtp``, ``debris_volume.vti``, ``debris_surface.vtp``,
        ``debris_surface.png``.
    frames : str
        Frame-chain TOML (:func:`fusion.frames.load_frame_chain`).
    backend : {"numba", "numpy"}
    progress : acquisition.progress.Progress or callable, optional
        A bar per stage on a terminal, else one line per stage (:mod:`acquisition.progress`);
        a ``callback(message)`` gets the lines; None: silent.
    exact_poses : bool
        With a truth, also map the same sensor-frame results with the exact poses.
    into : path, optional
        The staging folder of a :func:`fusion.products.productset.product_set` the caller commits
        (with its own summary); products name files relative to ``out`` still. Default: a set of
        its own in ``out``, committed all-or-nothing when the processing ends (an existing folder
        that no products command made is refused if a product would replace a file in it).

    Returns
    -------
    dict
        The summary (also the ``process`` part of ``summary.json``).
    """
    from .frames import load_frame_chain

    if into is None:
        from .products.productset import product_set
        with product_set(out, command="process", names=PRODUCT_FILES) as ps:
            return process_run(run, out, frames=frames, backend=backend, progress=progress,
                               exact_poses=exact_poses, into=ps.folder)
    prog = as_progress(progress)
    say = prog.log
    out = Path(out)
    dst = Path(into)
    sw = Stopwatch()
    chain = load_frame_chain(frames)
    with sw("read"):
        rec = read_recording(run)
    summary = {"run": _product_path(rec.path, out), "frames": _product_path(frames, out)}
    c = next((float(rec[n].attrs["c_m_s"]) for n in ("fmc", "uvp_rf") if n in rec), None)
    truth = _truth(rec.path.parent)
    try:
        say(f"aligning {len(rec.streams)} streams ({', '.join(sorted(rec.streams))})")
        with sw("align"):
            al = align(rec)
        summary["alignment"] = {
            "pulser_clock": None if al.clock is None else {"offset_s": al.clock.offset, "drift": al.clock.drift,
                                                           "jitter_s": al.clock.residual_std},
            "vo_latency_s": None if al.vo_latency is None else al.vo_latency.lag,
            "drum_roller_disagreement": al.drum_disagreement}
        with sw("uvp"):
            uvp = process_uvp(rec, al, backend=backend, progress=prog)
        with sw("tfm"):
            fmc = process_fmc(rec, al, backend=backend, progress=prog)
    finally:
        rec.close()
    refused = [u for u in uvp if isinstance(u, Refusal)]
    uvp = [u for u in uvp if not isinstance(u, Refusal)]

    with sw("poses"):
        uvp_poses = sensor_poses(al, [u.t_ns for u in uvp])
        fmc_poses = sensor_poses(al, [f.t_ns for f in fmc])
    h5 = dst / "products.h5"
    h5_groups = []          # writers of the groups of products.h5: one new file at the end
    if uvp:
        with sw("leak_fit"):
            tank, floor_z, _ = _site(rec.metadata)
            lk = leak_map(uvp, uvp_poses, chain, progress=prog, tank=tank, floor_z=floor_z)
        refused += lk.refused
        n_lines = len(uvp) - len(lk.refused)
        if lk.fit is None:
            summary["leak"] = {"detected": False, "n_outlets": 0, "outlets": [], "lines": n_lines,
                               "lines_without_flow": len(lk.no_flow),
                               "reason": "no gate of any line measured a flow (all channels incoherent): no outlet"}
            if truth is not None:
                summary["leak"]["missed_truth"] = list(range(truth["outlets"].shape[0]))
        else:
            summary["leak"] = _fit_summary(lk.fit, truth, lk.count)
            summary["leak"]["lines"] = n_lines
            summary["leak"]["lines_without_flow"] = len(lk.no_flow)
            if truth is not None and exact_poses:
                say("leak map with the exact poses (truth)")
                ex = leak_map(uvp, _true_poses(truth, uvp), chain, tank=tank, floor_z=floor_z)
                if ex.fit is not None:
                    summary["leak_exact_poses"] = _fit_summary(ex.fit, truth, ex.count)
            with sw("leak_products"):
                track = al.base.values[:, :2] if al.base is not None else None
                summary["leak"]["renderer"] = _write_leak(dst, h5_groups, lk, truth, _site(rec.metadata), track,
                                                          _stations_xy(chain, uvp, uvp_poses))
    if fmc:
        with sw("debris"):
            tr = views = mesh = None
            if truth is not None:
                tr, views = _debris_truth(truth, fmc, chain, al)
                mesh = (truth["debris_vertices"], truth["debris_faces"])
            db = debris_products(fmc, fmc_poses, chain, truth=tr, c=c, views_truth=views, truth_mesh=mesh,
                                 progress=prog)
        summary["debris"] = _debris_summary(db)
        refused += db.refused
        if truth is not None and exact_poses:
            say("debris map with the exact poses (truth)")
            dx = debris_products(fmc, _true_poses(truth, fmc), chain, truth=tr, c=c, views_truth=views,
                                 truth_mesh=mesh)
            summary["debris_exact_poses"] = _debris_summary(dx)
        say(f"writing the debris products into {out}")
        with sw("debris_products"):
            from .products.debris import write_map_hdf5, write_surface_files, write_vti
            tank = None
            if truth is not None:
                tank = _tank_bounds(rec.metadata)
            write_vti(db.map.volume, dst / "debris_volume.vti")
            h5_groups.append(lambda f, m=db.map: write_map_hdf5(f, m))
            files = write_surface_files(dst, db.map, tank_bounds=tank, truth_points=None if tr is None else tr[0])
        summary["debris"]["renderer"] = files.get("renderer")
    if h5_groups:
        from .products.hdf5 import h5_target
        with h5_target(h5, "w") as f:
            for write in h5_groups:
                write(f)
            f.attrs["schema"] = "rhinous.products"
            f.attrs["schema_version"] = 1
            f.attrs["run"] = summary["run"]          # no machine paths in products
            f.attrs["summary_json"] = json.dumps(_jsonable(summary))
    summary["refused"] = [r.as_dict() for r in refused]
    summary["times_s"] = sw.times
    return _jsonable(summary)



def _tank_bounds(meta):
    sv = (meta.get("metadata") or {}).get("survey")
    if not sv:
        return None
    (sx, sy), (cx, cy) = sv["tank_size"], sv["tank_centre"]
    return (cx - sx / 2, cx + sx / 2, cy - sy / 2, cy + sy / 2, sv["floor_z"], 0.0)


def _debris_truth(truth, fmc, chain, al):
    """Truth surface samples and, per image, the View at its true pose (for the insonified part)."""
    from ultrasound.array import load_probe

    from .debris import View, truth_samples
    tp, tn = truth_samples(truth["debris_vertices"], truth["debris_faces"], spacing=1e-3)
    probe = load_probe(chain.probe_name)
    exact = _true_poses(truth, fmc)
    views = []
    for it, ps in zip(fmc, exact):
        if isinstance(ps, Refusal):
            continue
        origin, R = chain.sensor_pose(ps.pose, ps.depth, ps.angle)
        px = chain.to_world(it.grid, ps.pose, ps.depth, ps.angle)
        views.append((it.acq, View(probe.subarray(it.subarray), R, origin, px, it.slab)))
    return (tp, tn), views


def _debris_summary(db):
    s = db.map.summary()
    s["images"] = db.n_images
    return s


def _site(meta):
    """What the recording says about the site: the tank footprint ``[[x0, y0], [x1, y1]]`` (m), its
    floor z and the grating lattice (from a simulated survey's metadata; None where unknown)."""
    sv = (meta.get("metadata") or {}).get("survey")
    if not sv:
        return None, None, None
    (sx, sy), (cx, cy) = sv["tank_size"], sv["tank_centre"]
    tank = [[cx - sx / 2, cy - sy / 2], [cx + sx / 2, cy + sy / 2]]
    lattice = None
    plan = sv.get("plan")
    if plan:
        from robots.winch import load_winch_config
        _, _, lat = load_winch_config()
        lattice = dict(pitch=tuple(plan["lattice_pitch"]), origin=tuple(plan["lattice_origin"]),
                       opening=(lat.opening_x, lat.opening_y))
    return tank, float(sv["floor_z"]), lattice


def _stations_xy(chain, uvp, poses):
    """The sensor's world x-y at each station, in the order visited (mean over its acquisitions)."""
    by = {}
    for u, ps in zip(uvp, poses):
        if isinstance(ps, Refusal):
            continue
        origin, _ = chain.sensor_pose(ps.pose, ps.depth, ps.angle)
        by.setdefault(int(u.station), []).append(np.asarray(origin)[:2])
    return np.array([np.mean(by[k], axis=0) for k in sorted(by)]).reshape(-1, 2)


def _write_leak(out, h5_groups, lk, truth, site, track_xy, stations_xy):
    """The leak map's PNGs (top view, 3-D) and VTK files in ``out``; its HDF5 group's writer onto
    ``h5_groups``; returns the 3-D view's renderer."""
    from .products.leak import (save_leak_3d_png, save_leak_png, write_gates_vtp, write_grid_vtp, write_leak_hdf5,
                                write_outlets_vtp)
    tr = None if truth is None else {"outlets": truth["outlets"], "q": truth["outlet_q"],
                                     "background": truth["background"]}
    tank, floor_z, lattice = site
    save_leak_png(out / "leak_map.png", lk.grid, lk.data, lk.fit, truth=tr, tank=tank, lattice=lattice,
                  path_xy=track_xy, stations=stations_xy)
    renderer = save_leak_3d_png(out / "leak_map_3d.png", lk.data, lk.fit, truth=tr, tank=tank, floor_z=floor_z,
                                path_xy=track_xy, stations=stations_xy)
    write_gates_vtp(out / "leak_gates.vtp", lk.data)
    write_grid_vtp(out / "leak_grid.vtp", lk.grid)
    write_outlets_vtp(out / "leak_outlets.vtp", lk.fit, truth=tr)
    h5_groups.append(lambda f: write_leak_hdf5(f, lk.data, lk.grid, lk.fit, truth=tr))
    return renderer


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x
