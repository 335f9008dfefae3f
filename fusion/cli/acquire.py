"""``rhinous acquire``, ``inspect``, ``recover`` and ``export-uff``."""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path

import numpy as np

from ultrasound.errors import ParameterError

from acquisition.policy import ReconnectPolicy, pump
from acquisition.progress import QUIET_HELP, Progress
from acquisition.recorder import DEFAULT_FSYNC_EVERY, DEFAULT_FSYNC_INTERVAL, Recorder, recover
from acquisition.runfile import RUN_FILE_NAME, open_run


def _rates(state) -> str:
    """Per-stream rate, throughput and durable sequence number since the start (the bar's note)."""
    dt = max(time.monotonic() - state["t0"], 1e-9)
    return "  ".join(f"{n} {s['records'] / dt:.1f}/s {s['bytes'] / dt / 1e6:.2f} MB/s durable #{s['durable_seq']}"
                     for n, s in state["rec"].stats().items())


def _acquire(args) -> int:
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


def inspect_run(path) -> dict:
    """Streams, counts, rates and gaps of a run file (or of RUN_DIR/run.h5)."""
    p = Path(path)
    if p.is_dir():
        p = p / RUN_FILE_NAME
    info = {"file": str(p), "streams": {}}
    with open_run(p) as run:
        info["metadata"] = run.metadata
        for name in run.streams:
            v = run[name]
            n = len(v)
            t = v.read("t_host_ns")
            td = v.read("t_device")
            gaps = v.gaps
            rate = (n - 1) / ((t[-1] - t[0]) * 1e-9) if n > 1 and t[-1] > t[0] else None
            dev_rate = None
            ok = np.isfinite(td)
            if ok.sum() > 1 and td[ok][-1] > td[ok][0]:
                dev_rate = (ok.sum() - 1) / (td[ok][-1] - td[ok][0])
            info["streams"][name] = {
                "records": n, "dtype": str(v.data.dtype), "shape": list(v.data.shape[1:]), "units": v.units,
                "seq_first": int(v.read("seq", 0)) if n else None,
                "seq_last": int(v.read("seq", n - 1)) if n else None,
                "host_rate_hz": rate, "device_rate_hz": dev_rate,
                "gaps": [{"t_start_ns": int(g["t_start_ns"]), "t_end_ns": int(g["t_end_ns"]),
                          "seq_before": int(g["seq_before"]), "seq_after": int(g["seq_after"]),
                          "reason": g["reason"].decode(errors="replace")} for g in gaps]}
    return info


def _inspect(args) -> int:
    info = inspect_run(args.file)
    if args.verify:
        with open_run(Path(info["file"])) as run:
            run.verify()
        info["verified"] = True
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"{info['file']}")
    for name, s in info["streams"].items():
        rate = "-" if s["host_rate_hz"] is None else f"{s['host_rate_hz']:.1f} Hz"
        drate = "-" if s["device_rate_hz"] is None else f"{s['device_rate_hz']:.1f} Hz"
        print(f"  {name}: {s['records']} records of {s['dtype']} {tuple(s['shape'])} [{s['units']}], "
              f"seq {s['seq_first']}..{s['seq_last']}, host rate {rate}, device rate {drate}, "
              f"{len(s['gaps'])} gap(s)")
        for g in s["gaps"]:
            print(f"    gap {(g['t_end_ns'] - g['t_start_ns']) / 1e6:.1f} ms after seq {g['seq_before']}: "
                  f"{g['reason']}")
    if args.verify:
        print("  all checksums verified")
    return 0


def _recover(args) -> int:
    report = recover(args.run_dir, args.out)
    print(report.summary())
    return 0


def _export_uff(args) -> int:
    from acquisition.uff import export_uff
    res = export_uff(args.file, args.out, stream=args.stream)
    print(f"wrote {res['out']}: {res['waves']} wave(s) x {res['frames']} frame(s)"
          + (f", {res['dropped_records']} trailing record(s) of an incomplete cycle not exported"
             if res["dropped_records"] else ""))
    return 0


def register(subparsers) -> None:
    """Add ``acquire``, ``inspect``, ``recover`` and ``export-uff`` to the ``rhinous`` command line."""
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
    p.set_defaults(func=_acquire)

    p = subparsers.add_parser("inspect", help="streams, counts, rates and gaps of a run file")
    p.add_argument("file", type=Path, help="run.h5 or a run directory")
    p.add_argument("--verify", action="store_true", help="read all data and check every checksum")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_inspect)

    p = subparsers.add_parser("recover", help="rebuild run.h5 from a run directory's journals after a crash")
    p.add_argument("run_dir", type=Path)
    p.add_argument("--out", type=Path, default=None, help="output file (default RUN_DIR/run.h5)")
    p.set_defaults(func=_recover)

    p = subparsers.add_parser("export-uff", help="export a run's RF stream to USTB's UFF (needs pyuff-ustb)")
    p.add_argument("file", type=Path, help="run.h5 or a run directory")
    p.add_argument("--out", type=Path, default=None, help="output .uff file (default next to the run file)")
    p.add_argument("--stream", default="rf", help="RF stream to export (default rf)")
    p.set_defaults(func=_export_uff)
