"""Streaming finalisation and salvage of damaged journals (issue 17, items 1 and 2).

The journals are the truth: converting them into run.h5 holds one segment at a time, a
damaged segment header or a ``stream.json`` that disagrees with the segments costs no
frame (the frames are self-describing and CRC-checked), and ``recover`` says what it
dropped, and exits non-zero only when acknowledged (fsynced) records were lost.
"""

from __future__ import annotations

import json
import shutil
import struct
import tracemalloc
import zlib

import h5py
import numpy as np
import pytest

from acquisition.journal import (FRAME_MAGIC, KIND_RECORD, SEGMENT_MAGIC, encode_record_frame,
                                 scan_segment, segment_paths)
from acquisition.recorder import Recorder, recover
from acquisition.runfile import open_run, write_run
from fusion.cli import main


def payload(seq: int) -> np.ndarray:
    return ((np.arange(14 * 50, dtype=np.int64).reshape(14, 50) * 7 + seq * 131) % 4001 - 2000).astype(np.int16)


def record_run(run, n, **kw):
    rec = Recorder(run, metadata={"scene": "salvage"}, **kw)
    rec.add_stream("rf", dtype="i2", shape=(14, 50), units="counts", description="RF",
                   attrs={"fs_hz": 2.0e7})
    for i in range(n):
        rec.record("rf", payload(i), metadata={"i": i}, t_device=i * 1e-3)
    return rec


def check_records(run, seqs):
    with open_run(run / "run.h5") as f:
        rf = f["rf"]
        np.testing.assert_array_equal(rf.read("seq"), seqs)
        data = rf.read("data")
        for k, s in enumerate(seqs):
            np.testing.assert_array_equal(data[k], payload(int(s)))
        assert rf.metadata(len(seqs) - 1) == {"i": int(seqs[-1])}
        return rf.units, rf.attrs


# ------------------------------------------------------------------------ item 1: memory
def test_finalise_memory_is_bounded_by_a_segment_not_the_run(tmp_path):
    """A 30 MB journal (1 MiB segments) is converted within 6 MiB of Python heap."""
    run = tmp_path / "big"
    rec = Recorder(run, segment_bytes=1 << 20, fsync_every=1024, fsync_interval=1.0)
    rec.add_stream("rf", dtype="i2", shape=(14, 600), units="counts")
    rec.add_stream("enc", dtype="i8", shape=(), units="counts")
    block = np.arange(14 * 600, dtype=np.int16).reshape(14, 600)
    for i in range(1800):
        rec.record("rf", block + np.int16(i % 7), metadata={"i": i})
        rec.record("enc", np.int64(i))
    rec.close(finalize=False)
    journal = sum(p.stat().st_size for p in (run / "journal").rglob("*.rjl"))
    assert journal > 30e6
    cap = 6 << 20
    tracemalloc.start()
    try:
        report = write_run(run)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert report.records == 3600 and report.lost_acknowledged == 0
    print(f"write_run peak {peak / 1e6:.2f} MB, journal {journal / 1e6:.1f} MB")
    assert peak < cap, f"peak {peak / 1e6:.1f} MB for a {journal / 1e6:.1f} MB journal"
    assert journal > 4.5 * cap
    with open_run(run / "run.h5") as f:
        assert f.verify() == {"enc": 1800, "rf": 1800}
        np.testing.assert_array_equal(f["rf"].read("data", 1799), block + np.int16(1799 % 7))
        assert f["rf"].metadata(1234) == {"i": 1234}
        np.testing.assert_array_equal(f["enc"].read("data"), np.arange(1800))


