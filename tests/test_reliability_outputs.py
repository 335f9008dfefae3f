"""Issue 17, items 3, 4, 5 and 9: no command writes over what it did not make, a full disk is one
line and loses nothing acknowledged, products are all-or-nothing, no planted link or recorded
probe name is followed.

The disk-full tests mount a real tmpfs where the machine allows it (root, or a CI runner with
``mount``) and are skipped with the reason otherwise; the in-process ENOSPC tests raise the OS
error at the layer that meets it (``os.write`` of a journal, the writer inside
:func:`acquisition.files.atomic_path`, the HDF5 library's message) and run everywhere.
"""

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

import acquisition.journal
from acquisition.errors import OutputError
from acquisition.files import (OUTPUT_MARKER, atomic_path, claim_output_dir, claim_output_file, write_json,
                               write_text)
from fusion.cli import main

REPO = Path(__file__).resolve().parents[1]

SCENE = """
[scene]
name = "outputs-small"
water_temperature = 20.0
seed = 1

[device]
probe = "rhinous-dual-4mhz"
fs = 20e6
n_samples = 600
t0 = 40e-6
prf = 1000.0
gain_db = 0.0
snr_db = 30.0
full_scale = 50.0
allow_grating_lobes = true

[[shot]]
subarray = "upper"
theta = 0.0

[particles]
count = 50
region_min = [0.030, -0.010, 0.004]
region_max = [0.050, 0.010, 0.010]
velocity = [0.02, 0.0, 0.0]
amplitude = 0.05
"""


def _tree(folder: Path) -> dict:
    """Every file under ``folder`` with its bytes (to show nothing changed)."""
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    f = tmp_path_factory.mktemp("scene") / "scene.toml"
    f.write_text(SCENE)
    return f


@pytest.fixture
def recording(scene, tmp_path, capsys):
    """A real recording of ``rhinous acquire`` (sim device, 16 pulses): run.json, journal/, run.h5."""
    run = tmp_path / "rec"
    assert main(["acquire", "--scene", str(scene), "--out", str(run), "--records", "16", "--quiet"]) == 0
    capsys.readouterr()
    return run


def _one_line_error(capsys, *words):
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    return err


# ---------------------------------------------------------------- item 3: commands destroy their inputs
def test_recover_never_writes_into_the_journal_or_onto_run_json(recording, capsys):
    before = _tree(recording)
    seg = recording / "journal" / "rf" / "seg-000000.rjl"
    assert main(["recover", str(recording), "--out", str(seg)]) == 1
    _one_line_error(capsys, str(seg), "a journal")
    assert main(["recover", str(recording), "--out", str(seg), "--force"]) == 1      # not even with --force
    _one_line_error(capsys, "a journal")
    assert main(["recover", str(recording), "--out", str(recording / "run.json")]) == 1
    _one_line_error(capsys, "run.json")
    assert main(["recover", str(recording), "--out", str(recording / "journal" / "rf" / "x.h5")]) == 1
    _one_line_error(capsys, "a journal")
    assert _tree(recording) == before
    # the journal is intact: recover in place (the run's own run.h5) still keeps every record, and
    # removes the temporary of a finalisation that was killed
    (recording / "run.h5").unlink()
    stale = recording / ".run.h5.k1ll3d.tmp"
    stale.mkdir(mode=0o700)
    (stale / "run.h5").write_bytes(b"\x89HDF half")
    assert main(["recover", str(recording)]) == 0
    out = capsys.readouterr().out
    assert "rf: 16 records" in out and "removed" in out and not stale.exists()
    assert h5py.is_hdf5(recording / "run.h5")


def test_recover_replaces_another_existing_file_only_with_force(recording, tmp_path, capsys):
    other = tmp_path / "notes.txt"
    other.write_text("mine")
    assert main(["recover", str(recording), "--out", str(other)]) == 1
    _one_line_error(capsys, str(other), "--force")
    assert other.read_text() == "mine"
    assert main(["recover", str(recording), "--out", str(other), "--force"]) == 0
    assert h5py.is_hdf5(other)
    # a run file of another recording is a run file: --force, never silently
    assert main(["recover", str(recording), "--out", str(tmp_path / "fresh.h5")]) == 0
    capsys.readouterr()
    assert main(["recover", str(recording), "--out", str(tmp_path / "fresh.h5")]) == 1
    _one_line_error(capsys, "a run file", "--force")


