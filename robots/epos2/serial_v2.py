"""MAXON SERIAL V2 (EPOS2 over USB / RS232), host side: framing, CRC, byte stuffing, the
command sets and the link.

Frame on the wire::

    DLE(0x90) STX(0x02) OpCode Len Data[2*Len] CRC(lo, hi)

``Len`` counts 16-bit data words; multi-byte values are little-endian. The CRC is
CRC-CCITT (polynomial 0x1021, initial value 0, no reflection) over the frame's 16-bit
words, each MSB first: word 0 = ``Len << 8 | OpCode``, then the data words, then one zero
word in the CRC place (the manual's "augmented" formulation). A frame is valid when the
same computation with the received CRC in that place gives 0. Every 0x90 byte after the
DLE STX header (CRC included) is doubled on the wire.

The framing is shared by the EPOS2 and the EPOS4; the commands inside the frames are not.
Two :class:`CommandSet` records hold them:

==========================  ====================  ====================
command                     :data:`EPOS2`         :data:`EPOS4`
==========================  ====================  ====================
ReadObject                  0x10                  0x60
WriteObject                 0x11                  0x68
InitiateSegmentedRead       0x12                  0x81
SegmentRead                 0x14                  0x62
InitiateSegmentedWrite      0x13                  0x69
SegmentWrite                0x15                  0x6A
SendNMTService              0x0E                  (not listed here)
address of an object        index, sub, node-ID   node-ID, index, sub
                            (``"<HBB"``)          (``"<BHB"``)
==========================  ====================  ====================

EPOS2 (the default everywhere): uos/epos2_motor_controller ``Epos2.cpp`` (a working EPOS2
USB driver: ``req_frame[0] = 0x0210``, ``req_frame[2] = (node_id << 8) | subindex``) and the
EPOS Communication Guide §6.3 ("ReadObject OpCode 0x10 ... WORD Index, (Low) BYTE SubIndex,
(High) BYTE NodeId"). The EPOS2 guide itself was not available; the EPOS(v1) guide and the
working driver agree. EPOS4: EPOS4 Communication Guide §2.2.9 (its worked example
``90 02 60 02 01 B0 30 00 2E 62``). Only ReadObject and WriteObject (expedited, at most
4 data bytes) are implemented: every object the driver uses fits, and the segmented and
NMT payloads are not in the material checked here, so their opcodes are named only.

The answer frame (OpCode 0x00: DWORD error code, then the data for a read) is the same in
both sets.

The codec is pure (bytes in, bytes out); :class:`SerialV2Link` (a
:class:`robots.epos2.link.Link`) does the request/answer exchange on a byte transport.
The device side is :class:`robots.epos2.serial_v2_emulator.SerialGateway`.
"""

from __future__ import annotations

import binascii
import struct
import threading
import time
from dataclasses import dataclass

from acquisition.errors import ProtocolError, TransportTimeout
from acquisition.transport import wire_bytes
from ultrasound.validate import positive
from ultrasound.errors import ParameterError

from ..errors import SdoAbort
from .link import abort_message

__all__ = ["SerialV2Link", "DLE", "STX", "OP_RESPONSE", "MAX_WORDS", "CommandSet", "EPOS2", "EPOS4",
           "COMMAND_SETS", "command_set", "ILLEGAL_COMMAND", "Frame", "crc_ccitt_words", "frame_crc",
           "encode_frame", "decode_frame",
           "FrameDecoder", "read_object_request", "write_object_request",
           "parse_read_object_request", "parse_write_object_request",
           "read_object_response", "write_object_response",
           "parse_read_object_response", "parse_write_object_response"]

DLE = 0x90
STX = 0x02
#: OpCode of every answer frame (both command sets).
OP_RESPONSE = 0x00
#: Largest data length, in 16-bit words, the protocol allows.
MAX_WORDS = 143
#: maxon error code "command illegal" (EPOS Communication Guide §6.4 lists 0x0F00FFBF).
ILLEGAL_COMMAND = 0x0F00FFBF