# ------------------------------------------------------------------------ item 2: salvage
def test_flipped_bit_in_segment_header_costs_no_frame(tmp_path, capsys):
    run = tmp_path / "run"
    record_run(run, 200).close(finalize=False)
    seg = run / "journal" / "rf" / "seg-000000.rjl"
    raw = bytearray(seg.read_bytes())
    raw[20] ^= 1
    seg.write_bytes(bytes(raw))
    assert main(["recover", str(run)]) == 0
    out = capsys.readouterr().out
    assert "rf: 200 records" in out and "segment header CRC mismatch" in out
    assert "200 frame(s) read from their own descriptions" in out
    units, attrs = check_records(run, np.arange(200))
    assert units == "counts" and attrs == {"fs_hz": 2.0e7}      # from stream.json
    # without stream.json either, the frames still give dtype and shape; the rest is lost, said so
    (run / "journal" / "rf" / "stream.json").unlink()
    report = recover(run)
    assert report.streams["rf"].records == 200 and report.lost_acknowledged == 0
    assert "units, description and attributes are lost" in report.summary()
    check_records(run, np.arange(200))


def test_stream_json_with_wrong_dtype_is_overruled_by_the_segments(tmp_path):
    run = tmp_path / "run"
    record_run(run, 200).close(finalize=False)
    sj = run / "journal" / "rf" / "stream.json"
    meta = json.loads(sj.read_text())
    sj.write_text(json.dumps(dict(meta, dtype="<f4")))
    report = recover(run)
    s = report.streams["rf"]
    assert s.records == 200 and s.rejected == 0 and report.lost_acknowledged == 0
    assert "disagrees with the CRC-checked segment header" in report.summary()
    assert "'<f4' vs '<i2'" in report.summary()
    check_records(run, np.arange(200))
    with h5py.File(run / "run.h5") as f:
        assert f["streams/rf"].attrs["payload_dtype"] == "<i2"
    # wrong stream.json and a damaged header: the frames' own descriptions decide
    seg = run / "journal" / "rf" / "seg-000000.rjl"
    raw = bytearray(seg.read_bytes())
    raw[20] ^= 1
    seg.write_bytes(bytes(raw))
    report = recover(run)
    assert report.streams["rf"].records == 200 and report.lost_acknowledged == 0
    assert "the CRC-checked frames say '<i2' [14, 50]; used the frames' description" in report.summary()
    check_records(run, np.arange(200))


def test_flipped_bit_in_one_frame_loses_that_frame_and_fails(tmp_path, capsys):
    run = tmp_path / "run"
    record_run(run, 200).close(finalize=False)      # closed: everything acknowledged
    seg = segment_paths(run / "journal" / "rf")[0]
    frames = scan_segment(seg).frames
    raw = bytearray(seg.read_bytes())
    raw[frames[57].offset + 300] ^= 0x04
    seg.write_bytes(bytes(raw))
    assert main(["recover", str(run)]) == 3
    cap = capsys.readouterr()
    assert "rf: 199 records" in cap.out and "lost seq 57" in cap.out and "ACKNOWLEDGED" in cap.out
    assert cap.err.count("\n") == 1 and "acknowledged records lost" in cap.err and "rf: lost seq 57" in cap.err
    check_records(run, np.r_[0:57, 58:200])


def _kill_copy(tmp_path, n_durable, n_more):
    """A live recorder's journal copied as a SIGKILL would leave it: n_durable records
    synced (and acknowledged), n_more written after the last sync."""
    live = tmp_path / "live"
    rec = record_run(live, n_durable, fsync_every=10**6, fsync_interval=30.0)
    rec.flush()
    assert rec.durable_seq("rf") == n_durable - 1
    for i in range(n_durable, n_durable + n_more):
        rec.record("rf", payload(i), metadata={"i": i}, t_device=i * 1e-3)
    run = tmp_path / "killed"
    shutil.copytree(live, run)
    rec.close(finalize=False)
    return run


def test_torn_tail_after_the_last_acknowledged_record_is_normal(tmp_path, capsys):
    run = _kill_copy(tmp_path, 100, 10)
    seg = segment_paths(run / "journal" / "rf")[-1]
    with open(seg, "ab") as fh:                      # the frame being written at the kill
        fh.write(encode_record_frame(110, 0, None, payload(110))[:-9])
    assert main(["recover", str(run)]) == 0
    out = capsys.readouterr().out
    assert "rf: 110 records" in out and "torn tail" in out and "not acknowledged" in out
    assert "lost records after seq 109" in out
    check_records(run, np.arange(110))


