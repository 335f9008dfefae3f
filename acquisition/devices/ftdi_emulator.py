"""An FTDI chip emulated at the USB level: a pyusb backend for pyftdi, with the boards behind it.

The device side of :mod:`acquisition.devices.ftdi` (the host side: pyftdi URL opening and
the adapters to the drivers' contracts). :class:`FtdiBackend` is a
``usb.backend.IBackend``: pyusb (and pyftdi on top of it) enumerates, opens and talks to
the emulated chips exactly as it does to real ones through libusb. Written from the FTDI
application notes (AN232B-04 data throughput / latency, AN_108 MPSSE command processor,
AN_120 Aliasing VCP baud rates, TN_100 VID/PID and the FT2232H / FT232R data sheets) and
from the requests pyftdi 0.55+ sends (``pyftdi/ftdi.py``, ``spi.py``, ``gpio.py``).

What a chip (:class:`FtdiChip`) does:

* descriptors: device (VID, PID, bcdDevice 0x0700 for the FT2232H, 0x0600 for the
  FT232R), one configuration, one vendor-class interface per port with a bulk IN
  (0x81, 0x83) and a bulk OUT (0x02, 0x04) endpoint (512-byte packets at high speed,
  64 at full speed); string descriptors (manufacturer, product, serial) through the
  standard GET_DESCRIPTOR control request, language 0x0409;
* the vendor control requests: reset / purge (0x00), modem control (0x01), flow
  control (0x02), baud-rate divisor (0x03, decoded to a line rate), data
  characteristics (0x04), modem status (0x05), event and error characters (0x06,
  0x07), latency timer (0x09, 0x0A), bit mode (0x0B: reset, async bit-bang, MPSSE on
  the H chip), read pins (0x0C); any other request stalls (``USBError`` errno 32);
* bulk IN: every max-packet chunk starts with the 2 modem-status bytes (0x01, 0x60:
  transmitter empty); data waiting for the host is released when a packet is full, on
  MPSSE SEND_IMMEDIATE, or when the latency timer (ms) has run out since the oldest
  byte, as AN232B-04 describes; otherwise a read gets the 2 status bytes alone;
* bulk OUT by bit mode: UART (mode 0): bytes go to the port's ``uart`` callable when the
  host's line settings match the device's (rate within 3 %, 8 data bits, no parity,
  1 stop bit), else they count as framing errors and are lost, as on a wire at the
  wrong rate; async bit-bang (mode 1): each byte drives the output pins (the bit-mode
  mask), reported to the port's ``on_pins``; the chip's continuous sampling of the pins
  into the IN FIFO is not emulated (read the pins with request 0x0C); MPSSE (mode 2):
  :class:`MpsseEngine`.
* :meth:`FtdiChip.unplug` (at once or after a number of bytes delivered to the host):
  from then on every request raises ``usb.core.USBError`` errno 19 "No such device (it
  may have been disconnected)", as libusb reports, and the chip leaves the enumeration.

The boards: :func:`un0rick_chip` (an FT2232H: channel A async bit-bang, ADBUS7 to the
FPGA's configuration reset; channel B MPSSE SPI mode 0 to the register and RAM protocol
of :class:`~acquisition.devices.un0rick_emulator.Un0rickEmulator`, BDBUS7 to its logic
reset). The EPOS2's chip is wired in :mod:`robots.epos2.usb_emulator`.
"""

from __future__ import annotations

import abc
import itertools
import threading
import time
from dataclasses import dataclass, field

import usb.backend
import usb.core

from ultrasound.errors import ParameterError

from ..errors import ProtocolError

__all__ = ["FtdiBackend", "FtdiChip", "FtdiPort", "MpsseEngine", "SpiSlave", "Un0rickSpiSlave",
           "un0rick_chip", "ft2232h", "ft232r", "decode_baud_divisor", "FTDI_VID", "MODEM_STATUS"]

FTDI_VID = 0x0403
#: the two status bytes a chip puts in front of every IN packet: B0 bit 0 set (FT2232H /
#: FT232R report 0x01 with the modem inputs low), B1 = THRE | TEMT (transmitter empty)
MODEM_STATUS = bytes((0x01, 0x60))
_ENODEV, _EPIPE, _ETIMEDOUT = 19, 32, 110
_BUS_NUMBERS = itertools.count(0x40)    # every backend gets its own bus: no stale pyftdi cache hit


def _usb_error(text: str, errno: int):
    return usb.core.USBError(text, errno, errno)


