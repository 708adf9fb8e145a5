"""Flow meter driver: a Modbus RTU flow meter (RS485), read-only, polled at 10–20 Hz.

The meter's register map is data (`RegisterMap`), not code: which register holds the volume flow,
the totaliser and the status, in which type and unit, read with which function code, and which
status values mean "measurement valid". Two presets ship (see INSTRUMENTS.md §6):

``PROMASS_83`` — Endress+Hauser Proline Promass 83 (the built-in default)
    ===================  ===========  =======  ==========================================
    quantity             E+H "reg."   PDU      type / unit
    ===================  ===========  =======  ==========================================
    mass flow            2007         2006     float32, kg/h  [A] configured unit
    volume flow          2009 [A]     2008     float32, L/min [A] configured unit (the rig's
                                               commissioning setting; factory units differ)
    temperature          2017         2016     float32, °C
    totaliser 1          2610         2609     float32, L     [A] assigned to volume, unit L
    system condition     6859         6858     integer, 1 = system OK
    ===================  ===========  =======  ==========================================

    **[A] choice**: E+H's register numbers are taken as 1-based ("register 2007" is PDU address
    2006 on the wire, ``F7 03 07 D6 00 02 ...``). If a meter at commissioning answers exception
    02 or a nonsense value, try ``PROMASS_83.shifted(+1)`` (PDU = E+H number). FC 03 (FC 04 is
    identical on this meter). Factory serial settings: address 247, 19200 baud, 8E1, byte order
    1-0-3-2 (register 4915 = 3).

``SITRANS_F_MASS_6000`` — Siemens SITRANS F MASS 6000 with the Modbus module
    3000 mass flow kg/s, 3002 volume flow m³/s, 3006 sensor temperature °C (float32),
    3014 totaliser 1 (float64, **[A]** m³: assigned to volume); addresses as the manual's 0-based
    ones, used as PDU addresses directly. FC 03 (holding registers). No status register in our
    reference: validity comes from NaN only ([A]). Byte order 0-1-2-3 and address 1 are **[A]**
    defaults; framing 8E1 (register 530 = 0), 19200 baud (529 = 4).

Byte order (E+H register 4915)
------------------------------
A float32 is the four bytes ``A B C D`` of its IEEE 754 big-endian representation (A holds the
sign and the high exponent bits, D the lowest mantissa bits). The byte-order code lists, for the
four byte positions on the wire (first register's high byte, first register's low byte, second
register's high byte, second register's low byte), which byte of ``A B C D`` (0 = A ... 3 = D) is
sent there:

==========  ===============  ==============================================
code        on the wire      i.e.
==========  ===============  ==============================================
"0-1-2-3"   A B  C D         big-endian (Modbus "big"): high word first
"2-3-0-1"   C D  A B         word-swapped ("little" word order)
"1-0-3-2"   B A  D C         bytes swapped inside each register (E+H factory)
"3-2-1-0"   D C  B A         fully reversed (little-endian)
==========  ===============  ==============================================

The same two independent choices apply to a float64 ``A..H`` (four registers): "2-3-0-1" and
"3-2-1-0" reverse the register order, "1-0-3-2" and "3-2-1-0" swap the bytes inside each
register. Whether E+H numbers the bytes this way (0 = most significant) or the other way round is
**[A]**: the other reading swaps 0-1-2-3 ↔ 3-2-1-0 and 1-0-3-2 ↔ 2-3-0-1. Confirm once at
commissioning against a known value (the simulator follows the table above). The legacy keyword
``word_order`` maps "big" → "0-1-2-3" and "little" → "2-3-0-1".

Wire protocol
-------------
pymodbus does the framing (address, function, data, CRC-16/MODBUS); the driver only issues FC 03 or
FC 04 reads and **never writes** (the meter's parameters are EEPROM-backed, ~10⁶ writes). One
`read()` reads the volume flow, the totaliser and the status, merging registers that are
contiguous into one request (Promass 83: three requests, 2008–2009, 2609–2610, 6858). The reading
is stamped with the rig time at the midpoint of those requests; `uncertainty_s` is half their
duration. After a failed request the driver drains the line until it has been quiet for one
timeout (RTU has no transaction id; a late reply must not be taken for the next answer).

Errors: no reply within `timeout_s` -> `InstrumentTimeout` (or `ChecksumError` if a reply with a
bad CRC-16 arrived and was discarded); a Modbus exception response -> `ModbusError` with the
exception code; a reply of the wrong size -> `ProtocolError`. A NaN value, or a status not in the
map's `status_ok`, gives `valid=False` with the values NaN. `poll(rate_hz, n)` turns failed
requests into invalid readings instead of raising.
"""
from __future__ import annotations

