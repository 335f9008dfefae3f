"""Scenes, the simulated 14-channel pulser-receiver, the unplug policy and the CLI commands."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from acquisition.devices import scip, scip_emulator
from acquisition.errors import DeviceUnplugged
from acquisition.policy import ReconnectPolicy, pump
from acquisition.recorder import Recorder
from acquisition.runfile import open_run
from acquisition.scene import available_scenes, load_scene
from acquisition.simdevice import SimulatedArrayDevice, SimulatedEncoder
from acquisition.transport import virtual_pair
from fusion.cli import main
from ultrasound.errors import ConfigError, ParameterError

SMALL = """
[scene]
name = "small"
seed = 3
[device]
n_samples = 600
t0 = 50e-6
snr_db = 120.0
gain_db = 0.0
full_scale = 2000.0
[[shot]]
subarray = "upper"
[[shot]]
subarray = "lower"
theta = 0.1
[[point]]
position = [0.045, 0.0, 0.0085]
[[point]]
position = [0.050, 0.0, -0.0085]
amplitude = 0.5
[particles]
count = 5
region_min = [0.040, -0.005, -0.005]
region_max = [0.050, 0.005, 0.005]
velocity = [0.0, 0.1, 0.0]
amplitude = 0.01
[winch]
speed = 0.05
rate = 250.0
"""


@pytest.fixture
def small_scene(tmp_path):
    p = tmp_path / "small.toml"
    p.write_text(SMALL)
    return p


def test_shipped_scenes_load():
    assert {"demo-tank", "tank-wall"} <= set(available_scenes())
    s = load_scene("demo-tank")
    assert s.device["prf"] == 1000.0 and s.points.shape == (2, 3) and s.particles["count"] == 100
    assert load_scene("tank-wall").walls[0]["spacing"] == 2.5e-4


@pytest.mark.parametrize("edit, match", [
    (("n_samples = 600", "n_samples = 10"), r"small.toml: \[device\] n_samples = 10 samples is outside the allowed range \[16, 65536\]"),
    (("snr_db = 120.0", "snr_db = 120.0\nbogus = 1"), r"\[device\] has unknown key\(s\) \['bogus'\]"),
    (('subarray = "upper"', 'subarray = "left"'), r"\[shot 0\] subarray = 'left' must be"),
    (("position = [0.045, 0.0, 0.0085]", "position = [0.045, 0.0]"), r"\[point 0\] position"),
    (("position = [0.045, 0.0, 0.0085]", "position = [-0.01, 0.0, 0.0]"), r"in front of the sensor"),
    (("t0 = 50e-6", "t0 = 50e-6\nfs = 8e6"), r"\[device\] fs = 8e\+06 Hz must exceed"),
    (("t0 = 50e-6", "t0 = 50e-6\nprf = 19000.0"), r"\[device\] prf = 19000 Hz: the pulse period"),
    (("[scene]", "[scene\n"), r"not valid TOML"),
    (('[scene]\nname = "small"\nseed = 3\n', "scene = 5\n"), r"small.toml: \[scene\] = 5 must be a table"),
    (("[winch]", "[wall]\ncenter = [0.05, 0.0, 0.0]\nnormal = [-1.0, 0.0, 0.0]\nsize = [0.02, 0.02]\n[winch]"),
     r"small.toml: \[wall\] is a single table, but must be an array of tables: write \[\[wall\]\]"),
    (("[winch]", "[[winch]]"), r"\[winch\] is an array"),
    (("[particles]", "[particle]"), r"top level has unknown key\(s\) \['particle'\]"),
])
def test_scene_errors_name_file_key_and_range(tmp_path, edit, match):
    p = tmp_path / "small.toml"
    p.write_text(SMALL.replace(*edit, 1))
    with pytest.raises(ConfigError, match=match):
        load_scene(p)


def test_scene_shot_that_is_not_a_table(tmp_path):
    shots = '[[shot]]\nsubarray = "upper"\n[[shot]]\nsubarray = "lower"\ntheta = 0.1\n'
    p = tmp_path / "small.toml"
    p.write_text("shot = [1, 2]\n" + SMALL.replace(shots, ""))
    with pytest.raises(ConfigError, match=r"small.toml: \[\[shot\]\] entry 0 = 1 must be a table, not an integer"):
        load_scene(p)


def test_scene_that_is_not_utf8(tmp_path):
    p = tmp_path / "latin1.toml"
    p.write_bytes(SMALL.replace('"small"', '"sm\xe5ll"').encode("latin-1"))
    with pytest.raises(ConfigError, match=r"latin1.toml: the scene file is not UTF-8 text \(byte \d+ = 0xe5\)"):
        load_scene(p)


def test_missing_scene():
    with pytest.raises(ConfigError, match="unknown scene .no-such-scene.; shipped: demo-tank"):
        load_scene("no-such-scene")


def test_sim_device_rf_is_the_simulator_truth(small_scene):
    from ultrasound.array import load_probe
    from ultrasound.simulate import ReceiveWindow, transmit

    scene = load_scene(small_scene)
    scene.particles = None
    dev = SimulatedArrayDevice(scene)
    with pytest.raises(Exception, match="before arm"):
        dev.read()
    dev.arm()
    r0, r1 = dev.read(), dev.read()
    assert r0.payload.shape == (14, 600) and r0.payload.dtype == np.int16
    assert (r0.seq, r1.seq, r0.t_device, r1.t_device) == (0, 1, 0.0, 1e-3)
    probe = load_probe("rhinous-dual-4mhz")
    c = scene.c
    apod = np.r_[np.ones(7), np.zeros(7)]
    rf = transmit(probe, np.zeros(14), scene.points, scene.amplitudes, window=ReceiveWindow(c, 40e6, 600, 50e-6),
                  apodization=apod)
    np.testing.assert_array_equal(r0.payload, np.clip(np.rint(rf * 32767 / 2000.0), -32768, 32767))
    # the upper point's echo on upper channel 3 (centre element, under the point) at 2 r / c
    env = np.abs(r0.payload[3].astype(float))
    r = np.linalg.norm(scene.points[0] - probe.positions[3])
    t_peak = 50e-6 + np.argmax(env) / 40e6
    assert t_peak == pytest.approx(2 * r / c, abs=0.15e-6)
    # shot 1 fires the lower sub-array steered by 0.1 rad: its delays are the steering law
    from ultrasound.steering import delay_law
    d_lower = delay_law(probe.lower, c=c, theta=0.1, allow_grating_lobes=True)
    np.testing.assert_allclose(dev.describe()["attrs"]["delay_laws_s"][1][7:], d_lower)
    assert r1.metadata["shot"] == {"subarray": "lower", "theta": 0.1, "focus_range": None}
    with pytest.raises(ParameterError, match="gain_db"):
        dev.configure(gain_db=500)


def test_particles_move_between_pulses(small_scene):
    dev = SimulatedArrayDevice(small_scene)
    dev.arm()
    a = [dev.read().payload for _ in range(4)]
    assert not np.array_equal(a[0], a[2])        # same shot, particles advected by 0.1 m/s * 2 ms


def _region():
    return np.array([[0.020, -0.010, 0.004], [0.045, 0.010, 0.013]])


def test_fire_ensemble_is_the_simulator_truth_quantised():
    """fire_ensemble of a wall sink = ultrasound.simulate.ensemble with the same seed, at the
    device's gain and full scale, on the device clock (offset, drift) and the host stamps."""
    from ultrasound.simulate import Firing, PulseTrain, ReceiveWindow, Seeding, WallSink, ensemble
    from ultrasound.steering import delay_law

    field = WallSink(2e-4, outlet=(0.06, 0.0, 0.0085), wall_normal=(-1.0, 0.0, 0.0), background=(0.0, 0.001, 0.0))
    t_now = [3.0]
    dev = SimulatedArrayDevice(None, fs=20e6, n_samples=1400, snr_db=30.0, gain_db=6.0, full_scale=40.0, prf=2000.0,
                               clock=lambda: t_now[0], host_ns=lambda t: int(1e12 + t * 1e9) + 7,
                               clock_offset=12.5, clock_drift=2e-5, rng=11)
    with pytest.raises(Exception, match="not armed"):
        dev.fire_ensemble(field, n_pulses=8, region=_region(), n_particles=40)
    dev.arm()
    apod = np.hanning(9)[1:-1]
    recs = dev.fire_ensemble(field, n_pulses=10, region=_region(), n_particles=300, theta=0.1, focus_range=0.04,
                             apodization=apod, metadata={"acq": 4})
    ens = ensemble(dev.probe.upper, field, window=ReceiveWindow(dev.c, 20e6, 1400), pulses=PulseTrain(10, prf=2000.0),
                   seeding=Seeding(_region(), n_particles=300),
                   firing=Firing(theta=0.1, focus_range=0.04, apodization=apod), snr_db=30.0,
                   rng=np.random.default_rng(11))
    scale = 40.0 / 10 ** (6.0 / 20) / 32767
    assert dev.scale == pytest.approx(scale)
    assert len(recs) == 10
    for i, r in enumerate(recs):
        assert r.stream == "uvp_rf" and r.seq == i and r.payload.shape == (7, 1400) and r.payload.dtype == np.int16
        np.testing.assert_array_equal(r.payload, np.clip(np.rint(ens.rf[i].astype(np.float64) / scale), -32768, 32767))
        t = 3.0 + i / 2000.0
        assert r.t_device == pytest.approx(12.5 + (1 + 2e-5) * t, abs=1e-12)
        assert r.t_host_ns == int(1e12 + t * 1e9) + 7
        m = r.metadata
        assert (m["pulse"], m["n_pulses"], m["acq"], m["subarray"], m["theta"], m["focus_range"]) == \
            (i, 10, 4, "upper", 0.1, 0.04)
        assert m["scale"] == pytest.approx(scale) and m["clipped"] == 0
    np.testing.assert_allclose(recs[0].metadata["delays_s"], delay_law(dev.probe.upper, c=dev.c, theta=0.1,
                                                                        focus_range=0.04, allow_grating_lobes=True))
    np.testing.assert_allclose(recs[0].metadata["apodization"], apod)
    # particles moved between pulses: the RF changes
    assert not np.array_equal(recs[0].payload, recs[5].payload)
    # the next acquisition continues the stream's sequence numbers
    assert dev.fire_ensemble(field, n_pulses=8, region=_region(), n_particles=30, subarray="lower")[0].seq == 10


