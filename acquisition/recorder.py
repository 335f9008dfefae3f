"""The crash-safe recorder: journal every record, fsync on a bounded policy, finalise to HDF5.

Producers call :meth:`Recorder.append` (or :meth:`Recorder.record`); the frame goes to
the stream's journal segment at once (``os.write``, no waiting on the disk). A
background thread fsyncs each stream's journal every ``fsync_every`` records or every
``fsync_interval`` seconds, whichever comes first, and only then marks the records
durable (:meth:`Recorder.durable_seq`, :meth:`Recorder.wait_durable`, the
``on_durable`` callback). A crash (SIGKILL, power loss) therefore loses at most the
records that were never acknowledged. :meth:`Recorder.close` syncs, closes and
converts the journals into ``run.h5`` (:func:`acquisition.runfile.write_run`);
:func:`recover` does the same conversion for a run whose recorder died.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import socket
import threading
import time
from pathlib import Path

import numpy as np

from ultrasound import __version__
from ultrasound.validate import positive
from ultrasound.errors import ParameterError, ShapeError

from .errors import RecordingError, TransportTimeout
from .files import write_text
from .journal import StreamJournal, encode_gap_frame, encode_record_frame, fsync_dir
from .records import Record, check_stream_name, now_ns
from .runfile import RUN_FILE_NAME, RunReport, write_run

__all__ = ["Recorder", "recover", "DEFAULT_FSYNC_EVERY", "DEFAULT_FSYNC_INTERVAL",
           "DEFAULT_SEGMENT_BYTES"]

#: fsync a stream after this many records ...
DEFAULT_FSYNC_EVERY = 64
#: ... or this many seconds after its oldest unsynced record, whichever comes first.
DEFAULT_FSYNC_INTERVAL = 0.05
#: Rotate a stream's journal segment once it reaches this size (bytes).
DEFAULT_SEGMENT_BYTES = 64 * 1024 * 1024


class _Stream:
    def __init__(self, name, journal, dtype, shape):
        self.name = name
        self.journal = journal
        self.dtype = dtype
        self.shape = shape
        self.next_seq = 0
        self.unsynced = 0
        self.records = 0
        self.bytes = 0
        self.lock = threading.Lock()


class Recorder:
    """Journal records durably and finalise them into one HDF5 file per run.

    Parameters
    ----------
    run_dir : path
        Run directory; created, and must not already hold a journal.
    fsync_every : int
        fsync a stream after this many records (default :data:`DEFAULT_FSYNC_EVERY` = 64).
    fsync_interval : float
        ... or this many s after the first unsynced record (default 0.05 s).
    segment_bytes : int
        Rotate journal segments at this size (default 64 MiB).
    metadata : dict, optional
        Run metadata (JSON-serialisable), stored in ``run.json`` and the HDF5 root.
    on_durable : callable, optional
        ``on_durable(stream, seq)`` called from the sync thread after each fsync with
        the highest durable sequence number of that stream.

    Example
    -------
    >>> import numpy as np
    >>> with Recorder("/tmp/run-doc") as rec:           # doctest: +SKIP
    ...     rec.add_stream("enc", dtype="i8", shape=(1,), units="counts")
    ...     r = rec.record("enc", np.array([42]))
    >>> # /tmp/run-doc/run.h5 now holds the record
    """

    def __init__(self, run_dir: os.PathLike, *, fsync_every: int = DEFAULT_FSYNC_EVERY,
                 fsync_interval: float = DEFAULT_FSYNC_INTERVAL,
                 segment_bytes: int = DEFAULT_SEGMENT_BYTES, metadata: dict | None = None,
                 on_durable=None):
        if int(fsync_every) != fsync_every or fsync_every < 1:
            raise ParameterError(f"fsync_every = {fsync_every!r} records must be an integer >= 1")
        self.fsync_interval = positive("fsync_interval", fsync_interval, "s")
        if int(segment_bytes) != segment_bytes or segment_bytes < 4096:
            raise ParameterError(f"segment_bytes = {segment_bytes!r} must be an integer >= 4096")
        self.fsync_every = int(fsync_every)
        self.segment_bytes = int(segment_bytes)
        self.run_dir = Path(run_dir)
        self.on_durable = on_durable
        jdir = self.run_dir / "journal"
        if jdir.exists():
            raise RecordingError(f"{self.run_dir} already holds a journal; use a new run directory "
                                 "(or `rhinous recover` to convert it)")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        meta = {} if metadata is None else dict(metadata)
        run_json = {"created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(),
                    "host": socket.gethostname(), "rhinous_version": __version__,
                    "fsync_every": self.fsync_every, "fsync_interval_s": self.fsync_interval,
                    "segment_bytes": self.segment_bytes, "metadata": meta}
        try:
            raw = json.dumps(run_json, indent=1, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise RecordingError(f"run metadata is not JSON-serialisable: {exc}") from None
        write_text(self.run_dir / "run.json", raw)
        jdir.mkdir()
        fsync_dir(self.run_dir)
        self._jdir = jdir
        self._streams: dict[str, _Stream] = {}
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._durable_cond = threading.Condition()
        self._kick = False
        self._closed = False
        self._error: BaseException | None = None
        self.t_start_ns = now_ns()
        self._thread = threading.Thread(target=self._sync_loop, name="rhinous-recorder-sync", daemon=True)
        self._thread.start()

    # -------------------------------------------------------------------- streams
    def add_stream(self, name: str, *, dtype, shape, units: str = "", description: str = "",
                   attrs: dict | None = None) -> None:
        """Declare a stream: payload dtype and shape (fixed), unit and description."""
        check_stream_name(name)
        dt = np.dtype(dtype)
        if dt.kind not in "biufc":
            raise ShapeError(f"stream {name!r}: dtype {dt} is not numeric")
        shp = tuple(int(s) for s in shape)
        if any(s < 0 for s in shp):
            raise ShapeError(f"stream {name!r}: shape {shp} has a negative length")
        header = {"stream": name, "dtype": dt.str, "shape": list(shp), "units": str(units),
                  "description": str(description), "attrs": dict(attrs or {})}
        try:
            raw = json.dumps(header, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise RecordingError(f"stream {name!r}: attrs are not JSON-serialisable: {exc}") from None
        with self._lock:
            self._check_open()
            if name in self._streams:
                raise RecordingError(f"stream {name!r} is already declared")
            journal = StreamJournal(self._jdir / name, header, segment_bytes=self.segment_bytes)
            sj = self._jdir / name / "stream.json"
            try:                          # a new file only: never through a planted link
                fd = os.open(sj, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
                             | getattr(os, "O_CLOEXEC", 0), 0o644)
            except OSError as exc:
                raise RecordingError(f"cannot create {sj}: {exc}") from None
            with os.fdopen(fd, "w") as fh:
                fh.write(raw)
                fh.flush()
                os.fsync(fh.fileno())
            fsync_dir(self._jdir / name)
            self._streams[name] = _Stream(name, journal, dt, shp)

    @property
    def streams(self) -> list[str]:
        return list(self._streams)

    def _check_open(self):
        if self._error is not None:
            raise RecordingError(f"recorder for {self.run_dir} failed: {self._error}")
        if self._closed:
            raise RecordingError(f"recorder for {self.run_dir} is closed")

    def _get(self, name: str) -> _Stream:
        try:
            return self._streams[name]
        except KeyError:
            raise RecordingError(f"stream {name!r} is not declared; declared: {list(self._streams)} "
                                 "(call add_stream first)") from None

    # -------------------------------------------------------------------- writing
    def append(self, record: Record) -> int:
        """Journal one record; returns its sequence number (durable after the next sync).

        Safe to call from several threads; on one stream the sequence numbers must still rise
        (a record whose ``seq`` is not above the last one journalled is refused), so threads
        sharing a stream should use :meth:`record`, which numbers them.
        """
        self._check_open()
        st = self._get(record.stream)
        self._check_payload(st, record.payload)
        frame = encode_record_frame(record.seq, record.t_host_ns, record.t_device, record.payload,
                                    record.metadata_json())
        with st.lock:
            self._journal(st, record.seq, frame)
        self._kick_if(st)
        return record.seq

    def record(self, stream: str, payload, *, t_device: float | None = None,
               metadata: dict | None = None, t_host_ns: int | None = None) -> Record:
        """Build a record with the next sequence number (and now as host time) and append it.

        Thread-safe on one stream: the next sequence number is taken and the frame journalled
        under the stream's lock, so records from several threads get distinct, rising numbers
        and none is refused. As with :meth:`append`, the record is in the journal (written,
        durable after the next sync) when this returns.
        """
        self._check_open()
        st = self._get(stream)
        arr = np.asarray(payload)
        self._check_payload(st, arr)
        meta = metadata or {}
        with st.lock:
            rec = Record(stream, st.next_seq, now_ns() if t_host_ns is None else int(t_host_ns), t_device,
                         arr, meta)
            frame = encode_record_frame(rec.seq, rec.t_host_ns, rec.t_device, arr, rec.metadata_json())
            self._journal(st, rec.seq, frame)
        self._kick_if(st)
        return rec

    @staticmethod
    def _check_payload(st: _Stream, p: np.ndarray) -> None:
        if p.dtype != st.dtype or p.shape != st.shape:
            raise ShapeError(f"record for stream {st.name!r} has dtype {p.dtype} shape {p.shape}; the "
                             f"stream is declared as dtype {st.dtype} shape {st.shape}")

    def _journal(self, st: _Stream, seq: int, frame: bytes) -> None:
        """Write one frame to the stream's journal and advance its counters (under ``st.lock``)."""
        if seq < st.next_seq:
            raise RecordingError(f"stream {st.name!r}: seq {seq} is not above the last "
                                 f"recorded seq {st.next_seq - 1}")
        st.journal.append(frame, seq)
        st.next_seq = seq + 1
        st.records += 1
        st.bytes += len(frame)
        st.unsynced += 1

    def _kick_if(self, st: _Stream) -> None:
        """Wake the sync thread once ``fsync_every`` records of ``st`` wait for their fsync."""
        if st.unsynced >= self.fsync_every:
            with self._cond:
                self._kick = True
                self._cond.notify()

    def add_gap(self, stream: str, t_start_ns: int, t_end_ns: int, reason: str, *,
                seq_before: int = -1, seq_after: int = -1) -> None:
        """Journal a gap (host-time interval without data, e.g. while reconnecting)."""
        self._check_open()
        st = self._get(stream)
        if int(t_end_ns) < int(t_start_ns):
            raise ParameterError(f"gap t_end_ns = {t_end_ns} must be >= t_start_ns = {t_start_ns}")
        with st.lock:
            st.journal.append(encode_gap_frame(t_start_ns, t_end_ns, seq_before, seq_after, reason), None)
            st.unsynced += 1
        with self._cond:
            self._kick = True
            self._cond.notify()

    def last_seq(self, stream: str) -> int:
        """Highest sequence number journalled on ``stream`` (durable or not yet); -1 if none."""
        return self._get(stream).journal.last_seq

    # -------------------------------------------------------------------- durability
    def durable_seq(self, stream: str) -> int:
        """Highest durable (fsynced) sequence number of ``stream``; -1 if none yet."""
        return self._get(stream).journal.durable_seq

    def wait_durable(self, stream: str, seq: int, timeout: float = 5.0) -> None:
        """Block until record ``seq`` of ``stream`` is durable or raise TransportTimeout."""
        st = self._get(stream)
        deadline = time.monotonic() + positive("timeout", timeout, "s")
        with self._durable_cond:
            while st.journal.durable_seq < seq:
                if self._error is not None:
                    raise RecordingError(f"recorder for {self.run_dir} failed: {self._error}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TransportTimeout(f"record {stream}#{seq} not durable after {timeout} s "
                                           f"(durable up to {st.journal.durable_seq})")
                with self._cond:
                    self._kick = True
                    self._cond.notify()
                self._durable_cond.wait(min(left, self.fsync_interval))

    def flush(self) -> None:
        """fsync every stream now (synchronously)."""
        self._check_open()
        self._sync_all()

    def _sync_all(self) -> None:
        for st in list(self._streams.values()):
            if not st.journal.pending():
                continue
            with st.lock:
                st.unsynced = 0
            seq = st.journal.sync()
            if self.on_durable is not None and seq >= 0:
                self.on_durable(st.name, seq)
        with self._durable_cond:
            self._durable_cond.notify_all()

    def _sync_loop(self) -> None:
        while True:
            with self._cond:
                if not self._kick and not self._closed:
                    self._cond.wait(self.fsync_interval)
                self._kick = False
                closing = self._closed
            if closing:
                return
            try:
                self._sync_all()
            except BaseException as exc:  # surfaced to producers through _check_open
                self._error = exc
                with self._durable_cond:
                    self._durable_cond.notify_all()
                return

    # -------------------------------------------------------------------- stats & close
    def stats(self) -> dict:
        """Records, bytes and durable seq per stream."""
        return {n: {"records": s.records, "bytes": s.bytes, "durable_seq": s.journal.durable_seq,
                    "segments": s.journal._index + 1} for n, s in self._streams.items()}

    def close(self, finalize: bool = True) -> RunReport | None:
        """Sync and close every journal; with ``finalize`` write ``run.h5`` and return its report."""
        if self._closed:
            return None
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join()
        err = self._error
        for st in self._streams.values():
            st.journal.close()
            if self.on_durable is not None and st.journal.durable_seq >= 0:
                self.on_durable(st.name, st.journal.durable_seq)
        if err is not None:
            raise RecordingError(f"recorder for {self.run_dir} failed: {err}")
        if finalize:
            return write_run(self.run_dir, self.run_dir / RUN_FILE_NAME)
        return None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(finalize=True)


def recover(run_dir: os.PathLike, out: os.PathLike | None = None) -> RunReport:
    """Rebuild a run's HDF5 file from its journals after a crash.

    Every CRC-valid record is kept; a torn tail (the frame being written when the
    process died) is discarded and reported; corrupt frames in the middle of a segment
    are skipped and counted.

    Parameters
    ----------
    run_dir : path
        The run directory (``run.json``, ``journal/``).
    out : path, optional
        Output file (default ``run_dir/run.h5``).

    Returns
    -------
    RunReport
        ``report.records``, per-stream torn tails; ``print(report.summary())``.

    Example
    -------
    >>> print(recover("runs/crashed").summary())     # doctest: +SKIP
    """
    return write_run(run_dir, out)
