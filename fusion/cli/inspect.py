"""``rhinous inspect FILE [--verify] [--json]``: streams, counts, rates and gaps of a run file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from acquisition.runfile import RUN_FILE_NAME, open_run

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


def run(args) -> int:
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


def register(subparsers) -> None:
    """Add ``rhinous inspect`` to the command line."""
    p = subparsers.add_parser("inspect", help="streams, counts, rates and gaps of a run file")
    p.add_argument("file", type=Path, help="run.h5 or a run directory")
    p.add_argument("--verify", action="store_true", help="read all data and check every checksum")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)