def test_fire_ensemble_refuses_bad_input():
    from ultrasound.simulate import Uniform
    dev = SimulatedArrayDevice(None, fs=20e6, n_samples=800)
    dev.arm()
    f = Uniform((0.01, 0.0, 0.0))
    with pytest.raises(ParameterError, match="subarray = 'both'"):
        dev.fire_ensemble(f, subarray="both", n_pulses=8, region=_region(), n_particles=10)
    with pytest.raises(ParameterError, match=r"n_pulses = 4 must be an integer in \[8, 4096\]"):
        dev.fire_ensemble(f, n_pulses=4, region=_region(), n_particles=10)
    with pytest.raises(ParameterError, match="FlowField"):
        dev.fire_ensemble("uniform", n_pulses=8, region=_region(), n_particles=10)
    with pytest.raises(ParameterError, match="no scene shots"):
        dev.read()


def test_capture_fmc_is_the_simulator_truth_quantised():
    from ultrasound.simulate import ReceiveWindow, full_matrix, mesh_scatterers, plane_mesh

    dev = SimulatedArrayDevice(None, fs=20e6, n_samples=900, t0=20e-6, snr_db=120.0, gain_db=0.0, full_scale=2000.0)
    dev.arm()
    pts = np.array([[0.035, 0.002, -0.0085], [0.040, -0.004, -0.0085]])
    r = dev.capture_fmc(pts, [1.0, 0.7], subarray="lower", metadata={"acq": 2})
    ref = full_matrix(dev.probe.lower, pts, [1.0, 0.7], window=ReceiveWindow(dev.c, 20e6, 900, 20e-6))
    np.testing.assert_array_equal(r.payload, np.clip(np.rint(ref.astype(np.float64) * 32767 / 2000), -32768, 32767))
    assert r.payload.shape == (7, 7, 900) and r.stream == "fmc" and r.seq == 0
    assert r.metadata["subarray"] == "lower" and r.metadata["acq"] == 2 and r.metadata["echo"]
    assert r.metadata["n_scatterers"] == 2 and r.metadata["clipped"] == 0
    # the centre element's pulse-echo of the nearer point peaks at 2 r / c
    el = dev.probe.lower.positions[3]
    t_peak = 20e-6 + np.argmax(np.abs(r.payload[3, 3].astype(float))) / 20e6
    assert t_peak == pytest.approx(2 * np.linalg.norm(pts[0] - el) / dev.c, abs=0.2e-6)
    np.testing.assert_array_equal(r.payload, r.payload.transpose(1, 0, 2))   # reciprocity survives quantisation
    # a surface (a plate facing the upper sub-array) through the same path, 30 dB more gain
    dev.configure(gain_db=30.0)
    v, f = plane_mesh((0.03, 0.0, 0.0085), (-1.0, 0.0, 0.0), (0.01, 0.004))
    surf = mesh_scatterers(v, f, spacing=2e-4)
    rs = dev.capture_fmc(surf)
    ref_s = full_matrix(dev.probe.upper, surf, window=ReceiveWindow(dev.c, 20e6, 900, 20e-6))
    fs_units = 2000 / 10 ** 1.5
    assert rs.metadata["scale"] == pytest.approx(fs_units / 32767) and rs.metadata["clipped"] == 0
    np.testing.assert_array_equal(rs.payload, np.clip(np.rint(ref_s.astype(np.float64) / (fs_units / 32767)),
                                                      -32768, 32767))
    # too much gain: the clipped samples are counted, the counts saturate
    dev.configure(gain_db=60.0)
    rc = dev.capture_fmc(pts)
    assert rc.metadata["clipped"] > 0 and int(np.abs(rc.payload.astype(int)).max()) >= 32767


