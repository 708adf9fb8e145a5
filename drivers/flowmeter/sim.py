"""Simulated Modbus RTU flow meter: a small byte-level RTU slave on a pseudo-terminal.

Written from the Modbus RTU slave rules (INSTRUMENTS.md §7), not from the driver; pymodbus is not
used here, so the slave's behaviour (silence, exception order, framing) is our own and exact.

Framing: bytes from the host are collected until the line has been quiet for t3.5 (3.5 character
times of 11 bits at the configured baud rate; 1.75 ms above 19200 baud); that is one frame. A gap
longer than t1.5 (0.75 ms above 19200) between two chunks of one frame marks it broken (no reply).
A pty has no line timing, so the gaps are those between the host's writes. After t3.5 the frame
is checked, in this order:

1. CRC-16/MODBUS wrong, or shorter than 4 bytes -> no reply (the master times out).
2. unit id neither ours nor 0 -> silent. Broadcast (0): only writes (06, 16) are executed, never
   answered; a broadcast read or anything else is ignored.
3. function not in {03, 04, 06, 16} -> exception 01. (Each frame stands alone: the next good
   request after an unknown function is answered normally.)
4. a request of the wrong length for its function -> no reply (treated as a framing error).
5. quantity outside 1–125 (03/04) or 1–123 (16, or byte count ≠ 2·quantity) -> exception 03.
6. start + quantity outside the existing registers -> exception 02; a write to a register that is
   not writable -> 02 ([A]: what a real Promass answers there is not in our reference).
7. an injected processing failure (`inject_exception`) -> that code (e.g. 04).

FC 03 and 04 read the same registers (as on the Promass). The reply goes out `reply_delay_s` after
the frame ended: the Promass default is 10 ms (register 4916); the simulator defaults to 2 ms to
keep tests fast (`reply_delay_s=0.010` gives the real figure). Writing 4916 changes it live.

Registers: those of the register map (`drivers.flowmeter.driver.PROMASS_83` by default: volume flow,
mass flow, temperature, totaliser, system condition) and, for the Promass, the configuration
registers 4910 address, 4912 baud code, 4913 mode, 4914 parity, 4915 byte order, 4916 reply delay
(float, ms), 4918 write protection (read-only). 4910 and 4915 take effect live (after the reply).
Every accepted write (06/16, broadcast included) is counted in `writes` (EEPROM-backed in the real
meter): a driver must leave it at 0.

Defaults are the Promass factory settings: address 247, 19200 baud, 8E1, byte order 1-0-3-2 (the
meaning of the codes is the table in `drivers.flowmeter.driver`; the simulator encodes it on its own).

Meter model (seeded): the volume-flow register holds the mean of the plant's "flow" over the last
`damping_s` (sampled on a 1 kHz grid, not before `plant.t_start`) plus Gaussian noise `noise_lpm`;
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
from drivers.simkit.injection import FaultInjection
from drivers.simkit.pty import PtyPort

FAULT_STATUS = 2  # "not OK" system condition ([A]: the real code depends on the fault)
DENSITY_KG_M3 = 850.0  # hydraulic oil
TEMPERATURE_C = 40.0

# the encoding the simulator applies, written independently of the driver: for each code, the
# index into the value's big-endian bytes A B C D of the byte sent at each wire position
_CODE_4915 = {0: "0-1-2-3", 1: "3-2-1-0", 2: "2-3-0-1", 3: "1-0-3-2"}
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
_BAUD_CODES = {0: 1200, 1: 2400, 2: 4800, 3: 9600, 4: 19200, 5: 38400, 6: 57600, 7: 115200}
_PARITY_CODES = {"E": 0, "O": 1, "N": 2}


def _with_crc(body: bytes) -> bytes:
    return body + crc16_modbus(body).to_bytes(2, "little")


def encode_value(value: float, nbytes: int, code: str) -> list[int]:
    """A float as registers in byte-order `code` (float32: nbytes 4, float64: 8)."""
    be = struct.pack(">f" if nbytes == 4 else ">d", value)
    order = [int(c) for c in code.split("-")]  # wire position k carries be[order[k]]
    if nbytes == 8:  # same two choices, per 16-bit register
        words_reversed, swapped = order[0] >= 2, order[0] % 2 == 1
        regs = [be[i : i + 2] for i in range(0, 8, 2)]
        if words_reversed:
            regs.reverse()
        wire = b"".join(r[::-1] if swapped else r for r in regs)
    else:
        wire = bytes(be[i] for i in order)
    return [wire[i] << 8 | wire[i + 1] for i in range(0, nbytes, 2)]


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
        damping_s: float = 0.05,
        reply_delay_s: float = 0.002,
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
            byte_order = {"big": "0-1-2-3", "little": "2-3-0-1"}.get(word_order, word_order)
        self.byte_order = register_map.byte_order if byte_order is None else byte_order
        if self.byte_order not in _CODE_4915.values():
            raise ValueError(f"unknown byte order {self.byte_order!r}")
        self.baudrate = register_map.baudrate if baudrate is None else baudrate
        self.parity = register_map.parity if parity is None else parity
        self.rng = np.random.default_rng(seed)
        self.noise_lpm = noise_lpm
        self.damping_s = damping_s
        self.reply_delay_s = reply_delay_s
        self.is_promass = register_map.name.startswith("PROMASS")
        self.fault = False
        self.requests = 0  # frames addressed to us with a good CRC
        self.writes = 0  # accepted register writes (EEPROM wear in a real meter)
        self.replies = 0
        self.write_protect = 0
        self._exc: list[int] = []
        self._init_fault_injection()  # drop_replies, delay_next_reply, corrupt_next_reply
        self._lock = threading.Lock()
        self._rx = bytearray()
        self._rx_last = 0.0
        self._rx_broken = False
        self._out: list[tuple[float, bytes]] = []
        self._port = PtyPort(self, name="flowmeter")
        self.path = self._port.path

    # -- timing -----------------------------------------------------------------------------
    def _t15_t35(self) -> tuple[float, float]:
        if self.baudrate > 19200:
            return 0.00075, 0.00175
        char = 11.0 / self.baudrate
        return 1.5 * char, 3.5 * char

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
        reply = self.handle_frame(frame)
        if reply is None:
            return
        with self._lock:
            if self._take_drop():
                return
            if self._take_corruption():
                reply = reply[:-1] + bytes((reply[-1] ^ 0x01,))
            extra = self._take_delay() or 0.0
            self._out.append((self._rx_last + self.reply_delay_s + extra, reply))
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
        if broadcast and fc not in (6, 16):
            return None
        with self._lock:
            self.requests += 1

        def exc(code: int) -> bytes | None:
            return None if broadcast else _with_crc(bytes((unit, fc | 0x80, code)))

        if fc not in (3, 4, 6, 16):
            return exc(1)
        if fc in (3, 4, 6) and len(data) != 4:
            return None
        start, qty = struct.unpack(">HH", data[:4]) if len(data) >= 4 else (0, 0)
        if fc in (3, 4):
            if not 1 <= qty <= 125:
                return exc(3)
            regs = self._registers()
            if any(a not in regs for a in range(start, start + qty)):
                return exc(2)
            if (code := self._injected()) is not None:
                return exc(code)
            body = b"".join(regs[a].to_bytes(2, "big") for a in range(start, start + qty))
            return _with_crc(bytes((unit, fc, 2 * qty)) + body)
        if fc == 6:
            values, qty = [qty], 1  # FC06: the "quantity" field is the value
        else:
            if len(data) < 5 or len(data) != 5 + data[4]:
                return None
            if not 1 <= qty <= 123 or data[4] != 2 * qty:
                return exc(3)
            values = [int.from_bytes(data[5 + 2 * i : 7 + 2 * i], "big") for i in range(qty)]
        regs = self._registers()
        if any(a not in regs or not self._writable(a) for a in range(start, start + qty)):
            return exc(2)
        if (code := self._injected()) is not None:
            return exc(code)
        for a, v in zip(range(start, start + qty), values):
            self._write(a, v)
        with self._lock:
            self.writes += qty
        reply = None if broadcast else _with_crc(bytes((unit, fc)) + data[:4])
        return reply  # carries the old address if 4910 was just written

    def _injected(self) -> int | None:
        with self._lock:
            return self._exc.pop(0) if self._exc else None

    def _writable(self, address: int) -> bool:
        return self.is_promass and address in _CONFIG and address != 4918

    def _write(self, address: int, value: int) -> None:
        what = _CONFIG[address]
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
            hi, lo = cur[4916], cur[4917]
            if address == 4916:
                hi = value
            else:
                lo = value
            ms = struct.unpack(">f", bytes(self._unpermute([hi, lo])))[0]
            if math.isfinite(ms) and 0.0 <= ms <= 100.0:
                self.reply_delay_s = ms / 1000.0

    def _unpermute(self, regs: list[int]) -> list[int]:
        wire = b"".join(r.to_bytes(2, "big") for r in regs)
        order = [int(c) for c in self.byte_order.split("-")]
        be = [0] * 4
        for k, i in enumerate(order):
            be[i] = wire[k]
        return be

    def _config_regs(self) -> dict[int, int]:
        if not self.is_promass:
            return {}
        code = {v: k for k, v in _CODE_4915.items()}[self.byte_order]
        baud = {v: k for k, v in _BAUD_CODES.items()}.get(self.baudrate, 4)
        d = encode_value(self.reply_delay_s * 1000.0, 4, self.byte_order)
        return {
            4910: self.device_id,
            4911: 0,
            4912: baud,
            4913: 0,
            4914: _PARITY_CODES.get(self.parity, 0),
            4915: code,
            4916: d[0],
            4917: d[1],
            4918: self.write_protect,
        }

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
        flow = float(np.mean(self.plant.samples(grid)["flow"]))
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
        return regs

    def _encode(self, name: str, q: Quantity, si: dict[str, float]) -> dict[int, int]:
        if name == "status":
            vals = [self.status & 0xFFFF]
        elif name == "identity":
            text = self.identity.encode("ascii")[: 2 * q.n_registers].ljust(2 * q.n_registers, b" ")
            vals = [text[i] << 8 | text[i + 1] for i in range(0, len(text), 2)]
        elif q.type in ("float32", "float64"):
            raw = si[name] / q.si_factor
            vals = encode_value(raw, 4 if q.type == "float32" else 8, self.byte_order)
        else:
            raw_i = 0 if math.isnan(si.get(name, 0.0)) else round(si[name] / q.si_factor)
            vals = [raw_i & 0xFFFF]
        return {q.address + i: v for i, v in enumerate(vals)}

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
