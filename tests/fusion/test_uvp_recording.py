"""rhinous uvp RECORDING: a recording of the simulated device processed into a flow map."""

import json

import numpy as np
import pytest

from fusion.cli import main
from fusion.cli.uvp import process_recording
from ultrasound import ParameterError

SCENE = """
[scene]
name = "drift-along-x"
water_temperature = 20.0
seed = 3

[device]
probe = "rhinous-dual-4mhz"
fs = 20e6
n_samples = 1000
t0 = 40e-6
prf = 2000.0
gain_db = 0.0
snr_db = 30.0
full_scale = 50.0
allow_grating_lobes = true

[[shot]]
subarray = "upper"
theta = 0.0

[particles]
count = 600
region_min = [0.030, -0.012, 0.0055]
region_max = [0.060, 0.012, 0.0115]
velocity = [0.03, 0.0, 0.0]
amplitude = 0.05
"""


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    d = tmp_path_factory.mktemp("uvp_rec")
    scene = d / "scene.toml"
    scene.write_text(SCENE)
    run = d / "run"
    assert main(["acquire", "--scene", str(scene), "--out", str(run), "--records", "48", "--quiet"]) == 0
    return run


def test_recording_flow_matches_the_scene_velocity(recording, tmp_path, capsys):
    out = tmp_path / "uvp"
    assert main(["uvp", str(recording), "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["n_lines"] == 1 and s["n_pulses"] == 48 and s["prf_hz"] == pytest.approx(2000.0)
    assert s["n_gates"] >= 8 and s["n_valid"] >= 0.8 * s["n_gates"]
    # 30 mm/s along the beam (x); the chain's along-beam estimate against the scene's truth
    assert s["along_beam_rms_error_m_s"] < 0.05 * 0.03
    assert (out / "flow_map.h5").stat().st_size > 0 and (out / "flow_map.png").stat().st_size > 0
    assert "RMS error along the beams" in capsys.readouterr().out


def test_recording_errors_are_clear(recording, tmp_path):
    with pytest.raises(ParameterError, match="no stream 'nope'"):
        process_recording(recording / "run.h5", stream="nope")
    with pytest.raises(ParameterError, match="min_pulses"):
        process_recording(recording / "run.h5", min_pulses=100)
    assert main(["uvp", "--out", str(tmp_path)]) == 1


def test_recording_received_on_both_subarrays(recording, tmp_path):
    """--receive both: the upper-array shot's echoes on all 14 recorded channels, a 3-D fit per gate. With
    the seed probe the along-beam component stays as accurate as with 7 channels, the gates are flagged
    (ill-conditioned lateral components, never silently dropped), and the across-plane component z is
    now measured instead of fixed at 0."""
    fm7, truth, _ = process_recording(recording / "run.h5")
    fm14, truth14, meta = process_recording(recording / "run.h5", receive="both")
    assert meta["n_rx"] == 14 and meta["receive"] == "both"
    ok = fm14.valid
    assert ok.mean() >= 0.8
    err = np.sqrt(np.mean((fm14.axial[ok] - truth14["axial"][ok]) ** 2))
    assert err < 0.05 * 0.03
    assert np.all(fm7.covariance[:, 2, 2] == 0.0)                    # one plane: z is not observed
    assert np.all(fm14.covariance[ok, 2, 2] > 0.0)                   # both planes: it is, with its variance
    assert np.all(fm14.flagged[ok])                                  # seed probe: conditioning > 100
    out = tmp_path / "uvp14"
    assert main(["uvp", str(recording), "--receive", "both", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["n_rx"] == 14 and s["receive"] == "both"
    with pytest.raises(ParameterError, match="receive"):
        process_recording(recording / "run.h5", receive="all")


def _rewrite_rf_attrs(src, dst, edit):
    """Copy a run file, replacing the rf stream's attrs_json by ``edit(attrs)``."""
    import shutil

    import h5py
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        g = f["streams/rf"]
        g.attrs["attrs_json"] = json.dumps(edit(json.loads(g.attrs["attrs_json"])))
    return dst


def test_recordings_before_the_rf_schema_still_read(recording, tmp_path):
    """A recording of `rhinous acquire` from before the RF schema (settings.fs / settings.t0, no
    rf_schema keys) gives the same flow map; one without c_m_s is refused naming it."""
    from acquisition import FormatError, RFStreamInfo
    from acquisition.rfstream import RF_SCHEMA_VERSION

    src = recording / "run.h5"
    new_keys = {f for f in RFStreamInfo.__dataclass_fields__} | {"rf_schema"}
    legacy = {"device", "c_m_s", "probe", "counts_full_scale"}       # what the old describe() wrote

    def old_layout(a):
        assert a["rf_schema"] == RF_SCHEMA_VERSION and a["fs_hz"] == a["settings"]["fs"]
        return {k: v for k, v in a.items() if k not in new_keys or k in legacy}

    old = _rewrite_rf_attrs(src, tmp_path / "old.h5", old_layout)
    fm_new, _, meta_new = process_recording(src)
    fm_old, _, meta_old = process_recording(old)
    np.testing.assert_array_equal(fm_old.velocity, fm_new.velocity)
    assert meta_old["fs_hz"] == meta_new["fs_hz"] == 20e6
    no_c = _rewrite_rf_attrs(src, tmp_path / "no_c.h5", lambda a: {k: v for k, v in old_layout(a).items()
                                                                   if k != "c_m_s"})
    with pytest.raises(FormatError, match="'c_m_s'"):
        process_recording(no_c)
    no_fs = _rewrite_rf_attrs(src, tmp_path / "no_fs.h5", lambda a: {**{k: v for k, v in old_layout(a).items()},
                                                                     "settings": {}})
    with pytest.raises(FormatError, match="'fs_hz'"):
        process_recording(no_fs)