def test_capture_fmc_of_empty_water_and_device_time():
    t_now = [0.5]
    dev = SimulatedArrayDevice(None, fs=20e6, n_samples=400, snr_db=30.0, rng=1, clock=lambda: t_now[0],
                               clock_offset=-2.0)
    dev.arm()
    r = dev.capture_fmc(None)
    assert not r.metadata["echo"] and r.metadata["n_scatterers"] == 0
    assert np.std(r.payload.astype(float)) == pytest.approx(1.0, rel=0.1)     # 1 count RMS receiver noise
    assert r.t_device == pytest.approx(-1.5)
    quiet = SimulatedArrayDevice(None, fs=20e6, n_samples=400, snr_db=120.0)
    quiet.arm()
    assert not np.any(quiet.capture_fmc(np.zeros((0, 3))).payload)
    with pytest.raises(ParameterError, match="scatterers must be"):
        quiet.capture_fmc(np.float64(1.0))


def test_device_settings_are_checked_all_or_nothing():
    dev = SimulatedArrayDevice(None)
    before = dict(dev.settings)
    with pytest.raises(ParameterError, match="pulse period"):
        dev.configure(n_samples=60000, fs=20e6)            # 3 ms record at 1 kHz PRF
    assert dev.settings == before
    with pytest.raises(ParameterError, match="fs = 5e\\+06 Hz must exceed"):
        dev.configure(fs=5e6)
    with pytest.raises(ParameterError, match="clock_drift"):
        SimulatedArrayDevice(None, clock_drift=0.5)
    with pytest.raises(ParameterError, match="without a scene"):
        SimulatedArrayDevice("demo-tank", probe="rhinous-dual-8mhz")


