"""Append-only journal segments of framed records: the crash-safe half of the recorder.

Each stream writes its own directory of segment files ``seg-NNNNNN.rjl``. A segment
starts with a self-describing header and then holds frames back to back; a frame is
never rewritten. The layout (all integers little-endian) is documented in
``docs/format.md``:

* segment header: ``b"RHNSJRL1"``, ``u32`` JSON length, the JSON (stream name, segment
  index, dtype, shape, units, description, attrs), ``u32`` CRC-32 of the JSON;
* frame: a 44-byte header (``b"RREC"``, kind, 3 reserved bytes, ``u64`` seq, ``i64``
  host ns, ``f64`` device time (NaN = none), ``u32`` descriptor length, ``u32`` payload
  length, ``u32`` CRC-32 of the 40 bytes before it), then the JSON descriptor (dtype,
  shape, metadata), the raw payload bytes and the ``u32`` CRC-32 of descriptor + payload.
  Kinds: record, gap marker, and (journal version 2) durability mark: written after each
  fsync, it names the segment and byte offset up to which the stream was fsynced, i.e.
  everything before that point was acknowledged to the producer.

The scanner (:func:`scan_segment`) accepts a frame only when both CRCs match; after a
bad frame it resynchronises on the next ``b"RREC"`` magic, so one damaged frame costs
only itself, and bytes after the last good frame of a segment are reported as a torn
tail. A damaged segment header costs no frame either: the frames are self-describing,
so the scanner reports the header and resynchronises on the first frame after it.
"""

from __future__ import annotations

import json
import math
import os
import struct
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import FormatError, RecordingError

__all__ = ["SEGMENT_MAGIC", "FRAME_MAGIC", "KIND_RECORD", "KIND_GAP", "KIND_SYNC", "JOURNAL_VERSION",
           "READABLE_JOURNAL_VERSIONS", "encode_record_frame", "encode_gap_frame", "encode_sync_frame",
           "Frame", "SyncMark", "Damage", "SegmentScan", "scan_segment", "read_segment_header",
           "segment_index", "StreamJournal", "fsync_dir", "segment_paths"]

SEGMENT_MAGIC = b"RHNSJRL1"
FRAME_MAGIC = b"RREC"
#: Version written; 2 added the durability mark (kind 2). Version-1 journals are still read.
JOURNAL_VERSION = 2
READABLE_JOURNAL_VERSIONS = (1, 2)
KIND_RECORD = 0
KIND_GAP = 1
KIND_SYNC = 2

_HDR = struct.Struct("<4sB3xQqdII")      # 40 bytes, then u32 header CRC
_HDR_CRC = struct.Struct("<I")
FRAME_HEADER_BYTES = _HDR.size + 4       # 44
#: A frame body larger than this is treated as corruption by the scanner (1 GiB).
MAX_BODY_BYTES = 1 << 30
#: Largest accepted descriptor JSON (1 MiB).
MAX_DESCR_BYTES = 1 << 20
#: Sequence numbers, host times and gap bounds are int64 in the run file.
_I64 = 1 << 63


