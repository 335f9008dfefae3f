"""The end-to-end survey: ``rhinous demo --quick``, ``rhinous process``, and recordings that are damaged.

One session fixture runs ``demo --quick`` (the simulated survey through the real recorder, then
the whole processing) and checks its own summary against issue 7's bounds; the other tests
reuse its recording: the processing is run again on altered copies (a gap, a missing stream,
clocks that disagree) to show each is processed correctly or refused with a clear error.
"""

import argparse
import json
import math
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

from fusion.cli import demo as cli_demo
from fusion.cli import process as cli_process
from fusion.sim import survey
from fusion.frames import load_frame_chain
from fusion.pipeline import DEFAULT_FRAMES, Refusal, align, process_run, read_recording, sensor_poses
from fusion.timebase import RigState
from fusion.timebase import MissingStreamError
from ultrasound.errors import ConfigError, DataError


def _cli(argv):
    p = argparse.ArgumentParser(prog="rhinous")
    sub = p.add_subparsers(dest="command")
    cli_demo.register(sub)
    cli_process.register(sub)
    args = p.parse_args(argv)
    return args.func(args)


@pytest.fixture(scope="session")
def quick_demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    rc = _cli(["demo", "--quick", "--out", str(out)])
    return rc, out, json.loads((out / "summary.json").read_text())


def _leak(outlets, n_true=1, detected=True):
    return {"detected": detected, "outlets": outlets,
            "truth": {"outlets": [{"position_m": [0.0, 0.0, 0.0], "q_l_min": 14.0}] * n_true}}


def test_demo_checks_fail_only_on_bounds_a_correct_system_meets():
    """A 3-sigma outlet is reported, not failed (a calibrated 2-sigma ellipse misses 13.5 % of runs);
    a miss a calibrated covariance makes once in a million runs fails; so do the error bounds and a
    wrong count of outlets."""
    assert cli_demo.GROSS_MAHALANOBIS_XY == pytest.approx(5.2565, abs=1e-4)
    assert math.exp(-cli_demo.GROSS_MAHALANOBIS_XY ** 2 / 2) == pytest.approx(1e-6)
    o = {"error_mm": 2.3, "mahalanobis_xy": 3.07, "within_2_sigma": False, "truth_index": 0}
    exact = _leak([{**o, "error_mm": 0.1}])
    c = cli_demo.checks({"leak": _leak([o]), "leak_exact_poses": exact})
    assert all(v["pass"] for v in c.values()) and len(c) == 4, c
    c = cli_demo.checks({"leak": _leak([{**o, "mahalanobis_xy": 6.0}])})
    assert not c["outlet_estimated_poses_covariance_not_grossly_wrong"]["pass"]
    c = cli_demo.checks({"leak": _leak([{**o, "error_mm": 31.0}])})
    assert not c["outlet_estimated_poses_within_30mm"]["pass"]
    c = cli_demo.checks({"leak": _leak([o], detected=False), "leak_exact_poses": _leak([o], detected=False)})
    assert not c["outlet_exact_poses_within_10mm"]["pass"] and not c["outlet_estimated_poses_within_30mm"]["pass"]
    assert not c["outlet_count"]["pass"]
    # a second, false outlet fails the count; a missed one fails its own checks
    c = cli_demo.checks({"leak": _leak([o, {"error_mm": 150.0, "mahalanobis_xy": 9.0}])})
    assert not c["outlet_count"]["pass"] and c["outlet_estimated_poses_within_30mm"]["pass"]
    c = cli_demo.checks({"leak": _leak([o], n_true=2)})
    assert not c["outlet_count"]["pass"] and c["outlet_1_estimated_poses_within_30mm"]["pass"]
    assert not c["outlet_2_estimated_poses_within_30mm"]["pass"]
    # no outlet in the scenario and none found: the count passes and nothing else is checked
    c = cli_demo.checks({"leak": _leak([], n_true=0, detected=False)})
    assert c == {"outlet_count": {"value": 0, "bound": 0, "pass": True}}
    # the debris checks read the completeness of the whole upward surface, not of what was insonified
    floor = cli_demo.BOUNDS["completeness_5mm"]
    assert floor < 0.5          # a regression floor under today's fixed-station survey, not issue 14's 0.80

    def debris(com, ins=1.0, acc=0.95):
        return {"debris_exact_poses": {"scores": {"5mm": {"accuracy": acc, "completeness": com,
                                                          "completeness_insonified": ins}}}}
    c = cli_demo.checks(debris(floor + 0.01))
    assert c["debris_exact_poses_completeness_5mm"]["pass"] and c["debris_exact_poses_accuracy_5mm"]["pass"]
    c = cli_demo.checks(debris(floor - 0.01, ins=1.0))
    assert not c["debris_exact_poses_completeness_5mm"]["pass"]
    assert c["debris_exact_poses_completeness_5mm"]["value"] == pytest.approx(floor - 0.01)
    assert not cli_demo.checks(debris(0.5, acc=0.89))["debris_exact_poses_accuracy_5mm"]["pass"]


