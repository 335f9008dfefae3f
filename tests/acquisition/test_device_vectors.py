"""Every real SCIP transcript and every CompactPulser vector, fed to the codecs, drivers and emulators.

The vectors (``vectors/``, provenance in ``vectors/SOURCES.md``) were written outside this
project; the expected values below come from them and from the quoted specification, and are
decoded here independently of the codec (plain Python, no numpy), so a codec bug cannot make
a test agree with itself.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from acquisition.devices import scip, scip_emulator, ultratek, ultratek_emulator
from acquisition.errors import ProtocolError
from acquisition.transport import virtual_pair
from ultrasound.errors import ParameterError

VECTORS = Path(__file__).parent / "vectors"


def vector(name: str) -> bytes:
    return (VECTORS / name).read_bytes()


def independent_scip_decode(block: bytes, n_chars: int = 3):
    """(echo, status, timestamp, values) of a scan reply: every sum checked, plain Python."""
    lines = block.split(b"\n")
    assert lines[-2:] == [b"", b""]                      # ends in LF LF
    lines = lines[:-2]
    for ln in lines[1:]:                                 # status, timestamp and data lines carry a sum
        assert (sum(ln[:-1]) & 0x3F) + 0x30 == ln[-1], ln
    ts = 0
    for c in lines[2][:-1]:
        ts = ts * 64 + (c - 0x30)
    data = b"".join(ln[:-1] for ln in lines[3:])
    values = []
    for i in range(0, len(data), n_chars):
        v = 0
        for c in data[i:i + n_chars]:
            v = v * 64 + (c - 0x30)
        values.append(v)
    return lines[0], lines[1][:2], ts, values


def host_with_reply(*replies: bytes):
    """A driver-side transport whose device end has already sent ``replies``."""
    host, dev = virtual_pair("vector")
    for r in replies:
        dev.write(r)
    return host, dev


# ------------------------------------------------------------------------------ SCIP scans
@pytest.mark.parametrize("name, stamp, first_values", [
    ("scip_gd_urg04lx_ug01_fw3403.txt", 11_149_560, [6, 6, 6, 4190, 6]),   # "006" "006" "006" "11N" "006"
    ("scip_gd_urg04lx_second.txt", 513, [34, 34, 34, 36, 39]),             # "00R" "00R" "00R" "00T" "00W"
])
def test_real_gd_replies_decode_to_their_values(name, stamp, first_values):
    block = vector(name)
    echo, status, ts, values = independent_scip_decode(block)
    assert (echo, status, ts, len(values), values[:5]) == (b"GD0044072501", b"00", stamp, 682, first_values)
    reply = scip.parse_reply(block, expect_echo=b"GD0044072501")
    assert reply.status == b"00" and len(reply.lines) == 1 + 32          # timestamp + 32 data lines
    got_ts, got = scip.parse_scan(reply, 3, 682)
    assert got_ts == stamp and got.tolist() == values
    # the codec's encoder (the emulator's reply builder) rebuilds the real reply byte for byte
    assert scip.format_reply(echo, status, scip.encode_values(values, 3), timestamp=ts) == block


def test_real_gd_reply_counts_and_error_codes():
    block = vector("scip_gd_urg04lx_ug01_fw3403.txt")
    assert len(block) == 2134
    _, _, _, values = independent_scip_decode(block)
    errors = [v for v in values if v < 20]                 # DMIN of the URG-04LX (its PP reply)
    assert len(errors) == 85 and set(errors) == {0, 6, 7}


def test_driver_reads_a_real_urg04lx_through_pp_then_gd():
    host, dev = host_with_reply(vector("scip_pp_urg04lx_wiki.txt"))
    drv = scip.UTM30LX(host, timeout=2.0)
    params = drv.parameters()
    assert params == {"MODL": "URG-04LX(Hokuyo Automatic Co.,Ltd.)", "DMIN": 20, "DMAX": 5600, "ARES": 1024,
                      "AMIN": 44, "AMAX": 725, "AFRT": 384, "SCAN": 600}
    dev.write(vector("scip_gd_urg04lx_ug01_fw3403.txt"))
    s = drv.scan(44, 725)
    assert dev.read(64, 1.0) == b"PP\nGD0044072501\n"
    _, _, ts, values = independent_scip_decode(vector("scip_gd_urg04lx_ug01_fw3403.txt"))
    assert s.raw.tolist() == values and s.timestamp_ms == ts
    assert np.degrees(s.angles[0]) == pytest.approx(-119.53125) and \
        np.degrees(s.angles[-1]) == pytest.approx(119.8828125)
    assert int(np.isnan(s.ranges).sum()) == 85
    ok = ~np.isnan(s.ranges)
    np.testing.assert_allclose(s.ranges[ok], np.array(values)[ok] / 1000.0)
    drv.close()


# ------------------------------------------------------------------------------ SCIP text replies
def test_utm30lx_ew_pp_reply_parses_and_the_emulator_sends_it():
    block = vector("scip_pp_utm30lx_ew.txt")
    host, dev = host_with_reply(block)
    params = scip.UTM30LX(host, timeout=2.0).parameters()
    assert params == {**scip.UTM30LX_PARAMS, "MODL": "UTM-30LX-EW"}
    emu = scip_emulator.ScipEmulator()
    emu.params["MODL"] = "UTM-30LX-EW"
    assert emu.feed(b"PP\n") == block


@pytest.mark.parametrize("name, expect", [
    ("scip_pp_urg04lx_wiki.txt", [b"MODL:URG-04LX(Hokuyo Automatic Co.,Ltd.)", b"DMIN:20", b"DMAX:5600",
                                  b"ARES:1024", b"AMIN:44", b"AMAX:725", b"AFRT:384", b"SCAN:600"]),
    ("scip_vv_urg04lx_wiki.txt", [b"VEND:Hokuyo Automatic Co.,Ltd.", b"PROD:SOKUIKI Sensor URG-04LX",
                                  b"FIRM:3.1.00(18/Jan./2007)", b"PROT:SCIP 2.0", b"SERI:H0614967"]),
    ("scip_vv_urg04lx_ug01_matlab.txt", [b"VEND:Hokuyo Automatic Co.,Ltd.",
                                         b"PROD:SOKUIKI Sensor URG-04LX-UG01(Simple-URG)",
                                         b"FIRM:3.4.03(17/Dec./2012)", b"PROT:SCIP 2.0", b"SERI:H1510998"]),
    ("scip_ii_urg04lx_wiki.txt", [b"MODL:URG-04LX(Hokuyo Automatic Co.,Ltd.)", b"LASR:OFF",
                                  b"SCSP:Initial(600[rpm])<-Default setting by user", b"MESM:IDLE",
                                  b"SBPS:19200[bps]<-Default setting by user", b"TIME:081615",
                                  b"STAT:Sensor works well."]),
])
def test_real_text_replies_parse(name, expect):
    block = vector(name)
    cmd = block.split(b"\n")[0]
    r = scip.parse_reply(block, expect_echo=cmd, text=True)
    assert r.status == b"00" and list(r.lines) == expect
    k = block.index(b";") - 1                       # one wrong byte in the first text line fails its sum
    with pytest.raises(ProtocolError, match="text line 0"):
        scip.parse_reply(block[:k] + bytes([block[k] ^ 0x01]) + block[k + 1:], text=True)


def test_real_bm_already_on_is_accepted_and_the_emulator_sends_it():
    block = vector("scip_bm_already_on.txt")
    assert block == b"BM\n02R\n\n"
    host, dev = host_with_reply(block)
    drv = scip.UTM30LX(host, timeout=2.0)
    assert drv.laser_on() is False                  # accepted: the laser was already on
    assert dev.read(16, 1.0) == b"BM\n"
    emu = scip_emulator.ScipEmulator()
    assert emu.feed(b"BM\n") == b"BM\n00P\n\n"      # spec p.14: "00" normal, sum "P"
    assert emu.feed(b"BM\n") == block               # second BM: "02" laser is already on
    emu.laser_fault = True
    emu.laser = False
    host, dev = host_with_reply(emu.feed(b"BM\n"))
    with pytest.raises(ProtocolError, match="BM failed with status 01: unable to control due to laser malfunction"):
        scip.UTM30LX(host, timeout=2.0).laser_on()


def test_real_unknown_command_reply_means_undefined_command():
    block = vector("scip_scip20_in_scip2_mode.txt")
    r = scip.parse_reply(block, expect_echo=b"SCIP2.0")
    assert r.status == b"0E" and r.lines == ()
    assert scip.status_meaning(r.echo, r.status) == "undefined command 2 (the command is not defined)"
    assert scip_emulator.ScipEmulator().feed(b"SCIP2.0\n") == block


# ------------------------------------------------------------------------------ SCIP status codes
#: request -> (status, meaning), from the specification C-42-03320B as quoted in device-check.md
SPEC_CASES = [
    (b"GDx000108001", b"01", "starting step has non-numeric value"),
    (b"GD0000x08001", b"02", "end step has non-numeric value"),
    (b"GD00001080x1", b"03", "cluster count has non-numeric value"),
    (b"GD00001080", b"03", "cluster count has non-numeric value"),       # missing: not a number either
    (b"GD0000108101", b"04", "end step is out of range"),                # AMAX = 1080
    (b"GD0100005001", b"05", "end step is smaller than starting step"),
    (b"GD0000108001", b"10", "laser is off"),
    (b"MD0000108001x01", b"06", "scan interval has non-numeric value"),
    (b"MD00001080010x1", b"07", "number of scan has non-numeric value"),
    (b"MD0000108101001", b"04", "end step is out of range"),
    (b"MS0500040001000", b"05", "end step is smaller than starting step"),
    (b"TM1", b"04", "adjust mode is off when requested for time (TM1 outside TM0 ... TM2)"),
    (b"TM2", b"03", "adjust mode is already off (TM2 repeated)"),
    (b"TM7", b"01", "invalid control code"),
    (b"SCIP2.0", b"0E", "undefined command 2 (the command is not defined)"),
    (b"QT;" + b"x" * 17, b"0G", "string character in command exceeds 16 letters"),
]


@pytest.mark.parametrize("request_, status, meaning", SPEC_CASES)
def test_emulator_answers_the_spec_status_codes(request_, status, meaning):
    emu = scip_emulator.ScipEmulator()
    r = scip.parse_reply(emu.feed(request_ + b"\n"), expect_echo=request_)
    assert r.status == status and r.lines == ()
    assert scip.status_meaning(request_, status) == meaning


def test_emulator_answers_0h_for_a_tag_with_invalid_letters():
    # the host parser refuses a non-printable echo, so the reply is checked as bytes: "0H" + sum "h"
    assert scip_emulator.ScipEmulator().feed(b"QT;ab\x01\n") == b"QT;ab\x01\n0Hh\n\n"
    assert scip.status_meaning(b"QT", b"0H") == "string character has invalid letters"


def test_repeated_tm0_and_the_driver_messages():
    emu = scip_emulator.ScipEmulator()
    assert scip.parse_reply(emu.feed(b"TM0\n")).status == b"00"
    r = scip.parse_reply(emu.feed(b"TM0\n"))
    assert r.status == b"02" and scip.status_meaning(b"TM0", r.status) == "adjust mode is already on (TM0 repeated)"
    # the same code means different things for different commands
    assert {scip.status_meaning(c, b"01") for c in (b"GD", b"BM", b"TM")} == {
        "starting step has non-numeric value", "unable to control due to laser malfunction", "invalid control code"}
    assert scip.status_meaning(b"GD", b"0L") == "sensor is in an abnormal state"
    assert scip.status_meaning(b"MD", b"0M") == "unstable scanner condition"
    assert scip.status_meaning(b"GD", b"42") == "undocumented status 42 for GD"
    host, dev = host_with_reply(scip_emulator.ScipEmulator().feed(b"GD0000108001\n"))
    with pytest.raises(ProtocolError, match="status 10: laser is off"):
        scip.UTM30LX(host, timeout=2.0).scan()


# ------------------------------------------------------------------------------ SCIP 0M while streaming
def _stream_blocks(counts_and_status):
    """MD0000002001<nn> blocks: ``(remaining, status)``; 99 blocks carry 21 values."""
    out = []
    for k, (remaining, status) in enumerate(counts_and_status):
        echo = b"MD00000020010%02d" % remaining
        if status == b"99":
            out.append(scip.format_reply(echo, b"99", scip.encode_values(np.full(21, 1000 + k), 3),
                                         timestamp=100 + 25 * k))
        else:
            out.append(scip.format_reply(echo, status))
    return out


@pytest.mark.parametrize("remaining_after_0m", [1, 0])    # the sensor skips, or consumes, the slot
def test_a_transient_0m_is_skipped_and_counted(remaining_after_0m):
    blocks = _stream_blocks([(1, b"0M"), (remaining_after_0m, b"99")])
    host, dev = host_with_reply(b"MD0000002001002\n00P\n\n", *blocks)
    drv = scip.UTM30LX(host, timeout=2.0)
    drv.start_continuous(0, 20, 1, 0, 2)
    s = drv.read_scan()
    assert drv.unstable_scans == 1 and s.raw.tolist() == [1001] * 21 and s.timestamp_ms == 125


def test_0m_skipping_does_not_hide_other_errors():
    host, dev = host_with_reply(b"MD0000002001000\n00P\n\n", *_stream_blocks([(0, b"0M"), (0, b"0L")]))
    drv = scip.UTM30LX(host, timeout=2.0)
    drv.start_continuous(0, 20, 1, 0, 0)
    with pytest.raises(ProtocolError, match="status 0L, expected 99: sensor is in an abnormal state"):
        drv.read_scan()
    host, dev = host_with_reply(b"MD0000002001003\n00P\n\n", *_stream_blocks([(2, b"0M"), (0, b"99")]))
    drv = scip.UTM30LX(host, timeout=2.0)
    drv.start_continuous(0, 20, 1, 0, 3)
    with pytest.raises(ProtocolError, match="announces 0 remaining scans, expected 2"):
        drv.read_scan()                           # one skipped slot explains at most one missing scan


def test_emulator_stream_with_unstable_blocks():
    t = [0.0]
    emu = scip_emulator.ScipEmulator(clock=lambda: t[0])
    host, dev = virtual_pair("md-0m")
    dev.write(emu.feed(b"MD0000108001004\n"))
    drv = scip.UTM30LX(host, timeout=2.0)
    drv.start_continuous(scans=4)
    emu.inject_unstable(2)
    t[0] = 0.2                                   # 9 slots due: 2 unstable, then the 4 scans
    out = emu.tick()
    assert out.count(b"\n0M") == 2 and out.count(b"\n99b\n") == 4
    dev.write(out)
    stamps = [drv.read_scan().timestamp_ms for _ in range(4)]
    assert drv.unstable_scans == 2 and np.all(np.diff(stamps) == 25) and drv._cont is None


def test_streamed_records_state_the_requested_steps():
    t = [0.0]
    emu = scip_emulator.ScipEmulator(clock=lambda: t[0])
    host, dev = virtual_pair("md-record")
    dev.write(emu.feed(b"MD0100020003001\n"))
    drv = scip.UTM30LX(host, timeout=2.0)
    drv.start_continuous(100, 200, 3, 0, 1)
    dev.write(emu.tick())
    r = drv.read(timeout=2.0)
    assert r.payload.shape == (34,) and r.metadata == {"first_step": 100, "last_step": 200, "cluster": 3}


# ------------------------------------------------------------------------------ SCIP cluster convention
def test_cluster_values_sit_at_the_first_step_and_hold_the_cluster_minimum():
    assert scip.cluster_steps(100, 200, 3).tolist() == list(range(100, 201, 3))       # 34 values
    ang = scip.step_angles(100, 200, 3)
    assert ang[0] == pytest.approx(2 * math.pi * (100 - 540) / 1440)                 # first step, not 101
    assert ang[-1] == pytest.approx(2 * math.pi * (199 - 540) / 1440)                # last cluster 199, 200
    emu = scip_emulator.ScipEmulator()
    px, py = emu.position
    steps = np.arange(100, 201)
    th = 2 * np.pi * (steps - 540) / 1440
    b = px * np.cos(th) + py * np.sin(th)
    per_step = np.rint((-b + np.sqrt(b * b - (px * px + py * py - 1.5 ** 2))) * 1000)
    truth = [min(per_step[i:i + 3]) for i in range(0, 101, 3)]
    assert emu.ranges_mm(100, 200, 3).tolist() == truth
    emu.laser = True
    host, dev = host_with_reply(emu.feed(b"GD0100020003\n"))
    s = scip.UTM30LX(host, timeout=2.0).scan(100, 200, 3)
    assert s.raw.tolist() == truth and np.allclose(s.angles, ang)


# ------------------------------------------------------------------------------ Ultratek CompactPulser
ULTRATEK = json.loads((VECTORS / "ultratek_vectors.json").read_text())


def test_ultratek_serial_settings_match_the_source():
    assert "9600 baud, 8 data bits, no parity, 1 stop bit, no xonxoff" in ULTRATEK["serial"]
    assert ultratek.SERIAL_SETTINGS == {"baudrate": 9600, "bytesize": 8, "parity": "N", "stopbits": 1}


@pytest.mark.parametrize("command", ULTRATEK["commands_sent_by_source"])
def test_every_command_the_source_sends_is_accepted(command):
    frame = command.encode("ascii") + b"\r"                 # the source: command + '\r', ascii
    letter, value = ultratek.parse_command(frame)
    assert (letter, str(value)) == (command[0], command[1:])
    assert ultratek.encode_command(letter, value) == frame
    emu = ultratek_emulator.CompactPulserEmulator()
    assert emu.feed(frame) == b"" and emu.state[letter] == value and emu.accepted == 1 and emu.rejected == 0


def _answer_regex(form: str) -> re.Pattern:
    """The vector's answer form (``G=<int>\\r``, ``h<n>=<float>MHz\\r``) as a regular expression."""
    text = form.split(" (")[0].replace("\\r", "\r")
    pattern = re.escape(text).replace(re.escape("<int>"), "-?[0-9]+")
    pattern = pattern.replace(re.escape("<float>"), r"[0-9]+(\.[0-9]+)?")
    return re.compile(pattern.replace(re.escape("<n>"), "[0-9]") + r"\Z")


