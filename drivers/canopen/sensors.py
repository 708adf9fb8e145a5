"""CANopen master-side drivers of the rig's SYNC-driven sensors, as the real products speak.

Every fact below comes from /work/shared/INSTRUMENTS.md (section given) with its marker:
**[C]** confirmed in the product's manual, **[I]** inferred, **[A]** assumed (verify on the bench).

How a sensor is brought up (called by drivers.canopen.master.CanMaster, node in PRE-OPERATIONAL)
------------------------------------------------------------------------------------------
``ping()`` reads 0x1000 (device type). ``commission()`` then, in this order (§0, §4, §5):

1. checks the profile number (low 16 bits of 0x1000) against the class' ``PROFILE``;
2. writes 0x1017 producer heartbeat = ``heartbeat_ms`` (first write; a Temposonics ships with it off);
3. writes 0x1019 SYNC counter overflow only if it differs from the node's value (0 = SYNC without
   counter, what canopen's SyncProducer sends, §8); writes 0x1007 sync window if asked and present;
4. reads the ACTUAL TPDO configuration of every TPDO the node has (``node.tpdo[n].read()``;
   absent TPDOs answer 0x06020000 and are skipped) and picks the one carrying this sensor's values;
5. switches it to transmission type 1 (every SYNC) with event timer 0, in canopen's ``save()`` order
   (§0: COB-ID with bit 31 → type → event timer → [0x1Axx:00 = 0, entries, count] → COB-ID valid),
   writing only what must change; the mapping is written only when the rig file asks for a remap.
   A fixed-mapping device answers 0x06010002 to the count write: the driver then keeps its mapping;
6. re-reads that TPDO (type 1 and valid, else ProtocolError), reads the scale objects (0x6131/0x6132,
   0x6005, constructor factors) and builds the decoder from the mapping read back (one precompiled
   ``struct`` and a scale); canopen's own PDO callbacks are unsubscribed (CanMaster decodes raw).

Devices (factory defaults; the drivers never rely on them, they read the device)
----------------------------------------------------------------------------------
================== ======= ============== ===== ============================================= ======
product            profile TPDO (COB-ID)  DLC   mapping (index:sub / bits)                    source
================== ======= ============== ===== ============================================= ======
Danfoss DST P92C   404     1 (0x180+id)   5     0x9130:01/32 INT32 + 0x6150:01/8 status       §4 [C]
WIKA D-20-9        404     1 (0x180+id)   4     0x2090:00/32 INT32 (→ 0x6130:01 REAL32, PRE-OP) §4 [C]
JUMO CANtrans p/pT 404     1 (0x180+id)   5     0x9130 + 0x6150, FIXED (aborts 0x06010002)    §4 [C]
esd CAN-CBX-THERMO 404     1              -     0x9130, 0x6131, 0x6132 (default 3)            §4 [C]
Temposonics E      406     1 (0x40000180  7     0x6020:01/32 + 0x6030:01/16 + 0x6400:01/8;    §5 [C]
                           +id), type 254,      0x6005:01 step 0.001 µm, :02 step 0.01 mm/s;
                           timer 1 ms           heartbeat off; power-on EMCY
esd CAN-CBX-AI420  401     2 (0x280+id)   8     0x6402:01/32 + 0x6402:02/32 (TPDO1 unused)    §3 [C]
WAGO 750 + AI      401     1 [A]          -     0x6401:0n/16                                  §3 [C]
================== ======= ============== ===== ============================================= ======

Decoding rules
--------------
* Pressure (CiA 404, §4): the value is whichever of 0x6130:01 REAL32, 0x9130:01 INT32, 0x2090:00
  INT32 the TPDO maps. INT32 → divided by 10**0x6132:n [C for 0x9130]; **[A]** 0x2090 ("process value
  as integer") is treated the same, with 0x6131:01/0x6132:01. REAL32 is already in the 0x6131 unit.
  Unit 0x6131 (CiA 303-2: prefix byte << 24 | unit byte << 16, **[A]** in §4; the esd THERMO defaults
  0x002D0000 °C / 0xFA260000 µV and ProMinent's bar = 0x004E0000 read the same way): Pa (0x22) or
  bar (0x4E, 1e5 Pa) with any decimal prefix, else ProtocolError. A mapped 0x6150 status ≠ 0 → not
  valid (JUMO: b0 sensor faulty, b1 overrange, b2 underrange [C]; Danfoss the same **[A]**, other
  bits **[A]**): b1 alone → +inf, b2 alone → -inf (*out of range*), anything else → NaN (invalid).
  Out of range too (±inf): a value beyond the transmitter's measuring range ``range_pa`` (the rig
  file's ``channels.<p>.range_mpa``, compared before calibration; none given: only the device's own
  flag counts, e.g. a WIKA D-20-9 has no status object). ``reported(frame)`` is then the reading
  the frame carries (calibrated), for the trip message. A REAL32 ±inf is out of range, NaN invalid.
* Position (CiA 406, §5): "0x6005:01 position step in 0.001 µm" means the *value* of 0x6005:01 counts
  units of 0.001 µm = 1 nm, so x[m] = counts × 0x6005:01 × 1e-9 (e.g. 1000 → 1 µm per count; the §5
  [I] "mm = INT32 × step[nm] × 1e-6" says the same). v[m/s] = counts × 0x6005:02 × 1e-5 (0.01 mm/s
  = 1e-5 m/s); the 16-bit velocity is signed (INTEGER16, **[I]** from the CiA 406 speed type).
  Work-area byte 0x6400: bit 0 "out of range" → position and velocity NaN (**[I]**: bit meanings from
  CiA 406 encoder manuals, not Temposonics'); bits 1/2 (user work-area limits) ignored.
  Magnet missing → NaN until the node's EMCY 0x0000: 0x6503 bit 0 at commissioning [C], or an EMCY
  with code 0xFF00 (**[A]**, the TR-Electronic LMRI convention) or error register bit 7 (Temposonics
  0x81 "transducer error" [C]; that magnet loss is reported so is **[I]**).
* Analog input (CiA 401, §3): 0x6402 INT32 (esd) or 0x6401 INT16 (WAGO lists Unsigned16; decoded
  signed, **[I]** per the frenzel+berg data sheet) in whichever TPDO maps both inputs;
  i[A] = counts × volts_per_count × amps_per_volt, u[V] = counts × volts_per_count × volts_per_volt
  (all three factors from the rig file, **[A]** §2–§3).
* Then per channel value_SI = scale × value + offset (``Calibration``, from the rig file).
* A mapped object the driver does not decode (dummy 0x0001–0x0007, manufacturer objects) is skipped
  by its mapped length; a needed object that is not byte-aligned is a ProtocolError.

EMCY (§0, §5): ``on_emcy`` names the code (product table, then CiA 301 codes, then classes) and
returns the effect: 0x0000 → "clear"; the Temposonics power-on EMCY (the first EMCY before
commissioning finished; re-armed by ``expect_power_on()`` after a node reset) → "ignore"; otherwise
the sensor's ``emcy_policy`` (a magnet-missing one at least "flag").
"""

from __future__ import annotations

import logging
import math
import struct
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import ClassVar, Literal, TypedDict, Unpack

import canopen
from canopen import objectdictionary as odm
from canopen.pdo.base import PdoMap
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.core.errors import InstrumentTimeout, ProtocolError
from drivers.core.instrument import Row

