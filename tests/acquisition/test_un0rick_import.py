"""Real un0rick captures (un0usb .npz) into run files: decode, round trip, CLI, echoes.

Both real captures of ``shared/reference/data/un0rick`` (kelu124/un0rick usb/), 32 lines
of 16384 samples each, saved by the maker's library from real boards.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from acquisition.devices import un0rick
from acquisition.devices.un0rick_import import capture_from_arrays, capture_record, import_capture, read_un0usb_npz
from acquisition.errors import FormatError
from acquisition.runfile import open_run
from fusion.cli import main

DATA = Path("/work/shared/reference/data/un0rick")
FILES = sorted(DATA.glob("*.npz"))
SETTINGS = ("t_on", "t_off", "t_inter", "t_delay", "dac", "doublerate", "nblines", "author", "version")

pytestmark = pytest.mark.skipif(len(FILES) != 2, reason="the two real un0rick captures are not present")


def raw(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module", params=[f.name for f in FILES])
def capture(request):
    path = DATA / request.param
    return path, raw(path), read_un0usb_npz(path)


def test_decode_gives_the_exact_codes_and_settings(capture):
    path, arrays, cap = capture
    sig = arrays["signal"]
    # the maker's conversion, applied to the recovered codes, gives the saved volts exactly
    np.testing.assert_array_equal((2 / 1024) * ((cap.codes.astype(np.int64) & 1023) - 512), sig)
    np.testing.assert_array_equal(un0rick.codes_to_volts(cap.codes), sig)
    assert cap.codes.shape == (32, 16384) and cap.codes.dtype == np.uint16
    for k in SETTINGS:
        assert cap.settings[k] == int(arrays[k]), k
    assert cap.settings["gain"] == arrays["gain"].tolist() == un0rick.default_tgc().tolist()
    assert cap.settings["timestamp"] == str(arrays["timestamp"])
    desc, rec = capture_record(cap)
    assert rec.metadata["registers"]["POFFW"] == [int(arrays["t_off"])]
    assert rec.metadata["registers"]["INITDEL"] == [int(arrays["t_delay"])]
    assert desc["shape"] == (32, 16384) and desc["attrs"]["fs_hz"] == 63.75e6


def test_import_round_trip_inspect_and_export_uff(capture, tmp_path, capsys):
    import pyuff_ustb as pyuff

    path, arrays, cap = capture
    run = tmp_path / "run"
    assert main(["import", "un0rick", str(path), "--out", str(run), "--c", "1480", "--f0", "3.5e6"]) == 0
    with open_run(run / "run.h5") as r:
        view = r["rf"]
        assert len(view) == 1
        rec = view.record(0)
        np.testing.assert_array_equal(rec.payload, cap.codes)
        np.testing.assert_array_equal(un0rick.codes_to_volts(rec.payload), arrays["signal"])
        info = view.rf_info()
        assert (info.fs_hz, info.n_channels, info.n_samples, info.c_m_s, info.device) == \
            (63.75e6, 32, 16384, 1480.0, "un0rick")
        meta = r.metadata["metadata"]
        for k in SETTINGS:
            assert meta["settings"][k] == int(arrays[k]) == rec.metadata["settings"][k], k
        assert meta["settings"]["gain"] == arrays["gain"].tolist() == rec.metadata["registers"]["DACGAIN"]
        assert meta["fs_hz"] == 63.75e6 and meta["source_file"] == str(path)
    capsys.readouterr()
    assert main(["inspect", str(run), "--json", "--verify"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["streams"]["rf"]["shape"] == [32, 16384] and out["verified"]
    assert out["metadata"]["metadata"]["settings"]["t_on"] == int(arrays["t_on"])
    assert main(["export-uff", str(run), "--out", str(tmp_path / "x.uff")]) == 0
    ch = pyuff.Uff(str(tmp_path / "x.uff")).read("channel_data")
    data = np.asarray(ch.data)
    assert float(ch.sampling_frequency) == 63.75e6 and float(ch.sound_speed) == 1480.0
    assert data.shape == (16384, 1, 1, 32)               # [time x channel x wave x frame], a frame per line
    np.testing.assert_array_equal(data[:, 0, 0, :].T, cap.codes)


def test_import_refuses_to_overwrite_and_names_bad_values(tmp_path, capsys):
    path = FILES[0]
    before = path.read_bytes()
    run = tmp_path / "run"
    assert main(["import", "un0rick", str(path), "--out", str(run)]) == 0
    capsys.readouterr()
    assert main(["import", "un0rick", str(path), "--out", str(run)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("rhinous import: error: out = ") and "never overwrites" in err and err.count("\n") == 1
    assert main(["import", "un0rick", str(path), "--out", str(path)]) == 1
    assert path.read_bytes() == before
    assert main(["export-uff", str(run)]) == 1            # no speed of sound stated
    assert "import with --c" in capsys.readouterr().err
    arrays = raw(path)
    with pytest.raises(FormatError, match=r"t_on = 300 must be an integer in \[0, 255\]"):
        capture_from_arrays({**arrays, "t_on": np.array(300)})
    with pytest.raises(FormatError, match=r"signal\[3, 7\] = 0.001 V is not \(code - 512\) / 512"):
        sig = arrays["signal"].copy()
        sig[3, 7] = 0.001
        capture_from_arrays({**arrays, "signal": sig})
    with pytest.raises(FormatError, match=r"nblines = 31 needs float volts of shape \(31, 16384\)"):
        capture_from_arrays({**arrays, "nblines": np.array(31)})
    with pytest.raises(FormatError, match="has no 'dac'"):
        capture_from_arrays({k: v for k, v in arrays.items() if k != "dac"})
    with pytest.raises(FormatError, match=r"gain must be 32 integers in \[0, 1023\]"):
        capture_from_arrays({**arrays, "gain": arrays["gain"] + 200})
    with pytest.raises(FormatError, match="does not exist"):
        read_un0usb_npz(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(FormatError, match="is not an un0usb .npz capture"):
        import_capture(tmp_path / "junk.npz", tmp_path / "r2")
    assert not (tmp_path / "r2").exists()


def first_echoes(codes, *, gate_s=16e-6, f_band=(1.5e6, 6e6)):
    """First echo after the transmit's ring-down on every line, by the project's chain:
    ultrasound.signal.bandpass -> envelope -> fusion.debris.surface.first_echo_points (-6 dB)."""
    from fusion.debris.surface import first_echo_points
    from ultrasound.signal import bandpass, envelope

    fs = un0rick.FS
    env = envelope(bandpass(codes.astype(np.float64) - 512.0, fs, *f_band))
    k0 = int(round(gate_s * fs))
    t = np.arange(codes.shape[1]) / fs
    pos = np.zeros((codes.shape[1] - k0, codes.shape[0], 3))
    pos[..., 0] = t[k0:, None]
    pts, _ = first_echo_points(env[:, k0:].T, pos, threshold_db=-6.0)
    return pts[:, 0], env


@pytest.mark.parametrize("name", [f.name for f in FILES])
def test_echoes_at_the_same_depth_on_all_32_lines(name):
    """The lines are successive pulses on a still target: every line finds its echo at the same time."""
    cap = read_un0usb_npz(DATA / name)
    t, env = first_echoes(cap.codes)
    assert len(t) == 32                                   # every line has its echo
    k = np.rint(t * un0rick.FS).astype(int)
    assert k.max() - k.min() <= 3                         # within 3 samples (47 ns, 0.035 mm in water)
    t1 = float(np.median(t))
    assert 20e-6 < t1 < 45e-6
    if name.endswith("_ndt.npz"):
        # a reverberating path: the next echo comes back after twice the first round trip
        lo = int(1.5 * t1 * un0rick.FS)
        hi = int(2.5 * t1 * un0rick.FS)
        t2 = (np.argmax(env[:, lo:hi], axis=1) + lo) / un0rick.FS
        assert np.ptp(np.rint(t2 * un0rick.FS)) <= 4
        assert float(np.median(t2)) / t1 == pytest.approx(2.0, rel=0.01)
