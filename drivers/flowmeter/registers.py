"""The flow meter's register maps and their byte orders: the codec the driver and the simulator share.

A `RegisterMap` says which register holds the volume flow, the totaliser and the status, in which
type and unit, read with which function code, and which status values mean "measurement valid";
two presets ship (`PROMASS_83`, `SITRANS_F_MASS_6000`). The byte orders are those of E+H register
4915 (see `drivers.flowmeter.driver`). `crc16_modbus` is the RTU frame check (the simulator frames
its own replies with it; the driver's framing is pymodbus's).
"""

from __future__ import annotations

import dataclasses
import struct
from dataclasses import dataclass, field
from typing import Any, Literal

LPM_PER_M3S = 60_000.0
L_PER_M3 = 1_000.0
M3H_PER_M3S = 3_600.0

ByteOrder = Literal["0-1-2-3", "3-2-1-0", "2-3-0-1", "1-0-3-2"]
BYTE_ORDERS: tuple[str, ...] = ("0-1-2-3", "3-2-1-0", "2-3-0-1", "1-0-3-2")
E_H_4915_CODES: dict[int, str] = {0: "0-1-2-3", 1: "3-2-1-0", 2: "2-3-0-1", 3: "1-0-3-2"}
WORD_ORDER_ALIASES: dict[str, str] = {"big": "3-2-1-0", "little": "1-0-3-2"}
RegType = Literal["float32", "float64", "int16", "uint16", "string"]
MODBUS_EXCEPTIONS = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "device failure",
    5: "acknowledge",
    6: "device busy",
}


def _swaps(byte_order: str) -> tuple[bool, bool]:
    """(reverse the register order, swap the two bytes inside each register) of `byte_order`.

    E+H number a FLOAT's bytes 3 (most significant: sign and exponent) down to 0, and the option
    lists them in the order they are sent (INSTRUMENTS.md §6). In big-endian letters A B C D:
    3-2-1-0 = A B C D, 1-0-3-2 = C D A B (factory), 2-3-0-1 = B A D C, 0-1-2-3 = D C B A."""
    if byte_order not in BYTE_ORDERS:
        raise ValueError(f"byte order must be one of {BYTE_ORDERS}, not {byte_order!r}")
    return byte_order in ("1-0-3-2", "0-1-2-3"), byte_order in ("2-3-0-1", "0-1-2-3")


def registers_to_bytes(regs: list[int], byte_order: str) -> bytes:
    """The big-endian value bytes (A B C D ...) carried by `regs` in `byte_order`."""
    words, swap = _swaps(byte_order)
    regs = list(reversed(regs)) if words else list(regs)
    out = bytearray()
    for r in regs:
        hi, lo = (r >> 8) & 0xFF, r & 0xFF
        out += bytes((lo, hi)) if swap else bytes((hi, lo))
    return bytes(out)


def bytes_to_registers(data: bytes, byte_order: str) -> list[int]:
    """Inverse of `registers_to_bytes` (used by tests and for documentation)."""
    words, swap = _swaps(byte_order)
    regs = [
        (data[i + 1] << 8 | data[i]) if swap else (data[i] << 8 | data[i + 1])
        for i in range(0, len(data), 2)
    ]
    return list(reversed(regs)) if words else regs


def integer_of(reg: int, byte_order: str) -> int:
    """An INTEGER register's value: MSB first under 1-0-3-2 and 3-2-1-0, LSB first under the two
    orders that swap the bytes inside a register (2-3-0-1, 0-1-2-3)."""
    return ((reg & 0xFF) << 8 | reg >> 8) if _swaps(byte_order)[1] else reg


@dataclass(frozen=True)
class Quantity:
    """One value in the meter's map. `address` is the 0-based PDU address (as on the wire).
    SI value = raw value × `si_factor` (e.g. L/min -> m³/s: 1/60000); `unit` is the meter's
    unit, for messages. `n_registers` is needed only for "string" (two characters a register,
    high byte first)."""

    address: int
    type: RegType = "float32"
    si_factor: float = 1.0
    unit: str = ""
    n_registers: int = 0

    @property
    def count(self) -> int:
        return {"float32": 2, "float64": 4, "int16": 1, "uint16": 1}.get(
            self.type, self.n_registers
        )

    def decode(self, regs: list[int], byte_order: str) -> float | int | str:
        if self.type == "uint16":
            return integer_of(regs[0], byte_order)
        if self.type == "int16":
            v = integer_of(regs[0], byte_order)
            return v - 0x10000 if v & 0x8000 else v
        if self.type == "string":
            raw = b"".join(r.to_bytes(2, "big") for r in regs)
            return raw.decode("ascii", "replace").rstrip("\x00 ")
        data = registers_to_bytes(regs, byte_order)
        return float(struct.unpack(">f" if self.type == "float32" else ">d", data)[0])


