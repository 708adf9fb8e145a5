"""A scripted CANopen peer for driver tests: SDO server(s) on python-can's ``virtual`` bus.

This is a *recording*, not a simulation: each node is a dictionary of object values (the factory
defaults a product's manual gives, INSTRUMENTS.md §3–§5) answered over SDO, with no physics and no
SYNC logic. The master under test (drivers/canopen/sensors.py) talks to it through a real
``canopen.Network`` on the same virtual channel, so every request crosses python-can exactly as it
would cross a CAN interface (NOTES.md "CAN": the virtual bus works between threads of one process).

What it does (INSTRUMENTS.md §0):

* SDO server at 0x600+id → 0x580+id: expedited upload (≤ 4 bytes), segmented upload (strings,
  toggle bit checked), expedited download with or without size; a client abort is accepted silently.
  Segmented/block download is answered with abort 0x05040001 (the drivers never need it).
* Abort codes: 0x06020000 unknown object, 0x06090011 unknown sub-index, 0x06010002 write to a
  read-only object or to a fixed mapping, 0x06010001 read of a write-only object, 0x06070010 length
  mismatch, 0x06090030 value range (0x1019 = 1 or > 240; changing the COB-ID of a valid PDO),
  0x06040041 mapping a non-mappable/unknown object, 0x06040042 more than 64 mapped bits,
  0x08000022 mapping writes outside PRE-OPERATIONAL on a PRE-OP-only device (WIKA, §4) and mapping
  writes while the PDO is valid or the entry count is not 0 (the CiA 301 order of §0 **[I]**: the
  abort code used for the latter is **[A]**).
* NMT commands on 0x000 change the node's state (boot state PRE-OPERATIONAL, 0x7F).
* Records every SDO write in order (``writes``, aborted ones with their code) and every read.
* Emits TPDO frames built from the node's *current* mapping and object values (``send_tpdo``;
  DLC = sum of the mapped lengths), EMCY frames (``send_emcy``, always 8 bytes) and raw frames.

Product presets at the bottom (``danfoss_dst_p92c`` …) encode the manuals' factory defaults; every
value that the manuals do not give is marked **[A]** where it is set.
"""

from __future__ import annotations

import struct
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Literal, Self

import can

Access = Literal["ro", "rw", "wo", "const"]
Value = int | float | str | bytes

#: struct codes of the CANopen basic types used here ("s" = VISIBLE_STRING, variable length)
_FMT_SIZE = {"B": 1, "b": 1, "?": 1, "H": 2, "h": 2, "I": 4, "i": 4, "f": 4, "s": 0}

PRE_OPERATIONAL, OPERATIONAL, STOPPED = 0x7F, 0x05, 0x04
PDO_NOT_VALID, RTR_NOT_ALLOWED = 1 << 31, 1 << 30

# SDO abort codes (INSTRUMENTS.md §0)
ABORT_UNKNOWN_COMMAND = 0x05040001
ABORT_TOGGLE = 0x05030000
ABORT_WRITE_ONLY = 0x06010001
ABORT_READ_ONLY = 0x06010002
ABORT_NO_OBJECT = 0x06020000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_LENGTH = 0x06070010
ABORT_NO_SUBINDEX = 0x06090011
ABORT_VALUE_RANGE = 0x06090030
ABORT_DEVICE_STATE = 0x08000022


@dataclass
class Obj:
    """One object-dictionary entry of a scripted node: type (struct code), value, access, mappable."""

    fmt: str
    value: Value
    access: Access = "rw"
    pdo: bool = False

    def encode(self) -> bytes:
        if self.fmt == "s":
            return (
                self.value if isinstance(self.value, bytes) else str(self.value).encode("latin-1")
            )
        return struct.pack("<" + self.fmt, self.value)

    def decode(self, data: bytes) -> Value:
        if self.fmt == "s":
            return data.decode("latin-1")
        return struct.unpack("<" + self.fmt, data)[0]

    @property
    def size(self) -> int:
        return _FMT_SIZE[self.fmt]


def u8(v: int, access: Access = "rw", pdo: bool = False) -> Obj:
    return Obj("B", v, access, pdo)


