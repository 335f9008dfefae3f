"""``rhinous image``: simulate a scene, image it with total focusing, report its figures.

The work is split into plain functions of arrays (:func:`point_scene`,
:func:`debris_scene`) that return the image and its figures, and a thin command that
writes ``image.png``, ``image.npz`` and ``summary.json``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from acquisition.files import claim_output_dir, write_json
from ultrasound import ParameterError
from ultrasound.array import DualPlaneArray, load_probe
from ultrasound.medium import sound_speed_water
from ultrasound.quality import point_spread
from ultrasound.signal import log_compress

from ._paths import usable_out

SCENES = ("point", "debris")


def _linear(probe: str, plane: str):
    array = load_probe(probe)
    return array.subarray(plane) if isinstance(array, DualPlaneArray) else array


def _sampling(array):
    fs = max(40e6, 8.0 * array.f0)
    return fs


def point_scene(array, *, c, depth=0.025, lateral=0.001, snr_db=30.0, backend="numba", seed=0) -> dict:
    """Image one point scatterer with total focusing and measure its point-spread function.

    Returns a dict with the image (envelope), axes, truth and figures: peak position error (m and
    wavelengths), lateral and axial -6 dB widths (m) and the diffraction estimate lambda z / D.
    """
    from ultrasound.imaging import tfm
    from ultrasound.simulate import ReceiveWindow, full_matrix

    lam = array.wavelength(c)
    fs = _sampling(array)
    truth = np.asarray(array.origin) + depth * np.asarray(array.normal) + lateral * np.asarray(array.axis)
    half_ap = 0.5 * array.aperture
    r_max = np.hypot(depth + 4e-3, half_ap + abs(lateral))
    n_samples = int(np.ceil((2 * r_max / c + 2e-6) * fs))
    t = time.perf_counter()
    fmc = full_matrix(array, truth[None, :], window=ReceiveWindow(c, fs, n_samples), snr_db=snr_db, rng=seed)
    t_sim = time.perf_counter() - t
    lat = np.arange(-6e-3, 6e-3 + 1e-12, lam / 8) + lateral
    dep = np.arange(depth - 3e-3, depth + 3e-3 + 1e-12, lam / 8)
    grid = array.plane_grid(lat, dep)
    t = time.perf_counter()
    env = tfm(fmc, array, grid, c=c, fs=fs, envelope=True, backend=backend)
    t_img = time.perf_counter() - t
    psf = point_spread(env, lat, dep)
    err = float(np.hypot(psf["lateral"] - lateral, psf["depth"] - depth))
    diffraction = lam * depth / array.aperture
    figures = {
        "scene": "point", "probe": array.name, "f0_hz": array.f0, "fs_hz": fs, "c_m_s": c,
        "truth_m": {"lateral": lateral, "depth": depth},
        "peak_m": {"lateral": psf["lateral"], "depth": psf["depth"]},
        "peak_error_m": err, "peak_error_wavelengths": err / lam,
        "lateral_width_6db_m": psf["lateral_width"], "axial_width_6db_m": psf["axial_width"],
        "diffraction_width_m": diffraction,
        "lateral_width_over_diffraction": psf["lateral_width"] / diffraction,
        "snr_db": snr_db, "backend": backend,
        "time_simulate_s": t_sim, "time_image_s": t_img,
    }
    return {"image": env, "lateral": lat, "depth": dep, "truth": np.array([[lateral, depth]]),
            "figures": figures}


def debris_scene(array, *, c, depth=0.045, snr_db=30.0, backend="numba", seed=0,
                 slab=1.5e-3, half_width=14e-3) -> dict:
    """Image a rugged debris slug (the thesis's ~100 mm x 40 mm mock debris) and locate its surface.

    The slug (100 mm across the array, 40 mm in range, 30 mm in elevation; nearest surface at
    ``depth``) is sampled at lambda/2 (enough for near-normal facets, see mesh_scatterers) inside the slab of +-``slab`` m around the imaging plane and
    +-``half_width`` m laterally: a 1-D array has no elevation focusing, so the slab stands for the
    elevation beam width and keeps the cost small. The surface found in the image (per lateral
    column, the depth of the envelope maximum where it is within 20 dB of the image peak) is compared
    with the mesh: distances to the nearest surface sample of the slab where it appears in the image
    (range preserved), in m and wavelengths.
    """
    from scipy.spatial import cKDTree

    from ultrasound.imaging import tfm
    from ultrasound.simulate import ReceiveWindow, SurfaceScatterers, debris_slug, full_matrix, mesh_scatterers

    from ..debris.simulate import crop_faces

    lam = array.wavelength(c)
    fs = _sampling(array)
    origin, axis, normal = np.asarray(array.origin), np.asarray(array.axis), np.asarray(array.normal)
    elev = np.cross(normal, axis)   # (normal, axis, elev) is right-handed, so faces keep their winding
    # long side across the array: build along sensor axes, then rotate (x, y, z) -> (normal, axis, elev)
    v, faces = debris_slug(size=(0.04, 0.10, 0.03), position=(0.0, 0.0, 0.0), seed=seed)
    v = v - np.array([v[:, 0].min(), 0.0, 0.0])          # nearest point at range 0
    vertices = origin + (v[:, :1] + depth) * normal + v[:, 1:2] * axis + v[:, 2:3] * elev
    in_slab = lambda p: (np.abs((p - origin) @ elev) < slab) & (np.abs((p - origin) @ axis) < half_width)
    # crop faces with a margin (faces are a few mm), then the samples exactly
    vertices, faces = crop_faces(vertices, faces, lambda p: (np.abs((p - origin) @ elev) < slab + 5e-3)
                                 & (np.abs((p - origin) @ axis) < half_width + 5e-3))
    surface = mesh_scatterers(vertices, faces, spacing=lam / 2, visible_from=array.positions)
    keep = in_slab(surface.positions)
    surface = SurfaceScatterers(surface.positions[keep], surface.normals[keep], surface.areas[keep],
                                surface.reflection, surface.roughness, surface.diffuse)
    n_samples = int(np.ceil((2 * np.hypot(depth + 0.030, half_width) / c + 4e-6) * fs))
    t = time.perf_counter()
    fmc = full_matrix(array, surface, window=ReceiveWindow(c, fs, n_samples), snr_db=snr_db, rng=seed)
    t_sim = time.perf_counter() - t
    lat = np.arange(-12e-3, 12e-3 + 1e-12, lam / 2)
    dep = np.arange(depth - 6e-3, depth + 14e-3 + 1e-12, lam / 4)
    grid = array.plane_grid(lat, dep)
    t = time.perf_counter()
    env = tfm(fmc, array, grid, c=c, fs=fs, envelope=True, backend=backend)
    t_img = time.perf_counter() - t
    db = log_compress(env, 60.0)
    cols = np.flatnonzero(db.max(axis=0) > -20.0)
    found = (np.stack([lat[cols], dep[np.argmax(env[:, cols], axis=0)]], axis=1) if cols.size
             else np.zeros((0, 2)))
    # where each surface sample appears in the 2-D image: a 1-D array cannot tell elevation, so a
    # sample at (lateral, depth, elevation) images at range sqrt(depth**2 + elevation**2)
    lat_dep = array.to_plane(surface.positions)
    el = (surface.positions - origin) @ elev
    apparent = np.stack([lat_dep[:, 0], np.hypot(lat_dep[:, 1], el)], axis=1)
    if found.size and apparent.size:
        dist, _ = cKDTree(apparent).query(found)
    else:
        dist = np.array([np.inf])
    mesh_in_plane = apparent[np.abs(el) < lam]
    figures = {
        "scene": "debris", "probe": array.name, "f0_hz": array.f0, "fs_hz": fs, "c_m_s": c,
        "surface_samples": len(surface), "elevation_slab_m": slab,
        "surface_points_found": int(found.shape[0]),
        "surface_distance_median_m": float(np.median(dist)),
        "surface_distance_p90_m": float(np.percentile(dist, 90)),
        "surface_within_one_wavelength": float(np.mean(dist <= lam)),
        "wavelength_m": lam, "snr_db": snr_db, "backend": backend,
        "time_simulate_s": t_sim, "time_image_s": t_img,
    }
    return {"image": env, "lateral": lat, "depth": dep, "truth": mesh_in_plane, "figures": figures}


def run_scene(scene: str, out: Path, *, probe: str, plane: str, backend: str, snr_db: float,
              temperature: float, seed: int) -> dict:
    """Run one simulated scene and write ``image.png``, ``image.npz`` and ``summary.json`` in ``out``."""
    from ..products.png import save_bmode_png

    if scene not in SCENES:
        raise ParameterError(f"scene {scene!r} unknown; choose one of {', '.join(SCENES)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    array = _linear(probe, plane)
    c = sound_speed_water(temperature)
    fn = point_scene if scene == "point" else debris_scene
    res = fn(array, c=c, snr_db=snr_db, backend=backend, seed=seed)
    db = log_compress(res["image"], 40.0)
    f = res["figures"]
    title = f"{scene} - {array.name} - TFM ({backend})"
    save_bmode_png(out / "image.png", db, res["lateral"], res["depth"], title=title, truth=res["truth"])
    np.savez_compressed(out / "image.npz", envelope=res["image"], lateral_m=res["lateral"],
                        depth_m=res["depth"], db=db)
    write_json(out / "summary.json", f)
    return f


def _print_summary(f: dict, out: Path) -> None:
    if f["scene"] == "point":
        print(f"  peak error      {f['peak_error_m'] * 1e6:8.1f} um ({f['peak_error_wavelengths']:.3f} wavelengths)")
        print(f"  lateral -6 dB   {f['lateral_width_6db_m'] * 1e3:8.3f} mm "
              f"(diffraction lambda z / D = {f['diffraction_width_m'] * 1e3:.3f} mm, ratio "
              f"{f['lateral_width_over_diffraction']:.2f})")
        print(f"  axial -6 dB     {f['axial_width_6db_m'] * 1e3:8.3f} mm")
    else:
        print(f"  surface points  {f['surface_points_found']:8d}")
        print(f"  distance to mesh median {f['surface_distance_median_m'] * 1e3:.3f} mm, "
              f"90 % {f['surface_distance_p90_m'] * 1e3:.3f} mm, within 1 wavelength "
              f"{100 * f['surface_within_one_wavelength']:.0f} %")
    print(f"  times           simulate {f['time_simulate_s']:.2f} s, image {f['time_image_s']:.3f} s")
    print(f"  wrote {out / 'image.png'}, {out / 'image.npz'}, {out / 'summary.json'}")


def run(args) -> int:
    if not args.simulate:
        print("rhinous image: give --simulate point|debris (imaging recordings arrives with acquisition)",
              file=sys.stderr)
        return 2
    usable_out(args.out, "dir")
    print(f"rhinous image: simulating a {args.simulate} scene with {args.probe} ({args.plane})")
    od = claim_output_dir(args.out, command="image", force=args.force)
    for name in ("image.png", "image.npz", "summary.json"):
        od.file(name)
    f = run_scene(args.simulate, Path(args.out), probe=args.probe, plane=args.plane, backend=args.backend,
                  snr_db=args.snr, temperature=args.temperature, seed=args.seed)
    _print_summary(f, Path(args.out))
    return 0


def _common(p):
    p.add_argument("--backend", default="numba", choices=("numpy", "numba", "opencl"),
                   help="imaging back end (default numba)")


def register(subparsers) -> None:
    """Add ``rhinous image`` to the command line."""
    p = subparsers.add_parser("image", help="simulate and image a scene (TFM), write PNG/NPZ/summary.json")
    p.add_argument("--simulate", choices=SCENES, help="simulated scene")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--force", action="store_true", help="replace files in an --out folder this command did not create")
    p.add_argument("--probe", default="rhinous-dual-8mhz", help="probe name or TOML file")
    p.add_argument("--plane", default="upper", choices=("upper", "lower"),
                   help="sub-array of a dual-plane probe")
    p.add_argument("--snr", type=float, default=30.0, help="SNR of the simulated data in dB")
    p.add_argument("--temperature", type=float, default=20.0, help="water temperature in degC")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    _common(p)
    p.set_defaults(func=run)
