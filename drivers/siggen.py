"""Signal generator driver: SCPI over serial, Keysight 33500B style (channel 1 only).

Wire protocol
-------------
ASCII, one command per line, terminated by ``\\n`` (LF) in both directions; the instrument accepts
upper or lower case. Only queries (ending in ``?``) produce a reply line; settings produce none.

========================  =================================================================
command                   meaning / reply
========================  =================================================================
``*IDN?``                 ``<maker>,<model>,<serial>,<firmware>``
``*RST``                  reset: SIN, 1 kHz, 0.1 Vpp, 0 V offset, output off
``*CLS``                  clear the error queue
``SOUR1:FUNC SIN``        waveform (only SIN is used by the rig); ``SOUR1:FUNC?`` -> ``SIN``
``SOUR1:FREQ <hz>``       frequency, 1e-6 .. 20e6 Hz; ``SOUR1:FREQ?`` -> ``+1.000000000000000E+03``
``SOUR1:VOLT:UNIT VPP``   amplitude unit; ``SOUR1:VOLT:UNIT?`` -> ``VPP``
``SOUR1:VOLT <vpp>``      amplitude (Vpp), 1e-3 .. 20 Vpp into high Z; ``SOUR1:VOLT?``
``SOUR1:VOLT:OFFS <v>``   DC offset (V); ``SOUR1:VOLT:OFFS?``
``OUTP1 ON|OFF``          output relay; ``OUTP1?`` -> ``1`` or ``0``
``SYST:ERR?``             oldest error-queue entry: ``-222,"Data out of range"``;
                          ``+0,"No error"`` when the queue is empty
========================  =================================================================

Error behaviour: a setting that fails is not applied and pushes an entry on the error queue:
``-222,"Data out of range"`` (value outside the instrument's range), ``-221,"Settings conflict"``
(|offset| + Vpp/2 would exceed the ±10 V output window into high Z), ``-113,"Undefined header"``
(unknown command), ``-104,"Data type error"`` (a number that does not parse). The queue holds 20
entries; an error arriving when it is full replaces the newest entry with ``-350,"Queue
overflow"``. Reading ``SYST:ERR?`` removes the entry it returns.

Driver behaviour: after every setting the driver reads ``SYST:ERR?``; a non-zero code drains the
rest of the queue and raises `SCPIError(code, message)` naming the command. A query that times out
raises `InstrumentTimeout`; a reply that does not parse raises `ProtocolError`. `apply_sine` orders
the amplitude and offset commands so that no intermediate state conflicts (see there). After a
timeout the driver drains the line until it has been quiet for one timeout, so a late reply is
not taken as the answer to the next query.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

from .clock import RigClock
from .errors import InstrumentTimeout, ProtocolError, SCPIError
from .transport import Transport, drain, open_serial


@dataclass(frozen=True)
class Commands:
    """The instrument's command set (channel 1), in one place."""
    idn: str = "*IDN?"
    reset: str = "*RST"
    clear: str = "*CLS"
    func: str = "SOUR1:FUNC {}"
    func_q: str = "SOUR1:FUNC?"
    freq: str = "SOUR1:FREQ {:.12G}"
    freq_q: str = "SOUR1:FREQ?"
    volt_unit: str = "SOUR1:VOLT:UNIT {}"
    volt_unit_q: str = "SOUR1:VOLT:UNIT?"
    volt: str = "SOUR1:VOLT {:.12G}"
    volt_q: str = "SOUR1:VOLT?"
    offset: str = "SOUR1:VOLT:OFFS {:.12G}"
    offset_q: str = "SOUR1:VOLT:OFFS?"
    output: str = "OUTP1 {}"
    output_q: str = "OUTP1?"
    error_q: str = "SYST:ERR?"


CMD = Commands()
TERMINATOR = b"\n"
ERROR_QUEUE_DEPTH = 20
_ERR_RE = re.compile(r'^([+-]?\d+),"(.*)"$')


@dataclass(frozen=True)
class GeneratorSettings:
    """The generator's settings as read back from the instrument at rig time `t_s`."""
    t_s: float
    function: str
    frequency_hz: float
    vpp_v: float
    offset_v: float
    output_on: bool


