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

The scanner (:func:`scan_segment`) accepts a frame only when both CRCs match; after a
bad frame it resynchronises on the next ``b"RREC"`` magic, so one damaged frame costs
only itself, and bytes after the last good frame of a segment are reported as a torn
tail.
"""

from __future__ import annotations

import json
import math
import os
import struct
import threading
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import FormatError, RecordingError

__all__ = ["SEGMENT_MAGIC", "FRAME_MAGIC", "KIND_RECORD", "KIND_GAP", "JOURNAL_VERSION",
           "encode_record_frame", "encode_gap_frame", "Frame", "SegmentScan", "scan_segment",
           "StreamJournal", "fsync_dir", "segment_paths"]

SEGMENT_MAGIC = b"RHNSJRL1"
FRAME_MAGIC = b"RREC"
JOURNAL_VERSION = 1
KIND_RECORD = 0
KIND_GAP = 1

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


@dataclass
class SegmentScan:
    """What :func:`scan_segment` found in one segment file."""

    path: Path
    header: dict | None
    frames: list[Frame] = field(default_factory=list)
    bad_frames: int = 0
    skipped_bytes: int = 0
    torn_tail_bytes: int = 0
    error: str | None = None


def _read_segment_header(buf: bytes, path) -> tuple[dict, int]:
    if len(buf) < 16 or buf[:8] != SEGMENT_MAGIC:
        raise FormatError(f"{path}: not a rhinous journal segment (magic {buf[:8]!r}, "
                          f"expected {SEGMENT_MAGIC!r}) or truncated header ({len(buf)} bytes)")
    (n,) = struct.unpack_from("<I", buf, 8)
    end = 12 + n
    if n > MAX_DESCR_BYTES or len(buf) < end + 4:
        raise FormatError(f"{path}: segment header length {n} exceeds the file ({len(buf)} bytes)")
    raw = buf[12:end]
    (crc,) = struct.unpack_from("<I", buf, end)
    if zlib.crc32(raw) != crc:
        raise FormatError(f"{path}: segment header CRC mismatch")
    try:
        header = json.loads(raw)
    except ValueError as exc:
        raise FormatError(f"{path}: segment header is not JSON: {exc}") from None
    if header.get("journal_version") != JOURNAL_VERSION:
        raise FormatError(f"{path}: journal_version {header.get('journal_version')!r}, "
                          f"this reader handles {JOURNAL_VERSION}")
    return header, end + 4


def _try_frame(buf: bytes, pos: int) -> Frame | None:
    """Decode the frame at ``pos`` or return None if it is incomplete or corrupt.

    On success the frame's ``end`` attribute is the offset just past its trailing CRC."""
    end_hdr = pos + FRAME_HEADER_BYTES
    if end_hdr > len(buf):
        return None
    magic, kind, seq, t_host, t_dev, n_descr, n_payload = _HDR.unpack_from(buf, pos)
    (hcrc,) = _HDR_CRC.unpack_from(buf, pos + _HDR.size)
    if magic != FRAME_MAGIC or zlib.crc32(buf[pos:pos + _HDR.size]) != hcrc:
        return None
    if kind not in (KIND_RECORD, KIND_GAP) or n_descr > MAX_DESCR_BYTES or \
            n_descr + n_payload > MAX_BODY_BYTES or seq >= _I64:   # the recorder writes seq < 2**63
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
            if dt.kind not in "biufc" or int(np.prod(shape)) * dt.itemsize != n_payload:
                return None
        else:
            g = descr["gap"]
            if not all(-_I64 <= int(g[k]) < _I64 for k in ("t_start_ns", "t_end_ns", "seq_before", "seq_after")) \
                    or not isinstance(g["reason"], str):
                return None
    except (ValueError, KeyError, TypeError):
        return None
    return Frame(kind, seq, t_host, None if math.isnan(t_dev) else t_dev, descr,
                 bytes(body_p), pos, end_body + 4)


def scan_segment(path: os.PathLike) -> SegmentScan:
    """Read one segment file and return its CRC-valid frames and damage report.

    Never raises on damaged frames: they are counted in ``bad_frames`` /
    ``skipped_bytes`` (damage followed by good frames) or ``torn_tail_bytes`` (damage
    at the end, the usual result of a crash mid-write). A missing or corrupt segment
    header is reported in ``error`` with no frames.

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
    try:
        header, pos = _read_segment_header(buf, path)
    except FormatError as exc:
        return SegmentScan(path, None, error=str(exc), torn_tail_bytes=len(buf))
    scan = SegmentScan(path, header)
    n = len(buf)
    while pos < n:
        fr = _try_frame(buf, pos)
        if fr is not None:
            scan.frames.append(fr)
            pos = fr.end
            continue
        nxt = buf.find(FRAME_MAGIC, pos + 1)
        while nxt != -1 and _try_frame(buf, nxt) is None:
            nxt = buf.find(FRAME_MAGIC, nxt + 1)
        if nxt == -1:
            scan.torn_tail_bytes = n - pos
            break
        scan.bad_frames += 1
        scan.skipped_bytes += nxt - pos
        pos = nxt
    return scan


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
            raise RecordingError(f"cannot create journal segment {path}: {exc}") from None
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
            raise RecordingError(f"write to journal segment {self.directory}/seg-{self._index:06d}.rjl "
                                 f"failed: {exc}") from None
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
        """fsync what was written so far; return the durable sequence number."""
        with self._sync_lock:
            with self._lock:
                fds = self._retired
                self._retired = []
                current = self._fd
                seq = self._last_seq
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
                    if close:
                        os.close(current)
                if new_entries:
                    fsync_dir(self.directory)
            except OSError as exc:
                raise RecordingError(f"fsync of journal {self.directory} failed: {exc}; records "
                                     f"after seq {self._durable_seq} are not durable") from None
            self._durable_seq = max(self._durable_seq, seq)
            return self._durable_seq

    def close(self) -> int:
        """Final sync and close; returns the durable sequence number."""
        if self._closed and self._fd < 0:
            return self._durable_seq
        return self.sync(close=True)
