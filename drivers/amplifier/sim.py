"""Simulated HUBERT A1230-01/-02 power amplifier: the far end of drivers/amplifier/driver.py.

Written from the manual (INSTRUMENTS.md §2), not from the driver: it shares no code or table with
it, so a test of the driver against it is a second witness. Byte level, as the amplifier's USB
virtual COM port sees the bytes (drivers/simkit/pty.py calls `receive` with whatever arrives, and
`tick` to let the frame timer fire).

Protocol facts [C]: frames ``[length][address][command][data...]``, length counting the whole
frame; the amplifier acts only on its own address (1..99, default 1) and on address 100; a frame
not complete 500 ms after its first byte is dropped and answered 0xFD; an unknown command is
answered 0xFE; the reply is sent after execution and mirrors the request (length, address,
command; a query adds its data byte). Example ``04 01 02 01`` → ``03 01 02``.

Choices [A] (not in any source read):

* 0xFD and 0xFE are sent as one bare byte. A frame with a foreign address is dropped silently,
  also when it times out or carries an unknown command; a timed-out frame whose address byte has
  not arrived yet (only its length byte) is answered 0xFD.
* A wrong data length for a known command, or a value out of range (a relay set to 2, address
  0 or > 99, interlock mode > 1) is answered 0xFE and changes nothing.
* A length byte below 3 or above 4 (no command of the table is longer) is discarded silently.
* The reply to a frame sent to address 100 carries 100 (it mirrors the request). 0x12 (set
  address) replies with the old address, the mirrored one; the new one applies from the next frame.
* 0x04 1 while an error bit is set or the interlock is on is executed as "nothing changes": the
  mirrored reply is sent and the status shows b3 still 0 (the driver's read-back catches it).
* Error bits (0x09) latch until `clear_faults()` (the cause gone and the fault acknowledged on the
  front panel); any of them opens the output relay. Status b1 = error bits 0..4 (short circuit,
  over-current, power loss), b2 = bits 5..6 (heat-sink / transformer over-temperature), b0
  ready = no error bit and interlock off.
* Interlock signal (0x56): the manual has "0 off / 1 on" but not whether "on" is the loop open
  or closed, so that is a setting of this instrument, `interlock_on_means`: "loop_open" (1 = the
  loop open, the output blocked; the default) or "loop_closed" (1 = the loop closed, the output
  allowed). The blocking itself does not depend on it: an open loop (or a latched trip) always
  keeps the output relay open and status b0 (ready) off. In latching mode a trip stays on after
  the loop closes again, until ``0x54 0``; in live mode it
  follows the loop; mode "off" (query 2, not settable over USB) ignores it.
* 0x05 (operating voltage) 0 both supplies low, 1 both high, 2 only UB+ high, 3 only UB− high;
  0x06 replies one byte °C; 0x08 one byte %; 0x16 is accepted and sets the hardware revision.
* Power-on: start configuration 0x0C (input relays off, both supplies high), output relay off.

Plant coupling: `plant.set_amplifier(enabled=<output relay on and an input relay on>, gain=gain)`
whenever one of them changes; the gain is a constructor fact (the rig file's), not settable.
`input_ohm` is the input impedance the generator sees (100e3, 50.0 or math.inf) and
`on_input_change(ohm)` is called when it changes.

Fault injection for tests: `inject_fault(name)` (ERROR_BITS names, or "over_temperature",
"over_current", "interlock"), `clear_faults()`, `trip_interlock()` / `close_interlock()`,
`drop_replies(n)`, `delay_next_reply(s)`, `corrupt_next_reply(kind)` (the queueing is simkit's
`ReplyFaults`, a part the simulator owns and calls with its lock held).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Protocol

from drivers.core.clock import RigClock
from drivers.simkit.injection import ReplyFaults, scheduled_count
from drivers.simkit.pty import ReplyPort, call_later

FRAME_TIMEOUT_S = 0.5
BROADCAST = 100
ANSWER_TIMEOUT = b"\xfd"
ANSWER_UNKNOWN = b"\xfe"
TYPE_A1230 = 0x10
START_CONFIG_DEFAULT = 0x0C

# error byte (0x09) bits, from the manual
ERROR_BITS = {
    "short_circuit": 0,
    "overcurrent_pos": 1,
    "overcurrent_neg": 2,
    "power_loss_pos": 3,
    "power_loss_neg": 4,
    "heatsink_overtemp": 5,
    "transformer_overtemp": 6,
    "hardware_failure": 7,
}
ALIASES = {"over_temperature": "heatsink_overtemp", "over_current": "overcurrent_pos"}
OVERLOAD_MASK = 0b0001_1111  # -> status b1 [A]
OVERTEMP_MASK = 0b0110_0000  # -> status b2 [A]

# code -> data bytes a request carries (queries: 0)
_SETS = {0x02: 1, 0x03: 1, 0x04: 1, 0x05: 1, 0x10: 1, 0x12: 1, 0x16: 1, 0x53: 1, 0x54: 1}
_QUERIES = (0x01, 0x06, 0x08, 0x09, 0x11, 0x13, 0x14, 0x15, 0x17, 0x55, 0x56)


class AmplifierPlant(Protocol):
    """What the amplifier drives (drivers.simkit.plant.Plant, a test's fake)."""

    def set_amplifier(self, *, enabled: bool, gain: float) -> None: ...


class SimAmplifier:
    """One A1230 at `address`. Thread-safe: the pty thread and a test may call it at once."""

    def __init__(
        self,
        plant: AmplifierPlant,
        clock: RigClock | None = None,
        *,
        seed: int = 0,
        current_noise_a: float = 0.0,
        gain: float = 1.0,
        address: int = 1,
        firmware: int = 0x12,
        hardware: int = 0x21,
        temperature_c: float = 35.0,
        interlock_mode: str = "latching",
        interlock_on_means: str = "loop_open",
        monotonic: Callable[[], float] = time.monotonic,
        on_input_change: Callable[[float], None] | None = None,
    ) -> None:
        # seed / current_noise_a: kept for drivers/bench/simulated.py; the monitors are on the CAN
        # module now, so nothing here is noisy
        self.plant = plant
        self.clock = clock
        self.seed = seed
        self.current_noise_a = current_noise_a
        self.gain = float(gain)
        self.address = address
        self.firmware = firmware
        self.hardware = hardware
        self.temperature_c = temperature_c
        self.power_loss_pct = 0
        if interlock_mode not in ("latching", "live", "off"):
            raise ValueError(f"interlock mode {interlock_mode!r}")
        self.interlock_mode = interlock_mode
        if interlock_on_means not in ("loop_open", "loop_closed"):
            raise ValueError(f"interlock_on_means {interlock_on_means!r}")
        self.interlock_on_means = interlock_on_means
        self.frames_by_command: dict[int, int] = {}  # command code -> frames executed (ours)
        self.monotonic = monotonic
        self.on_input_change = on_input_change
        self._lock = threading.RLock()
        self._buf = bytearray()
        self._t_first = 0.0  # monotonic time of the buffered frame's first byte
        # queued with _lock held, taken in _deliver (under it); delay_next_reply needs `attach`
        self.reply_faults: ReplyFaults[str] = ReplyFaults(self._lock)
        self._port: ReplyPort | None = None
        self.frames_timed_out = 0
        # power-on [C]: start configuration 0x0C, output off [A]
        self.start_config = START_CONFIG_DEFAULT
        self.errors = 0
        self.loop_open = False  # the external interlock loop
        self.latched = False  # a latched interlock trip
        self.enabled = False  # output relay
        self.input_50 = bool(self.start_config & 1)
        self.input_100k = bool(self.start_config & 2)
        self.supply_pos_high = bool(self.start_config & 4)
        self.supply_neg_high = bool(self.start_config & 8)
        self._pushed: tuple[bool, float] | None = None
        self._ohm = self.input_ohm
        self._push_plant()

    # -- derived state ----------------------------------------------------------------------
    @property
    def input_ohm(self) -> float:
        """Input impedance: 50 Ω relay wins if both are on [A], else 100 kΩ, else open."""
        if self.input_50:
            return 50.0
        if self.input_100k:
            return 100e3
        return math.inf

    @property
    def interlock(self) -> bool:
        """Interlock signal (0x56): active, the output blocked."""
        if self.interlock_mode == "off":
            return False
        if self.interlock_mode == "latching":
            return self.loop_open or self.latched
        return self.loop_open

    @property
    def status(self) -> int:
        b = 0
        if not self.errors and not self.interlock:
            b |= 1
        if self.errors & OVERLOAD_MASK:
            b |= 2
        if self.errors & OVERTEMP_MASK:
            b |= 4
        b |= self.enabled << 3 | self.input_50 << 4 | self.input_100k << 5
        b |= self.supply_pos_high << 6 | self.supply_neg_high << 7
        return b

    def _settle(self) -> None:
        """Apply the safety rules, then tell the plant and the generator what changed."""
        if (self.errors or self.interlock) and self.enabled:
            self.enabled = False
        self._push_plant()
        ohm = self.input_ohm
        if ohm != self._ohm:
            self._ohm = ohm
            if self.on_input_change is not None:
                self.on_input_change(ohm)

    def _push_plant(self) -> None:
        drive = (self.enabled and (self.input_50 or self.input_100k), self.gain)
        if drive != self._pushed:
            self._pushed = drive
            self.plant.set_amplifier(enabled=drive[0], gain=drive[1])

    # -- fault injection --------------------------------------------------------------------
    def inject_fault(self, name: str) -> None:
        """Set an error bit (ERROR_BITS name or alias) — the output relay opens — or, for
        "interlock", open the interlock loop."""
        with self._lock:
            if name == "interlock":
                self._trip()
            else:
                self.errors |= 1 << ERROR_BITS[ALIASES.get(name, name)]
                if name in ("over_temperature", "heatsink_overtemp"):
                    self.temperature_c = max(self.temperature_c, 90.0)
            self._settle()

    def clear_faults(self) -> None:
        """The causes are gone: error bits cleared (the output stays off)."""
        with self._lock:
            self.errors = 0
            self.temperature_c = min(self.temperature_c, 35.0)
            self._settle()

    def _trip(self) -> None:
        self.loop_open = True
        if self.interlock_mode == "latching":
            self.latched = True

    def trip_interlock(self) -> None:
        """Open the external interlock loop (in latching mode the trip latches)."""
        with self._lock:
            self._trip()
            self._settle()

    def close_interlock(self) -> None:
        """Close the loop again (a latched trip still needs 0x54 0)."""
        with self._lock:
            self.loop_open = False
            self._settle()

    def corrupt_next_reply(self, kind: str = "command") -> None:
        """ "command": wrong command byte; "address": wrong address; "truncate": last byte lost."""
        assert kind in ("command", "address", "truncate")
        self.reply_faults.corrupt(kind)

    def drop_replies(self, n: int = 1) -> None:
        """Swallow the next `n` replies (the host times out)."""
        self.reply_faults.drop(n)

    def delay_next_reply(self, seconds: float) -> None:
        """The next reply goes out `seconds` later, through the attached port."""
        self.reply_faults.delay(seconds)

    def clear_reply_faults(self) -> None:
        """Every queued reply fault dropped: the replies go out as they should again."""
        self.reply_faults.clear()

    def inject_scheduled(self, fault: str, value: float | None) -> None:
        """One fault of the rig file's schedule (drivers.bench.rigfile_sim.SIM_FAULTS["amplifier"])."""
        if fault == "clear":
            self.clear_faults()
        elif fault == "interlock_closed":
            self.close_interlock()
        elif fault == "drop_replies":
            self.drop_replies(scheduled_count(fault, value))
        elif fault == "corrupt_reply":
            self.corrupt_next_reply("command")
        else:
            self.inject_fault(fault)

    def attach(self, port: ReplyPort) -> None:
        """`port.send(data)` carries late replies (the pty port)."""
        self._port = port

    # -- byte stream ------------------------------------------------------------------------
    def _expire(self, now: float) -> bytes:
        """Drop a buffered partial frame whose 500 ms ran out; the 0xFD it earns."""
        if not self._buf or now - self._t_first < FRAME_TIMEOUT_S:
            return b""
        addr = self._buf[1] if len(self._buf) > 1 else None
        self._buf.clear()
        self.frames_timed_out += 1
        if addr is None or addr == self.address or addr == BROADCAST:
            return self._deliver(ANSWER_TIMEOUT)
        return b""

    def tick(self) -> tuple[bytes, float | None]:
        """For pty.py: fire the frame timer; seconds until it next needs looking at."""
        with self._lock:
            now = self.monotonic()
            out = self._expire(now)
            if not self._buf:
                return out, None
            return out, max(self._t_first + FRAME_TIMEOUT_S - now, 0.0) + 1e-3

    def receive(self, data: bytes) -> bytes:
        out = bytearray()
        with self._lock:
            now = self.monotonic()
            out += self._expire(now)
            for byte in data:
                if not self._buf:
                    if not 3 <= byte <= 4:
                        continue  # not a frame start [A]
                    self._t_first = now
                self._buf.append(byte)
                if len(self._buf) == self._buf[0]:
                    frame = bytes(self._buf)
                    self._buf.clear()
                    out += self._handle(frame)
        return bytes(out)

    def _handle(self, frame: bytes) -> bytes:
        addr, code, data = frame[1], frame[2], frame[3:]
        if addr != self.address and addr != BROADCAST:
            return b""
        self.frames_by_command[code] = self.frames_by_command.get(code, 0) + 1
        reply = self._execute(addr, code, data)
        return self._deliver(reply)

    def _execute(self, addr: int, code: int, data: bytes) -> bytes:
        """Apply the command, then build the mirrored reply (b'\\xfe' when refused)."""
        head = bytes((addr, code))
        if code in _QUERIES:
            if data:
                return ANSWER_UNKNOWN
            value = self._query(code)
            return bytes((4,)) + head + bytes((value & 0xFF,))
        if code not in _SETS or len(data) != _SETS[code]:
            return ANSWER_UNKNOWN
        v = data[0]
        if code in (0x02, 0x03, 0x04) and v > 1:
            return ANSWER_UNKNOWN
        if code == 0x02:
            self.input_50 = bool(v)
        elif code == 0x03:
            self.input_100k = bool(v)
        elif code == 0x04:
            self.enabled = bool(v) and not self.errors and not self.interlock
        elif code == 0x05:
            if v > 3:
                return ANSWER_UNKNOWN
            self.supply_pos_high = v in (1, 2)
            self.supply_neg_high = v in (1, 3)
        elif code == 0x10:
            if v > 0x0F:
                return ANSWER_UNKNOWN
            self.start_config = v
        elif code == 0x12:
            if not 1 <= v <= 99:
                return ANSWER_UNKNOWN
            self.address = v
        elif code == 0x16:
            self.hardware = v
        elif code == 0x53:
            if v > 1:
                return ANSWER_UNKNOWN
            self.interlock_mode = "latching" if v == 0 else "live"
            if v == 1:
                self.latched = False
        elif code == 0x54 and v == 0 and self.interlock_mode == "latching":
            self.latched = False
        self._settle()
        return bytes((3,)) + head

    def _query(self, code: int) -> int:
        if code == 0x01:
            return self.status
        if code == 0x06:
            return round(min(max(self.temperature_c, 0.0), 255.0))
        if code == 0x08:
            return int(self.power_loss_pct)
        if code == 0x09:
            return self.errors
        if code == 0x11:
            return self.start_config
        if code == 0x13:
            return self.address
        if code == 0x14:
            return TYPE_A1230
        if code == 0x15:
            return self.firmware
        if code == 0x17:
            return self.hardware
        if code == 0x55:
            return {"latching": 0, "live": 1, "off": 2}[self.interlock_mode]
        if code == 0x56:  # "on": the loop open, or (the other reading) closed
            return int(self.interlock == (self.interlock_on_means == "loop_open"))
        raise AssertionError(code)

    def _deliver(self, reply: bytes) -> bytes:
        if self.reply_faults.take_drop():
            return b""
        kind = self.reply_faults.take_corruption()
        if kind is not None:
            if kind == "truncate":
                reply = reply[:-1]
            elif len(reply) >= 3 and kind == "command":
                reply = reply[:2] + bytes((reply[2] ^ 0x40,)) + reply[3:]
            elif len(reply) >= 3:
                reply = reply[:1] + bytes(((reply[1] % 99) + 1,)) + reply[2:]
        if self._port is not None and (delay := self.reply_faults.take_delay()) is not None:
            call_later(delay, self._port.send, (reply,))
            return b""
        return reply
