"""Signal generator driver: Keysight 33500B series (33511B/33521B/33522B), channel 1, SCPI.

Transport: any pyserial port or URL — a serial/USB device path, a pseudo-terminal, or the LAN raw
SCPI socket ``socket://HOST:5025`` [C] (../shared/INSTRUMENTS.md §1). ASCII, one command per line,
LF-terminated both ways; only queries (ending in ``?``) produce a reply line.

Commands used (declared once, with their allowed values, in `CONTROLS`)
----------------------------------------------------------------------
======================== ==========================================================================
``*IDN?``                ``<maker>,<model>,<serial>,<firmware>``
``*RST`` / ``*CLS``      reset (SIN, 1 kHz, 0.1 Vpp, 0 V, output off [A]; LOAD 50 Ω [C]) / clear
``OUTP1:LOAD <ohm>|INF`` the load the levels refer to; ``OUTP1:LOAD?`` -> ``+9.9E+37`` for INF [C]
``SOUR1:FUNC SIN``       waveform; ``SOUR1:FUNC?`` -> ``SIN``
``SOUR1:VOLT:UNIT VPP``  amplitude unit; ``SOUR1:VOLT:UNIT?`` -> ``VPP``
``SOUR1:FREQ <hz>``      ``SOUR1:FREQ?`` -> ``+2.250000000000000E+02``
``SOUR1:VOLT <vpp>``     amplitude, Vpp at the stated load; ``SOUR1:VOLT?``
``SOUR1:VOLT:OFFS <v>``  DC offset; ``SOUR1:VOLT:OFFS?``
``OUTP1 ON|OFF``         output; ``OUTP1?`` -> ``1`` / ``0``
``SYST:ERR?``            oldest error-queue entry, ``+0,"No error"`` when empty [C]
``SOUR1:BURS:STAT`` ...  burst, AM, FM, PM, FSK, PWM, sweep, voltage limits: ``ON|OFF``, query
                         ``0|1`` (33500 Operating and Service Guide; `KNOWN_STATE`)
======================== ==========================================================================

Known state at connect (`known_state`, called by the rig right after ``*IDN?``): a generator is
shared, and its last user may have left it in burst, AM or sweep (the coil is then driven that
way), with voltage limits on (then ``OUTP1:LOAD`` fails, -221) or with errors in its queue (then
the first setting of ours would report someone else's error). So the driver (1) reads the error
queue out (at most `ERROR_QUEUE_DEPTH` + 1 entries: an instrument that never says "No error" does
not hold the connect forever), (2) reads every state of `KNOWN_STATE` plus LOAD and FUNC, (3) sends
``*RST`` and ``*CLS`` and confirms the queue is empty, (4) reads each state of `KNOWN_STATE` again
and switches off, explicitly, whatever ``*RST`` left on (whether ``*RST`` clears the voltage
limits is not confirmed [A]), confirming each by a read-back, then (5) sets the rig's LOAD, SIN
and VPP. The `ConnectReport` says what was found (the stale errors, each setting found not at its
known value) and what it was set to; the rig records it as a ``generator_connect`` session event.

Load (the classic bug, §1 "Load semantics" [C]): the output impedance is a fixed 50 Ω and the
instrument's LOAD setting (default 50 Ω, restored by ``*RST``) only says which load the programmed
levels refer to. The rig's amplifier input is 100 kΩ, so with LOAD 50 Ω every level would arrive
doubled. The driver therefore sends ``OUTP1:LOAD`` (`load_ohm`, default INF) and reads it back
before it sets any level: in the first `apply_sine` (or `output(True)`) of a connection and again
after anything that may have reset it (`reset()`, a raw ``*RST`` or LOAD through `write`). Use
``load_ohm=50.0`` when the amplifier's 50 Ω input relay is selected.

Values are checked against `CONTROLS` before anything is sent (`ValueError` naming the command,
the value and the allowed range). The ranges are the instrument's at the configured load: the
output window is ±10 V EMF (±10 V into high Z, ±5 V into 50 Ω) [C, family rule], amplitude
2 mVpp .. 20 Vpp EMF, frequency 1 µHz .. 20 MHz (the 33511B's sine [A]; the rig stays far below).

Driver behaviour: after every setting the driver reads ``SYST:ERR?``; a non-zero code drains the
rest of the queue and raises `SCPIError(code, message)` naming the command (the instrument clips
an out-of-range value and queues -222 [I], so a clipped setting is never taken silently). Every
setting is read back. A query that times out raises `InstrumentTimeout`; after a timeout the driver
drains the line until it has been quiet for one timeout, so a late reply is not taken as the answer
to the next query. A reply that does not parse raises `ProtocolError`. `apply_sine` orders the
amplitude and offset commands so that no intermediate state conflicts (see there).
"""