def test_quick_demo_meets_the_issue_bounds(quick_demo, capsys):
    rc, out, s = quick_demo
    assert rc == 0, s["checks"]
    assert s["all_checks_pass"] and len(s["checks"]) == 6
    assert s["leak"]["n_outlets"] == 1 and s["checks"]["outlet_count"]["pass"]
    truth = json.loads((out / "run" / "truth.json").read_text())
    lk, lx = s["leak"], s["leak_exact_poses"]
    # recompute the error from the truth beside the recording (not the summary's own figure)
    err = np.linalg.norm(np.array(lk["outlet_m"]) - np.array(truth["outlets"][0]["position_m"])) * 1e3
    assert err == pytest.approx(lk["error_mm"]) and err <= 30.0
    assert lx["error_mm"] <= 10.0 and lk["detected"]
    assert lk["mahalanobis_xy"] <= cli_demo.GROSS_MAHALANOBIS_XY and lk["mahalanobis_3d"] >= lk["mahalanobis_xy"] - 1e-9
    # the outlet lies on the tank floor (the site's floor_z): x, y uncertain, z fixed
    assert all(v > 0 for v in lk["sigma_xyz_mm"][:2]) and lk["sigma_xyz_mm"][2] < 1e-6
    assert lk["outlet_m"][2] == pytest.approx(truth["outlets"][0]["position_m"][2], abs=1e-9)
    # the flow rate is the pump's 14 L/min within 4 of its sigmas (or 15 %)
    assert abs(lk["q_l_min"] - 14.0) <= max(4 * lk["q_std_l_min"], 0.15 * 14.0)
    for key in ("debris", "debris_exact_poses"):
        for th in ("20mm", "5mm"):
            sc = s[key]["scores"][th]
            assert 0.0 <= sc["accuracy"] <= 1.0 and 0.0 <= sc["completeness"] <= 1.0
    assert s["debris_exact_poses"]["scores"]["5mm"]["accuracy"] >= 0.90
    assert s["debris_exact_poses"]["scores"]["5mm"]["completeness"] >= cli_demo.BOUNDS["completeness_5mm"]
    for key in ("debris", "debris_exact_poses"):
        d = s[key]
        assert set(d["completeness_mm"]) == {"2", "5", "10", "20"}
        assert d["completeness_mm"]["5"] == d["scores"]["5mm"]["completeness"]
        assert list(d["completeness_mm"].values()) == sorted(d["completeness_mm"].values())
        # the map covers less of the top than of what the stations insonified (quick survey: 0.18 vs 1.0)
        assert d["completeness_mm"]["5"] < 0.5 <= d["completeness_insonified_mm"]["5"]
        assert d["covered_area_m2"] == pytest.approx(d["completeness_mm"]["5"] * d["top_area_m2"])
        assert 0.0 < d["largest_component_share"] <= d["completeness_mm"]["5"]
    # recompute the completeness from the truth mesh beside the recording and the written surface, with
    # another sampler (the simulator's centroid scatterers of the upward faces, about 1 per mm^2)
    import pyvista as pv
    from scipy.spatial import cKDTree
    from ultrasound.simulate import mesh_scatterers
    with np.load(out / "run" / "truth.npz") as z:
        sc = mesh_scatterers(z["debris_vertices"], z["debris_faces"], spacing=1e-3)
    up = sc.positions[sc.normals[:, 2] > 0.3]
    d_up, _ = cKDTree(np.asarray(pv.read(out / "debris_surface.vtp").points)).query(up)
    assert np.mean(d_up <= 5e-3) == pytest.approx(s["debris"]["completeness_mm"]["5"], abs=0.03)
    for stage in ("survey", "align", "uvp", "tfm", "leak_fit", "debris", "total"):
        assert s["times_s"][stage] >= 0.0
    assert s["refused"] == []
    # no machine paths: the shipped frame chain by its package-relative name, the run relative to DIR
    assert s["frames"] == "fusion/configs/demo/frames.toml" and s["run"] == "run/run.h5"
    assert str(out) not in json.dumps(s) and "site-packages" not in json.dumps(s)