def test_damage_is_judged_against_the_durability_marks(tmp_path, capsys):
    run = _kill_copy(tmp_path, 100, 10)
    seg = segment_paths(run / "journal" / "rf")[-1]
    frames = {f.seq: f for f in scan_segment(seg).frames}
    raw = bytearray(seg.read_bytes())
    raw[frames[105].offset + 200] ^= 0x80            # written after the last fsync: not acknowledged
    seg.write_bytes(bytes(raw))
    report = recover(run)
    (d,) = report.streams["rf"].dropped
    assert d["lost"] == "lost seq 105" and not d["acknowledged"] and report.lost_acknowledged == 0
    assert main(["recover", str(run)]) == 0
    raw[frames[40].offset + 200] ^= 0x80             # fsynced before the mark: acknowledged
    seg.write_bytes(bytes(raw))
    capsys.readouterr()
    assert main(["recover", str(run)]) == 3
    err = capsys.readouterr().err
    assert "rf: lost seq 40" in err and "105" not in err
    check_records(run, np.r_[0:40, 41:105, 106:110])


def test_sync_writes_durability_marks_the_scanner_reads(tmp_path):
    run = tmp_path / "run"
    rec = record_run(run, 30, fsync_every=10**6, fsync_interval=30.0, segment_bytes=8192)
    rec.flush()
    rec.record("rf", payload(30))
    rec.close(finalize=False)
    scans = [scan_segment(p) for p in segment_paths(run / "journal" / "rf")]
    marks = [m for s in scans for m in s.marks]
    assert len(marks) == 2 and all(s.bad_frames == 0 and s.torn_tail_bytes == 0 for s in scans)
    assert [m.durable_seq for m in marks] == [29, 30]
    last = scans[-1]
    assert (marks[-1].segment, marks[-1].offset) == (len(scans) - 1, last.frames[-1].end)
    assert sum(len(s.frames) for s in scans) == 31


def _v1_segment(path, frames):
    hdr = json.dumps({"stream": "rf", "dtype": "<i2", "shape": [14, 50], "units": "counts",
                      "description": "", "attrs": {}, "segment": 0, "journal_version": 1}).encode()
    path.write_bytes(SEGMENT_MAGIC + struct.pack("<I", len(hdr)) + hdr + struct.pack("<I", zlib.crc32(hdr))
                     + b"".join(frames))


def test_version_1_journal_without_marks_is_read_conservatively(tmp_path):
    run = tmp_path / "v1"
    (run / "journal" / "rf").mkdir(parents=True)
    frames = [encode_record_frame(i, i, None, payload(i)) for i in range(20)]
    bad = bytearray(frames[7])
    bad[100] ^= 1
    _v1_segment(run / "journal" / "rf" / "seg-000000.rjl", frames[:7] + [bytes(bad)] + frames[8:]
                + [frames[0][:50]])
    report = recover(run)
    s = report.streams["rf"]
    assert s.records == 19 and s.torn_tail_bytes == 50
    assert [(d["lost"], d["acknowledged"]) for d in s.dropped] == [("lost seq 7", True),
                                                                  ("lost records after seq 19", False)]
    assert "journal version 1 has no durability marks" in report.summary()


def test_frames_of_two_descriptions_without_a_header_keep_the_first_and_say_so(tmp_path):
    run = tmp_path / "mixed"
    (run / "journal" / "rf").mkdir(parents=True)
    frames = [encode_record_frame(i, i, None, payload(i), json.dumps({"i": i})) for i in range(5)]
    frames += [encode_record_frame(5 + i, 5 + i, None, np.zeros(3, np.float32)) for i in range(2)]
    (run / "journal" / "rf" / "seg-000000.rjl").write_bytes(b"garbage header" + b"".join(frames))
    report = recover(run)
    s = report.streams["rf"]
    assert s.records == 5 and s.rejected == 2
    text = report.summary()
    assert "not a rhinous journal segment" in text
    assert "record seq 5 has dtype '<f4' shape (3,), the stream '<i2' (14, 50)" in text
    check_records(run, np.arange(5))