@pytest.mark.parametrize("item", ULTRATEK["queries_and_answers"], ids=lambda q: q["send"])
@pytest.mark.parametrize("padding", [0, 3])
def test_every_query_is_answered_in_the_form_of_the_vector(item, padding):
    emu = ultratek_emulator.CompactPulserEmulator(padding=padding)
    emu.feed(b"G200\rV300\rH2\rL3\r")
    form = _answer_regex(item["answer_form"])
    sends = [item["send"].replace("<n>", str(n)) for n in (range(4) if item["send"][0] == "h" else range(8))] \
        if "<n>" in item["send"] else [item["send"]]
    for send in sends:
        answer = emu.feed(send.encode("ascii") + b"\r")
        if item["send"] == "l<n>?" and send == "l7?":
            assert answer == b"l7=All" + b"\xff" * padding + b"\r"    # "7 = All": assumed text answer
            continue
        stripped = answer[:-1].rstrip(b"\xff").decode("ascii")         # the source: [..:-1].rstrip(b'\xff')
        assert answer.endswith(b"\r") and form.match(stripped + "\r"), (send, answer)
        if send[0] in "GVHL":
            assert ultratek.parse_answer(answer, send[0]) == (send[0], {"G": 200, "V": 300, "H": 2, "L": 3}[send[0]])
        else:
            kind, index = send[0].upper(), int(send[1])
            table = ULTRATEK["filter_tables_in_source"][kind]
            assert ultratek.parse_filter_answer(answer) == (kind, index, float(table[str(index)].split()[0]) * 1e6)
    assert emu.rejected == 0


