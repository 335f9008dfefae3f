"""Fuzzing of every wire-protocol parser: random, bit-flipped and truncated frames.

Each parser gets 100 000 frames in total (see N_PER_PARSER); none may crash, hang or
accept a corrupted frame. What "corrupted frame accepted" means per protocol:

* SCIP (checksummed): an accepted frame must decode to exactly the original values.
  Every single-bit flip, single-byte substitution, insertion, deletion and truncation
  of a scan reply is detectable (6-bit sum + 0x30..0x6f alphabet + 64-character lines +
  expected echo and value count), so all of those must be rejected.
* un0rick SPI and Ultratek ASCII carry no checksum: a flipped data bit that yields
  another valid transaction is indistinguishable from a real one. There, an accepted
  frame must be canonical (re-encodes to the same bytes) and respect every register /
  range rule, checked here independently of the parser.
"""

from __future__ import annotations

import numpy as np
import pytest

from acquisition.devices import scip, scip_emulator, ultratek, ultratek_emulator, un0rick, un0rick_emulator
from acquisition.errors import ProtocolError

N_PER_PARSER = 100_000


def mutate(rng, frame: bytes, kind: str) -> bytes:
    b = bytearray(frame)
    if kind == "flip":
        i = int(rng.integers(len(b)))
        b[i] ^= 1 << int(rng.integers(8))
    elif kind == "subst":
        i = int(rng.integers(len(b)))
        b[i] = (b[i] + int(rng.integers(1, 256))) & 0xFF
    elif kind == "trunc":
        del b[int(rng.integers(len(b))):]
    elif kind == "insert":
        b.insert(int(rng.integers(len(b) + 1)), int(rng.integers(256)))
    elif kind == "delete":
        del b[int(rng.integers(len(b)))]
    elif kind == "random":
        n = int(rng.integers(0, 2 * len(frame) + 4))
        b = bytearray(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
        if rng.random() < 0.5:
            b += b"\n\n"
    return bytes(b)


KINDS = ("flip", "subst", "trunc", "insert", "delete", "random")


def scip_cases():
    emu = scip_emulator.ScipEmulator(start_ms=123456)
    emu.laser = True
    cases = []
    for first, last, cl in ((0, 20, 1), (100, 160, 1), (500, 580, 2), (0, 1080, 1)):
        cmd = b"GD%04d%04d%02d" % (first, last, cl)
        n = len(scip.step_angles(first, last, cl))
        cases.append((emu.feed(cmd + b"\n"), cmd, n))
    emu.feed(b"MD0200026001002\n")
    emu._stream[9] = 0.0
    block = emu.tick()
    first_block = block[:block.index(b"\n\n") + 2]
    cases.append((first_block, b"MD020002600100" + b"1", 61))
    for cmd in (b"QT", b"RS", b"BM"):
        cases.append((emu.feed(cmd + b"\n"), cmd, None))
    return cases


def scip_parse(frame, echo, n):
    reply = scip.parse_reply(frame, expect_echo=echo)
    if n is None:
        return reply.status, reply.lines
    ts, vals = scip.parse_scan(reply, 3, n)
    return ts, vals.tolist()


def test_scip_parser_fuzz():
    rng = np.random.default_rng(20261214)
    cases = scip_cases()
    truth = [scip_parse(f, e, n) for f, e, n in cases]
    weights = np.array([8, 8, 8, 1, 8, 2, 2, 2], float)
    weights /= weights.sum()
    counts = dict.fromkeys(KINDS, 0)
    rejected = 0
    for _ in range(N_PER_PARSER):
        k = int(rng.choice(len(cases), p=weights))
        frame, echo, n = cases[k]
        kind = KINDS[int(rng.integers(len(KINDS)))]
        bad = mutate(rng, frame, kind)
        counts[kind] += 1
        try:
            got = scip_parse(bad, echo, n)
        except ProtocolError:
            rejected += 1
            continue
        # accepted: only possible when the mutation left the frame intact
        assert bad == frame and got == truth[k], (kind, bad[:80])
    assert sum(counts.values()) == N_PER_PARSER and min(counts.values()) > N_PER_PARSER // 8
    assert rejected >= N_PER_PARSER * 0.99


def test_scip_multi_error_in_one_line_is_the_known_limit():
    """Two compensating errors in one data line pass the 6-bit sum (documented limit)."""
    emu = scip_emulator.ScipEmulator()
    emu.laser = True
    frame = bytearray(emu.feed(b"GD0000002001\n"))
    line_start = frame.index(b"\n", frame.index(b"\n", frame.index(b"\n") + 1) + 1) + 1  # after timestamp
    i = next(j for j in range(line_start, line_start + 60)
             if 0x30 <= frame[j] <= 0x6E and 0x31 <= frame[j + 1] <= 0x6F)
    frame[i] += 1
    frame[i + 1] -= 1
    ts, vals = scip.parse_scan(scip.parse_reply(bytes(frame), b"GD0000002001"), 3, 21)
    assert not np.array_equal(vals, emu.ranges_mm(0, 20))


def spi_cases():
    tr = un0rick.Transaction
    cases = [tr(True, False, 0x00, 1, (7,)), tr(True, False, 0x01, 1, (16,)),
             tr(True, False, 0x02, 1, (200,)), tr(True, False, 0x07, 1, (1023,)),
             tr(True, True, 0x20, 32, tuple(range(0, 1024, 32))), tr(True, False, 0x50, 1, (1,)),
             tr(True, False, 0x52, 1, (31,)), tr(False, False, 0x51, 1), tr(False, False, 0xF0, 1),
             tr(False, True, 0x20, 32), tr(False, False, 0xA0, 16384), tr(True, False, 0xA1, 1, (1,))]
    return [un0rick.encode_transaction(t) for t in cases]


def spi_rules_hold(tr: un0rick.Transaction) -> bool:
    """Independent check of an accepted transaction against the register table."""
    spans = {}
    for name, (a, n, bits, acc, _reset) in un0rick.REGISTERS.items():
        for k in range(n):
            spans[a + k] = (bits, acc)
    addrs = [tr.address + i for i in range(tr.n_words)] if tr.burst else [tr.address]
    if any(a not in spans for a in addrs):
        return False
    if tr.write:
        targets = addrs if tr.burst else addrs * tr.n_words
        return all(spans[a][1] in ("rw", "w") and w < 1 << spans[a][0] for a, w in zip(targets, tr.words))
    return all(spans[a][1] in ("rw", "r", "w", "fifo") for a in addrs) and \
        (tr.n_words == 1 or tr.burst or spans[tr.address][1] == "fifo")


def test_un0rick_spi_parser_fuzz():
    rng = np.random.default_rng(64)
    cases = spi_cases()
    emu = un0rick_emulator.Un0rickEmulator(lambda i: np.zeros(un0rick.RAM_WORDS_PER_LINE))
    accepted = rejected = 0
    for j in range(N_PER_PARSER):
        out, readlen = cases[int(rng.integers(len(cases)))]
        kind = KINDS[int(rng.integers(len(KINDS)))]
        bad = mutate(rng, out, kind)
        rl = readlen
        if kind == "random" or rng.random() < 0.1:
            rl = int(rng.integers(0, 8)) * 2 if rng.random() < 0.5 else readlen
        try:
            tr = un0rick.decode_transaction(bad, rl)
        except ProtocolError:
            rejected += 1
            continue
        accepted += 1
        assert un0rick.encode_transaction(tr) == (bad, rl)
        assert spi_rules_hold(tr), tr
        if j % 50 == 0 and not (tr.write and tr.address == 0x50):   # the emulator handles it too
            emu.exchange(bad, rl)
    assert accepted + rejected == N_PER_PARSER and rejected > N_PER_PARSER // 2


def test_ultratek_parser_fuzz():
    rng = np.random.default_rng(9600)
    cases = [ultratek.encode_command(k, v) for k, v in
             (("V", 300), ("V", 50), ("W", 125), ("P", 500), ("P", 0), ("D", 3), ("M", 1), ("T", 0), ("L", 7),
              ("H", 3), ("G", -120), ("G", 840))]
    emu = ultratek_emulator.CompactPulserEmulator()
    accepted = 0
    for _ in range(N_PER_PARSER):
        frame = cases[int(rng.integers(len(cases)))]
        bad = mutate(rng, frame, KINDS[int(rng.integers(len(KINDS)))])
        try:
            letter, value = ultratek.parse_command(bad)
        except ProtocolError:
            continue
        accepted += 1
        assert ultratek.encode_command(letter, value) == bad
        lo, hi = ultratek.COMMANDS[letter][2:]
        assert lo <= value <= hi
    assert accepted < N_PER_PARSER // 2
    # the stream parser resynchronises after garbage and applies only valid frames
    assert emu.feed(b"\x00garbage\rV3000\rV0300\rG-0\rV?\rW125\r" + bytes(range(256)) + b"\rD5\r") == b"V=40\r"
    assert emu.state["W"] == 125 and emu.state["D"] == 5 and emu.state["V"] == 40 and emu.state["G"] == 0
    assert emu.accepted == 2 and emu.queries == 1 and emu.rejected >= 4


def test_ultratek_answer_parser_fuzz():
    """Corrupted query answers: never a crash; an accepted one is canonical once 0xFF padding is removed."""
    rng = np.random.default_rng(9601)
    cases = [ultratek.format_answer(k, v, pad) for k, v, pad in
             (("G", 200, 0), ("G", -120, 2), ("V", 300, 0), ("H", 0, 3), ("L", 7, 1))]
    accepted = 0
    for _ in range(N_PER_PARSER // 4):
        bad = mutate(rng, cases[int(rng.integers(len(cases)))], KINDS[int(rng.integers(len(KINDS)))])
        try:
            letter, value = ultratek.parse_answer(bad)
        except ProtocolError:
            continue
        accepted += 1
        assert bad.replace(b"\xff", b"") == ultratek.format_answer(letter, value)
        lo, hi = ultratek.COMMANDS[letter][2:]
        assert lo <= value <= hi
    assert 0 < accepted < N_PER_PARSER // 8


@pytest.mark.parametrize("blob", [b"", b"\n\n", b"GD\n\n", b"GD0000002001\n00P\n\n", b"\xff" * 300])
def test_scip_degenerate_frames_are_rejected(blob):
    with pytest.raises(ProtocolError):
        scip_parse(blob, b"GD0000002001", 21)


@pytest.mark.parametrize("parse, args, match", [
    (scip.parse_reply, ("GD0000002001\n00P\n\n",), r"SCIP reply must be bytes .*not str"),
    (scip.parse_reply, (None,), r"SCIP reply must be bytes .*not NoneType"),
    (scip.parse_reply, (b"GD\n00P\n\n", "GD"), r"SCIP expected echo must be bytes"),
    (un0rick.decode_transaction, (None, 2), r"SPI transaction must be bytes .*not NoneType None"),
    (un0rick.decode_transaction, (10**9, 0), r"SPI transaction must be bytes .*not int"),   # bytes(int) = zeros
    (un0rick.decode_transaction, (b"\x00\x00\x00", -2), r"SPI read length -2 must be an integer >= 0"),
    (un0rick.decode_transaction, (b"\x00\x00\x00", 2.0), r"SPI read length 2.0 must be an integer"),
])
def test_parsers_refuse_what_is_not_bytes_with_protocol_error(parse, args, match):
    """A str, None or an int where wire bytes are meant is the project's ProtocolError, not a
    TypeError (issue 17 item 10)."""
    with pytest.raises(ProtocolError, match=match):
        parse(*args)