def test_export_uff_never_writes_over_its_input(recording, capsys):
    run_h5 = recording / "run.h5"
    before = run_h5.read_bytes()
    for src in (run_h5, recording):
        assert main(["export-uff", str(src), "--out", str(run_h5)]) == 1
        _one_line_error(capsys, str(run_h5), "own input")
        assert main(["export-uff", str(src), "--out", str(run_h5), "--force"]) == 1
        capsys.readouterr()
    assert main(["export-uff", str(run_h5), "--out", str(recording / "run.json")]) == 1
    _one_line_error(capsys, "run.json")
    assert run_h5.read_bytes() == before


@pytest.mark.parametrize("command", ["demo", "survey"])
def test_demo_and_survey_never_delete_a_recording_they_did_not_make(recording, tmp_path, command, capsys):
    out = tmp_path / "out"
    out.mkdir()
    shutil.copytree(recording, out / "run")           # a real acquire recording where DIR/run goes
    before = _tree(out)
    argv = ["demo", "--quick"] if command == "demo" else ["survey", "survey-quick"]
    assert main(argv + ["--out", str(out), "--quiet"]) == 1
    _one_line_error(capsys, str(out / "run"), "holds a recording", "never deleted")
    assert _tree(out) == before


def test_process_refuses_to_replace_files_in_a_folder_it_did_not_create(recording, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "leak_map.png").write_bytes(b"my own picture")
    assert main(["process", str(recording), "--out", str(out), "--quiet"]) == 1
    _one_line_error(capsys, str(out / "leak_map.png"), "--force")
    assert (out / "leak_map.png").read_bytes() == b"my own picture"
    assert sorted(p.name for p in out.iterdir()) == ["leak_map.png"]          # no marker, no staging left
    assert main(["process", str(recording), "--out", str(recording), "--quiet"]) == 1
    _one_line_error(capsys, "a run directory")


def test_uvp_and_acquire_outputs(recording, scene, tmp_path, capsys):
    out = tmp_path / "flows"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    assert main(["uvp", "--simulate", "uniform", "--pulses", "16", "--out", str(out), "--quiet"]) == 1
    _one_line_error(capsys, str(out / "summary.json"), "did not create")
    assert (out / "summary.json").read_text() == "{}"
    fresh = tmp_path / "flows2"
    for _ in range(2):                        # its own folder (marked): a second run replaces its files
        assert main(["uvp", "--simulate", "uniform", "--pulses", "16", "--out", str(fresh), "--quiet"]) == 0
    assert json.loads((fresh / OUTPUT_MARKER).read_text())["command"] == "uvp"
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "data.bin").write_bytes(b"x")
    assert main(["acquire", "--scene", str(scene), "--out", str(busy), "--records", "2", "--quiet"]) == 1
    _one_line_error(capsys, str(busy), "not empty")
    assert sorted(p.name for p in busy.iterdir()) == ["data.bin"]
    for bad in (busy / "data.bin", busy / "data.bin" / "run"):           # a file, inside a file
        assert main(["acquire", "--scene", str(scene), "--out", str(bad), "--records", "2", "--quiet"]) == 1
        _one_line_error(capsys, "is a file")


def test_claim_rules(tmp_path):
    """The one helper: new paths, the command's own marked folders, and nothing else without --force."""
    (tmp_path / "f.txt").write_text("x")
    with pytest.raises(OutputError, match="does not exist"):
        claim_output_file(tmp_path / "missing" / "a.uff", command="t")
    with pytest.raises(OutputError, match="is a folder"):
        claim_output_file(tmp_path, command="t")
    with pytest.raises(OutputError, match="exists; give --force"):
        claim_output_file(tmp_path / "f.txt", command="t")
    assert claim_output_file(tmp_path / "f.txt", command="t", force=True) == tmp_path / "f.txt"
    os.symlink(tmp_path / "f.txt", tmp_path / "link.uff")
    with pytest.raises(OutputError, match="symbolic link"):
        claim_output_file(tmp_path / "link.uff", command="t", force=True)
    with pytest.raises(OutputError, match="is a file"):
        claim_output_dir(tmp_path / "f.txt", command="process")
    with pytest.raises(OutputError, match="is a file"):
        claim_output_dir(tmp_path / "f.txt" / "sub", command="process")
    made = claim_output_dir(tmp_path / "new" / "deep", command="process")
    assert made.owned and json.loads((made.path / OUTPUT_MARKER).read_text())["command"] == "process"
    (made.path / "summary.json").write_text("{}")
    assert claim_output_dir(made.path, command="demo").owned              # same family: products
    assert not claim_output_dir(made.path, command="uvp").owned
    with pytest.raises(OutputError, match="did not create"):
        claim_output_dir(made.path, command="uvp").file("summary.json")


