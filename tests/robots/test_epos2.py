"""EPOS2 emulator + driver over MAXON SERIAL V2: CiA 402 states, PPM / PVM, faults, errors."""

import pytest

from acquisition.errors import TransportTimeout
from acquisition.transport import SerialTransport, pty_pair, virtual_pair
from robots.clock import SimClock
from robots.epos2 import objects as od
from robots.epos2.driver import Epos2
from robots.epos2.driver_emulator import Epos2Emulator, MotorModel
from robots.epos2.serial_v2 import SerialV2Link
from robots.epos2.serial_v2_emulator import SerialGateway
from robots.epos2.objects import Cia402State, Mode
from robots.errors import DriveFault, DriveStateError, SdoAbort
from ultrasound.errors import ParameterError


@pytest.fixture
def rig():
    clk = SimClock()
    host, dev = virtual_pair("epos")
    emus = [Epos2Emulator(clk, node_id=1), Epos2Emulator(clk, MotorModel(counts_per_rev=4096), node_id=2)]
    for e in emus:
        clk.register(e)
    gw = SerialGateway(dev, emus, usb_node=1).start()
    link = SerialV2Link(host, timeout=2.0)   # generous: the machine may be loaded
    yield clk, emus, link
    gw.stop()
    host.close()


def test_state_machine_transitions_are_read_back(rig):
    clk, emus, link = rig
    d = Epos2(link, 0, clock=clk)
    assert d.state() == Cia402State.SWITCH_ON_DISABLED
    d.write(od.CONTROLWORD_IDX, 0x0006)
    assert d.state() == Cia402State.READY_TO_SWITCH_ON
    assert d.statusword() & 0x6F == 0x21
    d.write(od.CONTROLWORD_IDX, 0x0007)
    assert d.statusword() & 0x6F == 0x23
    d.write(od.CONTROLWORD_IDX, 0x000F)
    assert d.statusword() & 0x6F == 0x27
    assert d.quick_stop() == Cia402State.QUICK_STOP_ACTIVE
    assert d.statusword() & 0x6F == 0x07
    assert d.enable() == Cia402State.OPERATION_ENABLED
    assert d.disable() == Cia402State.SWITCH_ON_DISABLED
    # CiA 402 transitions 3 + 4 in one command from "ready to switch on"
    d.write(od.CONTROLWORD_IDX, 0x0006)
    d.write(od.CONTROLWORD_IDX, 0x000F)
    assert d.state() == Cia402State.OPERATION_ENABLED
    # enable operation is ignored from "switch on disabled"
    d.disable()
    d.write(od.CONTROLWORD_IDX, 0x000F)
    assert d.state() == Cia402State.SWITCH_ON_DISABLED


def test_node_zero_is_the_usb_unit_and_others_are_forwarded(rig):
    clk, emus, link = rig
    Epos2(link, 2, clock=clk).enable()
    assert emus[1].state == Cia402State.OPERATION_ENABLED
    assert emus[0].state == Cia402State.SWITCH_ON_DISABLED
    Epos2(link, 0, clock=clk).enable()
    assert emus[0].state == Cia402State.OPERATION_ENABLED


@pytest.mark.parametrize("target", [5000, -73000, 400000])
def test_profile_position_reaches_target(rig, target):
    clk, emus, link = rig
    d = Epos2(link, 1, clock=clk)
    d.set_mode(Mode.PROFILE_POSITION)
    d.enable()
    d.set_profile(velocity=3000, acceleration=20000)
    t0 = clk.now()
    st = d.move_to(target, wait=True, timeout=20)
    assert st.target_reached and abs(st.position - target) <= 20
    clk.sleep(0.3)
    assert abs(d.read_state().position - target) <= 1
    # the move cannot beat the trapezoid: distance / v + v / a (rev, rpm -> s)
    rev = abs(target) / 2000
    assert clk.now() - t0 >= min(rev / (3000 / 60) + 3000 / 20000, 2 * (rev / (20000 / 60)) ** 0.5) - 0.01


def test_relative_move_adds_to_previous_target(rig):
    clk, emus, link = rig
    d = Epos2(link, 1, clock=clk)
    d.set_mode(Mode.PROFILE_POSITION)
    d.enable()
    d.move_to(10000, wait=True)
    d.move_to(-2500, relative=True, wait=True)
    clk.sleep(0.2)
    assert abs(d.read_state().position - 7500) <= 1