def test_quick_demo_writes_its_products(quick_demo):
    _, out, s = quick_demo
    for name in ("summary.json", "products.h5", "leak_map.png", "leak_gates.vtp", "leak_grid.vtp",
                 "debris_volume.vti", "debris_surface.vtp", "debris_surface.png", "run/run.h5", "run/truth.npz"):
        assert (out / name).stat().st_size > 0, name
    with h5py.File(out / "products.h5", "r") as f:
        assert f.attrs["schema"] == "rhinous.products"
        assert "leak_map" in f and "debris" in f
        pos = f["leak_map/outlet/position"]
        assert pos.attrs["units"] == "m"
        np.testing.assert_allclose(pos[()], s["leak"]["outlet_m"])
    with open(out / "leak_map.png", "rb") as fh:
        assert fh.read(8) == b"\x89PNG\r\n\x1a\n"


def test_recording_holds_every_stream_with_units(quick_demo):
    _, out, _ = quick_demo
    with read_recording(out / "run") as rec:
        assert set(survey.STREAMS) <= set(rec.streams)
        rf = rec["uvp_rf"]
        assert rf.units == "counts" and rf.attrs["prf_hz"] == 1000.0
        assert rec["fmc"].payload(0).shape[:2] == (7, 7)
        # every pose stream covers the whole survey on the host clock
        spans = [(rec[n].t_host_ns[0], rec[n].t_host_ns[-1]) for n in ("vo_pose", "winch_depth", "sensor_yaw")]
        assert max(a for a, _ in spans) <= rf.t_host_ns[0] and min(b for _, b in spans) >= rf.t_host_ns[-1]


def test_pulser_clock_offset_and_drift_are_recovered(quick_demo):
    """The pulser's own clock is 12.5 s off and 20 ppm fast: the fit maps it back to the host."""
    _, out, _ = quick_demo
    cfg = survey.load_survey("survey-quick")
    with read_recording(out / "run") as rec:
        al = align(rec)
    e = cfg.errors
    # host = T0 + t_sim, device = offset + (1 + drift) t_sim  =>  host at device 0, and the rate
    assert al.clock.drift == pytest.approx(1.0 / (1.0 + e["device_clock_drift"]) - 1.0, abs=2e-6)
    offset = survey.HOST_T0_NS * 1e-9 - e["device_clock_offset"] / (1.0 + e["device_clock_drift"])
    assert al.clock.offset == pytest.approx(offset, abs=e["host_latency"][0] + 1e-4)