@dataclass(frozen=True)
class RegisterMap:
    """Where a meter keeps its values, and its factory serial settings."""

    name: str
    volume_flow: Quantity
    totalizer: Quantity
    status: Quantity | None = None
    mass_flow: Quantity | None = None
    temperature: Quantity | None = None
    identity: Quantity | None = None
    function_code: Literal[3, 4] = 3
    status_ok: frozenset[int] = field(default_factory=lambda: frozenset({1}))
    device_id: int = 1  # factory settings (the defaults of FlowMeter.open)
    baudrate: int = 19200
    parity: Literal["E", "O", "N"] = "E"
    stopbits: int = 1
    byte_order: ByteOrder = "3-2-1-0"
    note: str = ""
    #: PDU address = the manual's register number + pdu_offset (E+H numbers taken 1-based: -1)
    pdu_offset: int = 0
    #: the manual's register numbers of the scan list (5001-5016) and of its data area (5051, two
    #: registers a slot); None: the meter has none, each quantity is read where it is
    scan_list: tuple[int, int] | None = None
    scan_slots: int = 16
    #: the manual's reply delay register (a float, ms), and its access times (worst case, s): a
    #: register read directly, and the scan list's buffer
    reply_delay_register: int | None = None
    direct_access_s: float = 0.0
    scan_access_s: float = 0.0

    def __post_init__(self) -> None:
        if self.function_code not in (3, 4):
            raise ValueError("function_code must be 3 or 4")
        for name, q in self.quantities().items():
            if q.count < 1 or not 0 <= q.address <= 0xFFFF - q.count + 1:
                raise ValueError(f"{self.name}: {name}: bad address/size")

    def quantities(self) -> dict[str, Quantity]:
        names = ("volume_flow", "totalizer", "status", "mass_flow", "temperature", "identity")
        return {n: q for n in names if (q := getattr(self, n)) is not None}

    def shifted(self, delta: int) -> RegisterMap:
        """The same map with every address moved by `delta` (the 0- vs 1-based question)."""
        # Any: replace() takes several fields' types; mypy checks a ** dict's value type against each
        moved: dict[str, Any] = {
            n: dataclasses.replace(q, address=q.address + delta)
            for n, q in self.quantities().items()
        }
        return dataclasses.replace(
            self, name=f"{self.name}{delta:+d}", pdu_offset=self.pdu_offset + delta, **moved
        )

    def pdu(self, number: int) -> int:
        """The PDU address of the manual's register `number`."""
        return number + self.pdu_offset

    def number(self, q: Quantity) -> int:
        """The manual's register number of `q` (what a scan list entry holds)."""
        return q.address - self.pdu_offset


PROMASS_83 = RegisterMap(
    name="PROMASS_83",
    mass_flow=Quantity(2006, "float32", 1.0 / M3H_PER_M3S, "kg/h"),
    volume_flow=Quantity(2008, "float32", 1.0 / LPM_PER_M3S, "L/min"),
    temperature=Quantity(2016, "float32", 1.0, "°C"),
    totalizer=Quantity(2609, "float32", 1.0 / L_PER_M3, "L"),
    status=Quantity(6858, "uint16"),
    function_code=3,
    status_ok=frozenset({1}),
    device_id=247,
    baudrate=19200,
    parity="E",
    stopbits=1,
    byte_order="1-0-3-2",
    note="E+H register numbers taken as 1-based: PDU = number - 1 [A]",
    pdu_offset=-1,
    scan_list=(5001, 5051),
    reply_delay_register=4916,
    direct_access_s=0.050,  # "typically 25-50 ms" direct, 3-5 ms from the scan list's buffer
    scan_access_s=0.005,
)

SITRANS_F_MASS_6000 = RegisterMap(
    name="SITRANS_F_MASS_6000",
    mass_flow=Quantity(3000, "float32", 1.0, "kg/s"),
    volume_flow=Quantity(3002, "float32", 1.0, "m³/s"),
    temperature=Quantity(3006, "float32", 1.0, "°C"),
    totalizer=Quantity(3014, "float64", 1.0, "m³"),
    status=None,
    function_code=3,
    device_id=1,
    baudrate=19200,
    parity="E",
    stopbits=1,
    byte_order="3-2-1-0",
    note="0-based holding-register addresses from the manual; no status register; big-endian [A]",
)

PRESETS: dict[str, RegisterMap] = {m.name: m for m in (PROMASS_83, SITRANS_F_MASS_6000)}

