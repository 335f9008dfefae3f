"""Export a run's 14-channel RF stream to USTB's ultrasound file format (UFF) with pyuff-ustb.

The export writes one ``ChannelData`` object (``/channel_data``) so that USTB (MATLAB)
and pyuff-ustb users can open the channel data. pyuff-ustb is an optional dependency
(``pip install pyuff-ustb``); it is imported only here.

Mapping (UFF uses z as the axial direction):

* UFF (x, y, z) = sensor (Y, Z, X): the upper sub-array lies along UFF x, the lower
  along UFF y, and both face +z (the sensor's range axis X);
* ``data`` is [time x channel x wave x frame]: one wave per shot of the device's
  transmit sequence (in order), one frame per complete cycle of the sequence; a
  trailing incomplete cycle is not exported;
* each wave is plane (``focus_range`` none) or spherical (focused at ``focus_range``),
  its steering angle as azimuth (upper sub-array, UFF x-z plane) or elevation (lower
  sub-array, UFF y-z plane); the elements that did not fire have apodization 0;
* RF counts are written as float32 counts; ``modulation_frequency`` is 0 (RF);
* the exact delay laws (s), the coordinate mapping and the run metadata are in the
  ``info`` string as JSON.

A single-element un0rick stream (``device`` ``"un0rick"``: live, or imported with
``rhinous import un0rick``) is written as one element at the origin, one plane wave
along +z and one frame per line (successive acquisitions), ADC codes as float32; the
speed of sound must be stated in the stream (``--c`` of the import).

UFF's writer does not roll back on error, so the file is written to a temporary name
(:func:`acquisition.files.atomic_path`) and renamed when complete.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ultrasound.errors import DataError, MissingExtraError

from .errors import FormatError
from .files import atomic_path
from .runfile import RUN_FILE_NAME, open_run

__all__ = ["export_uff"]


def _pyuff():
    try:
        import pyuff_ustb
    except ImportError:
        raise MissingExtraError("UFF export needs pyuff-ustb: pip install 'rhinous[uff]'") from None
    return pyuff_ustb


def _geometry(sensor) -> np.ndarray:
    """UFF probe geometry (7, 14): x, y, z (m), theta, phi (rad), width, height (m).

    The probe model has no element height; it is set to the element width (an assumption).
    """
    pos = sensor.positions                                # (14, 3) sensor frame
    uff_xyz = np.stack([pos[:, 1], pos[:, 2], pos[:, 0]], axis=0)
    widths = np.concatenate([np.full(sub.n_elements, sub.element_width if sub.element_width else sub.pitch)
                             for sub in (sensor.upper, sensor.lower)])
    zeros = np.zeros(len(widths))
    return np.vstack([uff_xyz, zeros, zeros, widths, widths])


def export_uff(run_path: os.PathLike, out: os.PathLike | None = None, *, stream: str = "rf",
               probe=None) -> dict:
    """Write the RF stream of a run file as a UFF ``ChannelData`` file.

    Parameters
    ----------
    run_path : path
        ``run.h5`` (or its run directory) recorded from the simulated device.
    out : path, optional
        Output ``.uff`` file (default: next to the run file, ``<stem>.uff``).
    stream : str
        The RF stream (default ``"rf"``); its attributes must describe the device.
    probe : str or path-like, optional
        The probe (TOML path or shipped name) instead of the one the recording names, which
        resolves only to a shipped probe (:func:`ultrasound.array.load_recorded_probe`).

    Returns
    -------
    dict
        ``out``, ``waves``, ``frames``, ``dropped_records`` (trailing incomplete cycle).

    Example
    -------
    >>> export_uff("runs/r1/run.h5")          # doctest: +SKIP
    {'out': 'runs/r1/run.uff', 'waves': 2, 'frames': 500, 'dropped_records': 0}
    """
    pyuff = _pyuff()
    from ultrasound.array import load_recorded_probe

    p = Path(run_path)
    if p.is_dir():
        p = p / RUN_FILE_NAME
    out = Path(out) if out is not None else p.with_suffix(".uff")
    with open_run(p) as run:
        if stream not in run:
            raise FormatError(f"{p} has no stream {stream!r}; streams: {run.streams}")
        view = run[stream]
        attrs = view.attrs
        if attrs.get("device") == "un0rick":
            return _export_single_element(pyuff, p, out, run, view, stream)
        rf = view.rf_info("prf_hz", "c_m_s", "probe")
        c, probe_name = rf.c_m_s, rf.probe
        try:
            laws = np.asarray(attrs["delay_laws_s"], dtype=np.float64)
            apods = np.asarray(attrs["apodization"], dtype=np.float64)
            shots = attrs["scene"]["shots"]
        except (KeyError, TypeError, ValueError) as exc:
            raise FormatError(f"{p}: /streams/{stream} attrs_json does not describe a simulated-array "
                              f"recording (missing {exc})") from None
        n_rec = len(view)
        n_waves = len(laws)
        n_frames = n_rec // n_waves
        if n_frames < 1:
            raise FormatError(f"{p}: stream {stream!r} holds {n_rec} records, fewer than one cycle of "
                              f"{n_waves} shots")
        data = view.read("data", slice(0, n_frames * n_waves)).astype(np.float32)
        seq = view.read("seq", slice(0, n_frames * n_waves))
        meta = run.metadata
    if data.ndim != 3 or data.shape[1] != 14:
        raise FormatError(f"{p}: stream {stream!r} records have shape {data.shape[1:]}; the dual-plane "
                          "export needs (14 channels, samples)")
    _refuse_non_finite(data, seq, p, stream)
    n_s = data.shape[-1]
    # (frame*wave, ch, t) -> (t, ch, wave, frame)
    cube = data.reshape(n_frames, n_waves, 14, n_s).transpose(3, 2, 1, 0)

    sensor = load_recorded_probe(probe_name, probe)
    probe = pyuff.Probe(geometry=_geometry(sensor), origin=pyuff.Point(distance=0.0, azimuth=0.0, elevation=0.0))
    waves = []
    for k, shot in enumerate(shots):
        theta = float(shot["theta"])
        fr = shot.get("focus_range")
        upper = shot["subarray"] in ("upper", "both")
        az, el = (theta, 0.0) if upper else (0.0, theta)
        if fr is None:
            front = pyuff.Wavefront.plane
            src = pyuff.Point(distance=np.inf, azimuth=az, elevation=el)
        else:
            front = pyuff.Wavefront.spherical
            src = pyuff.Point(distance=float(fr), azimuth=az, elevation=el)
        apo = pyuff.Apodization(probe=probe, window=pyuff.Window.none, apodization_vector=apods[k],
                                focus=None, sequence=[], f_number=np.array([1.0, 1.0]),
                                MLA=np.array(1), MLA_overlap=np.array(0), tilt=np.array([0.0, 0.0]),
                                minimum_aperture=np.array([1e-3, 1e-3]), maximum_aperture=np.array([10.0, 10.0]))
        waves.append(pyuff.Wave(wavefront=front, source=src, origin=pyuff.Point(distance=0.0, azimuth=0.0,
                                                                                 elevation=0.0),
                                apodization=apo, probe=probe, event=k + 1, delay=0.0, sound_speed=c))
    info = {"coordinates": "UFF (x, y, z) = rhinous sensor (Y, Z, X)", "delay_laws_s": laws.tolist(),
            "apodization": apods.tolist(), "units": "RF counts (int16 full scale 32767)", "run": meta,
            "source_file": str(p), "stream": stream}
    ch = pyuff.ChannelData(sampling_frequency=rf.fs_hz, initial_time=rf.t0_s,
                           sound_speed=c, modulation_frequency=0.0, sequence=waves, probe=probe, data=cube,
                           PRF=rf.prf_hz, N_active_elements=14,
                           pulse=pyuff.Pulse(center_frequency=float(sensor.upper.f0),
                                             fractional_bandwidth=float(sensor.upper.bandwidth),
                                             phase=0.0, waveform=np.zeros(0)),
                           name=f"rhinous {stream}", info=json.dumps(info), author="rhinous",
                           version="rhinous UFF export 1")
    with atomic_path(out) as tmp:
        ch.write(str(tmp), "channel_data", ignore_missing_compulsory_fields=True)
    return {"out": str(out), "waves": n_waves, "frames": n_frames, "dropped_records": n_rec - n_frames * n_waves}


def _refuse_non_finite(data: np.ndarray, seq: np.ndarray, path: Path, stream: str) -> None:
    """Refuse RF that holds NaN or inf (as stored, or out of float32 range), naming the first
    such record: a UFF file is read as measured data, so it must not carry them silently.

    Raises
    ------
    DataError
        Naming the record (index and sequence number) and how many of its samples are bad.
    """
    bad = ~np.isfinite(data.reshape(len(data), -1)).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        n_bad = int((~np.isfinite(data[i])).sum())
        raise DataError(f"{path}: stream {stream!r} record {i} (seq {int(seq[i])}) holds {n_bad} NaN/inf "
                        f"sample(s) of {data[i].size} ({int(bad.sum())} record(s) affected); UFF export needs "
                        "finite RF")


def _export_single_element(pyuff, p: Path, out: Path, run, view, stream: str) -> dict:
    """The un0rick case of :func:`export_uff`: (t, 1 channel, 1 wave, lines x records)."""
    try:
        rf = view.rf_info("c_m_s")
    except FormatError as exc:
        raise FormatError(f"{exc} (UFF needs the speed of sound: import with --c M_S)") from None
    data = view.read("data").astype(np.float32)                  # (records, lines, samples)
    if data.ndim != 3:
        raise FormatError(f"{p}: stream {stream!r} records have shape {data.shape[1:]}; the un0rick export "
                          "needs (lines, samples)")
    _refuse_non_finite(data, view.read("seq"), p, stream)
    n_rec, n_lines, n_s = data.shape
    cube = data.reshape(n_rec * n_lines, n_s).T[:, None, None, :]
    origin = pyuff.Point(distance=0.0, azimuth=0.0, elevation=0.0)
    probe = pyuff.Probe(geometry=np.zeros((7, 1)), origin=origin)
    apo = pyuff.Apodization(probe=probe, window=pyuff.Window.none, apodization_vector=np.ones(1),
                            focus=None, sequence=[], f_number=np.array([1.0, 1.0]),
                            MLA=np.array(1), MLA_overlap=np.array(0), tilt=np.array([0.0, 0.0]),
                            minimum_aperture=np.array([1e-3, 1e-3]), maximum_aperture=np.array([10.0, 10.0]))
    wave = pyuff.Wave(wavefront=pyuff.Wavefront.plane, source=pyuff.Point(distance=np.inf, azimuth=0.0,
                                                                          elevation=0.0),
                      origin=origin, apodization=apo, probe=probe, event=1, delay=0.0, sound_speed=rf.c_m_s)
    info = {"coordinates": "one element at the origin facing +z; element size unknown (geometry 0)",
            "frames": f"{n_rec} record(s) x {n_lines} line(s), successive acquisitions",
            "units": f"ADC counts (offset binary, full scale {rf.counts_full_scale}, 512 = 0 V)",
            "run": run.metadata, "source_file": str(p), "stream": stream}
    extra = {} if rf.f0_hz is None else {"pulse": pyuff.Pulse(center_frequency=float(rf.f0_hz),
                                                              fractional_bandwidth=0.0, phase=0.0,
                                                              waveform=np.zeros(0))}
    if rf.prf_hz is not None:
        extra["PRF"] = rf.prf_hz
    ch = pyuff.ChannelData(sampling_frequency=rf.fs_hz, initial_time=rf.t0_s, sound_speed=rf.c_m_s,
                           modulation_frequency=0.0, sequence=[wave], probe=probe, data=cube,
                           N_active_elements=1, name=f"rhinous {stream}", info=json.dumps(info),
                           author="rhinous", version="rhinous UFF export 1", **extra)
    with atomic_path(out) as tmp:
        ch.write(str(tmp), "channel_data", ignore_missing_compulsory_fields=True)
    return {"out": str(out), "waves": 1, "frames": n_rec * n_lines, "dropped_records": 0}
