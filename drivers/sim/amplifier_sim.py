"""Simulated constant-current power amplifier, the far end of drivers/amplifier.py.

Speaks the framed binary protocol documented in `drivers.amplifier` (CRC-16/CCITT-FALSE, NAKs,
fault byte, the monitor stream). It drives the plant with `plant.set_amplifier(enabled, gain)`
and reads the plant's "i" (coil current) and "U" (amplifier input voltage) for its monitors.

Sensor model (seeded): Gaussian noise `current_noise_a` / `voltage_noise_v` on the monitors, then
the protocol's quantisation (stream: 1 mA and 10 mV per LSB; READ_MONITORS: `adc_lsb_a` /
`adc_lsb_v`). The monitors are taken as flat in frequency well past 1 kHz (the plant's amplifier
dynamics already shape "i"). |i| above `over_current_a` latches the over-current fault.

Stream timing: sample k is taken at rig time t0 + k/rate, t0 being the rig time at which the
START_STREAM frame arrived; frame k is sent once the rig clock has reached that time.

Fault injection (for tests): `inject_fault(name)` (e.g. "over_temperature"), `drop_replies(n)`,
`delay_next_reply(s)`,
`corrupt_next_reply("checksum" | "garbage" | "etx")`, `drop_stream_frames(counters)`,
`corrupt_stream_frames(counters)`, `garbage_in_stream(before_counter, data)`.
"""
from __future__ import annotations

import struct
import threading
from typing import Any

import numpy as np

from drivers.amplifier import (CMD, CURRENT_LSB_A, NAK, REPLY_BIT, STREAM_FMT, STX, ETX,
                               VOLTAGE_LSB_V, FAULT_BITS, crc16_ccitt, encode_frame)
from drivers.sim.pty import call_later

_BY_CODE = {getattr(CMD, f).code: getattr(CMD, f) for f in CMD.__dataclass_fields__}
_BIT_OF = {name: bit for bit, name in FAULT_BITS.items()}
GAIN_RANGE = (0.0, 2.0)
RATE_RANGE_HZ = (1, 10000)
MAX_FRAMES_PER_TICK = 200



BURST_S = 0.004


