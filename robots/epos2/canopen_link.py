"""CANopen back end of the EPOS2 driver (the ``canopen`` package on python-can), host side.

:class:`CanopenLink` (a :class:`robots.epos2.link.Link`) moves the same object dictionary
subset as the serial back end through SDO, so :class:`robots.epos2.driver.Epos2` runs
unchanged on either. Transmit PDOs are received by :class:`PdoStream`. The device side,
:class:`robots.epos2.canopen_link_emulator.CanopenEmulatorNode`, serves an
:class:`~robots.epos2.driver_emulator.Epos2Emulator` as a CANopen slave
(``canopen.LocalNode``) on any python-can bus, e.g. the ``virtual`` one
(:func:`virtual_network`).

PDO mapping. A CAN PDO carries at most 8 data bytes (64 bits), so statusword (16 bits),
position actual (32) and velocity actual (32) cannot share one: a real EPOS2 refuses such a
mapping (abort 0x06040042, "the number and length of the objects to be mapped would exceed
PDO length") and python-can refuses the 10-byte frame (``check=True``: "DLC was 10 but it
should be <= 8"). The streams are therefore

- :data:`TPDO1`, COB-ID 0x180 + node: statusword + position actual (48 bits), mapping
  entries 0x60410010, 0x60640020;
- :data:`TPDO2`, COB-ID 0x280 + node: velocity actual (32 bits), entry 0x606C0020.

Both ends use this fixed mapping; it is not configured by SDO. A real drive must be given it
(0x1A00 / 0x1A01 and 0x1800 / 0x1801, by SDO or the maker's tool): the EPOS Firmware
Specification's default TPDO1 maps the statusword alone (0x60410010). Every
:class:`PdoMapping` is checked to fit 64 bits.

Needs ``canopen`` (which brings ``python-can``); import errors are reported as
:class:`ultrasound.errors.BackendError`.
"""

from __future__ import annotations

import struct
import threading
import time
from dataclasses import dataclass

from acquisition.errors import ProtocolError, TransportTimeout
from ultrasound.validate import positive
from ultrasound.errors import BackendError, ParameterError

from ..errors import SdoAbort
from . import objects as od
from .link import abort_message

__all__ = ["build_object_dictionary", "CanopenLink", "PdoStream", "virtual_network", "PdoMapping",
           "TPDO1", "TPDO2", "TPDO_MAPS", "PDO_MAX_BITS", "canopen_module"]

#: Most data a CAN (classic) PDO carries: 8 bytes.
PDO_MAX_BITS = 64
#: CiA 301 predefined connection set: COB-ID base of TPDO1..4 (COB-ID = base + node-ID).
_TPDO_COB_BASES = (0x180, 0x280, 0x380, 0x480)
_STRUCT = {"i8": "b", "u8": "B", "i16": "h", "u16": "H", "i32": "i", "u32": "I"}


