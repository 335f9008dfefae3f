"""Home a maxon EPOS2 and make a profile-position move.

    python examples/epos2_homing_move.py --emulate
    python examples/epos2_homing_move.py --url /dev/ttyUSB0      # RS-232, MAXON SERIAL V2, 115200 baud

Homing method 35 ("actual position": the present position becomes the home offset) needs
no switch; then the drive moves 20 000 qc in profile-position mode and back.
"""

import argparse
import time

from acquisition.ports import emulated_port, open_serial_port
from robots import Epos2, Mode, SerialV2Link
from robots.epos2 import objects as od

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--url", default="/dev/ttyUSB0", help="serial port or pyserial URL")
ap.add_argument("--emulate", action="store_true", help="use the emulator instead of a controller")
ap.add_argument("--node", type=int, default=0, help="0 = the unit on the cable, 1 .. 127 = CAN node")
args = ap.parse_args()

if args.emulate:
    from robots import Epos2Emulator, SerialGateway
    from robots.clock import WallClock
    motor = Epos2Emulator(WallClock())
    port = emulated_port(lambda t: SerialGateway(t, [motor]).start().stop, "epos2")
else:
    port = open_serial_port(args.url, baudrate=115200)

drive = Epos2(SerialV2Link(port), args.node)
try:
    drive.fault_reset()
    # -- homing (CiA 402 mode 6): method, offset, then a rising edge of controlword bit 4
    drive.set_mode(Mode.HOMING)
    drive.write(od.HOMING_METHOD, 35)
    drive.write(od.HOME_OFFSET, 0)
    drive.enable()
    drive.write(od.CONTROLWORD_IDX, 0x000F)
    drive.write(od.CONTROLWORD_IDX, 0x001F)                  # start homing
    deadline = time.monotonic() + 10.0
    while drive.statusword() & 0x1400 != 0x1400:             # bit 12 homing attained, bit 10 target reached
        if time.monotonic() > deadline:
            raise TimeoutError("homing not attained within 10 s")
        time.sleep(0.01)
    drive.write(od.CONTROLWORD_IDX, 0x000F)
    print(f"homed: position {drive.position()} qc")
    # -- profile-position moves
    drive.set_mode(Mode.PROFILE_POSITION)
    drive.set_profile(velocity=2000, acceleration=10000)     # rpm, rpm/s
    for target in (20000, 0):
        s = drive.move_to(target, wait=True, timeout=10.0)
        print(f"moved to {target:6d} qc: position {s.position} qc, state '{s.state.value}'")
    drive.disable()
finally:
    drive.link.close()
