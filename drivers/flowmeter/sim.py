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
(flips a bit of the CRC), `delay_next_reply(s)`, `clear_reply_faults()`.

Parts: the meter owns `settings` (sim_functions.MeterSettings: what a Modbus write changes; read
here as the meter's attributes), `modbus` (sim_functions.ModbusFunctions: the function codes,
given the settings, the register image and the lock; it counts `requests`, `writes` and
`write_requests`) and `reply_faults` (drivers/simkit/injection.py). It keeps the framing, the
timing, the measured values and the register image.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from typing import Protocol, Self

import numpy as np

from drivers.core.clock import RigClock
from drivers.flowmeter.registers import LPM_PER_M3S, PROMASS_83, Quantity, RegisterMap
from drivers.simkit.injection import ReplyFaults, scheduled_count
from drivers.simkit.pty import PtyPort
from drivers.flowmeter.sim_functions import MeterSettings, ModbusFunctions
from drivers.flowmeter.sim_codec import (
    DENSITY_KG_M3,
    FAULT_STATUS,
    MANUAL_DIRECT_ACCESS_S,
    MANUAL_REPLY_DELAY_S,
    MANUAL_SCAN_ACCESS_S,
    PROMASS_NUMBERS,
    SCAN_DATA,
    SCAN_LIST,
    TEMPERATURE_C,
    _BAUD_CODES,
    _CODE_4915,
    _PARITY_CODES,
    encode_value,
    integer_register,
)


class FlowPlant(Protocol):
    """What the meter measures (drivers.simkit.plant.Plant, a test's stand-in): "flow" (m³/s) at
    rig times t, "volume" (m³) at one. A plant may also have `t_start` (nothing before it)."""

    def samples(self, t: np.ndarray, keys: Sequence[str]) -> dict[str, np.ndarray]: ...

    def sample(self, t: float) -> dict[str, float]: ...