def test_missing_segment_before_the_last_mark_is_acknowledged_loss(tmp_path, capsys):
    run = tmp_path / "run"
    record_run(run, 60, segment_bytes=8192).close(finalize=False)
    segs = segment_paths(run / "journal" / "rf")
    assert len(segs) >= 4
    first_of_2 = scan_segment(segs[2]).frames[0].seq
    segs[1].unlink()
    assert main(["recover", str(run)]) == 3
    cap = capsys.readouterr()
    assert "seg-000001.rjl" in cap.out and "segment file is missing" in cap.out
    assert "ACKNOWLEDGED" in cap.out and "rf: lost the records of a whole segment" in cap.err
    with open_run(run / "run.h5") as f:
        gaps = f["rf"].gaps                      # the jump is in the gap table too
        assert len(gaps) == 1 and gaps[0]["seq_after"] == first_of_2


def test_acquire_run_with_a_flipped_header_bit_recovers_every_pulse(tmp_path, capsys):
    """The probe of issue 17: a 200-pulse `rhinous acquire` run, bit 0 of byte 20 of the
    first rf segment flipped, `rhinous recover`: 200 of 200 kept, exit 0."""
    from .test_sim_cli import SMALL
    scene = tmp_path / "small.toml"
    scene.write_text(SMALL)
    run = tmp_path / "run"
    assert main(["acquire", "--device", "sim", "--scene", str(scene), "--out", str(run),
                 "--records", "200", "--quiet"]) == 0
    with open_run(run / "run.h5") as f:
        truth = f["rf"].read("data")
    seg = run / "journal" / "rf" / "seg-000000.rjl"
    raw = bytearray(seg.read_bytes())
    raw[20] ^= 1
    seg.write_bytes(bytes(raw))
    (run / "run.h5").unlink()
    capsys.readouterr()
    assert main(["recover", str(run)]) == 0
    out = capsys.readouterr().out
    assert "rf: 200 records" in out and "segment header CRC mismatch" in out
    with open_run(run / "run.h5") as f:
        np.testing.assert_array_equal(f["rf"].read("data"), truth)
        assert f["rf"].rf_info().fs_hz > 0        # attributes from stream.json


@pytest.mark.parametrize("where, bit", [(8, 2), (9, 0), (0, 0), (13, 5)])
def test_any_flipped_header_bit_costs_no_frame(tmp_path, where, bit):
    """Length field (+-4 or +-256 bytes), magic, JSON: the scanner still finds the first frame."""
    run = tmp_path / "run"
    record_run(run, 30).close(finalize=False)
    seg = run / "journal" / "rf" / "seg-000000.rjl"
    raw = bytearray(seg.read_bytes())
    raw[where] ^= 1 << bit
    seg.write_bytes(bytes(raw))
    scan = scan_segment(seg)
    assert scan.header is None and scan.error and len(scan.frames) == 30
    assert scan.bad_frames == 0 and scan.torn_tail_bytes == 0 and len(scan.marks) == 1
    report = recover(run)
    assert report.streams["rf"].records == 30 and report.lost_acknowledged == 0
    check_records(run, np.arange(30))


def test_damaged_header_and_first_frame_lose_only_that_frame(tmp_path):
    run = tmp_path / "run"
    record_run(run, 30).close(finalize=False)
    seg = run / "journal" / "rf" / "seg-000000.rjl"
    first = scan_segment(seg).frames[0].offset
    raw = bytearray(seg.read_bytes())
    raw[20] ^= 1
    raw[first + 2] ^= 1                          # the first frame's magic
    seg.write_bytes(bytes(raw))
    report = recover(run)
    s = report.streams["rf"]
    assert s.records == 29 and s.header_damaged == 1 and s.bad_frames == 1
    assert [(d["offset"], d["lost"], d["acknowledged"]) for d in s.dropped] == [(first, "lost records before seq 1", True)]
    check_records(run, np.arange(1, 30))
