"""Behaviour-neutral checks of a refactor: the demo's numbers before and after, compared.

``record`` runs ``rhinous demo [--quick]`` through its command line (so the script does not
depend on where modules live) into a temporary folder and keeps every number and flag of its
``summary.json`` except timings and paths, as a flat ``{dotted.key: value}`` JSON file.
``compare`` reads two such files and lists every key whose value differs beyond ``--rtol``
(relative) / ``--atol``; it exits 1 if there is one (or if a key is missing on one side).

The default tolerance is zero: the same seeds give the same survey, and the kernels are
deterministic for a given cache state. A refactor that recompiles kernels (a moved module
starts with an empty cache) may move results at float32 rounding (``docs/install.md``):
``--rtol 1e-5`` covers that, and the report shows the largest relative difference either way.

Run::

    python benchmarks/demo_numbers.py record --quick --out /tmp/before.json
    # ... the change ...
    python benchmarks/demo_numbers.py record --quick --out /tmp/after.json
    python benchmarks/demo_numbers.py compare /tmp/before.json /tmp/after.json --rtol 1e-5
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path

#: Top-level summary keys that are not results (where files are).
SKIP_TOP = ("run", "frames", "survey_config")


def _is_timing(key: str) -> bool:
    """Wall-clock figures at any level: ``times_s`` tables and rates (``..._per_s``)."""
    return key == "times_s" or key.endswith("_per_s")


def flatten(obj, prefix="") -> dict:
    """``{"a": {"b": [1, 2]}}`` -> ``{"a.b[0]": 1, "a.b[1]": 2}`` (numbers, bools, strings, None)."""
    out = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            if (not prefix and k in SKIP_TOP) or _is_timing(str(k)):
                continue
            out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out.update(flatten(v, f"{prefix}[{i}]"))
    else:
        out[prefix] = obj
    return out


def record(quick: bool, out: Path) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        argv = ["demo", "--out", str(Path(tmp) / "demo"), "--quiet"] + (["--quick"] if quick else [])
        r = subprocess.run([sys.executable, "-c", "import sys\nfrom fusion.cli import main\nsys.exit(main())", *argv],
                           capture_output=True, text=True)
        summary_file = Path(tmp) / "demo" / "summary.json"
        if not summary_file.exists():
            raise SystemExit(f"rhinous demo wrote no summary (exit {r.returncode}):\n{r.stderr[-3000:]}")
        flat = flatten(json.loads(summary_file.read_text()))
    flat["_exit_status"] = r.returncode
    out.write_text(json.dumps(flat, indent=1, sort_keys=True) + "\n")
    return flat


def differences(a: dict, b: dict, rtol: float = 0.0, atol: float = 0.0) -> tuple[list[str], float]:
    """Lines describing each key that differs, and the largest relative difference of the numbers."""
    lines, worst = [], 0.0
    for k in sorted(set(a) | set(b)):
        if k not in a or k not in b:
            lines.append(f"{k}: only in {'after' if k not in a else 'before'}")
            continue
        x, y = a[k], b[k]
        if isinstance(x, (int, float)) and isinstance(y, (int, float)) and not isinstance(x, bool) \
                and not isinstance(y, bool):
            if math.isnan(x) and math.isnan(y):
                continue
            d = abs(x - y)
            rel = d / max(abs(x), abs(y), 1e-300)
            worst = max(worst, rel if d else 0.0)
            if d > atol + rtol * max(abs(x), abs(y)):
                lines.append(f"{k}: {x!r} -> {y!r} (relative {rel:.3g})")
        elif x != y:
            lines.append(f"{k}: {x!r} -> {y!r}")
    return lines, worst


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="run the demo and keep its numbers")
    r.add_argument("--quick", action="store_true")
    r.add_argument("--out", required=True, type=Path)
    c = sub.add_parser("compare", help="compare two recorded number files")
    c.add_argument("before", type=Path)
    c.add_argument("after", type=Path)
    c.add_argument("--rtol", type=float, default=0.0)
    c.add_argument("--atol", type=float, default=0.0)
    args = ap.parse_args()
    if args.cmd == "record":
        flat = record(args.quick, args.out)
        print(f"{len(flat)} numbers from rhinous demo{' --quick' if args.quick else ''} -> {args.out}")
        return 0
    a, b = (json.loads(p.read_text()) for p in (args.before, args.after))
    lines, worst = differences(a, b, args.rtol, args.atol)
    print(f"{len(set(a) | set(b))} keys compared; largest relative difference {worst:.3g}; "
          f"{len(lines)} beyond rtol {args.rtol:g} / atol {args.atol:g}")
    for line in lines:
        print("  " + line)
    return 1 if lines else 0


if __name__ == "__main__":
    sys.exit(main())
