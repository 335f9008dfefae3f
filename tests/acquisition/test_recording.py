"""Recorder, journal, HDF5 run file and recovery (acquisition issue, step 1)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from acquisition.errors import FormatError, RecordingError
from acquisition.journal import encode_record_frame, scan_segment, segment_paths
from acquisition.records import Record
from acquisition.recorder import Recorder, recover
from acquisition.runfile import SCHEMA_VERSION, open_run
from ultrasound.errors import ParameterError, ShapeError

REPO = Path(__file__).resolve().parents[2]


def payload(seq: int) -> np.ndarray:
    """Deterministic RF-like payload for sequence number ``seq``."""
    return ((np.arange(14 * 50, dtype=np.int64).reshape(14, 50) * 7 + seq * 131) % 4001 - 2000).astype(np.int16)


def make_run(tmp_path, n=300, **kw):
    run = tmp_path / "run"
    rec = Recorder(run, metadata={"scene": "unit"}, **kw)
    rec.add_stream("rf", dtype="i2", shape=(14, 50), units="counts", description="RF")
    rec.add_stream("enc", dtype="i8", shape=(), units="counts")
    for i in range(n):
        rec.record("rf", payload(i), metadata={"i": i}, t_device=i * 1e-3)
        rec.record("enc", np.int64(3 * i))
    return run, rec


def test_round_trip_records_metadata_and_gaps(tmp_path):
    run, rec = make_run(tmp_path, n=200, segment_bytes=64 * 1024)
    rec.add_gap("enc", 10, 20, "reconnect", seq_before=199, seq_after=200)
    report = rec.close()
    assert report.records == 400 and report.torn_tail_bytes == 0
    assert report.streams["rf"].segments > 1          # rotated by size
    with open_run(run / "run.h5") as f:
        assert f.metadata["metadata"] == {"scene": "unit"}
        rf = f["rf"]
        assert len(rf) == 200 and rf.units == "counts"
        np.testing.assert_array_equal(rf.read("seq"), np.arange(200))
        r = rf.record(123)
        np.testing.assert_array_equal(r.payload, payload(123))
        assert r.metadata == {"i": 123} and r.t_device == pytest.approx(0.123)
        assert np.all(np.diff(rf.read("t_host_ns")) >= 0)
        enc = f["enc"]
        assert enc.record(5).t_device is None and int(enc.record(5).payload) == 15
        gaps = enc.gaps
        assert len(gaps) == 1 and gaps[0]["reason"] == b"reconnect" and gaps[0]["t_end_ns"] == 20
        assert f.verify() == {"enc": 200, "rf": 200}
        ds = f.h5["streams/rf/data"]
        assert ds.fletcher32 and ds.maxshape[0] is None and ds.chunks is not None
        assert f.h5.attrs["schema_version"] == SCHEMA_VERSION


def test_record_from_several_threads_on_one_stream(tmp_path):
    """Two threads x 5000 records on one stream: none refused (377 were), distinct rising seq,
    each thread's records in its own order, every acknowledged record in the journal and the run
    file (issue 17 item 8)."""
    import threading

    rec = Recorder(tmp_path / "run", fsync_every=16)
    rec.add_stream("enc", dtype="i8", shape=(2,))
    acked = {0: [], 1: []}
    errors = []
    start = threading.Barrier(2)

    def produce(k):
        start.wait()
        try:
            for i in range(5000):
                acked[k].append(rec.record("enc", np.array([k, i], np.int64)).seq)
        except Exception as exc:          # noqa: BLE001 - collected and asserted below
            errors.append(exc)

    threads = [threading.Thread(target=produce, args=(k,)) for k in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert sorted(acked[0] + acked[1]) == list(range(10000))
    assert all(np.all(np.diff(acked[k]) > 0) for k in (0, 1))
    report = rec.close()
    assert report.records == 10000 and report.torn_tail_bytes == 0
    with open_run(tmp_path / "run" / "run.h5") as f:
        enc = f["enc"]
        np.testing.assert_array_equal(enc.read("seq"), np.arange(10000))
        data = enc.read()
        for k in (0, 1):                  # each payload sits at the seq its thread was given
            np.testing.assert_array_equal(data[acked[k]], np.column_stack([np.full(5000, k), np.arange(5000)]))


def test_acknowledged_means_fsynced_and_counts(tmp_path):
    acks = []
    run, rec = make_run(tmp_path, n=0, fsync_every=8, fsync_interval=10.0,
                        on_durable=lambda s, q: acks.append((s, q)))
    for i in range(16):
        rec.record("rf", payload(i))
    rec.wait_durable("rf", 15, timeout=5.0)
    assert rec.durable_seq("rf") == 15 and ("rf", 15) in acks
    rec.close(finalize=False)
    assert not (run / "run.h5").exists()
    assert recover(run).streams["rf"].records == 16


def test_bad_inputs_raise_clear_errors(tmp_path):
    run, rec = make_run(tmp_path, n=2)
    with pytest.raises(ShapeError, match=r"declared as dtype int16 shape \(14, 50\)"):
        rec.record("rf", np.zeros((14, 49), np.int16))
    with pytest.raises(RecordingError, match="not declared"):
        rec.record("nope", np.zeros(1))
    with pytest.raises(RecordingError, match="not above the last recorded seq 1"):
        rec.append(Record("rf", 1, 0, None, payload(1)))
    with pytest.raises(ParameterError, match="stream name"):
        rec.add_stream("bad/name", dtype="f4", shape=(1,))
    with pytest.raises(RecordingError, match="not JSON-serialisable"):
        rec.record("enc", np.int64(1), metadata={"x": object()})
    rec.close()
    with pytest.raises(RecordingError, match="closed"):
        rec.record("enc", np.int64(1))
    with pytest.raises(RecordingError, match="already holds a journal"):
        Recorder(run)
    with pytest.raises(ParameterError, match="fsync_every"):
        Recorder(tmp_path / "x", fsync_every=0)


def test_recovery_skips_corrupt_frame_and_reports_torn_tail(tmp_path):
    run, rec = make_run(tmp_path, n=50)
    rec.close(finalize=False)
    seg = segment_paths(run / "journal" / "rf")[0]
    frames = scan_segment(seg).frames
    raw = bytearray(seg.read_bytes())
    raw[frames[10].offset + 60] ^= 0x10                  # damage record 10's body
    raw += encode_record_frame(50, 0, None, payload(50))[:-7]  # a torn last frame
    seg.write_bytes(bytes(raw))
    report = recover(run)
    s = report.streams["rf"]
    assert s.records == 49 and s.bad_frames == 1 and s.torn_tail_bytes > 0
    assert "torn tail" in report.summary() and "1 corrupt frame" in report.summary()
    with open_run(run / "run.h5") as f:
        seqs = f["rf"].read("seq")
        assert 10 not in seqs and len(seqs) == 49
        gaps = f["rf"].gaps
        assert gaps[0]["seq_before"] == 9 and gaps[0]["seq_after"] == 11
        for i in (0, 9, 10, 48):
            np.testing.assert_array_equal(f["rf"].record(i).payload, payload(int(seqs[i])))


def test_corrupted_or_foreign_hdf5_gives_clear_error(tmp_path):
    run, rec = make_run(tmp_path, n=400)
    rec.close()
    path = run / "run.h5"
    # flip bytes inside the first chunk of /streams/rf/data: Fletcher-32 must catch it
    with h5py.File(path, "r") as f:
        off = f["streams/rf/data"].id.get_chunk_info(0).byte_offset
    bad = tmp_path / "bad.h5"
    raw = bytearray(path.read_bytes())
    raw[off + 100] ^= 0xFF
    bad.write_bytes(bytes(raw))
    with open_run(bad) as f:
        with pytest.raises(FormatError, match=r"/streams/rf/data is corrupted"):
            f.verify()
    trunc = tmp_path / "trunc.h5"
    trunc.write_bytes(path.read_bytes()[: len(raw) // 3])
    with pytest.raises(FormatError, match="not a readable HDF5 file"):
        open_run(trunc)
    other = tmp_path / "other.h5"
    other.write_bytes(path.read_bytes())
    with h5py.File(other, "a") as f:
        f.attrs["schema_version"] = SCHEMA_VERSION + 1
    with pytest.raises(FormatError, match="schema_version"):
        open_run(other)
    with h5py.File(other, "a") as f:
        f.attrs["schema_version"] = SCHEMA_VERSION
        del f["streams/enc/t_device"]
    with pytest.raises(FormatError, match="/streams/enc/t_device is missing"):
        open_run(other)
    with pytest.raises(FormatError, match="no such run file"):
        open_run(tmp_path / "missing.h5")


CHILD = textwrap.dedent("""
    import sys, numpy as np
    sys.path.insert(0, {repo!r})
    from acquisition.recorder import Recorder
    def payload(seq):
        return ((np.arange(700, dtype=np.int64).reshape(14, 50) * 7 + seq * 131) % 4001 - 2000).astype(np.int16)
    def ack(stream, seq):
        sys.stdout.write(f"ACK {{stream}} {{seq}}\\n"); sys.stdout.flush()
    rec = Recorder({run!r}, fsync_every=16, fsync_interval=0.02, segment_bytes=256 * 1024,
                   on_durable=ack)
    rec.add_stream("rf", dtype="i2", shape=(14, 50), units="counts")
    rec.add_stream("enc", dtype="i8", shape=(), units="counts")
    i = 0
    while True:
        rec.record("rf", payload(i))
        rec.record("enc", np.int64(i))
        i += 1
