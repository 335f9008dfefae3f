"""The one RF stream schema: written by every RF writer, read (old layouts too) by every reader."""

from __future__ import annotations

import numpy as np
import pytest

from acquisition import FormatError, Recorder, RFStreamInfo, SimulatedArrayDevice
from acquisition.runfile import open_recording
from ultrasound.errors import ParameterError

#: what the survey wrote on uvp_rf before the schema (flat names, no rf_schema)
OLD_SURVEY_UVP = {"probe": "rhinous-dual-4mhz", "c_m_s": 1482.3, "device": "acquisition.SimulatedArrayDevice",
                  "counts_full_scale": 32767, "fs_hz": 20e6, "prf_hz": 2500.0, "t0_s": 0.0, "n_pulses": 32,
                  "gain_db": 20.0, "device_clock": "pulser (s)"}


def test_round_trip_and_validation():
    info = RFStreamInfo(fs_hz=20e6, n_channels=14, n_samples=1200, dtype="i2", t0_s=4e-5, prf_hz=1e3,
                        c_m_s=1482.0, f0_hz=4e6, probe="rhinous-dual-4mhz", stream="rf", gain_db=6.0)
    a = info.to_attrs()
    assert a["dtype"] == "int16" and a["rf_schema"] == 1
    assert RFStreamInfo.from_attrs(a) == info
    assert RFStreamInfo.from_attrs({**a, "scene": {"x": 1}}) == info          # extras are ignored
    with pytest.raises(ParameterError, match="fs_hz = -1"):
        RFStreamInfo(fs_hz=-1, n_channels=1, n_samples=1, dtype="i2")
    with pytest.raises(FormatError, match="rf_schema = 2"):
        RFStreamInfo.from_attrs({**a, "rf_schema": 2})
    with pytest.raises(FormatError, match="run.h5: /streams/rf: RF stream attribute 'fs_hz' is missing"):
        RFStreamInfo.from_attrs({"c_m_s": 1480.0}, dtype="i2", shape=(7, 10), source="run.h5: /streams/rf")
    with pytest.raises(FormatError, match="'c_m_s', 'prf_hz' are missing"):
        RFStreamInfo.from_attrs({"fs_hz": 1e6}, dtype="i2", shape=(7, 10)).require("c_m_s", "prf_hz")


def test_both_pre_schema_layouts_read():
    old_acquire = {"device": "sim", "settings": {"fs": 25e6, "t0": 1e-5, "prf": 800.0, "gain_db": 3.0},
                   "c_m_s": 1480.0, "probe": "rhinous-dual-4mhz", "counts_full_scale": 32767}
    a = RFStreamInfo.from_attrs(old_acquire, dtype="int16", shape=(14, 900), stream="rf")
    assert (a.fs_hz, a.t0_s, a.prf_hz, a.gain_db, a.n_channels, a.n_samples) == (25e6, 1e-5, 800.0, 3.0, 14, 900)
    b = RFStreamInfo.from_attrs(OLD_SURVEY_UVP, dtype="int16", shape=(7, 700), stream="uvp_rf")
    assert (b.fs_hz, b.prf_hz, b.c_m_s, b.stream, b.n_channels) == (20e6, 2500.0, 1482.3, "uvp_rf", 7)


def test_the_simulated_device_writes_the_schema_it_records():
    dev = SimulatedArrayDevice("demo-tank", n_samples=300)
    a = dev.describe()["attrs"]
    info = RFStreamInfo.from_attrs(a)
    s = dev.settings
    assert (info.fs_hz, info.t0_s, info.prf_hz, info.gain_db) == (s["fs"], s["t0"], s["prf"], s["gain_db"])
    assert (info.c_m_s, info.probe, info.n_channels, info.n_samples) == (dev.c, dev.scene.probe, 14, 300)
    assert info.f0_hz == dev.probe.upper.f0


def _run_with(tmp_path, uvp_attrs):
    rec = Recorder(tmp_path / "run")
    for name in ("vo_pose", "wheel_odometry", "winch_depth", "sensor_yaw"):
        rec.add_stream(name, dtype="f8", shape=(2,))
        rec.record(name, np.zeros(2))
    rec.add_stream("uvp_rf", dtype="i2", shape=(7, 50), units="counts", attrs=uvp_attrs)
    rec.record("uvp_rf", np.zeros((7, 50), np.int16), t_device=0.0, metadata={"acq": 0})
    rec.close()
    return tmp_path / "run"


def test_the_pipeline_reads_old_survey_recordings_through_runfile(tmp_path):
    """fusion's reader gets the RF schema from acquisition.runfile, for the old survey layout too."""
    from fusion.pipeline import read_recording
    run = _run_with(tmp_path, OLD_SURVEY_UVP)
    with open_recording(run) as r:
        sd = r["uvp_rf"]
        assert sd.rf.fs_hz == 20e6 and sd.attrs["rf_schema"] == 1 and sd.attrs["n_pulses"] == 32
        assert sd.metadata == [{"acq": 0}] and sd.payload().shape == (1, 7, 50)
        assert r["vo_pose"].rf is None
    with read_recording(run) as rec:
        assert rec["uvp_rf"].attrs["prf_hz"] == 2500.0 and rec["uvp_rf"].rf.c_m_s == 1482.3


def test_the_pipeline_names_a_missing_rf_attribute(tmp_path):
    from fusion.pipeline import read_recording
    run = _run_with(tmp_path, {k: v for k, v in OLD_SURVEY_UVP.items() if k != "prf_hz"})
    with pytest.raises(FormatError, match="/streams/uvp_rf: RF stream attribute 'prf_hz' is missing"):
        read_recording(run)