# ---------------------------------------------------------------- item 4: disk full and other I/O errors
def test_atomic_write_on_a_full_disk_is_one_line_and_keeps_the_old_file(tmp_path, monkeypatch):
    target = tmp_path / "summary.json"
    write_json(target, {"a": 1})
    real = Path.write_bytes

    def full(self, data):
        real(self, data[: len(data) // 2])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(Path, "write_bytes", full)
    with pytest.raises(OutputError) as ei:
        write_json(target, {"a": 2})
    msg = str(ei.value)
    assert str(target) in msg and "No space left on device" in msg and "free of" in msg and "\n" not in msg
    assert ei.value.errno == errno.ENOSPC
    monkeypatch.setattr(Path, "write_bytes", real)
    assert json.loads(target.read_text()) == {"a": 1} and sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]
    # h5py reports the same as an OSError whose text carries the errno
    with pytest.raises(OutputError, match="No space left on device"):
        with atomic_path(tmp_path / "p.h5"):
            raise OSError("Can't write data (file write failed: time = ..., errno = 28, "
                          "error message = 'No space left on device')")
    with pytest.raises(OutputError, match="Read-only file system"):
        with atomic_path(tmp_path / "q.txt"):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS))
    with pytest.raises(OSError, match="not an I/O"):              # other errors pass as they are
        with atomic_path(tmp_path / "r.txt"):
            raise OSError("not an I/O error")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_acquire_on_a_full_disk_one_line_then_recover_in_place(scene, tmp_path, monkeypatch, capsys):
    """ENOSPC from the journal's os.write after ~60 kB: one line naming the segment and the free space
    (and one saying run.h5 was not written and how recover makes it), no traceback, the journalled
    records on disk; once there is space, recover in place."""
    real = os.write
    budget = {"left": 60_000}

    def write(fd, data):
        if budget["left"] <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = min(len(data), budget["left"])
        budget["left"] -= n
        return real(fd, bytes(data[:n]))

    monkeypatch.setattr(acquisition.journal.os, "write", write)
    run = tmp_path / "run"
    assert main(["acquire", "--scene", str(scene), "--out", str(run), "--records", "40", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and "No space left on device" in err and "free of" in err and "seg-" in err, err
    print(err, file=sys.__stderr__)
    # closing the journal appends its final durability mark through the same os.write, which
    # fails too: finalising is then one more line naming recover, not a second traceback, and no
    # run.h5 (nor a partial one) is left under the final name
    assert "run.h5 not written" in err and f"rhinous recover {run}" in err, err
    assert not (run / "run.h5").exists()
    journalled = sum(fr.kind == acquisition.journal.KIND_RECORD
                     for p in acquisition.journal.segment_paths(run / "journal" / "rf")
                     for fr in acquisition.journal.scan_segment(p).frames)
    monkeypatch.setattr(acquisition.journal.os, "write", real)                 # space is back
    assert main(["recover", str(run)]) == 0                                    # in place: its own run file
    out = capsys.readouterr().out
    with h5py.File(run / "run.h5", "r") as f:
        n = f["streams/rf/data"].shape[0]
    assert 1 <= n < 40 and n == journalled and f"rf: {n} records" in out
    assert not [p.name for p in run.iterdir() if p.name.startswith(".")]           # no temporary left


_MAIN = "import sys; from fusion.cli import main; sys.exit(main(sys.argv[1:]))"


def _mount_tmpfs(where: Path, size: str) -> None:
    where.mkdir()
    try:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                           capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"cannot mount a tmpfs here ({exc}): the disk-full test needs one")
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or r.returncode}): the disk-full test needs one")


@pytest.fixture
def small_disk(tmp_path):
    where = tmp_path / "disk"
    _mount_tmpfs(where, "2m")
    yield where
    subprocess.run(["umount", str(where)], capture_output=True, timeout=20)


