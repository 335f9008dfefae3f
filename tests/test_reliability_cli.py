"""The command line on bad input: one line naming the value, a non-zero exit, no traceback.

Each case runs ``rhinous`` in a subprocess with ``RHINOUS_DEBUG=1`` (tests/conftest.py), so an
exception the project does not handle on purpose would show its traceback and fail the case:
passing means the command itself refused the input with a project error. Issue 17, items 6, 7.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from fusion.cli import main

ROOT = Path(__file__).resolve().parents[1]

SCENE = """
[scene]
name = "tiny"
[device]
n_samples = 600
t0 = 50e-6
[[point]]
position = [0.045, 0.0, 0.0085]
[winch]
speed = 0.05
rate = 250.0
"""


def rhinous(*argv, cwd, env=None, timeout=120):
    """Run the command line in a subprocess; returns (exit code, stdout, stderr)."""
    e = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
             RHINOUS_DEBUG="1", **(env or {}))
    p = subprocess.run([sys.executable, "-c", "import sys; from fusion.cli import main; sys.exit(main())",
                        *map(str, argv)], cwd=cwd, env=e, capture_output=True, text=True, timeout=timeout)
    return p.returncode, p.stdout, p.stderr


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A folder with a small recording (``run``), a plain file (``afile``) and crafted inputs."""
    d = tmp_path_factory.mktemp("reliability")
    (d / "scene.toml").write_text(SCENE)
    assert main(["acquire", "--device", "sim", "--scene", str(d / "scene.toml"), "--records", "6",
                 "--out", str(d / "run"), "--quiet"]) == 0
    (d / "afile").write_text("not a folder\n")
    (d / "scene5.toml").write_text("scene = 5\n[[point]]\nposition = [0.06, 0.0, 0.0]\n")
    (d / "shot12.toml").write_text("shot = [1, 2]\n[[point]]\nposition = [0.06, 0.0, 0.0]\n")
    (d / "wall.toml").write_text(SCENE + "[wall]\ncenter = [0.06, 0.0, 0.0]\nnormal = [-1.0, 0.0, 0.0]\n"
                                         "size = [0.02, 0.02]\n")
    (d / "latin1.toml").write_bytes(SCENE.replace('"tiny"', '"t\xefny"').encode("latin-1"))
    (d / "omgea.toml").write_text("[[step]]\nv = 0.1\nomgea = 0.5\nduration = 1.0\n")
    (d / "drive-latin1.toml").write_bytes(b"# d\xe9part\n[[step]]\nduration = 1.0\n")
    for name, craft in CRAFTED_RUNS.items():
        shutil.copy(d / "run" / "run.h5", d / name)
        with h5py.File(d / name, "r+") as f:
            craft(f)
    return d


def _replace(group, key, **kw):
    del group[key]
    group.create_dataset(key, **kw)


def _nan_rf(f):
    d = f["streams/rf/data"][...].astype(np.float32)
    d[3, 2, 100:110] = np.nan
    _replace(f["streams/rf"], "data", data=d, maxshape=(None, *d.shape[1:]))


def _declared_1e11_rows(f):
    """Every dataset of the winch stream declares 1e11 rows (chunked, never written: the file
    stays small, a reader that trusts the length allocates 745 GiB per column)."""
    g, n = f["streams/winch"], 10**11
    for key, dt in (("seq", "<i8"), ("t_host_ns", "<i8"), ("t_device", "<f8")):
        _replace(g, key, shape=(n,), dtype=dt, chunks=(4096,), maxshape=(None,))
    shp, dt = g["data"].shape[1:], g["data"].dtype
    _replace(g, "data", shape=(n, *shp), dtype=dt, chunks=(4096, *shp), maxshape=(None, *shp))
    _replace(g, "meta_offsets", shape=(n + 1,), dtype="<i8", chunks=(4096,), maxshape=(None,))


#: Crafted copies of the recording's run.h5 (made by the ``work`` fixture).
CRAFTED_RUNS = {
    "bad-attrs.h5": lambda f: f["streams/rf"].attrs.__setitem__("attrs_json", "{not json"),
    "int-attrs.h5": lambda f: f["streams/rf"].attrs.__setitem__("attrs_json", 5),
    "rank.h5": lambda f: _replace(f["streams/rf"], "data", data=np.zeros((6, 3), np.int16)),
    "scalar.h5": lambda f: _replace(f["streams/rf"], "data", data=np.int16(5)),
    "run-json.h5": lambda f: f.attrs.__setitem__("run_json", 7),
    "rows-1e11.h5": _declared_1e11_rows,
    "nan-rf.h5": _nan_rf,
}


def _acq(*extra, out="o"):
    return ("acquire", "--device", "sim", "--scene", "scene.toml", "--quiet", "--out", out, *extra)


