"""Every EPOS vector of the outside comparison fed to the codecs, the driver and the emulators.

The vectors (``data/epos_vectors.json``, a copy of the reference's
``device-vectors/epos_vectors.json``; each entry names its source) are real frames of
EPOS4 controllers (manual examples, hard-coded frames of deployed programs), CRC vectors,
EPOS2 USB frames derived from a working EPOS2 driver's layout (uos/epos2_motor_controller
``Epos2.cpp``), real EPOS2 statuswords and the CANopen SDO frames of a real EPOS2.
"""

import itertools
import json
import re
import struct
import threading
import time
from pathlib import Path

import pytest

from acquisition.errors import ProtocolError
from acquisition.transport import Transport, virtual_pair
from robots.clock import SimClock
from robots.epos2 import objects as od
from robots.epos2 import serial_v2 as sv2
from robots.epos2.driver import Epos2
from robots.epos2.driver_emulator import Epos2Emulator
from robots.epos2.serial_v2_emulator import SerialGateway
from robots.errors import SdoAbort

VECTORS = json.loads((Path(__file__).parent / "data" / "epos_vectors.json").read_text())
FRAMES = VECTORS["serial_v2_frames"]
DERIVED = VECTORS["epos2_usb_command_set"]["derived_frames"]
#: device-check §4.1: an answer in the EPOS2 layout (Epos2.cpp: words 0-1 error, 2-3 data)
EPOS2_ANSWER_0537 = bytes.fromhex("90 02 00 04 00 00 00 00 37 05 00 00 45 51")
#: device-check §0 / §6: the three derived EPOS2 requests as bytes
EPOS2_REQUESTS = ["90 02 10 02 41 60 00 00 55 fc", "90 02 11 04 40 60 00 00 0f 00 00 00 8d 69",
                  "90 02 10 02 64 60 00 01 52 a2"]
_ADDRESS = re.compile(r"node (\d+), 0x([0-9A-Fa-f]{4}):([0-9A-Fa-f]{2})")


def _hex(s: str) -> bytes:
    return bytes.fromhex(s)


def _words_to_frame(words) -> tuple[int, bytes]:
    """(opcode, data) of a frame given as its 16-bit words: word 0 = Len << 8 | OpCode."""
    w = [int(x, 16) for x in words]
    opcode, n = w[0] & 0xFF, w[0] >> 8
    assert n == len(w) - 1
    return opcode, b"".join(struct.pack("<H", x) for x in w[1:])


class Tap(Transport):
    """A transport that records every request the link writes, in front of a real one."""

    name = "tap"

    def __init__(self, inner):
        self.inner = inner
        self.sent: list[bytes] = []

    def _read(self, n, timeout):
        return self.inner.read(n, timeout)

    def write(self, data):
        self.sent.append(bytes(data))
        self.inner.write(data)

    def close(self):
        self.inner.close()


@pytest.fixture
def served():
    """(clock, emulator, start(command_set) -> (Tap, SerialV2Link)); stops what it started."""
    clk = SimClock()
    emu = Epos2Emulator(clk, node_id=1)
    clk.register(emu)
    started = []

    def start(cs):
        host, dev = virtual_pair("vec")
        gw = SerialGateway(dev, [emu], command_set=cs).start()
        tap = Tap(host)
        started.append((gw, tap))
        return tap, sv2.SerialV2Link(tap, timeout=2.0, command_set=cs)

    yield clk, emu, start
    for gw, tap in started:
        gw.stop()
        tap.close()


# --- the 10 real EPOS4 frames ---------------------------------------------------------------
def test_all_ten_real_frames_are_present():
    assert len(FRAMES) == 10


@pytest.mark.parametrize("vec", FRAMES, ids=[v["meaning"][:40] for v in FRAMES])
def test_real_epos4_frame_decodes_and_reencodes_byte_for_byte(vec):
    wire = _hex(vec["hex"])
    f = sv2.decode_frame(wire)
    if f.opcode == sv2.OP_RESPONSE:
        err, value = sv2.parse_read_object_response(f)
        assert err == 0
        expected = int(re.search(r"value (0x[0-9A-Fa-f]+|0)\b", vec["meaning"]).group(1), 0)
        assert int.from_bytes(value, "little") == expected
        assert sv2.read_object_response(err, value) == wire
        return
    m = _ADDRESS.search(vec["meaning"])
    node, index, sub = int(m.group(1)), int(m.group(2), 16), int(m.group(3), 16)
    if "WriteObject" in vec["meaning"]:
        assert f.opcode == 0x68
        got = sv2.parse_write_object_request(f, "epos4")
        assert got[:3] == (node, index, sub)
        value = int(re.search(r"= (0x[0-9A-Fa-f]+)", vec["meaning"]).group(1), 16)
        assert int.from_bytes(got[3], "little") == value
        assert sv2.write_object_request(node, index, sub, got[3], command_set="epos4") == wire
    else:
        assert f.opcode == 0x60
        assert sv2.parse_read_object_request(f, "epos4") == (node, index, sub)
        assert sv2.read_object_request(node, index, sub, command_set="epos4") == wire
    # an EPOS4 frame is no EPOS2 request
    with pytest.raises(ProtocolError, match="not an epos2"):
        (sv2.parse_write_object_request if f.opcode == 0x68 else sv2.parse_read_object_request)(f)


