"""Real un0rick captures into run files: the ``.npz`` files the maker's library saves.

un0usb (kelu124/python-usb-un0rick, ``FpgaControl.save``) writes one ``.npz`` per
acquisition: ``signal`` (lines x 16384 volts, ``(2/1024) * ((word & 1023) - 512)``), ``t``
(microseconds at the nominal 64 Msps), the settings ``t_on``, ``t_off``, ``t_inter``,
``t_delay`` (the PONW, POFFW, INTERW, INITDEL registers, periods of 127.5 MHz), ``dac``
(DACOUT), ``gain`` (the 32 DACGAIN values of the TGC curve), ``doublerate`` (DRMODE),
``nblines``, the board's ``author`` and ``version`` registers, ``libversion`` and
``timestamp``.

Stages: :func:`capture_from_arrays` (arrays in, a checked :class:`Un0rickCapture` out:
the exact 10-bit codes), :func:`capture_record` (the capture as the record and stream
description :meth:`~acquisition.devices.un0rick.Un0rick.read` /
:meth:`~acquisition.devices.un0rick.Un0rick.describe` produce live), and
:func:`import_capture`, which writes them with the project's one recorder
(:class:`acquisition.recorder.Recorder`). ``rhinous import un0rick FILE.npz --out RUN``
is the command line (``fusion.cli.import_run``).
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FormatError
from ..records import Record
from .un0rick import FS, MAX_LINES, N_TGC, RAM_WORDS_PER_LINE, TIMING_CLOCK_HZ, un0rick_stream_description

__all__ = ["Un0rickCapture", "capture_from_arrays", "read_un0usb_npz", "capture_record", "import_capture",
           "SETTING_REGISTERS"]

#: un0usb setting name -> (register, largest value)
SETTING_REGISTERS = {"t_delay": ("INITDEL", 255), "t_on": ("PONW", 255), "t_off": ("POFFW", 255),
                     "t_inter": ("INTERW", 255), "doublerate": ("DRMODE", 1), "dac": ("DACOUT", 1023)}
_IDENTITY = {"author": 255, "version": 255, "nblines": MAX_LINES}
_TEXT = ("libversion", "timestamp", "nameFile")


@dataclass(frozen=True)
class Un0rickCapture:
    """One real un0rick acquisition.

    Attributes
    ----------
    codes : (n_lines, 16384) ndarray of uint16
        The 10-bit ADC codes (offset binary, 512 = 0 V).
    settings : dict
        ``t_on``, ``t_off``, ``t_inter``, ``t_delay`` (timing-clock periods of 1/127.5 MHz),
        ``dac`` (DACOUT code), ``gain`` (32 DACGAIN codes), ``doublerate`` (0/1),
        ``nblines``, ``author``, ``version`` (ints), and ``libversion``, ``timestamp``,
        ``nameFile`` (text) where the file has them.
    """

    codes: np.ndarray
    settings: dict

    @property
    def n_lines(self) -> int:
        return int(self.codes.shape[0])


def _int_setting(arrays, key: str, hi: int, where: str) -> int:
    if key not in arrays:
        raise FormatError(f"{where} has no {key!r}; an un0usb capture holds signal, t_on, t_off, t_inter, "
                          "t_delay, dac, gain, doublerate, nblines, author, version")
    v = np.asarray(arrays[key])
    if v.shape != () or v.dtype.kind not in "iub" or not 0 <= int(v) <= hi:
        raise FormatError(f"{where}: {key} = {v.tolist()!r} must be an integer in [0, {hi}]")
    return int(v)


def capture_from_arrays(arrays, *, where: str = "capture") -> Un0rickCapture:
    """Check an un0usb capture and recover its exact ADC codes.

    Parameters
    ----------
    arrays : mapping of str to array_like
        The arrays of an un0usb ``.npz`` (see the module docstring).
    where : str
        Names the input in error messages (the file name).

    Returns
    -------
    Un0rickCapture

    Raises
    ------
    FormatError
        A missing array, a setting outside its register's range, a signal of the wrong
        shape, or volts that are not exactly ``(code - 512) / 512`` of a code 0..1023.
    """
    s = {k: _int_setting(arrays, k, hi, where) for k, (_, hi) in SETTING_REGISTERS.items()}
    s.update({k: _int_setting(arrays, k, hi, where) for k, hi in _IDENTITY.items()})
    if s["nblines"] < 1:
        raise FormatError(f"{where}: nblines = 0 must be in [1, {MAX_LINES}]")
    if "gain" not in arrays or "signal" not in arrays:
        raise FormatError(f"{where} has no {'gain' if 'gain' not in arrays else 'signal'!r} array")
    gain = np.asarray(arrays["gain"])
    if gain.shape != (N_TGC,) or gain.dtype.kind not in "iu" or gain.min() < 0 or gain.max() > 1023:
        raise FormatError(f"{where}: gain must be {N_TGC} integers in [0, 1023] (DACGAIN), got shape "
                          f"{gain.shape} {gain.dtype} spanning [{gain.min()}, {gain.max()}]")
    s["gain"] = [int(g) for g in gain]
    for k in _TEXT:
        if k in arrays:
            s[k] = str(np.asarray(arrays[k]))
    sig = np.asarray(arrays["signal"])
    if sig.shape != (s["nblines"], RAM_WORDS_PER_LINE) or sig.dtype.kind != "f":
        raise FormatError(f"{where}: signal has shape {sig.shape} ({sig.dtype}); nblines = {s['nblines']} "
                          f"needs float volts of shape ({s['nblines']}, {RAM_WORDS_PER_LINE})")
    c = sig.astype(np.float64) * 512.0 + 512.0
    bad = ~np.isfinite(c) | (c != np.rint(c)) | (c < 0) | (c > 1023)
    if bad.any():
        i = np.unravel_index(int(np.argmax(bad)), bad.shape)
        raise FormatError(f"{where}: signal[{i[0]}, {i[1]}] = {float(sig[i])!r} V is not (code - 512) / 512 of a "
                          f"10-bit code in [0, 1023] ({int(bad.sum())} such samples)")
    return Un0rickCapture(np.rint(c).astype(np.uint16), s)


def read_un0usb_npz(path: os.PathLike) -> Un0rickCapture:
    """Load an un0usb ``.npz`` (no pickle) and check it with :func:`capture_from_arrays`."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise FormatError(f"{p} does not exist") from None
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise FormatError(f"{p} is not an un0usb .npz capture: {exc}") from None
    return capture_from_arrays(arrays, where=str(p))


