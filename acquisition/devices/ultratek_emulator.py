"""Ultratek CompactPulser emulator: the device side of :mod:`acquisition.devices.ultratek`.

:class:`CompactPulserEmulator` parses what it receives with the strict parsers of the codec,
applies valid commands to its state, answers the queries the device is known to answer
(``G? V? H? L?`` -> ``X=<n>\\r``; ``h<n>? l<n>?`` -> the filter cut-off) and counts the
frames it rejects (no answer: what the real device does with a bad frame is not known).
The power-on state is an assumption (no manual): every setting at 0, or at its lowest
allowed value where 0 is not allowed (V 40 V); P0, so it is not pulsing.
"""

from __future__ import annotations

import threading

from ..errors import ProtocolError, TransportError, TransportTimeout
from ..transport import Transport
from .ultratek import (COMMANDS, QUERYABLE, format_answer, format_filter_answer, parse_command,
                       parse_filter_query, parse_query)

__all__ = ["CompactPulserEmulator"]


class CompactPulserEmulator:
    """Receives command and query bytes, applies valid commands, answers queries, counts bad frames.

    Parameters
    ----------
    padding : int
        0xFF bytes put before the CR of every answer (the real device sometimes pads its
        answers; the driver must strip them).

    Example
    -------
    >>> emu = CompactPulserEmulator()
    >>> emu.feed(b"V300\\rP500\\rX1\\rV?\\r"), emu.state["V"], emu.pulsing, emu.rejected
    (b'V=300\\r', 300, True, 1)
    """

    def __init__(self, *, padding: int = 0):
        self.state = {k: max(lo, 0) for k, (_, _, lo, _) in COMMANDS.items()}
        self.padding = int(padding)
        self.rejected = 0
        self.accepted = 0
        self.queries = 0
        self._buf = bytearray()

    @property
    def pulsing(self) -> bool:
        return self.state["P"] != 0

    def _frame(self, frame: bytes) -> bytes:
        if frame[-2:-1] == b"?":
            if frame[:1] in (b"h", b"l"):
                try:
                    kind, index = parse_filter_query(frame)
                except ProtocolError:
                    self.rejected += 1
                    return b""
                self.queries += 1
                return format_filter_answer(kind, index, self.padding)
            try:
                letter = parse_query(frame)
            except ProtocolError:
                self.rejected += 1
                return b""
            if letter not in QUERYABLE:
                self.rejected += 1
                return b""
            self.queries += 1
            return format_answer(letter, self.state[letter], self.padding)
        try:
            letter, value = parse_command(frame)
        except ProtocolError:
            self.rejected += 1
            return b""
        self.state[letter] = value
        self.accepted += 1
        return b""

    def feed(self, data: bytes) -> bytes:
        """Consume bytes; return the answers to the queries among them."""
        self._buf += data
        out = []
        while True:
            k = self._buf.find(b"\r")
            if k < 0:
                if len(self._buf) > 64:      # garbage without CR: drop it
                    self._buf.clear()
                    self.rejected += 1
                return b"".join(out)
            frame = bytes(self._buf[:k + 1])
            del self._buf[:k + 1]
            out.append(self._frame(frame))

    def serve(self, transport: Transport, stop: threading.Event, poll: float = 0.005) -> None:
        """Serve ``transport`` (apply commands, write answers) until ``stop`` is set or the link goes."""
        while not stop.is_set():
            try:
                answer = self.feed(transport.read(256, poll))
                if answer:
                    transport.write(answer)
            except TransportTimeout:
                continue
            except TransportError:
                return
