"""rhinous.acquisition: devices, transports, emulators and crash-safe recording.

Records and recording
---------------------
Record                one timestamped measurement (stream, seq, host ns, device s, payload, metadata)
Recorder              per-stream fsync-acknowledged journals, finalised into one HDF5 run file
recover               rebuild run.h5 from the journals after a crash (reports torn tails)
open_run              lazy, schema-checked reader of run files (FormatError names the dataset)
open_recording        a run read for processing: every stream's times, metadata, attrs (RF schema), lazy payloads
pump, ReconnectPolicy move a device's records into a recorder; raise or reconnect on unplug, with gaps
acquisition.uff.export_uff  RF stream -> USTB UFF channel data (optional pyuff-ustb)

Transports (``acquisition.transport``)
--------------------------------------
SerialTransport (pyserial: ports, ``loop://``, pty slaves), FdTransport, pty_pair,
virtual_pair (in-memory, with ``unplug()``), all with ``read(n, timeout)`` / ``write`` / ``close``.

Devices (``acquisition.device.Device``: ``stream``, ``describe()``, ``read(timeout)``, ``close()``)
---------------------------------------------------------------------------------------------------
Drivers and their emulators follow one rule (``acquisition.devices``): the host side (codec +
driver) in ``devices/<name>.py``, the device side (an emulator speaking the same wire
protocol) beside it in ``devices/<name>_emulator.py``.

SimulatedArrayDevice  the embedded 14-channel phased-array pulser-receiver (RF from ultrasound.simulate)
SimulatedEncoder      a simulated winch encoder counter (both in ``acquisition.simdevice``)
UTM30LX, ScipEmulator Hokuyo UTM-30LX over SCIP 2.0 (``acquisition.devices.scip`` / ``scip_emulator``)
Un0rick, Un0rickEmulator  un0rick pulser-receiver over FTDI SPI (``acquisition.devices.un0rick`` / ``un0rick_emulator``)
CompactPulser, CompactPulserEmulator  Ultratek CompactPulser ASCII commands and queries (``acquisition.devices.ultratek`` /
                      ``ultratek_emulator``); sets a pulser-receiver, yields no records, so not a ``Device``
PulserSettingsDevice  the CompactPulser's confirmed settings as snapshot records (``acquisition.pulser_settings``)
open_serial_port, emulated_port  a real port (any pyserial URL) or an emulator behind the same
                      interface (``acquisition.ports``), so drivers run unchanged on either
load_scene            scene TOML files (``acquisition/scenes``) for the simulated device

RF streams
----------
RFStreamInfo          the one RF stream schema (fs, t0, PRF, c, f0, channels, probe, ...): written by every
                      RF device and the survey, read by every RF reader (``acquisition.rfstream``)

File formats are documented in ``docs/format.md``, devices in ``docs/acquisition.md``.
This package may import ``ultrasound``; never ``robots`` or ``fusion``.
"""

from .device import Device
from .devices import (CompactPulser, CompactPulserEmulator, ScipEmulator, UTM30LX, Un0rick,
                      Un0rickEmulator)
from .errors import (AcquisitionError, DeviceUnplugged, FormatError, ProtocolError, RecordingError,
                     TransportError, TransportTimeout)
from .policy import PumpStats, ReconnectPolicy, pump
from .recorder import (DEFAULT_FSYNC_EVERY, DEFAULT_FSYNC_INTERVAL, DEFAULT_SEGMENT_BYTES, Recorder,
                       recover)
from .records import Record
from .rfstream import RF_SCHEMA_VERSION, RFStreamInfo
from .runfile import SCHEMA, SCHEMA_VERSION, Recording, RunFile, StreamData, open_recording, open_run, write_run
from .scene import Scene, available_scenes, load_scene
from .simdevice import SimulatedArrayDevice, SimulatedEncoder
from .transport import (FdTransport, SerialTransport, Transport, VirtualTransport, open_transport,
                        pty_pair, virtual_pair)

__all__ = ["AcquisitionError", "DeviceUnplugged", "FormatError", "ProtocolError", "RecordingError",
           "TransportError", "TransportTimeout", "PumpStats", "ReconnectPolicy", "pump",
           "DEFAULT_FSYNC_EVERY", "DEFAULT_FSYNC_INTERVAL", "DEFAULT_SEGMENT_BYTES", "Recorder", "recover",
           "Record", "SCHEMA", "SCHEMA_VERSION", "RunFile", "open_run", "write_run", "Recording", "StreamData",
           "open_recording", "Scene",
           "available_scenes", "load_scene", "ScipEmulator", "UTM30LX", "SimulatedArrayDevice",
           "SimulatedEncoder", "FdTransport", "SerialTransport", "Transport", "VirtualTransport",
           "open_transport", "pty_pair", "virtual_pair", "CompactPulser", "CompactPulserEmulator",
           "Un0rick", "Un0rickEmulator", "Device", "RFStreamInfo", "RF_SCHEMA_VERSION"]
