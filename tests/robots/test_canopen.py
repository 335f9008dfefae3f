"""EPOS2 over CANopen (canopen + python-can virtual bus): the same driver API as serial."""

import itertools
import time

import pytest

pytest.importorskip("canopen")

from acquisition.errors import TransportTimeout  # noqa: E402
from acquisition.transport import virtual_pair  # noqa: E402
from robots.clock import SimClock  # noqa: E402
from robots.epos2.canopen_link import CanopenLink, PdoStream, virtual_network  # noqa: E402
from robots.epos2.canopen_link_emulator import CanopenEmulatorNode  # noqa: E402
from robots.epos2.driver import Epos2  # noqa: E402
from robots.epos2.driver_emulator import Epos2Emulator  # noqa: E402
from robots.epos2.serial_v2 import SerialV2Link  # noqa: E402
from robots.epos2.serial_v2_emulator import SerialGateway  # noqa: E402
from robots.epos2.objects import Cia402State, Mode  # noqa: E402
from robots.errors import DriveFault, SdoAbort  # noqa: E402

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


def test_tpdo_stream_carries_state_position_velocity():
    ch = f"rob{next(_channels)}"
    clk = SimClock()
    emu = Epos2Emulator(clk, node_id=7)
    clk.register(emu)
    devnet, hostnet = virtual_network(ch), virtual_network(ch)
    srv = CanopenEmulatorNode(devnet, emu)
    try:
        d = Epos2(CanopenLink(hostnet), 7, clock=clk)
        stream = PdoStream(hostnet, 7, clock=clk)
        d.set_mode(Mode.PROFILE_POSITION)
        d.enable()
        d.move_to(9000, wait=True)
        clk.sleep(0.1)
        srv.start_tpdo(0.002)
        deadline = time.monotonic() + 2.0
        while len(stream.samples) < 5 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert len(stream.samples) >= 5
        t, sw, pos, vel = stream.samples[-1]
        assert sw & 0x6F == 0x27 and abs(pos - 9000) <= 1 and abs(vel) <= 1
    finally:
        srv.stop()
        hostnet.disconnect()
        devnet.disconnect()


def test_both_links_implement_the_link_contract(drive):
    """SerialV2Link and CanopenLink are robots.epos2.link.Link; an SDO refusal is an SdoAbort."""
    from robots.epos2.link import Link
    d, emu, clk = drive
    assert isinstance(d.link, Link)
    assert int.from_bytes(d.link.read_raw(4, 0x1000, 0), "little") == 0x00020192
    with pytest.raises(SdoAbort, match="0x06010002"):
        d.link.write_raw(4, 0x1000, 0, (1).to_bytes(4, "little"))     # device type is read-only