from __future__ import annotations

import contextlib
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import SupportsFloat

from drivers.core.clock import RigClock
from drivers.core.errors import InstrumentTimeout, ProtocolError, SCPIError
from drivers.core.instrument import Row
from drivers.core.transport import Transport, drain, open_serial

TERMINATOR = b"\n"
ERROR_QUEUE_DEPTH = 20
_ERR_RE = re.compile(r'^([+-]?\d+),"(.*)"$')

SOURCE_OHM = 50.0  # fixed output impedance [C]
WINDOW_EMF_V = 10.0  # |offset| + Vpp/2 <= 10 V as EMF (into high Z) [C]
VPP_EMF_RANGE_V = (2e-3, 20.0)  # 1 mVpp .. 10 Vpp into 50 Ω [C, family]
FREQ_RANGE_HZ = (1e-6, 20e6)
LOAD_RANGE_OHM = (1.0, 10e3)  # or INF [C]
INF_REPLY = 9.9e37  # LOAD? answer for INF [C]


def emf_factor(load_ohm: float) -> float:
    """EMF per programmed volt at `load_ohm`: (L + 50) / L; 1 for INF."""
    return 1.0 if math.isinf(load_ohm) else (load_ohm + SOURCE_OHM) / load_ohm


Range = tuple[float, float]
Values = Range | tuple[str, ...] | Callable[["SignalGenerator"], Range]


@dataclass(frozen=True)
class Control:
    """One instrument setting: its set command (`set`, formatted with the value), its query and
    the values it accepts (a (lo, hi) range, a tuple of keywords, or a function of the driver
    giving the range at its load) — PyMeasure's `Instrument.control(..., values=...)` idea."""

    set: str
    get: str
    values: Values | None = None
    inf_ok: bool = False  # a numeric control that also takes INF (sent as "INF")

    def check(self, drv: SignalGenerator, value: object) -> str:
        """The set command for `value`, or ValueError if the value is not allowed."""
        vals = self.values(drv) if callable(self.values) else self.values
        if isinstance(value, str):
            if vals is None or not all(isinstance(v, str) for v in vals) or value not in vals:
                raise ValueError(f"{self.set.split()[0]}: {value!r} is not one of {vals}")
            return self.set.format(value)
        name = self.set.split()[0]
        if not isinstance(value, SupportsFloat):
            raise TypeError(f"{name}: {value!r} is not a number")
        x = float(value)
        if self.inf_ok and math.isinf(x) and x > 0:
            return self.set.format("INF")
        lo, hi = _numeric_range(name, vals)
        if not (math.isfinite(x) and lo <= x <= hi):
            extra = " or INF" if self.inf_ok else ""
            raise ValueError(f"{self.set.split()[0]}: {x:g} is outside [{lo:g}, {hi:g}]{extra}")
        return self.set.format(f"{x:.12G}")


def _numeric_range(name: str, vals: Range | tuple[str, ...] | None) -> Range:
    """The (lo, hi) a numeric value is checked against; ValueError for a keyword control."""
    if vals is None or len(vals) != 2 or isinstance(vals[0], str) or isinstance(vals[1], str):
        raise ValueError(f"{name}: takes one of {vals}, not a number")
    return float(vals[0]), float(vals[1])


def _vpp_range(drv: SignalGenerator) -> Range:
    f = emf_factor(drv.load_ohm)
    return VPP_EMF_RANGE_V[0] / f, VPP_EMF_RANGE_V[1] / f


def _offset_range(drv: SignalGenerator) -> Range:
    m = (WINDOW_EMF_V - VPP_EMF_RANGE_V[0] / 2) / emf_factor(drv.load_ohm)
    return -m, m


