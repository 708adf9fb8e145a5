"""The CiA 301 vocabulary of the simulated nodes: COB-IDs, SDO abort codes, NMT states and
commands, error-register bits, and the object dictionary (typed entries with access, default,
range and PDO-mappable flag; built by hand or from an EDS) with the communication profile every
node carries (0x1000-0x1A03, `add_communication_profile`).

The node engine that answers over it is drivers/canopen/sim/cia301.py. Written from CiA 301 and
the products' manuals, not shared with the rig's drivers (they use canopen's own dictionary), so
the simulated nodes stay a second witness.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from enum import Enum, IntEnum
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import canopen

# ------------------------------------------------------------------------------------ constants
NMT_COB_ID = 0x000
SYNC_COB_ID = 0x080
EMCY_BASE = 0x080
SDO_RX_BASE = 0x600  # client -> server (the node receives)
SDO_TX_BASE = 0x580  # server -> client
HEARTBEAT_BASE = 0x700
TPDO_BASES = (0x180, 0x280, 0x380, 0x480)

PDO_NOT_VALID = 1 << 31
RTR_NOT_ALLOWED = 1 << 30
FRAME_29BIT = 1 << 29
SYNC_PRODUCER = 1 << 30  # 0x1005 bit 30

SIGNATURE_SAVE = 0x65766173  # b"save" little-endian
SIGNATURE_LOAD = 0x64616F6C  # b"load" little-endian

EMCY_NO_ERROR = 0x0000
EMCY_SYNC_LENGTH = 0x8240

# error register 0x1001 bits
ERR_GENERIC = 0x01
ERR_CURRENT = 0x02
ERR_VOLTAGE = 0x04
ERR_TEMPERATURE = 0x08
ERR_COMMUNICATION = 0x10
ERR_PROFILE = 0x20
ERR_MANUFACTURER = 0x80

MAX_PDO_BITS = 64
MAX_MAPPED = 8


class Abort(IntEnum):
    """SDO abort codes (CiA 301) this engine produces."""

    TOGGLE = 0x05030000  # toggle bit not alternated
    COMMAND = 0x05040001  # command specifier not valid or unknown
    UNSUPPORTED = 0x06010000  # unsupported access (e.g. PDO mapping while the PDO is valid)
    WRITE_ONLY = 0x06010001  # attempt to read a write-only object
    READ_ONLY = 0x06010002  # attempt to write a read-only object
    NO_OBJECT = 0x06020000  # object does not exist
    NOT_MAPPABLE = 0x06040041  # object cannot be mapped to the PDO
    PDO_LENGTH = 0x06040042  # number and length of mapped objects exceed the PDO
    HARDWARE = 0x06060000  # access failed due to a hardware error
    LENGTH = 0x06070010  # data type does not match, length of service parameter
    NO_SUB = 0x06090011  # sub-index does not exist
    VALUE = 0x06090030  # invalid value for parameter (value range)
    CANNOT_STORE = 0x08000020  # data cannot be transferred or stored (wrong signature)
    DEVICE_STATE = 0x08000022  # ... because of the present device state
    NO_DATA = 0x08000024  # no data available (e.g. 0x1003:n beyond the count)


class SdoAbort(Exception):
    """Raised by write/read checks; the SDO server answers with this abort code."""

    def __init__(self, code: int) -> None:
        super().__init__(f"SDO abort 0x{code:08X}")
        self.code = int(code)


class NmtState(IntEnum):
    """NMT states with their heartbeat byte."""

    INITIALISING = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class NmtCommand(IntEnum):
    START = 0x01
    STOP = 0x02
    PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


# ------------------------------------------------------------------------- object dictionary
class DataType(IntEnum):
    """CiA 301 data type codes."""

    BOOLEAN = 0x01
    INTEGER8 = 0x02
    INTEGER16 = 0x03
    INTEGER32 = 0x04
    UNSIGNED8 = 0x05
    UNSIGNED16 = 0x06
    UNSIGNED32 = 0x07
    REAL32 = 0x08
    VISIBLE_STRING = 0x09
    OCTET_STRING = 0x0A
    DOMAIN = 0x0F
    REAL64 = 0x11
    INTEGER64 = 0x15
    UNSIGNED64 = 0x1B

    @property
    def struct_char(self) -> str | None:
        """The `struct` format character (little-endian), None for variable-length types."""
        return _STRUCT_CHARS.get(self)

    @property
    def size(self) -> int | None:
        """Bytes on the wire (SDO), None for variable-length types."""
        c = _STRUCT_CHARS.get(self)
        return None if c is None else struct.calcsize("<" + c)

    @property
    def pdo_bits(self) -> int | None:
        """Length in a PDO mapping entry [bit]; None where this engine cannot map the type
        (variable length, and BOOLEAN, which CiA 301 maps as 1 bit: not byte aligned)."""
        if self is DataType.BOOLEAN:
            return None
        size = self.size
        return None if size is None else 8 * size


_STRUCT_CHARS: dict[DataType, str] = {
    DataType.BOOLEAN: "B",
    DataType.INTEGER8: "b",
    DataType.INTEGER16: "h",
    DataType.INTEGER32: "i",
    DataType.UNSIGNED8: "B",
    DataType.UNSIGNED16: "H",
    DataType.UNSIGNED32: "I",
    DataType.REAL32: "f",
    DataType.REAL64: "d",
    DataType.INTEGER64: "q",
    DataType.UNSIGNED64: "Q",
}
_STRUCTS: dict[DataType, struct.Struct] = {
    t: struct.Struct("<" + c) for t, c in _STRUCT_CHARS.items()
}

Value = int | float | bool | str | bytes


class Access(str, Enum):
    RO = "ro"
    RW = "rw"
    WO = "wo"
    CONST = "const"

    @property
    def readable(self) -> bool:
        return self is not Access.WO

    @property
    def writable(self) -> bool:
        return self in (Access.RW, Access.WO)


@dataclass(eq=False, slots=True)
class OdEntry:
    """One sub-index: its type, access, default (factory) value and current value.

    `low`/`high`: optional inclusive value limits checked on SDO download (abort 0x06090030).
    """

    index: int
    sub: int
    name: str
    dtype: DataType
    access: Access
    default: Value
    pdo_mappable: bool = False
    low: float | None = None
    high: float | None = None
    value: Value = field(init=False)

    def __post_init__(self) -> None:
        self.value = self.default

    @property
    def key(self) -> tuple[int, int]:
        return (self.index, self.sub)

    @property
    def as_int(self) -> int:
        """The current value of a numeric entry as an int."""
        return int(self.value)

    def encode(self, value: Value | None = None) -> bytes:
        """The SDO bytes of `value` (default: the current value)."""
        v = self.value if value is None else value
        s = _STRUCTS.get(self.dtype)
        if s is not None:
            return s.pack(v)
        if isinstance(v, str):
            return v.encode("latin-1")
        if not isinstance(v, bytes | bytearray):  # an OCTET STRING / DOMAIN takes bytes only
            raise TypeError(f"0x{self.index:04X}:{self.sub:02X}: {v!r} is not bytes")
        return bytes(v)

    def decode(self, data: bytes) -> Value:
        """Value from SDO bytes (length already checked). Raises SdoAbort(VALUE) for a BOOLEAN
        other than 0/1."""
        s = _STRUCTS.get(self.dtype)
        if s is not None:
            v = s.unpack(data)[0]
            if self.dtype is DataType.BOOLEAN:
                if v > 1:
                    raise SdoAbort(Abort.VALUE)
                return bool(v)
            return v
        if self.dtype is DataType.VISIBLE_STRING:
            return data.decode("latin-1")
        return bytes(data)


class ObjectDictionary:
    """A small typed object dictionary built in code: (index, sub) -> :class:`OdEntry`."""

    def __init__(self) -> None:
        self._entries: dict[tuple[int, int], OdEntry] = {}
        self._indices: set[int] = set()

    def add(self, entry: OdEntry) -> OdEntry:
        if entry.key in self._entries:
            raise ValueError(f"0x{entry.index:04X}:{entry.sub:02X} defined twice")
        self._entries[entry.key] = entry
        self._indices.add(entry.index)
        return entry

    def var(
        self,
        index: int,
        name: str,
        dtype: DataType,
        access: Access,
        default: Value,
        *,
        sub: int = 0,
        mappable: bool = False,
        low: float | None = None,
        high: float | None = None,
    ) -> OdEntry:
        """Add one entry (a VAR at sub 0, or one sub-index of a record)."""
        return self.add(OdEntry(index, sub, name, dtype, access, default, mappable, low, high))

    def array(
        self,
        index: int,
        name: str,
        dtype: DataType,
        access: Access,
        defaults: Sequence[Value],
        *,
        mappable: bool = False,
        low: float | None = None,
        high: float | None = None,
    ) -> tuple[OdEntry, ...]:
        """Add sub 0 (UNSIGNED8 const = number of entries) and subs 1..n of one type."""
        self.var(index, f"{name}: number of entries", DataType.UNSIGNED8, Access.RO, len(defaults))
        return tuple(
            self.var(
                index, f"{name} {i}", dtype, access, d, sub=i, mappable=mappable, low=low, high=high
            )
            for i, d in enumerate(defaults, 1)
        )

    def get(self, index: int, sub: int = 0) -> OdEntry | None:
        return self._entries.get((index, sub))

    def find(self, index: int, sub: int) -> OdEntry:
        """The entry, or SdoAbort 0x06020000 (no such index) / 0x06090011 (no such sub)."""
        e = self._entries.get((index, sub))
        if e is None:
            raise SdoAbort(Abort.NO_SUB if index in self._indices else Abort.NO_OBJECT)
        return e

    def has_index(self, index: int) -> bool:
        return index in self._indices

    def value(self, index: int, sub: int = 0) -> Value:
        return self._entries[(index, sub)].value

    def int_value(self, index: int, sub: int = 0) -> int:
        """The current value of a numeric entry as an int."""
        return self._entries[(index, sub)].as_int

    def __getitem__(self, key: tuple[int, int]) -> OdEntry:
        return self._entries[key]

    def __contains__(self, key: object) -> bool:
        return key in self._entries

    def __iter__(self) -> Iterator[OdEntry]:
        return iter(self._entries.values())

    def __len__(self) -> int:
        return len(self._entries)

    @classmethod
    def from_canopen(cls, source: canopen.ObjectDictionary) -> ObjectDictionary:
        """Convert an object dictionary read by `canopen.import_od` (EDS/DCF): every variable of
        a supported data type, with its access, default and PDO-mappable flag ($NODEID already
        resolved by canopen when a node-id was given)."""
        import canopen.objectdictionary as cod

        access_map = {
            "ro": Access.RO,
            "const": Access.CONST,
            "rw": Access.RW,
            "rwr": Access.RW,
            "rww": Access.RW,
            "wo": Access.WO,
        }
        od = cls()

        def take(var: cod.ODVariable) -> None:
            if var.data_type is None:
                return
            try:
                dtype = DataType(var.data_type)
            except ValueError:
                return
            default: Value | None = var.value if var.value is not None else var.default
            if default is None:
                if dtype is DataType.VISIBLE_STRING:
                    default = ""
                elif dtype.size is None:
                    default = b""
                else:
                    default = 0.0 if dtype in (DataType.REAL32, DataType.REAL64) else 0
            od.var(
                var.index,
                var.name,
                dtype,
                access_map.get(var.access_type, Access.RW),
                default,
                sub=var.subindex,
                mappable=bool(var.pdo_mappable),
                low=var.min,
                high=var.max,
            )

        for obj in source.values():
            if isinstance(obj, cod.ODVariable):
                take(obj)
            else:
                for sub in obj.values():
                    take(sub)
        return od


@dataclass(frozen=True)
class Identity:
    """0x1018: vendor-ID, product code, revision number, serial number."""

    vendor_id: int
    product_code: int
    revision: int
    serial: int


@dataclass(frozen=True)
class TpdoDefault:
    """Factory values of one TPDO's 0x18xx communication and 0x1Axx mapping parameters.

    `cob_id`: the whole 0x18xx:01 (bit 31 = not valid, bit 30 = no RTR); `mapping`: 0x1Axx:01..n
    (``index << 16 | sub << 8 | bits``); `map_capacity`: how many mapping sub-indices exist;
    `mapping_access`: RO for fixed-mapping devices."""

    cob_id: int
    transmission_type: int = 255
    inhibit_100us: int = 0
    event_timer_ms: int = 0
    sync_start: int = 0
    mapping: tuple[int, ...] = ()
    map_capacity: int = MAX_MAPPED
    mapping_access: Access = Access.RW


def add_communication_profile(
    od: ObjectDictionary,
    node_id: int,
    *,
    device_type: int,
    identity: Identity,
    device_name: str | None = None,
    heartbeat_ms: int = 0,
    tpdos: Sequence[TpdoDefault] = (),
    error_history: int = 4,
    sync_window_us: int = 0,
    hardware_version: str | None = None,
    software_version: str | None = None,
) -> None:
    """Add the CiA 301 communication objects 0x1000-0x1BFF with the given factory values.

    TPDO n (1-based, in `tpdos` order) gets 0x1800+n-1 (subs 0-3, 5, 6; sub 4 is reserved and
    absent) and 0x1A00+n-1 (sub 0 = number of mapped objects, subs 1..map_capacity)."""
    U8, U16, U32, STR = (
        DataType.UNSIGNED8,
        DataType.UNSIGNED16,
        DataType.UNSIGNED32,
        DataType.VISIBLE_STRING,
    )
    RO, RW, CONST = Access.RO, Access.RW, Access.CONST
    od.var(0x1000, "device type", U32, RO, device_type)
    od.var(0x1001, "error register", U8, RO, 0)
    if error_history:
        od.var(0x1003, "pre-defined error field: number of errors", U8, RW, 0)
        for i in range(1, error_history + 1):
            od.var(0x1003, f"standard error field {i}", U32, RO, 0, sub=i)
    od.var(0x1005, "COB-ID SYNC", U32, RW, SYNC_COB_ID)
    od.var(0x1006, "communication cycle period [us]", U32, RW, 0)
    od.var(0x1007, "synchronous window length [us]", U32, RW, sync_window_us)
    if device_name is not None:
        od.var(0x1008, "manufacturer device name", STR, CONST, device_name)
    if hardware_version is not None:
        od.var(0x1009, "manufacturer hardware version", STR, CONST, hardware_version)
    if software_version is not None:
        od.var(0x100A, "manufacturer software version", STR, CONST, software_version)
    od.var(0x1010, "store parameters: highest sub-index", U8, RO, 1)
    od.var(0x1010, "save all parameters", U32, RW, 1, sub=1)
    od.var(0x1011, "restore default parameters: highest sub-index", U8, RO, 1)
    od.var(0x1011, "restore all default parameters", U32, RW, 1, sub=1)
    od.var(0x1014, "COB-ID EMCY", U32, RW, EMCY_BASE + node_id)
    od.var(0x1015, "inhibit time EMCY [100 us]", U16, RW, 0)
    od.var(0x1017, "producer heartbeat time [ms]", U16, RW, heartbeat_ms)
    od.var(0x1018, "identity: highest sub-index", U8, RO, 4)
    od.var(0x1018, "vendor-ID", U32, RO, identity.vendor_id, sub=1)
    od.var(0x1018, "product code", U32, RO, identity.product_code, sub=2)
    od.var(0x1018, "revision number", U32, RO, identity.revision, sub=3)
    od.var(0x1018, "serial number", U32, RO, identity.serial, sub=4)
    od.var(0x1019, "synchronous counter overflow value", U8, RW, 0)
    od.var(0x1200, "SDO server: highest sub-index", U8, RO, 2)
    od.var(0x1200, "COB-ID client to server", U32, RO, SDO_RX_BASE + node_id, sub=1)
    od.var(0x1200, "COB-ID server to client", U32, RO, SDO_TX_BASE + node_id, sub=2)
    for n, t in enumerate(tpdos):
        c, m = 0x1800 + n, 0x1A00 + n
        od.var(c, "TPDO communication: highest sub-index", U8, RO, 6)
        od.var(c, "COB-ID used by TPDO", U32, RW, t.cob_id, sub=1)
        od.var(c, "transmission type", U8, RW, t.transmission_type, sub=2)
        od.var(c, "inhibit time [100 us]", U16, RW, t.inhibit_100us, sub=3)
        od.var(c, "event timer [ms]", U16, RW, t.event_timer_ms, sub=5)
        od.var(c, "SYNC start value", U8, RW, t.sync_start, sub=6)
        if len(t.mapping) > t.map_capacity:
            raise ValueError("mapping longer than its capacity")
        od.var(m, "number of mapped objects", U8, t.mapping_access, len(t.mapping))
        for i in range(1, t.map_capacity + 1):
            od.var(
                m,
                f"mapped object {i}",
                U32,
                t.mapping_access,
                t.mapping[i - 1] if i <= len(t.mapping) else 0,
                sub=i,
            )
