"""Simulated SCPI signal generator (Keysight 33500B style), the far end of drivers/siggen.py.

Speaks the protocol documented in `drivers.siggen` byte for byte, including the 20-entry error
queue with ``-350,"Queue overflow"``. Every change of frequency, amplitude, offset or output is
passed to the plant with `plant.set_generator(...)`.

Fault injection (for tests): `inject_error(code, message)` pushes an entry on the error queue as
if the last command had failed; `drop_replies(n)` swallows the next n reply lines (the host times
out); `garbage_reply(data)` sends `data` instead of the next reply line.
"""
from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

from drivers.sim.pty import call_later

VOLTAGE_WINDOW_V = 10.0        # |offset| + Vpp/2 must stay inside ±10 V into high Z
FREQ_RANGE_HZ = (1e-6, 20e6)
VPP_RANGE_V = (1e-3, 20.0)     # and never more than 2 · max_output_v (checked as a conflict)
QUEUE_DEPTH = 20


@dataclass
class _State:
    function: str = "SIN"
    frequency_hz: float = 1e3
    vpp_v: float = 0.1
    offset_v: float = 0.0
    output_on: bool = False
    unit: str = "VPP"



class SimSignalGenerator:
    idn = "Keysight Technologies,33511B,MY00000001,SIM-1.0"

    def __init__(self, plant: Any | None = None, *, max_output_v: float = VOLTAGE_WINDOW_V) -> None:
        self.plant = plant
        self.max_output_v = max_output_v
        self.state = _State()
        self.errors: deque[tuple[int, str]] = deque()
        self._buf = b""
        self._drop = 0
        self._garbage: list[bytes] = []
        self._delay: list[float] = []
        self._port = None
        self._lock = threading.Lock()
        self.received: list[str] = []    # every command line, for tests
        self._push_plant()

    # -- fault injection --------------------------------------------------------------------
    def inject_error(self, code: int, message: str) -> None:
        with self._lock:
            self._error(code, message)

    def drop_replies(self, n: int = 1) -> None:
        with self._lock:
            self._drop += n

    def delay_next_reply(self, seconds: float) -> None:
        with self._lock:
            self._delay.append(seconds)

    def attach(self, port) -> None:
        self._port = port

    def garbage_reply(self, data: bytes) -> None:
        with self._lock:
            self._garbage.append(data)

    # -- byte stream ------------------------------------------------------------------------
    def receive(self, data: bytes) -> bytes:
        out = bytearray()
        with self._lock:
            self._buf += data
            while b"\n" in self._buf:
                line, self._buf = self._buf.split(b"\n", 1)
                reply = self._execute(line.decode("ascii", "replace").strip())
                if reply is None:
                    continue
                if self._drop:
                    self._drop -= 1
                    continue
                if self._garbage:
                    out += self._garbage.pop(0)
                    continue
                if self._delay and self._port is not None:
                    call_later(self._delay.pop(0), self._port.send,
                                    (reply.encode("ascii") + b"\n",))
                    continue
                out += reply.encode("ascii") + b"\n"
        return bytes(out)

    # -- SCPI -------------------------------------------------------------------------------
    def _error(self, code: int, message: str) -> None:
        if len(self.errors) >= QUEUE_DEPTH:
            self.errors[-1] = (-350, "Queue overflow")
        else:
            self.errors.append((code, message))

    def _execute(self, line: str) -> str | None:
        if not line:
            return None
        self.received.append(line)
        header, _, arg = line.partition(" ")
        header = header.upper()
        arg = arg.strip()
        s = self.state
        queries: dict[str, Callable[[], str]] = {
            "*IDN?": lambda: self.idn,
            "SOUR1:FUNC?": lambda: s.function,
            "SOUR1:FREQ?": lambda: f"{s.frequency_hz:+.15E}",
            "SOUR1:VOLT?": lambda: f"{s.vpp_v:+.15E}",
            "SOUR1:VOLT:UNIT?": lambda: s.unit,
            "SOUR1:VOLT:OFFS?": lambda: f"{s.offset_v:+.15E}",
            "OUTP1?": lambda: "1" if s.output_on else "0",
            "SYST:ERR?": self._pop_error,
        }
        if header in queries and not arg:
            return queries[header]()
        if header == "*RST" and not arg:
            self.state = _State()
            self._push_plant()
        elif header == "*CLS" and not arg:
            self.errors.clear()
        elif header == "SOUR1:FUNC":
            if arg.upper() in ("SIN", "SINUSOID"):
                s.function = "SIN"
            else:
                self._error(-224, "Illegal parameter value")
        elif header == "SOUR1:VOLT:UNIT":
            if arg.upper() == "VPP":
                s.unit = "VPP"
            else:
                self._error(-224, "Illegal parameter value")
        elif header in ("SOUR1:FREQ", "SOUR1:VOLT", "SOUR1:VOLT:OFFS"):
            self._set_number(header, arg)
        elif header == "OUTP1":
            if arg.upper() in ("ON", "1", "OFF", "0"):
                s.output_on = arg.upper() in ("ON", "1")
                self._push_plant()
            else:
                self._error(-224, "Illegal parameter value")
        else:
            self._error(-113, "Undefined header")
        return None

    def _set_number(self, header: str, arg: str) -> None:
        try:
            value = float(arg)
        except ValueError:
            self._error(-104, "Data type error")
            return
        s = self.state
        if header == "SOUR1:FREQ":
            if not FREQ_RANGE_HZ[0] <= value <= FREQ_RANGE_HZ[1]:
                self._error(-222, "Data out of range")
                return
            s.frequency_hz = value
        elif header == "SOUR1:VOLT":
            if not VPP_RANGE_V[0] <= value <= VPP_RANGE_V[1]:
                self._error(-222, "Data out of range")
                return
            if abs(s.offset_v) + value / 2 > self.max_output_v + 1e-12:
                self._error(-221, "Settings conflict")
                return
            s.vpp_v = value
        else:
            if abs(value) > self.max_output_v:
                self._error(-222, "Data out of range")
                return
            if abs(value) + s.vpp_v / 2 > self.max_output_v + 1e-12:
                self._error(-221, "Settings conflict")
                return
            s.offset_v = value
        self._push_plant()

    def _pop_error(self) -> str:
        if not self.errors:
            return '+0,"No error"'
        code, message = self.errors.popleft()
        return f'{code:+d},"{message}"'

    def _push_plant(self) -> None:
        if self.plant is not None:
            s = self.state
            self.plant.set_generator(frequency_hz=s.frequency_hz, vpp_v=s.vpp_v,
                                     offset_v=s.offset_v, output_on=s.output_on)