class _Desc:
    """A descriptor record: the attributes pyusb copies into its Device / Interface objects."""

    def __init__(self, **fields):
        self.__dict__.update(fields)


def decode_baud_divisor(value: int, index: int, *, h_series: bool) -> float:
    """Line rate (baud) set by an FTDI SET_BAUDRATE request (AN_120; pyftdi ``_convert_baudrate``).

    Parameters
    ----------
    value, index : int
        ``wValue`` and ``wIndex`` of the request. The 17-bit divisor is 14 integer bits
        and a 3-bit fraction code (bits 14..16: eighths 0, 1/2, 1/4, 1/8, 3/8, 5/8, 3/4,
        7/8 for codes 0..7); on the H series ``index``'s high byte carries bits 16.. and
        bit 17 selects the 12 MHz reference (else 3 MHz), its low byte is the port.
    h_series : bool
        FT2232H-type chip (``index`` layout as above) or FT232R-type (``index`` = bits 16..).

    Returns
    -------
    baud : float
        ``8 * ref / div8`` with ``div8`` the divisor in eighths (divisor 0 means 1 and
        1 means 1.5, the chip's two special cases).

    Example
    -------
    >>> decode_baud_divisor(3, 0, h_series=False)          # 1 Mbaud on an FT232R
    1000000.0
    """
    high = (index >> 8) if h_series else index
    div = (int(value) & 0xFFFF) | ((int(high) & 0xFF) << 16)
    ref = 12e6 if (h_series and div & 0x20000) else 3e6
    div &= 0x1FFFF
    eighths = (0, 4, 2, 1, 3, 5, 6, 7)[(div >> 14) & 0x7]    # code -> eighths (inverse of FRAC_DIV_CODE)
    integer = div & 0x3FFF
    if div == 0:
        div8 = 8
    elif div == 1:
        div8 = 12
    else:
        div8 = 8 * integer + eighths
    return 8.0 * ref / div8


class SpiSlave(abc.ABC):
    """What an SPI slave behind :class:`MpsseEngine` implements (all bytes MSB first).

    ``select()`` when /CS falls, ``clock_out(data, sck_hz)`` for bytes the master writes,
    ``clock_in(n, sck_hz) -> bytes`` for bytes the master reads, ``deselect()`` when /CS
    rises; ``sck_hz`` is the clock rate the engine runs at. ``max_sck_hz``: the fastest
    clock the slave takes; ``mode``: its SPI mode.
    """

    max_sck_hz = float("inf")
    mode = 0

    @abc.abstractmethod
    def select(self) -> None:
        """/CS fell."""

    @abc.abstractmethod
    def clock_out(self, data: bytes, sck_hz: float) -> None:
        """The master clocked ``data`` out on MOSI."""

    @abc.abstractmethod
    def clock_in(self, n: int, sck_hz: float) -> bytes:
        """The master clocks ``n`` bytes in: what the slave drives on MISO."""

    @abc.abstractmethod
    def deselect(self) -> None:
        """/CS rose."""


class Un0rickSpiSlave(SpiSlave):
    """The un0rick FPGA's SPI side (spi2csr.v) in front of an :class:`Un0rickEmulator`.

    The 3-byte control word tells the FPGA how many words a read returns; the first
    read clock after it runs the transaction (:meth:`Un0rickEmulator.exchange`) and the
    words are shifted out as they are clocked. A write runs when /CS rises. Everything
    a real FPGA would get wrong (SCK above 8 MHz, a read that clocks a different byte
    count from the control word's, a transaction the protocol rejects) is kept in
    :attr:`errors` (ProtocolError) and answered with 0xFF bytes, as a floating MISO reads.
    """

    max_sck_hz = 8e6
    mode = 0

    def __init__(self, emu):
        self.emu = emu
        self.errors: list[ProtocolError] = []
        self.transactions = 0
        self._mosi, self._miso, self._clocked, self._active = bytearray(), None, 0, False

    def _error(self, text: str) -> None:
        self.errors.append(ProtocolError(f"un0rick SPI: {text}"))

    def select(self) -> None:
        self._mosi, self._miso, self._clocked, self._active = bytearray(), None, 0, True

    def _check_clock(self, sck_hz: float) -> None:
        if sck_hz > self.max_sck_hz:
            self._error(f"SCK {sck_hz / 1e6:.3f} MHz above the FPGA's {self.max_sck_hz / 1e6:.0f} MHz")

    def clock_out(self, data: bytes, sck_hz: float) -> None:
        if not self._active:
            return                        # clocks with /CS high: the FPGA ignores them
        self._check_clock(sck_hz)
        if self._miso is not None:
            self._error("MOSI bytes after the read phase of a transaction")
        self._mosi += data

    def clock_in(self, n: int, sck_hz: float) -> bytes:
        if not self._active:
            return b"\xff" * n
        self._check_clock(sck_hz)
        if self._miso is None:
            if len(self._mosi) != 3 or self._mosi[0] & 0x80:
                self._error(f"read clocked after {len(self._mosi)} MOSI bytes {bytes(self._mosi).hex()} "
                            "(expected a 3-byte read control word)")
                self._miso = b""
            else:
                n_words = ((int.from_bytes(self._mosi, "big") >> 8) & 0x3FFF) + 1
                try:
                    self._miso = bytes(self.emu.exchange(bytes(self._mosi), 2 * n_words))
                    self.transactions += 1
                except ProtocolError as exc:
                    self.errors.append(exc)
                    self._miso = b""
        out = self._miso[self._clocked:self._clocked + n]
        self._clocked += n
        return out + b"\xff" * (n - len(out))

    def deselect(self) -> None:
        if not self._active:
            return
        self._active = False
        if self._miso is not None:
            if self._clocked != len(self._miso):
                self._error(f"read clocked {self._clocked} bytes, the control word asked for {len(self._miso)}")
        elif self._mosi:
            if not self._mosi[0] & 0x80:
                self._error(f"read control word {bytes(self._mosi[:3]).hex()} without read clocks")
                return
            try:
                self.emu.exchange(bytes(self._mosi), 0)
                self.transactions += 1
            except ProtocolError as exc:
                self.errors.append(exc)


