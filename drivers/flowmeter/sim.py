"""Simulated Modbus RTU flow meter: a small byte-level RTU slave on a pseudo-terminal.

Written from the Modbus RTU slave rules (INSTRUMENTS.md §7), not from the driver; pymodbus is not
used here, so the slave's behaviour (silence, exception order, framing) is our own and exact.

Framing: bytes from the host are collected until the line has been quiet for t3.5 (3.5 character
times of 11 bits at the configured baud rate; 1.75 ms above 19200 baud); that is one frame. A gap
longer than t1.5 (0.75 ms above 19200) between two chunks of one frame marks it broken (no reply).
A pty has no line timing, so the gaps are those between the host's writes. After t3.5 the frame
is checked, in this order:

1. CRC-16/MODBUS wrong, or shorter than 4 bytes -> no reply (the master times out).
2. unit id neither ours nor 0 -> silent. Broadcast (0): only writes (06, 16, 23) are executed, never
   answered; a broadcast read or anything else is ignored.
3. function not in {03, 04, 06, 08, 16, 23} -> exception 01. (Each frame stands alone: the next
   good request after an unknown function is answered normally.)
4. a request of the wrong length for its function -> no reply (treated as a framing error).
5. quantity outside 1–125 (03/04), 1–123 (16, or byte count ≠ 2·quantity), 1–118 (23, read and
   write, E+H's limit) -> exception 03.
6. start + quantity outside the existing registers -> exception 02; a write to a register that is
   not writable -> 02 ([A]: what a real Promass answers there is not in our reference).
7. an injected processing failure (`inject_exception`) -> that code (e.g. 04).

FC 03 and 04 read the same registers (as on the Promass). FC 08: sub-function 00 echoes the
request (loopback), 02 returns the diagnostic register (0: no fault bits are simulated [A]); any
other sub-function -> 01. FC 23 writes first, then reads (E+H); broadcast: the write only.

Timing, as the manual gives it: the reply leaves after the longer ([A]: the manual does not say
whether they add) of the reply delay (register 4916, factory 10 ms; writing 4916 changes it live)
and the access time: 25–50 ms for a direct access, 3–5 ms for a read inside the scan list's data
area (uniform in the range, seeded). All three are constructor arguments (`reply_delay_s`,
`direct_access_s`, `scan_access_s`); the defaults are the manual's, and the rig file's
`simulation.flowmeter` section sets them for a simulated bench.

Registers, for the Promass, where its manual numbers them, by ONE rule: PDU address = number +
`pdu_offset` (default -1: E+H numbers taken 1-based, the project's [A]; 0 for the other reading,
to exercise the driver's probe `PROMASS_83.shifted(+1)`): volume flow 2009, mass flow 2007,
temperature 2017, totaliser 2610, system condition 6859 (`PROMASS_NUMBERS`; units and types from
the map), the configuration registers 4910 address, 4912 baud code, 4913 mode, 4914 parity, 4915
byte order, 4916 reply delay (float, ms), 4918 write protection (read-only), the scan list
5001–5016 (register numbers 0–9999) and its data area 5051–5082 (slot i, two registers from
5051 + 2i, holds the register scan list entry i names: a float fills the slot, an integer takes
its first register and the second reads 0 [A]). Another map (the Siemens preset) has its values at
the map's addresses and no configuration block. 4910 and 4915 take effect live (after the reply).
Every accepted register write (06/16/23, broadcast included) is counted in `writes` (registers)
and `write_requests` (frames): EEPROM-backed in the real meter, a driver must not write in a loop.

Byte order, from E+H's table (INSTRUMENTS.md §6), not from the driver: a FLOAT's bytes are
numbered 3 (most significant) to 0 and the code lists them in the order they are sent, so the
factory 1-0-3-2 sends C D A B (25.0 -> registers [0x0000, 0x41C8]); an INTEGER goes MSB first
under 1-0-3-2 and 3-2-1-0 and LSB first under the other two. Defaults are the Promass factory
settings: address 247, 19200 baud, 8E1, byte order 1-0-3-2.

Meter model (seeded): the volume-flow register holds the mean of the plant's "flow" over the last
`damping_s` (sampled on a 1 kHz grid, not before `plant.t_start`), times `gain` plus `offset_lpm`
(the meter's own error, 1 and 0 unless the rig's simulation draws them), plus Gaussian noise
`noise_lpm`;
the totaliser holds the plant's "volume" now; mass flow = density × flow; temperature constant.
`set_sensor_fault(True)`: the measured values read NaN and the status reads `FAULT_STATUS` (≠ 1).

Other fault injection: `inject_exception(code, n)`, `drop_replies(n)`, `corrupt_next_reply()`
(flips a bit of the CRC), `delay_next_reply(s)`.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from typing import Any, Self

import numpy as np

from drivers.flowmeter.registers import LPM_PER_M3S, PROMASS_83, Quantity, RegisterMap, crc16_modbus
from drivers.simkit.injection import FaultInjection, scheduled_count
from drivers.simkit.pty import PtyPort

FAULT_STATUS = 2  # "not OK" system condition ([A]: the real code depends on the fault)
DENSITY_KG_M3 = 850.0  # hydraulic oil
TEMPERATURE_C = 40.0

_CODE_4915 = {0: "0-1-2-3", 1: "3-2-1-0", 2: "2-3-0-1", 3: "1-0-3-2"}
# E+H's table (INSTRUMENTS.md §6, written here from the manual, not from the driver's codec): a
# FLOAT's bytes are numbered 3 (the most significant: sign and exponent) down to 0, and the option
# lists them in the order they go on the wire. A float64 (not an E+H type; the Siemens preset's
# totaliser) extends the same pattern over bytes 7..0 [A].
_SENT_8 = {
    "3-2-1-0": (7, 6, 5, 4, 3, 2, 1, 0),
    "1-0-3-2": (1, 0, 3, 2, 5, 4, 7, 6),
    "2-3-0-1": (6, 7, 4, 5, 2, 3, 0, 1),
    "0-1-2-3": (0, 1, 2, 3, 4, 5, 6, 7),
}
# the Promass's register numbers as its manual gives them (INSTRUMENTS.md §6): measured values,
# the configuration block, the scan list and its data area (two registers a slot)
PROMASS_NUMBERS = {
    "mass_flow": 2007,
    "volume_flow": 2009,
    "temperature": 2017,
    "totalizer": 2610,
    "status": 6859,
}
_CONFIG = {
    4910: "address",
    4912: "baud",
    4913: "mode",
    4914: "parity",
    4915: "byte_order",
    4916: "delay",
    4917: "delay",
    4918: "write_protect",
}
SCAN_LIST, SCAN_DATA, SCAN_SLOTS = 5001, 5051, 16
_BAUD_CODES = {0: 1200, 1: 2400, 2: 4800, 3: 9600, 4: 19200, 5: 38400, 6: 57600, 7: 115200}
_PARITY_CODES = {"E": 0, "O": 1, "N": 2}
#: the manual's timing (s): "direct access typically 25-50 ms, auto-scan buffer 3-5 ms"; reply
#: delay 10 ms (4916, factory). The reply leaves after the longer of the delay and the access [A]
MANUAL_DIRECT_ACCESS_S = (0.025, 0.050)
MANUAL_SCAN_ACCESS_S = (0.003, 0.005)
MANUAL_REPLY_DELAY_S = 0.010
FC23_MAX = 118  # E+H: FC 23 reads and writes at most 118 registers


def _with_crc(body: bytes) -> bytes:
    return body + crc16_modbus(body).to_bytes(2, "little")


def encode_value(value: float, nbytes: int, code: str) -> list[int]:
    """A float as registers in byte-order `code` (float32: nbytes 4, float64: 8): the bytes are
    sent in the order the code lists them, byte nbytes-1 being the value's most significant."""
    be = struct.pack(">f" if nbytes == 4 else ">d", value)
    sent = [int(c) for c in code.split("-")] if nbytes == 4 else _SENT_8[code]
    wire = bytes(be[nbytes - 1 - k] for k in sent)
    return [wire[i] << 8 | wire[i + 1] for i in range(0, nbytes, 2)]


