"""The consolidated HDF5 run file: written from the journals, read lazily.

:func:`write_run` converts a run directory's journals into one HDF5 file (it is both
the recorder's finalisation and the crash recovery: the journals are the truth, the
HDF5 file a product). It writes to a temporary name and renames (atomic_path), so a reader never
sees a half-written file. It streams: one segment file and one chunk of records are in memory
at a time, whatever the run's length. It salvages: a damaged segment header or a ``stream.json``
that disagrees with the CRC-checked segments costs no frame, and each dropped byte range is
reported with its reason, the sequence numbers lost and whether they had been acknowledged
(judged against the journal's durability marks). :func:`open_run` opens a run file lazily, checks the schema
and version, and turns HDF5 read failures (bad Fletcher-32 chunk checksum, truncated
file) into :class:`~acquisition.errors.FormatError` naming the dataset.
:func:`open_recording` reads a run for processing: every stream's times, metadata and
attributes at once (:class:`Recording` of :class:`StreamData`), the payloads on demand. The
layout is documented in ``docs/format.md``.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ultrasound import __version__
from ultrasound.errors import ParameterError
from ultrasound.limits import check_allocation

from .errors import FormatError
from .files import atomic_path
from .journal import KIND_GAP, KIND_RECORD, read_segment_header, scan_segment, segment_index, segment_paths
from .records import Record

__all__ = ["SCHEMA", "SCHEMA_VERSION", "GAP_DTYPE", "RUN_FILE_NAME", "StreamReport",
           "RunReport", "write_run", "open_run", "RunFile", "StreamView", "StreamData", "Recording",
           "open_recording"]

SCHEMA = "rhinous.run"
SCHEMA_VERSION = 1
RUN_FILE_NAME = "run.h5"
#: Gap table row: host-time interval without data, the sequence numbers around it, why.
GAP_DTYPE = np.dtype([("t_start_ns", "<i8"), ("t_end_ns", "<i8"), ("seq_before", "<i8"),
                      ("seq_after", "<i8"), ("reason", "S96")])
_CHUNK_BYTES = 1 << 20


def _h5py():
    import h5py
    return h5py


@dataclass
class StreamReport:
    """What the conversion found for one stream.

    Besides the counts, ``dropped`` lists each damaged range (segment, offset, bytes,
    reason, the sequence numbers lost, whether they were acknowledged), ``notes`` the
    salvage decisions (damaged segment header read around, ``stream.json`` overruled),
    and ``lost_acknowledged`` counts the dropped ranges that lay before the last
    durability mark: records the recorder had acknowledged as fsynced.
    """

    name: str
    records: int = 0
    segments: int = 0
    bad_frames: int = 0
    skipped_bytes: int = 0
    torn_tail_bytes: int = 0
    torn_segment: str | None = None
    rejected: int = 0
    gaps: int = 0
    first_seq: int | None = None
    last_seq: int | None = None
    errors: list[str] = field(default_factory=list)
    header_damaged: int = 0
    lost_acknowledged: int = 0
    durable_until: tuple[int, int] | None = None
    dropped: list[dict] = field(default_factory=list)
    dropped_more: int = 0
    notes: list[str] = field(default_factory=list)


@dataclass
class RunReport:
    """Result of :func:`write_run`: the output file and one report per stream."""

    out: Path
    streams: dict[str, StreamReport]

    @property
    def records(self) -> int:
        return sum(s.records for s in self.streams.values())

    @property
    def torn_tail_bytes(self) -> int:
        return sum(s.torn_tail_bytes for s in self.streams.values())

    @property
    def lost_acknowledged(self) -> int:
        """Dropped ranges (all streams) that held acknowledged (fsynced) records; 0 after a clean kill."""
        return sum(s.lost_acknowledged for s in self.streams.values())

    def loss_line(self) -> str | None:
        """One line naming the acknowledged records that were lost, or None if none were."""
        parts = []
        for s in self.streams.values():
            if not s.lost_acknowledged:
                continue
            what = [d["lost"] for d in s.dropped if d["acknowledged"]]
            more = s.lost_acknowledged - len(what)
            parts.append(f"{s.name}: {'; '.join(what)}" + (f" and {more} more range(s)" if more > 0 else ""))
        if not parts:
            return None
        return "acknowledged records lost to journal damage: " + " | ".join(parts)

    def summary(self) -> str:
        """Human-readable multi-line summary."""
        lines = [f"wrote {self.out}: {self.records} records in {len(self.streams)} stream(s)"]
        for s in self.streams.values():
            seqs = "" if s.first_seq is None else f", seq {s.first_seq}..{s.last_seq}"
            line = f"  {s.name}: {s.records} records from {s.segments} segment(s){seqs}, {s.gaps} gap(s)"
            if s.torn_tail_bytes:
                line += f"; torn tail of {s.torn_tail_bytes} bytes in {s.torn_segment} (discarded)"
            if s.bad_frames:
                line += f"; {s.bad_frames} corrupt frame(s), {s.skipped_bytes} bytes skipped"
            if s.rejected:
                line += f"; {s.rejected} record(s) rejected"
            if s.header_damaged:
                line += f"; {s.header_damaged} damaged segment header(s) read around"
            lines.append(line)
            lines.extend(f"    ! {e}" for e in s.errors)
            lines.extend(f"    note: {n}" for n in s.notes)
            for d in s.dropped:
                ack = ("ACKNOWLEDGED (was fsynced)" if d["acknowledged"]
                       else "after the last durability mark (not acknowledged)")
                lines.append(f"    dropped {d['segment']} @ {d['offset']}: {d['bytes']} bytes, {d['reason']}; "
                             f"{d['lost']}; {ack}")
            if s.dropped_more:
                lines.append(f"    ... and {s.dropped_more} more dropped range(s)")
        loss = self.loss_line()
        if loss:
            lines.append(loss)
        return "\n".join(lines)


class _StreamWriter:
    """Appends records of one stream to chunked, resizable, checksummed datasets.

    Holds at most one chunk of rows (about 1 MiB of payload, at most 4096 records) before
    writing them, whatever the stream's length.
    """

    def __init__(self, group, header: dict):
        self.g = group
        self.dtype = np.dtype(header["dtype"])
        self.shape = tuple(int(s) for s in header["shape"])
        row_bytes = max(1, int(np.prod(self.shape, dtype=np.int64)) * self.dtype.itemsize)
        rows = int(max(1, min(4096, _CHUNK_BYTES // row_bytes)))
        kw = dict(fletcher32=True)
        self.data = group.create_dataset("data", shape=(0, *self.shape), maxshape=(None, *self.shape),
                                         dtype=self.dtype, chunks=(rows, *[max(1, s) for s in self.shape]), **kw)
        self.data.attrs["units"] = header.get("units", "")
        self.seq = group.create_dataset("seq", (0,), maxshape=(None,), dtype="<i8", chunks=(4096,), **kw)
        self.t_host = group.create_dataset("t_host_ns", (0,), maxshape=(None,), dtype="<i8",
                                           chunks=(4096,), **kw)
        self.t_host.attrs["units"] = "ns"
        self.t_host.attrs["clock"] = "host monotonic (time.monotonic_ns)"
        self.t_dev = group.create_dataset("t_device", (0,), maxshape=(None,), dtype="<f8",
                                          chunks=(4096,), **kw)
        self.t_dev.attrs["units"] = "s"
        self.t_dev.attrs["missing"] = "NaN"
        self.meta = group.create_dataset("meta_json", (0,), maxshape=(None,), dtype="u1",
                                         chunks=(65536,), **kw)
        self.meta.attrs["encoding"] = "utf-8 JSON objects, concatenated; see meta_offsets"
        self.meta_off = group.create_dataset("meta_offsets", (1,), maxshape=(None,), dtype="<i8",
                                             chunks=(4096,), data=np.zeros(1, "<i8"), **kw)
        self.rows = rows
        self.n = 0
        self.n_meta = 0
        self._block = np.empty((rows, *self.shape), self.dtype)
        self._seq: list[int] = []
        self._th: list[int] = []
        self._td: list[float] = []
        self._metas: list[bytes] = []
        self._k = 0

    def add(self, fr) -> None:
        k = self._k
        self._block[k] = fr.array()
        self._seq.append(fr.seq)
        self._th.append(fr.t_host_ns)
        self._td.append(np.nan if fr.t_device is None else fr.t_device)
        self._metas.append(json.dumps(fr.descr.get("meta", {}), separators=(",", ":")).encode())
        self._k = k + 1
        if self._k >= self.rows:
            self.flush()

    def flush(self) -> None:
        k = self._k
        if not k:
            return
        n0, n1 = self.n, self.n + k
        self.data.resize(n1, axis=0)
        self.data[n0:n1] = self._block[:k]
        for ds, vals in ((self.seq, self._seq), (self.t_host, self._th), (self.t_dev, self._td)):
            ds.resize(n1, axis=0)
            ds[n0:n1] = np.asarray(vals, ds.dtype)
        metas = self._metas
        blob = np.frombuffer(b"".join(metas), dtype="u1")
        ends = self.n_meta + np.cumsum([len(m) for m in metas])
        self.meta.resize(self.n_meta + blob.size, axis=0)
        if blob.size:
            self.meta[self.n_meta:] = blob
        self.meta_off.resize(n1 + 1, axis=0)
        self.meta_off[n0 + 1:n1 + 1] = ends
        self.n_meta += blob.size
        self.n = n1
        self._metas = []
        self._seq, self._th, self._td = [], [], []
        self._k = 0


class _GapWriter:
    """The stream's gap table, appended in blocks of 256 rows (the dataset's chunk)."""

    def __init__(self, group):
        self.ds = group.create_dataset("gaps", shape=(0,), maxshape=(None,), dtype=GAP_DTYPE,
                                       chunks=(256,), fletcher32=True)
        self.ds.attrs["units"] = "t_*: ns host monotonic; seq_*: -1 when unknown"
        self.n = 0
        self._rows: list[tuple] = []

    def add(self, row: tuple) -> None:
        self._rows.append(row)
        if len(self._rows) >= 256:
            self.flush()

    def flush(self) -> None:
        if not self._rows:
            return
        block = np.array(self._rows, dtype=GAP_DTYPE)
        self.ds.resize(self.n + len(block), axis=0)
        self.ds[self.n:] = block
        self.n += len(block)
        self._rows = []


def _description(d, where: str) -> tuple[np.dtype, tuple]:
    """(dtype, shape) of a stream description dict, or FormatError naming what is wrong.

    The checks are :func:`header_problem`'s (an object, a numeric dtype, lengths >= 0 whose
    payload fits the allocation limit, ``attrs`` an object, ``units``/``description`` strings).
    """
    problem = header_problem(d)
    if problem is not None:
        raise FormatError(f"{where} {problem}" if not isinstance(d, dict) else f"{where}: {problem}")
    return np.dtype(d["dtype"]), tuple(int(s) for s in d["shape"])


_HEADER_KEYS = ("dtype", "shape", "units", "description", "attrs")
_INT64_MAX = (1 << 63) - 1


class _StreamConversion:
    """Converts one stream directory, one segment in memory at a time (see :func:`write_run`).

    The description (dtype, shape, units, attributes) comes from the first segment header
    that passes its CRC; ``stream.json`` (which has no checksum) only fills in when no
    header is readable, and then the first valid record frame's own dtype and shape win
    over it. The HDF5 group is created when the description is settled.
    """

    MAX_DROPPED = 200

    def __init__(self, streams, sdir: Path):
        self.streams = streams
        self.sdir = sdir
        self.rep = StreamReport(sdir.name)
        self.segs = []
        for sp in segment_paths(sdir):
            if sp.is_file():
                self.segs.append(sp)
            else:               # a folder (or other non-file) named like a segment holds no frames
                self.rep.errors.append(scan_segment(sp).error)
        self.rep.segments = len(self.segs)
        self.g = None
        self.w: _StreamWriter | None = None
        self.gw: _GapWriter | None = None
        self._pending_gaps: list[tuple] = []
        self.explicit: set[tuple[int, int]] = set()
        self.last = None            # (seq, t_host_ns) of the last kept record
        self.seg_name = ""
        self.seg_index = 0
        self._open_drops: list[dict] = []    # dropped ranges waiting for the next record's seq
        self.versions: set = set()
        self._overflow: list[dict] = []
        self.ack: tuple[int, int] | None = None
        self.desc, self.desc_from = self._choose_description()

    # -- description -------------------------------------------------------------------
    def _choose_description(self):
        js = self.sdir / "stream.json"
        sj = None
        sj_problem = None
        if js.exists():
            try:
                sj = json.loads(js.read_text(encoding="utf-8"))
                _description(sj, str(js))
            except FormatError as exc:          # JSON, but not a usable description
                sj_problem = str(exc)
                sj = None
            except (OSError, ValueError) as exc:    # unreadable, not UTF-8 or not JSON
                sj_problem = f"{js} is unreadable or not JSON ({exc})"
                sj = None
        for sp in self.segs:
            try:
                h = read_segment_header(sp)
                _description(h, f"{sp} header")
            except (FormatError, OSError):
                continue            # the scan reports it
            if sj is not None:
                diff = [k for k in _HEADER_KEYS if sj.get(k) != h.get(k)]
                if diff:
                    self.rep.notes.append(
                        f"{js} disagrees with the CRC-checked segment header of {sp.name} on "
                        + ", ".join(f"{k} ({sj.get(k)!r} vs {h.get(k)!r})" for k in diff[:3])
                        + "; used the segment header")
            if sj_problem is not None:
                self.rep.notes.append(f"{sj_problem}; ignored: the segment header describes the stream "
                                      f"({sp.name})")
            return {k: h.get(k) for k in _HEADER_KEYS}, f"segment header of {sp.name}"
        if sj_problem is not None:
            self.rep.notes.append(f"{sj_problem}; ignored: no segment header is readable either")
        if sj is not None:
            return {k: sj.get(k) for k in _HEADER_KEYS}, str(js)
        return None, None

    def _settle(self, fr=None) -> bool:
        """Create the group once the description is known; False if it cannot be."""
        if self.g is not None:
            return True
        desc = self.desc
        if fr is not None and self.desc_from is not None and not self.desc_from.startswith("segment"):
            # no CRC-checked header: the frame describes itself, stream.json only fills in
            fd = (np.dtype(fr.descr["dtype"]).str, [int(s) for s in fr.descr["shape"]])
            if (np.dtype(desc["dtype"]).str, [int(s) for s in desc["shape"]]) != fd:
                self.rep.notes.append(
                    f"{self.desc_from} says dtype {desc['dtype']!r} shape {desc['shape']!r} but no segment "
                    f"header is readable and the CRC-checked frames say {fd[0]!r} {fd[1]}; used the frames' "
                    "description (units and attributes from stream.json)")
                desc = dict(desc, dtype=fd[0], shape=fd[1])
        elif fr is not None and desc is None:
            desc = {"dtype": np.dtype(fr.descr["dtype"]).str, "shape": [int(s) for s in fr.descr["shape"]],
                    "units": "", "description": "", "attrs": {}}
            self.rep.notes.append("no readable segment header or stream.json: dtype and shape from the "
                                  "CRC-checked frames; units, description and attributes are lost")
        if desc is None:
            return False
        self.desc = desc
        g = self.streams.create_group(self.sdir.name)
        g.attrs["units"] = desc.get("units") or ""
        g.attrs["description"] = desc.get("description") or ""
        g.attrs["payload_dtype"] = desc["dtype"]
        g.attrs["payload_shape"] = list(desc["shape"])
        g.attrs["attrs_json"] = json.dumps(desc.get("attrs") or {})
        self.g = g
        self.w = _StreamWriter(g, desc)
        self.gw = _GapWriter(g)
        for row in self._pending_gaps:
            self.gw.add(row)
        self._pending_gaps = []
        return True

    # -- frames ------------------------------------------------------------------------
    def _gap(self, row: tuple) -> None:
        if self.gw is None:
            self._pending_gaps.append(row)
        else:
            self.gw.add(row)

    def on_frame(self, fr) -> None:
        if fr.kind == KIND_GAP:
            gp = fr.descr["gap"]
            self._gap((gp["t_start_ns"], gp["t_end_ns"], gp["seq_before"], gp["seq_after"],
                       gp["reason"].encode()[:96]))
            self.explicit.add((int(gp["seq_before"]), int(gp["seq_after"])))
            return
        if fr.kind != KIND_RECORD:
            return
        if not self._settle(fr):
            return
        w = self.w
        why = None
        if fr.seq > _INT64_MAX:
            why = f"record seq {fr.seq} is above the largest storable seq {_INT64_MAX}"
        elif fr.descr["dtype"] != w.dtype.str or tuple(fr.descr["shape"]) != w.shape:
            why = (f"record seq {fr.seq} has dtype {fr.descr['dtype']!r} shape {tuple(fr.descr['shape'])}, "
                   f"the stream {w.dtype.str!r} {w.shape}")
        elif self.last is not None and fr.seq <= self.last[0]:
            why = f"record seq {fr.seq} is not above the previous seq {self.last[0]}"
        if why is not None:
            self.rep.rejected += 1
            self._finish_drop(self._drop(self.seg_index, fr.offset, fr.end - fr.offset,
                                         "rejected: " + why, f"lost seq {fr.seq}", None))
            return
        for d in self._open_drops:
            d["seq_after"] = fr.seq
            self._finish_drop(d)
        self._open_drops = []
        last = self.last
        if last is not None and fr.seq > last[0] + 1 and (last[0], fr.seq) not in self.explicit:
            self._gap((last[1], fr.t_host_ns, last[0], fr.seq,
                       b"sequence jump (records missing from the journal)"))
        if len(self.explicit) > 4096:
            self.explicit = {p for p in self.explicit if p[0] >= fr.seq}
        w.add(fr)
        if self.rep.first_seq is None:
            self.rep.first_seq = fr.seq
        self.last = (fr.seq, fr.t_host_ns)

    # -- damage ------------------------------------------------------------------------
    def _drop(self, seg_index, offset, nbytes, reason, lost, seq_before) -> dict:
        return {"segment": self.seg_name, "segment_index": seg_index, "offset": int(offset),
                "bytes": int(nbytes), "reason": reason, "lost": lost, "seq_before": seq_before,
                "seq_after": None, "acknowledged": False}

    def _finish_drop(self, d: dict) -> None:
        if d["lost"] is None:
            a, b = d["seq_before"], d["seq_after"]
            if a is not None and b is not None:
                d["lost"] = ("no record lost (a gap or durability frame)" if b == a + 1 else
                             f"lost seq {a + 1}" if b == a + 2 else f"lost seq {a + 1}..{b - 1}")
            elif b is not None:
                d["lost"] = f"lost records before seq {b}"
            elif a is not None:
                d["lost"] = f"lost records after seq {a}"
            else:
                d["lost"] = "lost records of unknown seq"
        if len(self.rep.dropped) < self.MAX_DROPPED:
            self.rep.dropped.append(d)
        else:
            self.rep.dropped_more += 1
            self._overflow.append(d)

    def scan(self) -> None:
        """Scan every segment in order, writing records as they are found."""
        for sp in self.segs:
            self.seg_name = sp.name
            idx = segment_index(sp)
            self.seg_index = -1 if idx is None else idx
            before = None if self.last is None else self.last[0]
            try:
                sc = scan_segment(sp, on_frame=self.on_frame)
            except OSError as exc:
                self.rep.errors.append(f"{sp}: cannot be read ({exc}); its records are lost")
                self._open_drops.append(self._drop(self.seg_index, 0, 0, f"segment cannot be read ({exc})",
                                                   None, before))
                continue
            if sc.header is not None:
                self.versions.add(sc.header.get("journal_version"))
            for m in sc.marks:
                if self.ack is None or (m.segment, m.offset) > self.ack:
                    self.ack = (m.segment, m.offset)
            self.rep.bad_frames += sc.bad_frames
            self.rep.skipped_bytes += sc.skipped_bytes
            if sc.torn_tail_bytes:
                self.rep.torn_tail_bytes += sc.torn_tail_bytes
                self.rep.torn_segment = sp.name
            for dmg in sc.damage:
                if dmg.kind == "header":
                    self.rep.header_damaged += 1
                    self.rep.notes.append(f"{sp.name}: {dmg.reason.split(': ', 1)[-1]} ({dmg.nbytes} bytes "
                                          f"skipped); {sc.n_frames} frame(s) read from their own descriptions")
                    continue
                d = self._drop(self.seg_index, dmg.offset, dmg.nbytes,
                               "corrupt frame(s) (magic, CRC or descriptor check failed)"
                               if dmg.kind == "corrupt" else "torn or damaged tail (no valid frame after it)",
                               None, before if dmg.seq_before is None else dmg.seq_before)
                if dmg.seq_after is not None:
                    d["seq_after"] = dmg.seq_after
                    self._finish_drop(d)
                else:
                    self._open_drops.append(d)      # closed by the next record of a later segment
        self._missing_segments()
        self._finalise_drops()

    def _missing_segments(self) -> None:
        """A segment index missing between present ones, or named by a mark, is lost data."""
        present = {i for i in (segment_index(p) for p in self.segs) if i is not None}
        top = max(present | ({self.ack[0]} if self.ack else set()), default=-1)
        missing = sorted(set(range(top + 1)) - present)
        for i in missing[:self.MAX_DROPPED]:
            self.seg_name = f"seg-{i:06d}.rjl"
            d = self._drop(i, 0, 0, "segment file is missing", "lost the records of a whole segment", None)
            self._finish_drop(d)
        if len(missing) > self.MAX_DROPPED:
            self.rep.dropped_more += len(missing) - self.MAX_DROPPED

    def _finalise_drops(self) -> None:
        for d in self._open_drops:
            self._finish_drop(d)
        self._open_drops = []

    def finish(self) -> StreamReport:
        rep = self.rep
        if not self._settle():
            rep.errors.append(f"{self.sdir}: no readable stream header (stream.json, segment header or "
                              "record frame); skipped")
            return rep
        self.w.flush()
        self.gw.flush()
        rep.records = self.w.n
        rep.last_seq = None if self.last is None else self.last[0]
        rep.gaps = self.gw.n
        self.g.attrs["n_records"] = self.w.n
        rep.durable_until = self.ack
        self._classify()
        return rep

    def _classify(self) -> None:
        """Mark each dropped range acknowledged if it lay before the last durability mark."""
        rep = self.rep
        legacy = self.ack is None and 1 in self.versions
        if legacy:
            rep.notes.append("journal version 1 has no durability marks: damage before the last valid "
                             "frame is counted as acknowledged")
        last_seg = max((segment_index(p) or 0 for p in self.segs), default=0)
        for d in rep.dropped + self._overflow:
            if "no record lost" in d["lost"]:
                continue
            if legacy:
                ack = not (d["reason"].startswith("torn") and d["segment_index"] == last_seg)
            else:
                ack = self.ack is not None and (d["segment_index"], d["offset"]) < self.ack
            d["acknowledged"] = ack
            rep.lost_acknowledged += ack


def header_problem(header) -> str | None:
    """Why a stream header (``stream.json`` or a segment's) cannot describe the stream, or None.

    A header must be a JSON object with a numeric ``dtype``, a ``shape`` of lengths >= 0 whose
    payload fits the allocation limit, and (where given) ``attrs`` an object and ``units`` /
    ``description`` strings; a crafted one is then treated like an unreadable one.

    Examples
    --------
    >>> header_problem({"dtype": "<i2", "shape": [14, 2000]}) is None
    True
    >>> header_problem({"dtype": "zz", "shape": [3]})
    "dtype 'zz' is not a numeric NumPy dtype"
    """
    if not isinstance(header, dict):
        return f"is a JSON {type(header).__name__}, not an object"
    try:
        dt = np.dtype(header.get("dtype"))
    except (TypeError, ValueError):
        dt = None
    if dt is None or dt.kind not in "biufc" or header.get("dtype") is None:
        return f"dtype {header.get('dtype')!r} is not a numeric NumPy dtype"
    shape = header.get("shape")
    if not (isinstance(shape, list) and len(shape) <= 32
            and all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in shape)):
        return f"shape {shape!r} is not a list of lengths >= 0"
    try:
        check_allocation(float(np.prod(shape, dtype=np.float64)) * dt.itemsize, f"one payload of shape {shape}")
    except ParameterError as exc:
        return str(exc)
    if not isinstance(header.get("attrs", {}), dict):
        return f"attrs {header.get('attrs')!r} is not an object"
    if not all(isinstance(header.get(k, ""), str) for k in ("units", "description")):
        return "units and description must be strings"
    return None


def write_run(run_dir: os.PathLike, out: os.PathLike | None = None) -> RunReport:
    """Build the run's HDF5 file from its journals.

    Parameters
    ----------
    run_dir : path
        A run directory written by :class:`~acquisition.recorder.Recorder` (it holds
        ``run.json`` and ``journal/<stream>/seg-*.rjl``).
    out : path, optional
        Output file; default ``run_dir/run.h5``. Written to a temporary name first and
        renamed, so an existing file is only replaced by a complete one.

    Returns
    -------
    RunReport
        Records recovered per stream, torn tails, corrupt frames, gaps, every dropped byte
        range (``StreamReport.dropped``) and ``lost_acknowledged``: dropped ranges that lay
        before the stream's last durability mark, i.e. records that had been acknowledged.

    Notes
    -----
    Memory is bounded by one segment file (``segment_bytes``, 64 MiB by default) plus one
    chunk of rows (about 1 MiB) per stream, independent of the run's length: each segment
    is scanned and its records are appended to resizable HDF5 datasets before the next is
    read. A stream's dtype, shape, units and attributes come from its first segment header
    that passes its CRC; ``stream.json`` (no checksum) is used only when no header is
    readable, and even then the first valid record frame's own dtype and shape win. Record
    frames that disagree with the description are rejected and reported.

    Example
    -------
    >>> report = write_run("runs/2026-12-14T04")    # doctest: +SKIP
    >>> print(report.summary())                     # doctest: +SKIP
    """
    h5py = _h5py()
    run_dir = Path(run_dir)
    jdir = run_dir / "journal"
    if not jdir.is_dir():
        raise FormatError(f"{run_dir} is not a rhinous run directory: {jdir} is missing")
    out = Path(out) if out is not None else run_dir / RUN_FILE_NAME
    run_meta: dict = {}
    rj = run_dir / "run.json"
    if rj.exists():
        try:
            run_meta = json.loads(rj.read_text())
        except ValueError as exc:
            raise FormatError(f"{rj} is not valid JSON: {exc}") from None
        if not isinstance(run_meta, dict):
            raise FormatError(f"{rj} is a JSON {type(run_meta).__name__}, not an object")
    reports: dict[str, StreamReport] = {}
    with atomic_path(out) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["schema"] = SCHEMA
        f.attrs["schema_version"] = SCHEMA_VERSION
        f.attrs["rhinous_version"] = __version__
        f.attrs["written_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat()
        f.attrs["run_json"] = json.dumps(run_meta)
        f.attrs["source"] = "journal conversion"
        streams = f.create_group("streams")
        for sdir in sorted(p for p in jdir.iterdir() if p.is_dir()):
            conv = _StreamConversion(streams, sdir)
            conv.scan()
            reports[sdir.name] = conv.finish()
    return RunReport(out, reports)


# ---------------------------------------------------------------------------------- reading
class _StreamsByName:
    """What both readers share: ``reader[name]``, ``name in reader`` (``_by_name``: name -> stream)
    and ``with`` support (``__exit__`` calls ``close()``)."""

    path: Path
    _by_name: dict        # name -> stream, provided by each reader

    def __getitem__(self, name: str):
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(f"{self.path} has no stream {name!r}; streams: {list(self._by_name)}") from None

    def __contains__(self, name) -> bool:
        return name in self._by_name

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _rows(sel, n: int) -> int:
    """Rows along the first axis that ``sel`` (an int, a slice, a tuple starting with one, or an
    index array) selects from ``n``."""
    first = sel[0] if isinstance(sel, tuple) and sel else sel
    if isinstance(first, slice):
        return len(range(*first.indices(n)))
    if isinstance(first, (int, np.integer)):
        return 1
    return int(np.size(first)) if first is not Ellipsis else n


class StreamView:
    """Lazy access to one stream of a run file; datasets are read only when indexed.

    Attributes ``data``, ``seq``, ``t_host_ns``, ``t_device`` are the h5py datasets
    (use :meth:`read` for checked reads); ``units`` is the payload unit.
    """

    def __init__(self, run: "RunFile", name: str, group):
        self._run = run
        self.name = name
        self.group = group
        need = ("data", "seq", "t_host_ns", "t_device", "meta_json", "meta_offsets", "gaps")
        for key in need:
            if key not in group:
                raise FormatError(f"{run.path}: dataset /streams/{name}/{key} is missing "
                                  f"(schema {SCHEMA} v{SCHEMA_VERSION} requires {', '.join(need)})")
        for key in need:
            if not isinstance(group[key], _h5py().Dataset):
                raise FormatError(f"{run.path}: /streams/{name}/{key} is a {type(group[key]).__name__}, "
                                  "not a dataset")
        self.data = group["data"]
        self.seq = group["seq"]
        self.t_host_ns = group["t_host_ns"]
        self.t_device = group["t_device"]
        declared = group.attrs.get("payload_shape")
        if self.data.ndim < 1:
            raise FormatError(f"{run.path}: dataset /streams/{name}/data is a scalar; it must have one row "
                              "per record (rank >= 1)")
        if declared is not None:
            try:
                declared = tuple(int(x) for x in np.atleast_1d(declared)) if np.size(declared) else ()
            except (TypeError, ValueError):
                raise FormatError(f"{run.path}: /streams/{name} attribute payload_shape = {declared!r} is not "
                                  "a list of lengths") from None
            if self.data.shape[1:] != declared:
                raise FormatError(f"{run.path}: dataset /streams/{name}/data has shape {self.data.shape} "
                                  f"(rank {self.data.ndim}); the stream declares payloads of shape "
                                  f"{declared}, so (n, {', '.join(map(str, declared))}) was expected")
        n = self.data.shape[0]
        for key in ("seq", "t_host_ns", "t_device"):
            if group[key].shape != (n,):
                raise FormatError(f"{run.path}: dataset /streams/{name}/{key} has shape "
                                  f"{group[key].shape}, expected ({n},) to match data")
        if group["meta_offsets"].shape != (n + 1,):
            raise FormatError(f"{run.path}: dataset /streams/{name}/meta_offsets has shape "
                              f"{group['meta_offsets'].shape}, expected ({n + 1},)")
        self.units = str(group.attrs.get("units", ""))

    def __len__(self) -> int:
        return int(self.data.shape[0])

    def read(self, key: str = "data", sel=slice(None)) -> np.ndarray:
        """Read ``sel`` of dataset ``key``, raising :class:`FormatError` naming it on corruption.

        The size of the read is checked against the allocation limit first
        (:func:`ultrasound.limits.check_allocation`): a crafted file that declares 1e11 rows
        is a FormatError naming the dataset, not an attempt to allocate 745 GiB.
        """
        ds = self.group[key]
        rows = _rows(sel, ds.shape[0]) if ds.ndim else 1
        per_row = int(np.prod(ds.shape[1:], dtype=np.float64)) if ds.ndim else 1
        try:
            check_allocation(float(rows) * per_row * ds.dtype.itemsize,
                             f"reading {rows} rows of dataset {ds.name} ({ds.dtype}, shape {ds.shape})")
        except ParameterError as exc:
            raise FormatError(f"{self._run.path}: {exc}") from None
        try:
            return ds[sel]
        except (OSError, RuntimeError, KeyError) as exc:
            raise FormatError(f"{self._run.path}: dataset {ds.name} is corrupted or truncated "
                              f"(read of {sel!r} failed: {exc})") from None

    @property
    def gaps(self) -> np.ndarray:
        """The gap table (structured array with :data:`GAP_DTYPE` fields)."""
        return self.read("gaps")

    def metadata(self, i: int) -> dict:
        """Metadata dict of record ``i``."""
        off = self.read("meta_offsets", slice(i, i + 2))
        if len(off) != 2:
            raise IndexError(f"record {i} out of range for stream {self.name!r} with {len(self)} records")
        raw = self.read("meta_json", slice(int(off[0]), int(off[1]))).tobytes()
        try:
            return json.loads(raw) if raw else {}
        except ValueError as exc:
            raise FormatError(f"{self._run.path}: /streams/{self.name}/meta_json row {i} is not JSON: "
                              f"{exc}") from None

    def metadata_rows(self) -> list[dict]:
        """The metadata dicts of every record (one read of ``meta_json``)."""
        off = self.read("meta_offsets")
        blob = self.read("meta_json").tobytes()
        rows = []
        for i in range(len(self)):
            raw = blob[int(off[i]):int(off[i + 1])]
            try:
                rows.append(json.loads(raw) if raw else {})
            except ValueError as exc:
                raise FormatError(f"{self._run.path}: /streams/{self.name}/meta_json row {i} is not JSON: "
                                  f"{exc}") from None
        return rows

    @property
    def attrs(self) -> dict:
        """The stream attributes (``attrs_json``: the device configuration), as written."""
        try:
            a = json.loads(self.group.attrs.get("attrs_json", "{}"))
        except (TypeError, ValueError) as exc:
            raise FormatError(f"{self._run.path}: /streams/{self.name} attrs_json is not JSON: {exc}") from None
        if not isinstance(a, dict):
            raise FormatError(f"{self._run.path}: /streams/{self.name} attrs_json is not a JSON object")
        return a

    def rf_info(self, *require: str):
        """The stream's RF schema (:class:`acquisition.rfstream.RFStreamInfo`).

        Reads this schema and the pre-schema layouts (see :mod:`acquisition.rfstream`);
        ``require`` names attributes that must be known (e.g. ``"c_m_s"``). Raises
        :class:`FormatError` naming a missing attribute.
        """
        from .rfstream import RFStreamInfo
        where = f"{self._run.path}: /streams/{self.name}"
        info = RFStreamInfo.from_attrs(self.attrs, dtype=self.data.dtype, shape=self.data.shape[1:],
                                       stream=self.name, source=where)
        return info.require(*require, source=where)

    def load(self) -> "StreamData":
        """Times, metadata, attributes and gaps of every record now; the payload stays lazy.

        ``attrs`` of an RF stream (one whose attributes hold a sampling rate: ``fs_hz``, or
        ``settings.fs`` in recordings of ``rhinous acquire`` before the RF schema) has the
        RF schema's names filled in (:meth:`rf_info`), so readers of either old layout see
        the same keys.
        """
        attrs = self.attrs
        rf = None
        settings = attrs.get("settings")
        if "fs_hz" in attrs or (isinstance(settings, dict) and "fs" in settings):
            rf = self.rf_info()
            attrs = {**attrs, **rf.to_attrs()}
        return StreamData(self.name, self.read("t_host_ns").astype(np.int64), self.read("t_device"),
                          self.metadata_rows(), attrs, self.units, self.gaps, rf, self)

    def record(self, i: int) -> Record:
        """Record ``i`` as a :class:`~acquisition.records.Record`."""
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"record {i} out of range for stream {self.name!r} with {n} records")
        i %= n
        td = float(self.read("t_device", i))
        return Record(self.name, int(self.read("seq", i)), int(self.read("t_host_ns", i)),
                      None if np.isnan(td) else td, self.read("data", i), self.metadata(i))

    def verify(self) -> int:
        """Read every chunk of every dataset (checks all Fletcher-32 sums); returns records."""
        for key in ("seq", "t_host_ns", "t_device", "meta_json", "meta_offsets", "gaps"):
            self.read(key)
        rows = max(1, self.data.chunks[0] if self.data.chunks else 1024)
        for i in range(0, len(self), rows):
            self.read("data", slice(i, i + rows))
        return len(self)


class RunFile(_StreamsByName):
    """A run file opened read-only; ``run[name]`` gives a :class:`StreamView`.

    Example
    -------
    >>> with open_run("run/run.h5") as run:     # doctest: +SKIP
    ...     rf = run["rf"]; print(len(rf), rf.read("data", 0).shape)
    """

    def __init__(self, path: os.PathLike):
        h5py = _h5py()
        self.path = Path(path)
        if not self.path.is_file():
            raise FormatError(f"{self.path}: no such run file")
        try:
            self.h5 = h5py.File(self.path, "r")
        except OSError as exc:
            raise FormatError(f"{self.path} is not a readable HDF5 file (truncated or corrupted): "
                              f"{exc}") from None
        try:
            schema = self.h5.attrs.get("schema")
            version = self.h5.attrs.get("schema_version")
            if schema != SCHEMA:
                raise FormatError(f"{self.path}: root attribute 'schema' is {schema!r}, expected {SCHEMA!r}")
            if version is None or int(version) != SCHEMA_VERSION:
                raise FormatError(f"{self.path}: root attribute 'schema_version' is {version!r}; this "
                                  f"reader handles version {SCHEMA_VERSION}")
            if "streams" not in self.h5:
                raise FormatError(f"{self.path}: group /streams is missing")
            raw = self.h5.attrs.get("run_json", "{}")
            if not isinstance(raw, (str, bytes)):
                raise FormatError(f"{self.path}: root attribute run_json is {type(raw).__name__} {raw!r}, "
                                  "not JSON text")
            self.metadata = json.loads(raw)
            if not isinstance(self.metadata, dict):
                raise FormatError(f"{self.path}: root attribute run_json is not a JSON object")
            self._views = {name: StreamView(self, name, self.h5["streams"][name])
                           for name in self.h5["streams"]}
        except (OSError, KeyError, ValueError) as exc:
            self.h5.close()
            if isinstance(exc, FormatError):
                raise
            raise FormatError(f"{self.path}: HDF5 structure is damaged: {exc}") from None
        except BaseException:
            self.h5.close()
            raise

    @property
    def streams(self) -> list[str]:
        return list(self._views)

    @property
    def _by_name(self) -> dict:
        return self._views

    def verify(self) -> dict[str, int]:
        """Read all data of all streams; returns records per stream or raises FormatError."""
        return {n: v.verify() for n, v in self._views.items()}

    def close(self) -> None:
        self.h5.close()


def open_run(path: os.PathLike) -> RunFile:
    """Open a run file lazily (see :class:`RunFile`); raises :class:`FormatError` if unusable."""
    return RunFile(path)


# ---------------------------------------------------------------------------------- processing view
@dataclass
class StreamData:
    """One stream read for processing (:meth:`StreamView.load`): times, metadata, attributes, gaps.

    ``t_host_ns`` (int64 ns) and ``t_device`` (float64 s, NaN where none) are arrays,
    ``metadata`` the list of per-record dicts, ``attrs`` the stream attributes, ``rf`` the
    RF schema (:class:`acquisition.rfstream.RFStreamInfo`) of an RF stream, else None; the
    payload is read on demand (:meth:`payload`).
    """

    name: str
    t_host_ns: np.ndarray
    t_device: np.ndarray
    metadata: list
    attrs: dict
    units: str
    gaps: np.ndarray
    rf: object = None
    view: StreamView = field(repr=False, default=None)

    def __len__(self) -> int:
        return int(self.t_host_ns.size)

    def payload(self, sel=slice(None)) -> np.ndarray:
        """Payload rows ``sel`` (read from the file now; FormatError on corruption)."""
        return self.view.read("data", sel)


@dataclass
class Recording(_StreamsByName):
    """A run read for processing (:func:`open_recording`); a context manager, or call :meth:`close`.

    ``streams`` maps names to :class:`StreamData`; ``metadata`` is the run's ``run.json``.
    """

    path: Path
    metadata: dict
    streams: dict
    _run: RunFile = field(repr=False, default=None)

    def missing(self, *names: str) -> list[str]:
        """The ``names`` that are not streams of the recording."""
        return [n for n in names if n not in self.streams]

    @property
    def _by_name(self) -> dict:
        return self.streams

    def close(self) -> None:
        if self._run is not None:
            self._run.close()
            self._run = None


def open_recording(path: os.PathLike) -> Recording:
    """Open a run (``run.h5`` or its run directory) and load every stream (:meth:`StreamView.load`).

    Raises :class:`FormatError` if the file is unusable or an RF stream's attributes are invalid.

    Example
    -------
    >>> with open_recording("runs/r1") as rec:          # doctest: +SKIP
    ...     print(len(rec["rf"]), rec["rf"].rf.fs_hz)
    """
    p = Path(path)
    if p.is_dir():
        p = p / RUN_FILE_NAME
    run = open_run(p)
    try:
        return Recording(p, run.metadata, {name: run[name].load() for name in run.streams}, run)
    except BaseException:
        run.close()
        raise