CASES = {
    # --out that cannot be used: a file, inside a file, a file's missing folder
    "acquire-out-file": (_acq("--records", "2", out="afile"), "'afile' is a file"),
    "acquire-out-in-file": (_acq("--records", "2", out="afile/run"), "which is a file"),
    "uvp-out-file": (("uvp", "--simulate", "uniform", "--out", "afile"), "'afile' is a file"),
    "uvp-out-in-file": (("uvp", "--simulate", "uniform", "--out", "afile/x"), "which is a file"),
    "process-out-file": (("process", "run", "--out", "afile"), "'afile' is a file"),
    "process-out-in-file": (("process", "run", "--out", "afile/x"), "which is a file"),
    "recover-out-in-file": (("recover", "run", "--out", "afile/run.h5"), "which is a file"),
    "recover-out-missing-folder": (("recover", "run", "--out", "nofolder/run.h5"), "'nofolder/run.h5'"),
    "recover-out-folder": (("recover", "run", "--out", "run/journal"), "is a folder"),
    "export-uff-out-in-file": (("export-uff", "run", "--out", "afile/x.uff"), "which is a file"),
    "export-uff-out-missing-folder": (("export-uff", "run", "--out", "nofolder/x.uff"), "does not exist"),
    "image-out-file": (("image", "--simulate", "point", "--out", "afile"), "'afile' is a file"),
    "demo-out-file": (("demo", "--quick", "--out", "afile"), "'afile' is a file"),
    "survey-out-in-file": (("survey", "survey-quick", "--out", "afile/x"), "which is a file"),
    "vo-out-file": (("vo", "--out", "afile"), "'afile' is a file"),
    "import-out-file": (("import", "un0rick", "x.npz", "--out", "afile"), "'afile' is a file"),
    # scene and drive-script files
    "scene-5": (("acquire", "--scene", "scene5.toml", "--records", "2", "--out", "o"), "[scene] = 5"),
    "scene-shot-list": (("acquire", "--scene", "shot12.toml", "--records", "2", "--out", "o"),
                        "[[shot]] entry 0 = 1"),
    "scene-wall-table": (("acquire", "--scene", "wall.toml", "--records", "2", "--out", "o"), "[[wall]]"),
    "scene-not-utf8": (("acquire", "--scene", "latin1.toml", "--records", "2", "--out", "o"), "0xef"),
    "drive-omgea": (("robot", "--sim", "drive", "omgea.toml"), "'omgea'"),
    "drive-not-utf8": (("robot", "--sim", "drive", "drive-latin1.toml"), "0xe9"),
    # numbers
    "records-negative": (_acq("--records", "-5"), "--records -5"),
    "records-zero": (_acq("--records", "0"), "--records 0"),
    "duration-nan": (_acq("--duration", "nan"), "--duration nan"),
    "duration-negative": (_acq("--duration", "-1"), "--duration -1"),
    "duration-inf": (_acq("--duration", "inf"), "--duration inf"),
    "uvp-pulses-zero": (("uvp", "--simulate", "uniform", "--pulses", "0", "--out", "o"), "--pulses 0"),
    "uvp-pulses-huge": (("uvp", "--simulate", "uniform", "--pulses", "100000000", "--out", "o"),
                        "100000000 pulses"),
    # crafted run files
    "uvp-bad-attrs-json": (("uvp", "bad-attrs.h5", "--out", "o"), "attrs_json is not JSON"),
    "export-uff-int-attrs-json": (("export-uff", "int-attrs.h5", "--out", "o.uff"), "attrs_json is not JSON"),
    "inspect-data-rank": (("inspect", "rank.h5"), "has shape (6, 3) (rank 2); the stream declares payloads"),
    "inspect-scalar-data": (("inspect", "scalar.h5"), "/streams/rf/data is a scalar"),
    "inspect-run-json": (("inspect", "run-json.h5"), "root attribute run_json is int64"),
    "inspect-1e11-rows": (("inspect", "rows-1e11.h5"), "reading 100000000000 rows of dataset "
                                                      "/streams/winch/t_host_ns (int64, shape (100000000000,)) "
                                                      "needs 745 GiB, above the limit"),
    "process-1e11-rows": (("process", "rows-1e11.h5", "--out", "o"), "100000000000 rows"),
    "export-uff-nan-rf": (("export-uff", "nan-rf.h5", "--out", "o.uff"),
                          "record 3 (seq 3) holds 10 NaN/inf sample(s)"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_argument_is_one_line(work, case, monkeypatch, capsys):
    """In process, with RHINOUS_DEBUG=1: an exception that is not a project error propagates
    (and fails the case) instead of being folded into a line."""
    argv, named = CASES[case]
    if argv[0] == "export-uff" and not argv[1].startswith("run"):
        pytest.importorskip("pyuff_ustb")
    monkeypatch.chdir(work)
    rc = main(list(argv))
    err = capsys.readouterr().err
    assert rc != 0, f"{case}: exit 0\n{err}"
    assert "Traceback" not in err, f"{case}:\n{err}"
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"{case}: {len(lines)} lines on stderr:\n{err}"
    assert lines[0].startswith(f"rhinous {argv[0]}: error: ") and named in lines[0], f"{case}: {lines[0]}"
    assert not (work / "o.uff").exists(), f"{case}: wrote an output"
    if (work / "o").exists():   # process claims its output folder (only the marker) before reading the run
        from acquisition.files import OUTPUT_MARKER
        left = sorted(p.name for p in (work / "o").iterdir())
        assert left in ([], [OUTPUT_MARKER]), f"{case}: wrote an output: {left}"
        shutil.rmtree(work / "o")


@pytest.mark.parametrize("case", ["scene-5", "uvp-pulses-huge", "recover-out-in-file"])
def test_bad_argument_in_a_real_process(work, case):
    """The same as a user sees it: a separate process, one line on stderr, no traceback."""
    argv, named = CASES[case]
    rc, out, err = rhinous(*argv, cwd=work)
    assert rc == 1 and "Traceback" not in err, err
    assert err.strip().splitlines() == [err.strip()] and named in err


def test_an_unexpected_exception_is_one_line_unless_debug(monkeypatch, capsys):
    """A bug (an exception that is no project error) is one line and exit 70 for a user, and
    propagates with its traceback under --debug or RHINOUS_DEBUG=1 (as in this test suite)."""
    def broken(args):
        raise ZeroDivisionError("division by zero in a stage")

    parser_args = ["info"]
    monkeypatch.setattr("fusion.cli.build_parser", _parser_with(broken))
    with pytest.raises(ZeroDivisionError):
        main(parser_args)
    monkeypatch.delenv("RHINOUS_DEBUG")
    assert main(parser_args) == 70
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["rhinous info: internal error: ZeroDivisionError: division by zero in a stage "
                   "(run with --debug for the traceback)"]
    with pytest.raises(ZeroDivisionError):
        main(["--debug", *parser_args])


def test_out_of_memory_is_one_line(monkeypatch, capsys):
    def hungry(args):
        raise MemoryError("Unable to allocate 745 GiB")

    monkeypatch.setattr("fusion.cli.build_parser", _parser_with(hungry))
    with pytest.raises(MemoryError):
        main(["info"])                    # RHINOUS_DEBUG=1: propagates
    monkeypatch.delenv("RHINOUS_DEBUG")
    assert main(["info"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("rhinous info: error: out of memory: Unable to allocate 745 GiB")


def _parser_with(func):
    """A build_parser whose ``info`` command runs ``func``."""
    from fusion.cli import build_parser as real

    def build():
        p = real()
        for action in p._subparsers._group_actions:
            action.choices["info"].set_defaults(func=func)
        return p
    return build


def test_second_ctrl_c_while_finalising_still_writes_the_run(tmp_path, capsys):
    """Ctrl-C twice while ``run.h5`` is written: finalising goes on, one note, no traceback."""
    from acquisition.recorder import Recorder
    from fusion.cli.acquire import FINALISING_NOTE, _finalise

    class Interrupted(Recorder):
        def close(self):
            os.kill(os.getpid(), signal.SIGINT)      # the user presses Ctrl-C twice more
            os.kill(os.getpid(), signal.SIGINT)
            return super().close()

    rec = Interrupted(tmp_path / "run")
    rec.add_stream("s", dtype="f4", shape=(4,))
    for i in range(5):
        rec.record("s", np.full(4, i, np.float32))
    before = signal.getsignal(signal.SIGINT)
    report = _finalise(rec, {signal.SIGINT: before, signal.SIGTERM: signal.getsignal(signal.SIGTERM)})
    assert signal.getsignal(signal.SIGINT) is before
    assert capsys.readouterr().err.strip().splitlines() == [FINALISING_NOTE]
    assert report.records == 5
    from acquisition.runfile import open_run
    with open_run(tmp_path / "run" / "run.h5") as f:
        np.testing.assert_array_equal(f["s"].read("seq"), np.arange(5))


def _stream_json(text):
    return lambda d: (d / "journal" / "rf" / "stream.json").write_text(text)


def _append_frame_with_seq(seq):
    def craft(d):
        from acquisition.journal import KIND_RECORD, _frame
        head = json.loads((d / "journal" / "winch" / "stream.json").read_text())
        arr = np.zeros(head["shape"], dtype=head["dtype"])
        descr = json.dumps({"dtype": arr.dtype.str, "shape": list(arr.shape), "meta": {}}).encode()
        with open(d / "journal" / "winch" / "seg-000000.rjl", "ab") as fh:     # CRC-valid, seq out of range
            fh.write(_frame(KIND_RECORD, seq, 5, float("nan"), descr, arr.tobytes()))
    return craft


#: Crafted journals: each must still give back every record the recorder acknowledged.
CRAFTED_JOURNALS = {
    "stream-json-not-json": _stream_json("{not json"),
    "stream-json-a-list": _stream_json("[1, 2]"),
    "stream-json-bad-dtype": _stream_json(json.dumps({"stream": "rf", "dtype": "zz", "shape": [14, 600]})),
    "stream-json-bad-shape": _stream_json(json.dumps({"stream": "rf", "dtype": "<i2", "shape": "abc"})),
    "stream-json-huge-shape": _stream_json(json.dumps({"stream": "rf", "dtype": "<i2", "shape": [10**9, 10**9]})),
    "folder-named-like-a-segment": lambda d: (d / "journal" / "rf" / "seg-000001.rjl").mkdir(),
    "seq-2**64-1": _append_frame_with_seq(2**64 - 1),
    "seq-2**63": _append_frame_with_seq(2**63),
}


@pytest.mark.parametrize("case", sorted(CRAFTED_JOURNALS))
def test_recover_of_a_crafted_journal_keeps_every_good_record(work, tmp_path, case, capsys):
    """A crafted stream.json, a frame with seq 2**64-1 or a folder named like a segment was a
    traceback (AttributeError, TypeError, OverflowError, IsADirectoryError); now the crafted part
    is passed over and the acknowledged records are all in the run file. (Whether recover then
    exits non-zero for the damage it reports is the recover report's rule, issue 17 item 2.)"""
    from acquisition.runfile import open_run

    run = tmp_path / "run"
    shutil.copytree(work / "run", run, ignore=shutil.ignore_patterns("run.h5"))
    CRAFTED_JOURNALS[case](run)
    main(["recover", str(run)])
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    if case.startswith("stream-json"):      # the report says what was passed over, and why
        assert "stream.json" in out and "the segment header describes the stream" in out, out
    if case.startswith("folder"):
        assert "seg-000001.rjl is named like a journal segment but is not a file" in out, out
    with open_run(run / "run.h5") as f:
        np.testing.assert_array_equal(f["rf"].read("seq"), np.arange(6))
        assert f["rf"].read("data").shape == (6, 14, 600)
        assert len(f["winch"]) >= 1 and f["winch"].read("seq").max() < 2**63


def test_ctrl_c_storm_on_a_real_acquire_still_leaves_a_complete_run(work, tmp_path):
    """A user pressing Ctrl-C again and again (every 10 ms for 3 s) once ``acquire`` stops: the
    presses during finalising are deferred, so run.h5 holds every journalled record and no
    traceback is printed; a press after finalising is one 'interrupted' line (exit 130) or ends
    the interpreter as it exits.
    Run without RHINOUS_DEBUG, as a user runs it."""
    import time

    from acquisition.runfile import open_run

    env = {k: v for k, v in os.environ.items() if k != "RHINOUS_DEBUG"}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")
    run = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-c", "import sys; from fusion.cli import main; sys.exit(main())",
                          "acquire", "--device", "sim", "--scene", str(work / "scene.toml"), "--duration", "120",
                          "--quiet", "--out", str(run)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    try:
        seg = run / "journal" / "rf" / "seg-000000.rjl"
        deadline = time.monotonic() + 60
        while not (seg.exists() and seg.stat().st_size > 4_000_000) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert seg.exists(), "acquire did not start recording"
        end = time.monotonic() + 3.0
        while time.monotonic() < end and p.poll() is None:
            p.send_signal(signal.SIGINT)
            time.sleep(0.01)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert "Traceback" not in err, err
    # 0: finished; 130: a press after finalising reached main; -SIGINT: one reached the interpreter
    # as it exited, after main returned (nothing left to lose, and Python prints nothing)
    assert p.returncode in (0, 130, -signal.SIGINT), (p.returncode, err)
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert set(lines) <= {"rhinous acquire: interrupted",
                          "rhinous acquire: finishing the run file, please wait; the journal already holds every "
                          "acknowledged record (if this is killed, `rhinous recover RUN_DIR` finishes it)"}, err
    with open_run(run / "run.h5") as f:
        n = len(f["rf"])
        assert n > 100
        np.testing.assert_array_equal(f["rf"].read("seq"), np.arange(n))
        assert f.verify()["rf"] == n