#: MPSSE opcodes of AN_108 that this engine does not emulate: it raises on them rather
#: than answering as if it did (anything outside AN_108 gets the chip's 0xFA "bad command")
_AN108_NOT_EMULATED = {0x12, 0x13, 0x1A, 0x1B, 0x22, 0x26, 0x2A, 0x2E, 0x33, 0x36, 0x3B, 0x3E,
                       0x18, 0x19, 0x28, 0x2C, 0x39, 0x3C, 0x30, 0x35, 0x38, 0x3D,
                       0x4A, 0x4B, 0x6A, 0x6B, 0x6E, 0x6F, 0x88, 0x89, 0x8E, 0x8F,
                       0x94, 0x95, 0x9C, 0x9D, 0x9E}


class MpsseEngine:
    """The MPSSE command processor of one port (AN_108), with an SPI slave on its pins.

    Pins (low byte): bit 0 TCK/SCK, bit 1 TDI/MOSI, bit 2 TDO/MISO, bit 3 /CS of the
    slave (the port's ``spi``); the other pins are GPIO (the port's ``on_pins(value,
    direction)`` is called with the low byte whenever SET_BITS_LOW runs). Inputs read 1 (the chip's internal pull-ups)
    unless the slave drives them.

    Emulated commands: 0x10/0x11 (clock bytes out, MSB first, +ve/-ve edge), 0x20/0x24
    (clock bytes in, MSB first, +ve/-ve edge), 0x31/0x34 (both), 0x80/0x82 (set low /
    high pins), 0x81/0x83 (get), 0x84/0x85 (loopback on / off), 0x86 (TCK divisor), 0x87
    (send immediate), 0x8A/0x8B (divide-by-5 off / on), 0x8C/0x8D (3-phase clocking on /
    off), 0x96/0x97 (adaptive clocking on / off). A byte that is no AN_108 opcode is
    answered 0xFA and the byte (the chip's "bad command" reply); the other AN_108
    opcodes (bit-wise and LSB-first shifts, JTAG TMS, wait-on-GPIO, clock-only) raise
    :class:`ProtocolError`, since no device here is wired to them.
    """

    SCK, MOSI, MISO, CS = 0x01, 0x02, 0x04, 0x08

    def __init__(self, port: "FtdiPort"):
        self.port = port
        self.reset()

    @property
    def slave(self) -> SpiSlave | None:
        """The SPI slave on the pins (the port's ``spi``)."""
        return self.port.spi

    @property
    def on_pins(self):
        """The board's pin callback (the port's ``on_pins``)."""
        return self.port.on_pins

    def reset(self) -> None:
        """State on entering MPSSE mode: all pins inputs, TCK divisor 0xFFFF, /5 on."""
        self.low, self.low_dir, self.high, self.high_dir = 0, 0, 0, 0
        self.divisor, self.div5, self.three_phase, self.adaptive, self.loopback = 0xFFFF, True, False, False, False
        self._buf = bytearray()
        self._selected = False
        self.bad_commands = 0
        self.commands = 0

    @property
    def sck_hz(self) -> float:
        """The TCK/SCK rate: 6 MHz (or 30 MHz with /5 off) / (1 + divisor); 2/3 of it with 3-phase."""
        f = (6e6 if self.div5 else 30e6) / (1 + self.divisor)
        return f * 2 / 3 if self.three_phase else f

    def _pins_low(self) -> int:
        return (self.low & self.low_dir) | (~self.low_dir & 0xFF)

    def _set_low(self, value: int, direction: int) -> None:
        self.low, self.low_dir = value & 0xFF, direction & 0xFF
        cs_low = bool(self.low_dir & self.CS) and not (self.low & self.CS)
        if self.slave is not None and cs_low != self._selected:
            self._selected = cs_low
            if cs_low:
                if (self.low & self.SCK) and self.slave.mode in (0, 1):
                    raise ProtocolError("MPSSE: /CS fell with SCK idle high; the slave expects SPI mode "
                                        f"{self.slave.mode} (SCK idle low)")
                self.slave.select()
            else:
                self.slave.deselect()
        if self.on_pins is not None:
            self.on_pins(self.low, self.low_dir)

    def feed(self, data: bytes) -> None:
        """Run the commands in ``data`` (a command may be split across USB writes)."""
        self._buf += data
        buf = self._buf
        i = 0
        while i < len(buf):
            op = buf[i]
            need = self._length(op, buf, i)
            if need is None or i + need > len(buf):
                break
            self._run(op, bytes(buf[i + 1:i + need]))
            self.commands += 1
            i += need
        del buf[:i]

    @staticmethod
    def _length(op: int, buf, i: int):
        if op in (0x10, 0x11, 0x31, 0x34):
            if i + 3 > len(buf):
                return None
            return 3 + int.from_bytes(buf[i + 1:i + 3], "little") + 1
        if op in (0x20, 0x24, 0x86):
            return 3
        if op in (0x80, 0x82):
            return 3
        return 1

    def _run(self, op: int, args: bytes) -> None:
        out = self.port.to_host
        if op in (0x10, 0x11):
            if op == 0x10 and self.slave is not None and self.slave.mode == 0 and self._selected:
                raise ProtocolError("MPSSE: data clocked out on the rising edge (0x10); an SPI mode 0 slave "
                                    "samples there, so the master must change MOSI on the falling edge (0x11)")
            if self.slave is not None:
                self.slave.clock_out(args[2:], self.sck_hz)
        elif op in (0x20, 0x24):
            n = int.from_bytes(args[:2], "little") + 1
            if self.loopback:
                out(bytes([0xFF if self.low & self.MOSI else 0x00]) * n)
            elif self.slave is not None:
                out(self.slave.clock_in(n, self.sck_hz))
            else:
                out(b"\xff" * n)                      # MISO pulled up, nothing drives it
        elif op in (0x31, 0x34):
            data = args[2:]
            if self.loopback:
                out(data)
            elif self.slave is not None:
                self.slave.clock_out(data, self.sck_hz)
                out(self.slave.clock_in(len(data), self.sck_hz))
            else:
                out(b"\xff" * len(data))
        elif op == 0x80:
            self._set_low(args[0], args[1])
        elif op == 0x82:
            self.high, self.high_dir = args[0], args[1]
        elif op == 0x81:
            out(bytes([self._pins_low()]))
        elif op == 0x83:
            out(bytes([(self.high & self.high_dir) | (~self.high_dir & 0xFF)]))
        elif op in (0x84, 0x85):
            self.loopback = op == 0x84
        elif op == 0x86:
            self.divisor = int.from_bytes(args[:2], "little")
        elif op == 0x87:
            self.port.send_immediate()
        elif op in (0x8A, 0x8B):
            self.div5 = op == 0x8B
        elif op in (0x8C, 0x8D):
            self.three_phase = op == 0x8C
        elif op in (0x96, 0x97):
            self.adaptive = op == 0x96
        elif op in _AN108_NOT_EMULATED:
            raise ProtocolError(f"MPSSE opcode 0x{op:02x} is not emulated")
        else:
            self.bad_commands += 1
            out(bytes([0xFA, op]))


