"""``rhinous info``: versions of the compute stack, OpenCL platforms, numba threads and the
folder of compiled-kernel caches; ``rhinous info --clear-cache`` empties that folder."""

from __future__ import annotations

import json
import platform


def _cache_folder() -> str:
    import os

    from ultrasound.jit import cache_dir
    return os.environ.get("NUMBA_CACHE_DIR") or str(cache_dir())


def gather() -> dict:
    """Describe the compute environment as a plain dict (versions, OpenCL devices, threads)."""
    import numba
    import numpy
    import scipy

    info = {
        "rhinous": __import__("ultrasound").__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "numba": numba.__version__,
        "numba_threads": numba.config.NUMBA_NUM_THREADS,
        "numba_threading_layer": numba.config.THREADING_LAYER,
        "kernel_cache": _cache_folder(),
    }
    try:
        import pyopencl as cl

        info["pyopencl"] = cl.VERSION_TEXT
        platforms = []
        for p in cl.get_platforms():
            devices = [{"name": d.name.strip(), "type": cl.device_type.to_string(d.type),
                        "compute_units": d.max_compute_units,
                        "global_mem_bytes": d.global_mem_size} for d in p.get_devices()]
            platforms.append({"name": p.name, "version": p.version, "devices": devices})
        info["opencl_platforms"] = platforms
    except Exception as exc:  # no ICD loader, no platform: report, do not fail
        info["pyopencl"] = info.get("pyopencl", "not usable")
        info["opencl_error"] = f"{type(exc).__name__}: {exc}"
        info["opencl_platforms"] = []
    return info


def run(args) -> int:
    if args.clear_cache:
        from ultrasound.jit import clear_cache
        folder, n = clear_cache()
        print(f"removed {n} compiled-kernel cache file(s) from {folder} (the next run compiles again)")
        return 0
    info = gather()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    width = max(len(k) for k in info)
    for key, value in info.items():
        if key == "opencl_platforms":
            continue
        print(f"{key:<{width}}  {value}")
    if not info["opencl_platforms"]:
        print(f"{'opencl':<{width}}  no platform found")
    for p in info["opencl_platforms"]:
        for d in p["devices"]:
            print(f"{'opencl':<{width}}  {p['name']} | {d['name']} ({d['type']}, {d['compute_units']} CUs)")
    return 0


def register(subparsers) -> None:
    """Add ``rhinous info`` to the command line."""
    p = subparsers.add_parser("info", help="versions, OpenCL platforms and devices, numba threads, kernel cache")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON")
    p.add_argument("--clear-cache", action="store_true",
                   help="delete the compiled numba kernels of rhinous (see docs/install.md)")
    p.set_defaults(func=run)