class SimAmplifier:
    identity = "HUBERT A1230-SIM s/n 0001 fw 1.0"

    def __init__(self, plant: Any, clock: Any, *, seed: int = 0, current_noise_a: float = 2e-3,
                 voltage_noise_v: float = 1e-2, adc_lsb_a: float = 1e-4, adc_lsb_v: float = 1e-3,
                 over_current_a: float = 20.0) -> None:
        self.plant = plant
        self.clock = clock
        self.rng = np.random.default_rng(seed)
        self.current_noise_a = current_noise_a
        self.voltage_noise_v = voltage_noise_v
        self.adc_lsb_a = adc_lsb_a
        self.adc_lsb_v = adc_lsb_v
        self.over_current_a = over_current_a
        self.enabled = False
        self.gain = 1.0
        self.faults = 0
        self.interlock = False
        self._buf = bytearray()
        self._lock = threading.Lock()
        self._stream_rate: int | None = None
        self._stream_t0 = 0.0
        self._stream_k = 0
        self._drop = 0
        self._corrupt: list[str] = []
        self._delay: list[float] = []
        self._port = None
        self._drop_k: set[int] = set()
        self._corrupt_k: set[int] = set()
        self._garbage_k: dict[int, bytes] = {}
        self._push_plant()

    # -- fault injection --------------------------------------------------------------------
    def inject_fault(self, name: str) -> None:
        with self._lock:
            self._latch(1 << _BIT_OF[name])

    def drop_replies(self, n: int = 1) -> None:
        with self._lock:
            self._drop += n

    def delay_next_reply(self, seconds: float) -> None:
        with self._lock:
            self._delay.append(seconds)

    def attach(self, port) -> None:
        self._port = port

    def corrupt_next_reply(self, kind: str = "checksum") -> None:
        assert kind in ("checksum", "garbage", "etx")
        with self._lock:
            self._corrupt.append(kind)

    def drop_stream_frames(self, counters: set[int] | list[int]) -> None:
        with self._lock:
            self._drop_k |= set(counters)

    def corrupt_stream_frames(self, counters: set[int] | list[int]) -> None:
        with self._lock:
            self._corrupt_k |= set(counters)

    def garbage_in_stream(self, before_counter: int, data: bytes) -> None:
        with self._lock:
            self._garbage_k[before_counter] = data

    # -- state ------------------------------------------------------------------------------
    def _latch(self, bits: int) -> None:
        self.faults |= bits
        if self.faults and self.enabled:
            self.enabled = False
            self._push_plant()

    def _push_plant(self) -> None:
        self.plant.set_amplifier(enabled=self.enabled, gain=self.gain)

    def _monitors(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = self.plant.samples(np.asarray(t, dtype=float), keys=("i", "U"))
        i = np.asarray(s["i"], dtype=float) + self.rng.normal(0.0, self.current_noise_a, len(t))
        u = np.asarray(s["U"], dtype=float) + self.rng.normal(0.0, self.voltage_noise_v, len(t))
        if np.any(np.abs(i) > self.over_current_a):
            self._latch(1 << _BIT_OF["over_current"])
        return i, u

    # -- byte stream ------------------------------------------------------------------------
    def receive(self, data: bytes) -> bytes:
        out = bytearray()
        with self._lock:
            self._buf += data
            while True:
                start = self._buf.find(bytes((STX,)))
                if start < 0:
                    self._buf.clear()
                    break
                del self._buf[:start]
                if len(self._buf) < 3 or len(self._buf) < self._buf[2] + 6:
                    break
                n = self._buf[2]
                frame = bytes(self._buf[:n + 6])
                body = frame[1:3 + n]
                if frame[-1] != ETX:
                    del self._buf[:1]          # not a frame: resynchronise
                    continue
                del self._buf[:n + 6]
                if self._stream_rate is not None:
                    # a device sends each sample's frame as it is taken: those taken before this
                    # request is handled go out ahead of its reply (the host dates the stream by it)
                    out += self._due_frames()
                if crc16_ccitt(body) != int.from_bytes(frame[3 + n:5 + n], "big"):
                    reply = encode_frame(NAK, bytes((frame[1], 3)))
                else:
                    reply = self._execute(frame[1], body[2:])
                out += self._deliver(reply)
        return bytes(out)

    def _deliver(self, reply: bytes) -> bytes:
        if self._drop:
            self._drop -= 1
            return b""
        if self._delay and self._port is not None:
            call_later(self._delay.pop(0), self._port.send, (reply,))
            return b""
        if self._corrupt:
            kind = self._corrupt.pop(0)
            if kind == "checksum":
                return reply[:-3] + bytes((reply[-3] ^ 0xFF,)) + reply[-2:]
            if kind == "etx":
                return reply[:-1] + b"\x55"
            return b"\xAA\x55\x13" + reply
        return reply

    def _execute(self, code: int, payload: bytes) -> bytes:
        command = _BY_CODE.get(code)
        if command is None or command is CMD.stream:
            return encode_frame(NAK, bytes((code, 1)))
        if len(payload) != (struct.calcsize(command.request) if command.request else 0):
            return encode_frame(NAK, bytes((code, 2)))
        args = struct.unpack(command.request, payload) if command.request else ()
        r = code | REPLY_BIT

        def reply(*values: Any) -> bytes:
            return encode_frame(r, struct.pack(command.reply, *values) if command.reply else b"")

        if command is CMD.identify:
            return encode_frame(r, self.identity.encode("ascii"))
        if command is CMD.enable:
            if self.faults:
                return encode_frame(NAK, bytes((code, 5)))
            self.enabled = True
            self._push_plant()
            return reply(1)
        if command is CMD.standby:
            self.enabled = False
            self._push_plant()
            return reply(0)
        if command is CMD.get_state:
            return reply(int(self.enabled), self.gain, self.faults)
        if command is CMD.set_gain:
            (gain,) = args
            if not GAIN_RANGE[0] <= gain <= GAIN_RANGE[1]:
                return encode_frame(NAK, bytes((code, 4)))
            self.gain = float(gain)
            self._push_plant()
            return reply(self.gain)
        if command is CMD.get_gain:
            return reply(self.gain)
        if command is CMD.read_monitors:
            i, u = self._monitors(np.array([self.clock.now()]))
            i_q = round(i[0] / self.adc_lsb_a) * self.adc_lsb_a
            u_q = round(u[0] / self.adc_lsb_v) * self.adc_lsb_v
            return reply(i_q, u_q, self.faults)
        if command is CMD.read_fault:
            return reply(self.faults)
        if command is CMD.clear_fault:
            self.faults = (1 << _BIT_OF["interlock"]) if self.interlock else 0
            return reply(self.faults)
        if command is CMD.set_interlock:
            self.interlock = True
            self._latch(1 << _BIT_OF["interlock"])
            return reply(self.faults)
        if command is CMD.reset_interlock:
            self.interlock = False
            self.faults &= ~(1 << _BIT_OF["interlock"])
            return reply(self.faults)
        if command is CMD.start_stream:
            (rate,) = args
            if not RATE_RANGE_HZ[0] <= rate <= RATE_RANGE_HZ[1]:
                return encode_frame(NAK, bytes((code, 4)))
            self._stream_rate = rate
            self._stream_t0 = self.clock.now()
            self._stream_k = 0
            return reply(rate)
        if command is CMD.stop_stream:
            self._stream_rate = None
            return reply()
        raise AssertionError(command)  # every command is handled above

    # -- the monitor stream -----------------------------------------------------------------
    def tick(self) -> tuple[bytes, float | None]:
        with self._lock:
            if self._stream_rate is None:
                return b"", None
            out = self._due_frames()
            next_t = self._stream_t0 + self._stream_k / self._stream_rate
            # frames go out in bursts of at most BURST_S, as a USB-serial adapter's latency timer
            # delivers them; the counter, not the arrival, dates each sample
            wait = max(next_t - self.clock.now(), BURST_S)
            if getattr(self.clock, "virtual", False):
                wait = 2e-4     # virtual time moves when its owner says so: look again soon
            return out, wait

    def _due_frames(self) -> bytes:
        """The STREAM frames of every sample taken by now and not sent yet (lock held)."""
        rate = self._stream_rate
        now = self.clock.now()
        k_due = int(np.floor((now - self._stream_t0) * rate)) + 1   # samples 0..k_due-1 due
        n = min(max(k_due - self._stream_k, 0), MAX_FRAMES_PER_TICK)
        out = bytearray()
        if n:
            ks = np.arange(self._stream_k, self._stream_k + n)
            i, u = self._monitors(self._stream_t0 + ks / rate)
            i_raw = np.clip(np.round(i / CURRENT_LSB_A), -32768, 32767).astype(int)
            u_raw = np.clip(np.round(u / VOLTAGE_LSB_V), -32768, 32767).astype(int)
            for j, k in enumerate(ks.tolist()):
                if k in self._garbage_k:
                    out += self._garbage_k.pop(k)
                if k in self._drop_k:
                    continue
                frame = encode_frame(CMD.stream.code, struct.pack(
                    STREAM_FMT, k, int(i_raw[j]), int(u_raw[j]), self.faults))
                if k in self._corrupt_k:
                    frame = frame[:4] + bytes((frame[4] ^ 0x5A,)) + frame[5:]
                out += frame
            self._stream_k += n
        return bytes(out)