def test_truth_geometry_matches_the_frame_chain():
    """The simulator's own rig geometry and the processing's TOML frame chain agree."""
    cfg = survey.load_survey("survey-quick")
    fc = load_frame_chain(DEFAULT_FRAMES)
    rng = np.random.default_rng(3)
    for _ in range(20):
        pose = rng.uniform([-1, -1, -math.pi], [1, 1, math.pi])
        d, yaw = rng.uniform(0.0, 1.0), rng.uniform(-7.0, 7.0)
        R, t = survey.sensor_pose(cfg, pose, d, yaw)
        o, R2 = fc.sensor_pose(pose, d, yaw)
        np.testing.assert_allclose(R, R2, atol=1e-12)
        np.testing.assert_allclose(t, o, atol=1e-12)


def test_process_command_reproduces_the_demo(quick_demo, tmp_path):
    _, out, s = quick_demo
    assert _cli(["process", str(out / "run" / "run.h5"), "--out", str(tmp_path)]) == 0
    p = json.loads((tmp_path / "summary.json").read_text())
    np.testing.assert_allclose(p["leak"]["outlet_m"], s["leak"]["outlet_m"], atol=1e-9)
    assert p["debris"]["scores"] == s["debris"]["scores"]


# ------------------------------------------------------------------------------ damaged recordings
def _rewrite(src, dst, name, *, keep=None, shift_ns=0, drop=False):
    """Copy a run file, altering one stream: keep a subset of records, shift its host times, or drop it."""
    import shutil
    shutil.copy(src, dst)
    shutil.copy(src.parent / "truth.npz", dst.parent / "truth.npz")      # the truth travels with it
    with h5py.File(dst, "a") as f:
        g = f["streams"][name]
        if drop:
            del f["streams"][name]
            return
        n = g["data"].shape[0]
        k = np.ones(n, bool) if keep is None else np.asarray(keep)
        off = g["meta_offsets"][()]
        blob = g["meta_json"][()]
        parts = [blob[off[i]:off[i + 1]] for i in np.flatnonzero(k)]
        new = {"data": g["data"][()][k], "seq": g["seq"][()][k], "t_host_ns": g["t_host_ns"][()][k] + shift_ns,
               "t_device": g["t_device"][()][k],
               "meta_json": np.concatenate(parts) if parts else np.zeros(0, "u1"),
               "meta_offsets": np.r_[0, np.cumsum([p.size for p in parts])].astype("<i8")}
        for key, val in new.items():
            attrs = dict(g[key].attrs)
            del g[key]
            ds = g.create_dataset(key, data=val)
            ds.attrs.update(attrs)


def test_missing_stream_is_refused_naming_it(quick_demo, tmp_path):
    _, out, _ = quick_demo
    run = tmp_path / "run.h5"
    _rewrite(out / "run" / "run.h5", run, "winch_depth", drop=True)
    with pytest.raises(MissingStreamError, match="winch_depth"):
        process_run(run, tmp_path / "out")


def test_gap_refuses_the_acquisitions_inside_it_and_keeps_the_rest(quick_demo, tmp_path):
    _, out, s = quick_demo
    src = out / "run" / "run.h5"
    with read_recording(src) as rec:
        t_rf = rec["uvp_rf"].t_host_ns
        acq = np.array([m["acq"] for m in rec["uvp_rf"].metadata])
        t_mid = int(t_rf[acq == 2].mean())
        ty = rec["sensor_yaw"].t_host_ns
    keep = np.abs(ty - t_mid) > 1_000_000_000          # 2 s of rotation-unit records lost
    run = tmp_path / "run.h5"
    _rewrite(src, run, "sensor_yaw", keep=keep)
    p = process_run(run, tmp_path / "out", exact_poses=False)
    refused = {r["acq"]: r["reason"] for r in p["refused"]}
    assert 2 in refused and all("gap" in r and "sensor_yaw" in r for r in refused.values()), refused
    assert p["leak"]["lines"] == s["leak"]["lines"] - len(refused)
    assert p["leak"]["error_mm"] <= 30.0


