"""Hokuyo UTM-30LX laser range finder: SCIP 2.0 codec, parser and driver (host side).

Protocol facts (``/work/shared/reference/acquisition-anchors.md`` section 3; SCIP 2.0
specification C-42-03320B):

* a request is a two-letter command, its parameters, an optional ``;tag`` (up to 16
  characters, echoed), then LF;
* a reply is the echo line, a status line (2 characters + sum), data lines of at most
  64 characters + sum, and an empty line (LF LF);
* the sum character is ``(sum(bytes) & 0x3F) + 0x30``; data lines are concatenated
  (sums removed) **before** decoding because values cross line boundaries;
* values are 6-bit characters offset by 0x30: 2 characters (GS/MS), 3 (GD/MD), 4 (the
  24-bit millisecond timestamp, which wraps every 16 777.216 s);
* UTM-30LX: 1081 steps of 0.25 deg (ARES 1440), front step 540, 40 Hz.
* The parameter lines of PP carry ``KEY:VALUE;`` + sum; the sum covers ``KEY:VALUE``
  (without ``;``) [secondary: as in the hokuyolx driver].
* status codes depend on the command (:data:`STATUS_MEANING`, :func:`status_meaning`):
  GD/MD parameter errors 01..07 (spec p.11, p.13), BM 01/02, TM 01..04; 0D/0E undefined
  command, 0G tag longer than 16 letters, 0H invalid letters, 0L abnormal state, 0M
  unstable scanner for any command. ``laser_on()`` accepts BM ``02`` (laser already on)
  as urg_library does; :meth:`UTM30LX.read_scan` skips a transient ``0M`` block and counts it;
* a clustered value is placed at the **first** step of its cluster (:func:`cluster_steps`),
  the convention of urg_library and hokuyolx; the sensor reports the cluster's minimum range.

The parser is strict (every sum, the 64-character line layout, the expected echo and
the expected value count); with the 6-bit sum and the 0x30..0x6F alphabet this rejects
every single-byte error, insertion or deletion in a scan reply. Two errors in one line
that cancel in the sum cannot be detected by this protocol.

The device side is :class:`acquisition.devices.scip_emulator.ScipEmulator`;
:class:`UTM30LX` is an :class:`acquisition.device.Device`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ultrasound.errors import ParameterError

from ..errors import ProtocolError
from ..transport import Transport, wire_bytes

__all__ = ["encode", "decode", "encode_values", "decode_values", "checksum", "format_reply",
           "parse_reply", "ScipReply", "parse_scan", "TimestampUnwrapper", "UTM30LX_PARAMS",
           "STATUS_MEANING", "COMMON_STATUS", "status_meaning", "TIMESTAMP_WRAP_MS", "UTM30LX",
           "LidarScan", "step_angles", "cluster_steps"]

LF = b"\n"
#: ``PP`` reply of a UTM-30LX (values from the anchors' table).
UTM30LX_PARAMS = {"MODL": "UTM-30LX", "DMIN": 23, "DMAX": 60000, "ARES": 1440, "AMIN": 0,
                  "AMAX": 1080, "AFRT": 540, "SCAN": 2400}
_INT_KEYS = ("DMIN", "DMAX", "ARES", "AMIN", "AMAX", "AFRT", "SCAN")
#: Status codes every command may return: the "invalid commands" table of the SCIP 2.0
#: specification (C-42-03320B p.23) for 0D, 0E, 0G and 0H; hokuyolx (statuses.py) for 0L and
#: 0M, which the quoted spec pages do not list. A real URG-04LX-UG01 answers the unknown
#: command ``SCIP2.0`` with ``0E``.
COMMON_STATUS = {
    b"00": "OK",
    b"0D": "undefined command 1",
    b"0E": "undefined command 2 (the command is not defined)",
    b"0G": "string character in command exceeds 16 letters",
    b"0H": "string character has invalid letters",
    b"0L": "sensor is in an abnormal state",
    b"0M": "unstable scanner condition",
}
#: GD/GS parameter errors (spec p.13) and MD/MS ones (spec p.11, which adds 06 and 07).
_STEP_STATUS = {
    b"01": "starting step has non-numeric value",
    b"02": "end step has non-numeric value",
    b"03": "cluster count has non-numeric value",
    b"04": "end step is out of range",
    b"05": "end step is smaller than starting step",
}
_GD_STATUS = {**_STEP_STATUS, b"10": "laser is off"}
_MD_STATUS = {**_STEP_STATUS, b"06": "scan interval has non-numeric value",
              b"07": "number of scan has non-numeric value", b"99": "scan data follows"}
#: Command-specific status meanings (two-letter command -> status -> meaning); the same code
#: means different things for different commands (``01`` is a bad starting step for GD, a
#: laser malfunction for BM, an invalid control code for TM). Look codes up with
#: :func:`status_meaning`, which falls back to :data:`COMMON_STATUS`.
STATUS_MEANING = {
    b"GD": _GD_STATUS, b"GS": _GD_STATUS,
    b"MD": _MD_STATUS, b"MS": _MD_STATUS,
    # spec p.14; urg_library urg_laser_on expects {0, 2}; hokuyolx activation_statuses
    b"BM": {b"01": "unable to control due to laser malfunction", b"02": "laser is already on"},
    # spec p.15; hokuyolx tsync_statuses
    b"TM": {b"01": "invalid control code", b"02": "adjust mode is already on (TM0 repeated)",
            b"03": "adjust mode is already off (TM2 repeated)",
            b"04": "adjust mode is off when requested for time (TM1 outside TM0 ... TM2)"},
}
TIMESTAMP_WRAP_MS = 1 << 24


def status_meaning(command: bytes, status: bytes) -> str:
    """Meaning of the 2-character ``status`` a SCIP ``command`` returned.

    Parameters
    ----------
    command : bytes
        The request or its echo; only the first two letters (the command name) count.
    status : bytes
        The two status characters (without the sum).

    Returns
    -------
    str
        The command's own meaning of the code (:data:`STATUS_MEANING`), else the meaning
        every command shares (:data:`COMMON_STATUS`), else ``"undocumented status"``.

    Example
    -------
    >>> status_meaning(b"BM", b"02"), status_meaning(b"GD0000108001", b"04")
    ('laser is already on', 'end step is out of range')
    >>> status_meaning(b"SCIP2.0", b"0E")
    'undefined command 2 (the command is not defined)'
    """
    name, code = bytes(command[:2]), bytes(status)
    meaning = STATUS_MEANING.get(name, {}).get(code) or COMMON_STATUS.get(code)
    return meaning or (f"undocumented status {code.decode('ascii', 'replace')} "
                       f"for {name.decode('ascii', 'replace')}")


def checksum(line: bytes) -> int:
    """SCIP sum character of ``line``: low 6 bits of the byte sum plus 0x30.

    Example
    -------
    >>> chr(checksum(b"00"))
    'P'
    """
    return (sum(line) & 0x3F) + 0x30


def encode(value: int, n_chars: int) -> bytes:
    """Encode a non-negative integer in ``n_chars`` 6-bit SCIP characters.

    Example
    -------
    >>> encode(1234, 2), encode(5432, 3), encode(16_000_000, 4)
    (b'CB', b'1Dh', b'm2@0')
    """
    v = int(value)
    if n_chars not in (2, 3, 4) or not 0 <= v < 1 << (6 * n_chars):
        raise ParameterError(f"value {value!r} does not fit in {n_chars} SCIP characters "
                             f"(0 .. {(1 << (6 * n_chars)) - 1}; n_chars in 2, 3, 4)")
    return bytes(((v >> (6 * (n_chars - 1 - i))) & 0x3F) + 0x30 for i in range(n_chars))


def decode(chars: bytes) -> int:
    """Decode 2-4 SCIP characters to an integer (raises ProtocolError outside 0x30..0x6F).

    Example
    -------
    >>> decode(b"CB"), decode(b"1Dh"), decode(b"m2@0")
    (1234, 5432, 16000000)
    """
    v = 0
    for c in bytes(chars):
        if not 0x30 <= c <= 0x6F:
            raise ProtocolError(f"byte 0x{c:02x} is not a SCIP data character (0x30..0x6f)")
        v = (v << 6) | (c - 0x30)
    return v


def encode_values(values, n_chars: int) -> bytes:
    """Encode an array of integers, ``n_chars`` characters each."""
    v = np.asarray(values, dtype=np.int64).ravel()
    if v.size and (v.min() < 0 or v.max() >= 1 << (6 * n_chars)):
        raise ParameterError(f"values must be in [0, {(1 << (6 * n_chars)) - 1}] for {n_chars} characters")
    shifts = 6 * np.arange(n_chars - 1, -1, -1)
    return (((v[:, None] >> shifts) & 0x3F) + 0x30).astype(np.uint8).tobytes()


def decode_values(data: bytes, n_chars: int) -> np.ndarray:
    """Decode concatenated ``n_chars``-character values to an int64 array."""
    a = np.frombuffer(data, dtype=np.uint8)
    if a.size % n_chars:
        raise ProtocolError(f"{a.size} data characters are not a multiple of {n_chars}")
    bad = (a < 0x30) | (a > 0x6F)
    if bad.any():
        i = int(np.argmax(bad))
        raise ProtocolError(f"byte 0x{a[i]:02x} at data offset {i} is not a SCIP data character")
    d = (a.astype(np.int64) - 0x30).reshape(-1, n_chars)
    shifts = 6 * np.arange(n_chars - 1, -1, -1)
    return (d << shifts).sum(axis=1)


def format_reply(echo: bytes, status: bytes, data: bytes = b"", *, timestamp: int | None = None,
                 text_lines: list[bytes] | None = None) -> bytes:
    """Build a complete SCIP reply block (echo, status, [timestamp], data lines, LF).

    ``data`` is split into 64-character lines; ``text_lines`` (PP, VV) end in ``;`` and
    get a sum over the line without the ``;``.
    """
    out = [echo, LF, status, bytes([checksum(status)]), LF]
    if timestamp is not None:
        ts = encode(timestamp % TIMESTAMP_WRAP_MS, 4)
        out += [ts, bytes([checksum(ts)]), LF]
    for i in range(0, len(data), 64):
        chunk = data[i:i + 64]
        out += [chunk, bytes([checksum(chunk)]), LF]
    for t in text_lines or []:
        out += [t, b";", bytes([checksum(t)]), LF]
    out.append(LF)
    return b"".join(out)


@dataclass(frozen=True)
class ScipReply:
    """A checked reply: echo line, 2-character status, data lines with sums removed."""

    echo: bytes
    status: bytes
    lines: tuple[bytes, ...]


def parse_reply(block: bytes, expect_echo: bytes | None = None, *, text: bool = False) -> ScipReply:
    """Parse and check one reply block (ending in LF LF).

    Parameters
    ----------
    block : bytes
        The bytes from the echo up to and including the empty line.
    expect_echo : bytes, optional
        The echo the request must produce (the request without its LF); compared exactly.
    text : bool
        Data lines are ``KEY:VALUE;`` + sum (PP, VV, II) rather than encoded data.

    Raises
    ------
    ProtocolError
        Truncated block, wrong echo, bad sum, a data line longer than 64 characters; a
        ``block`` or ``expect_echo`` that is not bytes.
    """
    block = wire_bytes(block, "SCIP reply")
    if expect_echo is not None:
        expect_echo = wire_bytes(expect_echo, "SCIP expected echo")
    if len(block) < 6 or not block.endswith(b"\n\n"):
        raise ProtocolError(f"SCIP reply of {len(block)} bytes is truncated (no terminating empty line)")
    lines = block[:-2].split(LF)
    if len(lines) < 2:
        raise ProtocolError("SCIP reply has no status line")
    echo, status = lines[0], lines[1]
    if expect_echo is not None and echo != expect_echo:
        raise ProtocolError(f"SCIP echo {echo[:40]!r} does not match the request {expect_echo[:40]!r}")
    if any(c < 0x20 or c > 0x7E for c in echo):
        raise ProtocolError(f"SCIP echo {echo[:40]!r} holds non-printable bytes")
    if len(status) != 3 or status[2] != checksum(status[:2]) or \
            not all(0x30 <= c <= 0x39 or 0x41 <= c <= 0x5A for c in status[:2]):
        raise ProtocolError(f"SCIP status line {status!r} is malformed or fails its sum")
    data = []
    for k, ln in enumerate(lines[2:]):
        if text:
            if len(ln) < 3 or ln[-2:-1] != b";" or ln[-1] != checksum(ln[:-2]) or \
                    any(c < 0x20 or c > 0x7E for c in ln):
                raise ProtocolError(f"SCIP text line {k} {ln[:40]!r} is malformed or fails its sum")
            data.append(ln[:-2])
        else:
            if not 2 <= len(ln) <= 65 or ln[-1] != checksum(ln[:-1]):
                raise ProtocolError(f"SCIP data line {k} ({len(ln)} bytes) is malformed or fails its sum")
            data.append(ln[:-1])
    return ScipReply(echo, status[:2], tuple(data))


def parse_scan(reply: ScipReply, n_chars: int, n_values: int) -> tuple[int, np.ndarray]:
    """Timestamp (ms, 24 bit) and ``n_values`` decoded values of a GD/GS/MD/MS scan reply."""
    if reply.status not in (b"00", b"99"):
        raise ProtocolError(f"scan reply status {reply.status.decode()}: "
                            f"{status_meaning(reply.echo, reply.status)}")
    if len(reply.lines) < 1 or len(reply.lines[0]) != 4:
        raise ProtocolError("scan reply has no 4-character timestamp line")
    body = reply.lines[1:]
    expected = n_values * n_chars
    if any(len(ln) != 64 for ln in body[:-1]) or (body and not 1 <= len(body[-1]) <= 64):
        raise ProtocolError("scan data lines must hold 64 characters except the last")
    data = b"".join(body)
    if len(data) != expected:
        raise ProtocolError(f"scan holds {len(data)} data characters, expected {expected} "
                            f"({n_values} values x {n_chars})")
    return decode(reply.lines[0]), decode_values(data, n_chars)


class TimestampUnwrapper:
    """Unwrap the 24-bit millisecond device clock into a monotonic count of ms.

    Example
    -------
    >>> u = TimestampUnwrapper()
    >>> u(16_777_200), u(10)
    (16777200, 16777226)
    """

    def __init__(self):
        self._last = None
        self._offset = 0

    def __call__(self, ts: int) -> int:
        if self._last is not None and ts < self._last and self._last - ts > TIMESTAMP_WRAP_MS // 2:
            self._offset += TIMESTAMP_WRAP_MS
        self._last = ts
        return ts + self._offset


def cluster_steps(first: int, last: int, cluster: int = 1) -> np.ndarray:
    """The step each value of a ``first`` .. ``last`` request with ``cluster`` is reported at.

    Convention: the **first** step of each cluster (``first``, ``first + cluster``, ...; the
    last cluster may be shorter). This is what urg_library (``urg_utils.c``: ``step =
    index * skip_step - front_index + first_index``) and hokuyolx
    (``angles[start:end + 1:grouping]``) use. The sensor itself reports the minimum range of
    the cluster's steps (spec: "step having minimum measurement value ... in the cluster will
    be the output data") without saying which step that was, so the true direction of a
    value lies anywhere in ``[step, step + cluster - 1]``: up to ``(cluster - 1)`` steps
    (``(cluster - 1) * 360 / ARES`` deg) after the reported one.

    Example
    -------
    >>> cluster_steps(100, 107, 3).tolist()
    [100, 103, 106]
    """
    return np.arange(first, last + 1, max(int(cluster), 1), dtype=np.int64)


def step_angles(first: int, last: int, cluster: int = 1, params: dict = UTM30LX_PARAMS) -> np.ndarray:
    """Beam angles in rad of the values of a scan request: ``2 pi (step - AFRT) / ARES``.

    Parameters
    ----------
    first, last : int
        Starting and end step of the request (inclusive).
    cluster : int
        Cluster count; each value is placed at the **first** step of its cluster
        (:func:`cluster_steps`, the convention of urg_library and hokuyolx).
    params : dict
        ``PP`` parameters (``AFRT`` front step, ``ARES`` steps per revolution).

    Returns
    -------
    numpy.ndarray
        One angle per value, rad, 0 at the front step, positive counter-clockwise.
    """
    steps = cluster_steps(first, last, cluster).astype(np.float64)
    return 2 * math.pi * (steps - params["AFRT"]) / params["ARES"]


# --------------------------------------------------------------------------- driver
@dataclass(frozen=True)
class LidarScan:
    """One scan: ranges in m (NaN where the device reported an error code), angles in rad."""

    ranges: np.ndarray
    angles: np.ndarray
    timestamp_ms: int
    raw: np.ndarray


class UTM30LX:
    """Driver for the Hokuyo UTM-30LX over any :class:`~acquisition.transport.Transport`.

    Parameters
    ----------
    transport : Transport
        e.g. ``SerialTransport("/dev/ttyACM0")`` (USB CDC) or a pseudo-terminal slave.
    timeout : float
        Timeout of every request in s.
    stream : str
        Stream name of the records :meth:`read` returns (default ``"lidar"``).

    Example
    -------
    >>> lidar = UTM30LX(SerialTransport("/dev/ttyACM0"))   # doctest: +SKIP
    >>> lidar.laser_on(); scan = lidar.scan()              # doctest: +SKIP
    """

    def __init__(self, transport: Transport, *, timeout: float = 1.0, stream: str = "lidar"):
        self.t = transport
        self.stream = stream
        self.timeout = float(timeout)
        self.unwrap = TimestampUnwrapper()
        self.params = dict(UTM30LX_PARAMS)
        self._cont = None
        #: streamed blocks with status 0M (unstable scanner) that :meth:`read_scan` skipped
        self.unstable_scans = 0

    def _request(self, cmd: bytes, *, text: bool = False) -> ScipReply:
        self.t.write(cmd + LF)
        block = self.t.read_until(b"\n\n", self.timeout)
        return parse_reply(block, expect_echo=cmd, text=text)

    def _ok(self, cmd: bytes, accept: tuple[bytes, ...] = (b"00",)) -> bytes:
        """Send ``cmd``; return its status if in ``accept``, else raise ProtocolError."""
        r = self._request(cmd)
        if r.status not in accept:
            raise ProtocolError(f"{cmd.decode()} failed with status {r.status.decode()}: "
                                f"{status_meaning(cmd, r.status)}")
        return r.status

    def parameters(self) -> dict:
        """``PP``: sensor parameters (ints for the numeric keys)."""
        r = self._request(b"PP", text=True)
        out = {}
        for ln in r.lines:
            key, sep, value = ln.decode("ascii").partition(":")
            if not sep:
                raise ProtocolError(f"PP line {ln!r} has no ':'")
            if key in _INT_KEYS:
                if not value.isdigit():
                    raise ProtocolError(f"PP {key} = {value!r} is not an integer")
                out[key] = int(value)
            else:
                out[key] = value
        missing = [k for k in _INT_KEYS if k not in out]
        if missing:
            raise ProtocolError(f"PP reply lacks {missing}")
        self.params = out
        return out

    def laser_on(self) -> bool:
        """``BM``: switch the laser on.

        Returns
        -------
        bool
            True if this call switched it on (status 00), False if it was already on
            (status 02, "laser is already on"; accepted, as urg_library and hokuyolx do).

        Raises
        ------
        ProtocolError
            Any other status, e.g. 01 "unable to control due to laser malfunction".
        """
        return self._ok(b"BM", accept=(b"00", b"02")) == b"00"

    def stop(self) -> None:
        """``QT``: stop streaming and switch the laser off."""
        self._cont = None
        self.t.write(b"QT" + LF)
        deadline = time.monotonic() + self.timeout
        while True:       # skip scans already in flight until the QT echo arrives
            block = self.t.read_until(b"\n\n", max(deadline - time.monotonic(), 1e-3))
            if block.startswith(b"QT\n"):
                r = parse_reply(block, expect_echo=b"QT")
                if r.status != b"00":
                    raise ProtocolError(f"QT failed with status {r.status!r}")
                return

    def reset(self) -> None:
        """``RS``: reset the sensor state."""
        self._cont = None
        self._ok(b"RS")

    def time_sync(self, n: int = 3) -> float:
        """``TM0/TM1/TM2``: device clock offset (device ms - host ms) averaged over ``n`` polls."""
        self._ok(b"TM0")
        offsets = []
        try:
            for _ in range(n):
                t0 = time.monotonic()
                r = self._request(b"TM1")
                t1 = time.monotonic()
                if r.status != b"00" or len(r.lines) != 1 or len(r.lines[0]) != 4:
                    raise ProtocolError(f"TM1 reply {r!r} is not a timestamp")
                offsets.append(decode(r.lines[0]) - 500.0 * (t0 + t1))
        finally:
            self._ok(b"TM2")
        return float(np.median(offsets))

    def _make_scan(self, reply: ScipReply, first, last, cluster, n_chars) -> LidarScan:
        n_values = len(step_angles(first, last, cluster, self.params))
        ts, vals = parse_scan(reply, n_chars, n_values)
        rng = vals.astype(np.float64) / 1000.0
        rng[vals < self.params["DMIN"]] = np.nan       # error codes, not ranges
        return LidarScan(rng, step_angles(first, last, cluster, self.params), self.unwrap(ts),
                         vals.astype(np.uint32))

    def scan(self, first: int = 0, last: int = 1080, cluster: int = 1) -> LidarScan:
        """``GD``: one scan (the laser must be on)."""
        self._check_steps(first, last, cluster)
        cmd = b"GD%04d%04d%02d" % (first, last, cluster)
        return self._make_scan(self._request(cmd), first, last, cluster, 3)

    def _check_steps(self, first, last, cluster):
        if not (0 <= first <= last <= self.params["AMAX"]) or not 1 <= cluster <= 99:
            raise ParameterError(f"steps {first}..{last} (cluster {cluster}) must satisfy 0 <= first <= "
                                 f"last <= {self.params['AMAX']} and 1 <= cluster <= 99")

    def start_continuous(self, first: int = 0, last: int = 1080, cluster: int = 1,
                         interval: int = 0, scans: int = 0) -> None:
        """``MD``: start streaming ``scans`` scans (0 = until :meth:`stop`)."""
        self._check_steps(first, last, cluster)
        if not 0 <= interval <= 9 or not 0 <= scans <= 99:
            raise ParameterError(f"interval {interval} must be 0..9 and scans {scans} 0..99")
        cmd = b"MD%04d%04d%02d%01d%02d" % (first, last, cluster, interval, scans)
        self._ok(cmd)
        self._cont = [cmd[:13], scans, first, last, cluster]

    def read_scan(self) -> LidarScan:
        """Next streamed scan (after :meth:`start_continuous`).

        A block with status ``0M`` ("unstable scanner condition") in place of a scan is
        skipped and counted in :attr:`unstable_scans`; the stream goes on (as in
        hokuyolx). The sources do not say whether the sensor counts such a slot against
        the requested number of scans, so after ``k`` skipped blocks the next scan's
        remaining-scan count may be up to ``k`` lower than expected.

        Returns
        -------
        LidarScan
            Ranges in m, angles in rad, the unwrapped device timestamp in ms.

        Raises
        ------
        ProtocolError
            A bad block, an unexpected echo or any status other than 99 and 0M.
        TransportTimeout
            No scan within :attr:`timeout` s (skipped 0M blocks included).
        """
        if self._cont is None:
            raise ProtocolError("read_scan() needs start_continuous() first")
        fixed, scans, first, last, cluster = self._cont
        remaining = max(scans - 1, 0) if scans else 0
        deadline = time.monotonic() + self.timeout
        skipped = 0
        while True:
            block = self.t.read_until(b"\n\n", max(deadline - time.monotonic(), 1e-3))
            reply = parse_reply(block)
            echo = reply.echo
            count = echo[len(fixed):]
            if not echo.startswith(fixed) or len(count) != 2 or not count.isdigit():
                raise ProtocolError(f"SCIP echo {echo[:40]!r} does not match the stream "
                                    f"{fixed + b'%02d' % remaining!r}")
            if reply.status == b"0M":
                skipped += 1
                self.unstable_scans += 1
                continue
            break
        got = int(count)
        if scans and not remaining - skipped <= got <= remaining or not scans and got != 0:
            raise ProtocolError(f"SCIP echo {echo!r} announces {got} remaining scans, expected "
                                f"{remaining}" + (f" (or down to {remaining - skipped} after {skipped} "
                                                  f"unstable-scanner blocks)" if skipped else ""))
        if reply.status != b"99":
            raise ProtocolError(f"streamed scan has status {reply.status.decode()}, expected 99: "
                                f"{status_meaning(echo, reply.status)}")
        if scans:
            self._cont[1] = got
            if got == 0:
                self._cont = None
        return self._make_scan(reply, first, last, cluster, 3)

    def describe(self) -> dict:
        """Stream description (``Recorder.add_stream`` keywords) of the records :meth:`read` returns."""
        first, last, cluster = (0, 1080, 1) if self._cont is None else self._cont[2:5]
        n = len(step_angles(first, last, cluster, self.params))
        return {"dtype": "uint32", "shape": (n,), "units": "mm",
                "description": f"{self.params.get('MODL', 'UTM-30LX')} ranges (values below DMIN are "
                               "error codes)",
                "attrs": {"device": "UTM-30LX", "first_step": first, "last_step": last, "cluster": cluster,
                          "params": dict(self.params)}}

    def read(self, timeout: float | None = None):
        """Next streamed scan as a Record (stream ``self.stream``, uint32 mm, device time in s).

        Starts continuous scanning on first use; ``timeout`` overrides the request timeout.
        """
        from ..records import Record, now_ns
        if self._cont is None:
            self.start_continuous()
        if timeout is not None:
            self.timeout = float(timeout)
        first, last, cluster = self._cont[2:5]
        scan = self.read_scan()
        self._rseq = getattr(self, "_rseq", -1) + 1
        return Record(self.stream, self._rseq, now_ns(), scan.timestamp_ms / 1000.0, scan.raw,
                      {"first_step": first, "last_step": last, "cluster": cluster})

    def close(self) -> None:
        self.t.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
