"""Power amplifier driver: HUBERT A1230-01 / A1230-02 on its USB virtual COM port.

What the manual says (INSTRUMENTS.md §2, [HUB1], [HUB2], [HUB2b]; [C] confirmed, [I] inferred,
[A] assumed — verify on the bench):

* USB virtual COM port, 9600 baud, 8 data bits, no parity, 1 stop bit [C].
* Binary frames ``[length][address][command][data...]``; ``length`` counts the whole frame, so a
  frame without data is 3 bytes long and one with a byte of data is 4 [C].
* The amplifier acts only on frames carrying its own address (1..99, default 1, set with 0x12);
  address 100 is answered by every amplifier [C].
* A frame not complete 500 ms after its first byte is dropped and answered 0xFD; an unknown
  command is answered 0xFE [C]. Whether 0xFD/0xFE come as one bare byte or as the command byte of
  a 3-byte frame ``03 <addr> FD`` is not documented [A]: this driver accepts both forms (the
  simulator in drivers/amplifier/sim.py sends the bare byte).
* The reply is sent after the command has been executed and mirrors the request: length, address,
  command, plus the data of a query [C]. Example: 50 Ω input on at address 1, ``04 01 02 01`` →
  ``03 01 02``; heat-sink temperature query ``03 01 06`` [C] (reply ``04 01 06 <°C>``, one byte in
  °C, is [A]).
* Output current and voltage are NOT available over USB: they are analog monitor outputs,
  sampled on this rig by the CiA 401 module (drivers/canopen/sensors.py). The gain is a front-panel
  / rig-file fact, not a remote setting: there is no gain command.

The command table is `COMMANDS` (code, request data bytes, reply data bytes, meaning). 0x16 (set
hardware revision) is deliberately absent: a driver must never send it [I]. 0x07 is absent too
(its body text was not found).

Choices of this driver [A]:

* A reply to a request for address 100 is accepted with address 100 (mirrored) or any 1..99.
* A reply frame with a foreign address (1..99, not ours) is skipped, not taken for ours: it is a
  late answer of another amplifier on the same port. Only our own address's reply completes a
  request; if none comes, `InstrumentTimeout`.
* Every command of the table is idempotent (set a relay to a value, query), so a request answered
  0xFD (the amplifier saw it split over >500 ms) or whose reply arrived truncated is sent once more;
  a second failure raises. Silence (no byte at all) raises `InstrumentTimeout` at once.
* Before each request the input buffer is discarded (nothing is unsolicited in this protocol, so
  whatever is waiting is a late reply); after a timeout or a malformed reply the line is drained
  until quiet for one read timeout (drivers/core/transport.py `drain`).
* The read timeout should exceed the amplifier's 500 ms frame timer so that a 0xFD arrives within
  it (default 0.6 s); with a shorter one a 0xFD found while draining still triggers the retry.
* Set commands are checked by reading the status byte (0x01) back, never by trusting the mirror.
* What the interlock signal query (0x56) answering 1 (the manual's "on") means is not in the
  manual: this driver reads it as "the interlock loop is open, the output blocked" [A]
  (`INTERLOCK_ON_MEANS`, default "loop_open"); the rig file's `amplifier.interlock_on_means:
  loop_closed` reads it the other way (1 = the loop closed, output allowed). Any answer but 0 or 1
  is a ProtocolError (never taken for a closed loop).
* The latching interlock's reset (0x54 0) is sent only by `reset_interlock()`, which nothing in
  the drivers calls: after a trip it is the operator's action (rig/run/interlock.py asks).

Errors: `InstrumentTimeout` (no or incomplete reply), `ProtocolError` (malformed or mismatched
reply; subclasses `UnknownCommand` for 0xFE and `FrameDropped` for 0xFD), `InstrumentFault`
(fault bits set, interlock open, a relay that did not follow; `.faults` names the bits).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

from drivers.core.clock import RigClock
from drivers.core.errors import InstrumentFault, InstrumentTimeout, ProtocolError
from drivers.core.instrument import Row
from drivers.core.transport import Transport, drain, open_serial
from drivers.amplifier.protocol import (
    AMPLIFIER_TYPE,
    BAUDRATE,
    BROADCAST_ADDRESS,
    COMMANDS,
    Command,
    DEFAULT_ADDRESS,
    DEFAULT_TIMEOUT_S,
    INTERLOCK_MODES,
    INTERLOCK_ON_MEANS,
    InterlockOnMeans,
    MAX_FOREIGN_FRAMES,
    REPLY_FRAME_TIMEOUT,
    REPLY_UNKNOWN,
    _revision,
    encode_request,
    error_names,
    status_fault_names,
)


ST_READY, ST_OVERLOAD, ST_OVERTEMP, ST_OUTPUT, ST_IN50, ST_IN100K = (1 << b for b in range(6))


class UnknownCommand(ProtocolError):
    """The amplifier answered 0xFE: it did not know the command (or, [A], refused its data)."""


class FrameDropped(ProtocolError):
    """The amplifier answered 0xFD: the request did not arrive complete within 500 ms."""


class _Retry(Exception):
    """A failure worth one more try (0xFD, truncated reply); carries the error to raise."""

    def __init__(self, error: Exception) -> None:
        super().__init__(str(error))
        self.error = error


@dataclass(frozen=True)
class AmplifierState:
    """What the amplifier reports over USB (0x01, 0x09, 0x06, 0x56) at rig time t_s."""

    t_s: float
    enabled: bool  # output relay closed (status b3)
    input: Literal["100k", "50"] | None  # the input relay closed (None: neither; both → "50")
    faults: tuple[str, ...]  # 0x09 error bits + status b1/b2 names
    status: int  # the raw 0x01 byte
    temperature_c: int  # heat-sink temperature [°C]
    interlock: bool  # the interlock loop open (output blocked), as interlock_on_means reads 0x56


class Amplifier:
    """A HUBERT A1230 at `address` on a pyserial-like transport (9600 8N1)."""

    def __init__(
        self,
        transport: Transport,
        clock: RigClock,
        *,
        name: str = "amplifier",
        address: int = DEFAULT_ADDRESS,
        interlock_on_means: InterlockOnMeans = INTERLOCK_ON_MEANS,
    ) -> None:
        if interlock_on_means not in ("loop_open", "loop_closed"):
            raise ValueError(
                f"interlock_on_means {interlock_on_means!r}: 'loop_open' or 'loop_closed'"
            )
        if not (1 <= address <= 99 or address == BROADCAST_ADDRESS):
            raise ValueError(
                f"amplifier address {address} outside 1..99 (or 100 = every amplifier)"
            )
        self.transport = transport
        self.clock = clock
        self.name = name
        self.address = address
        self.interlock_on_means = interlock_on_means
        self.retries = 0  # requests sent a second time (0xFD, truncated reply)
        self.skipped_frames = 0  # foreign-address frames ignored

    @classmethod
    def open(
        cls,
        port: str,
        clock: RigClock,
        *,
        baudrate: int = BAUDRATE,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        address: int = DEFAULT_ADDRESS,
        name: str = "amplifier",
        interlock_on_means: InterlockOnMeans = INTERLOCK_ON_MEANS,
    ) -> Amplifier:
        """Open the amplifier's virtual COM port (a device path, pty path or pyserial URL)."""
        return cls(
            open_serial(port, baudrate=baudrate, timeout_s=timeout_s),
            clock,
            name=name,
            address=address,
            interlock_on_means=interlock_on_means,
        )

    # ------------------------------------------------------------------ framing
    def request(self, name: str, value: int | None = None) -> bytes:
        """Send command `name` of COMMANDS (with one data byte `value` if it takes one) and
        return the reply's data bytes. Retries once on 0xFD or a truncated reply."""
        command = COMMANDS[name]
        data = b"" if value is None else bytes((value,))
        frame = encode_request(self.address, command, data)
        what = f"{name} (0x{command.code:02X})"
        for attempt in (0, 1):
            self.transport.reset_input_buffer()
            self.transport.write(frame)
            try:
                return self._read_reply(command, what)
            except _Retry as r:
                if attempt:
                    raise r.error from None
                self.retries += 1
        raise AssertionError("unreachable")

    def _accepts(self, address: int) -> bool:
        if self.address == BROADCAST_ADDRESS:
            return address == BROADCAST_ADDRESS or 1 <= address <= 99
        return address == self.address

    def _read(self, n: int) -> bytes:
        got = bytearray()
        while len(got) < n:
            chunk = self.transport.read(n - len(got))
            if not chunk:
                break
            got += chunk
        return bytes(got)

    def _read_reply(self, command: Command, what: str) -> bytes:
        for _ in range(MAX_FOREIGN_FRAMES + 1):
            first = self._read(1)
            if not first:
                late = drain(self.transport)
                if late[:1] == bytes((REPLY_FRAME_TIMEOUT,)) or (
                    len(late) >= 3 and late[0] == 3 and late[2] == REPLY_FRAME_TIMEOUT
                ):
                    raise _Retry(
                        FrameDropped(
                            self.name,
                            what,
                            "the amplifier dropped the split request (0xFD, found while draining)",
                            late,
                        )
                    )
                raise InstrumentTimeout(
                    self.name, what, "no reply within the timeout", late or None
                )
            length = first[0]
            if length == REPLY_FRAME_TIMEOUT:
                raise _Retry(
                    FrameDropped(
                        self.name, what, "request not complete within 500 ms (0xFD)", first
                    )
                )
            if length == REPLY_UNKNOWN:
                raise UnknownCommand(
                    self.name, what, "the amplifier does not know the command (0xFE)", first
                )
            if not 3 <= length <= 4:
                late = drain(self.transport)
                raise ProtocolError(
                    self.name, what, f"bad length byte 0x{length:02X}", first + late
                )
            rest = self._read(length - 1)
            frame = first + rest
            if len(rest) < length - 1:
                late = drain(self.transport)
                raise _Retry(
                    InstrumentTimeout(
                        self.name, what, "reply frame incomplete after the timeout", frame + late
                    )
                )
            address, code, data = frame[1], frame[2], frame[3:]
            if not self._accepts(address):
                self.skipped_frames += 1  # another amplifier's (late) answer
                continue
            if length == 3 and code == REPLY_FRAME_TIMEOUT:
                raise _Retry(
                    FrameDropped(
                        self.name, what, "request not complete within 500 ms (0xFD)", frame
                    )
                )
            if length == 3 and code == REPLY_UNKNOWN:
                raise UnknownCommand(
                    self.name, what, "the amplifier does not know the command (0xFE)", frame
                )
            if code != command.code:
                drain(self.transport)
                raise ProtocolError(self.name, what, f"reply mirrors command 0x{code:02X}", frame)
            if length != command.reply_length:
                drain(self.transport)
                raise ProtocolError(
                    self.name,
                    what,
                    f"reply length {length}, expected {command.reply_length}",
                    frame,
                )
            return data
        raise InstrumentTimeout(
            self.name, what, f"only replies for other addresses ({MAX_FOREIGN_FRAMES + 1} frames)"
        )

    def _query(self, name: str) -> int:
        return self.request(name)[0]

    # ------------------------------------------------------------------ queries
    def status(self) -> int:
        """The status byte (0x01): see STATUS_BITS."""
        return self._query("status")

    def errors(self) -> int:
        """The error byte (0x09): see ERROR_BITS."""
        return self._query("errors")

    def temperature_c(self) -> int:
        """Heat-sink temperature (0x06) in °C [A: one unsigned byte]."""
        return self._query("temperature")

    def power_loss_pct(self) -> int:
        """Average power loss (0x08) in % of the shutdown threshold."""
        return self._query("power_loss")

    def interlock_open(self) -> bool:
        """The interlock loop open (the output blocked), from the interlock signal (0x56) read
        as `interlock_on_means` says [A]; an answer but 0 or 1 is a ProtocolError."""
        on = self._query("interlock_signal")
        if on not in (0, 1):
            raise ProtocolError(
                self.name, "interlock_signal (0x56)", f"answer {on}, the manual has 0 off / 1 on"
            )
        return bool(on) == (self.interlock_on_means == "loop_open")

    def interlock_mode(self) -> str:
        """0x55: "latching", "live" or "off"."""
        code = self._query("interlock_mode")
        try:
            return INTERLOCK_MODES[code]
        except KeyError:
            raise ProtocolError(
                self.name, "interlock_mode (0x55)", f"unknown mode {code}"
            ) from None

    def set_interlock_mode(self, mode: Literal["latching", "live"]) -> None:
        """0x53: 0 latching, 1 live (off is not settable over USB)."""
        self.request("set_interlock_mode", {"latching": 0, "live": 1}[mode])

    def reset_interlock(self) -> None:
        """0x54 0: reset a latched interlock trip (latching mode). An operator's action only:
        no driver or rig code calls it on its own (rig/run/interlock.py asks first)."""
        self.request("interlock_reset", 0)

    def start_configuration(self) -> int:
        """0x11: the power-on relay configuration (default 0x0C)."""
        return self._query("start_config")

    def identify(self) -> str:
        """Type (0x14, must be 0x10), firmware (0x15) and hardware (0x17) revisions."""
        kind = self._query("type")
        if kind != AMPLIFIER_TYPE:
            raise ProtocolError(
                self.name,
                "type (0x14)",
                f"amplifier type 0x{kind:02X}, an A1230 answers 0x{AMPLIFIER_TYPE:02X}",
            )
        fw = self._query("firmware")
        hw = self._query("hardware")
        return (
            f"HUBERT A1230 (type 0x{kind:02X}) firmware {_revision(fw)} (0x{fw:02X}) "
            f"hardware {_revision(hw)} (0x{hw:02X}) address {self.address}"
        )

    def faults(self) -> tuple[str, ...]:
        """Named faults: the 0x09 error bits, status b1/b2, and "interlock_open"."""
        names = list(error_names(self.errors()))
        names += [n for n in status_fault_names(self.status()) if n not in names]
        if self.interlock_open():
            names.append("interlock_open")
        return tuple(names)

    def check_faults(self) -> None:
        """Raise InstrumentFault naming every fault (0x09 ≠ 0, status overload/overtemp,
        interlock open)."""
        found = self.faults()
        if found:
            raise InstrumentFault(
                self.name, "check_faults", "amplifier fault: " + ", ".join(found), faults=found
            )

    def read_state(self) -> AmplifierState:
        """Status, errors, heat-sink temperature and interlock, without raising on a fault."""
        st = self.status()
        err = self.errors()
        temp = self.temperature_c()
        interlock = self.interlock_open()
        names = list(error_names(err)) + [n for n in status_fault_names(st)]
        inp: Literal["100k", "50"] | None = (
            "50" if st & ST_IN50 else "100k" if st & ST_IN100K else None
        )
        return AmplifierState(
            t_s=self.clock.now(),
            enabled=bool(st & ST_OUTPUT),
            input=inp,
            faults=tuple(names),
            status=st,
            temperature_c=temp,
            interlock=interlock,
        )

    def describe(self) -> list[Row]:
        """The state read over USB (`read_state`), as rows."""
        s = self.read_state()
        return [
            Row("enabled", s.enabled),
            Row("input", s.input or "none"),
            Row("faults", ", ".join(s.faults) or "none"),
            Row("temperature_c", s.temperature_c, "°C"),
            Row("interlock", s.interlock),
            Row("status", f"0x{s.status:02X}"),
        ]

    # ------------------------------------------------------------------ settings
    def enable(self) -> None:
        """Output relay on (0x04 1), refused while 0x09 ≠ 0 or the interlock is open; the status
        is read back and b3 must be set."""
        err = self.errors()
        if err:
            names = error_names(err)
            raise InstrumentFault(
                self.name, "enable", "output refused: error bits " + ", ".join(names), faults=names
            )
        if self.interlock_open():
            raise InstrumentFault(
                self.name, "enable", "output refused: interlock open", faults=("interlock_open",)
            )
        self.request("output", 1)
        st = self.status()
        if not st & ST_OUTPUT:
            names = status_fault_names(st) or ("output_relay_open",)
            raise InstrumentFault(
                self.name, "enable", f"output relay did not close (status 0x{st:02X})", faults=names
            )

    def standby(self) -> None:
        """Output relay off (0x04 0), read back."""
        self.request("output", 0)
        st = self.status()
        if st & ST_OUTPUT:
            raise InstrumentFault(
                self.name,
                "standby",
                f"output relay still closed (status 0x{st:02X})",
                faults=("output_relay_stuck",),
            )

    def select_input(self, which: Literal["100k", "50"]) -> None:
        """Close the matching input relay (0x03 100 kΩ / 0x02 50 Ω) after opening the other,
        then read the status back: exactly that relay must be closed."""
        if which == "100k":
            off, on, want, other = "input_50", "input_100k", ST_IN100K, ST_IN50
        elif which == "50":
            off, on, want, other = "input_100k", "input_50", ST_IN50, ST_IN100K
        else:
            raise ValueError(f"input {which!r}: '100k' or '50'")
        self.request(off, 0)  # break before make
        self.request(on, 1)
        st = self.status()
        if not st & want or st & other:
            raise InstrumentFault(
                self.name,
                "select_input",
                f"input relays did not follow (status 0x{st:02X}, wanted {which})",
                faults=("input_relay",),
            )

    def safe_off(self) -> None:
        """Output relay off; never raises (one retry after a failure)."""
        for _ in range(2):
            try:
                self.request("output", 0)
                return
            except Exception:  # noqa: BLE001 - best effort by contract
                try:
                    time.sleep(0.01)
                    self.transport.reset_input_buffer()
                except Exception:  # noqa: BLE001, S110 - nothing more to do
                    pass

    def drain(self) -> bytes:
        """Discard what is waiting on the line (a late or corrupted reply); what was discarded."""
        return drain(self.transport)

    def close(self) -> None:
        self.transport.close()
