"""EPOS2 over CANopen (canopen + python-can virtual bus): the same driver API as serial."""

import itertools
import time

import pytest

pytest.importorskip("canopen")

from acquisition.errors import TransportTimeout  # noqa: E402
from acquisition.transport import virtual_pair  # noqa: E402
from robots.clock import SimClock  # noqa: E402
from robots.epos2.canopen_link import (CanopenLink, PdoMapping, PdoStream, TPDO1, TPDO2,  # noqa: E402
                                       TPDO_MAPS, virtual_network)
from robots.epos2.canopen_link_emulator import CanopenEmulatorNode  # noqa: E402
from robots.epos2.driver import Epos2  # noqa: E402
from robots.epos2.driver_emulator import Epos2Emulator  # noqa: E402
from robots.epos2.serial_v2 import SerialV2Link  # noqa: E402
from robots.epos2.serial_v2_emulator import SerialGateway  # noqa: E402
from robots.epos2.objects import Cia402State, Mode  # noqa: E402
from robots.errors import DriveFault, SdoAbort  # noqa: E402
from ultrasound.errors import ParameterError  # noqa: E402

_channels = itertools.count()


@pytest.fixture(params=["serial", "canopen"])
def drive(request):
    clk = SimClock()
    emu = Epos2Emulator(clk, node_id=4)
    clk.register(emu)
    if request.param == "serial":
        host, dev = virtual_pair()
        gw = SerialGateway(dev, [emu]).start()
        yield Epos2(SerialV2Link(host), 4, clock=clk), emu, clk
        gw.stop()
        host.close()
    else:
        ch = f"rob{next(_channels)}"
        devnet, hostnet = virtual_network(ch), virtual_network(ch)
        srv = CanopenEmulatorNode(devnet, emu)
        yield Epos2(CanopenLink(hostnet, timeout=2.0), 4, clock=clk), emu, clk
        srv.stop()
        hostnet.disconnect()
        devnet.disconnect()


@pytest.mark.parametrize("target", [12345, -40000])
def test_profile_position_over_both_protocols(drive, target):
    d, emu, clk = drive
    d.set_mode(Mode.PROFILE_POSITION)
    assert d.enable() == Cia402State.OPERATION_ENABLED
    st = d.move_to(target, wait=True, timeout=10)
    assert st.target_reached and abs(st.position - target) <= 20
    clk.sleep(0.2)
    assert abs(d.read_state().position - target) <= 1
    assert abs(emu.position_qc - target) < 1


def test_profile_velocity_over_both_protocols(drive):
    d, emu, clk = drive
    d.set_mode(Mode.PROFILE_VELOCITY)
    d.enable()
    d.set_profile(velocity=4000, acceleration=8000)
    d.set_velocity(-2500)
    d._wait(lambda sw: sw & 0x400, "velocity reached", 2.0)
    assert abs(d.read_state().velocity + 2500) <= 20
    assert abs(emu.velocity_rpm + 2500) <= 20


def test_fault_and_abort_over_both_protocols(drive):
    d, emu, clk = drive
    with pytest.raises(SdoAbort) as info:
        d.link.write_raw(4, 0x6064, 0, b"\0\0\0\0")
    assert info.value.abort_code == 0x06010002
    emu.inject_fault(0x7320)
    with pytest.raises(DriveFault, match="0x7320"):
        d.enable()
    assert d.fault_reset() == Cia402State.SWITCH_ON_DISABLED


def test_missing_node_times_out():
    ch = f"rob{next(_channels)}"
    hostnet = virtual_network(ch)
    link = CanopenLink(hostnet, timeout=0.05)
    with pytest.raises(TransportTimeout):
        link.read_raw(9, 0x6041, 0)
    hostnet.disconnect()