class SimFlowMeter:
    """A Modbus RTU flow meter on a pty (`path`). Use as a context manager."""

    identity = "SIM MODBUS FLOW METER"

    def __init__(
        self,
        plant: FlowPlant,
        clock: RigClock,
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
        device_id = register_map.device_id if device_id is None else device_id
        if not 1 <= device_id <= 247:
            raise ValueError("device_id must be 1..247")
        if byte_order is None and word_order is not None:
            byte_order = {"big": "3-2-1-0", "little": "1-0-3-2"}.get(word_order, word_order)
        byte_order = register_map.byte_order if byte_order is None else byte_order
        if byte_order not in _CODE_4915.values():
            raise ValueError(f"unknown byte order {byte_order!r}")
        # one rule for every register of the Promass: PDU address = the manual's number +
        # pdu_offset (-1: E+H numbers taken 1-based, the project's [A]; 0: PDU = number)
        self.settings = MeterSettings(
            device_id=device_id,
            byte_order=byte_order,
            baudrate=register_map.baudrate if baudrate is None else baudrate,
            parity=register_map.parity if parity is None else parity,
            reply_delay_s=reply_delay_s,
            is_promass=register_map.name.startswith("PROMASS"),
            pdu_offset=pdu_offset,
        )
        self.rng = np.random.default_rng(seed)
        self._timing_rng = np.random.default_rng(seed + 7919)  # the noise sequence stays as it was
        self.noise_lpm = noise_lpm
        self.gain, self.offset_lpm = (
            gain,
            offset_lpm,
        )  # the meter's own error (a % of reading, zero)
        self.damping_s = damping_s
        for name, (lo, hi) in (
            ("direct_access_s", direct_access_s),
            ("scan_access_s", scan_access_s),
        ):
            if not 0.0 <= lo <= hi <= 1.0:
                raise ValueError(f"{name} must be (low, high) with 0 <= low <= high <= 1 s")
        self.direct_access_s = direct_access_s
        self.scan_access_s = scan_access_s
        self.fault = False
        self.replies = 0
        self._lock = threading.Lock()
        self.modbus = ModbusFunctions(self.settings, self._registers, self._lock, self._scan_read)
        self.reply_faults: ReplyFaults[bool] = ReplyFaults(self._lock)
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

    def _scan_read(self) -> None:
        """The request is served from the auto-scan buffer: the scan list's access time."""
        self._access_s = self._draw(self.scan_access_s)

    # -- the settings and counters, as the meter's --------------------------------------------
    @property
    def device_id(self) -> int:
        return self.settings.device_id

    @property
    def byte_order(self) -> str:
        return self.settings.byte_order

    @property
    def baudrate(self) -> int:
        return self.settings.baudrate

    @property
    def parity(self) -> str:
        return self.settings.parity

    @property
    def reply_delay_s(self) -> float:
        return self.settings.reply_delay_s

    @reply_delay_s.setter
    def reply_delay_s(self, seconds: float) -> None:
        self.settings.reply_delay_s = seconds

    @property
    def scan_list(self) -> list[int]:
        return self.settings.scan_list

    @property
    def requests(self) -> int:
        """Frames addressed to us with a good CRC."""
        return self.modbus.requests

    @property
    def writes(self) -> int:
        """Accepted register writes (EEPROM wear in a real meter)."""
        return self.modbus.writes

    @property
    def write_requests(self) -> int:
        """Accepted write requests (06/16/23), however many registers."""
        return self.modbus.write_requests

    # -- fault injection --------------------------------------------------------------------
    def inject_exception(self, code: int = 4, n: int = 1) -> None:
        self.modbus.inject_exception(code, n)

    def corrupt_next_reply(self) -> None:
        """The next reply's CRC is wrong (its last bit flipped)."""
        self.reply_faults.corrupt(True)

    def drop_replies(self, n: int = 1) -> None:
        """Swallow the next `n` replies (the host times out)."""
        self.reply_faults.drop(n)

    def delay_next_reply(self, seconds: float) -> None:
        """The next reply goes out `seconds` later than it would."""
        self.reply_faults.delay(seconds)

    def clear_reply_faults(self) -> None:
        """Every queued reply fault dropped: the replies go out as they should again."""
        self.reply_faults.clear()

    def set_sensor_fault(self, on: bool) -> None:
        with self._lock:
            self.fault = bool(on)

    def inject_scheduled(self, fault: str, value: float | None) -> None:
        """One fault of the rig file's schedule (drivers.bench.rigfile_sim.SIM_FAULTS["flowmeter"])."""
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
        reply = self.modbus.handle_frame(frame)
        if reply is None:
            return
        with self._lock:
            if self.reply_faults.take_drop():
                return
            if self.reply_faults.take_corruption():
                reply = reply[:-1] + bytes((reply[-1] ^ 0x01,))
            extra = self.reply_faults.take_delay() or 0.0
            after = max(self.reply_delay_s, self._access_s)
            self._out.append((self._rx_last + after + extra, reply))
            self.replies += 1

    def _config_regs(self) -> dict[int, int]:
        s = self.settings
        if not s.is_promass:
            return {}
        code = {v: k for k, v in _CODE_4915.items()}[s.byte_order]
        baud = {v: k for k, v in _BAUD_CODES.items()}.get(s.baudrate, 4)
        d = encode_value(s.reply_delay_s * 1000.0, 4, s.byte_order)
        ints = {
            4910: s.device_id,
            4911: 0,
            4912: baud,
            4913: 0,
            4914: _PARITY_CODES.get(s.parity, 0),
            4915: code,
            4918: s.write_protect,
        }
        ints.update({SCAN_LIST + i: v for i, v in enumerate(s.scan_list)})
        regs = {s.pdu(n): integer_register(v, s.byte_order) for n, v in ints.items()}
        regs[s.pdu(4916)], regs[s.pdu(4917)] = d
        return regs

    def _scan_data(self, regs: dict[int, int]) -> dict[int, int]:
        """The auto-scan buffer: slot i (two registers from 5051 + 2i) holds the register the
        scan list's entry i names: a float fills the slot, an integer takes its first register
        ([A]: the second reads 0); an empty or unknown entry reads 0."""
        floats = {2007, 2009, 2017, 2610, 4916}  # the manual's FLOATs among PROMASS_NUMBERS
        out = {}
        pdu = self.settings.pdu
        for i, number in enumerate(self.settings.scan_list):
            at = pdu(SCAN_DATA + 2 * i)
            first = regs.get(pdu(number), 0) if number else 0
            second = regs.get(pdu(number) + 1, 0) if number in floats else 0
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
        if self.settings.is_promass:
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
        number = PROMASS_NUMBERS.get(name) if self.settings.is_promass else None
        at = q.address if number is None else self.settings.pdu(number)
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