def test_ensemble_with_lost_pulses_is_refused(quick_demo, tmp_path):
    _, out, s = quick_demo
    src = out / "run" / "run.h5"
    with read_recording(src) as rec:
        acq = np.array([m["acq"] for m in rec["uvp_rf"].metadata])
    keep = np.ones(acq.size, bool)
    keep[np.flatnonzero(acq == 1)[5:8]] = False                 # three pulses of ensemble 1 lost
    run = tmp_path / "run.h5"
    _rewrite(src, run, "uvp_rf", keep=keep)
    p = process_run(run, tmp_path / "out", exact_poses=False)
    assert [r["acq"] for r in p["refused"]] == [1] and "pulses" in p["refused"][0]["reason"]
    assert p["leak"]["lines"] == s["leak"]["lines"] - 1 and p["leak"]["error_mm"] <= 30.0


def test_constant_vo_latency_is_estimated_and_removed(quick_demo, tmp_path):
    _, out, s = quick_demo
    run = tmp_path / "run.h5"
    _rewrite(out / "run" / "run.h5", run, "vo_pose", shift_ns=250_000_000)      # VO stamps 0.25 s late
    with read_recording(out / "run") as rec:
        base = align(rec).vo_latency.lag     # the odometry records carry the last 50 Hz update: ~15 ms
    with read_recording(run) as rec:
        al = align(rec)
    assert abs(base) < 0.025
    assert al.vo_latency.lag - base == pytest.approx(0.25, abs=0.003)
    p = process_run(run, tmp_path / "out", exact_poses=False)
    np.testing.assert_allclose(p["leak"]["outlet_m"], s["leak"]["outlet_m"], atol=2e-3)


@pytest.mark.parametrize("stream, shift_s", [("winch_depth", 2.0), ("sensor_yaw", 0.4), ("winch_depth", 1e4)])
def test_stream_with_a_clock_offset_is_never_misplaced(quick_demo, tmp_path, stream, shift_s):
    """A depth or angle stream stamped by a clock that is off by a constant. Each acquisition is
    either refused (its time lands in the lowering or the rotation, which the survey never
    measures during, or outside the stream) or placed where it truly was (the value it reads
    did not change over the offset): never silently misplaced."""
    from fusion.pipeline import _true_poses, _truth

    _, out, _ = quick_demo
    run = tmp_path / "run.h5"
    _rewrite(out / "run" / "run.h5", run, stream, shift_ns=int(shift_s * 1e9))
    with read_recording(run) as rec:
        al = align(rec)
        items = []
        for name in ("uvp_rf", "fmc"):
            sd = rec[name]
            seen = set()
            for i, m in enumerate(sd.metadata):
                if m["acq"] not in seen:
                    seen.add(m["acq"])
                    items.append(SimpleNamespace(acq=m["acq"], t_ns=int(sd.t_host_ns[i])))
    placed = sensor_poses(al, [it.t_ns for it in items])
    truth = _true_poses(_truth(out / "run"), items)
    n_refused = 0
    for p, t in zip(placed, truth):
        if isinstance(p, Refusal):
            n_refused += 1
            assert p.acq is None and ("refused" in p.reason or "outside" in p.reason or "gap" in p.reason)
            continue
        assert isinstance(p, RigState) and isinstance(t, RigState)
        assert abs(p.depth - t.depth) < 5e-3 and abs(p.angle - t.angle) < 0.02, (p, t)
    assert n_refused >= 1
    if shift_s > 100:
        assert n_refused == len(items)
        with pytest.raises(DataError, match="could be placed"):
            process_run(run, tmp_path / "out")