@dataclass(frozen=True)
class CommandSet:
    """The OpCodes and the object-address layout of one maxon command set.

    Attributes
    ----------
    name : str
        ``"epos2"`` or ``"epos4"``.
    read_object, write_object : int
        OpCodes of the expedited ReadObject / WriteObject requests.
    initiate_segmented_read, segment_read, initiate_segmented_write, segment_write : int
        OpCodes of the segmented transfers (named, not implemented).
    nmt_service : int or None
        OpCode of SendNMTService; None where the material checked here does not list one.
    address_format : str
        :mod:`struct` format of the 4-byte object address; ``"<HBB"`` is index, subindex,
        node-ID (EPOS2), ``"<BHB"`` node-ID, index, subindex (EPOS4).
    """

    name: str
    read_object: int
    write_object: int
    initiate_segmented_read: int
    segment_read: int
    initiate_segmented_write: int
    segment_write: int
    nmt_service: int | None
    address_format: str

    def __post_init__(self):
        if self.address_format not in ("<HBB", "<BHB"):
            raise ParameterError(f"address_format = {self.address_format!r} must be '<HBB' (index, subindex, "
                                 "node-ID) or '<BHB' (node-ID, index, subindex)")
        for name, op in self.opcodes.items():
            if not 0 <= int(op) <= 0xFF:
                raise ParameterError(f"{self.name} {name} = {op!r} must be an OpCode in [0, 255]")

    def pack_address(self, node_id: int, index: int, subindex: int) -> bytes:
        """The 4 address bytes of object ``index:subindex`` on node ``node_id`` (range-checked).

        Example
        -------
        >>> EPOS2.pack_address(1, 0x6064, 0).hex(" "), EPOS4.pack_address(1, 0x6064, 0).hex(" ")
        ('64 60 00 01', '01 64 60 00')
        """
        _check_address(node_id, index, subindex)
        if self.address_format == "<HBB":
            return struct.pack("<HBB", int(index), int(subindex), int(node_id))
        return struct.pack("<BHB", int(node_id), int(index), int(subindex))

    def unpack_address(self, data: bytes) -> tuple[int, int, int]:
        """``(node_id, index, subindex)`` from the first 4 bytes of ``data``."""
        if self.address_format == "<HBB":
            index, sub, node = struct.unpack("<HBB", bytes(data[:4]))
        else:
            node, index, sub = struct.unpack("<BHB", bytes(data[:4]))
        return node, index, sub

    @property
    def opcodes(self) -> dict[str, int]:
        """Command name -> OpCode, for the commands this set has."""
        names = ("read_object", "write_object", "initiate_segmented_read", "segment_read",
                 "initiate_segmented_write", "segment_write", "nmt_service")
        return {n: getattr(self, n) for n in names if getattr(self, n) is not None}


#: The EPOS (v1) / EPOS2 command set (uos/epos2_motor_controller Epos2.cpp; EPOS Communication Guide §6.3).
EPOS2 = CommandSet("epos2", read_object=0x10, write_object=0x11, initiate_segmented_read=0x12,
                   segment_read=0x14, initiate_segmented_write=0x13, segment_write=0x15,
                   nmt_service=0x0E, address_format="<HBB")
#: The EPOS4 command set (EPOS4 Communication Guide §2.2.9).
EPOS4 = CommandSet("epos4", read_object=0x60, write_object=0x68, initiate_segmented_read=0x81,
                   segment_read=0x62, initiate_segmented_write=0x69, segment_write=0x6A,
                   nmt_service=None, address_format="<BHB")
#: The command sets by name.
COMMAND_SETS = {"epos2": EPOS2, "epos4": EPOS4}


def command_set(which="epos2") -> CommandSet:
    """The :class:`CommandSet` named ``which`` (``"epos2"`` or ``"epos4"``), or ``which`` itself.

    Raises :class:`~ultrasound.errors.ParameterError` naming the allowed names otherwise.

    Example
    -------
    >>> command_set("epos4").read_object == 0x60, command_set(EPOS2) is EPOS2
    (True, True)
    """
    if isinstance(which, CommandSet):
        return which
    cs = COMMAND_SETS.get(which) if isinstance(which, str) else None
    if cs is None:
        raise ParameterError(f"command_set = {which!r} must be one of {sorted(COMMAND_SETS)}")
    return cs


@dataclass(frozen=True)
class Frame:
    """One decoded MAXON SERIAL V2 frame: ``opcode`` and the unstuffed ``data`` bytes."""

    opcode: int
    data: bytes

    @property
    def n_words(self) -> int:
        """Data length in 16-bit words."""
        return len(self.data) // 2