def test_acquire_on_a_real_full_tmpfs(scene, small_disk, tmp_path, capsys):
    """A 2 MiB tmpfs, 400 pulses of 16.8 kB: the journal fills it. One line, no double traceback
    from finalising, no file under a final name, every acknowledged record recovered."""
    run = small_disk / "run"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    r = subprocess.run([sys.executable, "-c", _MAIN, "acquire", "--scene", str(scene), "--out", str(run),
                        "--records", "400", "--quiet"], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 1, r
    assert "Traceback" not in r.stderr and "No space left on device" in r.stderr and "free of" in r.stderr, r.stderr
    assert str(run) in r.stderr
    assert not (run / "run.h5").exists() and not [p for p in run.iterdir() if p.name.startswith(".")]
    # space is back: move the run beside it (the tmpfs stays full) and recover in place
    big = tmp_path / "run"
    shutil.copytree(run, big)
    assert main(["recover", str(big)]) == 0
    out = capsys.readouterr().out
    with h5py.File(big / "run.h5", "r") as f:
        n = f["streams/rf/data"].shape[0]
    assert 50 <= n < 400 and f"rf: {n} records" in out
    # starting on the full disk: one line, nothing left under a final or temporary name
    run2 = small_disk / "run2"
    r = subprocess.run([sys.executable, "-c", _MAIN, "acquire", "--scene", str(scene), "--out", str(run2),
                        "--records", "5", "--quiet"], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 1 and "Traceback" not in r.stderr and "No space left" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) <= 2, r.stderr
    assert not run2.exists() or not [p for p in run2.rglob("*") if p.is_file()], list(run2.rglob("*"))
    # recover on the full disk itself: one line, no partial file left
    r = subprocess.run([sys.executable, "-c", _MAIN, "recover", str(run)], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 1 and "Traceback" not in r.stderr and "No space left" in r.stderr, r.stderr
    assert not (run / "run.h5").exists() and not [p for p in run.iterdir() if p.name.startswith(".")]


# ---------------------------------------------------------------- item 9: links and probe names
def test_planted_links_are_never_followed(scene, tmp_path, capsys):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    run = tmp_path / "run"
    run.mkdir()
    for name in ("run.h5.partial", "run.json.tmp", ".run.h5.tmp", ".run.json.tmp", "run.h5"):
        os.symlink(victim, run / name)
    assert main(["acquire", "--scene", str(scene), "--out", str(run), "--records", "3", "--quiet"]) == 1
    _one_line_error(capsys, "not empty")                  # a folder it did not create
    assert victim.read_text() == "precious"
    # a run of the recorder, then links planted before the finalisation writes run.h5
    from acquisition.recorder import Recorder
    run2 = tmp_path / "run2"
    with Recorder(run2) as rec:
        rec.add_stream("x", dtype="float32", shape=(4,))
        rec.record("x", np.arange(4, dtype=np.float32))
        for name in ("run.h5.partial", "run.h5", ".run.h5.tmp"):
            os.symlink(victim, run2 / name)
    assert victim.read_text() == "precious"
    assert (run2 / "run.h5").is_file() and not (run2 / "run.h5").is_symlink() and h5py.is_hdf5(run2 / "run.h5")
    # the private temporary folder: mode 0700, refused if anything exists under its name
    with atomic_path(tmp_path / "out.txt") as tmp:
        assert (tmp.parent.stat().st_mode & 0o777) == 0o700 and not tmp.exists()
        tmp.write_text("ok")
    assert (tmp_path / "out.txt").read_text() == "ok" and victim.read_text() == "precious"


def test_recorded_probe_name_is_never_opened_as_a_path(recording, tmp_path, capsys):
    """A run.h5 naming a local file as its probe: refused naming it (no file read); --probe overrides."""
    from ultrasound.array import load_recorded_probe
    from ultrasound.errors import ConfigError

    planted = tmp_path / "planted.toml"
    shutil.copy(REPO / "ultrasound" / "probes" / "rhinous-dual-4mhz.toml", planted)   # a valid probe file
    with pytest.raises(ConfigError, match="not a shipped probe"):
        load_recorded_probe(str(planted))
    with pytest.raises(ConfigError, match="not a shipped probe"):
        load_recorded_probe("../../../../etc/passwd")
    assert load_recorded_probe("rhinous-dual-4mhz").name == "rhinous-dual-4mhz"
    assert load_recorded_probe(str(planted), probe=str(planted)).name == "rhinous-dual-4mhz"
    crafted = tmp_path / "crafted.h5"
    shutil.copy(recording / "run.h5", crafted)
    with h5py.File(crafted, "a") as f:
        g = f["streams/rf"]
        a = json.loads(g.attrs["attrs_json"])
        a["probe"] = str(planted)
        g.attrs["attrs_json"] = json.dumps(a)
    assert main(["uvp", str(crafted), "--out", str(tmp_path / "u1"), "--quiet"]) == 1
    _one_line_error(capsys, str(planted), "not a shipped probe", "--probe")
    rc = main(["uvp", str(crafted), "--out", str(tmp_path / "u2"), "--quiet", "--probe", str(planted)])
    assert rc == 0, capsys.readouterr().err


# ---------------------------------------------------------------- item 5: products all-or-nothing
@pytest.fixture(scope="module")
def survey_run(tmp_path_factory):
    """A small simulated survey recording (one flow station, one FMC station) to process."""
    from fusion.sim import load_survey, run_survey
    cfg = load_survey("survey-quick")
    flow = [st for st in cfg.stations if st.flow][:1]
    fmc = [st for st in cfg.stations if st.fmc][:1]
    cfg.stations = flow + fmc
    d = tmp_path_factory.mktemp("survey")
    return run_survey(cfg, d / "run").run_file


_KILL = textwrap.dedent("""
    import os, signal, sys
    import fusion.pipeline as p
    def killed(*a, **k):
        os.kill(os.getpid(), signal.SIGKILL)          # between the leak products and the debris stage
    p.debris_products = killed
    from fusion.cli import main
    sys.exit(main(["process", sys.argv[1], "--out", sys.argv[2], "--quiet", "--backend", "numpy"]))
""")


def _process_killed(run, out):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    r = subprocess.run([sys.executable, "-c", _KILL, str(run), str(out)], capture_output=True, text=True,
                       env=env, timeout=600)
    assert r.returncode == -signal.SIGKILL, r


def test_killed_process_never_leaves_a_set_that_looks_complete(survey_run, tmp_path, capsys):
    from fusion.products.productset import MANIFEST, check_products
    from acquisition.errors import FormatError

    fresh = tmp_path / "fresh"
    _process_killed(survey_run, fresh)
    visible = sorted(p.name for p in fresh.iterdir() if not p.name.startswith("."))
    assert visible == [], visible               # the leak files sat in the staging folder only
    with pytest.raises(FormatError, match=MANIFEST):
        check_products(fresh)
    # a complete set, then a killed run over it: the old set is untouched and still checks
    assert main(["process", str(survey_run), "--out", str(fresh), "--quiet", "--backend", "numpy"]) == 0
    capsys.readouterr()
    assert not [p for p in fresh.iterdir() if p.name.endswith(".partial")]      # the stale staging removed
    files = check_products(fresh)
    assert {"summary.json", "products.h5", "leak_map.png", "debris_volume.vti"} <= set(files)
    before = _tree(fresh)
    _process_killed(survey_run, fresh)
    after = {k: v for k, v in _tree(fresh).items() if ".partial/" not in k}
    assert after == before
    assert check_products(fresh) == files
    # a mixture is detected: one product replaced behind the manifest's back
    write_text(fresh / "leak_map.png", "not the same picture")
    with pytest.raises(FormatError, match="leak_map.png"):
        check_products(fresh)


def test_failed_process_leaves_the_old_set_and_no_staging(survey_run, tmp_path, monkeypatch, capsys):
    import fusion.pipeline as pipeline
    from fusion.products.productset import check_products

    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("the user's own file")       # a folder process did not create
    assert main(["process", str(survey_run), "--out", str(out), "--quiet", "--backend", "numpy"]) == 0
    capsys.readouterr()
    assert not (out / OUTPUT_MARKER).exists()
    before = _tree(out)

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "debris_products", boom)
    with pytest.raises(KeyboardInterrupt):
        main(["process", str(survey_run), "--out", str(out), "--quiet", "--backend", "numpy"])
    # the second run was allowed (its own products, listed in the manifest) and failed at the debris
    assert _tree(out) == before and not [p for p in out.iterdir() if p.name.endswith(".partial")]
    check_products(out)
    assert (out / "notes.txt").read_text() == "the user's own file"
