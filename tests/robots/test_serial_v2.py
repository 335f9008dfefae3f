"""MAXON SERIAL V2 codec: the manual's worked example, stuffing, round trips and fuzzing."""

import random
import struct

import pytest

from acquisition.errors import ProtocolError
from robots.epos2 import serial_v2 as sv2
from ultrasound.errors import ParameterError

REQ = bytes.fromhex("90 02 60 02 01 B0 30 00 2E 62")
REPLY = bytes.fromhex("90 02 00 04 00 00 00 00 01 90 90 00 00 9A 5C")


def test_manual_worked_example_request():
    # the EPOS4 guide's example: an EPOS4 frame, so the EPOS4 command set is named
    assert sv2.read_object_request(1, 0x30B0, 0, command_set="epos4") == REQ
    # the manual's word-wise formulation with a zero word in the CRC place
    assert sv2.crc_ccitt_words([0x0260, 0xB001, 0x0030, 0x0000]) == 0x622E
    # the check over the frame with the received CRC in place gives 0
    assert sv2.crc_ccitt_words([0x0260, 0xB001, 0x0030, 0x622E]) == 0
    f = sv2.decode_frame(REQ)
    assert sv2.parse_read_object_request(f, "epos4") == (1, 0x30B0, 0)
    # the same bytes are no EPOS2 request (0x60 is not an EPOS2 OpCode)
    with pytest.raises(ProtocolError, match="not an epos2 ReadObject"):
        sv2.parse_read_object_request(f)


def test_manual_worked_example_reply_with_stuffed_0x90():
    assert sv2.read_object_response(0, (0x00009001).to_bytes(4, "little")) == REPLY
    f = sv2.decode_frame(REPLY)
    err, value = sv2.parse_read_object_response(f)
    assert err == 0 and int.from_bytes(value, "little") == 0x00009001
    words = [0x0400, 0x0000, 0x0000, 0x9001, 0x0000, 0x5C9A]
    assert sv2.crc_ccitt_words(words) == 0


def test_table_crc_matches_bitwise_reference():
    rng = random.Random(1)
    for _ in range(300):
        n = rng.randrange(0, 20)
        data = bytes(rng.randrange(256) for _ in range(2 * n))
        op = rng.randrange(256)
        words = [(n << 8) | op] + [data[i] | (data[i + 1] << 8) for i in range(0, 2 * n, 2)] + [0]
        assert sv2.frame_crc(op, data) == sv2.crc_ccitt_words(words)


def test_stuffing_doubles_every_0x90_after_header():
    data = bytes([0x90, 0x90, 0x00, 0x90])
    wire = sv2.encode_frame(0x90, data)
    assert wire[:2] == b"\x90\x02"
    body = wire[2:]
    # opcode 0x90 and three data bytes 0x90 doubled; the unstuffed body never has a lone 0x90
    assert body.startswith(b"\x90\x90\x02\x90\x90\x90\x90\x00\x90\x90")
    assert sv2.decode_frame(wire) == sv2.Frame(0x90, data)


def test_round_trip_random_frames_and_split_stream():
    rng = random.Random(2)
    frames = []
    stream = bytearray(b"\x00\x13garbage\x90")
    for _ in range(200):
        n = rng.randrange(0, sv2.MAX_WORDS + 1)
        data = bytes(rng.choice([0x90, 0x02, 0x00, rng.randrange(256)]) for _ in range(2 * n))
        op = rng.randrange(256)
        frames.append(sv2.Frame(op, data))
        stream += sv2.encode_frame(op, data)
    dec = sv2.FrameDecoder()
    got = []
    i = 0
    while i < len(stream):
        k = rng.randrange(1, 40)
        got += dec.feed(stream[i:i + k])
        i += k
    assert got == frames


@pytest.mark.parametrize("cs", ["epos2", "epos4"])
def test_write_object_round_trip(cs):
    wire = sv2.write_object_request(3, 0x607A, 0, struct.pack("<i", -123456), command_set=cs)
    frame = sv2.decode_frame(wire)
    assert frame.opcode == {"epos2": 0x11, "epos4": 0x68}[cs]
    node, index, sub, value = sv2.parse_write_object_request(frame, cs)
    assert (node, index, sub) == (3, 0x607A, 0)
    assert struct.unpack("<i", value)[0] == -123456
    assert sv2.parse_write_object_response(sv2.decode_frame(sv2.write_object_response(0x06090011))) == 0x06090011