CONTROLS: dict[str, Control] = {
    "load": Control("OUTP1:LOAD {}", "OUTP1:LOAD?", LOAD_RANGE_OHM, inf_ok=True),
    "function": Control("SOUR1:FUNC {}", "SOUR1:FUNC?", ("SIN",)),
    "unit": Control("SOUR1:VOLT:UNIT {}", "SOUR1:VOLT:UNIT?", ("VPP",)),
    "frequency": Control("SOUR1:FREQ {}", "SOUR1:FREQ?", FREQ_RANGE_HZ),
    "amplitude": Control("SOUR1:VOLT {}", "SOUR1:VOLT?", _vpp_range),
    "offset": Control("SOUR1:VOLT:OFFS {}", "SOUR1:VOLT:OFFS?", _offset_range),
    "output": Control("OUTP1 {}", "OUTP1?", ("ON", "OFF")),
}
IDN, RST, CLS, ERR = "*IDN?", "*RST", "*CLS", "SYST:ERR?"

#: the states connect puts in a known value: name -> (its command header, the known value);
#: the query is the header + "?", answered 0|1, the setting "<header> OFF"
KNOWN_STATE: dict[str, tuple[str, str]] = {
    "output": ("OUTP1", "0"),
    "burst": ("SOUR1:BURS:STAT", "0"),
    "am": ("SOUR1:AM:STAT", "0"),
    "fm": ("SOUR1:FM:STAT", "0"),
    "pm": ("SOUR1:PM:STAT", "0"),
    "fsk": ("SOUR1:FSK:STAT", "0"),
    "pwm": ("SOUR1:PWM:STAT", "0"),
    "sweep": ("SOUR1:SWE:STAT", "0"),
    "voltage_limit": ("SOUR1:VOLT:LIM:STAT", "0"),
}
_ON_OFF = {"0": "0", "1": "1", "OFF": "0", "ON": "1"}  # a state's reply, normalised


@dataclass(frozen=True)
class ConnectReport:
    """What `known_state` found and changed, at rig time `t_s`: the errors another user left in
    the queue (code, message), and each setting found not at its known value as
    name -> (found, set to) (states as 0|1, load in ohm as text, INF for infinity)."""

    t_s: float
    stale_errors: tuple[tuple[int, str], ...]
    changed: dict[str, tuple[str, str]]

    def as_record(self) -> dict[str, object]:
        """The session's record of it (JSON-able)."""
        return {
            "stale_errors": [[c, m] for c, m in self.stale_errors],
            "changed": {k: {"found": f, "set": s} for k, (f, s) in self.changed.items()},
            "reset": f"{RST}, {CLS}",
        }


def _ohm_text(ohm: float) -> str:
    return "INF" if math.isinf(ohm) else f"{ohm:g}"


@dataclass(frozen=True)
class GeneratorSettings:
    """The generator's settings as read back from the instrument at rig time `t_s` (levels at
    the load `load_ohm` the instrument reports)."""

    t_s: float
    function: str
    frequency_hz: float
    vpp_v: float
    offset_v: float
    output_on: bool
    load_ohm: float = math.inf


