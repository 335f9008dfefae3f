"""The device side of MAXON SERIAL V2: emulated EPOS2 nodes served on a byte transport.

:class:`SerialGateway` decodes requests with the codec of :mod:`robots.epos2.serial_v2`
(the host side, where :class:`~robots.epos2.serial_v2.SerialV2Link` lives) and answers
them from :class:`~robots.epos2.driver_emulator.Epos2Emulator` nodes.

The gateway speaks one command set, that of the controller it stands for
(:data:`~robots.epos2.serial_v2.EPOS2` by default, or
:data:`~robots.epos2.serial_v2.EPOS4`). A request whose OpCode is not that set's
ReadObject or WriteObject (the other set's, a segmented or NMT command, anything else) is
answered with the error code alone, maxon's "command illegal" 0x0F00FFBF (listed in the
EPOS Communication Guide §6.4). That a real controller answers an unknown OpCode this way,
rather than staying silent, is not in the material checked here; the answer keeps a host
from waiting for its timeout, and :class:`~robots.epos2.serial_v2.SerialV2Link` reports it
as an :class:`~robots.errors.SdoAbort` naming its command set.
"""

from __future__ import annotations

import threading

from acquisition.errors import ProtocolError, TransportError, TransportTimeout
from ultrasound.errors import ParameterError

from . import objects as od
from . import serial_v2 as sv2
from .driver_emulator import SdoAbortCode
from .objects import ABORT

__all__ = ["SerialGateway"]


class SerialGateway:
    """Serves emulated nodes over MAXON SERIAL V2 on a transport (the device end).

    Node-ID 0 addresses the USB-connected unit (``usb_node``); other IDs are forwarded
    to the node with that CAN ID, as a real EPOS2 gateway does. Runs in a daemon thread
    (:meth:`start` / :meth:`stop`), or call :meth:`handle` on raw request bytes.

    Parameters
    ----------
    transport : acquisition.transport.Transport
        The device end of the link.
    nodes : sequence of Epos2Emulator
    usb_node : int
        CAN ID of the node the USB cable is plugged into.
    command_set : {"epos2", "epos4"} or CommandSet
        The command set of the emulated controller (see the module notes).

    Example
    -------
    >>> from robots.clock import SimClock
    >>> from robots.epos2.driver_emulator import Epos2Emulator
    >>> gw = SerialGateway(None, [Epos2Emulator(SimClock())])
    >>> gw.handle(bytes.fromhex("90 02 10 02 41 60 00 00 55 fc")).hex(" ")    # EPOS2 statusword read
    '90 02 00 04 00 00 00 00 40 01 00 00 2c c6'
    >>> gw.handle(sv2.read_object_request(0, 0x6041, 0, "epos4")).hex(" ")    # EPOS4 OpCode 0x60
    '90 02 00 02 bf ff 00 0f 13 02'
    """

    def __init__(self, transport, nodes, usb_node: int | None = None, command_set="epos2"):
        self.command_set = sv2.command_set(command_set)
        self.transport = transport
        self.nodes = {n.node_id: n for n in nodes}
        if not self.nodes:
            raise ParameterError("SerialGateway needs at least one node")
        self.usb_node = int(usb_node) if usb_node is not None else min(self.nodes)
        if self.usb_node not in self.nodes:
            raise ParameterError(f"usb_node = {usb_node} is not among the nodes {sorted(self.nodes)}")
        self.decoder = sv2.FrameDecoder()
        self.requests = 0
        #: requests answered "command illegal" (OpCode not of this gateway's command set)
        self.illegal = 0
        self._thread = None
        self._stop = threading.Event()

    def handle_frame(self, frame: sv2.Frame) -> bytes:
        """The wire reply to one decoded request frame."""
        self.requests += 1
        cs = self.command_set
        if frame.opcode == cs.read_object and len(frame.data) == 4:
            node, index, sub = sv2.parse_read_object_request(frame, cs)
            emu = self._node(node)
            if emu is None:   # a forwarded SDO nobody answers
                return sv2.read_object_response(ABORT["sdo_timeout"], b"")
            try:
                v = emu.read(index, sub)
            except SdoAbortCode as exc:
                return sv2.read_object_response(exc.code, b"")
            d = od.OBJECTS[(index, sub)]
            return sv2.read_object_response(0, od.encode_value(d, v))
        if frame.opcode == cs.write_object and len(frame.data) == 8:
            node, index, sub, raw = sv2.parse_write_object_request(frame, cs)
            emu = self._node(node)
            if emu is None:
                return sv2.write_object_response(ABORT["sdo_timeout"])
            d = od.OBJECTS.get((index, sub))
            try:
                if d is None:
                    emu.write(index, sub, 0)     # raises the right abort code
                emu.write(index, sub, od.decode_value(d, raw))
            except SdoAbortCode as exc:
                return sv2.write_object_response(exc.code)
            return sv2.write_object_response(0)
        # not a command of this set (see the module notes)
        self.illegal += 1
        return sv2.write_object_response(sv2.ILLEGAL_COMMAND)

    def _node(self, node_id):
        return self.nodes.get(self.usb_node if node_id == 0 else node_id)

    def handle(self, chunk: bytes) -> bytes:
        """Feed raw bytes; return the concatenated replies to the frames they complete."""
        return b"".join(self.handle_frame(f) for f in self.decoder.feed(chunk))

    def _serve(self):
        while not self._stop.is_set():
            try:
                chunk = self.transport.read(4096, 0.05)
            except TransportTimeout:
                continue
            except (TransportError, ProtocolError, OSError):
                return
            reply = self.handle(chunk)
            if reply:
                try:
                    self.transport.write(reply)
                except (TransportError, OSError):
                    return

    def start(self) -> "SerialGateway":
        self._thread = threading.Thread(target=self._serve, name="epos2-gateway", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