#: the units a register map may give each quantity, with their SI factor (SI = raw × factor;
#: temperature stays in °C). "m3" is accepted for "m³".
UNITS: dict[str, dict[str, float]] = {
    "volume_flow": {
        "L/min": 1.0 / LPM_PER_M3S,
        "L/s": 1e-3,
        "L/h": 1e-3 / 3600.0,
        "mL/min": 1e-6 / 60.0,
        "m³/s": 1.0,
        "m³/min": 1.0 / 60.0,
        "m³/h": 1.0 / M3H_PER_M3S,
    },
    "totalizer": {"L": 1.0 / L_PER_M3, "mL": 1e-6, "m³": 1.0},
    "mass_flow": {
        "kg/s": 1.0,
        "kg/min": 1.0 / 60.0,
        "kg/h": 1.0 / 3600.0,
        "g/s": 1e-3,
        "g/min": 1e-3 / 60.0,
    },
    "temperature": {"°C": 1.0},
    "status": {"": 1.0},
    "identity": {"": 1.0},
}
QUANTITY_NAMES: tuple[str, ...] = tuple(UNITS)
REQUIRED_QUANTITIES = ("volume_flow", "totalizer")


def quantity(
    name: str, address: int, reg_type: RegType = "float32", unit: str = "", n_registers: int = 0
) -> Quantity:
    """A map entry from the rig file's words: `unit` must be one of UNITS[name]; a status is an
    integer and an identity a string (ValueError names what is allowed)."""
    if name not in UNITS:
        raise ValueError(f"unknown quantity {name!r} (quantities: {', '.join(QUANTITY_NAMES)})")
    unit = unit.replace("m3", "m³").replace("degC", "°C")
    if unit not in UNITS[name]:
        allowed = (
            ", ".join(repr(u) for u in UNITS[name])
            if name not in ("status", "identity")
            else "none"
        )
        raise ValueError(f"{name}: unit {unit!r} is not allowed (allowed: {allowed})")
    if name == "status" and reg_type not in ("uint16", "int16"):
        raise ValueError(f"status: type must be uint16 or int16, not {reg_type}")
    if name == "identity" and reg_type != "string":
        raise ValueError(f"identity: type must be string, not {reg_type}")
    if name not in ("status", "identity") and reg_type not in ("float32", "float64"):
        raise ValueError(f"{name}: type must be float32 or float64, not {reg_type}")
    if reg_type == "string" and not 1 <= n_registers <= 125:
        raise ValueError(f"{name}: a string needs registers: 1..125, not {n_registers}")
    return Quantity(address, reg_type, UNITS[name][unit], unit, n_registers)


def custom_map(
    base: RegisterMap,
    entries: dict[str, Quantity | None],
    *,
    function_code: Literal[3, 4] | None = None,
    status_ok: frozenset[int] | None = None,
) -> RegisterMap:
    """`base` (a preset) with the rig file's entries: a Quantity replaces the preset's, None
    removes it (not allowed for the volume flow and the totaliser, which every reading needs)."""
    for n in entries:
        if n not in UNITS:
            raise ValueError(f"unknown quantity {n!r} (quantities: {', '.join(QUANTITY_NAMES)})")
        if entries[n] is None and n in REQUIRED_QUANTITIES:
            raise ValueError(f"{n} cannot be removed: every reading needs it")
    changed: dict[str, Any] = dict(entries)  # Any: replace()'s fields of several types (above)
    if function_code is not None:
        changed["function_code"] = function_code
    if status_ok is not None:
        changed["status_ok"] = frozenset(status_ok)
    if not changed:
        return base
    return dataclasses.replace(base, name=f"{base.name} (rig file)", **changed)


def resolve_byte_order(byte_order: str | None, word_order: str | None, default: str) -> str:
    """`byte_order` (one of BYTE_ORDERS) or the legacy `word_order` ("big"/"little")."""
    wo = None
    if word_order is not None:
        wo = WORD_ORDER_ALIASES.get(word_order, word_order)
        if wo not in BYTE_ORDERS:
            raise ValueError(
                f"word_order must be 'big' or 'little' (or a byte order), not {word_order!r}"
            )
    if byte_order is not None:
        if byte_order not in BYTE_ORDERS:
            raise ValueError(f"byte order must be one of {BYTE_ORDERS}, not {byte_order!r}")
        if wo is not None and wo != byte_order:
            raise ValueError(f"byte_order {byte_order!r} contradicts word_order {word_order!r}")
        return byte_order
    return wo if wo is not None else default


def crc16_modbus(data: bytes) -> int:
    """CRC-16/MODBUS of `data` (sent low byte first)."""
    crc = 0xFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc
