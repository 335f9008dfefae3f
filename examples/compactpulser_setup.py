"""Set up an Ultratek CompactPulser and read its settings back.

    python examples/compactpulser_setup.py --emulate
    python examples/compactpulser_setup.py --url /dev/ttyUSB0     # or COM3, socket://host:port

Sends the pulse voltage, the width for a 5 MHz transducer, the filters and the gain,
confirms each setting the device answers for (``X?`` queries), starts pulsing at 1 kHz and
stops again.
"""

import argparse

from acquisition.devices.ultratek import HIGHPASS, LOWPASS, SERIAL_SETTINGS, CompactPulser
from acquisition.ports import emulated_port, open_serial_port, serve_in_thread

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--url", default="/dev/ttyUSB0", help="serial port or pyserial URL")
ap.add_argument("--emulate", action="store_true", help="use the emulator instead of a pulser")
args = ap.parse_args()

if args.emulate:
    from acquisition.devices.ultratek_emulator import CompactPulserEmulator
    port = emulated_port(serve_in_thread(CompactPulserEmulator(padding=2)), "compactpulser")
else:
    port = open_serial_port(args.url, **SERIAL_SETTINGS)          # 9600 baud 8N1

with CompactPulser(port, timeout=1.0) as pulser:                  # closing sends P0 (stop)
    pulser.configure(voltage=200, frequency=5e6, damping=4, lowpass=4, highpass=1, gain=300,
                     confirm=True)                                # raises if the device disagrees
    pulser.start(100)                                             # P100: PRF = 10 x 100 = 1 kHz
    print(f"sent: {pulser.settings}, PRF {pulser.prf:g} Hz")
    for letter, what in (("V", "pulse voltage, V"), ("G", "receiver gain setting"),
                         ("L", "low-pass filter"), ("H", "high-pass filter")):
        print(f"  {letter}? -> {pulser.query(letter):5d}  ({what})")
    lp, hp = pulser.filter_cutoff("L", 4), pulser.filter_cutoff("H", 1)
    assert (lp, hp) == (LOWPASS[4], HIGHPASS[1])
    print(f"  pass band {hp / 1e6:g} .. {lp / 1e6:g} MHz as the device reports it")
    pulser.stop()