def test_encoder_counts():
    enc = SimulatedEncoder(speed=0.05, metres_per_count=1e-4, rate=250.0)
    vals = [int(enc.read().payload) for _ in range(6)]
    assert vals == [round(0.05 * k / 250.0 / 1e-4) for k in range(6)]


def _lidar_factory(links):
    """Open a fresh emulator + driver on a new virtual link (a re-plugged sensor)."""
    def open_device():
        host, dev = virtual_pair("utm30lx")
        emu = scip_emulator.ScipEmulator()
        stop = threading.Event()
        th = threading.Thread(target=emu.serve, args=(dev, stop), daemon=True)
        th.start()
        links.append((host, dev, stop, th))
        drv = scip.UTM30LX(host, timeout=10.0)
        drv.start_continuous(0, 1080, 1)
        return drv
    return open_device


class _Unplugger:
    def __init__(self, links, after):
        self.links, self.after, self.n = links, after, 0

    def __call__(self, record):
        self.n += 1
        if self.n == self.after:
            self.links[-1][1].unplug()          # pull the cable of the current link


@pytest.mark.parametrize("mode", ["reconnect", "error"])
def test_unplug_policy_and_gap_in_file(tmp_path, mode):
    links = []
    rec = Recorder(tmp_path / "run")
    rec.add_stream("lidar", dtype="u4", shape=(1081,), units="mm")
    policy = ReconnectPolicy(mode, max_attempts=3, backoff=0.01)
    if mode == "reconnect":
        stats = pump(_lidar_factory(links), rec, "lidar", n_records=8, policy=policy, read_timeout=10.0,
                     on_record=_Unplugger(links, 3))
        assert stats.records == 8 and stats.reconnects == 1 and len(links) == 2
    else:
        with pytest.raises(DeviceUnplugged):
            pump(_lidar_factory(links), rec, "lidar", n_records=8, policy=policy, read_timeout=10.0,
                 on_record=_Unplugger(links, 3))
    for _, _, stop, th in links:
        stop.set()
        th.join(5)
    rec.close()
    with open_run(tmp_path / "run" / "run.h5") as f:
        lid = f["lidar"]
        gaps = lid.gaps
        assert len(gaps) == 1 and gaps[0]["seq_before"] == 2 and b"unplugged" in gaps[0]["reason"]
        assert gaps[0]["t_end_ns"] >= gaps[0]["t_start_ns"]
        assert len(lid) == (8 if mode == "reconnect" else 3)
        np.testing.assert_array_equal(lid.read("seq"), np.arange(len(lid)))
        if mode == "reconnect":
            assert gaps[0]["seq_after"] == 3 and b"reconnected" in gaps[0]["reason"]