log = logging.getLogger(__name__)
# canopen logs an error line for every SDO request it gives up on ("Transfer aborted by client"):
# the driver raises a typed error for it that names the node and the object, so the line is noise
logging.getLogger("canopen.sdo.client").setLevel(logging.CRITICAL)

NAN = math.nan
EMCY_COB_BASE = 0x80
PDO_NOT_VALID = 1 << 31
RTR_NOT_ALLOWED = 1 << 30

# ============================================================================ CiA code tables
#: device profile numbers (low 16 bits of 0x1000)
PROFILE_401, PROFILE_404, PROFILE_406 = 0x0191, 0x0194, 0x0196
PROFILES: dict[int, str] = {
    0x0000: "no profile",
    0x0191: "CiA 401 generic I/O",
    0x0192: "CiA 402 drives",
    0x0194: "CiA 404 measuring devices",
    0x0196: "CiA 406 encoders",
}


#: CiA 303-2 prefix byte (bits 24–31 of a unit code): signed decimal exponent
def prefix_exponent(byte: int) -> int:
    return byte - 256 if byte > 127 else byte


#: CiA 303-2 unit byte (bits 16–23) → (symbol, SI unit, factor to SI); only what the rig reads
UNITS_303_2: dict[int, tuple[str, str, float]] = {
    0x00: ("-", "-", 1.0),
    0x01: ("m", "m", 1.0),
    0x03: ("s", "s", 1.0),
    0x04: ("A", "A", 1.0),
    0x05: ("K", "K", 1.0),
    0x22: ("Pa", "Pa", 1.0),
    0x26: ("V", "V", 1.0),
    0x28: ("Ohm", "Ohm", 1.0),
    0x2D: ("°C", "°C", 1.0),
    0x4E: ("bar", "Pa", 1e5),
}
PREFIX_SYMBOLS: dict[int, str] = {
    -9: "n",
    -6: "µ",
    -3: "m",
    -2: "c",
    -1: "d",
    0: "",
    1: "da",
    2: "h",
    3: "k",
    6: "M",
    9: "G",
}

#: SDO abort codes (CiA 301; §0)
SDO_ABORTS: dict[int, str] = {
    0x05030000: "toggle bit not alternated",
    0x05040000: "SDO protocol timed out",
    0x05040001: "command specifier not valid or unknown",
    0x06010000: "unsupported access to an object",
    0x06010001: "attempt to read a write-only object",
    0x06010002: "attempt to write a read-only object",
    0x06020000: "object does not exist in the object dictionary",
    0x06040041: "object cannot be mapped to the PDO",
    0x06040042: "PDO length exceeded",
    0x06040043: "general parameter incompatibility",
    0x06040047: "general internal incompatibility",
    0x06060000: "access failed due to a hardware error",
    0x06070010: "data type does not match, length of service parameter does not match",
    0x06090011: "sub-index does not exist",
    0x06090030: "invalid value for parameter (download only)",
    0x06090031: "value of parameter written too high",
    0x06090032: "value of parameter written too low",
    0x08000000: "general error",
    0x08000020: "data cannot be transferred or stored to the application",
    0x08000021: "data cannot be transferred or stored because of local control",
    0x08000022: "data cannot be transferred or stored because of the present device state",
    0x08000024: "no data available",
}
_ABSENT = (0x06020000, 0x06090011)

#: EMCY error codes (CiA 301): exact codes first, then classes by high byte, then by top nibble
EMCY_CODES: dict[int, str] = {
    0x0000: "error reset / no error",
    0x1000: "generic error",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard or heartbeat error",
    0x8140: "recovered from bus off",
    0x8150: "CAN-ID collision",
    0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    0x8240: "unexpected SYNC data length",
    0x8250: "RPDO timeout",
}
EMCY_CLASSES: dict[int, str] = {
    0x00: "error reset / no error",
    0x10: "generic error",
    0x20: "current",
    0x21: "current, device input side",
    0x22: "current inside the device",
    0x23: "current, device output side",
    0x30: "voltage",
    0x31: "mains voltage",
    0x32: "voltage inside the device",
    0x33: "output voltage",
    0x40: "temperature",
    0x41: "ambient temperature",
    0x42: "device temperature",
    0x50: "device hardware",
    0x60: "device software",
    0x61: "internal software",
    0x62: "user software",
    0x63: "data set",
    0x70: "additional modules",
    0x80: "monitoring",
    0x81: "communication",
    0x82: "protocol error",
    0x90: "external error",
    0xF0: "additional functions",
    0xFF: "device specific",
}
EMCY_GROUPS: dict[int, str] = {
    0x1: "generic",
    0x2: "current",
    0x3: "voltage",
    0x4: "temperature",
    0x5: "device hardware",
    0x6: "device software",
    0x7: "additional modules",
    0x8: "monitoring",
    0x9: "external error",
    0xF: "device specific",
}
#: error register 0x1001 bits (CiA 301)
ERROR_REGISTER_BITS: dict[int, str] = {
    0: "generic",
    1: "current",
    2: "voltage",
    3: "temperature",
    4: "communication",
    5: "device profile specific",
    6: "reserved",
    7: "manufacturer specific",
}

#: CiA vendor ids named in the sources (0x1018:01)
VENDORS: dict[int, str] = {0x17: "esd electronics", 0x40: "MTS Sensors (Temposonics)", 0x47: "WIKA"}

#: data type (struct code) of the objects a TPDO may map here; dummies 0x0002–0x0007 are CiA 301 types
MAPPED_TYPES: dict[int, tuple[str, str]] = {
    0x0001: ("?", "BOOLEAN"),
    0x0002: ("b", "INTEGER8"),
    0x0003: ("h", "INTEGER16"),
    0x0004: ("i", "INTEGER32"),
    0x0005: ("B", "UNSIGNED8"),
    0x0006: ("H", "UNSIGNED16"),
    0x0007: ("I", "UNSIGNED32"),
    0x2090: ("i", "INTEGER32"),  # WIKA process value as integer (§4)
    0x6130: ("f", "REAL32"),  # CiA 404 AI input PV
    0x6150: ("B", "UNSIGNED8"),  # CiA 404 AI status
    0x9130: ("i", "INTEGER32"),  # CiA 404 AI input field value
    0x6020: ("i", "INTEGER32"),  # CiA 406 position value
    0x6030: ("h", "INTEGER16"),  # CiA 406 speed value
    0x6400: ("B", "UNSIGNED8"),  # CiA 406 work area state
    0x6401: ("h", "INTEGER16"),  # CiA 401 analog input 16-bit
    0x6402: ("i", "INTEGER32"),  # CiA 401 analog input 32-bit
}
_OD_TYPES = {
    "?": odm.BOOLEAN,
    "b": odm.INTEGER8,
    "h": odm.INTEGER16,
    "i": odm.INTEGER32,
    "B": odm.UNSIGNED8,
    "H": odm.UNSIGNED16,
    "I": odm.UNSIGNED32,
    "f": odm.REAL32,
}


def sdo_abort_meaning(code: int) -> str:
    return SDO_ABORTS.get(code) or SdoAbortedError.CODES.get(code, "unknown abort code")


def emcy_meaning(code: int, product: Mapping[int, str] | None = None) -> str:
    """Text for an EMCY code: the product's own table, then CiA 301 codes, classes, groups."""
    if product and code in product:
        return product[code]
    if code in EMCY_CODES:
        return EMCY_CODES[code]
    if code >> 8 in EMCY_CLASSES:
        return EMCY_CLASSES[code >> 8]
    return EMCY_GROUPS.get(code >> 12, "unknown error code")