def crc_ccitt_words(words) -> int:
    """CRC-CCITT (0x1021, init 0) over 16-bit words, MSB first, exactly as the manual states it.

    This is the bit-by-bit reference: the caller includes the zero word (or the received
    CRC) at the end. :func:`frame_crc` computes the same value with a C table.

    Parameters
    ----------
    words : iterable of int
        16-bit words, 0..65535.

    Returns
    -------
    int
        The 16-bit CRC.

    Example
    -------
    >>> hex(crc_ccitt_words([0x0260, 0xB001, 0x0030, 0x0000]))
    '0x622e'
    """
    crc = 0
    for w in words:
        w = int(w)
        if not 0 <= w <= 0xFFFF:
            raise ParameterError(f"CRC word = {w!r} must be in [0, 65535]")
        shifter = 0x8000
        while shifter:
            carry = crc & 0x8000
            crc = (crc << 1) & 0xFFFF
            if w & shifter:
                crc |= 1
            if carry:
                crc ^= 0x1021
            shifter >>= 1
    return crc


def _crc_bytes(opcode: int, data: bytes) -> bytes:
    """The frame's words as the CRC sees them: (Len, OpCode), then each data word hi, lo."""
    out = bytearray((len(data) // 2, opcode))
    for i in range(0, len(data), 2):
        out.append(data[i + 1])
        out.append(data[i])
    return bytes(out)


def frame_crc(opcode: int, data: bytes) -> int:
    """CRC of a frame (opcode + data, zero word in the CRC place); same as :func:`crc_ccitt_words`.

    Example
    -------
    >>> hex(frame_crc(0x60, bytes([0x01, 0xB0, 0x30, 0x00])))
    '0x622e'
    """
    return binascii.crc_hqx(_crc_bytes(opcode, data), 0)


def _check_payload(opcode: int, data: bytes) -> bytes:
    if not 0 <= int(opcode) <= 0xFF:
        raise ParameterError(f"opcode = {opcode!r} must be in [0, 255]")
    data = bytes(data)
    if len(data) % 2:
        raise ParameterError(f"data length = {len(data)} bytes must be a whole number of 16-bit words")
    if len(data) // 2 > MAX_WORDS:
        raise ParameterError(f"data length = {len(data) // 2} words exceeds the maximum {MAX_WORDS}")
    return data


def encode_frame(opcode: int, data: bytes) -> bytes:
    """Encode one frame for the wire (header, payload, CRC, 0x90 stuffing).

    Parameters
    ----------
    opcode : int
        OpCode byte (e.g. ``EPOS2.read_object``, 0x10).
    data : bytes
        Payload, an even number of bytes (at most ``2 * MAX_WORDS``).

    Returns
    -------
    bytes
        The stuffed frame.

    Example
    -------
    >>> encode_frame(0x60, bytes([0x01, 0xB0, 0x30, 0x00])).hex(" ")
    '90 02 60 02 01 b0 30 00 2e 62'
    """
    data = _check_payload(opcode, data)
    crc = frame_crc(opcode, data)
    body = bytes((opcode, len(data) // 2)) + data + struct.pack("<H", crc)
    return bytes((DLE, STX)) + body.replace(b"\x90", b"\x90\x90")


def decode_frame(wire: bytes) -> Frame:
    """Decode exactly one stuffed frame; raises :class:`ProtocolError` on any defect.

    Strict: besides the CRC, the bytes must hold one complete frame and nothing else, so a
    corrupted length or a destroyed 0x90 pair (which shifts the frame end) is refused even
    when the shifted bytes happen to pass the 16-bit CRC.

    Example
    -------
    >>> f = decode_frame(bytes.fromhex("90 02 00 04 00 00 00 00 01 90 90 00 00 9a 5c"))
    >>> f.opcode, f.data.hex()
    (0, '0000000001900000')
    """
    dec = FrameDecoder()
    frames = dec.feed(bytes(wire))
    if dec.errors:
        raise ProtocolError(f"bad MAXON SERIAL V2 frame {bytes(wire)[:32].hex(' ')}: {dec.last_error}")
    if len(frames) != 1 or dec.pending or dec.discarded:
        raise ProtocolError(f"expected exactly one complete frame in {len(wire)} bytes, got "
                            f"{len(frames)} frame(s), {dec.pending} pending and {dec.discarded} stray byte(s)")
    return frames[0]


class FrameDecoder:
    """Incremental decoder for a byte stream; resynchronises on DLE STX after any error.

    ``feed(chunk)`` returns the frames completed by ``chunk``. Frames whose CRC, length or
    stuffing is wrong are dropped and counted in :attr:`errors` (message in
    :attr:`last_error`); a decoder never accepts a frame whose CRC check is not 0.

    Example
    -------
    >>> d = FrameDecoder()
    >>> wire = encode_frame(0x68, bytes(8))
    >>> d.feed(wire[:5]), len(d.feed(wire[5:]))
    ([], 1)
    """

    def __init__(self):
        self.errors = 0
        self.last_error = ""
        #: bytes dropped outside any frame (noise, or the tail of a frame whose length was corrupted)
        self.discarded = 0
        self._reset()

    def _reset(self):
        self._state = "idle"     # idle, dle, body
        self._body = bytearray()  # unstuffed bytes after STX
        self._esc = False

    @property
    def pending(self) -> int:
        """Bytes of an incomplete frame held so far."""
        return 0 if self._state == "idle" else len(self._body) + 1

    def _fail(self, why: str):
        self.errors += 1
        self.last_error = why
        self._reset()

    def feed(self, chunk: bytes) -> list[Frame]:
        """Decode the bytes of ``chunk`` (bytes, bytearray or memoryview); returns the frames
        completed by it. Damaged frames are counted in ``errors`` (``last_error`` says why) and
        skipped; a ``chunk`` that is not bytes is a :class:`ProtocolError`."""
        out: list[Frame] = []
        for b in wire_bytes(chunk, "SERIAL V2 chunk"):
            st = self._state
            if st == "idle":
                if b == DLE:
                    self._state = "dle"
                else:
                    self.discarded += 1
                continue
            if st == "dle":
                if b == STX:
                    self._state = "body"
                    self._body = bytearray()
                    self._esc = False
                else:
                    self.discarded += 1
                    if b != DLE:
                        self.discarded += 1
                        self._state = "idle"
                continue
            # body: unstuff
            if self._esc:
                self._esc = False
                if b == DLE:
                    self._body.append(DLE)
                elif b == STX:
                    # a lone DLE followed by STX: a new frame starts; the old one was cut short
                    self._fail("frame truncated by a new DLE STX")
                    self._state = "body"
                    continue
                else:
                    self._fail(f"lone 0x90 followed by 0x{b:02x} (stuffing error)")
                    continue
            elif b == DLE:
                self._esc = True
                continue
            else:
                self._body.append(b)
            body = self._body
            if len(body) >= 2:
                n_words = body[1]
                if n_words > MAX_WORDS:
                    self._fail(f"length {n_words} words exceeds the maximum {MAX_WORDS}")
                    continue
                total = 2 + 2 * n_words + 2
                if len(body) == total:
                    opcode, data = body[0], bytes(body[2:2 + 2 * n_words])
                    crc_rx = body[-2] | (body[-1] << 8)
                    full = _crc_bytes(opcode, data) + bytes((crc_rx >> 8, crc_rx & 0xFF))
                    if binascii.crc_hqx(full, 0) != 0:
                        self._fail(f"CRC mismatch: received 0x{crc_rx:04x}, "
                                   f"computed 0x{frame_crc(opcode, data):04x}")
                        continue
                    out.append(Frame(opcode, data))
                    self._reset()
        return out


# --- ReadObject / WriteObject payloads ---------------------------------------------------

def _cs(which) -> CommandSet:
    return command_set(which)


def _check_address(node_id: int, index: int, subindex: int):
    if not 0 <= int(node_id) <= 127:
        raise ParameterError(f"node_id = {node_id!r} must be in [0, 127] (0 = the USB-connected unit)")
    if not 0 <= int(index) <= 0xFFFF:
        raise ParameterError(f"index = {index!r} must be in [0x0000, 0xFFFF]")
    if not 0 <= int(subindex) <= 0xFF:
        raise ParameterError(f"subindex = {subindex!r} must be in [0, 255]")


def read_object_request(node_id: int, index: int, subindex: int, command_set="epos2") -> bytes:
    """Wire bytes of a ReadObject request.

    Parameters
    ----------
    node_id : int
        0 = the unit on the cable, 1..127 = a node behind it on CAN.
    index, subindex : int
        Object address, 0..0xFFFF and 0..255.
    command_set : {"epos2", "epos4"} or CommandSet
        EPOS2: OpCode 0x10, index, subindex, node-ID; EPOS4: 0x60, node-ID, index, subindex.

    Example
    -------
    >>> read_object_request(0, 0x6041, 0).hex(" ")
    '90 02 10 02 41 60 00 00 55 fc'
    >>> read_object_request(1, 0x30B0, 0, "epos4").hex(" ")
    '90 02 60 02 01 b0 30 00 2e 62'
    """
    cs = _cs(command_set)
    return encode_frame(cs.read_object, cs.pack_address(node_id, index, subindex))


def write_object_request(node_id: int, index: int, subindex: int, value: bytes, command_set="epos2") -> bytes:
    """Wire bytes of a WriteObject request; ``value`` is 1..4 bytes, zero-padded to 4.

    Example
    -------
    >>> write_object_request(0, 0x6040, 0, b"\\x0f\\x00").hex(" ")
    '90 02 11 04 40 60 00 00 0f 00 00 00 8d 69'
    """
    cs = _cs(command_set)
    address = cs.pack_address(node_id, index, subindex)
    value = bytes(value)
    if not 1 <= len(value) <= 4:
        raise ParameterError(f"WriteObject value length = {len(value)} bytes must be in [1, 4]")
    return encode_frame(cs.write_object, address + value.ljust(4, b"\0"))


def parse_read_object_request(frame: Frame, command_set="epos2") -> tuple[int, int, int]:
    """``(node_id, index, subindex)`` of a ReadObject frame of ``command_set``.

    Raises :class:`ProtocolError` if the frame is not one (wrong OpCode for the set, or not
    4 data bytes).
    """
    cs = _cs(command_set)
    if frame.opcode != cs.read_object or len(frame.data) != 4:
        raise ProtocolError(f"not an {cs.name} ReadObject request (opcode 0x{cs.read_object:02x}, 4 bytes): "
                            f"opcode 0x{frame.opcode:02x}, {len(frame.data)} bytes")
    return cs.unpack_address(frame.data)


def parse_write_object_request(frame: Frame, command_set="epos2") -> tuple[int, int, int, bytes]:
    """``(node_id, index, subindex, value4)`` of a WriteObject frame of ``command_set``."""
    cs = _cs(command_set)
    if frame.opcode != cs.write_object or len(frame.data) != 8:
        raise ProtocolError(f"not an {cs.name} WriteObject request (opcode 0x{cs.write_object:02x}, 8 bytes): "
                            f"opcode 0x{frame.opcode:02x}, {len(frame.data)} bytes")
    node, index, sub = cs.unpack_address(frame.data)
    return node, index, sub, frame.data[4:]


def read_object_response(error_code: int, value: bytes) -> bytes:
    """Wire bytes of a ReadObject answer (error code, 4 data bytes).

    Example
    -------
    >>> read_object_response(0, (0x9001).to_bytes(4, "little")).hex(" ")
    '90 02 00 04 00 00 00 00 01 90 90 00 00 9a 5c'
    """
    return encode_frame(OP_RESPONSE, struct.pack("<I", error_code) + bytes(value).ljust(4, b"\0")[:4])


def write_object_response(error_code: int) -> bytes:
    """Wire bytes of a WriteObject answer (error code only)."""
    return encode_frame(OP_RESPONSE, struct.pack("<I", error_code))


def parse_read_object_response(frame: Frame) -> tuple[int, bytes]:
    """``(error_code, value4)`` of a ReadObject answer (the same layout in both command sets).

    The answer is the error code and 4 data bytes. An answer carrying only a non-zero error
    code (what :class:`~robots.epos2.serial_v2_emulator.SerialGateway` sends to a command it
    does not know) is accepted too and gives ``value4 = b""``; anything else raises
    :class:`ProtocolError`.

    Example
    -------
    >>> f = decode_frame(bytes.fromhex("90 02 00 04 00 00 00 00 37 05 00 00 45 51"))
    >>> err, value = parse_read_object_response(f); err, hex(int.from_bytes(value, "little"))
    (0, '0x537')
    """
    if frame.opcode == OP_RESPONSE and len(frame.data) == 4:
        err = struct.unpack("<I", frame.data)[0]
        if err:
            return err, b""
    if frame.opcode != OP_RESPONSE or len(frame.data) != 8:
        raise ProtocolError(f"not a ReadObject answer: opcode 0x{frame.opcode:02x}, {len(frame.data)} bytes (8 expected)")
    return struct.unpack("<I", frame.data[:4])[0], frame.data[4:]


def parse_write_object_response(frame: Frame) -> int:
    """``error_code`` of a WriteObject answer."""
    if frame.opcode != OP_RESPONSE or len(frame.data) != 4:
        raise ProtocolError(f"not a WriteObject answer: opcode 0x{frame.opcode:02x}, {len(frame.data)} bytes (4 expected)")
    return struct.unpack("<I", frame.data)[0]


# --------------------------------------------------------------------------- the link (host side)
class SerialV2Link:
    """ReadObject / WriteObject over MAXON SERIAL V2 on a byte transport.

    Parameters
    ----------
    transport : acquisition.transport.Transport
        The host end (USB serial port, pseudo-terminal slave, virtual pair).
    timeout : float
        Limit for one whole request/answer exchange, s (the thesis used 500 ms).
    command_set : {"epos2", "epos4"} or CommandSet
        The controller's command set (:data:`EPOS2` by default; :data:`EPOS4` for an EPOS4).
        A controller that does not know the OpCodes answers "command illegal"
        (0x0F00FFBF), raised as :class:`~robots.errors.SdoAbort` naming the set.

    Example
    -------
    >>> from acquisition.transport import virtual_pair
    >>> from robots import Epos2Emulator, SerialGateway, SimClock
    >>> host, dev = virtual_pair()
    >>> gw = SerialGateway(dev, [Epos2Emulator(SimClock())]).start()
    >>> link = SerialV2Link(host)
    >>> hex(int.from_bytes(link.read_raw(0, 0x1000, 0), "little"))
    '0x20192'
    >>> gw.stop(); host.close()
    """

    def __init__(self, transport, timeout: float = 0.5, command_set="epos2"):
        self.transport = transport
        self.timeout = positive("timeout", timeout, "s")
        self.command_set = _cs(command_set)
        self._lock = threading.Lock()
        self.exchanges = 0

    def _exchange(self, request: bytes) -> Frame:
        with self._lock:
            self.transport.write(request)
            dec = FrameDecoder()
            deadline = time.monotonic() + self.timeout
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TransportTimeout(f"EPOS2 on {getattr(self.transport, 'name', 'transport')}: no complete "
                                           f"answer within {self.timeout} s ({dec.pending} bytes pending)")
                try:
                    chunk = self.transport.read(4096, left)
                except TransportTimeout:
                    continue
                frames = dec.feed(chunk)
                if dec.errors:
                    raise ProtocolError(f"EPOS2 answer rejected: {dec.last_error}")
                if frames:
                    if len(frames) > 1 or dec.pending or dec.discarded:
                        raise ProtocolError(f"EPOS2 answer rejected: {len(frames)} frame(s), "
                                            f"{dec.discarded} stray and {dec.pending} extra byte(s)")
                    if len(frames[0].data) < 4:
                        # 90 02 00 00 00 00 is a valid frame (opcode 0, no words, CRC of zeros 0),
                        # but every answer starts with its DWORD error code
                        raise ProtocolError(f"EPOS2 answer rejected: opcode 0x{frames[0].opcode:02x} with "
                                            f"{len(frames[0].data)} data bytes; an answer holds at least the "
                                            "4-byte error code")
                    self.exchanges += 1
                    return frames[0]

    def _refused(self, what: str, node_id: int, err: int) -> SdoAbort:
        hint = ""
        if err == ILLEGAL_COMMAND:
            hint = f" (does the controller speak the {self.command_set.name} command set?)"
        return SdoAbort(f"node {node_id}: {what} refused: {abort_message(err)}{hint}", err)

    def read_raw(self, node_id: int, index: int, sub: int) -> bytes:
        f = self._exchange(read_object_request(node_id, index, sub, self.command_set))
        err, value = parse_read_object_response(f)
        if err:
            raise self._refused(f"read 0x{index:04X}:{sub}", node_id, err)
        return value

    def write_raw(self, node_id: int, index: int, sub: int, data: bytes) -> None:
        f = self._exchange(write_object_request(node_id, index, sub, data, self.command_set))
        err = parse_write_object_response(f)
        if err:
            raise self._refused(f"write 0x{index:04X}:{sub}", node_id, err)

    def close(self) -> None:
        self.transport.close()
