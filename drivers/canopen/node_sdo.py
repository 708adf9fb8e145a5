"""One CANopen node's SDO client as the sensor drivers use it: typed reads and writes whose errors
name the node and the object (INSTRUMENTS.md §0), the 0x1000 ping, and the CiA 301 identity
objects (0x1018, 0x1008–0x100A) for `rig devices`.

A part (issue 30): a sensor driver owns one, constructed with the node, its id and the sensor's label, and
hands it to the parts that talk to the node (:class:`~drivers.canopen.tpdo_setup.TpdoSetup`).
"""

from __future__ import annotations

import logging
import struct
from typing import Literal

import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.canopen.codes import _ABSENT, PROFILES, VENDORS
from drivers.canopen.sensor_types import SdoAbort, SensorIdentity
from drivers.core.errors import InstrumentTimeout, ProtocolError

# canopen logs an error line for every SDO request it gives up on ("Transfer aborted by client"):
# the driver raises a typed error for it that names the node and the object, so the line is noise
logging.getLogger("canopen.sdo.client").setLevel(logging.CRITICAL)

_IDENTITY_SUBS: tuple[tuple[Literal["vendor", "product", "revision", "serial"], int], ...] = (
    ("vendor", 1),
    ("product", 2),
    ("revision", 3),
    ("serial", 4),
)  # 0x1018's subindices
_NAME_OBJECTS: tuple[
    tuple[Literal["device_name", "hardware_version", "software_version"], int], ...
] = (("device_name", 0x1008), ("hardware_version", 0x1009), ("software_version", 0x100A))


class NodeSdo:
    """Typed SDO access to one node: SdoAbort (with the abort code's meaning) or InstrumentTimeout,
    each naming ``label`` and the object; ProtocolError on a reply too short for its type."""

    def __init__(self, node: canopen.RemoteNode, node_id: int, label: str) -> None:
        self.node, self.node_id, self.label = node, node_id, label

    def _upload(self, index: int, sub: int) -> bytes:
        what = f"SDO read 0x{index:04X}:{sub:02X}"
        try:
            return bytes(self.node.sdo.upload(index, sub))
        except SdoAbortedError as e:
            raise SdoAbort(self.label, what, self.node_id, index, sub, e.code) from e
        except SdoCommunicationError as e:
            raise InstrumentTimeout(
                self.label, what, f"no SDO answer from node 0x{self.node_id:02X} ({e})"
            ) from e

    def read(self, index: int, sub: int, fmt: str) -> int | float:
        """One typed SDO read (struct code ``fmt``); ProtocolError on a short reply."""
        data = self._upload(index, sub)
        size = struct.calcsize("<" + fmt)
        if len(data) < size:
            raise ProtocolError(
                self.label,
                f"SDO read 0x{index:04X}:{sub:02X}",
                f"{len(data)} bytes, expected {size}",
                data,
            )
        return struct.unpack_from("<" + fmt, data)[0]

    def try_read(self, index: int, sub: int, fmt: str) -> int | float | None:
        """Like ``read``; None when the node has no such object (abort 0x06020000 / 0x06090011)."""
        try:
            return self.read(index, sub, fmt)
        except SdoAbort as e:
            if e.code in _ABSENT:
                return None
            raise

    def read_string(self, index: int, sub: int = 0) -> str | None:
        """A VISIBLE_STRING object, NULs stripped; None when the node has no such object."""
        try:
            data = self._upload(index, sub)
        except SdoAbort as e:
            if e.code in _ABSENT:
                return None
            raise
        return data.rstrip(b"\0").decode("latin-1")

    def write(self, index: int, sub: int, fmt: str, value: int) -> None:
        """One typed expedited SDO write."""
        what = f"SDO write 0x{index:04X}:{sub:02X} = 0x{value & 0xFFFFFFFF:X}"
        try:
            self.node.sdo.download(index, sub, struct.pack("<" + fmt, value))
        except SdoAbortedError as e:
            raise SdoAbort(self.label, what, self.node_id, index, sub, e.code) from e
        except SdoCommunicationError as e:
            raise InstrumentTimeout(
                self.label, what, f"no SDO answer from node 0x{self.node_id:02X} ({e})"
            ) from e

    def ping(self, attempts: int = 3) -> int:
        """SDO read of 0x1000 (device type), up to ``attempts`` times; returns it."""
        timeout = self.node.sdo.RESPONSE_TIMEOUT
        what = "SDO read 0x1000:00 (device type)"
        for _ in range(max(1, attempts)):
            try:
                data = self.node.sdo.upload(0x1000, 0)
            except SdoCommunicationError:
                continue
            except SdoAbortedError as e:
                raise SdoAbort(self.label, what, self.node_id, 0x1000, 0, e.code) from e
            if len(data) < 4:
                raise ProtocolError(self.label, what, f"{len(data)} bytes, expected 4", bytes(data))
            return int(struct.unpack_from("<I", data)[0])
        raise InstrumentTimeout(
            self.label,
            what,
            f"node 0x{self.node_id:02X} did not answer {max(1, attempts)} SDO "
            f"request(s) of {timeout:g} s each",
        )

    def identity(self) -> SensorIdentity:
        """The node's CiA 301 identity where it has the objects: 0x1000 (device type and its
        profile), 0x1018 sub 1–4 (vendor named where known), 0x1008–0x100A."""
        out: SensorIdentity = {}
        dt = self.try_read(0x1000, 0, "I")
        if dt is not None:
            out["device_type"] = f"0x{int(dt):08X}"
            out["profile"] = PROFILES.get(int(dt) & 0xFFFF, f"0x{int(dt) & 0xFFFF:04X}")
        for key, sub in _IDENTITY_SUBS:
            v = self.try_read(0x1018, sub, "I")
            if v is not None:
                out[key] = int(v)
        vendor = out.get("vendor")
        if isinstance(vendor, int) and vendor in VENDORS:
            out["vendor_name"] = VENDORS[vendor]
        for name_key, index in _NAME_OBJECTS:
            s = self.read_string(index)
            if s is not None:
                out[name_key] = s
        return out


__all__ = ["NodeSdo"]