def fsync_dir(path: os.PathLike) -> None:
    """fsync a directory so that entries created or renamed in it survive a crash."""
    fd = os.open(os.fspath(path), os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _frame(kind: int, seq: int, t_host_ns: int, t_device: float, descr: bytes,
           payload: bytes | memoryview) -> bytes:
    head = _HDR.pack(FRAME_MAGIC, kind, seq, t_host_ns, t_device, len(descr), len(payload))
    crc_body = zlib.crc32(payload, zlib.crc32(descr))
    return b"".join((head, _HDR_CRC.pack(zlib.crc32(head)), descr, payload,
                     _HDR_CRC.pack(crc_body)))


def encode_record_frame(seq: int, t_host_ns: int, t_device: float | None, payload: np.ndarray,
                        metadata_json: str = "{}") -> bytes:
    """Encode one record as a journal frame (bytes).

    Parameters
    ----------
    seq : int
        Sequence number, >= 0.
    t_host_ns : int
        Host monotonic time in ns.
    t_device : float or None
        Device time in s; ``None`` is stored as NaN.
    payload : numpy.ndarray
        The data; stored C-contiguous with its dtype (byte order included) and shape.
    metadata_json : str
        The record's metadata, already JSON-encoded.

    Example
    -------
    >>> import numpy as np
    >>> f = encode_record_frame(0, 1, None, np.zeros(4, np.int16))
    >>> f[:4], len(f)
    (b'RREC', 93)
    """
    arr = np.asarray(payload)
    if not arr.flags.c_contiguous:
        arr = np.ascontiguousarray(arr).reshape(np.shape(payload))
    descr = json.dumps({"dtype": arr.dtype.str, "shape": list(arr.shape)},
                       separators=(",", ":"))[:-1] + ',"meta":' + metadata_json + "}"
    td = math.nan if t_device is None else float(t_device)
    return _frame(KIND_RECORD, seq, t_host_ns, td, descr.encode(), memoryview(arr.reshape(-1)).cast("B"))


def encode_gap_frame(t_start_ns: int, t_end_ns: int, seq_before: int, seq_after: int,
                     reason: str) -> bytes:
    """Encode a gap marker (no data between two host times, with the reason) as a frame."""
    descr = json.dumps({"gap": {"t_start_ns": int(t_start_ns), "t_end_ns": int(t_end_ns),
                                "seq_before": int(seq_before), "seq_after": int(seq_after),
                                "reason": str(reason)}}, separators=(",", ":")).encode()
    return _frame(KIND_GAP, max(int(seq_before), 0), int(t_start_ns), math.nan, descr, b"")


def encode_sync_frame(durable_seq: int, segment: int, offset: int, t_host_ns: int = 0) -> bytes:
    """Encode a durability mark: every byte of the stream before ``offset`` of ``segment`` is fsynced.

    The journal writes one after each successful fsync and before it acknowledges the
    records (:meth:`StreamJournal.sync`); recovery uses the last one it finds to tell a
    torn, never-acknowledged tail from damage to acknowledged records.

    Parameters
    ----------
    durable_seq : int
        Highest record sequence number durable at that point (-1: none yet).
    segment : int
        Index of the segment (``seg-NNNNNN.rjl``) holding the durable end.
    offset : int
        Byte offset in that segment up to which the stream is durable.
    t_host_ns : int
        Host monotonic time of the fsync in ns (informative).
    """
    descr = json.dumps({"sync": {"durable_seq": int(durable_seq), "segment": int(segment),
                                 "offset": int(offset)}}, separators=(",", ":")).encode()
    return _frame(KIND_SYNC, max(int(durable_seq), 0), int(t_host_ns), math.nan, descr, b"")


@dataclass
class Frame:
    """One decoded, CRC-checked frame."""

    kind: int
    seq: int
    t_host_ns: int
    t_device: float | None
    descr: dict
    payload: bytes
    offset: int
    end: int

    def array(self) -> np.ndarray:
        """The payload as a numpy array of the recorded dtype and shape."""
        dt = np.dtype(self.descr["dtype"])
        return np.frombuffer(self.payload, dtype=dt).reshape(self.descr["shape"])


@dataclass(frozen=True)
class SyncMark:
    """A durability mark found in a segment: the stream was fsynced up to (segment, offset)."""

    durable_seq: int
    segment: int
    offset: int


@dataclass
class Damage:
    """A byte range of a segment that held no valid frame (reported by :func:`scan_segment`).

    ``kind`` is ``"header"`` (the segment header), ``"corrupt"`` (bytes between two valid
    frames: one or more damaged frames) or ``"tail"`` (bytes after the last valid frame).
    ``seq_before`` / ``seq_after`` are the sequence numbers of the valid records around
    the range in this segment (None where there is none).
    """

    kind: str
    offset: int
    nbytes: int
    reason: str
    seq_before: int | None = None
    seq_after: int | None = None


@dataclass
class SegmentScan:
    """What :func:`scan_segment` found in one segment file.

    ``header`` is the segment header (None if it is missing or damaged, then ``error``
    says why and ``header_bytes`` how many bytes were skipped before the first frame);
    ``frames`` the valid record and gap frames (empty when they were passed to
    ``on_frame``), ``marks`` the durability marks, ``damage`` every damaged range.
    """

    path: Path
    header: dict | None
    frames: list[Frame] = field(default_factory=list)
    bad_frames: int = 0
    skipped_bytes: int = 0
    torn_tail_bytes: int = 0
    error: str | None = None
    header_bytes: int = 0
    n_frames: int = 0
    marks: list[SyncMark] = field(default_factory=list)
    damage: list[Damage] = field(default_factory=list)
    size: int = 0


def _read_segment_header(buf: bytes, path) -> tuple[dict, int]:
    if len(buf) < 16 or buf[:8] != SEGMENT_MAGIC:
        raise FormatError(f"{path}: not a rhinous journal segment (magic {bytes(buf[:8])!r}, "
                          f"expected {SEGMENT_MAGIC!r}) or truncated header ({len(buf)} bytes)")
    (n,) = struct.unpack_from("<I", buf, 8)
    end = 12 + n
    if n > MAX_DESCR_BYTES or len(buf) < end + 4:
        raise FormatError(f"{path}: segment header length {n} exceeds the file ({len(buf)} bytes)")
    raw = bytes(buf[12:end])
    (crc,) = struct.unpack_from("<I", buf, end)
    if zlib.crc32(raw) != crc:
        raise FormatError(f"{path}: segment header CRC mismatch (stored {crc:#010x}, computed "
                          f"{zlib.crc32(raw):#010x})")
    try:
        header = json.loads(raw)
    except ValueError as exc:
        raise FormatError(f"{path}: segment header is not JSON: {exc}") from None
    if not isinstance(header, dict):
        raise FormatError(f"{path}: segment header is not a JSON object")
    if header.get("journal_version") not in READABLE_JOURNAL_VERSIONS:
        raise FormatError(f"{path}: journal_version {header.get('journal_version')!r}, "
                          f"this reader handles {', '.join(map(str, READABLE_JOURNAL_VERSIONS))}")
    return header, end + 4


def read_segment_header(path: os.PathLike) -> dict:
    """Read and check only the header of a segment file (at most 1 MiB is read).

    Raises :class:`~acquisition.errors.FormatError` naming the file and the fault.
    """
    with open(path, "rb") as fh:
        head = fh.read(16)
        if len(head) >= 12 and head[:8] == SEGMENT_MAGIC:
            (n,) = struct.unpack_from("<I", head, 8)
            if n <= MAX_DESCR_BYTES:
                head += fh.read(n)
    return _read_segment_header(head, path)[0]


def segment_index(path: os.PathLike) -> int | None:
    """The index NNNNNN of a ``seg-NNNNNN.rjl`` file name (None if the name is not one)."""
    stem = Path(path).stem
    tail = stem[4:]
    return int(tail) if stem.startswith("seg-") and tail.isdigit() and len(tail) <= 12 else None


def _try_frame(buf, pos: int) -> Frame | None:
    """Decode the frame at ``pos`` or return None if it is incomplete or corrupt.

    On success the frame's ``end`` attribute is the offset just past its trailing CRC."""
    end_hdr = pos + FRAME_HEADER_BYTES
    if end_hdr > len(buf):
        return None
    magic, kind, seq, t_host, t_dev, n_descr, n_payload = _HDR.unpack_from(buf, pos)
    (hcrc,) = _HDR_CRC.unpack_from(buf, pos + _HDR.size)
    if magic != FRAME_MAGIC or zlib.crc32(buf[pos:pos + _HDR.size]) != hcrc:
        return None
    if kind not in (KIND_RECORD, KIND_GAP, KIND_SYNC) or n_descr > MAX_DESCR_BYTES or \
            n_descr + n_payload > MAX_BODY_BYTES:
        # (a record seq >= 2**63 passes here: the conversion rejects and reports that record)
        return None
    end_body = end_hdr + n_descr + n_payload
    if end_body + 4 > len(buf):
        return None
    body_d = buf[end_hdr:end_hdr + n_descr]
    body_p = buf[end_hdr + n_descr:end_body]
    (bcrc,) = _HDR_CRC.unpack_from(buf, end_body)
    if zlib.crc32(body_p, zlib.crc32(body_d)) != bcrc:
        return None
    try:
        descr = json.loads(body_d)
        if kind == KIND_RECORD:
            dt = np.dtype(descr["dtype"])
            shape = [int(s) for s in descr["shape"]]
            if dt.kind not in "biufc" or min(shape, default=0) < 0 or \
                    math.prod(shape) * dt.itemsize != n_payload:     # exact: np.prod wraps at 2**63
                return None
        elif kind == KIND_GAP:
            g = descr["gap"]
            if not all(-_I64 <= int(g[k]) < _I64 for k in ("t_start_ns", "t_end_ns", "seq_before", "seq_after")) \
                    or not isinstance(g["reason"], str):
                return None         # the gap table stores int64 bounds and a text reason
        else:
            m = descr["sync"]
            _ = (int(m["durable_seq"]), int(m["segment"]), int(m["offset"]))
    except (ValueError, KeyError, TypeError, OverflowError):     # OverflowError: int(Infinity)
        return None
    return Frame(kind, seq, t_host, None if math.isnan(t_dev) else t_dev, descr,
                 bytes(body_p), pos, end_body + 4)


def scan_segment(path: os.PathLike, on_frame=None) -> SegmentScan:
    """Read one segment file and return its CRC-valid frames and damage report.

    Never raises on damaged frames: they are counted in ``bad_frames`` /
    ``skipped_bytes`` (damage followed by good frames) or ``torn_tail_bytes`` (damage
    at the end, the usual result of a crash mid-write), and each damaged range is listed
    in ``damage``. A missing or corrupt segment header is reported in ``error``; the
    frames after it are still read (they describe themselves), resynchronising on the
    first valid frame.

    Parameters
    ----------
    path : path
        The segment file (read whole: memory is about the segment's size).
    on_frame : callable, optional
        ``on_frame(frame)`` is called for each valid record or gap frame in file order,
        and ``frames`` stays empty (so a caller that streams them holds one at a time).

    Example
    -------
    >>> scan = scan_segment("run/journal/rf/seg-000000.rjl")   # doctest: +SKIP
    >>> len(scan.frames), scan.torn_tail_bytes                  # doctest: +SKIP
    (1200, 0)
    """
    path = Path(path)
    if not path.is_file():
        return SegmentScan(path, None, error=f"{path} is named like a journal segment but is not a file; skipped")
    buf = path.read_bytes()
    n = len(buf)
    try:
        header, pos = _read_segment_header(buf, path)
        scan = SegmentScan(path, header, size=n)
    except FormatError as exc:
        scan = SegmentScan(path, None, error=str(exc), size=n)
        # the frames describe themselves: resynchronise on the first valid frame. If the
        # header's length field is plausible and that frame starts later, the bytes from
        # the header's end to it are damaged frames (reported by the loop below); if it
        # starts earlier, the length field itself was damaged.
        hdr_end = None
        if n >= 12 and buf[:8] == SEGMENT_MAGIC:
            (hl,) = struct.unpack_from("<I", buf, 8)
            if hl <= MAX_DESCR_BYTES and 16 + hl <= n:
                hdr_end = 16 + hl
        first = _next_frame(buf, 0)
        if first == -1:
            pos = n if hdr_end is None else hdr_end
        elif hdr_end is None or first <= hdr_end or _header_ends_at(buf, first):
            pos = first
        else:
            pos = hdr_end
        scan.header_bytes = pos
        scan.damage.append(Damage("header", 0, pos, str(exc)))
    last_seq = None
    pending_bad: Damage | None = None
    while pos < n:
        fr = _try_frame(buf, pos)
        if fr is not None:
            pos = fr.end
            if fr.kind == KIND_SYNC:
                m = fr.descr["sync"]
                scan.marks.append(SyncMark(int(m["durable_seq"]), int(m["segment"]), int(m["offset"])))
                continue
            if fr.kind == KIND_RECORD:
                if pending_bad is not None:
                    pending_bad.seq_after = fr.seq
                    pending_bad = None
                last_seq = fr.seq
            scan.n_frames += 1
            if on_frame is None:
                scan.frames.append(fr)
            else:
                on_frame(fr)
            continue
        nxt = _next_frame(buf, pos)
        if nxt == -1:
            scan.torn_tail_bytes = n - pos
            scan.damage.append(Damage("tail", pos, n - pos, "no valid frame after this offset "
                                      "(torn or damaged tail)", last_seq))
            break
        scan.bad_frames += 1
        scan.skipped_bytes += nxt - pos
        pending_bad = Damage("corrupt", pos, nxt - pos, "frame failed its magic, CRC or "
                             "descriptor check", last_seq)
        scan.damage.append(pending_bad)
        pos = nxt
    return scan


def _header_ends_at(buf, end: int) -> bool:
    """True if a segment header ends exactly at ``end``: its JSON's CRC is stored just before
    (the length field was damaged), or too few bytes remain for a frame to hide there."""
    if end < 16:
        return False
    (crc,) = struct.unpack_from("<I", buf, end - 4)
    if zlib.crc32(buf[12:end - 4]) == crc:
        return True
    hl = struct.unpack_from("<I", buf, 8)[0]
    return end - (16 + hl) < FRAME_HEADER_BYTES + 4


def _next_frame(buf, pos: int) -> int:
    """Offset of the next valid frame after ``pos`` (-1 if none)."""
    nxt = buf.find(FRAME_MAGIC, pos + 1)
    while nxt != -1 and _try_frame(buf, nxt) is None:
        nxt = buf.find(FRAME_MAGIC, nxt + 1)
    return nxt


def segment_paths(stream_dir: os.PathLike) -> list[Path]:
    """Segment files of one stream directory in write order."""
    return sorted(Path(stream_dir).glob("seg-*.rjl"))


class StreamJournal:
    """The writer side of one stream's journal (thread-safe).

    :meth:`append` writes a frame to the current segment through ``os.write`` (page
    cache, no fsync) and rotates to a new segment once ``segment_bytes`` is reached;
    :meth:`sync` fsyncs every segment written since the last sync and returns the
    highest sequence number that is now durable. The recorder calls :meth:`sync` from
    its background thread so that producers never wait on the disk.

    Parameters
    ----------
    directory : path
        The stream's journal directory (created; must not hold segments already).
    header : dict
        Stream description stored in every segment header (JSON-serialisable).
    segment_bytes : int
        Rotate once a segment reaches this size in bytes.
    """

    def __init__(self, directory: os.PathLike, header: dict, *, segment_bytes: int):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=False)
        fsync_dir(self.directory.parent)
        self.header = dict(header)
        self.segment_bytes = int(segment_bytes)
        self._lock = threading.Lock()
        self._sync_lock = threading.Lock()
        self._index = -1
        self._fd = -1
        self._size = 0
        self._retired: list[int] = []
        self._new_entries = False
        self._last_seq = -1
        self._durable_seq = -1
        self._closed = False
        self.bytes_written = 0
        self.frames_written = 0
        with self._lock:
            self._open_segment()

    # -- under self._lock -------------------------------------------------------------
    def _open_segment(self) -> None:
        self._index += 1
        path = self.directory / f"seg-{self._index:06d}.rjl"
        hdr = dict(self.header, segment=self._index, journal_version=JOURNAL_VERSION)
        raw = json.dumps(hdr, separators=(",", ":")).encode()
        blob = SEGMENT_MAGIC + struct.pack("<I", len(raw)) + raw + struct.pack("<I", zlib.crc32(raw))
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o644)
        except OSError as exc:
            from .files import free_space
            raise RecordingError(f"cannot create journal segment {path}: {exc} ({free_space(path)})") from None
        if self._fd >= 0:
            self._retired.append(self._fd)
        self._fd = fd
        self._size = 0
        self._new_entries = True
        self._write_all(blob)

    def _write_all(self, data) -> None:
        view = memoryview(data)
        try:
            while view:
                k = os.write(self._fd, view)
                view = view[k:]
        except OSError as exc:
            from .files import free_space
            raise RecordingError(f"write to journal segment {self.directory}/seg-{self._index:06d}.rjl "
                                 f"failed: {exc} ({free_space(self.directory)})") from None
        self._size += len(data)
        self.bytes_written += len(data)

    # -- public ------------------------------------------------------------------------
    def append(self, frame: bytes, seq: int | None) -> None:
        """Write one encoded frame; ``seq`` (None for gap frames) becomes durable at the next sync."""
        with self._lock:
            if self._closed:
                raise RecordingError(f"journal {self.directory} is closed")
            if self._size + len(frame) > self.segment_bytes and self._size > 0 and self.frames_written:
                self._open_segment()
            self._write_all(frame)
            self.frames_written += 1
            if seq is not None:
                self._last_seq = seq

    @property
    def durable_seq(self) -> int:
        """Highest sequence number known to be on disk (-1 before the first sync)."""
        return self._durable_seq

    @property
    def last_seq(self) -> int:
        """Highest sequence number written (durable or not)."""
        return self._last_seq

    def pending(self) -> bool:
        """True when frames were written since the last completed sync."""
        return self._last_seq != self._durable_seq or bool(self._retired) or self._new_entries

    def sync(self, *, close: bool = False) -> int:
        """fsync what was written so far; return the durable sequence number.

        After the fsync a durability mark (:func:`encode_sync_frame`) naming the segment
        and offset reached is appended, and only then is the sequence number reported
        durable, so every acknowledged record lies before a mark that a process kill
        cannot take away (on close the mark itself is fsynced too).
        """
        with self._sync_lock:
            with self._lock:
                fds = self._retired
                self._retired = []
                current = self._fd
                seq = self._last_seq
                where = (self._index, self._size)
                new_entries = self._new_entries
                self._new_entries = False
                if close:
                    self._closed = True
                    self._fd = -1
            try:
                for fd in fds:
                    os.fsync(fd)
                    os.close(fd)
                if current >= 0:
                    os.fsync(current)
                if new_entries:
                    fsync_dir(self.directory)
            except OSError as exc:
                if close and current >= 0:
                    os.close(current)
                raise RecordingError(f"fsync of journal {self.directory} failed: {exc}; records "
                                     f"after seq {self._durable_seq} are not durable") from None
            if current >= 0:
                mark = encode_sync_frame(seq, where[0], where[1], time.monotonic_ns())
                if close:
                    try:
                        self._write_fd(current, mark)
                        os.fsync(current)
                    except OSError as exc:
                        raise RecordingError(f"durability mark for journal segment {self.directory}/"
                                             f"seg-{where[0]:06d}.rjl failed: {exc}") from None
                    finally:
                        os.close(current)
                else:
                    with self._lock:
                        if self._fd >= 0:
                            self._write_all(mark)
            self._durable_seq = max(self._durable_seq, seq)
            return self._durable_seq

    def _write_fd(self, fd: int, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        self._size += len(data)
        self.bytes_written += len(data)

    def close(self) -> int:
        """Final sync and close; returns the durable sequence number."""
        if self._closed and self._fd < 0:
            return self._durable_seq
        return self.sync(close=True)
