"""The simulated Promass's Modbus function codes (03/04 read, 06/16 write, 08 diagnostics, 23
read/write): a part SimFlowMeter owns, given the settings it serves and writes (`MeterSettings`),
the meter's register image and lock, and what to call when a read is served from the scan buffer.
"""

from __future__ import annotations

import math
import struct
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

from drivers.flowmeter.registers import crc16_modbus
from drivers.flowmeter.sim_codec import (
    _BAUD_CODES,
    _CODE_4915,
    _CONFIG,
    FC23_MAX,
    SCAN_DATA,
    SCAN_LIST,
    SCAN_SLOTS,
    _with_crc,
    decode_value,
    encode_value,
    integer_register,
)


@dataclass
class MeterSettings:
    """The meter's settings a Modbus write changes (EEPROM-backed in the real meter; 4910 and
    4915 take effect after the reply) and its configuration registers read."""

    device_id: int
    byte_order: str
    baudrate: int
    parity: str
    reply_delay_s: float
    is_promass: bool
    #: PDU address = the manual's register number + this (-1: E+H numbers taken 1-based)
    pdu_offset: int
    scan_list: list[int] = field(default_factory=lambda: [0] * SCAN_SLOTS)
    write_protect: int = 0
    diagnostic_register: int = 0  # FC 08 sub-function 02 ([A]: no fault bits simulated)

    def pdu(self, number: int) -> int:
        """The PDU address of the manual's register `number`."""
        return number + self.pdu_offset


