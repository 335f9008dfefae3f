"""rhinous.acquisition: devices, transports, emulators and crash-safe recording.

Records and recording
---------------------
Record                one timestamped measurement (stream, seq, host ns, device s, payload, metadata)
Recorder              per-stream fsync-acknowledged journals, finalised into one HDF5 run file
recover               rebuild run.h5 from the journals after a crash (reports torn tails)
open_run              lazy, schema-checked reader of run files (FormatError names the dataset)
pump, ReconnectPolicy move a device's records into a recorder; raise or reconnect on unplug, with gaps
acquisition.uff.export_uff  RF stream -> USTB UFF channel data (optional pyuff-ustb)

Transports (``acquisition.transport``)
--------------------------------------
SerialTransport (pyserial: ports, ``loop://``, pty slaves), FdTransport, pty_pair,
virtual_pair (in-memory, with ``unplug()``), all with ``read(n, timeout)`` / ``write`` / ``close``.

Devices, each with an emulator speaking the real wire protocol
--------------------------------------------------------------
SimulatedArrayDevice  the embedded 14-channel phased-array pulser-receiver (RF from ultrasound.simulate)
UTM30LX, ScipEmulator Hokuyo UTM-30LX over SCIP 2.0 (``acquisition.scip``)
Un0rick, Un0rickEmulator  un0rick pulser-receiver over FTDI SPI (``acquisition.un0rick``)
CompactPulser, CompactPulserEmulator  Ultratek CompactPulser ASCII commands (``acquisition.ultratek``)
load_scene            scene TOML files (``acquisition/scenes``) for the simulated device

File formats are documented in ``docs/format.md``, devices in ``docs/acquisition.md``.
This package may import ``ultrasound``; never ``robots`` or ``fusion``.
"""

from .errors import (AcquisitionError, DeviceUnplugged, FormatError, ProtocolError, RecordingError,
                     TransportError, TransportTimeout)
from .policy import PumpStats, ReconnectPolicy, pump
from .recorder import (DEFAULT_FSYNC_EVERY, DEFAULT_FSYNC_INTERVAL, DEFAULT_SEGMENT_BYTES, Recorder,
                       recover)
from .records import Record
from .runfile import SCHEMA, SCHEMA_VERSION, RunFile, open_run, write_run
from .scene import Scene, available_scenes, load_scene
from .scip import ScipEmulator, UTM30LX
from .simdevice import SimulatedArrayDevice, SimulatedEncoder
from .transport import (FdTransport, SerialTransport, Transport, VirtualTransport, open_transport,
                        pty_pair, virtual_pair)
from .ultratek import CompactPulser, CompactPulserEmulator
from .un0rick import Un0rick, Un0rickEmulator

__all__ = ["AcquisitionError", "DeviceUnplugged", "FormatError", "ProtocolError", "RecordingError",
           "TransportError", "TransportTimeout", "PumpStats", "ReconnectPolicy", "pump",
           "DEFAULT_FSYNC_EVERY", "DEFAULT_FSYNC_INTERVAL", "DEFAULT_SEGMENT_BYTES", "Recorder", "recover",
           "Record", "SCHEMA", "SCHEMA_VERSION", "RunFile", "open_run", "write_run", "Scene",
           "available_scenes", "load_scene", "ScipEmulator", "UTM30LX", "SimulatedArrayDevice",
           "SimulatedEncoder", "FdTransport", "SerialTransport", "Transport", "VirtualTransport",
           "open_transport", "pty_pair", "virtual_pair", "CompactPulser", "CompactPulserEmulator",
           "Un0rick", "Un0rickEmulator"]