def test_tpdo_streams_carry_state_position_and_velocity():
    ch = f"rob{next(_channels)}"
    clk = SimClock()
    emu = Epos2Emulator(clk, node_id=7)
    clk.register(emu)
    devnet, hostnet = virtual_network(ch), virtual_network(ch)
    srv = CanopenEmulatorNode(devnet, emu)
    try:
        d = Epos2(CanopenLink(hostnet), 7, clock=clk)
        s1 = PdoStream(hostnet, 7, clock=clk)
        s2 = PdoStream(hostnet, 7, TPDO2, clock=clk)
        assert (s1.cob_id, s2.cob_id) == (0x187, 0x287)
        d.set_mode(Mode.PROFILE_POSITION)
        d.enable()
        d.move_to(9000, wait=True)
        clk.sleep(0.1)
        srv.start_tpdo(0.002)
        deadline = time.monotonic() + 2.0
        while min(len(s1.samples), len(s2.samples)) < 5 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert len(s1.samples) >= 5 and len(s2.samples) >= 5
        t, sw, pos = s1.samples[-1]
        assert sw & 0x6F == 0x27 and abs(pos - 9000) <= 1
        t, vel = s2.samples[-1]
        assert abs(vel) <= 1
        assert s1.bad_frames == 0 and s2.bad_frames == 0
    finally:
        srv.stop()
        hostnet.disconnect()
        devnet.disconnect()


def test_pdo_mappings_fit_a_can_frame():
    import can
    assert (TPDO1.bits, TPDO2.bits) == (48, 32)
    assert TPDO1.entries == (0x60410010, 0x60640020) and TPDO2.entries == (0x606C0020,)
    # the old single TPDO1 (statusword + position + velocity) is refused, naming the bits
    with pytest.raises(ParameterError, match=r"0x6041:0 \(16\) \+ 0x6064:0 \(32\) \+ 0x606C:0 \(32\) = 80 bits"
                                             r".*at most 64 bits"):
        PdoMapping("TPDO1", 0x180, ((0x6041, 0), (0x6064, 0), (0x606C, 0)))
    # python-can, the independent check: 10 data bytes are no CAN frame, 6 and 4 are
    with pytest.raises(ValueError, match="DLC was 10 but it should be <= 8"):
        can.Message(arbitration_id=0x181, data=bytes(10), is_extended_id=False, check=True)
    for p in TPDO_MAPS:
        can.Message(arbitration_id=p.cob_id(1), data=p.encode([0] * len(p.objects)), is_extended_id=False,
                    check=True)
    with pytest.raises(ParameterError, match="cob_base = 0x200"):
        PdoMapping("RPDO1", 0x200, ((0x6040, 0),))
    with pytest.raises(ParameterError, match="not in the EPOS2 dictionary"):
        PdoMapping("TPDO3", 0x380, ((0x2000, 0),))
    with pytest.raises(ParameterError, match=r"node_id = 0 must be in \[1, 127\]"):
        TPDO1.cob_id(0)


def test_pdo_stream_counts_frames_it_cannot_parse():
    import can
    ch = f"rob{next(_channels)}"
    hostnet = virtual_network(ch)
    bus = can.Bus(interface="virtual", channel=ch, receive_own_messages=False)
    try:
        stream = PdoStream(hostnet, 3)
        bus.send(can.Message(arbitration_id=0x183, data=bytes.fromhex("37 05 10 27 00 00"), is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x183, data=bytes.fromhex("37 05"), is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x183, data=bytes(8), is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x283, data=bytes(4), is_extended_id=False))   # TPDO2: not this stream
        deadline = time.monotonic() + 2.0
        while stream.bad_frames + len(stream.samples) < 3 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert [s[1:] for s in stream.samples] == [(0x0537, 10000)]
        assert stream.bad_frames == 2
        assert "8 bytes" in stream.last_bad and "mapping is 6 bytes" in stream.last_bad
        stream.close()
        bus.send(can.Message(arbitration_id=0x183, data=bytes(2), is_extended_id=False))
        time.sleep(0.1)
        assert stream.bad_frames == 2
    finally:
        bus.shutdown()
        hostnet.disconnect()


def test_both_links_implement_the_link_contract(drive):
    """SerialV2Link and CanopenLink are robots.epos2.link.Link; an SDO refusal is an SdoAbort."""
    from robots.epos2.link import Link
    d, emu, clk = drive
    assert isinstance(d.link, Link)
    assert int.from_bytes(d.link.read_raw(4, 0x1000, 0), "little") == 0x00020192
    with pytest.raises(SdoAbort, match="0x06010002"):
        d.link.write_raw(4, 0x1000, 0, (1).to_bytes(4, "little"))     # device type is read-only