@pytest.mark.parametrize("letter", ["V", "G", "H", "L"])
def test_ranges_match_the_source_and_outside_values_name_value_and_range(letter):
    lo, hi = ULTRATEK["ranges_in_source"][letter]
    assert ultratek.COMMANDS[letter][2:] == (lo, hi)
    for v in (lo, hi):
        assert ultratek.parse_command(ultratek.encode_command(letter, v)) == (letter, v)
    for v in (lo - 1, hi + 1):
        with pytest.raises(ParameterError, match=rf"{letter}{v} is outside \[{lo}, {hi}\]"):
            ultratek.encode_command(letter, v)
        with pytest.raises(ProtocolError, match="outside"):
            ultratek.parse_command(f"{letter}{v}\r".encode())


def test_p_range_and_prf_match_the_source():
    assert "PRF = 10*n Hz" in ULTRATEK["ranges_in_source"]["P"] and "5000 Hz" in ULTRATEK["ranges_in_source"]["P"]
    assert ultratek.COMMANDS["P"][2:] == (0, 500)
    with pytest.raises(ParameterError, match=r"P501 is outside \[0, 500\]"):
        ultratek.encode_command("P", 501)
    host, dev = virtual_pair("prf")
    p = ultratek.CompactPulser(host)
    p.start(100)
    assert p.prf == 1000.0 and dev.read(16, 1.0) == b"P100\r"      # P100 as the source's pulserOn
    p.stop()
    assert p.prf == 0.0 and dev.read(16, 1.0) == b"P0\r"
    with pytest.raises(ParameterError, match="outside"):
        p.start(600)