class ModbusFunctions:
    """The Modbus function codes of :class:`~drivers.flowmeter.sim.SimFlowMeter`: a request frame
    in, the reply frame (or an exception, or silence) out. `registers()` is the meter's register
    image now (its measured values included); the counters and the injected exceptions are the
    part's, changed with `lock` held."""

    def __init__(
        self,
        settings: MeterSettings,
        registers: Callable[[], dict[int, int]],
        lock: threading.Lock | threading.RLock,
        on_scan_read: Callable[[], None],
    ) -> None:
        self.settings = settings
        self._registers = registers
        self._lock = lock
        self._on_scan_read = on_scan_read
        self.requests = 0  # frames addressed to us with a good CRC
        self.writes = 0  # accepted register writes (EEPROM wear in a real meter)
        self.write_requests = 0  # accepted write requests (06/16/23), however many registers
        self._exc: list[int] = []

    def inject_exception(self, code: int, n: int) -> None:
        """The next `n` requests that pass every check fail with exception `code`."""
        with self._lock:
            self._exc += [code] * n

    # -- the slave --------------------------------------------------------------------------
    def handle_frame(self, frame: bytes) -> bytes | None:
        """One complete RTU frame in; the reply frame, or None for silence."""
        if len(frame) < 4 or crc16_modbus(frame[:-2]) != int.from_bytes(frame[-2:], "little"):
            return None
        unit, fc, data = frame[0], frame[1], frame[2:-2]
        broadcast = unit == 0
        if unit != self.settings.device_id and not broadcast:
            return None
        if broadcast and fc not in (6, 16, 23):
            return None
        with self._lock:
            self.requests += 1
        handler = {
            3: self._fc_read,
            4: self._fc_read,
            6: self._fc06,
            8: self._fc08,
            16: self._fc16,
            23: self._fc23,
        }.get(fc)
        result = handler(data) if handler is not None else 1
        if result is None or broadcast:
            return None
        if isinstance(result, int):
            return _with_crc(bytes((unit, fc | 0x80, result)))
        return _with_crc(bytes((unit, fc)) + result)

    # each handler: the reply's data (after the function code), an exception code, or None
    def _fc_read(self, data: bytes) -> bytes | int | None:
        if len(data) != 4:
            return None  # a request of the wrong length: a framing error, no reply
        start, qty = struct.unpack(">HH", data)
        if not 1 <= qty <= 125:
            return 3
        return self._read(start, qty)

    def _read(self, start: int, qty: int) -> bytes | int:
        regs = self._registers()
        if any(a not in regs for a in range(start, start + qty)):
            return 2
        if (code := self._injected()) is not None:
            return code
        data0 = self._pdu(SCAN_DATA)
        if self.settings.is_promass and data0 <= start and start + qty <= data0 + 2 * SCAN_SLOTS:
            self._on_scan_read()  # served from the auto-scan buffer
        body = b"".join(regs[a].to_bytes(2, "big") for a in range(start, start + qty))
        return bytes((2 * qty,)) + body

    def _fc06(self, data: bytes) -> bytes | int | None:
        if len(data) != 4:
            return None
        start, value = struct.unpack(">HH", data)
        code = self._write_block(start, [value])
        return data if code is None else code

    def _fc16(self, data: bytes) -> bytes | int | None:
        if len(data) < 5 or len(data) != 5 + data[4]:
            return None
        start, qty = struct.unpack(">HH", data[:4])
        if not 1 <= qty <= 123 or data[4] != 2 * qty:
            return 3
        values = [int.from_bytes(data[5 + 2 * i : 7 + 2 * i], "big") for i in range(qty)]
        code = self._write_block(start, values)
        return data[:4] if code is None else code  # carries the old address if 4910 was written

    def _fc08(self, data: bytes) -> bytes | int | None:
        """Diagnostics: sub-function 00 echoes the request, 02 returns the diagnostic register
        (its data field must be 0000); any other sub-function is not supported (01)."""
        if len(data) != 4:
            return None
        sub, value = struct.unpack(">HH", data)
        if sub == 0:
            return data
        if sub == 2:
            return 3 if value != 0 else struct.pack(">HH", 2, self.settings.diagnostic_register)
        return 1

    def _fc23(self, data: bytes) -> bytes | int | None:
        """Read/write multiple registers: the write is done first, then the read (E+H)."""
        if len(data) < 9 or len(data) != 9 + data[8]:
            return None
        r_start, r_qty, w_start, w_qty = struct.unpack(">HHHH", data[:8])
        if not 1 <= r_qty <= FC23_MAX or not 1 <= w_qty <= FC23_MAX or data[8] != 2 * w_qty:
            return 3
        values = [int.from_bytes(data[9 + 2 * i : 11 + 2 * i], "big") for i in range(w_qty)]
        code = self._write_block(w_start, values)
        return self._read(r_start, r_qty) if code is None else code

    def _write_block(self, start: int, values: list[int]) -> int | None:
        """Write `values` from `start` (all or none); None when done, else the exception code."""
        addrs = range(start, start + len(values))
        regs = self._registers()
        if any(a not in regs or self._writable(a) is None for a in addrs):
            return 2
        if any(
            self._writable(a) == "scan" and integer_register(v, self.settings.byte_order) > 9999
            for a, v in zip(addrs, values)
        ):
            return 3  # a scan list entry is a register number, 0..9999
        if (code := self._injected()) is not None:
            return code
        for a, v in zip(addrs, values):
            self._write(a, v)
        with self._lock:
            self.writes += len(values)
            self.write_requests += 1
        return None

    def _injected(self) -> int | None:
        with self._lock:
            return self._exc.pop(0) if self._exc else None

    def _pdu(self, number: int) -> int:
        return self.settings.pdu(number)

    def _writable(self, address: int) -> str | None:
        """ "config" or "scan" for a writable register, None otherwise."""
        if not self.settings.is_promass:
            return None
        number = address - self.settings.pdu_offset
        if number in _CONFIG and number != 4918:
            return "config"
        return "scan" if SCAN_LIST <= number < SCAN_LIST + SCAN_SLOTS else None

    def _write(self, address: int, reg: int) -> None:
        s = self.settings
        number = address - s.pdu_offset
        value = integer_register(reg, s.byte_order)
        if SCAN_LIST <= number < SCAN_LIST + SCAN_SLOTS:
            s.scan_list[number - SCAN_LIST] = value
            return
        what = _CONFIG[number]
        if what == "address" and 1 <= value <= 247:
            s.device_id = value
        elif what == "byte_order" and value in _CODE_4915:
            s.byte_order = _CODE_4915[value]
        elif what == "baud" and value in _BAUD_CODES:
            s.baudrate = _BAUD_CODES[value]
        elif what == "parity" and 0 <= value <= 2:
            s.parity = "EON"[value]
        elif what == "delay":  # registers 4916/4917 as the meter's configuration reads them now
            pair = encode_value(s.reply_delay_s * 1000.0, 4, s.byte_order)
            pair[number - 4916] = reg
            ms = decode_value(pair, s.byte_order)
            if math.isfinite(ms) and 0.0 <= ms <= 100.0:
                s.reply_delay_s = ms / 1000.0
