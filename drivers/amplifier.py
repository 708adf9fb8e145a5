"""Power amplifier driver: constant-current amplifier, Hubert A1230-series style, framed binary.

Framing
-------
Every message, in both directions, is one frame::

    STX 0x02 | CMD u8 | LEN u8 | PAYLOAD (LEN bytes) | CRC16 (2 bytes, big-endian) | ETX 0x03

CRC16 is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, not reflected, no final xor; check value
0x29B1 for b"123456789") computed over CMD, LEN and PAYLOAD. Multi-byte payload fields are
little-endian (struct ``<``). A reply carries ``CMD | 0x80``. A request the amplifier refuses gets
a NAK frame, CMD 0x7F, payload ``[request CMD, reason]`` with reason 1 unknown command, 2 bad
length, 3 bad checksum, 4 value out of range, 5 not allowed while a fault is active. A request
with a bad checksum or framing is answered with NAK reason 3 when its CMD is readable, else
ignored (the host times out).

Commands
--------
====  ===============  ================  ==============================================
CMD   name             request payload   reply payload (CMD | 0x80)
====  ===============  ================  ==============================================
0x01  IDENTIFY         -                 ASCII identity string
0x10  ENABLE           -                 u8 state (1 = enabled)
0x11  STANDBY          -                 u8 state (0 = standby)
0x12  GET_STATE        -                 u8 state, f32 gain, u8 fault byte
0x20  SET_GAIN         f32 gain          f32 gain applied (range 0 .. 2, 1.0 nominal)
0x21  GET_GAIN         -                 f32 gain
0x30  READ_MONITORS    -                 f32 current monitor [A], f32 voltage monitor [V],
                                         u8 fault byte
0x40  READ_FAULT       -                 u8 fault byte
0x41  CLEAR_FAULT      -                 u8 fault byte after clearing (latched faults clear
                                         when their cause is gone; interlock stays while set)
0x50  SET_INTERLOCK    -                 u8 fault byte (interlock bit set, output to standby)
0x51  RESET_INTERLOCK  -                 u8 fault byte
0x60  START_STREAM     u16 rate [Hz]     u16 rate [Hz]; then STREAM frames follow
0x61  STOP_STREAM      -                 - (STREAM frames already sent may precede it)
0x70  STREAM (unsolicited)               u32 sample counter, i16 current [1 mA/LSB],
                                         i16 voltage [10 mV/LSB], u8 fault byte
====  ===============  ================  ==============================================

Fault byte: bit 0 short circuit, bit 1 over-current, bit 2 over-temperature, bit 3 interlock.
Any fault forces the output to standby; ENABLE is refused (NAK 5) while one is active.

Monitor stream (the rig's 1 kHz coil-current channel)
-----------------------------------------------------
START_STREAM makes the amplifier sample both monitors at ``rate`` (1 .. 10000 Hz) from the moment
it receives the command, and send one 15-byte STREAM frame per sample as soon as it is taken;
sample k (counter k, starting at 0) is taken at ``t_start + k / rate``. The driver dates the
stream by bounding ``t_start`` on the rig clock from both sides, as NTP bounds a clock offset:

* from above, by every frame: frame k cannot arrive before it was taken, so
  ``t_start <= t_rx - k / rate`` (t_rx: the rig time just after it was read). The minimum over
  many frames discards host scheduling delays, which only ever make frames look late; it still
  exceeds t_start by the link's smallest transfer latency (0.2–0.3 ms on a pty here).
* from below, by every request: START_STREAM's sample 0 is taken after the command was sent
  (``t_start >= t_send``), and since the amplifier sends its frames in order, the first frame
  after any reply read in the stream was taken after that request was sent:
  ``t_start > t_send - k / rate``. This bound falls short of t_start by the request's latency.

t_start is taken as the middle of the interval, the estimate with the smallest worst-case error
(on the virtual clock of --fast, the upper bound, which is exact there: see _t_start_estimate):
with similar latencies both ways it is off by their difference over two (measured on this
machine's pty, simulated rig in its own process: 0.002–0.055 ms; the upper bound alone, used
before, ran 0.17–0.30 ms late, which at 200 Hz put 55–85 kPa into the real-time p_ch residual).
`start_stream` reads the first `calibrate_s` (50 ms) of frames (kept for `read_stream`); after
that, every block and every request keeps tightening the bounds. When the estimate moves back,
it moves by at most half a sample period per block, so that stamps stay strictly increasing
(`t_start_corrections_s` sums these moves). Bounds that cross (the amplifier's and the rig's
clocks drifting apart) are counted in `t_start_bounds_crossed`, and the lower one is used.
Requests may be sent while the stream runs (all but START_STREAM/STOP_STREAM): the reply comes
between STREAM frames, and the frames read while waiting for it are kept for `read_stream`, so
switching the drive or going to standby neither stops nor gaps the coil-current channel.
A gap in the counter is a lost or corrupted frame:
the driver returns those samples as NaN with
``valid = False``, never interpolated. At 1 kHz the stream needs ~150 kbit/s: 230400 baud or more
on a real line. A fault byte other than 0 in a stream frame raises `InstrumentFault`.

After a timeout the driver drains the line until it has been quiet for one timeout (a late
reply must not answer the next request); after a framing or CRC error it drops its input buffer.

Errors raised: `InstrumentTimeout` (no complete frame within the transport timeout),
`ProtocolError` (no STX/ETX where expected, wrong reply CMD or length, NAK), `ChecksumError`
(bad CRC), `InstrumentFault` (fault byte non-zero, naming its bits).
"""
from __future__ import annotations

