"""The device side of the CANopen back end: an emulated EPOS2 served as a CANopen slave.

:class:`CanopenEmulatorNode` serves an :class:`~robots.epos2.driver_emulator.Epos2Emulator`
as a ``canopen.LocalNode`` on any python-can bus (e.g. the ``virtual`` one of
:func:`robots.epos2.canopen_link.virtual_network`), with the object dictionary of
:func:`robots.epos2.canopen_link.build_object_dictionary`; it can stream the transmit PDOs
(:data:`robots.epos2.canopen_link.TPDO_MAPS`: TPDO1 statusword + position, TPDO2 velocity)
for :class:`~robots.epos2.canopen_link.PdoStream`.

The SDO frames it answers agree byte for byte with those of a real EPOS2 (read statusword,
write controlword and modes of operation, read device type, the abort 0x06020000 for an
object that does not exist; BURC-Agrobot/epos2-emulator, checked in
``tests/robots/test_epos_vectors.py``).
"""

from __future__ import annotations

import threading

from ultrasound.errors import ParameterError
from ultrasound.validate import positive

from . import objects as od
from .canopen_link import TPDO_MAPS, PdoMapping, build_object_dictionary, canopen_module
from .driver_emulator import SdoAbortCode

__all__ = ["CanopenEmulatorNode"]


class CanopenEmulatorNode:
    """Serve an emulated EPOS2 as a CANopen slave on ``network``.

    Parameters
    ----------
    network : canopen.Network
    emulator : Epos2Emulator
        Its ``node_id`` is the CAN node ID.
    """

    def __init__(self, network, emulator):
        canopen = canopen_module()
        from canopen.sdo.exceptions import SdoAbortedError

        self.emulator = emulator
        self.node = canopen.LocalNode(emulator.node_id, build_object_dictionary())
        network.add_node(self.node)
        self._abort = SdoAbortedError

        def on_read(index, subindex, od=None):
            try:
                return emulator.read(index, subindex)
            except SdoAbortCode as exc:
                raise SdoAbortedError(exc.code) from None

        def on_write(index, subindex, od=None, data=b""):
            o = _def(index, subindex)
            try:
                emulator.write(index, subindex, od_decode(o, data))
            except SdoAbortCode as exc:
                raise SdoAbortedError(exc.code) from None

        def _def(index, subindex):
            o = od.OBJECTS.get((index, subindex))
            if o is None:
                raise SdoAbortedError(od.ABORT["no_subindex"])
            return o

        od_decode = od.decode_value
        self.node.add_read_callback(on_read)
        self.node.add_write_callback(on_write)
        self._tpdo_thread = None
        self._stop = threading.Event()
        self.network = network

    def start_tpdo(self, period: float = 0.01, pdos=TPDO_MAPS) -> None:
        """Transmit the PDOs ``pdos`` (each a :class:`PdoMapping`) every ``period`` s of host time.

        The frames are built with ``can.Message(..., check=True)``, so python-can itself
        refuses one that a CAN bus could not carry.
        """
        import can
        period = positive("period", period, "s")
        pdos = tuple(pdos)
        for p in pdos:
            if not isinstance(p, PdoMapping):
                raise ParameterError(f"pdos: {p!r} is not a PdoMapping (e.g. TPDO1, TPDO2)")
        node = self.emulator.node_id

        def run():
            while not self._stop.wait(period):
                for p in pdos:
                    raw = p.encode([self.emulator.read(*k) for k in p.objects])
                    msg = can.Message(arbitration_id=p.cob_id(node), data=raw, is_extended_id=False, check=True)
                    try:
                        self.network.bus.send(msg)
                    except can.CanError:
                        return
        self._tpdo_thread = threading.Thread(target=run, name="epos2-tpdo", daemon=True)
        self._tpdo_thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._tpdo_thread is not None:
            self._tpdo_thread.join(timeout=2.0)
