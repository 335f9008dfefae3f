"""``rhinous acquire --device DEVICE (--url PORT | --emulate) --out RUN_DIR``: record a device into a
run directory (journal + ``run.h5``) with live rates; Ctrl-C stops cleanly.

Devices (:data:`fusion.cli._devices.DEVICES`): ``sim`` (the simulated array, ``--scene``),
``un0rick`` (A-scan lines), ``compactpulser`` (settings snapshots), ``hokuyo`` (scans),
``epos2`` (position / velocity / statusword samples). Every one goes through the same
:func:`acquisition.pump`, journal and HDF5 run file; ``--emulate`` swaps the port for the
device's emulator and changes nothing else.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from pathlib import Path

from acquisition.policy import ReconnectPolicy, pump
from acquisition.progress import QUIET_HELP, Progress
from acquisition.recorder import DEFAULT_FSYNC_EVERY, DEFAULT_FSYNC_INTERVAL, Recorder
from ultrasound.errors import ParameterError

from ._paths import usable_out


def _rates(state) -> str:
    """Per-stream rate, throughput and durable sequence number since the start (the bar's note)."""
    dt = max(time.monotonic() - state["t0"], 1e-9)
    return "  ".join(f"{n} {s['records'] / dt:.1f}/s {s['bytes'] / dt / 1e6:.2f} MB/s durable #{s['durable_seq']}"
                     for n, s in state["rec"].stats().items())


def run(args) -> int:
    """``rhinous acquire``: pump the device into the recorder until --records / --duration / Ctrl-C."""
    from ._devices import open_source

    usable_out(args.out, "dir")
    if args.records is None and args.duration is None:
        raise ParameterError("give --records N or --duration S")
    if args.records is not None and args.records < 1:
        raise ParameterError(f"--records {args.records} must be >= 1")
    if args.duration is not None and not 0 < args.duration < float("inf"):
        raise ParameterError(f"--duration {args.duration} s must be finite and > 0")
    _check_run_dir(args.out)
    policy = ReconnectPolicy(args.on_unplug)
    source = open_source(args)
    if source is None:
        return _run_sim(args, policy)
    try:
        rec = Recorder(args.out, fsync_every=args.fsync_every, fsync_interval=args.fsync_interval,
                       metadata={"command": "acquire", "device": args.device,
                                 "url": "emulated" if args.emulate else args.url, **source.metadata})
    except BaseException:
        source.open().close()
        raise
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    started = []

    def open_device():
        started.append(True)
        return source.open()

    try:
        rec.add_stream(source.stream, **source.desc)
        state = {"t0": time.monotonic(), "last": 0.0, "rec": rec}
        progress = Progress(quiet=args.quiet)
        name = "acquire" + ("" if args.records is not None else f" for {args.duration:g} s")
        with progress.stage(name, total=args.records, unit=source.unit) as bar:
            stats = pump(open_device, rec, source.stream, n_records=args.records, duration=args.duration,
                         policy=policy, stop=stop, on_record=_on_record(bar, progress, state))
    finally:
        try:
            if not started:          # failed before pump opened it: release the device held for describe
                source.open().close()
        finally:
            report = _finalise(rec, old, sys.exc_info()[1])
    print(report.summary())
    print(f"acquired {stats.records} {source.unit}s of {source.stream} from {args.device}"
          f"{' (emulated)' if args.emulate else ''}{' (interrupted)' if stop.is_set() else ''}"
          + (f", {stats.reconnects} reconnect(s)" if stats.reconnects else ""))
    return 0


FINALISING_NOTE = ("rhinous acquire: finishing the run file, please wait; the journal already holds every "
                   "acknowledged record (if this is killed, `rhinous recover RUN_DIR` finishes it)")


def _finalise(rec, old_handlers, failing=None):
    """Close the recorder (write ``run.h5``) with Ctrl-C and SIGTERM deferred, then restore
    ``old_handlers``.

    Parameters
    ----------
    rec : acquisition.recorder.Recorder
        The recorder to close.
    old_handlers : dict
        Signal number -> handler to reinstate once the run file is written.
    failing : BaseException, optional
        An error already on its way out (disk full, device lost). A second failure of the
        finalisation is then one line on stderr, not a second traceback, and None is returned:
        the journals keep every acknowledged record and ``rhinous recover`` finishes the run
        file once there is space.

    Returns
    -------
    report
        What :meth:`Recorder.close` returns (None when it failed while ``failing``).

    Notes
    -----
    A second Ctrl-C while the run file is being written used to raise KeyboardInterrupt inside
    the writer: a traceback and no ``run.h5``. Now it prints :data:`FINALISING_NOTE` once and
    finalising goes on; a SIGKILL still leaves the journal, which ``rhinous recover`` turns into
    the run file.
    """
    told = []

    def defer(signum, frame):
        if not told:
            told.append(signum)
            print(FINALISING_NOTE, file=sys.stderr, flush=True)

    for s in old_handlers:
        signal.signal(s, defer)
    try:
        if failing is None:
            return rec.close()
        try:
            rec.close()
        except Exception as exc:                      # the first error is the one that is raised
            print(f"rhinous acquire: {rec.run_dir / 'run.h5'} not written ({exc}); the journals keep every "
                  f"acknowledged record: `rhinous recover {rec.run_dir}` makes the run file once there is "
                  "space", file=sys.stderr)
        return None
    finally:
        for s, h in old_handlers.items():
            signal.signal(s, h)


def _check_run_dir(out) -> None:
    """The run directory must be new or empty: acquire never records into a folder it did not create."""
    from acquisition.errors import OutputError
    p = Path(out)
    if os.path.lexists(p) and not p.is_dir():
        raise OutputError(f"run directory {p} is a file; give a new --out")
    for anc in p.parents:
        if anc.exists() and not anc.is_dir():
            raise OutputError(f"run directory {p}: {anc} is a file, not a folder; give a new --out")
    if (p / "journal").exists():
        raise OutputError(f"{p} already holds a journal; use a new run directory (or `rhinous recover` to "
                          "convert it)")
    if p.is_dir() and any(p.iterdir()):
        raise OutputError(f"run directory {p} is not empty; give a new --out (rhinous acquire never records "
                          "into a folder it did not create)")


def _on_record(bar, progress, state):
    def on_record(r):
        bar.update()
        now = time.monotonic()
        if progress.bars and now - state["last"] >= 0.5:
            bar.note(_rates(state))
            state["last"] = now
    return on_record


def _run_sim(args, policy) -> int:
    """``--device sim``: the simulated array (and the scene's winch encoder)."""
    from acquisition.scene import load_scene
    from acquisition.simdevice import SimulatedArrayDevice, SimulatedEncoder

    scene = load_scene(args.scene or "demo-tank")
    overrides = {k: getattr(args, k) for k in ("prf", "fs", "n_samples", "gain_db")}
    dev = SimulatedArrayDevice(scene, realtime=args.realtime, **overrides)
    desc = dev.describe()
    rec = Recorder(args.out, fsync_every=args.fsync_every, fsync_interval=args.fsync_interval,
                   metadata={"command": "acquire", "device": args.device, "scene": scene.name,
                             "scene_file": scene.source})
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        rec.add_stream("rf", **desc)
        enc = None
        if scene.winch is not None:
            enc = SimulatedEncoder(**scene.winch)
            rec.add_stream("winch", **enc.describe())
        state = {"t0": time.monotonic(), "last": 0.0, "rec": rec, "enc_next": 0.0}
        progress = Progress(quiet=args.quiet)

        def open_device():
            dev.arm()
            return _NoClose(dev)

        name = "acquire" + ("" if args.records is not None else f" for {args.duration:g} s")
        with progress.stage(name, total=args.records, unit="pulse") as bar:
            def on_record(r):
                if enc is not None:
                    while state["enc_next"] <= r.t_device:
                        e = enc.read()
                        rec.record("winch", e.payload, t_device=e.t_device, t_host_ns=e.t_host_ns)
                        state["enc_next"] = (enc._k) / enc.rate
                bar.update()
                now = time.monotonic()
                if progress.bars and now - state["last"] >= 0.5:
                    bar.note(_rates(state))
                    state["last"] = now

            stats = pump(open_device, rec, "rf", n_records=args.records, duration=args.duration,
                         policy=policy, stop=stop, on_record=on_record)
    finally:
        try:
            dev.close()
        finally:
            report = _finalise(rec, old, sys.exc_info()[1])
    print(report.summary())
    print(f"acquired {stats.records} pulses{' (interrupted)' if stop.is_set() else ''}")
    return 0


class _NoClose:
    """Keep the simulated device (and its cached static echoes) across pump reconnects."""

    def __init__(self, dev):
        self.dev = dev

    def read(self, timeout):
        return self.dev.read(timeout)

    def close(self):
        self.dev.disarm()


def register(subparsers) -> None:
    """Add ``rhinous acquire`` to the command line."""
    from ._devices import DEVICES

    devices = "; ".join(f"{k}: {v[0]}" for k, v in DEVICES.items())
    p = subparsers.add_parser(
        "acquire", help="record from a device (real, emulated or simulated) into a run directory",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Record one device into a run directory (journal + run.h5, recoverable with\n"
                    "`rhinous recover`). Real devices take --url PORT: a serial port or pyserial URL\n"
                    "(/dev/ttyUSB0, COM3, loop://, socket://host:port), or an ftdi:// URL for un0rick and\n"
                    "EPOS2 USB. --emulate runs the same driver against the device's emulator instead.\n"
                    "`rhinous devices` lists the ports present.",
        epilog="examples:\n"
               "  rhinous acquire --device hokuyo --url /dev/ttyACM0 --duration 60 --out runs/lidar1\n"
               "  rhinous acquire --device un0rick --url ftdi://ftdi:2232h/2 --lines 4 --records 100 --out runs/a1\n"
               "  rhinous acquire --device compactpulser --url /dev/ttyUSB0 --voltage 200 --frequency 5e6 \\\n"
               "          --prf 1000 --period 1 --duration 600 --out runs/p1\n"
               "  rhinous acquire --device epos2 --emulate --records 100 --out runs/drive-emulated\n"
               "  rhinous acquire --device sim --scene demo-tank --records 1000 --out runs/sim1")
    p.add_argument("--device", default="sim", metavar="DEVICE",
                   help=f"device to acquire from (default sim): {devices}")
    p.add_argument("--url", help="port of a real device: serial port or pyserial URL, or ftdi:// URL")
    p.add_argument("--emulate", action="store_true", help="run the device's driver against its emulator")
    p.add_argument("--out", required=True, type=Path, help="run directory to create")
    p.add_argument("--records", type=int, help="stop after N records (pulses, A-scan records, scans, "
                   "snapshots, samples)")
    p.add_argument("--duration", type=float, help="stop after S seconds")
    p.add_argument("--on-unplug", dest="on_unplug", default="error", metavar="POLICY",
                   help="error (default): stop with the gap journalled; reconnect: re-open the device "
                   "with back-off")
    g = p.add_argument_group("sim options")
    g.add_argument("--scene", help="scene TOML file or shipped scene name (default demo-tank)")
    g.add_argument("--realtime", action="store_true", help="pace pulses to the PRF")
    g.add_argument("--prf", type=float, help="sim: override the scene's PRF, Hz; compactpulser: pulse "
                   "repetition, Hz (10 .. 5000 in steps of 10; starts pulsing)")
    g.add_argument("--fs", type=float, help="override the sampling rate, Hz")
    g.add_argument("--n-samples", dest="n_samples", type=int, help="override samples per channel")
    g.add_argument("--gain-db", dest="gain_db", type=float, help="override the receive gain, dB")
    g = p.add_argument_group("un0rick options")
    g.add_argument("--lines", type=int, help="A-scan lines per record, 1 .. 32 (default 1)")
    g.add_argument("--tgc", type=int, help="constant TGC DAC code 0 .. 1023 (default: the maker's curve)")
    g = p.add_argument_group("compactpulser options (each is sent, then read back where the device answers)")
    g.add_argument("--voltage", type=int, help="pulse voltage, V (40 .. 300)")
    g.add_argument("--pulse-width", dest="pulse_width", type=int, help="pulse width, ns (0 .. 2000)")
    g.add_argument("--frequency", type=float, help="centre frequency, Hz: sets the width floor(500 / f_MHz) ns")
    g.add_argument("--damping", type=int, help="damping index (0 .. 15)")
    g.add_argument("--lowpass", type=int, help="low-pass filter index (0 .. 7)")
    g.add_argument("--highpass", type=int, help="high-pass filter index (0 .. 3)")
    g.add_argument("--receiver-gain", dest="receiver_gain", type=int, help="receiver gain setting (-120 .. 840)")
    g = p.add_argument_group("compactpulser / epos2 / serial options")
    g.add_argument("--period", type=float, help="time between records, s (compactpulser settings snapshot, "
                   "default 1; epos2 sample, default 0.01)")
    g.add_argument("--node", type=int, help="epos2 node ID (0 = the unit on the cable, default; 1 .. 127 CAN)")
    g.add_argument("--baudrate", type=int, help="serial line rate, bit/s (default: compactpulser 9600, "
                   "hokuyo and epos2 115200)")
    g = p.add_argument_group("recording")
    g.add_argument("--fsync-every", type=int, default=DEFAULT_FSYNC_EVERY,
                   help=f"fsync after this many records (default {DEFAULT_FSYNC_EVERY})")
    g.add_argument("--fsync-interval", type=float, default=DEFAULT_FSYNC_INTERVAL,
                   help=f"... or after this many seconds (default {DEFAULT_FSYNC_INTERVAL})")
    g.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    p.set_defaults(func=run)