class SignalGenerator:
    """SCPI signal generator on a serial transport. `name` appears in every error."""

    def __init__(self, transport: Transport, clock: RigClock, *, name: str = "siggen") -> None:
        self.transport = transport
        self.clock = clock
        self.name = name

    @classmethod
    def open(cls, port: str, clock: RigClock, *, baudrate: int = 115200, timeout_s: float = 0.5,
             name: str = "siggen") -> "SignalGenerator":
        return cls(open_serial(port, baudrate=baudrate, timeout_s=timeout_s), clock, name=name)

    # -- line level -------------------------------------------------------------------------
    def _write(self, command: str) -> None:
        self.transport.write(command.encode("ascii") + TERMINATOR)

    def query(self, command: str) -> str:
        """Send a query and return its reply line (without terminator)."""
        self._write(command)
        line = self.transport.read_until(TERMINATOR)
        if not line.endswith(TERMINATOR):
            drain(self.transport)       # a late reply must not answer the next query
            raise InstrumentTimeout(self.name, command, "no complete reply line within the timeout",
                                    line or None)
        try:
            text = line[:-1].decode("ascii").strip()
        except UnicodeDecodeError:
            raise ProtocolError(self.name, command, "reply is not ASCII", line) from None
        return text

    def _query_float(self, command: str) -> float:
        text = self.query(command)
        try:
            return float(text)
        except ValueError:
            raise ProtocolError(self.name, command, "reply is not a number", text) from None

    def _read_error(self, command: str) -> tuple[int, str]:
        text = self.query(CMD.error_q)
        m = _ERR_RE.match(text)
        if not m:
            raise ProtocolError(self.name, f"{CMD.error_q} (after {command})",
                                "reply is not an error-queue entry", text)
        return int(m.group(1)), m.group(2)

    def write(self, command: str) -> None:
        """Send a setting, then read the error queue; raise `SCPIError` for its first entry."""
        self._write(command)
        code, message = self._read_error(command)
        if code != 0:
            for _ in range(ERROR_QUEUE_DEPTH):  # drain, so the next command starts clean
                if self._read_error(command)[0] == 0:
                    break
            raise SCPIError(self.name, command, code, message)

    # -- instrument API ---------------------------------------------------------------------
    def identify(self) -> str:
        return self.query(CMD.idn)

    def reset(self) -> None:
        self.write(CMD.reset)
        self.write(CMD.clear)

    def apply_sine(self, frequency_hz: float, vpp_v: float, offset_v: float) -> GeneratorSettings:
        """Set a sine of `frequency_hz`, `vpp_v` (peak to peak) and `offset_v`; return the read-back.

        The amplitude and offset are ordered so no intermediate state conflicts: if the offset's
        magnitude grows, the amplitude is set first, else the offset (given a valid old and new
        state, |o_old| + a_new/2 <= |o_new| + a_new/2 and |o_new| + a_old/2 <= |o_old| + a_old/2).
        """
        self.write(CMD.func.format("SIN"))
        self.write(CMD.volt_unit.format("VPP"))
        self.write(CMD.freq.format(frequency_hz))
        old_offset = self._query_float(CMD.offset_q)
        if abs(offset_v) > abs(old_offset):
            self.write(CMD.volt.format(vpp_v))
            self.write(CMD.offset.format(offset_v))
        else:
            self.write(CMD.offset.format(offset_v))
            self.write(CMD.volt.format(vpp_v))
        return self.read_settings()

    def output(self, on: bool) -> None:
        self.write(CMD.output.format("ON" if on else "OFF"))

    def read_settings(self) -> GeneratorSettings:
        t0 = self.clock.now()
        function = self.query(CMD.func_q)
        unit = self.query(CMD.volt_unit_q)
        if unit.upper() != "VPP":
            raise ProtocolError(self.name, CMD.volt_unit_q, "amplitude unit is not VPP", unit)
        frequency = self._query_float(CMD.freq_q)
        vpp = self._query_float(CMD.volt_q)
        offset = self._query_float(CMD.offset_q)
        out = self.query(CMD.output_q)
        if out not in ("0", "1"):
            raise ProtocolError(self.name, CMD.output_q, "reply is not 0 or 1", out)
        t1 = self.clock.now()
        return GeneratorSettings(t_s=0.5 * (t0 + t1), function=function, frequency_hz=frequency,
                                 vpp_v=vpp, offset_v=offset, output_on=out == "1")

    def safe_off(self) -> None:
        """Turn the output off and confirm it; one retry after clearing the input buffer.

        Raises only if the output could not be confirmed off after the retry."""
        last: Exception | None = None
        for _ in range(2):
            try:
                self._write(CMD.output.format("OFF"))
                if self.query(CMD.output_q) == "0":
                    return
                last = ProtocolError(self.name, CMD.output_q, "output still on after OUTP1 OFF")
            except Exception as exc:  # noqa: BLE001 - any failure gets the one retry
                last = exc
            try:
                self.transport.reset_input_buffer()
            except Exception:  # noqa: BLE001
                pass
        assert last is not None
        raise last
