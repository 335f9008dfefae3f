"""``rhinous metrics REC.ply TRUTH.ply --threshold 0.02``: accuracy and completeness of a
reconstructed cloud (Eqs. 5.2, 5.3); no OpenCV needed."""

from __future__ import annotations

import json
from pathlib import Path

from robots.vision.metrics import accuracy_completeness, read_ply


def run(args) -> int:
    """``rhinous metrics``: print (and with --json write) Acc and Com."""
    s = accuracy_completeness(read_ply(args.reconstruction), read_ply(args.truth), args.threshold)
    d = s.as_dict()
    text = json.dumps(d, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


def register(subparsers) -> None:
    """Add ``rhinous metrics`` to the command line."""
    m = subparsers.add_parser("metrics", help="accuracy / completeness of a reconstructed cloud",
                              description="Acc = N_acc / N_rec and Com = N_com / N_truth (Eqs. 5.2, 5.3).")
    m.add_argument("reconstruction", help="reconstructed cloud (PLY, m)")
    m.add_argument("truth", help="ground-truth cloud (PLY, m)")
    m.add_argument("--threshold", type=float, default=0.02, help="distance threshold, m (default 0.02)")
    m.add_argument("--json", help="also write the result to this file")
    m.set_defaults(func=run)
