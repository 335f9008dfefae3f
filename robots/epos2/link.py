"""The EPOS link contract: how :class:`robots.epos2.driver.Epos2` reaches a controller's objects.

A link moves raw object values of the CiA 301 object dictionary to and from a node:
``read_raw(node_id, index, sub) -> bytes`` (the value, little-endian, at least as long as
the object) and ``write_raw(node_id, index, sub, data)``. A refusal by the controller is
raised as :class:`robots.errors.SdoAbort` carrying the CiA 301 / maxon abort code (its
text from :func:`abort_message`); no answer in time as
:class:`acquisition.errors.TransportTimeout`; a malformed answer as
:class:`acquisition.errors.ProtocolError`. ``close()`` releases the link.

Implemented by :class:`robots.epos2.serial_v2.SerialV2Link` (MAXON SERIAL V2 ReadObject /
WriteObject on a byte transport, EPOS2 or EPOS4 command set) and :class:`robots.epos2.canopen_link.CanopenLink`
(expedited SDO on a ``canopen.Network``); ``Epos2`` runs unchanged on either.

Example
-------
Anything with the three methods is a link (``isinstance`` checks that they exist):

>>> class Loopback:
...     def __init__(self): self.objects = {}
...     def read_raw(self, node_id, index, sub): return self.objects.get((node_id, index, sub), bytes(4))
...     def write_raw(self, node_id, index, sub, data): self.objects[node_id, index, sub] = bytes(data)
...     def close(self): self.objects.clear()
>>> isinstance(Loopback(), Link), abort_message(0x06020000)
(True, '0x06020000 (object does not exist)')
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

__all__ = ["Link", "abort_message"]

_ABORT_TEXT = {
    0x06020000: "object does not exist",
    0x06090011: "subindex does not exist",
    0x06010002: "object is read-only",
    0x06010001: "object is write-only",
    0x06090030: "value range exceeded",
    0x08000022: "not allowed in the present device state",
    0x08000000: "general error",
    0x0F00FFBF: "command illegal (maxon)",
    0x0F00FFC0: "wrong NMT state (maxon)",
    0x0F00FFBE: "password incorrect (maxon)",
    0x0F00FFBC: "not in service mode (maxon)",
    0x0F00FFB9: "node-ID error (maxon)",
    0x05040000: "SDO protocol timed out",
}


def abort_message(code: int) -> str:
    """Human text of a CiA 301 / maxon abort code."""
    return f"0x{code:08X} ({_ABORT_TEXT.get(code, 'unknown abort code')})"



@runtime_checkable
class Link(Protocol):
    """Raw object access to the nodes behind one connection (see the module notes)."""

    def read_raw(self, node_id: int, index: int, sub: int) -> bytes:
        """The raw value of object ``index:sub`` of node ``node_id`` (raises SdoAbort on refusal)."""
        ...

    def write_raw(self, node_id: int, index: int, sub: int, data: bytes) -> None:
        """Write the raw value of object ``index:sub`` of node ``node_id`` (raises SdoAbort on refusal)."""
        ...

    def close(self) -> None:
        """Release the connection."""
        ...