def decode_value(regs: list[int], code: str) -> float:
    """Inverse of `encode_value` (the float written to 4916)."""
    wire = b"".join(r.to_bytes(2, "big") for r in regs)
    n = len(wire)
    sent = [int(c) for c in code.split("-")] if n == 4 else _SENT_8[code]
    be = bytearray(n)
    for pos, k in enumerate(sent):
        be[n - 1 - k] = wire[pos]
    return float(struct.unpack(">f" if n == 4 else ">d", bytes(be))[0])


def integer_register(value: int, code: str) -> int:
    """An INTEGER as its register: MSB first under 1-0-3-2 and 3-2-1-0 (the manual); the two
    other orders send the lower-numbered byte first, as in their first pair [I]. Its own inverse."""
    sent = [int(c) for c in code.split("-")]
    v = value & 0xFFFF
    return ((v & 0xFF) << 8 | v >> 8) if sent[0] < sent[1] else v


class SimFlowMeter(FaultInjection[bool]):
    """A Modbus RTU flow meter on a pty (`path`). Use as a context manager."""

    identity = "SIM MODBUS FLOW METER"

    def __init__(
        self,
        plant: Any,
        clock: Any,
        *,
        device_id: int | None = None,
        word_order: str | None = None,
        byte_order: str | None = None,
        register_map: RegisterMap = PROMASS_83,
        baudrate: int | None = None,
        parity: str | None = None,
        seed: int = 0,
        noise_lpm: float = 0.005,
        gain: float = 1.0,
        offset_lpm: float = 0.0,
        damping_s: float = 0.05,
        reply_delay_s: float = MANUAL_REPLY_DELAY_S,
        direct_access_s: tuple[float, float] = MANUAL_DIRECT_ACCESS_S,
        scan_access_s: tuple[float, float] = MANUAL_SCAN_ACCESS_S,
        pdu_offset: int = -1,
        strict_gaps: bool = False,
    ) -> None:
        self.plant = plant
        # the t1.5 rule (a pause inside a frame aborts it) on a pty: off unless asked. A pty has
        # no line timing; the host's writes of one frame, delayed by its other threads, came
        # apart by more than 0.75 ms in --fast runs and every request was dropped
        self.strict_gaps = strict_gaps
        self.clock = clock
        self.map = register_map
        self.device_id = register_map.device_id if device_id is None else device_id
        if not 1 <= self.device_id <= 247:
            raise ValueError("device_id must be 1..247")
        if byte_order is None and word_order is not None:
            byte_order = {"big": "3-2-1-0", "little": "1-0-3-2"}.get(word_order, word_order)
        self.byte_order = register_map.byte_order if byte_order is None else byte_order
        if self.byte_order not in _CODE_4915.values():
            raise ValueError(f"unknown byte order {self.byte_order!r}")
        self.baudrate = register_map.baudrate if baudrate is None else baudrate
        self.parity = register_map.parity if parity is None else parity
        self.rng = np.random.default_rng(seed)
        self._timing_rng = np.random.default_rng(seed + 7919)  # the noise sequence stays as it was
        self.noise_lpm = noise_lpm
        self.gain, self.offset_lpm = (
            gain,
            offset_lpm,
        )  # the meter's own error (a % of reading, zero)
        self.damping_s = damping_s
        self.reply_delay_s = reply_delay_s
        for name, (lo, hi) in (
            ("direct_access_s", direct_access_s),
            ("scan_access_s", scan_access_s),
        ):
            if not 0.0 <= lo <= hi <= 1.0:
                raise ValueError(f"{name} must be (low, high) with 0 <= low <= high <= 1 s")
        self.direct_access_s = direct_access_s
        self.scan_access_s = scan_access_s
        self.is_promass = register_map.name.startswith("PROMASS")
        # one rule for every register of the Promass: PDU address = the manual's number + this
        # (-1: E+H numbers taken 1-based, the project's [A]; 0: PDU = number)
        self.pdu_offset = pdu_offset
        self.scan_list = [0] * SCAN_SLOTS  # EEPROM-backed in the real meter
        self.diagnostic_register = 0  # FC 08 sub-function 02 ([A]: no fault bits simulated)
        self.fault = False
        self.requests = 0  # frames addressed to us with a good CRC
        self.writes = 0  # accepted register writes (EEPROM wear in a real meter)
        self.write_requests = 0  # accepted write requests (06/16/23), however many registers
        self.replies = 0
        self.write_protect = 0
        self._exc: list[int] = []
        self._init_fault_injection()  # drop_replies, delay_next_reply, corrupt_next_reply
        self._lock = threading.Lock()
        self._rx = bytearray()
        self._rx_last = 0.0
        self._rx_broken = False
        self._access_s = 0.0
        self._out: list[tuple[float, bytes]] = []
        self._port = PtyPort(self, name="flowmeter")
        self.path = self._port.path

    # -- timing -----------------------------------------------------------------------------
    def _t15_t35(self) -> tuple[float, float]:
        if self.baudrate > 19200:
            return 0.00075, 0.00175
        char = 11.0 / self.baudrate
        return 1.5 * char, 3.5 * char

    def _draw(self, span: tuple[float, float]) -> float:
        lo, hi = span
        return lo if hi <= lo else float(self._timing_rng.uniform(lo, hi))

    # -- fault injection --------------------------------------------------------------------
    def inject_exception(self, code: int = 4, n: int = 1) -> None:
        with self._lock:
            self._exc += [code] * n

    def corrupt_next_reply(self) -> None:
        """The next reply's CRC is wrong (its last bit flipped)."""
        self._queue_corruption(True)

    def set_sensor_fault(self, on: bool) -> None:
        with self._lock:
            self.fault = bool(on)

    def inject_scheduled(self, fault: str, value: float | None) -> None:
        """One fault of the rig file's schedule (drivers.bench.rigfile.SIM_FAULTS["flowmeter"])."""
        if fault in ("sensor_fault", "sensor_ok"):
            self.set_sensor_fault(fault == "sensor_fault")
        elif fault == "exception":
            self.inject_exception(scheduled_count(fault, value), 1)
        elif fault == "drop_replies":
            self.drop_replies(scheduled_count(fault, value))
        else:
            self.corrupt_next_reply()

    @property
    def status(self) -> int:
        return FAULT_STATUS if self.fault else 1

    # -- PtyPort instrument interface -------------------------------------------------------
    def receive(self, data: bytes) -> bytes:
        now = time.monotonic()
        t15, t35 = self._t15_t35()
        if self._rx and now - self._rx_last >= t35:  # the previous frame ended (tick was late)
            self._frame_done()
        if self.strict_gaps and self._rx and now - self._rx_last > t15:
            self._rx_broken = True  # inter-character gap > t1.5: aborted
        self._rx += data
        self._rx_last = now
        return b""

    def tick(self) -> tuple[bytes, float | None]:
        now = time.monotonic()
        _, t35 = self._t15_t35()
        if self._rx and now - self._rx_last >= t35:
            self._frame_done()
        out = b""
        with self._lock:
            due = [r for r in self._out if r[0] <= now]
            self._out = [r for r in self._out if r[0] > now]
        for _, frame in due:
            out += frame
        waits = [t - now for t, _ in self._out]
        if self._rx:
            waits.append(self._rx_last + t35 - now)
        return out, (max(min(waits), 0.0) if waits else None)

    def _frame_done(self) -> None:
        frame, broken = bytes(self._rx), self._rx_broken
        self._rx.clear()
        self._rx_broken = False
        if broken:
            return
        self._access_s = self._draw(self.direct_access_s)
        reply = self.handle_frame(frame)
        if reply is None:
            return
        with self._lock:
            if self._take_drop():
                return
            if self._take_corruption():
                reply = reply[:-1] + bytes((reply[-1] ^ 0x01,))
            extra = self._take_delay() or 0.0
            after = max(self.reply_delay_s, self._access_s)
            self._out.append((self._rx_last + after + extra, reply))
            self.replies += 1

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

    def _config_regs(self) -> dict[int, int]:
        if not self.is_promass:
            return {}
        code = {v: k for k, v in _CODE_4915.items()}[self.byte_order]
        baud = {v: k for k, v in _BAUD_CODES.items()}.get(self.baudrate, 4)
        d = encode_value(self.reply_delay_s * 1000.0, 4, self.byte_order)
        ints = {
            4910: self.device_id,
            4911: 0,
            4912: baud,
            4913: 0,
            4914: _PARITY_CODES.get(self.parity, 0),
            4915: code,
            4918: self.write_protect,
        }
        ints.update({SCAN_LIST + i: v for i, v in enumerate(self.scan_list)})
        regs = {self._pdu(n): integer_register(v, self.byte_order) for n, v in ints.items()}
        regs[self._pdu(4916)], regs[self._pdu(4917)] = d
        return regs

    def _scan_data(self, regs: dict[int, int]) -> dict[int, int]:
        """The auto-scan buffer: slot i (two registers from 5051 + 2i) holds the register the
        scan list's entry i names: a float fills the slot, an integer takes its first register
        ([A]: the second reads 0); an empty or unknown entry reads 0."""
        floats = {2007, 2009, 2017, 2610, 4916}  # the manual's FLOATs among PROMASS_NUMBERS
        out = {}
        for i, number in enumerate(self.scan_list):
            at = self._pdu(SCAN_DATA + 2 * i)
            first = regs.get(self._pdu(number), 0) if number else 0
            second = regs.get(self._pdu(number) + 1, 0) if number in floats else 0
            out[at], out[at + 1] = first, second
        return out

    # -- values -----------------------------------------------------------------------------
    def _measure(self) -> dict[str, float]:
        """SI values now: flow m³/s (damped, noisy), volume m³, mass flow kg/s, temperature °C."""
        if self.fault:
            return {k: math.nan for k in ("volume_flow", "totalizer", "mass_flow", "temperature")}
        t = self.clock.now()
        grid = t - np.arange(0.0, max(self.damping_s, 1e-3), 1e-3)[::-1]
        grid = grid[grid >= getattr(self.plant, "t_start", -np.inf)]  # damped since power-on
        if not grid.size:
            grid = np.array([t])
        flow = float(np.mean(self.plant.samples(grid, keys=("flow",))["flow"]))  # (only it)
        flow = self.gain * flow + self.offset_lpm / LPM_PER_M3S
        flow += float(self.rng.normal(0.0, self.noise_lpm)) / LPM_PER_M3S
        volume = float(self.plant.sample(t)["volume"])
        return {
            "volume_flow": flow,
            "totalizer": volume,
            "mass_flow": DENSITY_KG_M3 * flow,
            "temperature": TEMPERATURE_C,
        }

    def _registers(self) -> dict[int, int]:
        regs = self._config_regs()
        si = self._measure()
        for name, q in self.map.quantities().items():
            regs.update(self._encode(name, q, si))
        if self.is_promass:
            regs.update(self._scan_data(regs))
        return regs

    def _encode(self, name: str, q: Quantity, si: dict[str, float]) -> dict[int, int]:
        if name == "status":
            vals = [integer_register(self.status, self.byte_order)]
        elif name == "identity":
            text = self.identity.encode("ascii")[: 2 * q.n_registers].ljust(2 * q.n_registers, b" ")
            vals = [text[i] << 8 | text[i + 1] for i in range(0, len(text), 2)]
        elif q.type in ("float32", "float64"):
            raw = si[name] / q.si_factor
            vals = encode_value(raw, 4 if q.type == "float32" else 8, self.byte_order)
        else:
            raw_i = 0 if math.isnan(si.get(name, 0.0)) else round(si[name] / q.si_factor)
            vals = [integer_register(raw_i, self.byte_order)]
        # the Promass's values where its manual numbers them; another map's where the map says
        number = PROMASS_NUMBERS.get(name) if self.is_promass else None
        at = q.address if number is None else self._pdu(number)
        return {at + i: v for i, v in enumerate(vals)}

    # -- life cycle -------------------------------------------------------------------------
    def start(self) -> Self:
        self._port.start()
        return self

    def stop(self) -> None:
        self._port.stop()

    @property
    def error(self) -> BaseException | None:
        return self._port.error

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