def u16(v: int, access: Access = "rw", pdo: bool = False) -> Obj:
    return Obj("H", v, access, pdo)


def u32(v: int, access: Access = "rw", pdo: bool = False) -> Obj:
    return Obj("I", v, access, pdo)


def i16(v: int, access: Access = "ro", pdo: bool = True) -> Obj:
    return Obj("h", v, access, pdo)


def i32(v: int, access: Access = "ro", pdo: bool = True) -> Obj:
    return Obj("i", v, access, pdo)


def f32(v: float, access: Access = "ro", pdo: bool = True) -> Obj:
    return Obj("f", v, access, pdo)


def boolean(v: bool, access: Access = "rw") -> Obj:
    return Obj("?", v, access, False)


def string(v: str, access: Access = "const") -> Obj:
    return Obj("s", v, access, False)


@dataclass(frozen=True)
class SdoWrite:
    """One SDO download request as received: node, object, data bytes, abort code (None = accepted)."""

    node_id: int
    index: int
    subindex: int
    data: bytes
    abort: int | None

    @property
    def value(self) -> int:
        """The written bytes as a little-endian unsigned integer."""
        return int.from_bytes(self.data, "little")


WriteHook = Callable[["MockNode", int, int, bytes], int | None]


@dataclass
class MockNode:
    """A scripted node: object values keyed by (index, sub-index), plus the product's write rules.

    ``fixed_mapping``: every write to a PDO mapping object aborts 0x06010002 (JUMO, §4).
    ``mapping_preop_only``: mapping writes outside PRE-OPERATIONAL abort 0x08000022 (WIKA, §4).
    ``on_write``: an extra product rule, returning an abort code or None.
    ``ignored``: objects whose writes are acknowledged but not applied (a misbehaving device).
    """

    node_id: int
    objects: dict[tuple[int, int], Obj]
    product: str = ""
    fixed_mapping: bool = False
    mapping_preop_only: bool = False
    on_write: WriteHook | None = None
    ignored: set[tuple[int, int]] = field(default_factory=set)
    state: int = PRE_OPERATIONAL
    segmented_upload: tuple[bytes, int, int] | None = field(
        default=None, repr=False
    )  # data, position, toggle

    # -- typed access for tests
    def get(self, index: int, sub: int = 0) -> Value:
        o = self.objects[(index, sub)]
        return o.value

    def set(self, index: int, sub: int, value: Value) -> None:
        self.objects[(index, sub)].value = value

    def has(self, index: int, sub: int | None = None) -> bool:
        if sub is None:
            return any(i == index for i, _ in self.objects)
        return (index, sub) in self.objects

    # -- process data
    def tpdo_payload(self, n: int) -> bytes | None:
        """The data of TPDO n built from the current mapping and values (None if not valid/empty)."""
        com, mp = 0x1800 + n - 1, 0x1A00 + n - 1
        if (com, 1) not in self.objects or int(self.get(com, 1)) & PDO_NOT_VALID:
            return None
        count = int(self.get(mp, 0))
        if count == 0:
            return None
        out = bytearray()
        for k in range(1, count + 1):
            entry = int(self.get(mp, k))
            index, sub, bits = entry >> 16, entry >> 8 & 0xFF, entry & 0xFF
            if bits % 8:
                raise ValueError("the mock maps whole bytes only")
            if 1 <= index <= 7:  # dummy entry (CiA 301 data type)
                out += bytes(bits // 8)
            else:
                out += self.objects[(index, sub)].encode()[: bits // 8]
        return bytes(out)

    def tpdo_cob_id(self, n: int) -> int:
        return int(self.get(0x1800 + n - 1, 1)) & 0x7FF

    # -- SDO server rules
    def check_write(self, index: int, sub: int, data: bytes) -> int | None:
        key = (index, sub)
        if key not in self.objects:
            return ABORT_NO_SUBINDEX if self.has(index) else ABORT_NO_OBJECT
        obj = self.objects[key]
        if obj.access in ("ro", "const"):
            return ABORT_READ_ONLY
        if obj.size and len(data) != obj.size:
            return ABORT_LENGTH
        is_map = 0x1600 <= index <= 0x17FF or 0x1A00 <= index <= 0x1BFF
        if is_map and self.fixed_mapping:
            return ABORT_READ_ONLY
        if is_map and self.mapping_preop_only and self.state != PRE_OPERATIONAL:
            return ABORT_DEVICE_STATE
        value = int.from_bytes(data, "little")
        if 0x1A00 <= index <= 0x1BFF:
            com = (index - 0x1A00 + 0x1800, 1)
            if com in self.objects and not int(self.get(*com)) & PDO_NOT_VALID:
                return ABORT_DEVICE_STATE  # PDO still valid [I], code [A]
            if sub >= 1 and int(self.get(index, 0)) != 0:
                return ABORT_DEVICE_STATE  # entries only while count = 0 [I]
            if sub == 0 and value:
                bits = 0
                for k in range(1, value + 1):
                    if (index, k) not in self.objects:
                        return ABORT_VALUE_RANGE
                    entry = int(self.get(index, k))
                    midx, msub, mbits = entry >> 16, entry >> 8 & 0xFF, entry & 0xFF
                    if not 1 <= midx <= 7:
                        target = self.objects.get((midx, msub))
                        if target is None or not target.pdo:
                            return ABORT_NOT_MAPPABLE
                    bits += mbits
                if bits > 64:
                    return ABORT_PDO_LENGTH
        if 0x1800 <= index <= 0x19FF and sub == 1:
            old = int(self.get(index, 1))
            if (
                not old & PDO_NOT_VALID
                and not value & PDO_NOT_VALID
                and (old & 0x1FFFFFFF) != (value & 0x1FFFFFFF)
            ):
                return ABORT_VALUE_RANGE  # COB-ID of a valid PDO
        if index == 0x1019 and sub == 0 and (value == 1 or value > 240):
            return ABORT_VALUE_RANGE  # §0: 1 and > 240 invalid
        if self.on_write is not None:
            return self.on_write(self, index, sub, data)
        return None


class CanopenMock:
    """Scripted CANopen peer(s) on a python-can virtual channel (see the module docstring).

    Use as a context manager or call ``close()``. ``mute`` holds node ids that stay silent.
    """

    def __init__(
        self, channel: str, nodes: Iterable[MockNode] = (), *, interface: str = "virtual"
    ) -> None:
        self.bus = can.Bus(interface=interface, channel=channel)
        self.nodes: dict[int, MockNode] = {}
        self.writes: list[SdoWrite] = []
        self.reads: list[tuple[int, int, int]] = []
        self.received: list[can.Message] = []
        self.mute: set[int] = set()
        self._lock = threading.Lock()
        for n in nodes:
            self.add(n)
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, name=f"canopen-mock {channel}", daemon=True
        )
        self._thread.start()

    def add(self, node: MockNode) -> MockNode:
        self.nodes[node.node_id] = node
        return node

    def __getitem__(self, node_id: int) -> MockNode:
        return self.nodes[node_id]

    # -- frames on demand
    def send(self, cob_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))

    def send_tpdo(self, node_id: int, n: int = 1) -> bytes | None:
        """Send TPDO n of a node as its mapping and values stand; returns the data (None: not sent)."""
        node = self.nodes[node_id]
        data = node.tpdo_payload(n)
        if data is not None:
            self.send(node.tpdo_cob_id(n), data)
        return data

    def send_emcy(self, node_id: int, code: int, register: int = 0, data: bytes = b"") -> bytes:
        """EMCY at 0x80+id: code UINT16 little-endian, error register, 5 manufacturer bytes (§0)."""
        frame = struct.pack("<HB5s", code, register, data)
        self.send(0x80 + node_id, frame)
        return frame

    def send_bootup(self, node_id: int) -> None:
        self.send(0x700 + node_id, b"\x00")

    def writes_to(self, node_id: int, *, accepted_only: bool = False) -> list[SdoWrite]:
        with self._lock:
            return [
                w
                for w in self.writes
                if w.node_id == node_id and (w.abort is None or not accepted_only)
            ]

    # -- server loop
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.02)
            except can.CanError:
                return
            if msg is None or msg.is_error_frame or msg.is_remote_frame:
                continue
            self.received.append(msg)
            cid = msg.arbitration_id
            if cid == 0x000 and len(msg.data) >= 2:
                self._nmt(msg.data[0], msg.data[1])
            elif 0x601 <= cid <= 0x67F:
                node = self.nodes.get(cid - 0x600)
                if node is not None and node.node_id not in self.mute and len(msg.data) == 8:
                    reply = self._sdo(node, bytes(msg.data))
                    if reply is not None:
                        self.send(0x580 + node.node_id, reply)

    def _nmt(self, cmd: int, target: int) -> None:
        states = {
            0x01: OPERATIONAL,
            0x02: STOPPED,
            0x80: PRE_OPERATIONAL,
            0x81: PRE_OPERATIONAL,
            0x82: PRE_OPERATIONAL,
        }
        for node in self.nodes.values():
            if target in (0, node.node_id) and cmd in states:
                node.state = states[cmd]
                if cmd in (0x81, 0x82):
                    self.send_bootup(node.node_id)

    @staticmethod
    def _abort(head: bytes, code: int) -> bytes:
        return bytes([0x80]) + head + struct.pack("<I", code)

    def _sdo(self, node: MockNode, req: bytes) -> bytes | None:
        cs, head = req[0], req[1:4]
        index, sub = req[1] | req[2] << 8, req[3]
        ccs = cs >> 5
        if ccs == 4:  # abort from the client
            node.segmented_upload = None
            return None
        if ccs == 2:  # initiate upload
            with self._lock:
                self.reads.append((node.node_id, index, sub))
            obj = node.objects.get((index, sub))
            if obj is None:
                return self._abort(head, ABORT_NO_SUBINDEX if node.has(index) else ABORT_NO_OBJECT)
            if obj.access == "wo":
                return self._abort(head, ABORT_WRITE_ONLY)
            data = obj.encode()
            if len(data) <= 4:
                return bytes([0x43 | (4 - len(data)) << 2]) + head + data.ljust(4, b"\0")
            node.segmented_upload = (data, 0, 0)
            return bytes([0x41]) + head + struct.pack("<I", len(data))
        if ccs == 3:  # upload segment
            if node.segmented_upload is None:
                return self._abort(head, ABORT_UNKNOWN_COMMAND)
            data, pos, toggle = node.segmented_upload
            if (cs & 0x10) != toggle:
                node.segmented_upload = None
                return self._abort(head, ABORT_TOGGLE)
            chunk = data[pos : pos + 7]
            last = pos + 7 >= len(data)
            node.segmented_upload = None if last else (data, pos + 7, toggle ^ 0x10)
            return bytes([toggle | (7 - len(chunk)) << 1 | int(last)]) + chunk.ljust(7, b"\0")
        if ccs == 1:  # initiate download
            if not cs & 0x02:  # segmented: not supported here
                return self._abort(head, ABORT_UNKNOWN_COMMAND)
            obj = node.objects.get((index, sub))
            n = (
                4 - (cs >> 2 & 3)
                if cs & 0x01
                else (obj.size if obj is not None and obj.size else 4)
            )
            data = req[4 : 4 + n]
            code = node.check_write(index, sub, data)
            with self._lock:
                self.writes.append(SdoWrite(node.node_id, index, sub, data, code))
            if code is not None:
                return self._abort(head, code)
            assert obj is not None
            if (index, sub) not in node.ignored:
                obj.value = obj.decode(data)
            return bytes([0x60]) + head + bytes(4)
        return self._abort(head, ABORT_UNKNOWN_COMMAND)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.bus.shutdown()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: CiA 303-2 unit codes as the esd and ProMinent manuals show them: prefix byte << 24 | unit << 16
BAR, PASCAL, MBAR = 0x004E0000, 0x00220000, 0xFD4E0000


__all__ = [
    "CanopenMock",
    "MockNode",
    "Obj",
    "SdoWrite",
    "u8",
    "u16",
    "u32",
    "i16",
    "i32",
    "f32",
    "boolean",
    "string",
    "BAR",
    "PASCAL",
    "MBAR",
    "PRE_OPERATIONAL",
    "OPERATIONAL",
    "STOPPED",
]