def test_cli_acquire_inspect_recover(tmp_path, small_scene, capsys):
    run = tmp_path / "run"
    assert main(["acquire", "--device", "sim", "--scene", str(small_scene), "--out", str(run),
                 "--records", "12", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "rf: 12 records" in out and "acquired 12 pulses" in out
    assert main(["inspect", str(run / "run.h5"), "--json", "--verify"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["streams"]["rf"]["records"] == 12 and info["streams"]["rf"]["shape"] == [14, 600]
    assert info["streams"]["rf"]["device_rate_hz"] == pytest.approx(1000.0)
    assert info["streams"]["winch"]["records"] == 3         # 250 Hz over 11 ms of device time
    assert info["verified"]
    (run / "run.h5").unlink()
    assert main(["recover", str(run)]) == 0
    assert "rf: 12 records" in capsys.readouterr().out
    assert main(["inspect", str(run)]) == 0
    assert "rf: 12 records of int16 (14, 600)" in capsys.readouterr().out
    # errors come back as clean messages and exit code 1
    assert main(["inspect", str(tmp_path / "nope.h5")]) == 1
    assert "no such run file" in capsys.readouterr().err
    assert main(["acquire", "--scene", str(small_scene), "--out", str(run), "--records", "1"]) == 1
    assert "already holds a journal" in capsys.readouterr().err
    assert main(["acquire", "--scene", str(small_scene), "--out", str(tmp_path / "r2")]) == 1
    assert "--records" in capsys.readouterr().err


def test_uff_export_reads_back_with_pyuff(tmp_path, small_scene, capsys):
    import pyuff_ustb as pyuff
    run = tmp_path / "run"
    assert main(["acquire", "--scene", str(small_scene), "--out", str(run), "--records", "7", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["export-uff", str(run), "--out", str(tmp_path / "x.uff")]) == 0
    assert "2 wave(s) x 3 frame(s), 1 trailing record" in capsys.readouterr().out
    ch = pyuff.Uff(str(tmp_path / "x.uff")).read("channel_data")
    assert ch.data.shape == (600, 14, 2, 3)
    assert ch.sampling_frequency == 40e6 and ch.initial_time == 50e-6 and ch.PRF == 1000.0
    with open_run(run / "run.h5") as f:
        rf = f["rf"].read("data")
    for frame in range(3):
        for wave in range(2):
            np.testing.assert_array_equal(ch.data[:, :, wave, frame], rf[2 * frame + wave].T)
    from ultrasound.array import load_probe
    pos = load_probe("rhinous-dual-4mhz").positions
    np.testing.assert_allclose(ch.probe.xyz, pos[:, [1, 2, 0]])
    assert ch.sequence[0].wavefront == pyuff.Wavefront.plane
    assert ch.sequence[1].source.elevation == pytest.approx(0.1)          # lower sub-array steered
    np.testing.assert_array_equal(ch.sequence[1].apodization.apodization_vector, np.r_[np.zeros(7), np.ones(7)])
    assert json.loads(ch.info)["coordinates"].startswith("UFF (x, y, z)")
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".x.") or p.name.endswith(".partial")]  # no temporary left