@dataclass(frozen=True)
class PdoMapping:
    """The fixed mapping of one transmit PDO.

    Parameters
    ----------
    name : str
        e.g. ``"TPDO1"``.
    cob_base : int
        COB-ID base of the CiA 301 predefined connection set: 0x180, 0x280, 0x380 or 0x480
        (TPDO1..4); the COB-ID is ``cob_base + node_id``.
    objects : tuple of (index, sub)
        The mapped objects, in frame order; all in :data:`robots.epos2.objects.OBJECTS`, at
        most :data:`PDO_MAX_BITS` (64) bits together.

    Example
    -------
    >>> TPDO1.bits, [hex(e) for e in TPDO1.entries], hex(TPDO1.cob_id(1))
    (48, ['0x60410010', '0x60640020'], '0x181')
    >>> TPDO1.decode(TPDO1.encode((0x0537, -5)))
    (1335, -5)
    """

    name: str
    cob_base: int
    objects: tuple

    def __post_init__(self):
        if self.cob_base not in _TPDO_COB_BASES:
            raise ParameterError(f"{self.name}: cob_base = 0x{int(self.cob_base):X} must be one of "
                                 f"{[hex(b) for b in _TPDO_COB_BASES]} (TPDO1..4)")
        keys = tuple((int(i), int(s)) for i, s in self.objects)
        if not keys:
            raise ParameterError(f"{self.name}: a PDO maps at least one object")
        missing = [f"0x{i:04X}:{s}" for i, s in keys if (i, s) not in od.OBJECTS]
        if missing:
            raise ParameterError(f"{self.name}: objects {missing} are not in the EPOS2 dictionary subset")
        object.__setattr__(self, "objects", keys)
        bits = self.bits
        if bits > PDO_MAX_BITS:
            parts = " + ".join(f"0x{i:04X}:{s} ({8 * od.OBJECTS[(i, s)].size})" for i, s in keys)
            raise ParameterError(f"{self.name} maps {parts} = {bits} bits; a CAN PDO carries at most "
                                 f"{PDO_MAX_BITS} bits (8 bytes)")

    @property
    def bits(self) -> int:
        """Mapped length, bits."""
        return 8 * self.size

    @property
    def size(self) -> int:
        """Mapped length, bytes (the frame's DLC)."""
        return sum(od.OBJECTS[k].size for k in self.objects)

    @property
    def entries(self) -> tuple[int, ...]:
        """The CiA 301 mapping entries (``index << 16 | sub << 8 | bits``) for 0x1A00.. on a real drive."""
        return tuple(i << 16 | s << 8 | 8 * od.OBJECTS[(i, s)].size for i, s in self.objects)

    @property
    def _format(self) -> str:
        return "<" + "".join(_STRUCT[od.OBJECTS[k].dtype] for k in self.objects)

    def cob_id(self, node_id: int) -> int:
        """COB-ID of this PDO for CAN node ``node_id`` (1..127)."""
        if not 1 <= int(node_id) <= 127:
            raise ParameterError(f"CANopen node_id = {node_id!r} must be in [1, 127]")
        return self.cob_base + int(node_id)

    def encode(self, values) -> bytes:
        """The frame data for ``values`` (one integer per mapped object, range-checked)."""
        values = tuple(values)
        if len(values) != len(self.objects):
            raise ParameterError(f"{self.name}: {len(values)} values for {len(self.objects)} mapped objects")
        return b"".join(od.encode_value(od.OBJECTS[k], v) for k, v in zip(self.objects, values))

    def decode(self, data: bytes) -> tuple[int, ...]:
        """The mapped values from a frame; :class:`ProtocolError` unless it has exactly :attr:`size` bytes."""
        data = bytes(data)
        if len(data) != self.size:
            raise ProtocolError(f"{self.name}: frame of {len(data)} bytes ({data.hex(' ')}), "
                                f"the mapping is {self.size} bytes")
        return struct.unpack(self._format, data)


#: Statusword + position actual (48 bits) on COB-ID 0x180 + node.
TPDO1 = PdoMapping("TPDO1", 0x180, (od.STATUSWORD_IDX, od.POSITION_ACTUAL))
#: Velocity actual (32 bits) on COB-ID 0x280 + node.
TPDO2 = PdoMapping("TPDO2", 0x280, (od.VELOCITY_ACTUAL,))
#: The transmit PDOs both ends use.
TPDO_MAPS = (TPDO1, TPDO2)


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
    """Collect the frames of one transmit PDO of one node.

    Parameters
    ----------
    network : canopen.Network
        Subscribed with ``network.subscribe(cob_id, callback)``.
    node_id : int
        CAN node ID, 1..127.
    pdo : PdoMapping
        :data:`TPDO1` (statusword, position qc) by default, or :data:`TPDO2` (velocity rpm).
    clock : object with ``now()``, optional
        Time stamp source (s); :func:`time.monotonic` by default.

    Attributes
    ----------
    samples : list of tuple
        ``(host time s, value, ...)``, one per parsed frame, values in mapping order and in
        the controller's units (statusword; position qc; velocity rpm).
    bad_frames : int
        Frames on the PDO's COB-ID that could not be parsed (length not that of the mapping);
        :attr:`last_bad` says why for the latest. They are counted, never silently dropped.
    """

    def __init__(self, network, node_id: int, pdo: PdoMapping = TPDO1, clock=None):
        if not isinstance(pdo, PdoMapping):
            raise ParameterError(f"pdo = {pdo!r} must be a PdoMapping (e.g. TPDO1, TPDO2)")
        self.pdo = pdo
        self.cob_id = pdo.cob_id(node_id)
        self.samples: list[tuple] = []
        self.bad_frames = 0
        self.last_bad = ""
        self._now = clock.now if clock is not None else time.monotonic
        self._lock = threading.Lock()
        self._network = network
        network.subscribe(self.cob_id, self._on_frame)

    def _on_frame(self, can_id, data, timestamp):
        try:
            values = self.pdo.decode(data)
        except ProtocolError as exc:
            with self._lock:
                self.bad_frames += 1
                self.last_bad = str(exc)
            return
        with self._lock:
            self.samples.append((self._now(), *values))

    def close(self) -> None:
        """Stop receiving (unsubscribe from the network)."""
        self._network.unsubscribe(self.cob_id, self._on_frame)
