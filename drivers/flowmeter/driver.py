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
    2006 on the wire, ``F7 03 07 D6 00 02 ...``), every register alike (the configuration block
    4910-4918, the scan list 5001-5016 and its data area 5051 too: `RegisterMap.pdu_offset`). If a meter at commissioning answers exception
    02 or a nonsense value, try ``PROMASS_83.shifted(+1)`` (PDU = E+H number). FC 03 (FC 04 is
    identical on this meter). Factory serial settings: address 247, 19200 baud, 8E1, byte order
    1-0-3-2 (register 4915 = 3).

``SITRANS_F_MASS_6000`` — Siemens SITRANS F MASS 6000 with the Modbus module
    3000 mass flow kg/s, 3002 volume flow m³/s, 3006 sensor temperature °C (float32),
    3014 totaliser 1 (float64, **[A]** m³: assigned to volume); addresses as the manual's 0-based
    ones, used as PDU addresses directly. FC 03 (holding registers). No status register in our
    reference: validity comes from NaN only ([A]). Byte order 3-2-1-0 (big-endian) and address 1
    are **[A]** defaults; framing 8E1 (register 530 = 0), 19200 baud (529 = 4). No scan list and
    no access time in our reference: its poll-rate estimate counts the line's time only.

Byte order (E+H register 4915)
------------------------------
A float32 is the four bytes ``A B C D`` of its IEEE 754 big-endian representation (A holds the
sign and the high exponent bits, D the lowest mantissa bits). E+H number them **byte 3 = A (the
most significant) down to byte 0 = D**, and the option lists the bytes in the order they are sent
(Promass E 100 manual p. 46, Promag 53 MODBUS manual pp. 66-67; Siemens SITRANS F says the same
in words; INSTRUMENTS.md §6):

==========  ===============  ==============================================
code        on the wire      i.e.
==========  ===============  ==============================================
"3-2-1-0"   A B  C D         big-endian (Modbus "big"): high register first
"1-0-3-2"   C D  A B         the two registers swapped, bytes kept (E+H factory)
"2-3-0-1"   B A  D C         bytes swapped inside each register
"0-1-2-3"   D C  B A         fully reversed (little-endian)
==========  ===============  ==============================================