def test_w_is_floor_of_500_over_f_mhz_as_the_source():
    assert ULTRATEK["ranges_in_source"]["W"].startswith("floor(500 / f_MHz)")
    for f_mhz in (0.25, 1.0, 2.25, 3.5, 4.0, 5.0, 7.5, 10.0, 15.0, 50.0):
        assert ultratek.half_period_ns(f_mhz * 1e6) == math.floor(500 / f_mhz)
    assert ultratek.half_period_ns(3.5e6) == 142 and "W142" in ULTRATEK["commands_sent_by_source"]
    host, dev = virtual_pair("w")
    ultratek.CompactPulser(host).configure(frequency=3.5e6)
    assert dev.read(16, 1.0) == b"W142\r"
    with pytest.raises(ParameterError, match=r"frequency = 60000000.0 Hz is outside \[0.25e6, 50e6\] Hz"):
        ultratek.half_period_ns(60e6)


@pytest.mark.parametrize("kind, table", [("H", ultratek.HIGHPASS), ("L", ultratek.LOWPASS)])
def test_filter_tables_match_the_source(kind, table):
    src = ULTRATEK["filter_tables_in_source"][kind]
    assert sorted(table) == sorted(int(k) for k in src)
    for k, text in src.items():
        hz = table[int(k)]
        assert (text == "All" and hz is None) or (text.endswith(" MHz") and hz == float(text[:-4]) * 1e6)


def test_answers_with_padding_or_for_another_letter():
    assert ultratek.parse_answer(b"H=0\xff\xff\xff\r", "H") == ("H", 0)
    assert ultratek.parse_answer(b"G=-120\r") == ("G", -120)
    for bad, msg in ((b"H=0\r", "is for H, the query was L"), (b"L=9\r", r"L=9 is outside \[0, 7\]"),
                     (b"H0\r", "not a"), (b"L=00\r", "not a"), (b"L=4", "not a")):
        with pytest.raises(ProtocolError, match=msg):
            ultratek.parse_answer(bad, "L")
    with pytest.raises(ParameterError, match="query 'W'"):
        ultratek.encode_query("W")                        # the sources never read W back
    emu = ultratek_emulator.CompactPulserEmulator()
    assert emu.feed(b"W?\rh4?\rl8?\r") == b"" and emu.rejected == 3
