"""The simulated Promass's Modbus function codes (03/04 read, 06/16 write, 08 diagnostics, 23
read/write), mixed into SimFlowMeter."""

from __future__ import annotations

import math
import struct
import threading
from typing import TYPE_CHECKING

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
    integer_register,
)


class ModbusFunctions:
    """The Modbus function codes of :class:`~drivers.flowmeter.sim.SimFlowMeter` (mixed into it): a
    request PDU in, the reply PDU (or an exception) out."""

    if TYPE_CHECKING:  # what the mixin uses of the meter it is mixed into (sim.SimFlowMeter)
        baudrate: int
        byte_order: str
        device_id: int
        diagnostic_register: int
        is_promass: bool
        parity: str
        pdu_offset: int
        reply_delay_s: float
        requests: int
        scan_access_s: tuple[float, float]
        scan_list: list[int]
        write_requests: int
        writes: int
        _exc: list[int]
        _lock: threading.Lock | threading.RLock
        _access_s: float

        def _config_regs(self) -> dict[int, int]: ...
        def _draw(self, span: tuple[float, float]) -> float: ...
        def _registers(self) -> dict[int, int]: ...

    # -- the slave --------------------------------------------------------------------------
    def handle_frame(self, frame: bytes) -> bytes | None:
        """One complete RTU frame in; the reply frame, or None for silence."""
        if len(frame) < 4 or crc16_modbus(frame[:-2]) != int.from_bytes(frame[-2:], "little"):
            return None
        unit, fc, data = frame[0], frame[1], frame[2:-2]
        broadcast = unit == 0
        if unit != self.device_id and not broadcast:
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
        if self.is_promass and data0 <= start and start + qty <= data0 + 2 * SCAN_SLOTS:
            self._access_s = self._draw(self.scan_access_s)  # served from the auto-scan buffer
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
            return 3 if value != 0 else struct.pack(">HH", 2, self.diagnostic_register)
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
            self._writable(a) == "scan" and integer_register(v, self.byte_order) > 9999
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
        return number + self.pdu_offset

    def _writable(self, address: int) -> str | None:
        """ "config" or "scan" for a writable register, None otherwise."""
        if not self.is_promass:
            return None
        number = address - self.pdu_offset
        if number in _CONFIG and number != 4918:
            return "config"
        return "scan" if SCAN_LIST <= number < SCAN_LIST + SCAN_SLOTS else None

    def _write(self, address: int, reg: int) -> None:
        number = address - self.pdu_offset
        value = integer_register(reg, self.byte_order)
        if SCAN_LIST <= number < SCAN_LIST + SCAN_SLOTS:
            self.scan_list[number - SCAN_LIST] = value
            return
        what = _CONFIG[number]
        if what == "address" and 1 <= value <= 247:
            self.device_id = value
        elif what == "byte_order" and value in _CODE_4915:
            self.byte_order = _CODE_4915[value]
        elif what == "baud" and value in _BAUD_CODES:
            self.baudrate = _BAUD_CODES[value]
        elif what == "parity" and 0 <= value <= 2:
            self.parity = "EON"[value]
        elif what == "delay":
            cur = self._config_regs()
            pair = [cur[self._pdu(4916)], cur[self._pdu(4917)]]
            pair[number - 4916] = reg
            ms = decode_value(pair, self.byte_order)
            if math.isfinite(ms) and 0.0 <= ms <= 100.0:
                self.reply_delay_s = ms / 1000.0