@pytest.mark.parametrize("rpm", [1200, -3000])
def test_profile_velocity_reaches_speed_and_encoder_integrates(rig, rpm):
    clk, emus, link = rig
    d = Epos2(link, 2, clock=clk)      # 4096 qc/rev
    d.set_mode(Mode.PROFILE_VELOCITY)
    d.enable()
    d.set_profile(velocity=5000, acceleration=10000)
    p0 = d.read_state().position
    d.set_velocity(rpm)
    st = d._wait(lambda sw: sw & 0x400, "velocity reached", 2.0)
    assert st & 0x400
    ramp = abs(rpm) / 10000
    assert clk.now() >= ramp - 0.01
    s1 = d.read_state()
    assert abs(s1.velocity - rpm) <= 20
    clk.sleep(1.0)
    s2 = d.read_state()
    assert s2.position - s1.position == pytest.approx(rpm / 60 * 4096, rel=0.01)
    d.halt()
    clk.sleep(1.0)
    assert abs(d.read_state().velocity) <= 1
    assert (s2.position - p0) * rpm > 0


def test_fault_is_reported_and_reset(rig):
    clk, emus, link = rig
    d = Epos2(link, 1, clock=clk)
    d.set_mode(Mode.PROFILE_VELOCITY)
    d.enable()
    emus[0].inject_fault(0x3210)
    st = d.read_state()
    assert st.fault and st.state == Cia402State.FAULT and st.error_register & 1
    with pytest.raises(DriveFault, match="0x3210") as info:
        d.set_velocity(100)
    assert info.value.error_code == 0x3210
    with pytest.raises(DriveFault):
        d.enable()
    assert d.fault_reset() == Cia402State.SWITCH_ON_DISABLED
    assert d.enable() == Cia402State.OPERATION_ENABLED


def test_following_error_faults_the_drive(rig):
    clk, emus, link = rig
    d = Epos2(link, 1, clock=clk)
    d.write(od.MAX_FOLLOWING_ERROR, 50)
    d.set_mode(Mode.PROFILE_POSITION)
    d.enable()
    d.set_profile(velocity=8000, acceleration=1_000_000)
    with pytest.raises(DriveFault, match="0x8611"):
        d.move_to(200000, wait=True, timeout=5)


def test_wrong_mode_or_state_is_refused(rig):
    clk, emus, link = rig
    d = Epos2(link, 1, clock=clk)
    with pytest.raises(DriveStateError, match="enable"):
        d.move_to(100)
    d.set_mode(Mode.PROFILE_VELOCITY)
    d.enable()
    with pytest.raises(DriveStateError, match="PROFILE_POSITION"):
        d.move_to(100)
    with pytest.raises(ParameterError, match="mode"):
        d.set_mode(42)


def test_abort_codes_come_back_as_sdo_abort(rig):
    clk, emus, link = rig
    d = Epos2(link, 1, clock=clk)
    with pytest.raises(SdoAbort, match="read-only") as info:
        link.write_raw(1, 0x6041, 0, b"\x00\x00")
    assert info.value.abort_code == 0x06010002
    with pytest.raises(SdoAbort, match="does not exist"):
        link.read_raw(1, 0x5FFF, 0)
    with pytest.raises(SdoAbort, match="range"):
        link.write_raw(1, 0x6060, 0, b"\x05")       # mode 5 does not exist
    with pytest.raises(ParameterError, match="outside"):
        d.write(od.PROFILE_VELOCITY, -1)
    with pytest.raises(SdoAbort, match="timed out"):
        link.read_raw(9, 0x6041, 0)                  # no such node behind the gateway


def test_unknown_opcode_gets_an_error_answer():
    from robots.epos2 import serial_v2 as sv2
    clk = SimClock()
    host, dev = virtual_pair()
    gw = SerialGateway(dev, [Epos2Emulator(clk)])
    reply = gw.handle(sv2.encode_frame(0x70, bytes(4)))       # NMT service: not emulated
    assert sv2.parse_write_object_response(sv2.decode_frame(reply)) == 0x0F00FFBF


def test_maxon_negative_velocity_mode(rig):
    clk, emus, link = rig
    d = Epos2(link, 1, clock=clk)
    d.set_mode(Mode.VELOCITY)
    d.enable()
    d.write(od.VELOCITY_MODE_SETTING, -600)
    clk.sleep(0.2)
    assert abs(d.read_state().velocity + 600) <= 1


def test_homing_actual_position_method(rig):
    clk, emus, link = rig
    d = Epos2(link, 1, clock=clk)
    d.set_mode(Mode.PROFILE_VELOCITY)
    d.enable()
    d.set_velocity(600)
    clk.sleep(0.5)
    d.halt()
    clk.sleep(0.5)
    d.write(od.HOME_OFFSET, 1234)
    d.set_mode(Mode.HOMING)
    d._controlword(0x000F)
    d._controlword(0x001F)
    d._wait(lambda sw: sw & 0x1000, "homing attained", 1.0)
    assert d.read_state().position == 1234


