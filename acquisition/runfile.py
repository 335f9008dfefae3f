"""The consolidated HDF5 run file: written from the journals, read lazily.

:func:`write_run` converts a run directory's journals into one HDF5 file (it is both
the recorder's finalisation and the crash recovery: the journals are the truth, the
HDF5 file a product). It writes to a temporary name and renames (atomic_path), so a reader never
sees a half-written file. :func:`open_run` opens a run file lazily, checks the schema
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
from .journal import KIND_GAP, KIND_RECORD, scan_segment, segment_paths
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
    """What the conversion found for one stream."""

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
            lines.append(line)
            lines.extend(f"    ! {e}" for e in s.errors)
        return "\n".join(lines)


class _StreamWriter:
    """Appends records of one stream to chunked, resizable, checksummed datasets."""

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
        self._buf: list = []

    def add(self, fr) -> None:
        self._buf.append(fr)
        if len(self._buf) >= self.rows:
            self.flush()

    def flush(self) -> None:
        if not self._buf:
            return
        k = len(self._buf)
        n0, n1 = self.n, self.n + k
        block = np.empty((k, *self.shape), self.dtype)
        for i, fr in enumerate(self._buf):
            block[i] = fr.array()
        self.data.resize(n1, axis=0)
        self.data[n0:n1] = block
        for ds, vals in ((self.seq, [f.seq for f in self._buf]),
                         (self.t_host, [f.t_host_ns for f in self._buf]),
                         (self.t_dev, [np.nan if f.t_device is None else f.t_device for f in self._buf])):
            ds.resize(n1, axis=0)
            ds[n0:n1] = vals
        metas = [json.dumps(f.descr.get("meta", {}), separators=(",", ":")).encode() for f in self._buf]
        blob = np.frombuffer(b"".join(metas), dtype="u1")
        ends = self.n_meta + np.cumsum([len(m) for m in metas])
        self.meta.resize(self.n_meta + blob.size, axis=0)
        if blob.size:
            self.meta[self.n_meta:] = blob
        self.meta_off.resize(n1 + 1, axis=0)
        self.meta_off[n0 + 1:n1 + 1] = ends
        self.n_meta += blob.size
        self.n = n1
        self._buf = []


def _stream_header(stream_dir: Path, segs: list[Path]) -> tuple[dict | None, str | None]:
    """``stream.json`` of a stream directory if it is usable, and why not otherwise."""
    js = stream_dir / "stream.json"
    if not js.exists():
        return None, None
    try:
        header = json.loads(js.read_text())
    except (OSError, ValueError) as exc:
        return None, f"is unreadable or not JSON ({exc})"
    problem = header_problem(header)
    return (header, None) if problem is None else (None, problem)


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
        Records recovered per stream, torn tails, corrupt frames, gaps.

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
            rep = StreamReport(sdir.name)
            reports[sdir.name] = rep
            segs = segment_paths(sdir)
            rep.segments = len(segs)
            header, problem = _stream_header(sdir, segs)
            if problem is not None:
                rep.errors.append(f"{sdir / 'stream.json'} {problem}; the segment header describes the stream")
            scans = []
            for sp in segs:
                sc = scan_segment(sp)
                if sc.error:
                    rep.errors.append(sc.error)
                if header is None and sc.header is not None and header_problem(sc.header) is None:
                    header = sc.header
                scans.append(sc)
                rep.bad_frames += sc.bad_frames
                rep.skipped_bytes += sc.skipped_bytes
                if sc.torn_tail_bytes:
                    rep.torn_tail_bytes += sc.torn_tail_bytes
                    rep.torn_segment = sp.name
            if header is None:
                rep.errors.append(f"{sdir}: no readable stream header (stream.json or segment); skipped")
                continue
            g = streams.create_group(sdir.name)
            g.attrs["units"] = header.get("units", "")
            g.attrs["description"] = header.get("description", "")
            g.attrs["payload_dtype"] = header["dtype"]
            g.attrs["payload_shape"] = list(header["shape"])
            g.attrs["attrs_json"] = json.dumps(header.get("attrs", {}))
            w = _StreamWriter(g, header)
            gaps: list[tuple] = []
            last = None
            for sc in scans:
                for fr in sc.frames:
                    if fr.kind == KIND_GAP:
                        gp = fr.descr["gap"]
                        gaps.append((gp["t_start_ns"], gp["t_end_ns"], gp["seq_before"],
                                     gp["seq_after"], gp["reason"].encode()[:96]))
                        continue
                    if fr.kind != KIND_RECORD:
                        continue
                    if (fr.descr["dtype"] != w.dtype.str or tuple(fr.descr["shape"]) != w.shape
                            or (last is not None and fr.seq <= last.seq)):
                        rep.rejected += 1
                        continue
                    if last is not None and fr.seq > last.seq + 1 and not any(
                            g_[2] == last.seq and g_[3] == fr.seq for g_ in gaps):
                        gaps.append((last.t_host_ns, fr.t_host_ns, last.seq, fr.seq,
                                     b"sequence jump (records missing from the journal)"))
                    w.add(fr)
                    if rep.first_seq is None:
                        rep.first_seq = fr.seq
                    last = fr
                sc.frames = []
            w.flush()
            rep.records = w.n
            rep.last_seq = None if last is None else last.seq
            g.attrs["n_records"] = w.n
            gt = np.array(gaps, dtype=GAP_DTYPE)
            gds = g.create_dataset("gaps", data=gt, maxshape=(None,), chunks=(256,), fletcher32=True)
            gds.attrs["units"] = "t_*: ns host monotonic; seq_*: -1 when unknown"
            rep.gaps = len(gt)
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