def test_bad_arguments_raise_parameter_errors():
    with pytest.raises(ParameterError, match="node_id"):
        sv2.read_object_request(128, 0x6040, 0)
    with pytest.raises(ParameterError, match="whole number"):
        sv2.encode_frame(0x60, b"\x01")
    with pytest.raises(ParameterError, match="maximum 143"):
        sv2.encode_frame(0x60, bytes(2 * 144))
    with pytest.raises(ParameterError, match=r"\[1, 4\]"):
        sv2.write_object_request(0, 0x6040, 0, b"")
    with pytest.raises(ParameterError, match=r"command_set = 'epos3' must be one of \['epos2', 'epos4'\]"):
        sv2.read_object_request(0, 0x6041, 0, command_set="epos3")
    with pytest.raises(ParameterError, match="command_set"):
        sv2.SerialV2Link(None, command_set=4)
    with pytest.raises(ProtocolError, match="CRC"):
        sv2.decode_frame(REQ[:-1] + b"\x63")
    with pytest.raises(ProtocolError):
        sv2.decode_frame(REQ[:-3])


def _corrupt(rng, wire: bytes) -> bytes:
    """Bit errors the CRC-16 is guaranteed to catch, plus truncation and drop/duplication."""
    b = bytearray(wire)
    kind = rng.randrange(5)
    nbits = 8 * len(b)
    if kind == 0:                                    # one bit flip, anywhere after the header
        p = rng.randrange(16, nbits)
        b[p // 8] ^= 1 << (p % 8)
    elif kind == 1:                                  # two bit flips
        for p in rng.sample(range(16, nbits), 2):
            b[p // 8] ^= 1 << (p % 8)
    elif kind == 2:                                  # three bit flips (odd: x+1 divides 0x11021)
        for p in rng.sample(range(16, nbits), 3):
            b[p // 8] ^= 1 << (p % 8)
    elif kind == 3:                                  # a burst of <= 16 bits
        start = rng.randrange(16, nbits - 1)
        length = rng.randrange(1, min(16, nbits - start) + 1)
        burst = rng.getrandbits(length) | 1 | (1 << (length - 1))
        for j in range(length):
            if burst >> j & 1:
                p = start + j
                b[p // 8] ^= 1 << (p % 8)
    else:                                            # truncation
        b = b[:rng.randrange(0, len(b))]
    return bytes(b)


def test_100k_corrupted_frames_never_accepted():
    rng = random.Random(5)
    accepted_wrong = 0
    templates = []
    for _ in range(64):
        n = rng.randrange(1, 8)
        data = bytes(rng.choice([0x90, rng.randrange(256)]) for _ in range(2 * n))
        templates.append(sv2.Frame(rng.choice([0x00, 0x60, 0x68]), data))
    for i in range(100_000):
        f = templates[i % len(templates)]
        bad = _corrupt(rng, sv2.encode_frame(f.opcode, f.data))
        try:
            sv2.decode_frame(bad)
        except ProtocolError:
            continue
        accepted_wrong += 1
    assert accepted_wrong == 0


def test_burst_across_stuffed_pair_is_refused():
    # found by the fuzzer: a burst turning "90 90 90 90" into "90 90 e6 cb" shifts the frame end;
    # the shifted bytes pass the CRC by chance, the stray tail byte gives it away
    bad = bytes.fromhex("90 02 60 04 90 90 e6 cb fc 90 90 43 90 90 de 90 90 44 c3")
    dec = sv2.FrameDecoder()
    assert len(dec.feed(bad)) == 1 and dec.discarded == 1
    with pytest.raises(ProtocolError, match="stray"):
        sv2.decode_frame(bad)


def test_random_garbage_no_crash_and_only_crc_valid_frames_out():
    rng = random.Random(9)
    dec = sv2.FrameDecoder()
    for _ in range(2000):
        chunk = bytes(rng.choice([0x90, 0x02, rng.randrange(256)]) for _ in range(rng.randrange(0, 64)))
        for fr in dec.feed(chunk):
            assert sv2.decode_frame(sv2.encode_frame(fr.opcode, fr.data)) == fr
    assert dec.pending <= 2 + 2 * sv2.MAX_WORDS + 2 + 1


def test_command_sets_opcodes_and_address_layout():
    """EPOS2: 0x10/0x11, index-sub-node; EPOS4: 0x60/0x68, node-index-sub (module table)."""
    assert sv2.EPOS2.opcodes == {"read_object": 0x10, "write_object": 0x11, "initiate_segmented_read": 0x12,
                                 "segment_read": 0x14, "initiate_segmented_write": 0x13, "segment_write": 0x15,
                                 "nmt_service": 0x0E}
    assert sv2.EPOS4.opcodes == {"read_object": 0x60, "write_object": 0x68, "initiate_segmented_read": 0x81,
                                 "segment_read": 0x62, "initiate_segmented_write": 0x69, "segment_write": 0x6A}
    assert sv2.EPOS2.pack_address(5, 0x1234, 0x56) == bytes([0x34, 0x12, 0x56, 0x05])
    assert sv2.EPOS4.pack_address(5, 0x1234, 0x56) == bytes([0x05, 0x34, 0x12, 0x56])
    for cs in (sv2.EPOS2, sv2.EPOS4):
        assert cs.unpack_address(cs.pack_address(127, 0xFFFF, 255)) == (127, 0xFFFF, 255)
        with pytest.raises(ParameterError, match=r"node_id = 128 must be in \[0, 127\]"):
            cs.pack_address(128, 0x6041, 0)
    with pytest.raises(ParameterError, match="address_format = '<HHB'"):
        sv2.CommandSet("x", 1, 2, 3, 4, 5, 6, None, "<HHB")
    with pytest.raises(ParameterError, match=r"read_object = 256 must be an OpCode in \[0, 255\]"):
        sv2.CommandSet("x", 256, 2, 3, 4, 5, 6, None, "<HBB")
    # the default everywhere is the EPOS2 set
    assert sv2.read_object_request(0, 0x6041, 0) == sv2.read_object_request(0, 0x6041, 0, sv2.EPOS2)
    assert sv2.SerialV2Link(None).command_set is sv2.EPOS2


def test_error_only_answer_to_a_read_is_an_error_not_a_value():
    err, value = sv2.parse_read_object_response(sv2.decode_frame(sv2.write_object_response(sv2.ILLEGAL_COMMAND)))
    assert (err, value) == (0x0F00FFBF, b"")
    # an error-free answer without data is malformed for a read
    with pytest.raises(ProtocolError, match="8 expected"):
        sv2.parse_read_object_response(sv2.decode_frame(sv2.write_object_response(0)))


@pytest.mark.parametrize("chunk", ["abc", None, 12, 3.5, [0x90, 0x02]])
def test_decoder_refuses_what_is_not_bytes(chunk):
    """``feed("abc")`` was a TypeError and ``feed(12)`` decoded 12 zero bytes (issue 17 item 10)."""
    dec = sv2.FrameDecoder()
    with pytest.raises(ProtocolError, match=r"SERIAL V2 chunk must be bytes"):
        dec.feed(chunk)
    assert dec.feed(bytearray(sv2.encode_frame(0x00, b"\x00" * 4))) == [sv2.Frame(0, b"\x00" * 4)]


def test_zero_length_answer_frame_is_refused_by_the_link():
    """``90 02 00 00 00 00`` passes the framing (opcode 0, no words, the CRC of zeros is 0), so
    the link refuses it: every answer starts with its 4-byte error code."""
    from acquisition.transport import virtual_pair

    wire = bytes.fromhex("900200000000")
    assert sv2.FrameDecoder().feed(wire) == [sv2.Frame(0, b"")]      # the framing alone accepts it
    for call in (lambda link: link.read_raw(1, 0x6041, 0), lambda link: link.write_raw(1, 0x6040, 0, b"\x06\x00")):
        host, device = virtual_pair()
        device.write(wire)
        with pytest.raises(ProtocolError, match=r"opcode 0x00 with 0 data bytes; an answer holds at least the 4-byte"):
            call(sv2.SerialV2Link(host, timeout=0.5))
        host.close()
        device.close()