def test_silent_device_times_out_instead_of_hanging():
    host, dev = virtual_pair("dead")
    link = SerialV2Link(host, timeout=0.05)
    with pytest.raises(TransportTimeout, match="no complete answer"):
        link.read_raw(0, 0x6041, 0)
    host.close()


def test_blocking_wait_has_a_timeout(rig):
    clk, emus, link = rig
    d = Epos2(link, 1, clock=clk)
    d.set_mode(Mode.PROFILE_POSITION)
    d.enable()
    d.set_profile(velocity=10, acceleration=100)
    with pytest.raises(TransportTimeout, match="target reached"):
        d.move_to(1_000_000, wait=True, timeout=0.5)
    assert clk.now() < 1.0


def test_over_a_pseudo_terminal():
    clk = SimClock()
    emu = Epos2Emulator(clk)
    clk.register(emu)
    master, path = pty_pair("epos2")
    gw = SerialGateway(master, [emu]).start()
    port = SerialTransport(path)
    try:
        d = Epos2(SerialV2Link(port), 0, clock=clk)
        d.set_mode(Mode.PROFILE_POSITION)
        d.enable()
        st = d.move_to(-3000, wait=True)
        assert abs(st.position + 3000) <= 20
    finally:
        gw.stop()
        port.close()
        master.close()


def test_the_driver_refuses_what_is_not_a_link(rig):
    """Epos2 talks through a robots.epos2.link.Link; a transport handed in by mistake is refused."""
    from robots.epos2.link import Link
    clk, emus, link = rig
    assert isinstance(link, Link)
    with pytest.raises(ParameterError, match="not a robots.epos2.link.Link"):
        Epos2(link.transport, 0, clock=clk)


@pytest.mark.parametrize("cs", ["epos2", "epos4"])
def test_driver_runs_on_either_command_set(cs):
    """A link and a gateway of the same command set work together, byte frames of that set."""
    from robots.epos2 import serial_v2 as sv2
    clk = SimClock()
    emu = Epos2Emulator(clk)
    clk.register(emu)
    host, dev = virtual_pair()
    gw = SerialGateway(dev, [emu], command_set=cs).start()
    try:
        d = Epos2(SerialV2Link(host, timeout=2.0, command_set=cs), 0, clock=clk)
        d.set_mode(Mode.PROFILE_POSITION)
        assert d.enable() == Cia402State.OPERATION_ENABLED
        assert abs(d.move_to(2500, wait=True).position - 2500) <= 20
        assert gw.illegal == 0 and gw.requests > 10
    finally:
        gw.stop()
        host.close()
    assert gw.command_set is sv2.command_set(cs)


@pytest.mark.parametrize("host_cs, device_cs", [("epos4", "epos2"), ("epos2", "epos4")])
def test_mismatched_command_set_is_refused_with_illegal_command(host_cs, device_cs):
    clk = SimClock()
    emu = Epos2Emulator(clk)
    host, dev = virtual_pair()
    gw = SerialGateway(dev, [emu], command_set=device_cs).start()
    try:
        link = SerialV2Link(host, timeout=2.0, command_set=host_cs)
        with pytest.raises(SdoAbort, match=f"0x0F00FFBF.*{host_cs} command set") as info:
            link.read_raw(0, 0x6041, 0)
        assert info.value.abort_code == 0x0F00FFBF
        with pytest.raises(SdoAbort, match="command illegal"):
            link.write_raw(0, 0x6040, 0, b"\x06\x00")
        assert gw.illegal == 2
        assert emu.values[od.CONTROLWORD_IDX] == 0      # the write did not reach the node
    finally:
        gw.stop()
        host.close()


def test_emulator_statuswords_are_those_of_a_real_epos2(rig):
    """0x0140 / 0x0121 / 0x0123 / 0x0537 (BURC-Agrobot/epos2-emulator startup_sequence.txt): bit 8
    (offset current measured) set, bit 4 only with the power stage on, no remote bit 9."""
    clk, emus, link = rig
    d = Epos2(link, 1, clock=clk)
    d.set_mode(Mode.PROFILE_POSITION)
    assert d.statusword() == 0x0140
    d.write(od.CONTROLWORD_IDX, 0x0006)
    assert d.statusword() == 0x0121
    d.write(od.CONTROLWORD_IDX, 0x0007)
    assert d.statusword() == 0x0123
    d.write(od.CONTROLWORD_IDX, 0x000F)
    assert d.statusword() == 0x0537
    emus[0].inject_fault(0x3210)
    assert d.statusword() & 0x14F == 0x108           # fault, offset current still measured