import logging

import dataclasses
import math
import struct
from dataclasses import dataclass, field
from typing import Any, Literal

from pymodbus.client import ModbusSerialClient
from pymodbus.exceptions import ModbusException
from pymodbus.framer import FramerType
from pymodbus.framer.rtu import FramerRTU

from .clock import RigClock
from .errors import (
    ChecksumError,
    InstrumentError,
    InstrumentTimeout,
    ModbusError,
    ProtocolError,
)
from .transport import Transport, drain, open_serial

LPM_PER_M3S = 60_000.0
L_PER_M3 = 1_000.0
M3H_PER_M3S = 3_600.0

ByteOrder = Literal["0-1-2-3", "3-2-1-0", "2-3-0-1", "1-0-3-2"]
BYTE_ORDERS: tuple[str, ...] = ("0-1-2-3", "3-2-1-0", "2-3-0-1", "1-0-3-2")
E_H_4915_CODES: dict[int, str] = {0: "0-1-2-3", 1: "3-2-1-0", 2: "2-3-0-1", 3: "1-0-3-2"}
WORD_ORDER_ALIASES: dict[str, str] = {"big": "0-1-2-3", "little": "2-3-0-1"}
RegType = Literal["float32", "float64", "int16", "uint16", "string"]
MODBUS_EXCEPTIONS = {1: "illegal function", 2: "illegal data address", 3: "illegal data value",
                     4: "device failure", 5: "acknowledge", 6: "device busy"}


def _swaps(byte_order: str) -> tuple[bool, bool]:
    """(reverse the register order, swap the two bytes inside each register)."""
    if byte_order not in BYTE_ORDERS:
        raise ValueError(f"byte order must be one of {BYTE_ORDERS}, not {byte_order!r}")
    return byte_order in ("2-3-0-1", "3-2-1-0"), byte_order in ("1-0-3-2", "3-2-1-0")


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
    regs = [(data[i + 1] << 8 | data[i]) if swap else (data[i] << 8 | data[i + 1])
            for i in range(0, len(data), 2)]
    return list(reversed(regs)) if words else regs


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
        return {"float32": 2, "float64": 4, "int16": 1, "uint16": 1}.get(self.type, self.n_registers)

    def decode(self, regs: list[int], byte_order: str) -> float | int | str:
        if self.type == "uint16":
            return regs[0]
        if self.type == "int16":
            return regs[0] - 0x10000 if regs[0] & 0x8000 else regs[0]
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
    device_id: int = 1                    # factory settings (the defaults of FlowMeter.open)
    baudrate: int = 19200
    parity: Literal["E", "O", "N"] = "E"
    stopbits: int = 1
    byte_order: ByteOrder = "0-1-2-3"
    note: str = ""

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
        moved: dict[str, Any] = {n: dataclasses.replace(q, address=q.address + delta)
                                 for n, q in self.quantities().items()}
        return dataclasses.replace(self, name=f"{self.name}{delta:+d}", **moved)


PROMASS_83 = RegisterMap(
    name="PROMASS_83",
    mass_flow=Quantity(2006, "float32", 1.0 / M3H_PER_M3S, "kg/h"),
    volume_flow=Quantity(2008, "float32", 1.0 / LPM_PER_M3S, "L/min"),
    temperature=Quantity(2016, "float32", 1.0, "°C"),
    totalizer=Quantity(2609, "float32", 1.0 / L_PER_M3, "L"),
    status=Quantity(6858, "uint16"),
    function_code=3, status_ok=frozenset({1}),
    device_id=247, baudrate=19200, parity="E", stopbits=1, byte_order="1-0-3-2",
    note="E+H register numbers taken as 1-based: PDU = number - 1 [A]")

SITRANS_F_MASS_6000 = RegisterMap(
    name="SITRANS_F_MASS_6000",
    mass_flow=Quantity(3000, "float32", 1.0, "kg/s"),
    volume_flow=Quantity(3002, "float32", 1.0, "m³/s"),
    temperature=Quantity(3006, "float32", 1.0, "°C"),
    totalizer=Quantity(3014, "float64", 1.0, "m³"),
    status=None,
    function_code=3,
    device_id=1, baudrate=19200, parity="E", stopbits=1, byte_order="0-1-2-3",
    note="0-based holding-register addresses from the manual; no status register [A]")