def capture_record(capture: Un0rickCapture, *, stream: str = "rf", seq: int = 0, c: float | None = None,
                   f0: float | None = None, probe: str | None = None) -> tuple[dict, Record]:
    """The capture as an un0rick stream description and record, as the live driver makes them.

    Parameters
    ----------
    capture : Un0rickCapture
    stream : str
        Stream name (default ``"rf"``, the name ``rhinous export-uff`` and ``uvp`` read).
    seq : int
        Sequence number of the record.
    c, f0, probe : optional
        Speed of sound (m/s), transmit centre frequency (Hz) and probe name, which the
        file does not hold (None: not stated; ``export_uff`` needs ``c``).

    Returns
    -------
    description : dict
        ``Recorder.add_stream`` keywords (RF stream schema: fs 63.75 MHz, n_channels = lines).
    record : Record
        Payload: the (n_lines, 16384) codes; metadata: ``fs_hz``, ``timing_clock_hz``,
        ``registers`` (INITDEL, PONW, POFFW, INTERW, DRMODE, DACOUT, DACGAIN as the driver's
        ``read()`` states them), ``author``, ``version`` and the un0usb ``settings``.
        ``t_host_ns`` is 0: the file keeps the wall-clock ``timestamp`` only.
    """
    s = capture.settings
    regs = {reg: [s[key]] for key, (reg, _) in SETTING_REGISTERS.items()}
    regs["DACGAIN"] = list(s["gain"])
    meta = {"fs_hz": FS, "timing_clock_hz": TIMING_CLOCK_HZ, "registers": regs, "author": s["author"],
            "version": s["version"], "settings": dict(s)}
    return (un0rick_stream_description(capture.n_lines, stream=stream, c=c, f0=f0, probe=probe),
            Record(stream, seq, 0, None, capture.codes, meta))


def import_capture(path: os.PathLike, out: os.PathLike, *, stream: str = "rf", c: float | None = None,
                   f0: float | None = None, probe: str | None = None):
    """Write an un0usb capture as a run directory ``out`` (journal + ``run.h5``).

    Parameters
    ----------
    path : path
        The un0usb ``.npz``.
    out : path
        Run directory to create; must not be the input, nor hold a run already.
    stream : str
        RF stream name (default ``"rf"``).
    c, f0, probe : optional
        See :func:`capture_record`.

    Returns
    -------
    acquisition.runfile.RunReport
        The recorder's report (``out/run.h5``).
    """
    from ..recorder import Recorder

    src, dst = Path(path), Path(out)
    cap = read_un0usb_npz(src)
    if dst.exists() and (not dst.is_dir() or any(dst.iterdir())):
        raise FormatError(f"out = {dst} exists and is not an empty directory; give a new run directory "
                          "(the import never overwrites)")
    desc, rec = capture_record(cap, stream=stream, c=c, f0=f0, probe=probe)
    meta = {"command": "import un0rick", "device": "un0rick", "source_file": str(src),
            "source_format": "un0usb FpgaControl.save .npz", "fs_hz": FS, "timing_clock_hz": TIMING_CLOCK_HZ,
            "settings": cap.settings}
    recorder = Recorder(dst, metadata=meta)
    try:
        recorder.add_stream(stream, **desc)
        recorder.append(rec)
    except BaseException:
        recorder.close(finalize=False)
        raise
    return recorder.close()