class SignalGenerator:
    """SCPI signal generator on a serial/socket transport. `name` appears in every error;
    `load_ohm` (1..10e3 Ω or math.inf) is the load the levels refer to (module docstring)."""

    def __init__(
        self,
        transport: Transport,
        clock: RigClock,
        *,
        name: str = "siggen",
        load_ohm: float = math.inf,
    ) -> None:
        CONTROLS["load"].check(self, load_ohm)  # ValueError before anything is sent
        self.transport = transport
        self.clock = clock
        self.name = name
        self.load_ohm = float(load_ohm)
        self._load_confirmed = False  # LOAD sent and read back on this connection
        self.retries = 0  # safe_off retries (each counted in the safe state)

    @classmethod
    def open(
        cls,
        port: str,
        clock: RigClock,
        *,
        baudrate: int = 115200,
        timeout_s: float = 0.5,
        name: str = "siggen",
        load_ohm: float = math.inf,
    ) -> SignalGenerator:
        """`port`: a device path or any pyserial URL, e.g. ``socket://192.168.1.20:5025``."""
        return cls(
            open_serial(port, baudrate=baudrate, timeout_s=timeout_s),
            clock,
            name=name,
            load_ohm=load_ohm,
        )

    # -- line level -------------------------------------------------------------------------
    def _write(self, command: str) -> None:
        self.transport.write(command.encode("ascii") + TERMINATOR)

    def query(self, command: str) -> str:
        """Send a query and return its reply line (without terminator)."""
        self._write(command)
        line = self.transport.read_until(TERMINATOR)
        if not line.endswith(TERMINATOR):
            drain(self.transport)  # a late reply must not answer the next query
            raise InstrumentTimeout(
                self.name, command, "no complete reply line within the timeout", line or None
            )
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
        text = self.query(ERR)
        m = _ERR_RE.match(text)
        if not m:
            raise ProtocolError(
                self.name, f"{ERR} (after {command})", "reply is not an error-queue entry", text
            )
        return int(m.group(1)), m.group(2)

    def write(self, command: str) -> None:
        """Send a setting, then read the error queue; raise `SCPIError` for its first entry."""
        up = command.upper()
        if "*RST" in up or "LOAD" in up:
            self._load_confirmed = False  # LOAD may no longer be ours
        self._write(command)
        code, message = self._read_error(command)
        if code != 0:
            for _ in range(ERROR_QUEUE_DEPTH):  # drain, so the next command starts clean
                if self._read_error(command)[0] == 0:
                    break
            raise SCPIError(self.name, command, code, message)

    def _set(self, control: str, value: object) -> None:
        self.write(CONTROLS[control].check(self, value))

    # -- instrument API ---------------------------------------------------------------------
    def identify(self) -> str:
        return self.query(IDN)

    def _read_queue(self) -> list[tuple[int, str]]:
        """Every entry of the error queue (bounded: at most ERROR_QUEUE_DEPTH + 1 reads)."""
        found = []
        for _ in range(ERROR_QUEUE_DEPTH + 1):
            code, message = self._read_error("the error queue read-out")
            if code == 0:
                break
            found.append((code, message))
        return found

    def _read_state(self, name: str) -> str:
        header = KNOWN_STATE[name][0]
        reply = self.query(header + "?")
        if reply.upper() not in _ON_OFF:
            raise ProtocolError(self.name, header + "?", "reply is not 0 or 1", reply)
        return _ON_OFF[reply.upper()]

    def known_state(self) -> ConnectReport:
        """Put the generator in a known state (module docstring, "Known state at connect") and
        say what was found. Raises if the queue stays non-empty after ``*CLS``, a state does not
        switch off, or a setting of the rig fails."""
        t_s = self.clock.now()
        stale = self._read_queue()
        found = {name: self._read_state(name) for name in KNOWN_STATE}
        found_load = self._read_load()
        found_function = self.query(CONTROLS["function"].get)
        self._write(RST)
        self._write(CLS)
        self._load_confirmed = False
        code, message = self._read_error(f"{RST}; {CLS}")
        if code != 0:
            raise SCPIError(self.name, f"{RST}; {CLS} (queue still not empty)", code, message)
        for name, (header, known) in KNOWN_STATE.items():
            if self._read_state(name) != known:  # *RST left it on: switch it off explicitly
                self.write(f"{header} OFF")
                if self._read_state(name) != known:
                    raise ProtocolError(self.name, header + "?", f"{name} still on after OFF")
        self.ensure_load()
        self._set("function", "SIN")
        self._set("unit", "VPP")
        changed = {n: (v, KNOWN_STATE[n][1]) for n, v in found.items() if v != KNOWN_STATE[n][1]}
        if found_load != self.load_ohm:
            changed["load_ohm"] = (_ohm_text(found_load), _ohm_text(self.load_ohm))
        if found_function.upper() != "SIN":
            changed["function"] = (found_function, "SIN")
        return ConnectReport(t_s, tuple(stale), changed)

    def reset(self) -> None:
        """``*RST`` then ``*CLS``; LOAD is back at 50 Ω, so the next level setting re-sends it."""
        self.write(RST)
        self.write(CLS)
        self._load_confirmed = False

    def _read_load(self) -> float:
        v = self._query_float(CONTROLS["load"].get)
        return math.inf if v >= INF_REPLY * (1 - 1e-9) else v

    def ensure_load(self) -> None:
        """Send ``OUTP1:LOAD`` and confirm it by reading it back (ProtocolError if it differs)."""
        if self._load_confirmed:
            return
        self._set("load", self.load_ohm)
        got = self._read_load()
        if not (got == self.load_ohm or math.isclose(got, self.load_ohm, rel_tol=1e-9)):
            raise ProtocolError(
                self.name,
                CONTROLS["load"].get,
                f"load reads {got:g} Ω, {self.load_ohm:g} Ω was set",
                str(got),
            )
        self._load_confirmed = True

    def apply_sine(self, frequency_hz: float, vpp_v: float, offset_v: float) -> GeneratorSettings:
        """Set a sine of `frequency_hz`, `vpp_v` (peak to peak) and `offset_v` (at `load_ohm`);
        return the read-back.

        Every value and the output window (|offset| + Vpp/2 within ±10 V EMF at the load) are
        checked before anything is sent. LOAD is sent first (`ensure_load`). The amplitude and
        offset are ordered so no intermediate state conflicts: if the offset's magnitude grows,
        the amplitude is set first, else the offset (given a valid old and new state,
        |o_old| + a_new/2 <= |o_new| + a_new/2 and |o_new| + a_old/2 <= |o_old| + a_old/2).
        """
        for control, value in (
            ("frequency", frequency_hz),
            ("amplitude", vpp_v),
            ("offset", offset_v),
        ):
            CONTROLS[control].check(self, value)
        window = WINDOW_EMF_V / emf_factor(self.load_ohm)
        if abs(offset_v) + vpp_v / 2 > window * (1 + 1e-12):
            raise ValueError(
                f"{CONTROLS['offset'].set.split()[0]}: |{offset_v:g}| + {vpp_v:g}/2 "
                f"is outside the output window [0, {window:g}] V at the load"
            )
        self.ensure_load()
        self._set("function", "SIN")
        self._set("unit", "VPP")
        self._set("frequency", frequency_hz)
        old_offset = self._query_float(CONTROLS["offset"].get)
        if abs(offset_v) > abs(old_offset):
            self._set("amplitude", vpp_v)
            self._set("offset", offset_v)
        else:
            self._set("offset", offset_v)
            self._set("amplitude", vpp_v)
        return self.read_settings()

    def output(self, on: bool) -> None:
        """Output on (after making sure LOAD is ours) or off."""
        if on:
            self.ensure_load()
        self._set("output", "ON" if on else "OFF")

    def read_settings(self) -> GeneratorSettings:
        """Read every setting back; `t_s` is the midpoint of the exchange on the rig clock."""
        c = CONTROLS
        t0 = self.clock.now()
        function = self.query(c["function"].get)
        unit = self.query(c["unit"].get)
        if unit.upper() != "VPP":
            raise ProtocolError(self.name, c["unit"].get, "amplitude unit is not VPP", unit)
        frequency = self._query_float(c["frequency"].get)
        vpp = self._query_float(c["amplitude"].get)
        offset = self._query_float(c["offset"].get)
        out = self.query(c["output"].get)
        if out not in ("0", "1"):
            raise ProtocolError(self.name, c["output"].get, "reply is not 0 or 1", out)
        load = self._read_load()
        t1 = self.clock.now()
        return GeneratorSettings(
            t_s=0.5 * (t0 + t1),
            function=function,
            frequency_hz=frequency,
            vpp_v=vpp,
            offset_v=offset,
            output_on=out == "1",
            load_ohm=load,
        )

    def safe_off(self) -> None:
        """Turn the output off and confirm it; one retry after clearing the input buffer.

        Raises only if the output could not be confirmed off after the retry."""
        last: Exception | None = None
        off, q = CONTROLS["output"].check(self, "OFF"), CONTROLS["output"].get
        for attempt in range(2):
            if attempt:
                self.retries += 1
            try:
                self._write(off)
                if self.query(q) == "0":
                    return
                last = ProtocolError(self.name, q, "output still on after OUTP1 OFF")
            except Exception as exc:  # noqa: BLE001 - any failure gets the one retry
                last = exc
            with contextlib.suppress(Exception):  # a failed buffer reset still gets the retry
                self.transport.reset_input_buffer()
        assert last is not None
        raise last

    def describe(self) -> list[Row]:
        """The settings read back (`read_settings`), as rows."""
        s = self.read_settings()
        return [
            Row("output_on", s.output_on),
            Row("function", s.function),
            Row("frequency_hz", s.frequency_hz, "Hz"),
            Row("vpp_v", s.vpp_v, "Vpp"),
            Row("offset_v", s.offset_v, "V"),
            Row("load_ohm", s.load_ohm, "Ω"),
        ]

    def close(self) -> None:
        self.transport.close()
