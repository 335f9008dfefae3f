"""Record Hokuyo UTM-30LX scans into a run file, then read them back.

    python examples/hokuyo_scan.py --emulate
    python examples/hokuyo_scan.py --url /dev/ttyACM0

Each record is one scan: 1081 ranges in mm (0.25 deg steps, -135 .. +135 deg) stamped with
the sensor's millisecond clock.
"""

import argparse

import numpy as np

from acquisition import Recorder, open_run, pump
from acquisition.devices.scip import UTM30LX, step_angles
from acquisition.ports import emulated_port, open_serial_port, serve_in_thread

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--url", default="/dev/ttyACM0", help="serial port or pyserial URL")
ap.add_argument("--emulate", action="store_true", help="use the emulator instead of a sensor")
ap.add_argument("--scans", type=int, default=20)
ap.add_argument("--out", default="hokuyo-run", help="run directory to create")
args = ap.parse_args()

if args.emulate:
    from acquisition.devices.scip_emulator import ScipEmulator
    port = emulated_port(serve_in_thread(ScipEmulator(tank_radius=1.5)), "utm30lx")   # a 1.5 m tank wall
else:
    port = open_serial_port(args.url)                   # USB CDC: the baud rate does not matter

lidar = UTM30LX(port, timeout=1.0)
print("sensor:", lidar.parameters()["MODL"])
with Recorder(args.out, metadata={"example": "hokuyo scans"}) as rec:
    rec.add_stream(lidar.stream, **lidar.describe())
    stats = pump(lambda: lidar, rec, lidar.stream, n_records=args.scans)   # streams MD, closes the port
print(f"recorded {stats.records} scans into {args.out}/run.h5")

with open_run(f"{args.out}/run.h5") as run:
    ranges_m = run[lidar.stream].read() / 1000.0        # (scans, 1081)
    t = run[lidar.stream].read("t_device")              # s, the sensor's clock
angles = step_angles(0, 1080)
k = np.argmin(ranges_m[-1])
print(f"scan period {1e3 * np.mean(np.diff(t)):.1f} ms; nearest wall {ranges_m[-1, k]:.3f} m "
      f"at {np.degrees(angles[k]):+.1f} deg")