def test_the_driver_emits_the_real_epos4_frames_with_command_set_epos4(served):
    clk, emu, start = served
    tap, link = start("epos4")
    drive = Epos2(link, 1, clock=clk)
    drive.write(od.CONTROLWORD_IDX, 0x0006)       # shutdown, as the deployed firmware sends it
    drive.write(od.CONTROLWORD_IDX, 0x000F)       # enable operation
    for index, sub in ((0x3151, 0), (0x3151, 1), (0x3151, 2), (0x3151, 3), (0x60E4, 1), (0x30B0, 0)):
        with pytest.raises(SdoAbort, match="0x06020000"):    # not in the emulated subset
            link.read_raw(1, index, sub)
    requests = [v["hex"] for v in FRAMES if not v["hex"].startswith("90 02 00")]
    assert sorted(s.hex(" ") for s in tap.sent) == sorted(requests)


def test_the_emulator_answers_with_the_real_answer_frame(served):
    """The EPOS4 answer 'error 0, value 0' (a received frame kept in a script), from an EPOS4 gateway."""
    clk, emu, start = served
    tap, link = start("epos4")
    gw = SerialGateway(None, [emu], command_set="epos4")
    answer = gw.handle(sv2.read_object_request(1, 0x6064, 0, "epos4"))     # position actual 0 at boot
    assert answer == _hex(FRAMES[-1]["hex"])
    assert link.read_raw(1, 0x6064, 0) == bytes(4)


# --- CRC vectors ------------------------------------------------------------------------------
@pytest.mark.parametrize("vec", VECTORS["crc_only"], ids=[v["form"] for v in VECTORS["crc_only"]])
def test_crc_vectors(vec):
    import binascii
    words = [int(w, 16) for w in vec["words"]]
    crc = int(vec["crc"], 16)
    if vec["form"] == "maxon_with_zero_word":
        assert sv2.crc_ccitt_words(words) == crc
        assert sv2.crc_ccitt_words(words[:-1] + [crc]) == 0
        opcode, data = words[0] & 0xFF, b"".join(struct.pack("<H", w) for w in words[1:-1])
        assert sv2.frame_crc(opcode, data) == crc
    else:   # CRC-16/XMODEM over the bytes: the same as the bit-wise CRC with a zero word appended
        raw = b"".join(struct.pack(">H", w) for w in words)
        assert binascii.crc_hqx(raw, 0) == crc
        assert sv2.crc_ccitt_words(words + [0]) == crc


# --- derived EPOS2 frames: the default command set --------------------------------------------
def test_three_derived_frames_match_the_layout_bytes():
    assert len(DERIVED) == 3
    for vec, expected in zip(DERIVED, EPOS2_REQUESTS):
        opcode, data = _words_to_frame(vec["words"])
        wire = sv2.encode_frame(opcode, data)
        assert wire == _hex(expected), vec["what"]
        assert sv2.crc_ccitt_words([int(w, 16) for w in vec["words"]] + [0]) == struct.unpack("<H", wire[-2:])[0]


@pytest.mark.parametrize("vec", DERIVED, ids=[v["what"] for v in DERIVED])
def test_derived_epos2_frame_decodes_with_the_default_set(vec):
    opcode, data = _words_to_frame(vec["words"])
    f = sv2.decode_frame(sv2.encode_frame(opcode, data))
    m = re.match(r"EPOS2 (ReadObject|WriteObject) 0x([0-9A-F]{4}):([0-9A-F]{2})(?: = (0x[0-9A-F]+))? node (\d+)",
                 vec["what"])
    index, sub, node = int(m.group(2), 16), int(m.group(3), 16), int(m.group(5))
    if m.group(1) == "ReadObject":
        assert sv2.parse_read_object_request(f) == (node, index, sub)
        assert sv2.read_object_request(node, index, sub) == sv2.encode_frame(opcode, data)
    else:
        n, i, s, value = sv2.parse_write_object_request(f)
        assert (n, i, s) == (node, index, sub) and int.from_bytes(value, "little") == int(m.group(4), 16)
        assert sv2.write_object_request(node, index, sub, value[:2]) == sv2.encode_frame(opcode, data)