""")


def test_sigkill_loses_no_acknowledged_record(tmp_path):
    run = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-c", CHILD.format(repo=str(REPO), run=str(run))],
                            stdout=subprocess.PIPE, text=True, cwd=REPO)
    acked = {"rf": -1, "enc": -1}
    deadline = time.monotonic() + 60
    try:
        while min(acked.values()) < 2000 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            _, stream, seq = line.split()
            acked[stream] = max(acked[stream], int(seq))
        os.kill(proc.pid, signal.SIGKILL)      # mid-run: the producer is still writing
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert acked["rf"] >= 2000, acked
    report = recover(run)
    assert report.streams["rf"].bad_frames == 0
    assert report.lost_acknowledged == 0          # the torn tail was never acknowledged
    with open_run(run / "run.h5") as f:
        for name in ("rf", "enc"):
            seqs = f[name].read("seq")
            # every acknowledged record is there, contiguous from 0
            assert len(seqs) >= acked[name] + 1
            np.testing.assert_array_equal(seqs, np.arange(len(seqs)))
            assert len(f[name].gaps) == 0
        data = f["rf"].read("data")
        for i in (0, acked["rf"] // 2, acked["rf"], len(data) - 1):
            np.testing.assert_array_equal(data[i], payload(i))
        np.testing.assert_array_equal(f["enc"].read("data"), np.arange(len(f["enc"])))
        f.verify()
    assert json.loads((run / "run.json").read_text())["fsync_every"] == 16


def test_journal_scanner_never_accepts_a_damaged_frame(tmp_path):
    """Random bit flips, byte bursts and truncations of a segment: every frame the
    scanner returns is byte-identical to one that was written."""
    run, rec = make_run(tmp_path, n=20)
    rec.close(finalize=False)
    seg = segment_paths(run / "journal" / "rf")[0]
    good = seg.read_bytes()
    truth = {f.seq: (f.payload, f.descr) for f in scan_segment(seg).frames}
    assert len(truth) == 20
    rng = np.random.default_rng(5)
    bad_path = tmp_path / "seg-999999.rjl"
    for trial in range(300):
        raw = bytearray(good)
        kind = trial % 3
        if kind == 0:
            for _ in range(int(rng.integers(1, 4))):
                raw[int(rng.integers(len(raw)))] ^= 1 << int(rng.integers(8))
        elif kind == 1:
            i = int(rng.integers(len(raw) - 16))
            raw[i:i + 16] = rng.integers(0, 256, 16, dtype=np.uint8).tobytes()
        else:
            del raw[int(rng.integers(len(raw))):]
        bad_path.write_bytes(bytes(raw))
        scan = scan_segment(bad_path)
        for f in scan.frames:
            assert f.seq in truth and truth[f.seq] == (f.payload, f.descr)
        lost = 20 - len(scan.frames)
        assert lost == 0 or scan.bad_frames or scan.torn_tail_bytes or scan.error
