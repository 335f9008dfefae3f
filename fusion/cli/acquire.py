"""``rhinous acquire --device sim --scene SCENE --out RUN_DIR``: record a device into a run directory
(journal + ``run.h5``) with live rates; Ctrl-C stops cleanly."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

from acquisition.policy import ReconnectPolicy, pump
from acquisition.progress import QUIET_HELP, Progress
from acquisition.recorder import DEFAULT_FSYNC_EVERY, DEFAULT_FSYNC_INTERVAL, Recorder
from ultrasound.errors import ParameterError


def _rates(state) -> str:
    """Per-stream rate, throughput and durable sequence number since the start (the bar's note)."""
    dt = max(time.monotonic() - state["t0"], 1e-9)
    return "  ".join(f"{n} {s['records'] / dt:.1f}/s {s['bytes'] / dt / 1e6:.2f} MB/s durable #{s['durable_seq']}"
                     for n, s in state["rec"].stats().items())


def run(args) -> int:
    """``rhinous acquire``: pump the device into the recorder until --records / --duration / Ctrl-C."""
    from acquisition.scene import load_scene
    from acquisition.simdevice import SimulatedArrayDevice, SimulatedEncoder

    if args.records is None and args.duration is None:
        raise ParameterError("give --records N or --duration S")
    scene = load_scene(args.scene)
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
                         policy=ReconnectPolicy("error"), stop=stop, on_record=on_record)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        dev.close()
        report = rec.close()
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
    p = subparsers.add_parser("acquire", help="record from a device (the simulated array) into a run directory")
    p.add_argument("--device", choices=["sim"], default="sim", help="device to acquire from (sim: simulated "
                   "14-channel phased-array pulser-receiver)")
    p.add_argument("--scene", default="demo-tank", help="scene TOML file or shipped scene name (default demo-tank)")
    p.add_argument("--out", required=True, type=Path, help="run directory to create")
    p.add_argument("--records", type=int, help="stop after N pulses")
    p.add_argument("--duration", type=float, help="stop after S seconds")
    p.add_argument("--realtime", action="store_true", help="pace pulses to the PRF")
    p.add_argument("--prf", type=float, help="override the scene's PRF, Hz")
    p.add_argument("--fs", type=float, help="override the sampling rate, Hz")
    p.add_argument("--n-samples", dest="n_samples", type=int, help="override samples per channel")
    p.add_argument("--gain-db", dest="gain_db", type=float, help="override the receive gain, dB")
    p.add_argument("--fsync-every", type=int, default=DEFAULT_FSYNC_EVERY,
                   help=f"fsync after this many records (default {DEFAULT_FSYNC_EVERY})")
    p.add_argument("--fsync-interval", type=float, default=DEFAULT_FSYNC_INTERVAL,
                   help=f"... or after this many seconds (default {DEFAULT_FSYNC_INTERVAL})")
    p.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    p.set_defaults(func=run)