def test_no_outlet_when_nothing_flows(tmp_path):
    cfg = survey.load_survey("survey-quick")
    cfg.outlets = ()
    cfg.background = (0.004, 0.0, -0.004)      # a current the beams see (4 mm/s down), but no sink
    cfg.stations = [st for st in cfg.stations if st.flow]
    res = survey.run_survey(cfg, tmp_path / "run")
    p = process_run(res.run_file, tmp_path / "out", exact_poses=False)
    assert p["leak"]["lines"] > p["leak"]["lines_without_flow"]         # gates measured the current
    assert p["leak"]["detected"] is False, p["leak"]
    assert "debris" not in p


def test_survey_config_errors_name_the_key(tmp_path):
    bad = tmp_path / "bad.toml"
    text = (survey._CONFIGS / "survey-quick.toml").read_text()
    bad.write_text(text.replace("depths = [0.50]", "depths = [0.59]", 1))
    with pytest.raises(ConfigError, match=r"station 0\] depths"):
        survey.load_survey(bad)
    bad.write_text(text.replace("prf = 1000.0", "prf = -1.0"))
    with pytest.raises(ConfigError, match=r"\[acquisition\] prf"):
        survey.load_survey(bad)
    bad.write_text(text + "\n[extra]\nx = 1\n")
    with pytest.raises(ConfigError, match="unknown key"):
        survey.load_survey(bad)


def test_stages_take_and_return_typed_records(quick_demo):
    """The pipeline's stages pass dataclasses, refusals included: UVPLine / TFMImage in the sensor
    frame, a RigState (or Refusal) per acquisition, LeakMap and DebrisProducts; the world
    positions of a line's gates are FrameChain.place of its RigState."""
    from fusion.pipeline import (DebrisProducts, LeakMap, TFMImage, UVPLine, _site, debris_products, leak_map,
                                 process_fmc, process_uvp)
    from fusion.timebase import ClockFit, Track

    _, out, s = quick_demo
    chain = load_frame_chain(DEFAULT_FRAMES)
    with read_recording(out / "run" / "run.h5") as rec:
        al = align(rec)
        uvp, fmc = process_uvp(rec, al), process_fmc(rec, al)
        tank, floor_z, _ = _site(rec.metadata)            # the site the summary's leak map used
    assert tank is not None and floor_z is not None
    assert isinstance(al.clock, ClockFit) and all(isinstance(t, Track) for t in (al.base, al.depth, al.yaw))
    assert uvp and all(isinstance(u, UVPLine) for u in uvp) and all(isinstance(f, TFMImage) for f in fmc)
    poses = sensor_poses(al, [u.t_ns for u in uvp])
    assert all(isinstance(p, RigState) for p in poses)
    pos, cov = chain.place(uvp[0].result.centroids, poses[0])
    want, want_cov = chain.to_world_cov(uvp[0].result.centroids, poses[0].pose, poses[0].depth, poses[0].angle,
                                        pose_cov=poses[0].pose_cov, depth_var=poses[0].depth_var,
                                        angle_var=poses[0].angle_var)
    np.testing.assert_array_equal(pos, want)
    np.testing.assert_array_equal(cov, want_cov)
    lk = leak_map(uvp, poses, chain, tank=tank, floor_z=floor_z)
    assert isinstance(lk, LeakMap) and lk.refused == [] and lk.fit is not None
    np.testing.assert_allclose(lk.fit.outlet, s["leak"]["outlet_m"], rtol=0, atol=1e-12)
    # a refused pose becomes the line's Refusal, with its acquisition
    bad = [Refusal(None, "cannot be placed: test")] + poses[1:]
    lk2 = leak_map(uvp, bad, chain)
    assert lk2.refused == [Refusal(uvp[0].acq, "cannot be placed: test")]
    db = debris_products(fmc, sensor_poses(al, [f.t_ns for f in fmc]), chain)
    assert isinstance(db, DebrisProducts) and db.n_images == len(fmc) and db.refused == []
