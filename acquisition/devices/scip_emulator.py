"""Hokuyo UTM-30LX emulator speaking SCIP 2.0: the device side of :mod:`acquisition.devices.scip`.

:class:`ScipEmulator` answers requests with the replies the codec in
:mod:`acquisition.devices.scip` builds (:func:`~acquisition.devices.scip.format_reply`),
for a circular tank wall seen from a fixed position, and streams MD/MS scans on its clock.

Status codes are the specification's (C-42-03320B): GD/GS/MD/MS answer 01 / 02 / 03 for a
non-numeric starting step / end step / cluster count, 06 / 07 for a non-numeric scan
interval / number of scans (MD/MS), 04 when the end step is beyond AMAX, 05 when it is
smaller than the starting step, 10 for GD/GS with the laser off; BM answers 02 when the
laser is already on and 01 when :attr:`ScipEmulator.laser_fault` is set; TM answers 02 /
03 for a repeated TM0 / TM2, 04 for TM1 outside adjust mode and 01 for any other control
code; an unknown command gets 0E (what a real URG-04LX-UG01 answers to ``SCIP2.0``), a tag
longer than 16 letters 0G and one with non-printable bytes 0H. Two choices are not in the
sources: parameters longer than the command's get 0D (hokuyolx names 0D "CommandLong"),
and an injected unstable-scanner block (:meth:`ScipEmulator.inject_unstable`) is an echo,
``0M`` and the empty line, not counted against the number of scans.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from ..errors import TransportError, TransportTimeout
from ..transport import Transport
from .scip import TIMESTAMP_WRAP_MS, UTM30LX_PARAMS, cluster_steps, encode_values, format_reply

__all__ = ["ScipEmulator"]


class ScipEmulator:
    """A UTM-30LX speaking SCIP 2.0; bytes in through :meth:`feed`, replies out.

    The scene is a circular tank wall (``tank_radius`` m) seen from ``position``
    (x, y in m, heading 0 along +x); ranges are the exact ray-circle distances in mm.
    Continuous scans (MD/MS) are produced by :meth:`tick` every 25 ms x (interval + 1).

    Example
    -------
    >>> emu = ScipEmulator()
    >>> emu.feed(b"QT\\n")
    b'QT\\n00P\\n\\n'
    """

    def __init__(self, *, tank_radius: float = 1.5, position=(0.3, -0.2), start_ms: int = 0,
                 clock=time.monotonic):
        self.params = dict(UTM30LX_PARAMS)
        self.tank_radius = float(tank_radius)
        self.position = (float(position[0]), float(position[1]))
        self.laser = False
        self.clock = clock
        self._t0 = clock() - start_ms / 1000.0
        self._buf = bytearray()
        self._stream = None          # (cmd, start, end, cluster, interval, remaining, tag, n_chars, next_t)
        self.time_adjust = False
        #: when True, BM answers 01 ("unable to control due to laser malfunction")
        self.laser_fault = False
        self._unstable = 0

    def now_ms(self) -> int:
        return int((self.clock() - self._t0) * 1000) % TIMESTAMP_WRAP_MS

    def ranges_mm(self, first: int, last: int, cluster: int = 1) -> np.ndarray:
        """Ranges (mm, clipped to DMIN..DMAX) of the values of a request.

        Each step's range is the exact ray-circle distance; a cluster reports the minimum
        of its steps' ranges, as the sensor does (spec: "step having minimum measurement
        value ... in the cluster will be the output data").
        """
        steps = np.arange(first, last + 1, dtype=np.float64)
        ang = 2 * np.pi * (steps - self.params["AFRT"]) / self.params["ARES"]
        px, py = self.position
        dx, dy = np.cos(ang), np.sin(ang)
        b = px * dx + py * dy
        c = px * px + py * py - self.tank_radius ** 2
        t = -b + np.sqrt(b * b - c)          # inside the circle: one positive root
        per_step = np.clip(np.rint(t * 1000), self.params["DMIN"], self.params["DMAX"]).astype(np.int64)
        starts = cluster_steps(first, last, cluster) - first
        return np.minimum.reduceat(per_step, starts)

    def inject_unstable(self, n: int = 1) -> None:
        """Make the next ``n`` streamed scan slots unstable-scanner blocks (status 0M)."""
        self._unstable += int(n)

    def _scan_block(self, echo: bytes, status: bytes, first, last, cluster, n_chars,
                    t_ms: int | None = None) -> bytes:
        r = self.ranges_mm(first, last, cluster)
        if n_chars == 2:
            r = np.minimum(r, 4095)
        ts = self.now_ms() if t_ms is None else t_ms % TIMESTAMP_WRAP_MS
        return format_reply(echo, status, encode_values(r, n_chars), timestamp=ts)

    def set_clock_ms(self, ms: int) -> None:
        """Set the device clock (ms since power-on) to ``ms`` now (e.g. just before a wrap)."""
        self._t0 = self.clock() - ms / 1000.0

    def feed(self, data: bytes) -> bytes:
        """Consume request bytes; return the reply bytes they produce."""
        self._buf += data
        out = []
        while True:
            k = min((i for i in (self._buf.find(b"\n"), self._buf.find(b"\r")) if i >= 0), default=-1)
            if k < 0:
                if len(self._buf) > 256:
                    self._buf.clear()
                break
            line = bytes(self._buf[:k])
            del self._buf[:k + 1]
            if line:
                out.append(self._handle(line))
        return b"".join(out)

    def _handle(self, line: bytes) -> bytes:
        cmd, _, tag = line.partition(b";")
        if len(tag) > 16:
            return format_reply(line, b"0G")
        if any(c < 0x20 or c > 0x7E for c in tag):
            return format_reply(line, b"0H")
        name, args = cmd[:2], cmd[2:]
        if name == b"QT" and not args:
            self._stream = None
            self.laser = False
            return format_reply(line, b"00")
        if name == b"RS" and not args:
            self._stream = None
            self.laser = False
            self.time_adjust = False
            return format_reply(line, b"00")
        if name == b"BM" and not args:
            if self.laser_fault:
                return format_reply(line, b"01")
            if self.laser:
                return format_reply(line, b"02")
            self.laser = True
            return format_reply(line, b"00")
        if name == b"PP" and not args:
            return format_reply(line, b"00", text_lines=[f"{k}:{v}".encode() for k, v in self.params.items()])
        if name == b"TM" and len(args) == 1:
            if args == b"0":
                if self.time_adjust:
                    return format_reply(line, b"02")
                self.time_adjust = True
                return format_reply(line, b"00")
            if args == b"1":
                if not self.time_adjust:
                    return format_reply(line, b"04")
                return format_reply(line, b"00", timestamp=self.now_ms())
            if args == b"2":
                if not self.time_adjust:
                    return format_reply(line, b"03")
                self.time_adjust = False
                return format_reply(line, b"00")
            return format_reply(line, b"01")
        if name in (b"GD", b"GS", b"MD", b"MS"):
            cont = name in (b"MD", b"MS")
            n_chars = 3 if name in (b"GD", b"MD") else 2
            fields = ((0, 4, b"01"), (4, 8, b"02"), (8, 10, b"03"))
            if cont:
                fields += ((10, 11, b"06"), (11, 13, b"07"))
            for i, j, code in fields:                 # a missing field is not a number either
                if len(args[i:j]) != j - i or not args[i:j].isdigit():
                    return format_reply(line, code)
            if len(args) > fields[-1][1]:
                return format_reply(line, b"0D")
            first, last, cluster = int(args[0:4]), int(args[4:8]), int(args[8:10])
            if last > self.params["AMAX"]:
                return format_reply(line, b"04")
            if last < first:
                return format_reply(line, b"05")
            cluster = max(cluster, 1)                 # cluster count 00 counts as 1
            if not cont:
                if not self.laser:
                    return format_reply(line, b"10")
                return self._scan_block(line, b"00", first, last, cluster, n_chars)
            interval, scans = int(args[10:11]), int(args[11:13])
            self.laser = True
            self._stream = [name, args[:11], first, last, cluster, interval, scans, tag, n_chars,
                            self.clock()]
            return format_reply(line, b"00")
        return format_reply(line, b"0E")

    def tick(self) -> bytes:
        """Continuous-scan output due now (empty if none)."""
        s = self._stream
        if s is None:
            return b""
        name, fixed, first, last, cluster, interval, scans, tag, n_chars, next_t = s
        if self.clock() < next_t:
            return b""
        out = []
        period = 0.025 * (interval + 1)
        while self.clock() >= s[9] and self._stream is not None:
            remaining = max(s[6] - 1, 0) if s[6] else 0
            echo = name + fixed + b"%02d" % remaining + ((b";" + tag) if tag else b"")
            if self._unstable:                # an unstable-scanner slot: no data, not counted
                self._unstable -= 1
                out.append(format_reply(echo, b"0M"))
                s[9] += period
                continue
            # stamped with the scan's scheduled time, so a backlog keeps its 25 ms spacing
            out.append(self._scan_block(echo, b"99", first, last, cluster, n_chars,
                                        int(round((s[9] - self._t0) * 1000))))
            s[9] += period
            if s[6]:
                s[6] -= 1
                if s[6] == 0:
                    self._stream = None
        return b"".join(out)

    def serve(self, transport: Transport, stop: threading.Event, poll: float = 0.005) -> None:
        """Serve requests on ``transport`` until ``stop`` is set or the link goes away."""
        while not stop.is_set():
            try:
                try:
                    data = transport.read(4096, poll)
                except TransportTimeout:
                    data = b""
                reply = self.feed(data) if data else b""
                reply += self.tick()
                if reply:
                    transport.write(reply)
            except TransportError:
                return