def unit_name(code: int) -> str:
    """'bar', 'mbar', 'kPa', ... for a CiA 303-2 unit code (prefix << 24 | unit << 16)."""
    unit = UNITS_303_2.get(code >> 16 & 0xFF)
    exp = prefix_exponent(code >> 24 & 0xFF)
    sym = unit[0] if unit else f"unit 0x{code >> 16 & 0xFF:02X}"
    return PREFIX_SYMBOLS.get(exp, f"1e{exp} ") + sym


# ============================================================================ public types
@dataclass(frozen=True)
class Calibration:
    """Per channel, from the rig file: value_SI = scale * device_value_SI + offset."""

    scale: float = 1.0
    offset: float = 0.0


EmcyPolicy = Literal["flag", "warn", "trip"]
EmcyEffect = Literal["flag", "warn", "trip", "clear", "ignore"]
_RANK: dict[str, int] = {"warn": 1, "flag": 2, "trip": 3}


@dataclass(frozen=True)
class EmcyEvent:
    """An interpreted EMCY: what the node said and what it does to the sensor's channels."""

    node_id: int
    code: int
    register: int
    data: bytes
    meaning: str
    effect: EmcyEffect


class SdoAbort(ProtocolError):
    """An SDO abort from the node: names the node, the object and the abort code with its meaning."""

    def __init__(
        self, instrument: str, command: str, node_id: int, index: int, subindex: int, code: int
    ) -> None:
        self.node_id, self.index, self.subindex, self.code = node_id, index, subindex, code
        super().__init__(instrument, command, f"SDO abort 0x{code:08X} ({sdo_abort_meaning(code)})")


@dataclass(frozen=True)
class MapEntry:
    """One TPDO mapping entry as read back: object, bit length, bit offset in the frame."""

    index: int
    subindex: int
    bits: int
    offset: int

    @property
    def raw(self) -> int:
        return self.index << 16 | self.subindex << 8 | self.bits

    def __str__(self) -> str:
        return f"0x{self.index:04X}:{self.subindex:02X}/{self.bits}"


@dataclass(frozen=True)
class Tpdo:
    """The TPDO that carries the sensor's values, as read back after commissioning."""

    number: int
    cob_id: int
    trans_type: int
    entries: tuple[MapEntry, ...]

    @property
    def dlc(self) -> int:
        return (sum(e.bits for e in self.entries) + 7) // 8


# ============================================================================ object dictionary
def _var(
    name: str, index: int, sub: int, dtype: int, access: str = "rw", mappable: bool = False
) -> odm.ODVariable:
    v = odm.ODVariable(name, index, sub)
    v.data_type, v.access_type, v.pdo_mappable = dtype, access, mappable
    return v


def _record(
    name: str, index: int, members: Sequence[tuple[int, str, int, str]], mappable: bool = False
) -> odm.ODRecord:
    r = odm.ODRecord(name, index)
    r.add_member(_var("highest sub-index supported", index, 0, odm.UNSIGNED8, "ro"))
    for sub, mname, dtype, access in members:
        r.add_member(_var(mname, index, sub, dtype, access, mappable))
    return r


def _array(name: str, index: int, fmt: str, n: int = 8) -> odm.ODRecord:
    return _record(
        name,
        index,
        [(s, f"{name} {s}", _OD_TYPES[fmt], "ro") for s in range(1, n + 1)],
        mappable=True,
    )


def master_objects() -> list[odm.ODVariable | odm.ODRecord]:
    """The objects the master needs to address (CiA 301 + every mapped object in MAPPED_TYPES)."""
    U8, U16, U32, STR = odm.UNSIGNED8, odm.UNSIGNED16, odm.UNSIGNED32, odm.VISIBLE_STRING
    objs: list[odm.ODVariable | odm.ODRecord] = [
        _var("device type", 0x1000, 0, U32, "ro"),
        _var("error register", 0x1001, 0, U8, "ro"),
        _var("synchronous window length", 0x1007, 0, U32),
        _var("device name", 0x1008, 0, STR, "const"),
        _var("hardware version", 0x1009, 0, STR, "const"),
        _var("software version", 0x100A, 0, STR, "const"),
        _var("producer heartbeat time", 0x1017, 0, U16),
        _record(
            "identity",
            0x1018,
            [
                (1, "vendor id", U32, "ro"),
                (2, "product code", U32, "ro"),
                (3, "revision", U32, "ro"),
                (4, "serial number", U32, "ro"),
            ],
        ),
        _var("synchronous counter overflow value", 0x1019, 0, U8),
    ]
    for n in range(4):
        objs.append(
            _record(
                f"TPDO{n + 1} communication",
                0x1800 + n,
                [
                    (1, "COB-ID", U32, "rw"),
                    (2, "transmission type", U8, "rw"),
                    (3, "inhibit time", U16, "rw"),
                    (5, "event timer", U16, "rw"),
                    (6, "SYNC start value", U8, "rw"),
                ],
            )
        )
        mapping = _record(
            f"TPDO{n + 1} mapping",
            0x1A00 + n,
            [(s, f"mapped object {s}", U32, "rw") for s in range(1, 9)],
        )
        mapping[0].access_type = "rw"
        objs.append(mapping)
    for index, (fmt, _) in MAPPED_TYPES.items():
        if index < 0x1000:
            objs.append(
                _var(f"dummy {MAPPED_TYPES[index][1]}", index, 0, _OD_TYPES[fmt], "ro", True)
            )
        elif index == 0x2090:
            objs.append(_var("process value as integer", index, 0, odm.INTEGER32, "ro", True))
        else:
            objs.append(_array(f"object 0x{index:04X}", index, fmt))
    return objs


def build_od(path: str | None, node_id: int) -> odm.ObjectDictionary:
    """The device's EDS/DCF (``canopen.import_od``) if given, completed with ``master_objects()``."""
    od = canopen.import_od(path, node_id) if path else odm.ObjectDictionary()
    for obj in master_objects():
        if obj.index not in od:
            od.add_object(obj)
    return od


# ============================================================================ drivers
class SensorOptions(TypedDict, total=False):
    """The keywords every sensor class passes on to ``CanopenSensor.__init__``."""

    name: str | None
    heartbeat_ms: int
    stuck_limit: int | None
    emcy_policy: EmcyPolicy
    calibration: Mapping[str, Calibration] | None
    od: str | None
    sdo_timeout_s: float


class SensorIdentity(TypedDict, total=False):
    """What a sensor says of itself, for `rig devices` (``CanopenSensor.identity``): the keys it
    could read; those after ``remap_refused`` belong to one sensor class each."""

    node_id: int
    kind: str
    name: str
    device_type: str  # 0x1000, hex
    profile: str  # CiA profile of 0x1000's low word
    vendor: int  # 0x1018 sub 1-4
    product: int
    revision: int
    serial: int
    vendor_name: str
    device_name: str  # 0x1008-0x100A
    hardware_version: str
    software_version: str
    tpdo: int
    cob_id: str
    dlc: int
    mapping: list[str]
    remap_refused: str
    unit: str  # the pressure transmitter's (CiA 404)
    decimals: int | None
    value_object: str
    position_step_nm: int  # the position transducer's (CiA 406)
    velocity_step_mm_s: float
    magnet_missing: bool
    inputs: list[str]  # the analogue input module's (CiA 401)
    volts_per_count: float


_IDENTITY_SUBS: tuple[tuple[Literal["vendor", "product", "revision", "serial"], int], ...] = (
    ("vendor", 1),
    ("product", 2),
    ("revision", 3),
    ("serial", 4),
)  # 0x1018's subindices
_NAME_OBJECTS: tuple[
    tuple[Literal["device_name", "hardware_version", "software_version"], int], ...
] = (("device_name", 0x1008), ("hardware_version", 0x1009), ("software_version", 0x100A))


class CanopenSensor:
    """A SYNC-driven CANopen sensor (base class; see the module docstring).

    The network is injected; construction adds a ``canopen.RemoteNode`` to it. ``decode`` is the hot
    path (CanMaster calls it for every TPDO, ~6000/s): one ``struct.unpack_from`` and a scale.
    """

    KIND: ClassVar[str] = "sensor"
    PROFILE: ClassVar[int] = 0
    EMCY_TABLE: ClassVar[Mapping[int, str]] = {}

    def __init__(
        self,
        network: canopen.Network,
        node_id: int,
        channels: Sequence[tuple[str, str]],
        *,
        name: str | None = None,
        heartbeat_ms: int = 100,
        stuck_limit: int | None = None,
        emcy_policy: EmcyPolicy = "flag",
        calibration: Mapping[str, Calibration] | None = None,
        od: str | None = None,
        sdo_timeout_s: float = 0.3,
    ) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"node id {node_id} outside 1..127")
        if not 0 <= heartbeat_ms <= 0xFFFF:
            raise ValueError(f"heartbeat_ms {heartbeat_ms} outside 0..65535")
        if emcy_policy not in _RANK:
            raise ValueError(f"emcy_policy {emcy_policy!r}: one of {sorted(_RANK)}")
        self.node_id = node_id
        self.channels: tuple[tuple[str, str], ...] = tuple((c, u) for c, u in channels)
        self.name = name or self.channels[0][0]
        self.heartbeat_ms = int(heartbeat_ms)
        self.stuck_limit = stuck_limit
        self.emcy_policy: EmcyPolicy = emcy_policy
        names = [c for c, _ in self.channels]
        cal = dict(calibration or {})
        unknown = set(cal) - set(names)
        if unknown:
            raise ValueError(
                f"calibration for unknown channel(s) {sorted(unknown)}; channels {names}"
            )
        self.calibration: tuple[Calibration, ...] = tuple(cal.get(c, Calibration()) for c in names)
        self.cob_id = 0
        self.payload_bytes = -1  # no frame decodes before commission()
        self.tpdo: Tpdo | None = None
        self.device_type: int | None = None
        self.remap_refused: str | None = None
        self._commissioned = False
        self._unpack: Callable[[bytes], tuple[int | float, ...]] = struct.Struct("<").unpack_from
        self.node = canopen.RemoteNode(node_id, build_od(od, node_id))
        self.node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
        network.add_node(self.node)

    @property
    def label(self) -> str:
        return f"{self.KIND} node 0x{self.node_id:02X} ({self.name})"

    @property
    def emcy_cob_id(self) -> int:
        return EMCY_COB_BASE + self.node_id

    # ------------------------------------------------------------------ SDO with typed errors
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

    # ------------------------------------------------------------------ bring-up
    def ping(self, attempts: int = 3) -> int:
        """SDO read of 0x1000 (device type), up to ``attempts`` times; returns it."""
        timeout = self.node.sdo.RESPONSE_TIMEOUT
        for _ in range(max(1, attempts)):
            try:
                data = self.node.sdo.upload(0x1000, 0)
            except SdoCommunicationError:
                continue
            except SdoAbortedError as e:
                raise SdoAbort(
                    self.label, "SDO read 0x1000:00 (device type)", self.node_id, 0x1000, 0, e.code
                ) from e
            if len(data) < 4:
                raise ProtocolError(
                    self.label,
                    "SDO read 0x1000:00 (device type)",
                    f"{len(data)} bytes, expected 4",
                    bytes(data),
                )
            self.device_type = struct.unpack_from("<I", data)[0]
            return self.device_type
        raise InstrumentTimeout(
            self.label,
            "SDO read 0x1000:00 (device type)",
            f"node 0x{self.node_id:02X} did not answer {max(1, attempts)} SDO "
            f"request(s) of {timeout:g} s each",
        )

    def commission(self, *, sync_counter: int = 0, sync_window_us: int = 0) -> None:
        """Configure the node for SYNC acquisition (order in the module docstring); node in PRE-OP."""
        self._commissioned = False
        self._check_profile()
        self.write(0x1017, 0, "H", self.heartbeat_ms)
        self._sync_settings(sync_counter, sync_window_us)
        maps = self._read_tpdos()
        number = self._find_carrier(maps)
        if number is None:
            found = "; ".join(
                f"TPDO{n}: {', '.join(map(str, self._entries(p))) or 'empty'}"
                for n, p in maps.items()
            )
            raise ProtocolError(
                self.label,
                "read TPDO mapping",
                f"no TPDO maps {self._wanted_text()} (read: {found or 'no TPDO'})",
            )
        pdo = maps[number]
        if self._switch(number, pdo, self._remap(self._entries(pdo))):
            self._read_pdo(number, pdo)
        if pdo.trans_type != 1 or not pdo.enabled:
            raise ProtocolError(
                self.label,
                f"read back TPDO{number}",
                f"transmission type {pdo.trans_type}, "
                f"{'valid' if pdo.enabled else 'not valid'}; wanted type 1, valid",
            )
        self.tpdo = self._verified(number, pdo)
        self._read_scaling(self.tpdo)
        self._build_decoder(self.tpdo)
        self.cob_id, self.payload_bytes = self.tpdo.cob_id, self.tpdo.dlc
        self._unsubscribe_canopen_pdos()
        self._commissioned = True
        log.info(
            "%s: TPDO%d 0x%03X type 1, DLC %d, mapping %s",
            self.label,
            number,
            self.cob_id,
            self.payload_bytes,
            ", ".join(map(str, self.tpdo.entries)),
        )

    def _check_profile(self) -> None:
        dt = self.device_type if self.device_type is not None else int(self.read(0x1000, 0, "I"))
        self.device_type = dt
        found = dt & 0xFFFF
        if found != self.PROFILE:
            raise ProtocolError(
                self.label,
                "read 0x1000:00 (device type)",
                f"device type 0x{dt:08X}: profile 0x{found:04X} "
                f"({PROFILES.get(found, 'unknown')}), expected 0x{self.PROFILE:04X} "
                f"({PROFILES.get(self.PROFILE, '?')}) for node 0x{self.node_id:02X}",
            )

    def _sync_settings(self, sync_counter: int, sync_window_us: int) -> None:
        have = self.try_read(0x1019, 0, "B")
        if have is None:
            if sync_counter:
                raise ProtocolError(
                    self.label,
                    "read 0x1019:00",
                    f"node has no SYNC counter object, SYNC counter {sync_counter} asked",
                )
        elif have != sync_counter:
            self.write(0x1019, 0, "B", sync_counter)
        if sync_window_us:
            window = self.try_read(0x1007, 0, "I")
            if window is None:
                log.info("%s: no 0x1007 (sync window), not set", self.label)
            elif window != sync_window_us:
                self.write(0x1007, 0, "I", sync_window_us)

    # ------------------------------------------------------------------ TPDO handling
    def _read_pdo(self, number: int, pdo: PdoMap) -> None:
        # canopen reads these only for types 254/255 and keeps old values otherwise: start clean
        pdo.inhibit_time = pdo.event_timer = pdo.sync_start_value = None
        try:
            pdo.read()
        except SdoAbortedError as e:
            raise SdoAbort(
                self.label, f"read TPDO{number}", self.node_id, 0x1800 + number - 1, 0, e.code
            ) from e
        except SdoCommunicationError as e:
            raise InstrumentTimeout(self.label, f"read TPDO{number}", f"no SDO answer ({e})") from e

    def _read_tpdos(self) -> dict[int, PdoMap]:
        """canopen's PdoMap.read() of every TPDO the node has (absent ones skipped)."""
        maps: dict[int, PdoMap] = {}
        assert self.node.tpdo.map is not None
        for number, pdo in self.node.tpdo.map.items():
            try:
                self._read_pdo(number, pdo)
            except SdoAbort as e:
                if e.code in _ABSENT:
                    continue
                raise
            maps[number] = pdo
        return maps

    @staticmethod
    def _entries(pdo: PdoMap) -> list[MapEntry]:
        return [MapEntry(v.index, v.subindex, v.length, v.offset or 0) for v in pdo.map if v.length]

    def _find_carrier(self, maps: Mapping[int, PdoMap]) -> int | None:
        hits = [n for n, p in maps.items() if self._carries(self._entries(p))]
        hits.sort(key=lambda n: (not maps[n].enabled, n))
        return hits[0] if hits else None

    def _switch(self, number: int, pdo: PdoMap, target: list[MapEntry] | None) -> bool:
        """Transmission type 1, event timer 0, PDO valid; mapping ``target`` if not None.

        canopen ``PdoMap.save()`` order (§0), writing only what must change; True if anything was
        written. A mapping refused with 0x06010002 on the count write (fixed mapping, JUMO) is kept;
        any other refusal restores the old mapping and COB-ID (best effort) and raises."""
        com, mp = 0x1800 + number - 1, 0x1A00 + number - 1
        cob = pdo.cob_id or pdo.predefined_cob_id or 0
        if cob > 0x7FF:
            raise ProtocolError(
                self.label, f"read TPDO{number}", f"COB-ID 0x{cob:X} is not an 11-bit id"
            )
        rtr = 0 if pdo.rtr_allowed else RTR_NOT_ALLOWED
        need_type = pdo.trans_type != 1
        need_timer = bool(pdo.event_timer)  # read by canopen only for types 254/255
        if not (need_type or need_timer or not pdo.enabled or target is not None):
            return False
        if pdo.enabled:
            self.write(com, 1, "I", cob | PDO_NOT_VALID | rtr)  # (1) PDO not valid
        if need_type:
            self.write(com, 2, "B", 1)  # (2) every SYNC
        if need_timer:
            self.write(com, 5, "H", 0)  #     event timer off
        if target is not None:  # (3)-(5) mapping
            old = self._entries(pdo)
            try:
                self.write(mp, 0, "B", 0)
            except SdoAbort as e:
                if e.code != 0x06010002:
                    self._restore(
                        number, old, cob | rtr | (0 if pdo.enabled else PDO_NOT_VALID), False
                    )
                    raise
                self.remap_refused = f"TPDO{number} mapping is fixed: {e.detail}"
                log.warning(
                    "%s: %s; keeping %s", self.label, self.remap_refused, ", ".join(map(str, old))
                )
            else:
                try:
                    for k, entry in enumerate(target, 1):
                        self.write(mp, k, "I", entry.raw)
                    self.write(mp, 0, "B", len(target))
                except (SdoAbort, InstrumentTimeout):
                    self._restore(
                        number, old, cob | rtr | (0 if pdo.enabled else PDO_NOT_VALID), True
                    )
                    raise
        self.write(com, 1, "I", cob | rtr)  # (6) PDO valid
        return True

    def _restore(self, number: int, old: Sequence[MapEntry], cob_raw: int, mapping: bool) -> None:
        """Best effort after a refused remap: the old mapping back, then the old COB-ID."""
        mp = 0x1A00 + number - 1
        try:
            if mapping:
                for k, entry in enumerate(old, 1):
                    self.write(mp, k, "I", entry.raw)
                self.write(mp, 0, "B", len(old))
            self.write(0x1800 + number - 1, 1, "I", cob_raw)
        except (SdoAbort, InstrumentTimeout) as e:
            log.error(
                "%s: could not restore TPDO%d after a refused remap: %s", self.label, number, e
            )

    def _verified(self, number: int, pdo: PdoMap) -> Tpdo:
        """The mapping as the node holds it. canopen drops entries of objects absent from the
        dictionary (a warning only); if the entry count disagrees, read the raw entries instead."""
        entries = self._entries(pdo)
        mp = 0x1A00 + number - 1
        count = int(self.read(mp, 0, "B"))
        if count != len(pdo.map):
            entries, offset = [], 0
            for k in range(1, count + 1):
                raw = int(self.read(mp, k, "I"))
                bits = raw & 0xFF
                if bits:
                    entries.append(MapEntry(raw >> 16, raw >> 8 & 0xFF, bits, offset))
                    offset += bits
        return Tpdo(number, pdo.cob_id or 0, int(pdo.trans_type or 0), tuple(entries))

    def _unsubscribe_canopen_pdos(self) -> None:
        """CanMaster decodes with a raw subscription (~2 µs, NOTES.md): drop canopen's callbacks."""
        net = self.node.network
        for pdo in (self.node.tpdo.map or {}).values():
            if pdo.cob_id and pdo.on_message in net.subscribers.get(pdo.cob_id, []):
                net.unsubscribe(pdo.cob_id, pdo.on_message)

    def _layout(
        self, tpdo: Tpdo, wanted: Sequence[tuple[int, int]]
    ) -> tuple[struct.Struct, list[int | None]]:
        """A struct for the frame that unpacks only the ``wanted`` (index, sub) objects (everything
        else is skipped by its mapped length), and each one's position in the unpacked tuple
        (None: not mapped)."""
        fmt, used = "<", 0
        pos: dict[tuple[int, int], int] = {}
        for e in tpdo.entries:
            key = (e.index, e.subindex)
            if key not in wanted or key in pos:
                continue
            code, tname = MAPPED_TYPES[e.index]
            size = struct.calcsize("<" + code)
            if e.offset % 8:
                raise ProtocolError(
                    self.label,
                    f"TPDO{tpdo.number} mapping",
                    f"{e} starts at bit {e.offset}, not on a byte boundary",
                )
            if size * 8 != e.bits:
                raise ProtocolError(
                    self.label,
                    f"TPDO{tpdo.number} mapping",
                    f"{e}: mapped with {e.bits} bits, {tname} has {size * 8}",
                )
            fmt += "x" * (e.offset // 8 - used) + code
            used = e.offset // 8 + size
            pos[key] = len(pos)
        fmt += "x" * (tpdo.dlc - used)
        return struct.Struct(fmt), [pos.get(k) for k in wanted]

    # ------------------------------------------------------------------ to be specialised
    def _carries(self, entries: Sequence[MapEntry]) -> bool:
        raise NotImplementedError

    def _wanted_text(self) -> str:
        raise NotImplementedError

    def _remap(self, entries: list[MapEntry]) -> list[MapEntry] | None:
        return None

    def _read_scaling(self, tpdo: Tpdo) -> None:
        pass

    def _build_decoder(self, tpdo: Tpdo) -> None:
        raise NotImplementedError

    # ------------------------------------------------------------------ hot path
    def decode(self, data: bytes) -> tuple[float, ...]:
        raise NotImplementedError

    def reported(self, data: bytes) -> tuple[float, ...]:
        """The reading a frame carries where ``decode`` says out of range (±inf); the class' own
        decode where it never does."""
        return self.decode(data)

    def quanta(self) -> dict[str, tuple[float, float]]:
        """channel -> (scale, offset) where the decoded value is ``count * scale + offset`` of an
        integer count in the frame (after commissioning; the session stores the counts)."""
        return {}

    def _dlc_error(self, data: bytes) -> ProtocolError:
        if not self._commissioned:
            return ProtocolError(
                self.label, "decode", "not commissioned: no mapping read yet", bytes(data)
            )
        return ProtocolError(
            self.label,
            f"TPDO{self.tpdo.number if self.tpdo else '?'} 0x{self.cob_id:03X}",
            f"DLC {len(data)}, the mapping read back gives {self.payload_bytes}",
            bytes(data),
        )

    # ------------------------------------------------------------------ EMCY
    def on_emcy(self, code: int, register: int, data: bytes) -> EmcyEvent:
        """Interpret an EMCY (§0): 0x0000 clears, anything else takes the sensor's policy."""
        meaning = emcy_meaning(code, self.EMCY_TABLE)
        effect: EmcyEffect = "clear" if code == 0 else self.emcy_policy
        return EmcyEvent(self.node_id, code, register, bytes(data), meaning, effect)

    # ------------------------------------------------------------------ display
    def identity(self) -> SensorIdentity:
        """For `rig devices`: 0x1018 identity, 0x1008–0x100A names where present, and the TPDO."""
        out: SensorIdentity = {"node_id": self.node_id, "kind": self.KIND, "name": self.name}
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
        if self.tpdo is not None:
            out |= {
                "tpdo": self.tpdo.number,
                "cob_id": f"0x{self.cob_id:03X}",
                "dlc": self.payload_bytes,
                "mapping": [str(e) for e in self.tpdo.entries],
            }
        if self.remap_refused:
            out["remap_refused"] = self.remap_refused
        return out

    def read_now(self) -> dict[str, float]:
        """One SDO reading of each channel in SI (display only, not on the rig clock)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ Instrument
    def identify(self) -> str:
        """The label and the 0x1018 identity (vendor, product code, revision, serial number)."""
        i = self.identity()
        hexed = {
            k: f"0x{v:08X}"
            for k in ("vendor", "product", "revision")
            if isinstance(v := i.get(k), int)
        }
        hexed["vendor"] = str(i.get("vendor_name", hexed.get("vendor", "")))
        parts = [
            f"{k} {hexed.get(k, i[k])}"
            for k in ("vendor", "product", "revision", "serial")
            if k in i
        ]
        name = i.get("device_name")
        return ", ".join([self.label + (f" {name}" if name else ""), *parts])

    def describe(self) -> list[Row]:
        """One SDO reading of each channel (`read_now`), with the channel's SI units."""
        units = dict(self.channels)
        return [Row(ch, v, units[ch]) for ch, v in self.read_now().items()]

    def safe_off(self) -> None:
        """Nothing to do: a sensor drives nothing."""

    def close(self) -> None:
        """Nothing of its own: the network is its master's (`CanMaster.close`)."""

    def _require_commissioned(self) -> None:
        if not self._commissioned:
            raise ProtocolError(self.label, "read_now", "not commissioned: scale not read yet")


# ---------------------------------------------------------------------------- CiA 404 pressure
#: 0x6150 status (JUMO [C], Danfoss [A]) -> decoded value: b1 alone over range (+inf), b2 alone
#: under range (-inf); any other status (b0 sensor faulty, unknown bits) is looked up as NaN
_STATUS_RANGE: dict[int, float] = {0x02: math.inf, 0x04: -math.inf}


class PressureTransducer(CanopenSensor):
    """CiA 404 pressure transducer, one channel in Pa (§4; rules in the module docstring).

    ``remap="real32"`` (rig file): replace the process value entry by 0x6130:01 REAL32 (WIKA 0x2090 →
    0x6130, §4), keeping the other entries; done in PRE-OP, refused → kept as is on a fixed mapping.
    """

    KIND = "pressure transducer"
    PROFILE = PROFILE_404
    VALUES: ClassVar[tuple[tuple[int, int], ...]] = ((0x6130, 1), (0x9130, 1), (0x2090, 0))
    STATUS: ClassVar[tuple[int, int]] = (0x6150, 1)

    def __init__(
        self,
        network: canopen.Network,
        node_id: int,
        channel: str,
        *,
        remap: Literal["none", "real32"] = "none",
        range_pa: tuple[float, float] | None = None,
        **kw: Unpack[SensorOptions],
    ) -> None:
        if remap not in ("none", "real32"):
            raise ValueError(f"remap {remap!r}: 'none' or 'real32'")
        if range_pa is not None and not range_pa[0] < range_pa[1]:
            raise ValueError(f"range_pa {range_pa}: low end below high end")
        self.remap = remap
        self.range_pa = range_pa  # the measuring range, Pa as the device reads (None: unknown)
        super().__init__(network, node_id, ((channel, "Pa"),), **kw)
        self.value_object: tuple[int, int] | None = None
        self.unit_code: int | None = None
        self.decimals: int | None = None
        self.factor = NAN  # device value -> Pa, before calibration
        self._iv: int = 0
        self._is: int | None = None
        self._k, self._o = NAN, 0.0
        self._lo, self._hi = -math.inf, math.inf  # range_pa in the mapped value's counts

    def _value_entry(self, entries: Sequence[MapEntry]) -> MapEntry | None:
        for e in entries:
            if (e.index, e.subindex) in self.VALUES:
                return e
        return None

    def _carries(self, entries: Sequence[MapEntry]) -> bool:
        return self._value_entry(entries) is not None

    def _wanted_text(self) -> str:
        return "0x6130:01 REAL32, 0x9130:01 INT32 or 0x2090:00 INT32"

    def _remap(self, entries: list[MapEntry]) -> list[MapEntry] | None:
        value = self._value_entry(entries)
        if self.remap != "real32" or value is None or value.index == 0x6130:
            return None
        out, offset = [], 0
        for e in entries:
            e = (
                MapEntry(0x6130, 1, 32, offset)
                if e is value
                else MapEntry(e.index, e.subindex, e.bits, offset)
            )
            out.append(e)
            offset += e.bits
        return out

    def _read_scaling(self, tpdo: Tpdo) -> None:
        value = self._value_entry(tpdo.entries)
        assert value is not None
        self.value_object = (value.index, value.subindex)
        sub = value.subindex or 1  # [A] 0x2090:00 uses 0x6131:01 / 0x6132:01
        code = self.try_read(0x6131, sub, "I")
        if code is None:
            raise ProtocolError(
                self.label, f"read 0x6131:{sub:02X}", "no physical unit object: scale unknown"
            )
        code = int(code)
        unit = UNITS_303_2.get(code >> 16 & 0xFF)
        if code & 0xFFFF or unit is None or unit[1] != "Pa":
            raise ProtocolError(
                self.label,
                f"read 0x6131:{sub:02X}",
                f"physical unit 0x{code:08X} ({unit_name(code)}) is not a pressure unit "
                f"(CiA 303-2 Pa 0x22 or bar 0x4E with a prefix)",
            )
        self.unit_code = code
        factor = unit[2] * 10.0 ** prefix_exponent(code >> 24 & 0xFF)
        if value.index != 0x6130:  # INT32: decimal digits
            digits = self.try_read(0x6132, sub, "B")
            if digits is None:
                raise ProtocolError(
                    self.label,
                    f"read 0x6132:{sub:02X}",
                    f"no decimal digits object for the INT32 value {value}: scale unknown",
                )
            self.decimals = int(digits)
            factor *= 10.0**-self.decimals
        self.factor = factor

    def _build_decoder(self, tpdo: Tpdo) -> None:
        st, pos = self._layout(tpdo, [self.value_object, self.STATUS])  # type: ignore[list-item]
        self._unpack = st.unpack_from
        self._iv, self._is = pos[0] or 0, pos[1]
        cal = self.calibration[0]
        self._k, self._o = self.factor * cal.scale, cal.offset
        if self.range_pa is not None:  # the factor is positive (a CiA 303-2 unit, a power of ten)
            self._lo, self._hi = self.range_pa[0] / self.factor, self.range_pa[1] / self.factor

    def decode(self, data: bytes) -> tuple[float, ...]:
        if len(data) != self.payload_bytes:
            raise self._dlc_error(data)
        r = self._unpack(data)
        if self._is is not None and (status := r[self._is]):
            return (_STATUS_RANGE.get(int(status), NAN),)
        x = r[self._iv]
        if x > self._hi:
            return (math.inf,)
        if x < self._lo:
            return (-math.inf,)
        return (x * self._k + self._o,)

    def reported(self, data: bytes) -> tuple[float, ...]:
        """The reading the frame carries, calibrated, whatever its status (for a trip message
        about an out-of-range sample; never a sample value)."""
        if len(data) != self.payload_bytes:
            raise self._dlc_error(data)
        return (self._unpack(data)[self._iv] * self._k + self._o,)

    def quanta(self) -> dict[str, tuple[float, float]]:
        if self.decimals is None or not math.isfinite(self._k):  # REAL32, or not commissioned
            return {}
        return {self.channels[0][0]: (self._k, self._o)}

    def identity(self) -> SensorIdentity:
        out = super().identity()
        if self.unit_code is not None and self.value_object is not None:
            index, sub = self.value_object
            out |= {
                "unit": unit_name(self.unit_code),
                "decimals": self.decimals,
                "value_object": f"0x{index:04X}:{sub:02X}",
            }
        return out

    def read_now(self) -> dict[str, float]:
        self._require_commissioned()
        assert self.value_object is not None
        index, sub = self.value_object
        raw = self.read(index, sub, MAPPED_TYPES[index][0])
        if self._is is not None and self.read(*self.STATUS, "B"):
            return {self.channels[0][0]: NAN}
        return {self.channels[0][0]: raw * self._k + self._o}


# ---------------------------------------------------------------------------- CiA 406 position
class PositionSensor(CanopenSensor):
    """CiA 406 Temposonics-style position sensor: x_L [m] (and v_L [m/s]) (§5).

    Commissioning disables the shipped 1 ms event timer (type 254 → 1, timer 0) and enables the
    heartbeat; 0x6005 steps are read once; 0x6503 bit 0 (missing magnet) is read at commissioning.
    """

    KIND = "position sensor"
    PROFILE = PROFILE_406
    EMCY_TABLE: ClassVar[Mapping[int, str]] = {
        0x0000: "error reset or no error",
        0x3100: "main voltage",
        0x5000: "device hardware",
        0x6300: "data set",
        0x8100: "communication",
        0x8110: "CAN overrun (objects lost)",
        0x8120: "CAN in error or heartbeat error",
        0x8130: "life guard or heartbeat error",
        0x8140: "recovered from bus off",
        0x8150: "CAN ID collision",
        0x8210: "PDO not processed due to length error",
        0xFF00: "magnet missing",  # 0xFF00 [A]
    }
    POSITION, VELOCITY, AREA = (0x6020, 1), (0x6030, 1), (0x6400, 1)

    def __init__(
        self,
        network: canopen.Network,
        node_id: int,
        channels: Sequence[str] = ("x_L", "v_L"),
        **kw: Unpack[SensorOptions],
    ) -> None:
        if not 1 <= len(channels) <= 2:
            raise ValueError("channels: (position,) or (position, velocity)")
        units = ("m", "m/s")
        super().__init__(network, node_id, [(c, units[i]) for i, c in enumerate(channels)], **kw)
        self.position_step_nm: int | None = None
        self.velocity_step: int | None = None  # in 0.01 mm/s
        self.magnet_missing = False
        self._power_on_pending = True
        self._ix: int = 0
        self._iv: int | None = None
        self._ia: int | None = None
        self._kx = self._ox = self._kv = self._ov = NAN
        self._nan: tuple[float, ...] = (NAN,) * len(self.channels)

    def expect_power_on(self) -> None:
        """The node was reset: its next EMCY is the meaningless power-on one (§5) until commissioned."""
        self._power_on_pending = True
        self._commissioned = False

    def _carries(self, entries: Sequence[MapEntry]) -> bool:
        keys = {(e.index, e.subindex) for e in entries}
        return self.POSITION in keys

    def _wanted_text(self) -> str:
        return "0x6020:01 position"

    def _read_scaling(self, tpdo: Tpdo) -> None:
        keys = {(e.index, e.subindex) for e in tpdo.entries}
        if len(self.channels) > 1 and self.VELOCITY not in keys:
            raise ProtocolError(
                self.label,
                f"TPDO{tpdo.number} mapping",
                f"channel {self.channels[1][0]} needs 0x6030:01 velocity, mapping is "
                f"{', '.join(map(str, tpdo.entries))}",
            )
        step = int(self.read(0x6005, 1, "I"))
        vstep = int(self.read(0x6005, 2, "I")) if len(self.channels) > 1 else 1
        if step <= 0 or vstep <= 0:
            raise ProtocolError(
                self.label,
                "read 0x6005",
                f"measuring steps {step} × 0.001 µm, {vstep} × 0.01 mm/s: must be positive",
            )
        self.position_step_nm, self.velocity_step = step, vstep
        alarms = self.try_read(0x6503, 0, "H")
        self.magnet_missing = bool(alarms is not None and int(alarms) & 0x0001)

    def _build_decoder(self, tpdo: Tpdo) -> None:
        st, pos = self._layout(tpdo, [self.POSITION, self.VELOCITY, self.AREA])
        self._unpack = st.unpack_from
        self._ix, self._iv, self._ia = (
            pos[0] or 0,
            pos[1] if len(self.channels) > 1 else None,
            pos[2],
        )
        cx = self.calibration[0]
        self._kx, self._ox = (self.position_step_nm or 0) * 1e-9 * cx.scale, cx.offset
        if len(self.channels) > 1:
            cv = self.calibration[1]
            self._kv, self._ov = (self.velocity_step or 0) * 1e-5 * cv.scale, cv.offset
        self._nan = (NAN,) * len(self.channels)

    def decode(self, data: bytes) -> tuple[float, ...]:
        if len(data) != self.payload_bytes:
            raise self._dlc_error(data)
        r = self._unpack(data)
        if self.magnet_missing or (self._ia is not None and int(r[self._ia]) & 0x01):
            return self._nan
        if self._iv is None:
            return (r[self._ix] * self._kx + self._ox,)
        return (r[self._ix] * self._kx + self._ox, r[self._iv] * self._kv + self._ov)

    def quanta(self) -> dict[str, tuple[float, float]]:
        q = ((self._kx, self._ox), (self._kv, self._ov))
        return {c: q[i] for i, (c, _u) in enumerate(self.channels) if math.isfinite(q[i][0])}

    def on_emcy(self, code: int, register: int, data: bytes) -> EmcyEvent:
        meaning = emcy_meaning(code, self.EMCY_TABLE)
        effect: EmcyEffect
        if code == 0:
            self.magnet_missing = False
            effect = "clear"
        elif self._power_on_pending and not self._commissioned:
            self._power_on_pending = False
            meaning, effect = (
                f"power-on EMCY (no meaningful content, §5); code reads {meaning}",
                "ignore",
            )
        elif code == 0xFF00 or register & 0x80:
            self.magnet_missing = True
            meaning = f"{meaning}; position invalid (magnet missing / transducer error)"
            effect = self.emcy_policy if _RANK[self.emcy_policy] >= _RANK["flag"] else "flag"
        else:
            effect = self.emcy_policy
        return EmcyEvent(self.node_id, code, register, bytes(data), meaning, effect)

    def identity(self) -> SensorIdentity:
        out = super().identity()
        if self.position_step_nm is not None:
            out |= {
                "position_step_nm": self.position_step_nm,
                "velocity_step_mm_s": (self.velocity_step or 0) * 0.01,
                "magnet_missing": self.magnet_missing,
            }
        return out

    def read_now(self) -> dict[str, float]:
        self._require_commissioned()
        alarms = self.try_read(0x6503, 0, "H")
        invalid = self.magnet_missing or bool(alarms is not None and int(alarms) & 1)
        x = NAN if invalid else int(self.read(0x6020, 1, "i")) * self._kx + self._ox
        out = {self.channels[0][0]: x}
        if len(self.channels) > 1:
            v = NAN if invalid else int(self.read(0x6030, 1, "h")) * self._kv + self._ov
            out[self.channels[1][0]] = v
        return out


# ---------------------------------------------------------------------------- CiA 401 analog in
class CurrentMonitor(CanopenSensor):
    """CiA 401 analog-input module sampling the amplifier's current/voltage monitor outputs (§3).

    ``inputs``: the module's sub-indices of the two inputs (coil current, coil voltage); the TPDO that
    maps both (as 0x6402 INT32 or 0x6401 INT16) is used. Counts → volts → A and V by the factors given.
    """

    KIND = "current monitor"
    PROFILE = PROFILE_401

    def __init__(
        self,
        network: canopen.Network,
        node_id: int,
        channels: Sequence[str] = ("i_coil", "u_coil"),
        *,
        inputs: tuple[int, int] = (1, 2),
        volts_per_count: float,
        amps_per_volt: float,
        volts_per_volt: float,
        **kw: Unpack[SensorOptions],
    ) -> None:
        if len(channels) != 2 or len(inputs) != 2:
            raise ValueError("channels and inputs: two each (current, voltage)")
        if not all(1 <= s <= 254 for s in inputs):
            raise ValueError(f"inputs {inputs}: sub-indices 1..254")
        super().__init__(network, node_id, [(channels[0], "A"), (channels[1], "V")], **kw)
        self.inputs = tuple(inputs)
        self.volts_per_count = float(volts_per_count)
        self.amps_per_volt = float(amps_per_volt)
        self.volts_per_volt = float(volts_per_volt)
        self.input_object: int | None = None
        self._ia = self._ib = 0
        self._ki = self._oi = self._ku = self._ou = NAN

    def _object(self, entries: Sequence[MapEntry]) -> int | None:
        keys = {(e.index, e.subindex) for e in entries}
        for index in (0x6402, 0x6401):
            if all((index, s) in keys for s in self.inputs):
                return index
        return None

    def _carries(self, entries: Sequence[MapEntry]) -> bool:
        return self._object(entries) is not None

    def _wanted_text(self) -> str:
        return f"inputs {self.inputs} of 0x6402 (INT32) or 0x6401 (INT16) in one TPDO"

    def _read_scaling(self, tpdo: Tpdo) -> None:
        self.input_object = self._object(tpdo.entries)

    def _build_decoder(self, tpdo: Tpdo) -> None:
        assert self.input_object is not None
        st, pos = self._layout(tpdo, [(self.input_object, s) for s in self.inputs])
        self._unpack = st.unpack_from
        self._ia, self._ib = pos[0] or 0, pos[1] or 0
        ci, cu = self.calibration
        self._ki, self._oi = self.volts_per_count * self.amps_per_volt * ci.scale, ci.offset
        self._ku, self._ou = self.volts_per_count * self.volts_per_volt * cu.scale, cu.offset

    def decode(self, data: bytes) -> tuple[float, ...]:
        if len(data) != self.payload_bytes:
            raise self._dlc_error(data)
        r = self._unpack(data)
        return (r[self._ia] * self._ki + self._oi, r[self._ib] * self._ku + self._ou)

    def quanta(self) -> dict[str, tuple[float, float]]:
        q = ((self._ki, self._oi), (self._ku, self._ou))
        return {c: q[i] for i, (c, _u) in enumerate(self.channels) if math.isfinite(q[i][0])}

    def identity(self) -> SensorIdentity:
        out = super().identity()
        if self.input_object is not None:
            out |= {
                "inputs": [f"0x{self.input_object:04X}:{s:02X}" for s in self.inputs],
                "volts_per_count": self.volts_per_count,
            }
        return out

    def read_now(self) -> dict[str, float]:
        self._require_commissioned()
        assert self.input_object is not None
        fmt = MAPPED_TYPES[self.input_object][0]
        a, b = (self.read(self.input_object, s, fmt) for s in self.inputs)
        return {
            self.channels[0][0]: a * self._ki + self._oi,
            self.channels[1][0]: b * self._ku + self._ou,
        }


# ---------------------------------------------------------------------------- rig defaults
DEFAULT_PRESSURE_NODES: dict[str, int] = {"p_ch": 0x11, "p_h": 0x12, "p_l": 0x13, "p_acc": 0x14}
DEFAULT_POSITION_NODE = 0x20


def rig_sensors(
    network: canopen.Network,
    pressure_nodes: Mapping[str, int] | None = None,
    position_node: int = DEFAULT_POSITION_NODE,
    **kw: Unpack[SensorOptions],
) -> list[CanopenSensor]:
    """The rig's four pressure transducers and the position sensor with default node ids."""
    nodes = pressure_nodes or DEFAULT_PRESSURE_NODES
    sensors: list[CanopenSensor] = [
        PressureTransducer(network, nid, ch, **kw) for ch, nid in nodes.items()
    ]
    sensors.append(PositionSensor(network, position_node, **kw))
    return sensors


__all__ = [
    "Calibration",
    "EmcyPolicy",
    "EmcyEvent",
    "CanopenSensor",
    "SensorIdentity",
    "PressureTransducer",
    "PositionSensor",
    "CurrentMonitor",
    "SdoAbort",
    "MapEntry",
    "Tpdo",
    "EMCY_COB_BASE",
    "PROFILES",
    "PROFILE_401",
    "PROFILE_404",
    "PROFILE_406",
    "UNITS_303_2",
    "SDO_ABORTS",
    "EMCY_CODES",
    "EMCY_CLASSES",
    "ERROR_REGISTER_BITS",
    "VENDORS",
    "MAPPED_TYPES",
    "SensorOptions",
    "emcy_meaning",
    "sdo_abort_meaning",
    "unit_name",
    "prefix_exponent",
    "build_od",
    "master_objects",
    "rig_sensors",
    "DEFAULT_PRESSURE_NODES",
    "DEFAULT_POSITION_NODE",
]