@dataclass
class FtdiPort:
    """One port (interface) of an emulated chip and its line / mode state.

    Attributes
    ----------
    uart : callable or None
        ``uart(bytes) -> bytes``: the device on the UART pins; gets what the host writes
        in UART mode, returns its answer (put in the IN FIFO).
    on_pins : callable or None
        ``on_pins(value, direction)``: the board wired to the pins in bit-bang or MPSSE mode.
    spi : SpiSlave or None
        The SPI slave on the MPSSE pins.
    device_baud : float
        The line rate the device on the UART pins runs at (bits 8N1).
    """

    chip: "FtdiChip"
    number: int
    uart: object = None
    on_pins: object = None
    spi: SpiSlave | None = None
    device_baud: float = 1e6
    baud: float = 9600.0
    line: tuple = (8, "N", 1)
    flow: int = 0
    modem_ctrl: int = 0
    latency_ms: int = 16
    bitmode: int = 0
    bitmask: int = 0
    pins: int = 0xFF
    event_char: int = 0
    error_char: int = 0
    framing_errors: int = 0
    _pending: bytearray = field(default_factory=bytearray)
    _pending_t: float = 0.0
    _ready: bytearray = field(default_factory=bytearray)

    def __post_init__(self):
        self.mpsse = MpsseEngine(self)

    # -- the IN FIFO
    def to_host(self, data: bytes) -> None:
        if data:
            if not self._pending:
                self._pending_t = time.monotonic()
            self._pending += data

    def send_immediate(self) -> None:
        self._ready += self._pending
        self._pending.clear()

    def purge_in(self) -> None:
        self._pending.clear()
        self._ready.clear()

    def read_in(self, size: int, packet: int) -> bytes:
        """One bulk IN transfer of at most ``size`` bytes: packets of ``packet`` bytes, 2 status bytes each."""
        payload = packet - 2
        if len(self._pending) >= payload or (self._pending and
                                             time.monotonic() - self._pending_t >= self.latency_ms / 1e3):
            self.send_immediate()
        n_packets = max(1, size // packet)
        out = bytearray()
        for _ in range(n_packets):
            if out and not self._ready:
                break
            chunk = bytes(self._ready[:payload])
            del self._ready[:payload]
            out += MODEM_STATUS + chunk
            self.chip._delivered(len(chunk))
            if len(chunk) < payload:
                break
        return bytes(out)

    # -- the OUT endpoint
    def from_host(self, data: bytes) -> None:
        if self.bitmode == 0x02:
            self.mpsse.feed(data)
        elif self.bitmode == 0x01:
            for b in data:
                self.pins = (b & self.bitmask) | (self.pins & ~self.bitmask & 0xFF)
                if self.on_pins is not None:
                    self.on_pins(self.pins, self.bitmask)
        elif self.bitmode == 0x00:
            ok = abs(self.baud / self.device_baud - 1.0) <= 0.03 and self.line == (8, "N", 1)
            if not ok or self.uart is None:
                self.framing_errors += len(data)
                return
            self.to_host(self.uart(bytes(data)) or b"")


class FtdiChip:
    """An emulated FTDI chip: descriptors, ports and the requests of the module notes.

    Parameters
    ----------
    pid : int
        USB product ID (0x6010 FT2232H, 0x6001 FT232R, or a vendor's own such as 0xA8B0).
    bcd_device : int
        0x0700 (FT2232H, two ports, MPSSE, 512-byte packets) or 0x0600 (FT232R, one port).
    product, manufacturer, serial : str
        The string descriptors (``serial=None``: no serial number string, index 0).
    n_ports : int
        Ports (interfaces): 2 for the FT2232H, 1 for the FT232R.
    vid : int
        USB vendor ID (0x0403, FTDI).
    """

    CHIPS = {0x0700: ("ft2232h", 2, 512), 0x0600: ("ft232r", 1, 64)}

    def __init__(self, pid: int, bcd_device: int, *, product: str, manufacturer: str = "FTDI",
                 serial: str | None = None, n_ports: int | None = None, vid: int = FTDI_VID):
        if bcd_device not in self.CHIPS:
            raise ParameterError(f"bcd_device = 0x{bcd_device:04x} must be one of "
                                 f"{', '.join(f'0x{k:04x}' for k in self.CHIPS)} (FT2232H, FT232R)")
        if not 0 <= int(pid) <= 0xFFFF or not 0 <= int(vid) <= 0xFFFF:
            raise ParameterError(f"vid = {vid}, pid = {pid} must be in [0, 0xffff]")
        name, ports, packet = self.CHIPS[bcd_device]
        n_ports = ports if n_ports is None else int(n_ports)
        if n_ports != ports:
            raise ParameterError(f"n_ports = {n_ports}: an {name} has {ports}")
        self.vid, self.pid, self.bcd_device, self.name = int(vid), int(pid), bcd_device, name
        self.packet = packet
        self.h_series = bcd_device == 0x0700
        self.strings = {1: manufacturer, 2: product}
        if serial is not None:
            self.strings[3] = serial
        self.ports = [FtdiPort(self, k + 1) for k in range(n_ports)]
        self.lock = threading.RLock()
        self.plugged = True
        self.bus, self.address = None, None
        self._unplug_after = None
        self.configuration = 1          # configured by the host OS at enumeration, as Linux does
        self.claimed = set()

    # -- fault injection
    def unplug(self, after_bytes: int = 0) -> None:
        """Pull the cable now, or once ``after_bytes`` more data bytes have gone to the host
        (the bulk IN transfer that crosses the count fails: an unplug mid-transfer)."""
        if int(after_bytes) < 0:
            raise ParameterError(f"after_bytes = {after_bytes} must be >= 0")
        with self.lock:
            if after_bytes == 0:
                self.plugged = False
            else:
                self._unplug_after = int(after_bytes)

    def _delivered(self, n: int) -> None:
        if self._unplug_after is not None:
            self._unplug_after -= n
            if self._unplug_after <= 0:
                self.plugged = False
                self._unplug_after = None
                raise _usb_error("No such device (it may have been disconnected)", _ENODEV)

    def check(self) -> None:
        if not self.plugged:
            raise _usb_error("No such device (it may have been disconnected)", _ENODEV)

    # -- descriptors
    def device_descriptor(self) -> _Desc:
        return _Desc(bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0, bDeviceSubClass=0,
                     bDeviceProtocol=0, bMaxPacketSize0=64, idVendor=self.vid, idProduct=self.pid,
                     bcdDevice=self.bcd_device, iManufacturer=1, iProduct=2,
                     iSerialNumber=3 if 3 in self.strings else 0, bNumConfigurations=1,
                     address=self.address, bus=self.bus, port_number=self.address, port_numbers=(self.address,),
                     speed=3 if self.h_series else 2)     # pyusb: 3 SPEED_HIGH, 2 SPEED_FULL

    def config_descriptor(self) -> _Desc:
        n = len(self.ports)
        return _Desc(bLength=9, bDescriptorType=2, wTotalLength=9 + n * (9 + 7 + 7), bNumInterfaces=n,
                     bConfigurationValue=1, iConfiguration=0, bmAttributes=0x80, bMaxPower=50,
                     extra_descriptors=[])

    def interface_descriptor(self, intf: int) -> _Desc:
        return _Desc(bLength=9, bDescriptorType=4, bInterfaceNumber=intf, bAlternateSetting=0, bNumEndpoints=2,
                     bInterfaceClass=0xFF, bInterfaceSubClass=0xFF, bInterfaceProtocol=0xFF, iInterface=2,
                     extra_descriptors=[])

    def endpoint_descriptor(self, intf: int, ep: int) -> _Desc:
        addr = (0x81 + 2 * intf) if ep == 0 else (0x02 + 2 * intf)
        return _Desc(bLength=7, bDescriptorType=5, bEndpointAddress=addr, bmAttributes=0x02,
                     wMaxPacketSize=self.packet, bInterval=0, bRefresh=0, bSynchAddress=0, extra_descriptors=[])

    def string_descriptor(self, index: int, langid: int) -> bytes:
        if index == 0:
            return bytes((4, 3)) + (0x0409).to_bytes(2, "little")
        if index not in self.strings or langid != 0x0409:
            raise _usb_error("Pipe error", _EPIPE)
        text = self.strings[index].encode("utf-16-le")
        return bytes((2 + len(text), 3)) + text

    # -- requests
    def _port(self, windex: int) -> FtdiPort:
        if len(self.ports) == 1:
            return self.ports[0]
        k = (windex & 0xFF) or 1
        if not 1 <= k <= len(self.ports):
            raise _usb_error("Pipe error", _EPIPE)
        return self.ports[k - 1]

    def control(self, rtype: int, req: int, value: int, index: int, data, length: int) -> bytes | int:
        """A control transfer: returns the IN data, or the OUT byte count."""
        with self.lock:
            self.check()
            if rtype == 0x80 and req == 6:                     # standard GET_DESCRIPTOR
                if value >> 8 != 3:
                    raise _usb_error("Pipe error", _EPIPE)
                return self.string_descriptor(value & 0xFF, index)[:length]
            if rtype == 0x40:
                return self._vendor_out(req, value, index, bytes(data or b""))
            if rtype == 0xC0:
                return self._vendor_in(req, index, length)
            raise _usb_error("Pipe error", _EPIPE)

    def _vendor_out(self, req: int, value: int, index: int, data: bytes) -> int:
        if req == 0x02:                                        # flow control: port in the low byte of wIndex
            port = self._port(index & 0xFF)
            port.flow = index & 0xFF00
            return len(data)
        port = self.ports[0] if (req == 0x03 and not self.h_series) else self._port(index)
        if req == 0x00:
            # 0 resets the port (both buffers); 1 drops data the host sent that the chip has not
            # sent on yet, 2 drops data waiting for the host (libftdi 1.5 ftdi_tcoflush /
            # ftdi_tciflush: the older names "purge RX / TX", which pyftdi keeps, are swapped).
            # Bytes from the host are handled as they arrive here, so 1 finds nothing to drop.
            if value in (0, 2):
                port.purge_in()
            elif value != 1:
                raise _usb_error("Pipe error", _EPIPE)
        elif req == 0x01:
            mask = value >> 8
            port.modem_ctrl = (port.modem_ctrl & ~mask) | (value & mask & 0xFF)
        elif req == 0x03:
            port.baud = decode_baud_divisor(value, index, h_series=self.h_series)
        elif req == 0x04:
            bits, parity, stop = value & 0x0F, (value >> 8) & 0x7, (value >> 11) & 0x3
            port.line = (bits, "NOEMS"[parity] if parity < 5 else "?", (1, 1.5, 2, 0)[stop])
        elif req == 0x06:
            port.event_char = value
        elif req == 0x07:
            port.error_char = value
        elif req == 0x09:
            if not 1 <= (value & 0xFF) <= 255:
                raise _usb_error("Pipe error", _EPIPE)
            port.latency_ms = value & 0xFF
        elif req == 0x0B:
            mode, mask = (value >> 8) & 0xFF, value & 0xFF
            if mode not in (0x00, 0x01, 0x02) or (mode == 0x02 and not self.h_series):
                raise _usb_error("Pipe error", _EPIPE)
            if mode == 0x02 and port.bitmode != 0x02:
                port.mpsse.reset()
            port.bitmode, port.bitmask = mode, mask
        else:
            raise _usb_error("Pipe error", _EPIPE)
        return len(data)

    def _vendor_in(self, req: int, index: int, length: int) -> bytes:
        port = self._port(index)
        if req == 0x05:
            return MODEM_STATUS[:length]
        if req == 0x0A:
            return bytes([port.latency_ms])[:length]
        if req == 0x0C:
            if port.bitmode == 0x02:
                return bytes([port.mpsse._pins_low()])[:length]
            return bytes([(port.pins & port.bitmask) | (~port.bitmask & 0xFF)])[:length]
        raise _usb_error("Pipe error", _EPIPE)

    def bulk_out(self, ep: int, data: bytes) -> int:
        with self.lock:
            self.check()
            port = self._endpoint_port(ep, out=True)
            port.from_host(bytes(data))
            return len(data)

    def bulk_in(self, ep: int, size: int) -> bytes:
        with self.lock:
            self.check()
            return self._endpoint_port(ep, out=False).read_in(size, self.packet)

    def _endpoint_port(self, ep: int, *, out: bool) -> FtdiPort:
        k = ((ep & 0x7F) - (2 if out else 1)) // 2
        if bool(ep & 0x80) == out or not 0 <= k < len(self.ports):
            raise _usb_error("Pipe error", _EPIPE)
        if k not in self.claimed:
            raise _usb_error("Resource busy (interface not claimed)", 16)
        return self.ports[k]


def ft2232h(*, product: str = "Dual RS232-HS", serial: str | None = None, pid: int = 0x6010) -> FtdiChip:
    """An FT2232H (two MPSSE-capable ports, high speed)."""
    return FtdiChip(pid, 0x0700, product=product, serial=serial)


def ft232r(*, pid: int = 0x6001, product: str = "FT232R USB UART", manufacturer: str = "FTDI",
           serial: str | None = None) -> FtdiChip:
    """An FT232R-type chip (one UART port, full speed, 64-byte packets)."""
    return FtdiChip(pid, 0x0600, product=product, manufacturer=manufacturer, serial=serial)


def un0rick_chip(emu, *, serial: str | None = None) -> FtdiChip:
    """The un0rick's FT2232H wired to an :class:`~acquisition.devices.un0rick_emulator.Un0rickEmulator`.

    Channel A (interface 1): ADBUS7 drives ``emu.config_gpio`` (the active-low configuration
    reset) whenever it is an output. Channel B (interface 2): MPSSE SPI mode 0 to
    :class:`Un0rickSpiSlave` (``chip.ports[1].spi``; its ``errors`` list what the FPGA
    would have got wrong), BDBUS7 drives ``emu.logic_gpio`` (the active-high logic reset).
    Pins configured as inputs leave the reset lines as they are.
    """
    chip = ft2232h(serial=serial)

    def line(target):
        def on_pins(value, direction):
            if direction & 0x80:
                level = value & 0x80
                if level != (target.value & 0x80):
                    target.write(level)
        return on_pins

    a, b = chip.ports
    a.on_pins = line(emu.config_gpio)
    b.on_pins = line(emu.logic_gpio)
    b.spi = Un0rickSpiSlave(emu)
    return chip


class FtdiBackend(usb.backend.IBackend):
    """A pyusb backend (``usb.backend.IBackend``) serving emulated FTDI chips.

    Parameters
    ----------
    chips : sequence of FtdiChip
        Plugged in at creation (more with :meth:`plug`); each gets this backend's bus
        number (unique per backend, so caches keyed by bus and address never mix two
        backends) and the next address.

    Example
    -------
    >>> import usb.core
    >>> be = FtdiBackend([ft232r(pid=0xA8B0, product="EPOS2")])
    >>> dev = usb.core.find(idVendor=0x0403, idProduct=0xA8B0, backend=be)
    >>> hex(dev.bcdDevice), dev.product
    ('0x600', 'EPOS2')
    """

    def __init__(self, chips=()):
        self.bus = next(_BUS_NUMBERS)
        self.chips: list[FtdiChip] = []
        self._addresses = itertools.count(1)
        for c in chips:
            self.plug(c)

    def plug(self, chip: FtdiChip) -> FtdiChip:
        """Connect ``chip`` (it enumerates from now on)."""
        chip.bus, chip.address = self.bus, next(self._addresses)
        chip.plugged = True
        self.chips.append(chip)
        return chip

    # -- IBackend
    def enumerate_devices(self):
        return [c for c in self.chips if c.plugged]

    def get_parent(self, dev):
        return None

    def get_device_descriptor(self, dev):
        return dev.device_descriptor()

    def get_configuration_descriptor(self, dev, config):
        if config != 0:
            raise IndexError(f"configuration index {config} (the chip has one)")
        return dev.config_descriptor()

    def get_interface_descriptor(self, dev, intf, alt, config):
        if config != 0 or alt != 0 or not 0 <= intf < len(dev.ports):
            raise IndexError(f"interface {intf} alt {alt} of configuration {config}")
        return dev.interface_descriptor(intf)

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        if not 0 <= ep < 2:
            raise IndexError(f"endpoint index {ep}")
        self.get_interface_descriptor(dev, intf, alt, config)
        return dev.endpoint_descriptor(intf, ep)

    def open_device(self, dev):
        dev.check()
        return dev

    def close_device(self, dev_handle):
        dev_handle.claimed.clear()

    def set_configuration(self, dev_handle, config_value):
        dev_handle.check()
        if config_value not in (0, 1):
            raise _usb_error("Invalid parameter", 22)
        dev_handle.configuration = config_value

    def get_configuration(self, dev_handle):
        dev_handle.check()
        return dev_handle.configuration

    def set_interface_altsetting(self, dev_handle, intf, altsetting):
        dev_handle.check()
        if altsetting != 0:
            raise _usb_error("Invalid parameter", 22)

    def claim_interface(self, dev_handle, intf):
        dev_handle.check()
        dev_handle.claimed.add(int(intf))

    def release_interface(self, dev_handle, intf):
        dev_handle.claimed.discard(int(intf))

    def bulk_write(self, dev_handle, ep, intf, data, timeout):
        return dev_handle.bulk_out(ep, bytes(data))

    def bulk_read(self, dev_handle, ep, intf, buff, timeout):
        data = dev_handle.bulk_in(ep, len(buff))
        buff[:len(data)] = type(buff)(buff.typecode, data) if hasattr(buff, "typecode") else data
        return len(data)

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        if bmRequestType & 0x80:
            got = dev_handle.control(bmRequestType, bRequest, wValue, wIndex, None, len(data))
            data[:len(got)] = type(data)(data.typecode, got) if hasattr(data, "typecode") else got
            return len(got)
        return dev_handle.control(bmRequestType, bRequest, wValue, wIndex, data, 0)

    def clear_halt(self, dev_handle, ep):
        dev_handle.check()

    def reset_device(self, dev_handle):
        dev_handle.check()
