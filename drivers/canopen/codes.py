"""The CANopen codes and tables the master side reads: device profiles, CiA 303-2 units, SDO abort
and EMCY meanings, the data types a TPDO may map."""

from __future__ import annotations

import math
from collections.abc import Mapping

from canopen import objectdictionary as odm
from canopen.sdo import SdoAbortedError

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