PRESETS: dict[str, RegisterMap] = {m.name: m for m in (PROMASS_83, SITRANS_F_MASS_6000)}

#: the units a register map may give each quantity, with their SI factor (SI = raw × factor;
#: temperature stays in °C). "m3" is accepted for "m³".
UNITS: dict[str, dict[str, float]] = {
    "volume_flow": {"L/min": 1.0 / LPM_PER_M3S, "L/s": 1e-3, "L/h": 1e-3 / 3600.0,
                    "mL/min": 1e-6 / 60.0, "m³/s": 1.0, "m³/min": 1.0 / 60.0, "m³/h": 1.0 / M3H_PER_M3S},
    "totalizer": {"L": 1.0 / L_PER_M3, "mL": 1e-6, "m³": 1.0},
    "mass_flow": {"kg/s": 1.0, "kg/min": 1.0 / 60.0, "kg/h": 1.0 / 3600.0, "g/s": 1e-3, "g/min": 1e-3 / 60.0},
    "temperature": {"°C": 1.0},
    "status": {"": 1.0},
    "identity": {"": 1.0},
}
QUANTITY_NAMES: tuple[str, ...] = tuple(UNITS)
REQUIRED_QUANTITIES = ("volume_flow", "totalizer")


def quantity(name: str, address: int, type: RegType = "float32", unit: str = "",
             n_registers: int = 0) -> Quantity:
    """A map entry from the rig file's words: `unit` must be one of UNITS[name]; a status is an
    integer and an identity a string (ValueError names what is allowed)."""
    if name not in UNITS:
        raise ValueError(f"unknown quantity {name!r} (quantities: {', '.join(QUANTITY_NAMES)})")
    unit = unit.replace("m3", "m³").replace("degC", "°C")
    if unit not in UNITS[name]:
        allowed = ", ".join(repr(u) for u in UNITS[name]) if name not in ("status", "identity") else "none"
        raise ValueError(f"{name}: unit {unit!r} is not allowed (allowed: {allowed})")
    if name == "status" and type not in ("uint16", "int16"):
        raise ValueError(f"status: type must be uint16 or int16, not {type}")
    if name == "identity" and type != "string":
        raise ValueError(f"identity: type must be string, not {type}")
    if name not in ("status", "identity") and type not in ("float32", "float64"):
        raise ValueError(f"{name}: type must be float32 or float64, not {type}")
    if type == "string" and not 1 <= n_registers <= 125:
        raise ValueError(f"{name}: a string needs registers: 1..125, not {n_registers}")
    return Quantity(address, type, UNITS[name][unit], unit, n_registers)


def custom_map(base: RegisterMap, entries: dict[str, Quantity | None], *,
               function_code: Literal[3, 4] | None = None,
               status_ok: frozenset[int] | None = None) -> RegisterMap:
    """`base` (a preset) with the rig file's entries: a Quantity replaces the preset's, None
    removes it (not allowed for the volume flow and the totaliser, which every reading needs)."""
    for n in entries:
        if n not in UNITS:
            raise ValueError(f"unknown quantity {n!r} (quantities: {', '.join(QUANTITY_NAMES)})")
        if entries[n] is None and n in REQUIRED_QUANTITIES:
            raise ValueError(f"{n} cannot be removed: every reading needs it")
    changed: dict[str, Any] = dict(entries)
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
            raise ValueError(f"word_order must be 'big' or 'little' (or a byte order), not {word_order!r}")
    if byte_order is not None:
        if byte_order not in BYTE_ORDERS:
            raise ValueError(f"byte order must be one of {BYTE_ORDERS}, not {byte_order!r}")
        if wo is not None and wo != byte_order:
            raise ValueError(f"byte_order {byte_order!r} contradicts word_order {word_order!r}")
        return byte_order
    return wo if wo is not None else default


@dataclass(frozen=True)
class FlowReading:
    t_s: float
    flow_lpm: float
    flow_m3s: float
    total_l: float
    volume_m3: float
    status: int
    valid: bool
    uncertainty_s: float = 0.0   # half the requests' duration: the meter sampled within t_s ± this
    error: str | None = None     # set by `poll` when the request itself failed


