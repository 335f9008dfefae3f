"""Device drivers and their emulators, one rule for every device.

``<name>.py`` is the host side: the wire codec and the driver. ``<name>_emulator.py`` beside
it is the device side: an emulator speaking the same wire protocol through the codec of
``<name>.py`` (it imports the codec; the driver never imports its emulator). Tests and the
simulated rig run the real driver over the emulator.

=============  =======================================  ===========================================
module         host side                                device side (``<name>_emulator``)
=============  =======================================  ===========================================
``un0rick``    :class:`Un0rick`, SPI register codec     :class:`Un0rickEmulator` (fake SPI port)
``ultratek``   :class:`CompactPulser`, ASCII commands   :class:`CompactPulserEmulator`
``scip``       :class:`UTM30LX`, SCIP 2.0 codec         :class:`ScipEmulator`
``ftdi``       pyftdi URLs and backend selection,       :class:`FtdiBackend` (FTDI chips emulated at
               :class:`FtdiSpi` / :class:`FtdiGpio`     the USB level: a pyusb backend; MPSSE, UART,
               adapters, :func:`open_usb_serial`        bit-bang; :func:`un0rick_chip`)
=============  =======================================  ===========================================

:func:`acquisition.devices.un0rick.open_un0rick` opens a real un0rick from a pyftdi URL
(``ftdi://ftdi:2232h/2``); pyftdi and pyusb are imported only then (``ftdi`` and
``ftdi_emulator`` are not imported by this package).

Every driver that yields records implements :class:`acquisition.device.Device`
(``stream``, ``describe()``, ``read(timeout)``, ``close()``); the CompactPulser sets a
pulser-receiver whose RF goes to a separate digitiser (it answers setting queries but sends
no data), so it has no ``read``. The simulated array device and the
simulated encoder (:mod:`acquisition.simdevice`) simulate the measurement itself rather
than a wire protocol, so they are devices without an emulator module.
"""

from .scip import UTM30LX
from .scip_emulator import ScipEmulator
from .ultratek import CompactPulser
from .ultratek_emulator import CompactPulserEmulator
from .un0rick import Un0rick
from .un0rick_emulator import Un0rickEmulator

__all__ = ["UTM30LX", "ScipEmulator", "CompactPulser", "CompactPulserEmulator", "Un0rick", "Un0rickEmulator"]
