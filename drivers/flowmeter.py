"""Flow meter driver: Modbus RTU over serial, Coriolis-meter style, polled at 10–20 Hz.

Wire protocol
-------------
Modbus RTU (function 0x03, read holding registers), device id 1 by default, 8N1; pymodbus does
the framing (address, function, data, CRC-16/MODBUS little-endian) and the driver never
hand-writes Modbus. Register map (0-based protocol addresses, as on the wire):

==========  ========  =====================================================================
register    type      content
==========  ========  =====================================================================
0–1         float32   volume flow, **L/min** (signed: negative = reverse flow), damped over
                      the meter's averaging window
2–3         float32   totaliser, **L** (net volume since power-up or the last reset)
4           uint16    status: bit 0 measurement valid, bit 1 sensor fault, bit 2 flow out of
                      range (any of bits 1–2, or bit 0 clear, makes the reading invalid)
6–7         float32   word-order check pattern, always 1234.5
16–23       ASCII     identity, 16 characters, two per register, high byte first
==========  ========  =====================================================================

A float32 occupies two registers; the byte order inside each register is big-endian (Modbus),
and the **word order** is the meter's setting: "big" (high word first, register 0 holds the high
word) or "little" (low word first). The driver is told which; `identify()` reads the check
pattern and raises `ProtocolError` if it does not decode to 1234.5, so a wrong word-order setting
is caught at connect rather than returning wrong values.

One poll is one request for registers 0–4 (5 registers), answered in 2–4 ms over a pty (pymodbus's
inter-frame timing, not the link). The reading is stamped with the rig time at the midpoint of
the request (clock read just before sending and just after the reply is decoded); the reading's
`uncertainty_s` is half the exchange (typically 1–2 ms, small against the meter's 10–100 ms
damping; tens of ms when the host is overloaded). After a failed request the driver drains the
line until it has been quiet for one timeout: RTU has no transaction id, and a late reply must
not be taken as the answer to the next request (a reply later than that is still a hazard).

Errors: no reply within `timeout_s` -> `InstrumentTimeout` (or `ChecksumError` if a reply with a
bad CRC-16 arrived and was discarded); a Modbus exception response -> `ModbusError` with the
exception code; a reply of the wrong size -> `ProtocolError`; status bits -> `valid=False` with the
values NaN. `poll(rate_hz, n)` turns failed requests into such invalid readings instead of raising.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from pymodbus.client import ModbusSerialClient
from pymodbus.exceptions import ModbusException
from pymodbus.framer import FramerType
from pymodbus.framer.rtu import FramerRTU

from .clock import RigClock
from .errors import ChecksumError, InstrumentError, InstrumentTimeout, ModbusError, ProtocolError
from .transport import Transport, drain, open_serial

LPM_PER_M3S = 60_000.0
L_PER_M3 = 1_000.0
CHECK_PATTERN = 1234.5


@dataclass(frozen=True)
class Registers:
    """The meter's register map (see the module docstring)."""
    flow_lpm: int = 0
    total_l: int = 2
    status: int = 4
    poll_count: int = 5          # one poll reads registers 0..4
    check: int = 6
    identity: int = 16
    identity_count: int = 8


REG = Registers()
STATUS_VALID, STATUS_SENSOR_FAULT, STATUS_OUT_OF_RANGE = 0x1, 0x2, 0x4
MODBUS_EXCEPTIONS = {1: "illegal function", 2: "illegal data address", 3: "illegal data value",
                     4: "device failure", 5: "acknowledge", 6: "device busy"}


@dataclass(frozen=True)
class FlowReading:
    t_s: float
    flow_lpm: float
    flow_m3s: float
    total_l: float
    volume_m3: float
    status: int
    valid: bool
    uncertainty_s: float = 0.0   # half the request's duration: the meter sampled within t_s ± this
    error: str | None = None     # set by `poll` when the request itself failed