class FlowMeter:
    """Modbus RTU flow meter. `transport` is an open pyserial port (or a fake with the same
    read/write/in_waiting shape); pymodbus runs the protocol on it. Read-only: never writes."""

    def __init__(self, transport: Transport, clock: RigClock, *, device_id: int | None = None,
                 byte_order: str | None = None, word_order: str | None = None,
                 register_map: RegisterMap = PROMASS_83, timeout_s: float = 0.1,
                 baudrate: int | None = None, parity: str | None = None, stopbits: int | None = None,
                 name: str = "flowmeter") -> None:
        m = register_map
        self.map = m
        self.device_id = m.device_id if device_id is None else int(device_id)
        if not 1 <= self.device_id <= 247:
            raise ValueError(f"device_id must be 1..247, not {self.device_id}")
        self.byte_order = resolve_byte_order(byte_order, word_order, m.byte_order)
        self.parity = m.parity if parity is None else parity
        if self.parity not in ("E", "O", "N"):
            raise ValueError("parity must be 'E', 'O' or 'N'")
        self.stopbits = m.stopbits if stopbits is None else stopbits
        self.baudrate = m.baudrate if baudrate is None else baudrate
        self.clock = clock
        self.name = name
        self._bad_crc: bytes | None = None
        # pymodbus logs every request that got no answer ("No response received ..."): this
        # driver raises a typed error for it, naming the meter, so the log line is only noise
        logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
        self.client = ModbusSerialClient("injected", framer=FramerType.RTU, baudrate=self.baudrate,
                                         parity=self.parity, stopbits=self.stopbits,
                                         timeout=timeout_s, retries=0, trace_packet=self._trace)
        self.transport = transport
        self.client.socket = transport  # type: ignore[assignment]  # pymodbus uses it as is
        self._blocks = self._plan(("volume_flow", "totalizer", "status"))

    @classmethod
    def open(cls, port: str, clock: RigClock, *, baudrate: int | None = None, timeout_s: float = 0.1,
             device_id: int | None = None, byte_order: str | None = None,
             word_order: str | None = None, parity: str | None = None, stopbits: int | None = None,
             register_map: RegisterMap = PROMASS_83, name: str = "flowmeter") -> FlowMeter:
        """Open `port` with the caller's serial settings; any left None is the map's factory
        setting (Promass 83: 247, 19200 8E1, byte order 1-0-3-2)."""
        m = register_map
        par = m.parity if parity is None else parity
        if par not in ("E", "O", "N"):
            raise ValueError("parity must be 'E', 'O' or 'N'")
        transport = open_serial(port, baudrate=m.baudrate if baudrate is None else baudrate,
                                timeout_s=timeout_s, parity=par,
                                stopbits=m.stopbits if stopbits is None else stopbits)
        return cls(transport, clock, device_id=device_id, byte_order=byte_order,
                   word_order=word_order, register_map=m, timeout_s=timeout_s, baudrate=baudrate,
                   parity=par, stopbits=stopbits, name=name)

    def close(self) -> None:
        self.client.close()

    # -- Modbus -----------------------------------------------------------------------------
    def _trace(self, sending: bool, data: bytes) -> bytes:
        """Remember a received frame whose CRC fails (pymodbus drops it silently and times out)."""
        if not sending and len(data) >= 5:
            n = 5 if data[1] & 0x80 else (3 + data[2] + 2 if data[1] in (3, 4) else len(data))
            if len(data) >= n:
                crc = (data[n - 2] << 8) | data[n - 1]
                if not FramerRTU.check_CRC(data[:n - 2], crc):
                    self._bad_crc = bytes(data)
        return data

    def _read_registers(self, address: int, count: int, what: str) -> list[int]:
        self._bad_crc = None
        # pymodbus closes its connection after a few requests without an answer ("CLOSING
        # CONNECTION") and, with an injected port, never opens it again: one missed poll then
        # silenced the meter for good. The port is ours: give it back before every request
        if self.client.socket is not self.transport:
            self.client.socket = self.transport  # type: ignore[assignment]
        fn = (self.client.read_holding_registers if self.map.function_code == 3
              else self.client.read_input_registers)
        try:
            rr = fn(address, count=count, device_id=self.device_id)
        except ModbusException as exc:
            drain(self.transport)
            if self._bad_crc is not None:
                raise ChecksumError(self.name, what, "reply with a bad CRC-16", self._bad_crc) from None
            raise InstrumentTimeout(self.name, what, f"no reply ({exc})") from None
        if rr.isError():
            code = int(getattr(rr, "exception_code", -1))
            raise ModbusError(self.name, what, code, MODBUS_EXCEPTIONS.get(code, "unknown"))
        regs = list(rr.registers)
        if len(regs) != count:
            raise ProtocolError(self.name, what, f"{len(regs)} registers, expected {count}", str(regs))
        return regs

    def _plan(self, names: tuple[str, ...]) -> list[tuple[int, int, list[tuple[str, Quantity]]]]:
        """Group the quantities into requests: contiguous registers share one (≤ 125)."""
        qs = sorted(((n, q) for n in names if (q := getattr(self.map, n)) is not None),
                    key=lambda nq: nq[1].address)
        blocks: list[tuple[int, int, list[tuple[str, Quantity]]]] = []
        for n, q in qs:
            if blocks:
                start, count, members = blocks[-1]
                if q.address == start + count and count + q.count <= 125:
                    blocks[-1] = (start, count + q.count, members + [(n, q)])
                    continue
            blocks.append((q.address, q.count, [(n, q)]))
        return blocks

    def _read_block_values(self, blocks: list[tuple[int, int, list[tuple[str, Quantity]]]],
                           what: str) -> dict[str, float | int | str]:
        out: dict[str, float | int | str] = {}
        for start, count, members in blocks:
            regs = self._read_registers(start, count, f"{what} (registers {start}..{start + count - 1})")
            for n, q in members:
                out[n] = q.decode(regs[q.address - start:q.address - start + q.count], self.byte_order)
        return out

    def read_quantity(self, name: str) -> float | int | str:
        """One quantity of the map by name, floats in SI (temperature stays in °C)."""
        q = self.map.quantities().get(name)
        if q is None:
            raise ValueError(f"{self.map.name} has no {name!r} register")
        v = self._read_block_values([(q.address, q.count, [(name, q)])], f"read {name}")[name]
        return v * q.si_factor if isinstance(v, float) else v

    # -- instrument API ---------------------------------------------------------------------
    def identify(self) -> str:
        """The identity string where the map has one; otherwise one read of the status register
        (or of the volume flow, if the map has no status) to prove the meter answers."""
        if self.map.identity is not None:
            return str(self.read_quantity("identity"))
        probe = "status" if self.map.status is not None else "volume_flow"
        v = self.read_quantity(probe)
        return (f"Modbus flow meter at address {self.device_id} (preset {self.map.name}, "
                f"{probe} {v!r})")

    def read(self) -> FlowReading:
        """One poll: volume flow, totaliser and status, stamped at the midpoint of the requests."""
        t0 = self.clock.now()
        vals = self._read_block_values(self._blocks, "read flow")
        t1 = self.clock.now()
        flow_si = float(vals["volume_flow"]) * self.map.volume_flow.si_factor
        vol_si = float(vals["totalizer"]) * self.map.totalizer.si_factor
        status = int(vals.get("status", 0))
        valid = (math.isfinite(flow_si) and math.isfinite(vol_si)
                 and (self.map.status is None or status in self.map.status_ok))
        if not valid:
            flow_si = vol_si = math.nan    # flagged, never a plausible-looking wrong number
        return FlowReading(t_s=0.5 * (t0 + t1), flow_lpm=flow_si * LPM_PER_M3S, flow_m3s=flow_si,
                           total_l=vol_si * L_PER_M3, volume_m3=vol_si, status=status, valid=valid,
                           uncertainty_s=0.5 * (t1 - t0))

    def poll(self, rate_hz: float, n: int) -> list[FlowReading]:
        """n polls at `rate_hz` on the rig clock. A failed request gives a reading flagged
        invalid, NaN, with the error's text in `error`; `read()` raises instead."""
        out: list[FlowReading] = []
        t_next = self.clock.now()
        for _ in range(n):
            self.clock.sleep_until(t_next)
            t0 = self.clock.now()
            try:
                out.append(self.read())
            except InstrumentError as exc:
                out.append(FlowReading(t_s=0.5 * (t0 + self.clock.now()), flow_lpm=math.nan,
                                       flow_m3s=math.nan, total_l=math.nan, volume_m3=math.nan,
                                       status=0, valid=False, error=str(exc)))
            t_next += 1.0 / rate_hz
        return out