Worked example: 25.0 = ``41 C8 00 00`` arrives at factory settings as registers
``[0x0000, 0x41C8]``. An INTEGER (one register) is sent MSB first under 1-0-3-2 and 3-2-1-0 and
LSB first under 2-3-0-1 and 0-1-2-3 (the byte swap of those two orders). A float64 ``A..H`` (four
registers; not an E+H type, the Siemens preset's totaliser) follows the same two choices **[A]**:
1-0-3-2 and 0-1-2-3 reverse the register order, 2-3-0-1 and 0-1-2-3 swap the bytes inside each
register. The legacy keyword ``word_order`` maps "big" → "3-2-1-0" and "little" → "1-0-3-2".
(Until issue 25 this table read "1-0-3-2" as "swap the bytes inside each register", and the
simulator shared the reading: on a real meter 40.0 °C would have read 1.2e-41.)

Wire protocol
-------------
pymodbus does the framing (address, function, data, CRC-16/MODBUS). Polling only reads (FC 03 or
04). The one write is the **scan list**, at connect (`commission`): the driver reads 5001-5016 and
writes the register numbers of the reading's quantities there only if they are not there already
(the meter's parameters are EEPROM-backed, ~10⁶ writes: never cyclically, not on every connect),
then reads each reading as ONE request from the scan list's data area (5051: two registers a
slot; a float fills one, an integer takes its first register). Without a scan list (a map without
one, such as the Siemens preset, a float64 in the reading, or a meter that refuses the write) one
`read()` reads the volume flow, the totaliser and the status, merging registers that are contiguous
into one request (Promass 83: three requests, 2008–2009, 2609–2610, 6858). The manual's timing is
what makes this matter: each request waits the meter's reply delay (4916, 10 ms) or its access
time, whichever is longer ([A]), 25-50 ms for a register read directly, 3-5 ms from the scan
list's buffer; three direct requests take 75-150 ms, more than the 66 ms of 15 Hz. `commission`
reads 4916, computes the poll rate this map allows against the manual's worst case
(`reachable_poll_hz`) and says so when a `poll_hz` is above it. The reading is stamped with the
rig time at the midpoint of its requests; `uncertainty_s` is half their duration. After a failed
request the driver drains the line until it has been quiet for one timeout (RTU has no
transaction id; a late reply must not be taken for the next answer).

Errors: no reply within `timeout_s` -> `InstrumentTimeout` (or `ChecksumError` if a reply with a
bad CRC-16 arrived and was discarded); a Modbus exception response -> `ModbusError` with the
exception code; a reply of the wrong size -> `ProtocolError`. A NaN value, or a status not in the
map's `status_ok`, gives `valid=False` with the values NaN. `poll(rate_hz, n)` turns failed
requests into invalid readings instead of raising.
"""

from __future__ import annotations

import logging

import math
from dataclasses import dataclass

from pymodbus.client import ModbusSerialClient
from pymodbus.exceptions import ModbusException
from pymodbus.framer import FramerType
from pymodbus.framer.rtu import FramerRTU

from drivers.core.clock import RigClock
from drivers.core.errors import (
    ChecksumError,
    InstrumentError,
    InstrumentTimeout,
    ModbusError,
    ProtocolError,
)
from drivers.core.instrument import Row
from drivers.core.transport import Transport, drain, open_serial

from drivers.flowmeter.registers import (
    LPM_PER_M3S,
    L_PER_M3,
    MODBUS_EXCEPTIONS,
    Quantity,
    RegisterMap,
    PROMASS_83,
    integer_of,
    resolve_byte_order,
)


#: one request, a span of registers (not a Block of samples): (start PDU address, register count,
#: [(quantity name, quantity, offset), ...])
RegisterSpan = tuple[int, int, list[tuple[str, Quantity, int]]]
READING = ("volume_flow", "totalizer", "status")


@dataclass(frozen=True)
class FlowReading:
    t_s: float
    flow_lpm: float
    flow_m3s: float
    total_l: float
    volume_m3: float
    status: int
    valid: bool
    uncertainty_s: float = 0.0  # half the requests' duration: the meter sampled within t_s ± this
    error: str | None = None  # set by `poll` when the request itself failed


class FlowMeter:
    """Modbus RTU flow meter. `transport` is an open pyserial port (or a fake with the same
    read/write/in_waiting shape); pymodbus runs the protocol on it. Polling only reads; the scan
    list is written at most once, by `commission`, where the meter's differs."""

    def __init__(
        self,
        transport: Transport,
        clock: RigClock,
        *,
        device_id: int | None = None,
        byte_order: str | None = None,
        word_order: str | None = None,
        register_map: RegisterMap = PROMASS_83,
        timeout_s: float = 0.1,
        baudrate: int | None = None,
        parity: str | None = None,
        stopbits: int | None = None,
        name: str = "flowmeter",
    ) -> None:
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
        self.client = ModbusSerialClient(
            "injected",
            framer=FramerType.RTU,
            baudrate=self.baudrate,
            parity=self.parity,
            stopbits=self.stopbits,
            timeout=timeout_s,
            retries=0,
            trace_packet=self._trace,
        )
        self.transport = transport
        self.client.socket = transport  # pymodbus uses it as is
        self._blocks = self._plan(READING)
        self.scan_list_in_use = False
        self.reachable_hz: float | None = None  # set by `commission`

    @classmethod
    def open(
        cls,
        port: str,
        clock: RigClock,
        *,
        baudrate: int | None = None,
        timeout_s: float = 0.1,
        device_id: int | None = None,
        byte_order: str | None = None,
        word_order: str | None = None,
        parity: str | None = None,
        stopbits: int | None = None,
        register_map: RegisterMap = PROMASS_83,
        name: str = "flowmeter",
    ) -> FlowMeter:
        """Open `port` with the caller's serial settings; any left None is the map's factory
        setting (Promass 83: 247, 19200 8E1, byte order 1-0-3-2)."""
        m = register_map
        par = m.parity if parity is None else parity
        if par not in ("E", "O", "N"):
            raise ValueError("parity must be 'E', 'O' or 'N'")
        transport = open_serial(
            port,
            baudrate=m.baudrate if baudrate is None else baudrate,
            timeout_s=timeout_s,
            parity=par,
            stopbits=m.stopbits if stopbits is None else stopbits,
        )
        return cls(
            transport,
            clock,
            device_id=device_id,
            byte_order=byte_order,
            word_order=word_order,
            register_map=m,
            timeout_s=timeout_s,
            baudrate=baudrate,
            parity=par,
            stopbits=stopbits,
            name=name,
        )

    def close(self) -> None:
        self.client.close()

    def safe_off(self) -> None:
        """Nothing to do: the meter drives nothing (and polling never writes to it)."""

    # -- Modbus -----------------------------------------------------------------------------
    def _trace(self, sending: bool, data: bytes) -> bytes:
        """Remember a received frame whose CRC fails (pymodbus drops it silently and times out)."""
        if not sending and len(data) >= 5:
            n = 5 if data[1] & 0x80 else (3 + data[2] + 2 if data[1] in (3, 4) else len(data))
            if len(data) >= n:
                crc = (data[n - 2] << 8) | data[n - 1]
                if not FramerRTU.check_CRC(data[: n - 2], crc):
                    self._bad_crc = bytes(data)
        return data

    def _read_registers(self, address: int, count: int, what: str) -> list[int]:
        self._bad_crc = None
        # pymodbus closes its connection after a few requests without an answer ("CLOSING
        # CONNECTION") and, with an injected port, never opens it again: one missed poll then
        # silenced the meter for good. The port is ours: give it back before every request
        if self.client.socket is not self.transport:
            self.client.socket = self.transport
        fn = (
            self.client.read_holding_registers
            if self.map.function_code == 3
            else self.client.read_input_registers
        )
        try:
            rr = fn(address, count=count, device_id=self.device_id)
        except ModbusException as exc:
            drain(self.transport)
            if self._bad_crc is not None:
                raise ChecksumError(
                    self.name, what, "reply with a bad CRC-16", self._bad_crc
                ) from None
            raise InstrumentTimeout(self.name, what, f"no reply ({exc})") from None
        if rr.isError():
            code = int(getattr(rr, "exception_code", -1))
            raise ModbusError(self.name, what, code, MODBUS_EXCEPTIONS.get(code, "unknown"))
        regs = list(rr.registers)
        if len(regs) != count:
            raise ProtocolError(
                self.name, what, f"{len(regs)} registers, expected {count}", str(regs)
            )
        return regs

    def _write_registers(self, address: int, values: list[int], what: str) -> None:
        """One FC 16 request (only ever the scan list, at connect: see `commission`)."""
        if self.client.socket is not self.transport:
            self.client.socket = self.transport
        try:
            rr = self.client.write_registers(address, values, device_id=self.device_id)
        except ModbusException as exc:
            drain(self.transport)
            raise InstrumentTimeout(self.name, what, f"no reply ({exc})") from None
        if rr.isError():
            code = int(getattr(rr, "exception_code", -1))
            raise ModbusError(self.name, what, code, MODBUS_EXCEPTIONS.get(code, "unknown"))

    def _plan(self, names: tuple[str, ...]) -> list[RegisterSpan]:
        """Group the quantities into requests: contiguous registers share one (≤ 125)."""
        qs = sorted(
            ((n, q) for n in names if (q := getattr(self.map, n)) is not None),
            key=lambda nq: nq[1].address,
        )
        blocks: list[RegisterSpan] = []
        for n, q in qs:
            if blocks:
                start, count, members = blocks[-1]
                if q.address == start + count and count + q.count <= 125:
                    blocks[-1] = (start, count + q.count, members + [(n, q, count)])
                    continue
            blocks.append((q.address, q.count, [(n, q, 0)]))
        return blocks

    def _read_block_values(
        self, blocks: list[RegisterSpan], what: str
    ) -> dict[str, float | int | str]:
        out: dict[str, float | int | str] = {}
        for start, count, members in blocks:
            regs = self._read_registers(
                start, count, f"{what} (registers {start}..{start + count - 1})"
            )
            for n, q, at in members:
                out[n] = q.decode(regs[at : at + q.count], self.byte_order)
        return out

    # -- the scan list and the poll rate (at connect) ---------------------------------------
    def _scan_plan(self) -> RegisterSpan | None:
        """The reading's quantities as one request to the scan list's data area (a slot of two
        registers each: a float fills it, an integer takes its first register); None where
        the map has no scan list or a quantity does not fit a slot (float64, string)."""
        m = self.map
        qs = [(n, q) for n in READING if (q := getattr(m, n)) is not None]
        if m.scan_list is None or len(qs) > m.scan_slots or any(q.count > 2 for _, q in qs):
            return None
        members = [(n, q, 2 * i) for i, (n, q) in enumerate(qs)]
        return (m.pdu(m.scan_list[1]), 2 * (len(qs) - 1) + qs[-1][1].count, members)

    def _commission_scan_list(self) -> str:
        """Read the scan list (5001-5016); write it only where it is not what the reading needs
        (EEPROM: never cyclically), read it back; poll from the data area (5051) from now on."""
        plan = self._scan_plan()
        if plan is None:
            why = "none for this map" if self.map.scan_list is None else "the reading does not fit"
            return f"scan list: {why}, each quantity read where it is"
        m = self.map
        assert m.scan_list is not None
        wanted = [m.number(q) for _, q, _ in plan[2]]
        at = m.pdu(m.scan_list[0])
        try:
            bo = self.byte_order
            current = [
                integer_of(r, bo)
                for r in self._read_registers(at, m.scan_slots, "read the scan list")
            ]
            if current[: len(wanted)] == wanted:
                done = "as found"
            else:
                self._write_registers(
                    at, [integer_of(v, bo) for v in wanted], "write the scan list"
                )
                regs = self._read_registers(at, len(wanted), "read the scan list back")
                back = [integer_of(r, bo) for r in regs]
                if back != wanted:
                    raise ProtocolError(self.name, "scan list", f"reads back {back}", str(wanted))
                done = "written once"
        except ModbusError as e:  # write protection, or no scan list: the direct reads stay
            return f"scan list not used ({e}): each quantity read where it is"
        self._blocks = [plan]
        self.scan_list_in_use = True
        return f"scan list {wanted} {done}: one request a reading (from PDU {plan[0]})"

    def _read_reply_delay(self) -> float:
        """The meter's reply delay (s, E+H 4916), 0 where the map has no such register."""
        if self.map.reply_delay_register is None:
            return 0.0
        q = Quantity(self.map.pdu(self.map.reply_delay_register), "float32")
        ms = float(self._read_block_values([(q.address, 2, [("d", q, 0)])], "reply delay")["d"])
        return ms / 1000.0 if math.isfinite(ms) and 0.0 <= ms <= 100.0 else 0.0

    def reachable_poll_hz(self, reply_delay_s: float) -> float:
        """The poll rate this map's requests allow at the manual's worst-case timing: per request
        the frames on the line (11-bit characters with parity, 10 without; t3.5 between frames)
        and the longer of the reply delay and the access time (direct, or the scan buffer)."""
        char_s = (11.0 if self.parity != "N" or self.stopbits == 2 else 10.0) / self.baudrate
        access = self.map.scan_access_s if self.scan_list_in_use else self.map.direct_access_s
        per_poll = sum(
            (8 + 5 + 2 * count + 2 * 3.5) * char_s + max(reply_delay_s, access)
            for _, count, _ in self._blocks
        )
        return 1.0 / per_poll

    def commission(self, poll_hz: float | None = None) -> str:
        """At connect: the scan list (where the meter has one), then the poll rate reachable
        against the manual's timing. Returns one line for the record, which carries a
        "WARNING: poll_hz ... is not reachable ..." naming both rates where `poll_hz` is above it
        (the rig keeps it in its identities; `rig run` prints the warning on its own line)."""
        scan = self._commission_scan_list()
        delay = self._read_reply_delay()
        self.reachable_hz = self.reachable_poll_hz(delay)
        line = (
            f"{scan}; {len(self._blocks)} request(s) a reading, reply delay "
            f"{delay * 1e3:g} ms: {self.reachable_hz:.1f} Hz reachable"
        )
        if poll_hz is not None and poll_hz > self.reachable_hz:
            warn = (
                f"WARNING: poll_hz {poll_hz:g} is not reachable with this map and timing "
                f"(about {self.reachable_hz:.1f} Hz)"
            )
            line = f"{line}; {warn}"
        return line

    def read_quantity(self, name: str) -> float | int | str:
        """One quantity of the map by name, floats in SI (temperature stays in °C)."""
        q = self.map.quantities().get(name)
        if q is None:
            raise ValueError(f"{self.map.name} has no {name!r} register")
        v = self._read_block_values([(q.address, q.count, [(name, q, 0)])], f"read {name}")[name]
        return v * q.si_factor if isinstance(v, float) else v

    # -- instrument API ---------------------------------------------------------------------
    def identify(self) -> str:
        """The identity string where the map has one; otherwise one read of the status register
        (or of the volume flow, if the map has no status) to prove the meter answers."""
        if self.map.identity is not None:
            return str(self.read_quantity("identity"))
        probe = "status" if self.map.status is not None else "volume_flow"
        v = self.read_quantity(probe)
        return (
            f"Modbus flow meter at address {self.device_id} (preset {self.map.name}, {probe} {v!r})"
        )

    def describe(self) -> list[Row]:
        """One reading (`read`), as rows."""
        r = self.read()
        return [
            Row("flow_lpm", r.flow_lpm, "L/min"),
            Row("total_l", r.total_l, "L"),
            Row("status", r.status),
            Row("valid", r.valid),
        ]

    def read(self) -> FlowReading:
        """One poll: volume flow, totaliser and status, stamped at the midpoint of the requests."""
        t0 = self.clock.now()
        vals = self._read_block_values(self._blocks, "read flow")
        t1 = self.clock.now()
        flow_si = float(vals["volume_flow"]) * self.map.volume_flow.si_factor
        vol_si = float(vals["totalizer"]) * self.map.totalizer.si_factor
        status = int(vals.get("status", 0))
        valid = (
            math.isfinite(flow_si)
            and math.isfinite(vol_si)
            and (self.map.status is None or status in self.map.status_ok)
        )
        if not valid:
            flow_si = vol_si = math.nan  # flagged, never a plausible-looking wrong number
        return FlowReading(
            t_s=0.5 * (t0 + t1),
            flow_lpm=flow_si * LPM_PER_M3S,
            flow_m3s=flow_si,
            total_l=vol_si * L_PER_M3,
            volume_m3=vol_si,
            status=status,
            valid=valid,
            uncertainty_s=0.5 * (t1 - t0),
        )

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
                out.append(
                    FlowReading(
                        t_s=0.5 * (t0 + self.clock.now()),
                        flow_lpm=math.nan,
                        flow_m3s=math.nan,
                        total_l=math.nan,
                        volume_m3=math.nan,
                        status=0,
                        valid=False,
                        error=str(exc),
                    )
                )
            t_next += 1.0 / rate_hz
        return out
