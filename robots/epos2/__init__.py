"""Maxon EPOS2 motor controllers: MAXON SERIAL V2 codec, CiA 402 object dictionary and
state machine, an emulator (first-order motor + encoder) and one driver API over the
serial and CANopen back ends.

One rule, as in :mod:`acquisition.devices`: ``<name>.py`` is the host side, ``<name>_emulator.py``
beside it the device side speaking the same protocol (it uses the host module's codec; the
host side never imports its emulator).

=====================  ===================================================  ==========================================
module                 host side                                            device side (``<name>_emulator``)
=====================  ===================================================  ==========================================
``driver``             :class:`Epos2` (CiA 402 control over a link)         :class:`Epos2Emulator` (dictionary, state
                                                                            machine, profile generator, motor)
``serial_v2``          MAXON SERIAL V2 codec, EPOS2 (default) and EPOS4     :class:`SerialGateway` (nodes on a transport,
                       command sets, :class:`SerialV2Link`                  one command set)
``canopen_link``       :class:`CanopenLink` (SDO), :class:`PdoStream`,      :class:`CanopenEmulatorNode` (CANopen slave)
                       TPDO1 / TPDO2 mappings (64 bits at most)
``usb``                :func:`open_epos2_usb` (a :class:`SerialV2Link` on  :func:`epos2_usb_chip` (an emulated FTDI
                       the USB port through pyftdi)                         UART chip in front of a gateway)
=====================  ===================================================  ==========================================

``link`` holds the link contract (:class:`robots.epos2.link.Link`, a Protocol: ``read_raw``,
``write_raw``, ``close``) that both links implement and :class:`Epos2` talks through, and the
abort-code texts; ``objects`` the object dictionary shared by both sides.
"""
