"""Sustained recording benchmark: 14-channel RF records at the simulated device's rate.

Records shaped like the simulated pulser-receiver's (14 channels x 2000 int16 samples =
56 kB; at 1 kHz PRF that is 56 MB/s) are pre-generated and replayed into a
:class:`acquisition.Recorder` with the default fsync policy as fast as it accepts them,
so the figure measures the recorder, not the simulator. Prints the sustained MB/s (up
to the last record being durable), the margin over 56 MB/s, the acknowledgement lag,
dropped records (records appended but not in the final HDF5 file; must be 0) and the
finalisation time; writes the numbers as JSON.

Usage: python benchmarks/recording.py [--records N] [--dir DIR] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from acquisition import DEFAULT_FSYNC_EVERY, DEFAULT_FSYNC_INTERVAL, Recorder, open_run
from acquisition.progress import QUIET_HELP, Progress
from acquisition.runfile import write_run

REQUIRED_MB_S = 14 * 2000 * 2 * 1000 / 1e6      # 56 MB/s


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--records", type=int, default=10000)
    ap.add_argument("--dir", type=Path, default=None, help="where to write the run (default: a temp dir)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    args = ap.parse_args(argv)

    rng = np.random.default_rng(0)
    payloads = [rng.integers(-2000, 2000, (14, 2000)).astype(np.int16) for _ in range(64)]
    base = Path(tempfile.mkdtemp(dir=args.dir, prefix="rhinous-bench-"))
    run = base / "run"
    append_t = np.zeros(args.records)
    lags = []

    def on_durable(stream, seq):
        lags.append(time.perf_counter() - append_t[seq])

    try:
        rec = Recorder(run, on_durable=on_durable)
        rec.add_stream("rf", dtype="i2", shape=(14, 2000), units="counts")
        with Progress(quiet=args.quiet).stage("append", total=args.records, unit="record") as bar:
            t0 = time.perf_counter()
            for i in range(args.records):
                append_t[i] = time.perf_counter()
                rec.record("rf", payloads[i % 64], t_device=i * 1e-3, metadata={"shot_index": i % 2})
                if i % 256 == 255:               # a count per 256 records: no measurable share of the rate
                    bar.update(256)
            t_appended = time.perf_counter()
            bar.update(args.records - bar.n)
        rec.wait_durable("rf", args.records - 1, timeout=600)
        t_durable = time.perf_counter()
        stats = rec.stats()["rf"]
        rec.close(finalize=False)
        t1 = time.perf_counter()
        report = write_run(run)
        t_final = time.perf_counter() - t1
        with open_run(report.out) as f:
            n_file = len(f["rf"])
            ok = np.array_equal(f["rf"].read("data", args.records - 1), payloads[(args.records - 1) % 64])
        mb = stats["bytes"] / 1e6
        result = {
            "records": args.records, "record_bytes": 14 * 2000 * 2, "journal_mb": mb,
            "fsync_every": DEFAULT_FSYNC_EVERY, "fsync_interval_s": DEFAULT_FSYNC_INTERVAL,
            "append_mb_s": mb / (t_appended - t0), "sustained_durable_mb_s": mb / (t_durable - t0),
            "required_mb_s": REQUIRED_MB_S, "margin": mb / (t_durable - t0) / REQUIRED_MB_S,
            "records_per_s": args.records / (t_durable - t0),
            "ack_lag_ms_median": 1e3 * float(np.median(lags)) if lags else None,
            "ack_lag_ms_max": 1e3 * float(np.max(lags)) if lags else None,
            "dropped_records": args.records - n_file, "last_record_bit_exact": bool(ok),
            "finalisation_s": t_final, "segments": stats["segments"],
        }
    finally:
        shutil.rmtree(base, ignore_errors=True)
    for k, v in result.items():
        print(f"{k:>24}: {v:.3f}" if isinstance(v, float) else f"{k:>24}: {v}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