import math
import binascii
import struct
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from .blocks import Block
from .clock import RigClock
from .errors import ChecksumError, InstrumentFault, InstrumentTimeout, ProtocolError
from .transport import Transport, drain, open_serial

STX, ETX = 0x02, 0x03
REPLY_BIT = 0x80
NAK = 0x7F
NAK_REASONS = {1: "unknown command", 2: "bad length", 3: "bad checksum", 4: "value out of range",
               5: "not allowed while a fault is active"}
FAULT_BITS = {0: "short_circuit", 1: "over_current", 2: "over_temperature", 3: "interlock"}
CURRENT_LSB_A = 1e-3
VOLTAGE_LSB_V = 1e-2
STREAM_FMT = "<IhhB"
STREAM_FRAME_LEN = 3 + struct.calcsize(STREAM_FMT) + 3


@dataclass(frozen=True)
class Command:
    code: int
    request: str   # struct format of the request payload ("" = none)
    reply: str     # struct format of the reply payload ("s" = free ASCII, "" = none)


@dataclass(frozen=True)
class Commands:
    identify: Command = Command(0x01, "", "s")
    enable: Command = Command(0x10, "", "<B")
    standby: Command = Command(0x11, "", "<B")
    get_state: Command = Command(0x12, "", "<BfB")
    set_gain: Command = Command(0x20, "<f", "<f")
    get_gain: Command = Command(0x21, "", "<f")
    read_monitors: Command = Command(0x30, "", "<ffB")
    read_fault: Command = Command(0x40, "", "<B")
    clear_fault: Command = Command(0x41, "", "<B")
    set_interlock: Command = Command(0x50, "", "<B")
    reset_interlock: Command = Command(0x51, "", "<B")
    start_stream: Command = Command(0x60, "<H", "<H")
    stop_stream: Command = Command(0x61, "", "")
    stream: Command = Command(0x70, "", STREAM_FMT)


CMD = Commands()
CMD_NAMES = {getattr(CMD, f).code: f for f in Commands.__dataclass_fields__}


