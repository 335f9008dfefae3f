"""Record a series of un0rick A-scans into a run file, then read it back.

    python examples/un0rick_ascan_series.py --emulate              # the board's emulator
    python examples/un0rick_ascan_series.py --url ftdi://ftdi:2232h/2  # a real board (pyftdi)

Each record holds ``--lines`` successive A-scans (10-bit ADC codes at 63.75 MHz) and the
pulse/TGC registers in force; ``rhinous inspect un0rick-run`` shows the run afterwards.
"""

import argparse

import numpy as np

from acquisition import Recorder, open_run, pump
from acquisition.devices import un0rick

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--url", default="ftdi://ftdi:2232h/2", help="pyftdi URL of the board")
ap.add_argument("--emulate", action="store_true", help="use the emulator instead of a board")
ap.add_argument("--records", type=int, default=5)
ap.add_argument("--lines", type=int, default=4, help="A-scans per record (1 .. 32)")
ap.add_argument("--out", default="un0rick-run", help="run directory to create")
args = ap.parse_args()

if args.emulate:
    from acquisition.devices.un0rick_emulator import Un0rickEmulator
    emu = Un0rickEmulator()          # 3.5 MHz transducer facing reflectors at 5 and 10 cm
    board = un0rick.Un0rick(emu, config_gpio=emu.config_gpio, logic_gpio=emu.logic_gpio, n_lines=args.lines)
else:
    from acquisition.devices import open_un0rick   # the pyftdi back end (pip install pyftdi pyusb)
    board = open_un0rick(args.url)
    board.n_lines = args.lines

board.set_timings(initdel=0, ponw=16, interw=0, poffw=100)   # ~4 MHz pulse, in 7.84 ns periods
board.set_tgc(un0rick.default_tgc())                         # the maker's TGC curve
print("board identity:", board.identity())

with Recorder(args.out, metadata={"example": "un0rick A-scan series"}) as rec:
    rec.add_stream(board.stream, **board.describe())
    stats = pump(lambda: board, rec, board.stream, n_records=args.records)   # closes the board at the end
print(f"recorded {stats.records} records of {args.lines} A-scans into {args.out}/run.h5")

with open_run(f"{args.out}/run.h5") as run:
    codes = run[board.stream].read()                 # (records, lines, 16384) uint16
volts = un0rick.codes_to_volts(codes)
t = np.arange(volts.shape[-1]) / un0rick.FS
peak = t[np.argmax(np.abs(volts[:, 0]), axis=-1)]
print("strongest echo of each record's first line at", ", ".join(f"{1e6 * p:.1f} us" for p in peak),
      f"({100 * 1480.0 * peak[0] / 2:.1f} cm in water at 1480 m/s)")
