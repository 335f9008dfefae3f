"""CANopen back end of the EPOS2 driver (the ``canopen`` package on python-can), host side.

:class:`CanopenLink` (a :class:`robots.epos2.link.Link`) moves the same object dictionary
subset as the serial back end through SDO, so :class:`robots.epos2.driver.Epos2` runs
unchanged on either. A TPDO stream (statusword, position actual, velocity actual) is
received by :class:`PdoStream`. The device side,
:class:`robots.epos2.canopen_link_emulator.CanopenEmulatorNode`, serves an
:class:`~robots.epos2.driver_emulator.Epos2Emulator` as a CANopen slave
(``canopen.LocalNode``) on any python-can bus, e.g. the ``virtual`` one
(:func:`virtual_network`).

Needs ``canopen`` (which brings ``python-can``); import errors are reported as
:class:`ultrasound.errors.BackendError`.
"""

from __future__ import annotations

import threading

from acquisition.errors import TransportTimeout
from ultrasound.validate import positive
from ultrasound.errors import BackendError, ParameterError

from ..errors import SdoAbort
from . import objects as od
from .link import abort_message

__all__ = ["build_object_dictionary", "CanopenLink", "PdoStream", "virtual_network", "TPDO1_MAP",
           "canopen_module"]

#: The streamed objects of TPDO1 (same mapping configured on both ends).
TPDO1_MAP = (od.STATUSWORD_IDX, od.POSITION_ACTUAL, od.VELOCITY_ACTUAL)


def canopen_module():
    """The ``canopen`` package, or :class:`~ultrasound.errors.BackendError` naming how to install it."""
    try:
        import canopen
    except ImportError as exc:   # pragma: no cover - depends on the environment
        raise BackendError(f"the CANopen back end needs the 'canopen' package (pip install canopen): {exc}") from None
    return canopen


def build_object_dictionary():
    """A ``canopen.ObjectDictionary`` holding the EPOS2 subset of :mod:`robots.epos2.objects`."""
    canopen = canopen_module()
    from canopen import objectdictionary as cod

    types = {"i8": cod.INTEGER8, "u8": cod.UNSIGNED8, "i16": cod.INTEGER16, "u16": cod.UNSIGNED16,
             "i32": cod.INTEGER32, "u32": cod.UNSIGNED32}
    d = canopen.ObjectDictionary()
    by_index: dict[int, list[od.ObjectDef]] = {}
    for (index, sub), o in od.OBJECTS.items():
        by_index.setdefault(index, []).append(o)
    for index, defs in sorted(by_index.items()):
        def var(o):
            v = cod.ODVariable(o.name, o.index, o.sub)
            v.data_type = types[o.dtype]
            v.access_type = o.access
            v.default = o.default
            return v
        if len(defs) == 1 and defs[0].sub == 0:
            d.add_object(var(defs[0]))
        else:
            rec = cod.ODRecord(f"record 0x{index:04X}", index)
            for o in defs:
                rec.add_member(var(o))
            d.add_object(rec)
    return d


def virtual_network(channel: str):
    """A connected ``canopen.Network`` on python-can's in-process ``virtual`` bus ``channel``."""
    canopen = canopen_module()
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.02       # bus poll period: a quick disconnect() in tests
    net.connect(interface="virtual", channel=channel, receive_own_messages=False)
    return net


class CanopenLink:
    """Object access by SDO (expedited) on a ``canopen.Network``.

    Parameters
    ----------
    network : canopen.Network
    timeout : float
        SDO response timeout, s.

    Example
    -------
    >>> from robots.clock import SimClock
    >>> from robots.epos2.canopen_link_emulator import CanopenEmulatorNode
    >>> from robots.epos2.driver_emulator import Epos2Emulator
    >>> dev, host = virtual_network("doc"), virtual_network("doc")
    >>> srv = CanopenEmulatorNode(dev, Epos2Emulator(SimClock(), node_id=5))
    >>> link = CanopenLink(host)
    >>> hex(int.from_bytes(link.read_raw(5, 0x1000, 0), "little"))
    '0x20192'
    >>> link.close(); dev.disconnect()
    """

    def __init__(self, network, timeout: float = 0.5):
        self.canopen = canopen_module()
        self.network = network
        self.timeout = positive("timeout", timeout, "s")
        self._nodes = {}
        self._od = build_object_dictionary()

    def _node(self, node_id: int):
        if not 1 <= int(node_id) <= 127:
            raise ParameterError(f"CANopen node_id = {node_id!r} must be in [1, 127] (0 is USB-only)")
        n = self._nodes.get(node_id)
        if n is None:
            n = self.canopen.RemoteNode(int(node_id), self._od)
            n.sdo.RESPONSE_TIMEOUT = self.timeout
            n.sdo.MAX_RETRIES = 1      # one try; canopen 2.4 loops forever with 0
            self.network.add_node(n)
            self._nodes[node_id] = n
        return n

    def read_raw(self, node_id: int, index: int, sub: int) -> bytes:
        from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError
        try:
            return bytes(self._node(node_id).sdo.upload(index, sub)).ljust(4, b"\0")
        except SdoAbortedError as exc:
            raise SdoAbort(f"node {node_id}: SDO read 0x{index:04X}:{sub} aborted: {abort_message(exc.code)}",
                           exc.code) from None
        except SdoCommunicationError as exc:
            raise TransportTimeout(f"node {node_id}: SDO read 0x{index:04X}:{sub} failed: {exc}") from None

    def write_raw(self, node_id: int, index: int, sub: int, data: bytes) -> None:
        from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError
        try:
            self._node(node_id).sdo.download(index, sub, bytes(data))
        except SdoAbortedError as exc:
            raise SdoAbort(f"node {node_id}: SDO write 0x{index:04X}:{sub} aborted: {abort_message(exc.code)}",
                           exc.code) from None
        except SdoCommunicationError as exc:
            raise TransportTimeout(f"node {node_id}: SDO write 0x{index:04X}:{sub} failed: {exc}") from None

    def close(self) -> None:
        self.network.disconnect()


class PdoStream:
    """Collect TPDO1 frames of one node: ``samples`` = list of (host time s, statusword, qc, rpm)."""

    def __init__(self, network, node_id: int, clock=None):
        import struct
        import time
        self._fmt = "<" + "".join({"u16": "H", "i32": "i", "u8": "B", "i16": "h", "u32": "I", "i8": "b"}[
            od.OBJECTS[k].dtype] for k in TPDO1_MAP)
        self._struct = struct
        self.samples: list[tuple[float, int, int, int]] = []
        self._now = clock.now if clock is not None else time.monotonic
        self._lock = threading.Lock()
        network.subscribe(0x180 + int(node_id), self._on_frame)

    def _on_frame(self, can_id, data, timestamp):
        try:
            sw, pos, vel = self._struct.unpack(self._fmt, bytes(data))
        except self._struct.error:
            return
        with self._lock:
            self.samples.append((self._now(), sw, pos, vel))
