"""Ultratek CompactPulser emulator: the device side of :mod:`acquisition.devices.ultratek`.

:class:`CompactPulserEmulator` parses what it receives with the strict frame parser of
the codec (:func:`~acquisition.devices.ultratek.parse_command`), applies valid frames to
its state and counts the bad ones.
"""

from __future__ import annotations

import threading

from ..errors import ProtocolError, TransportError, TransportTimeout
from ..transport import Transport
from .ultratek import COMMANDS, parse_command

__all__ = ["CompactPulserEmulator"]


class CompactPulserEmulator:
    """Receives command bytes, applies valid frames to its state, counts bad ones.

    Example
    -------
    >>> emu = CompactPulserEmulator()
    >>> emu.feed(b"V300\\rP500\\rX1\\r"); emu.state["V"], emu.pulsing, emu.rejected
    (300, True, 1)
    """

    def __init__(self):
        self.state = {k: 0 for k in COMMANDS}
        self.rejected = 0
        self.accepted = 0
        self._buf = bytearray()

    @property
    def pulsing(self) -> bool:
        return self.state["P"] != 0

    def feed(self, data: bytes) -> None:
        self._buf += data
        while True:
            k = self._buf.find(b"\r")
            if k < 0:
                if len(self._buf) > 64:      # garbage without CR: drop it
                    self._buf.clear()
                    self.rejected += 1
                return
            frame = bytes(self._buf[:k + 1])
            del self._buf[:k + 1]
            try:
                letter, value = parse_command(frame)
            except ProtocolError:
                self.rejected += 1
                continue
            self.state[letter] = value
            self.accepted += 1

    def serve(self, transport: Transport, stop: threading.Event, poll: float = 0.005) -> None:
        while not stop.is_set():
            try:
                self.feed(transport.read(256, poll))
            except TransportTimeout:
                continue
            except TransportError:
                return