def crc16_ccitt(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, not reflected, no final xor): the standard
    library's binascii.crc_hqx with 0xFFFF as the start value, in C (a bit-by-bit Python loop
    cost ~9 us a frame, 1000 frames/s on both ends of the monitor stream)."""
    return binascii.crc_hqx(data, 0xFFFF)


def encode_frame(cmd: int, payload: bytes = b"") -> bytes:
    body = bytes((cmd, len(payload))) + payload
    return bytes((STX,)) + body + crc16_ccitt(body).to_bytes(2, "big") + bytes((ETX,))


def fault_names(fault_byte: int) -> tuple[str, ...]:
    return tuple(name for bit, name in FAULT_BITS.items() if fault_byte & (1 << bit))


@dataclass(frozen=True)
class MonitorReading:
    t_s: float
    current_a: float
    voltage_v: float


@dataclass(frozen=True)
class AmplifierState:
    t_s: float
    enabled: bool
    gain: float
    faults: tuple[str, ...]


@dataclass
class MonitorBlock:
    """Streamed monitor samples: sample counters, rig times, values (NaN where lost), validity."""
    counter: np.ndarray
    t_s: np.ndarray
    current_a: np.ndarray
    voltage_v: np.ndarray
    valid: np.ndarray

    @property
    def lost(self) -> int:
        return int((~self.valid).sum())

    def as_blocks(self, current_channel: str = "i", voltage_channel: str = "U") -> list[Block]:
        """The block as acquisition `Block`s (drivers/blocks.py), SI units."""
        return [Block(current_channel, self.t_s, self.current_a, self.valid, "A"),
                Block(voltage_channel, self.t_s, self.voltage_v, self.valid, "V")]


class Amplifier:
    """Constant-current power amplifier on a serial transport."""

    def __init__(self, transport: Transport, clock: RigClock, *, name: str = "amplifier") -> None:
        self.transport = transport
        self.clock = clock
        self.name = name
        self._stream_rate_hz: float | None = None
        self._stream_t0 = 0.0
        self._t_lower = -math.inf          # bounds on t_start (rig time of sample 0), see above
        self._t_upper = math.inf
        self._lower_from: float | None = None   # send time of a request answered in the stream
        self._next_k = 0
        self._rx = bytearray()
        self._rx_t = 0.0
        self._queue: deque[tuple[int, int, int, int, float]] = deque()
        self.corrupt_frames = 0
        self.t_start_corrections_s = 0.0
        self.t_start_bounds_crossed = 0

    @classmethod
    def open(cls, port: str, clock: RigClock, *, baudrate: int = 460800, timeout_s: float = 0.2,
             name: str = "amplifier") -> "Amplifier":
        return cls(open_serial(port, baudrate=baudrate, timeout_s=timeout_s), clock, name=name)

    # -- framing ----------------------------------------------------------------------------
    def _read_exact(self, n: int, what: str, got: bytes = b"") -> bytes:
        data = self.transport.read(n)
        if len(data) < n:
            drain(self.transport)       # a late reply must not answer the next request
            raise InstrumentTimeout(self.name, what, f"frame incomplete after timeout "
                                    f"({len(data)} of {n} bytes)", got + data)
        return data

    def _read_frame(self, what: str) -> tuple[int, bytes]:
        """Read one frame strictly (first byte must be STX); return (cmd, payload)."""
        head = self._read_exact(3, what)
        if head[0] != STX:
            self._resync()
            raise ProtocolError(self.name, what, "reply does not start with STX", head)
        length = head[2]
        rest = self._read_exact(length + 3, what, head)
        frame = head + rest
        if frame[-1] != ETX:
            self._resync()
            raise ProtocolError(self.name, what, "frame does not end with ETX", frame)
        body = frame[1:3 + length]
        if crc16_ccitt(body) != int.from_bytes(frame[3 + length:5 + length], "big"):
            self._resync()
            raise ChecksumError(self.name, what, "CRC-16 mismatch", frame)
        return head[1], bytes(body[2:])

    def _read_some(self) -> bytes:
        """What has arrived (at least one byte, or b"" after the timeout)."""
        return self.transport.read(max(int(getattr(self.transport, "in_waiting", 0) or 0), 1))

    def _resync(self) -> None:
        try:
            self.transport.reset_input_buffer()
        except Exception:  # noqa: BLE001 - a fake transport may not have one
            pass

    def _transact(self, command: Command, *args: float | int) -> tuple:
        name = CMD_NAMES[command.code]
        if self._stream_rate_hz is not None and command in (CMD.start_stream, CMD.stop_stream):
            raise RuntimeError(f"{self.name}: {name}: the monitor stream is already running")
        payload = struct.pack(command.request, *args) if command.request else b""
        t_send = self.clock.now() if self._stream_rate_hz is not None else 0.0
        self.transport.write(encode_frame(command.code, payload))
        if self._stream_rate_hz is not None:
            cmd, reply = self._read_reply_in_stream(name)
            self._lower_from = t_send       # the next stream frame bounds t_start from below
        else:
            cmd, reply = self._read_frame(name)
        if cmd == NAK:
            reason = reply[1] if len(reply) >= 2 else -1
            if reason == 5:
                faults = self.read_faults()
                raise InstrumentFault(self.name, name, f"refused: fault active: {', '.join(faults)}",
                                      faults)
            raise ProtocolError(self.name, name, f"NAK: {NAK_REASONS.get(reason, reason)}", reply)
        if cmd != command.code | REPLY_BIT:
            raise ProtocolError(self.name, name, f"reply CMD 0x{cmd:02X}, expected "
                                f"0x{command.code | REPLY_BIT:02X}", reply)
        if command.reply == "s":
            try:
                return (reply.decode("ascii"),)
            except UnicodeDecodeError:
                raise ProtocolError(self.name, name, "identity is not ASCII", reply) from None
        if len(reply) != struct.calcsize(command.reply):
            raise ProtocolError(self.name, name, f"payload of {len(reply)} bytes, expected "
                                f"{struct.calcsize(command.reply)}", reply)
        return struct.unpack(command.reply, reply) if command.reply else ()

    def _raise_if_fault(self, fault_byte: int, what: str) -> None:
        if fault_byte:
            faults = fault_names(fault_byte)
            raise InstrumentFault(self.name, what, f"fault byte 0x{fault_byte:02X}: "
                                  f"{', '.join(faults)}", faults)

    # -- instrument API ---------------------------------------------------------------------
    def identify(self) -> str:
        return self._transact(CMD.identify)[0]

    def enable(self) -> None:
        (state,) = self._transact(CMD.enable)
        if state != 1:
            raise ProtocolError(self.name, "enable", "amplifier did not report enabled", bytes([state]))

    def standby(self) -> None:
        (state,) = self._transact(CMD.standby)
        if state != 0:
            raise ProtocolError(self.name, "standby", "amplifier did not report standby", bytes([state]))

    def set_gain(self, gain: float) -> float:
        (applied,) = self._transact(CMD.set_gain, gain)
        return applied

    def get_gain(self) -> float:
        return self._transact(CMD.get_gain)[0]

    def read_state(self) -> AmplifierState:
        t0 = self.clock.now()
        state, gain, fault = self._transact(CMD.get_state)
        t = 0.5 * (t0 + self.clock.now())
        return AmplifierState(t_s=t, enabled=state == 1, gain=gain, faults=fault_names(fault))

    def read_monitors(self) -> MonitorReading:
        """One current/voltage monitor reading, stamped at the midpoint of the exchange."""
        t0 = self.clock.now()
        current, voltage, fault = self._transact(CMD.read_monitors)
        t = 0.5 * (t0 + self.clock.now())
        self._raise_if_fault(fault, "read_monitors")
        return MonitorReading(t_s=t, current_a=current, voltage_v=voltage)

    def read_faults(self) -> tuple[str, ...]:
        return fault_names(self._transact(CMD.read_fault)[0])

    def check_faults(self) -> None:
        self._raise_if_fault(self._transact(CMD.read_fault)[0], "read_fault")

    def clear_faults(self) -> tuple[str, ...]:
        return fault_names(self._transact(CMD.clear_fault)[0])

    def set_interlock(self) -> tuple[str, ...]:
        return fault_names(self._transact(CMD.set_interlock)[0])

    def reset_interlock(self) -> tuple[str, ...]:
        return fault_names(self._transact(CMD.reset_interlock)[0])

    # -- monitor stream ---------------------------------------------------------------------
    def start_stream(self, rate_hz: int, *, calibrate_s: float = 0.05, requests: int = 0) -> float:
        """Start the monitor stream; return t_start, the rig time of sample 0.

        t_start lies between sending START_STREAM (t_send) and every frame's arrival minus its
        sample offset (frame k cannot arrive before it was sampled at t_start + k/rate). The
        driver reads the first `calibrate_s` of frames (kept for `read_stream`) and takes the
        middle of [t_send, min(t_ack, min_k(t_rx_k - k/rate))] (see the module docstring).
        requests: READ_FAULT requests spread over the calibration (each also checks for a
        fault), so that one slow START_STREAM exchange does not leave the lower bound loose."""
        t_send = self.clock.now()
        (rate,) = self._transact(CMD.start_stream, int(rate_hz))
        t_ack = self.clock.now()
        if rate != int(rate_hz):
            raise ProtocolError(self.name, "start_stream", f"amplifier runs at {rate} Hz, "
                                f"asked {rate_hz}")
        self._stream_rate_hz = float(rate)
        self._next_k = 0
        self._queue.clear()
        self._t_lower, self._t_upper = t_send, t_ack      # sample 0 is taken in between
        self._lower_from = None
        n_cal = max(1, int(round(calibrate_s * rate)))
        asked = 0
        while not self._queue or self._queue[-1][0] < n_cal - 1:
            self._queue.append(self._read_stream_frame())
            if asked < requests and self._queue[-1][0] >= (asked + 1) * n_cal / (requests + 1):
                self.check_faults()         # its frames join the queue, its reply a bound
                asked += 1
        self._t_upper = min(self._t_upper, *(f[4] - f[0] / rate for f in self._queue))
        self._stream_t0 = self._t_start_estimate()
        return self._stream_t0

    def _t_start_estimate(self) -> float:
        """The middle of [lower, upper], the interval t_start must lie in: the estimate with the
        smallest worst-case error. Bounds that cross (the amplifier's and the rig's clocks
        drifting apart; a fake clock) keep the lower one, t_start never before the earliest
        moment proven: such estimates are counted in `t_start_bounds_crossed`. On a virtual
        clock (--fast) the upper bound: that clock moves in whole SYNC steps and waits for the
        instruments, so frames are read within the step they were taken (the arrival bound is
        exact), while a request can straddle a step (the lower bound is then a step short)."""
        if self._t_lower > self._t_upper:
            self.t_start_bounds_crossed += 1
            return self._t_lower
        if getattr(self.clock, "virtual", False):
            return self._t_upper
        return 0.5 * (self._t_lower + self._t_upper)

    def _stream_frame_seen(self, k: int) -> None:
        """Frame k is the first after a request's reply: it was taken after the request was
        sent, so t_start + k / rate > t_send."""
        if self._lower_from is not None:
            self._t_lower = max(self._t_lower, self._lower_from - k / self._stream_rate_hz)
            self._lower_from = None

    @property
    def t_start_bounds_s(self) -> tuple[float, float]:
        """(lower, upper): the rig-time interval the stream's t_start is known to lie in."""
        return self._t_lower, self._t_upper

    @property
    def stamp_error_bound_s(self) -> float:
        """How far the stream's stamps can be off at most: the distance from the t_start in use
        to the farther bound (half the interval in real time)."""
        t0, (lo, up) = self._stream_t0, self.t_start_bounds_s
        return max(t0 - lo, up - t0, 0.0)

    def read_stream(self, n: int, silence_s: float | None = None) -> MonitorBlock:
        """The next n sample slots of the stream (lost or corrupted frames as invalid NaN).
        silence_s: how long the stream may stay silent before InstrumentTimeout (default: the
        port's timeout); the rig passes its limit for a lost sensor."""
        if self._stream_rate_hz is None:
            raise RuntimeError(f"{self.name}: read_stream: the stream is not running")
        rate = self._stream_rate_hz
        first = self._next_k
        current = np.full(n, np.nan)
        voltage = np.full(n, np.nan)
        valid = np.zeros(n, dtype=bool)
        upper = math.inf
        while self._next_k < first + n:
            frame = self._next_stream_frame(silence_s)
            k, i_raw, u_raw, fault, t_rx = frame
            if k < self._next_k:
                raise ProtocolError(self.name, "stream", f"sample counter went back from "
                                    f"{self._next_k} to {k}")
            self._raise_if_fault(fault, "stream")
            upper = min(upper, t_rx - k / rate)
            if k >= first + n:          # a gap spans the end of this block: keep the frame
                self._queue.appendleft(frame)
                self._next_k = first + n
                break
            j = k - first
            current[j] = i_raw * CURRENT_LSB_A
            voltage[j] = u_raw * VOLTAGE_LSB_V
            valid[j] = True
            self._next_k = k + 1
        self._t_upper = min(self._t_upper, upper)
        t0 = self._t_start_estimate()
        if t0 < self._stream_t0:
            # a frame arrived earlier than the bounds allowed: move t_start back, by at most
            # half a sample period per block so that stamps stay strictly increasing
            step = min(self._stream_t0 - t0, 0.5 / rate)
            self._stream_t0 -= step
            self.t_start_corrections_s += step
        else:
            self._stream_t0 = t0        # a request's reply raised the lower bound
        counter = np.arange(first, first + n, dtype=np.int64)
        t = self._stream_t0 + counter / rate
        return MonitorBlock(counter=counter, t_s=t, current_a=current, voltage_v=voltage, valid=valid)

    def _next_stream_frame(self, silence_s: float | None = None) -> tuple[int, int, int, int, float]:
        """(counter, current raw, voltage raw, fault byte, rig time just after it was read)."""
        if self._queue:
            return self._queue.popleft()
        return self._read_stream_frame(silence_s)

    def _read_stream_frame(self, silence_s: float | None = None) -> tuple[int, int, int, int, float]:
        deadline = None if silence_s is None else time.monotonic() + silence_s
        while True:
            frame = self._parse_stream_buffer()
            if frame is not None:
                self._stream_frame_seen(frame[0])
                return (*frame, self._rx_t)
            chunk = self._read_some()
            self._rx_t = self.clock.now()
            if not chunk:
                if deadline is not None and time.monotonic() < deadline:
                    continue
                waited = "the timeout" if silence_s is None else f"{silence_s:g} s"
                raise InstrumentTimeout(self.name, "stream", f"no stream frame within {waited}")
            self._rx += chunk

    def _read_reply_in_stream(self, what: str) -> tuple[int, bytes]:
        """The reply to a request sent while the stream runs: STREAM frames read meanwhile are
        kept for read_stream (nothing is lost, no restart needed), the reply is returned."""
        deadline = time.monotonic() + float(getattr(self.transport, "timeout", None) or 0.2)
        while True:
            frame = self._parse_frame_buffer()
            if frame is not None:
                cmd, body = frame
                if cmd == CMD.stream.code and len(body) == struct.calcsize(STREAM_FMT):
                    frame = struct.unpack(STREAM_FMT, body)
                    self._stream_frame_seen(frame[0])
                    self._queue.append((*frame, self._rx_t))
                    continue
                return cmd, body
            if time.monotonic() > deadline:
                raise InstrumentTimeout(self.name, what, "no reply within the timeout "
                                        "(while streaming)")
            chunk = self._read_some()
            self._rx_t = self.clock.now()
            self._rx += chunk

    def _parse_stream_buffer(self) -> tuple[int, int, int, int] | None:
        """Take one good STREAM frame off the receive buffer (see _parse_frame_buffer)."""
        frame = self._parse_frame_buffer()
        if frame is None:
            return None
        cmd, body = frame
        if cmd == CMD.stream.code and len(body) == struct.calcsize(STREAM_FMT):
            return struct.unpack(STREAM_FMT, body)
        if cmd == CMD.stop_stream.code | REPLY_BIT:
            raise ProtocolError(self.name, "stream", "stream stopped by the amplifier",
                                encode_frame(cmd, body))
        raise ProtocolError(self.name, "stream", f"unexpected frame CMD 0x{cmd:02X}",
                            encode_frame(cmd, body))

    def _parse_frame_buffer(self) -> tuple[int, bytes] | None:
        """Take one good frame (cmd, payload) off the receive buffer, resynchronising on STX past
        garbage or corrupted frames (counted in `corrupt_frames`; in the stream they become
        counter gaps)."""
        buf = self._rx
        while True:
            start = buf.find(bytes((STX,)))
            if start < 0:
                if buf:
                    self.corrupt_frames += 1
                buf.clear()
                return None
            if start:
                self.corrupt_frames += 1
                del buf[:start]
            if len(buf) < 3:
                return None
            length = buf[2]
            if len(buf) < length + 6:
                return None
            frame = bytes(buf[:length + 6])
            body = frame[1:3 + length]
            ok = (frame[-1] == ETX and crc16_ccitt(body) == int.from_bytes(frame[3 + length:5 + length], "big"))
            if not ok:
                self.corrupt_frames += 1
                del buf[:1]
                continue
            del buf[:length + 6]
            return frame[1], bytes(body[2:])

    def stop_stream(self) -> None:
        """Stop the stream and discard the frames still in flight up to the acknowledgement."""
        if self._stream_rate_hz is None:
            return
        self.transport.write(encode_frame(CMD.stop_stream.code))
        self._stream_rate_hz = None
        self._queue.clear()
        budget = 1 << 16        # bytes of in-flight stream we are prepared to discard
        buf = self._rx
        while budget > 0:
            ack = bytes((STX, CMD.stop_stream.code | REPLY_BIT, 0))
            idx = buf.find(ack)
            if idx >= 0 and len(buf) >= idx + 6:
                frame = bytes(buf[idx:idx + 6])
                if frame == encode_frame(CMD.stop_stream.code | REPLY_BIT):
                    del buf[:]
                    return
                del buf[:idx + 1]
                continue
            chunk = self._read_some()
            if not chunk:
                break
            buf += chunk
            budget -= len(chunk)
        buf.clear()
        raise InstrumentTimeout(self.name, "stop_stream", "no acknowledgement of STOP_STREAM")

    def safe_off(self) -> None:
        """Stop streaming and put the output in standby; raise only if standby is not confirmed."""
        try:
            self.stop_stream()
        except Exception:  # noqa: BLE001 - the stream is abandoned either way
            self._stream_rate_hz = None
            self._resync()
        try:
            self.standby()
        except Exception:  # noqa: BLE001 - one retry after clearing the input
            self._resync()
            self.standby()