class FlowMeter:
    """Modbus RTU flow meter. `transport` is an open pyserial port (or a fake with the same
    read/write/in_waiting shape); pymodbus runs the protocol on it."""

    def __init__(self, transport: Transport, clock: RigClock, *, device_id: int = 1,
                 word_order: Literal["big", "little"] = "big", timeout_s: float = 0.1,
                 baudrate: int = 115200, name: str = "flowmeter") -> None:
        if word_order not in ("big", "little"):
            raise ValueError("word_order must be 'big' or 'little'")
        self.clock = clock
        self.device_id = device_id
        self.word_order = word_order
        self.name = name
        self._bad_crc: bytes | None = None
        self.client = ModbusSerialClient("injected", framer=FramerType.RTU, baudrate=baudrate,
                                         timeout=timeout_s, retries=0, trace_packet=self._trace)
        self.transport = transport
        self.client.socket = transport  # pymodbus uses a connected client's socket as is

    @classmethod
    def open(cls, port: str, clock: RigClock, *, baudrate: int = 115200, timeout_s: float = 0.1,
             device_id: int = 1, word_order: Literal["big", "little"] = "big",
             name: str = "flowmeter") -> "FlowMeter":
        return cls(open_serial(port, baudrate=baudrate, timeout_s=timeout_s), clock,
                   device_id=device_id, word_order=word_order, timeout_s=timeout_s,
                   baudrate=baudrate, name=name)

    def close(self) -> None:
        self.client.close()

    # -- Modbus -----------------------------------------------------------------------------
    def _trace(self, sending: bool, data: bytes) -> bytes:
        """Remember a received frame whose CRC fails (pymodbus drops it silently and times out)."""
        if not sending and len(data) >= 5:
            n = 5 if data[1] & 0x80 else (3 + data[2] + 2 if data[1] == 0x03 else len(data))
            if len(data) >= n:
                crc = (data[n - 2] << 8) | data[n - 1]
                if not FramerRTU.check_CRC(data[:n - 2], crc):
                    self._bad_crc = bytes(data)
        return data

    def _read_registers(self, address: int, count: int, what: str) -> list[int]:
        self._bad_crc = None
        try:
            rr = self.client.read_holding_registers(address, count=count, device_id=self.device_id)
        except ModbusException as exc:
            # RTU has no transaction id: a reply arriving after we gave up would be taken as the
            # answer to the next request. Wait for the line to be quiet for one timeout first.
            drain(self.transport)
            if self._bad_crc is not None:
                raise ChecksumError(self.name, what, "reply with a bad CRC-16", self._bad_crc) from None
            raise InstrumentTimeout(self.name, what, f"no reply ({exc})") from None
        if rr.isError():
            code = getattr(rr, "exception_code", -1)
            raise ModbusError(self.name, what, code, MODBUS_EXCEPTIONS.get(code, "unknown"))
        regs = list(rr.registers)
        if len(regs) != count:
            raise ProtocolError(self.name, what, f"{len(regs)} registers, expected {count}", str(regs))
        return regs

    def _float(self, regs: list[int]) -> float:
        return float(self.client.convert_from_registers(
            regs, self.client.DATATYPE.FLOAT32, word_order=self.word_order))

    # -- instrument API ---------------------------------------------------------------------
    def identify(self) -> str:
        """Read the identity and check the word order against the check pattern."""
        check = self._float(self._read_registers(REG.check, 2, "read check pattern"))
        if check != CHECK_PATTERN:
            raise ProtocolError(self.name, "read check pattern", f"decodes to {check!r}, not "
                                f"{CHECK_PATTERN} with word order {self.word_order!r}")
        regs = self._read_registers(REG.identity, REG.identity_count, "read identity")
        raw = b"".join(r.to_bytes(2, "big") for r in regs)
        return raw.decode("ascii", "replace").rstrip("\x00 ")

    def read(self) -> FlowReading:
        """One poll: flow, totaliser and status, stamped at the midpoint of the request."""
        t0 = self.clock.now()
        regs = self._read_registers(REG.flow_lpm, REG.poll_count, "read flow")
        t1 = self.clock.now()
        flow_lpm = self._float(regs[0:2])
        total_l = self._float(regs[2:4])
        status = regs[4]
        valid = (bool(status & STATUS_VALID) and not status & (STATUS_SENSOR_FAULT | STATUS_OUT_OF_RANGE)
                 and math.isfinite(flow_lpm) and math.isfinite(total_l))
        if not valid:
            flow_lpm = total_l = math.nan    # flagged, never a plausible-looking wrong number
        return FlowReading(t_s=0.5 * (t0 + t1), flow_lpm=flow_lpm, flow_m3s=flow_lpm / LPM_PER_M3S,
                           total_l=total_l, volume_m3=total_l / L_PER_M3, status=status, valid=valid,
                           uncertainty_s=0.5 * (t1 - t0))

    def poll(self, rate_hz: float, n: int) -> list[FlowReading]:
        """n polls at `rate_hz` on the rig clock (the meter's 10–20 Hz). A request that fails
        (timeout, bad CRC, Modbus exception, malformed reply) gives a reading flagged invalid,
        NaN, with the error's text in `error`, so one lost reply does not end an acquisition;
        `read()` raises instead."""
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