def test_the_driver_emits_the_derived_epos2_frames_by_default(served):
    clk, emu, start = served
    tap, link = start("epos2")
    assert link.command_set is sv2.EPOS2
    Epos2(link, 0, clock=clk).statusword()
    Epos2(link, 0, clock=clk).write(od.CONTROLWORD_IDX, 0x000F)
    Epos2(link, 1, clock=clk).position()
    assert [s.hex(" ") for s in tap.sent] == EPOS2_REQUESTS
    # the statusword read of node 0 of the brief, literally
    assert tap.sent[0] == _hex("90 02 10 02 41 60 00 00 55 fc")


def test_epos2_layout_answer_decodes_and_the_emulator_sends_it():
    err, value = sv2.parse_read_object_response(sv2.decode_frame(EPOS2_ANSWER_0537))
    assert (err, int.from_bytes(value, "little")) == (0, 0x0537)
    assert od.state_from_statusword(0x0537) == od.Cia402State.OPERATION_ENABLED
    clk = SimClock()
    emu = Epos2Emulator(clk)
    gw = SerialGateway(None, [emu])
    emu.write(0x6060, 0, 1)
    for cw in (0x0006, 0x0007, 0x000F):
        assert sv2.parse_write_object_response(sv2.decode_frame(
            gw.handle(sv2.write_object_request(0, 0x6040, 0, struct.pack("<H", cw))))) == 0
    assert gw.handle(_hex(EPOS2_REQUESTS[0])) == EPOS2_ANSWER_0537


# --- CiA 402 statuswords of a real EPOS2 --------------------------------------------------------
@pytest.mark.parametrize("vec", VECTORS["cia402_statuswords"], ids=[v["sw"] for v in VECTORS["cia402_statuswords"]])
def test_real_statusword_decodes(vec):
    sw = int(vec["sw"], 16)
    state, _, rest = vec["state"].partition(",")
    assert od.state_from_statusword(sw).value == state
    assert bool(sw & 0x400) == ("target reached" in rest)
    assert sw & 0x100          # maxon: offset current measured


def test_emulator_walks_through_the_real_statuswords():
    clk = SimClock()
    emu = Epos2Emulator(clk)
    emu.write(0x6060, 0, 1)
    seen = [emu.read(0x6041, 0)]
    for cw in (0x0006, 0x0007, 0x000F):
        emu.write(0x6040, 0, cw)
        seen.append(emu.read(0x6041, 0))
    assert seen == [int(v["sw"], 16) for v in VECTORS["cia402_statuswords"]]


# --- SDO frames of a real EPOS2 (node 1) ---------------------------------------------------------
SDO = [v for v in VECTORS["sdo_frames_node1"] if "request" in v]
_channels = itertools.count()


def test_sdo_frames_host_requests_and_emulator_replies():
    """CanopenLink sends the real request bytes; CanopenEmulatorNode answers with the real replies."""
    pytest.importorskip("canopen")
    import can
    from robots.epos2.canopen_link import CanopenLink, virtual_network
    from robots.epos2.canopen_link_emulator import CanopenEmulatorNode

    assert len(SDO) == 5
    ch = f"vec{next(_channels)}"
    clk = SimClock()
    emu = Epos2Emulator(clk, node_id=1)
    devnet, hostnet = virtual_network(ch), virtual_network(ch)
    sniffer = can.Bus(interface="virtual", channel=ch, receive_own_messages=False)
    srv = CanopenEmulatorNode(devnet, emu)
    frames: list[tuple[int, bytes]] = []
    stop = threading.Event()

    def sniff():
        while not stop.is_set():
            m = sniffer.recv(0.02)
            if m is not None and m.arbitration_id in (0x601, 0x581):
                frames.append((m.arbitration_id, bytes(m.data)))

    t = threading.Thread(target=sniff, daemon=True)
    t.start()
    try:
        link = CanopenLink(hostnet, timeout=2.0)
        assert int.from_bytes(link.read_raw(1, 0x6041, 0)[:2], "little") == 0x0140
        link.write_raw(1, 0x6040, 0, od.encode_value(od.obj(0x6040), 0x0006))
        link.write_raw(1, 0x6060, 0, od.encode_value(od.obj(0x6060), 1))
        assert int.from_bytes(link.read_raw(1, 0x1000, 0), "little") == 0x00020192
        with pytest.raises(SdoAbort) as info:
            link.write_raw(1, 0x2000, 0, (1).to_bytes(2, "little"))
        assert info.value.abort_code == 0x06020000
        deadline = time.monotonic() + 2.0
        while len(frames) < 10 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        stop.set()
        t.join(1.0)
        sniffer.shutdown()
        srv.stop()
        hostnet.disconnect()
        devnet.disconnect()
    expected = []
    for v in SDO:
        expected += [(0x601, _hex(v["request"])), (0x581, _hex(v["reply"]))]
    assert frames == expected
