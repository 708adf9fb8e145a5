"""Simulated Keysight 33500B-series function generator: a SCPI parser written from the manual.

This is the second witness for drivers/siggen/driver.py. It was written from the instrument facts in
../shared/INSTRUMENTS.md §1 (Keysight 33500 Operating and Service Guide, IEEE 488.2, SCPI 1999),
not from the driver: it accepts whatever a real 33500B accepts (short and long forms, optional
nodes, compound commands, units, MIN/MAX/DEF) so a test through an independent client (pyvisa)
says something about the real product. Markers as in INSTRUMENTS.md: [C] confirmed there,
[I] inferred, [A] our assumption.

Program messages
----------------
* One message per line, terminated by LF (a CR before it is ignored) [C]. Headers are case
  insensitive; each mnemonic is accepted in its short form (the upper-case letters of the
  manual's spelling, ``FREQ``) or its long form (``FREQUENCY``), nothing in between (SCPI).
* Nodes in brackets are optional; a numeric suffix ``1`` is accepted where the manual shows
  ``[1|2]`` (this is a one-channel 33511B: suffix 2 is an undefined header [A]).
* ``;`` separates message units. A unit that does not start with ``:`` or ``*`` is resolved
  relative to the previous unit's header path (its mnemonics without the last one), ``;:``
  returns to the root, common commands (``*...``) leave the path alone (SCPI-99 §6.2.4).
  Replies of several queries in one message are joined with ``;`` on one line (IEEE 488.2).
* Numbers: NR1/NR2/NR3 with an optional unit suffix (``225HZ``, ``1KHZ``, ``6VPP``, ``3V``,
  ``500MV``); ``MIN``/``MAX``/``DEF`` (short or long form) where the manual allows them;
  queries answer NR3 with 16 significant digits, ``+2.250000000000000E+02`` [C].

Command tree (channel 1)
------------------------
==============================================  =============================================
``[SOURce[1]:]FUNCtion SIN|SQU|TRI|RAMP|...``   waveform; query answers the short form ``SIN``
``[SOURce[1]:]FREQuency[:CW|:FIXed] <f>``       1 µHz .. 20 MHz (33511B sine); unit HZ/KHZ/MHZ
``[SOURce[1]:]VOLTage[:LEVel][:IMMediate]``     amplitude in the current unit; suffix VPP, MVPP,
``[:AMPLitude] <a>``                            VRMS, MVRMS, DBM, V, MV
``[SOURce[1]:]VOLTage[...]:OFFSet <o>``         DC offset, V / MV
``[SOURce[1]:]VOLTage:UNIT VPP|VRMS|DBM``       amplitude unit; DBM needs a finite LOAD
``[SOURce[1]:]APPLy:<func> [f[,a[,o]]]``        one-shot set (SIN, SQU, TRI, RAMP); output on [A]
``[SOURce[1]:]APPLy?``                          ``"SIN +1.000000000000000E+03,+1.0...E-01,+0..."``
``OUTPut[1][:STATe] ON|OFF|1|0``                output relay; ``OUTP?`` -> ``0`` / ``1`` [C]
``OUTPut[1]:LOAD <ohm>|INF|MIN|MAX|DEF``        1 Ω .. 10 kΩ or INF, default 50 Ω; query
                                                ``+5.000000000000000E+01``, INF ``+9.9...E+37`` [C]
``SYSTem:ERRor[:NEXT]?``                        oldest error, ``+0,"No error"`` when empty [C]
``SYSTem:VERSion?``                             ``1999.0`` (SCPI version)
``*IDN? *RST *CLS *OPC *OPC? *WAI *TST?``       IEEE 488.2 commons; ``*OPC?`` -> ``1``
``*ESR? *ESE[?] *SRE[?] *STB?``                 status registers (below)
``[SOURce[1]:]BURSt:... AM:... FM:... PM:...``  burst, modulation, sweep, voltage limits,
``FSKey:... PWM:... SWEep:... VOLTage:LIMit:``  ``TRIGger:SOURce``: sim_modes.py (its table and
                                                its effect on the output)
``[SOURce[1]:]DATA:ARBitrary[:DAC] <n>,<blk>``  an arbitrary waveform into volatile memory
``[SOURce[1]:]DATA:VOLatile:CATalog?|CLEar``    (stored, not played)
==============================================  =============================================

Blocks (IEEE 488.2 §7.7.6): a definite-length block ``#<n><n digits: length><data>`` may hold any
byte, a LF included; an indefinite block ``#0<data>`` runs to the LF ending the message
(`next_message`). A block where a number or keyword is expected: -104 / -224.

Output to the plant: the sine's frequency, Vpp and offset (as delivered) while nothing modulates
or clips it; otherwise the waveform itself (`OutputWaveform`: sim_modes.output_emf through the
input divider), which the plant samples.

``*RST``: SIN, 1 kHz, 0.1 Vpp, 0 V offset, output off, LOAD 50 Ω, unit VPP ([A] in §1 for the
levels and the output; LOAD 50 Ω [C]); burst, modulation, sweep off and the limits off (the
limits [A]; `rst_clears_limits=False` keeps them). ``*RST`` does not clear the error queue or ``*ESR``
(IEEE 488.2); ``*CLS`` does.

Load semantics and physics [C] (§1 "Load semantics")
-----------------------------------------------------
The output impedance is a fixed 50 Ω; LOAD only says which load the programmed levels refer to.
The state keeps the programmed levels and LOAD; the source EMF is ``Vemf = Vset·(L+50)/L``
(INF: ``Vemf = Vset``). Changing LOAD keeps the EMF and rescales the programmed (queried)
amplitude and offset, without error (50 Ω -> INF doubles them). The plant is given what arrives
at the amplifier's input resistance R (`input_ohm`, default 100 kΩ, the HUBERT A1230's
high-impedance input; `set_input_ohm(50.0)` for its 50 Ω relay): ``Vemf·R/(R+50)``. A driver that
leaves LOAD at 50 Ω while driving the 100 kΩ input doubles the drive.

Limits and bad input (choices)
------------------------------
Levels are limited as EMF: ``|Vemf_offset| + Vemf_pp/2 <= max_output_v`` (default 10 V, the
family's ±10 V into high Z, ±5 V into 50 Ω [C]), amplitude 2 mVpp .. 2·max_output_v EMF (1 mVpp
.. 10 Vpp into 50 Ω).

* A number outside a command's own range (FREQ, VOLT, VOLT:OFFS, LOAD, APPLy's values) is
  clipped to the nearest limit and ``-222,"Data out of range"`` is queued ([I] for the 33500's
  offset, [A] for the others).
* An amplitude or offset inside its range that does not fit the window with the other level:
  ``conflict="clip"`` (default): the new value is clipped to fit and -222 is queued (the
  33500 reading of §1 [I]); ``conflict="refuse"``: the setting is not applied and
  ``-221,"Settings conflict"`` is queued (the 33220's VOLT:OFFS path refuses differently, §1;
  refusing keeps the state a test can predict). APPLy always clips (-222) [C for the 33210].
* ``VOLT:UNIT DBM`` with LOAD INF: -221, unit unchanged [A].
* Unknown header: -113 "Undefined header"; a number where none parses: -104 "Data type
  error"; malformed message (e.g. an unterminated quote, empty header): -102 "Syntax error";
  unknown unit: -131 "Invalid suffix"; wrong keyword: -224 "Illegal parameter value"; missing
  parameter: -109; too many: -108; a query of a set-only command or vice versa: -113.
* Error queue: 20 entries [C for the family]; an error arriving when it is full replaces the
  newest entry with ``-350,"Queue overflow"``; ``SYST:ERR?`` removes the entry it returns.

Status (IEEE 488.2): ``*ESR?`` (read and clear) bits: 1 operation complete (``*OPC``), 4 query
error (-4xx), 8 device-dependent error (-3xx and positive codes), 16 execution error (-2xx),
32 command error (-1xx). The power-on bit 128 is not set at construction [A]. ``*STB?``: bit 2
(4) error queue not empty [C], bit 5 (32) ``ESR & ESE``, bit 6 (64) master summary
``STB & SRE``; MAV (16) is not reported [A].

Transport and fault injection
-----------------------------
`receive(data) -> bytes` is the byte stream of drivers/simkit/pty.py; `ScpiTcpServer` serves the
same object on a raw TCP socket (the 33500B's port 5025 [C]; here an ephemeral port).
Fault injection (for tests): `inject_error(code, message)` queues an error as if the last
command had failed; `drop_replies(n)` swallows the next n reply lines (the host times out);
`delay_next_reply(s)` sends the next reply s seconds late through the attached port;
`garbage_reply(data)` sends `data` instead of the next reply line.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import replace
from typing import Any, Literal


from drivers.siggen.sim_modes import PARAMETERS, Carrier, Modes, is_plain
from drivers.simkit.injection import FaultInjection, scheduled_count
from drivers.simkit.pty import call_later
from drivers.siggen.sim_commands import CommandHandlers
from drivers.siggen.sim_scpi import (
    Handler,
    _CmdError,
    _ERRORS,
    _NUMBER_RE,
    _Node,
    _compile,
    _match,
    _short,
    next_message,
)
from drivers.siggen.sim_state import (
    DEFAULT_INPUT_OHM,
    QUEUE_DEPTH,
    RECEIVED_KEEP,
    SOURCE_OHM,
    VOLTAGE_WINDOW_V,
    _FUNCTIONS,
    _State,
)
from drivers.siggen.sim_state import OutputWaveform


class SimSignalGenerator(CommandHandlers, FaultInjection[bytes]):
    """The simulated 33511B. `plant.set_generator(...)` gets every change, as delivered into
    `input_ohm`. `conflict` chooses the amplitude/offset window behaviour (module docstring)."""

    idn = "Keysight Technologies,33511B,MY00000001,SIM-2.0"

    def __init__(
        self,
        plant: Any | None = None,
        *,
        max_output_v: float = VOLTAGE_WINDOW_V,
        input_ohm: float = DEFAULT_INPUT_OHM,
        conflict: Literal["clip", "refuse"] = "clip",
        apply_turns_output_on: bool = True,
        rst_clears_limits: bool = True,
    ) -> None:
        self.plant = plant
        self.max_output_v = max_output_v
        self.input_ohm = input_ohm
        self.conflict = conflict
        self.apply_turns_output_on = apply_turns_output_on
        self.state = _State()
        self.modes = Modes()  # burst, modulation, sweep, limits (sim_modes.py)
        self.rst_clears_limits = rst_clears_limits  # whether *RST switches the limits off [A]
        self.errors: deque[tuple[int, str]] = deque()
        self.esr = 0
        self.ese = 0
        self.sre = 0
        self._buf = b""
        self._blocks: list[bytes] = []  # the current message's blocks (see `next_message`)
        self.arbs: dict[str, list[float]] = {}  # DATA:ARB volatile memory: name -> -1..1
        self._init_fault_injection()  # drop_replies, delay_next_reply, garbage_reply
        self._port: Any = None
        self._lock = threading.RLock()
        # the last command lines, for tests (every line grew a run of hours by ~80 kB a minute)
        self.received: deque[str] = deque(maxlen=RECEIVED_KEEP)
        self._tree: list[tuple[list[_Node], Handler]] = [
            (_compile("?SOURce#:FUNCtion"), self._h_function),
            (_compile("?SOURce#:FREQuency:?CW"), self._h_frequency),
            (_compile("?SOURce#:FREQuency:FIXed"), self._h_frequency),
            (_compile("?SOURce#:VOLTage:?LEVel:?IMMediate:?AMPLitude"), self._h_amplitude),
            (_compile("?SOURce#:VOLTage:?LEVel:?IMMediate:OFFSet"), self._h_offset),
            (_compile("?SOURce#:VOLTage:UNIT"), self._h_unit),
            (_compile("?SOURce#:APPLy"), self._h_apply_query),
            *[
                (_compile(f"?SOURce#:APPLy:{_FUNCTIONS[f]}"), self._apply_handler(f))
                for f in ("SIN", "SQU", "TRI", "RAMP")
            ],
            (_compile("OUTPut#:?STATe"), self._h_output),
            (_compile("OUTPut#:LOAD"), self._h_load),
            (_compile("SYSTem:ERRor:?NEXT"), self._h_error),
            (_compile("SYSTem:VERSion"), self._h_version),
            *[(_compile(p.pattern), self._param_handler(p)) for p in PARAMETERS],
            (_compile("?SOURce#:DATA:ARBitrary#:DAC"), self._arb_handler(dac=True)),
            (_compile("?SOURce#:DATA:ARBitrary#"), self._arb_handler(dac=False)),
            (_compile("?SOURce#:DATA:VOLatile:CATalog"), self._h_arb_catalog),
            (_compile("?SOURce#:DATA:VOLatile:CLEar"), self._h_arb_clear),
        ]
        self._push_plant()

    # -- configuration and fault injection --------------------------------------------------
    def set_input_ohm(self, ohm: float) -> None:
        """The amplifier's input resistance (100 kΩ, or 50 Ω with its input relay)."""
        with self._lock:
            self.input_ohm = float(ohm)
            self._push_plant()

    def inject_error(self, code: int, message: str) -> None:
        with self._lock:
            self._error(code, message)

    def inject_scheduled(self, fault: str, value: float | None) -> None:
        """A scheduled fault (rigfile_sim.SIM_FAULTS): "error" (SCPI error `value`), "drop_replies"."""
        if fault == "error":
            self.inject_error(scheduled_count(fault, value), "Scheduled fault")
        elif fault == "drop_replies":
            self.drop_replies(scheduled_count(fault, value))
        else:
            raise ValueError(f"generator: no scheduled fault {fault!r}")

    def garbage_reply(self, data: bytes) -> None:
        """The next reply is `data` instead."""
        self._queue_corruption(data)

    def attach(self, port: Any) -> None:
        """`port.send(data)` carries late replies (the pty port, or the TCP server)."""
        self._port = port

    def new_connection(self) -> None:
        """A new host connected: a half-received line of the previous one is discarded."""
        with self._lock:
            self._buf = b""

    @property
    def delivered(self) -> dict[str, float]:
        """What the amplifier input gets: EMF · R / (R + 50)."""
        s = self.state
        k = self.input_ohm / (self.input_ohm + SOURCE_OHM)
        return {"vpp_v": s.vpp_emf_v * k, "offset_v": s.offset_emf_v * k}

    # -- byte stream ------------------------------------------------------------------------
    def receive(self, data: bytes) -> bytes:
        out = bytearray()
        with self._lock:
            self._buf += data
            while (message := next_message(self._buf)) is not None:
                line, self._blocks, self._buf = message
                reply = self._execute(line.decode("ascii", "replace").strip())
                if reply is None:
                    continue
                if self._take_drop():
                    continue
                garbage = self._take_corruption()
                if garbage is not None:
                    out += garbage
                    continue
                if self._port is not None and (delay := self._take_delay()) is not None:
                    call_later(delay, self._port.send, (reply.encode("ascii") + b"\n",))
                    continue
                out += reply.encode("ascii") + b"\n"
        return bytes(out)

    # -- status -----------------------------------------------------------------------------
    def _error(self, code: int, message: str | None = None) -> None:
        message = message if message is not None else _ERRORS.get(code, "Error")
        if len(self.errors) >= QUEUE_DEPTH:
            self.errors[-1] = (-350, "Queue overflow")
        else:
            self.errors.append((code, message))
        if -199 <= code <= -100:
            self.esr |= 32
        elif -299 <= code <= -200:
            self.esr |= 16
        elif -499 <= code <= -400:
            self.esr |= 4
        elif code != 0:
            self.esr |= 8

    def _stb(self) -> int:
        stb = (4 if self.errors else 0) | (32 if self.esr & self.ese else 0)
        return stb | (64 if stb & self.sre else 0)

    # -- message parsing --------------------------------------------------------------------
    @staticmethod
    def _split(text: str, sep: str) -> list[str] | None:
        """Split at `sep` outside double/single quotes; None for an unterminated quote."""
        parts, cur, quote = [], [], ""
        for c in text:
            if quote:
                cur.append(c)
                if c == quote:
                    quote = ""
            elif c in "\"'":
                quote = c
                cur.append(c)
            elif c == sep:
                parts.append("".join(cur))
                cur = []
            else:
                cur.append(c)
        if quote:
            return None
        parts.append("".join(cur))
        return parts

    def _execute(self, line: str) -> str | None:
        """Execute one program message (a line); return the response line or None."""
        if not line:
            return None
        self.received.append(line)
        units = self._split(line, ";")
        if units is None:
            self._error(-102)
            return None
        path: list[str] = []
        replies: list[str] = []
        for unit in units:
            unit = unit.strip()
            if not unit:
                if len(units) > 1:  # "A;;B" or a trailing ";" with nothing: syntax error
                    self._error(-102)
                continue
            head, _, arg = unit.partition(" ")
            if "\t" in head:
                head, _, more = head.partition("\t")
                arg = more + " " + arg
            head = head.upper()
            args = self._split(arg.strip(), ",") if arg.strip() else []
            if args is None:
                self._error(-102)
                break
            args = [a.strip() for a in args]
            try:
                if head.startswith("*"):
                    reply = self._common(head, args)
                else:
                    query = head.endswith("?")
                    name = head[:-1] if query else head
                    absolute = name.startswith(":")
                    mnemonics = [m for m in name.lstrip(":").split(":")]
                    if any(not m for m in mnemonics):
                        raise _CmdError(-102)
                    full = mnemonics if absolute else path + mnemonics
                    handler = self._lookup(full)
                    if handler is None:
                        raise _CmdError(-113)
                    path = full[:-1]
                    reply = handler(args, query)
            except _CmdError as e:
                self._error(e.code)
                continue
            if reply is not None:
                replies.append(reply)
        return ";".join(replies) if replies else None

    def _lookup(self, mnemonics: list[str]) -> Handler | None:
        for nodes, handler in self._tree:
            if _match(nodes, mnemonics):
                return handler
        return None

    # -- parameter parsing ------------------------------------------------------------------
    @staticmethod
    def _keyword(arg: str, *names: str) -> str | None:
        """The keyword (its short form) that `arg` spells, short or long form, or None."""
        a = arg.upper()
        for n in names:
            if a in (_short(n).upper(), n.upper()):
                return _short(n).upper()
        return None

    def _number(
        self,
        arg: str,
        units: dict[str, float],
        *,
        minmax: tuple[float, float],
        default: float,
        extra: dict[str, float] | None = None,
    ) -> tuple[float, bool]:
        """Parse a numeric parameter; returns (value, is_keyword). `units` maps suffix ->
        factor (the empty suffix must be listed)."""
        kw = self._keyword(arg, "MINimum", "MAXimum", "DEFault")
        if kw == "MIN":
            return minmax[0], True
        if kw == "MAX":
            return minmax[1], True
        if kw == "DEF":
            return default, True
        if extra:
            for name, value in extra.items():
                if self._keyword(arg, name):
                    return value, True
        m = _NUMBER_RE.match(arg)
        if not m:
            raise _CmdError(-104)
        value, suffix = float(m.group(1)), m.group(2).upper()
        if suffix not in units:
            raise _CmdError(-131)
        return value * units[suffix], False

    @staticmethod
    def _nargs(args: list[str], lo: int, hi: int) -> None:
        if len(args) < lo:
            raise _CmdError(-109)
        if len(args) > hi:
            raise _CmdError(-108)

    def _clip(self, value: float, lo: float, hi: float) -> float:
        if value < lo or value > hi:
            self._error(-222)
            return min(max(value, lo), hi)
        return value

    def _common(self, head: str, args: list[str]) -> str | None:
        def noargs() -> None:
            self._nargs(args, 0, 0)

        if head == "*IDN?":
            noargs()
            return self.idn
        if head == "*RST":
            noargs()
            self.state = _State()
            old, self.modes = self.modes, Modes()
            if not self.rst_clears_limits:
                self.modes.limit_on = old.limit_on
                self.modes.limit_high_v, self.modes.limit_low_v = old.limit_high_v, old.limit_low_v
            self._push_plant()
            return None
        if head == "*CLS":
            noargs()
            self.errors.clear()
            self.esr = 0
            return None
        if head == "*OPC":
            noargs()
            self.esr |= 1
            return None
        if head == "*OPC?":
            noargs()
            return "1"
        if head == "*WAI":
            noargs()
            return None
        if head == "*TST?":
            noargs()
            return "+0"
        if head == "*ESR?":
            noargs()
            esr, self.esr = self.esr, 0
            return f"+{esr}"
        if head == "*STB?":
            noargs()
            return f"+{self._stb()}"
        if head in ("*ESE?", "*SRE?"):
            noargs()
            return f"+{self.ese if head == '*ESE?' else self.sre}"
        if head in ("*ESE", "*SRE"):
            self._nargs(args, 1, 1)
            try:
                value = int(float(args[0]))
            except ValueError:
                raise _CmdError(-104) from None
            if not 0 <= value <= 255:
                raise _CmdError(-222)
            if head == "*ESE":
                self.ese = value
            else:
                self.sre = value & ~64
            return None
        raise _CmdError(-113)

    def _push_plant(self) -> None:
        """The plant gets the sine (frequency, Vpp, offset as delivered) or, when a mode
        modulates or the limits clip it, the waveform itself (`OutputWaveform`)."""
        if self.plant is None:
            return
        d = self.delivered
        kwargs: dict[str, Any] = dict(
            frequency_hz=self.state.frequency_hz,
            vpp_v=d["vpp_v"],
            offset_v=d["offset_v"],
            output_on=self.state.output_on,
        )
        carrier = self.carrier
        if not is_plain(carrier, self.modes):
            k = self.input_ohm / (self.input_ohm + SOURCE_OHM)
            kwargs["waveform"] = OutputWaveform(carrier, replace(self.modes), k)
        self.plant.set_generator(**kwargs)

    @property
    def carrier(self) -> Carrier:
        s = self.state
        return Carrier(s.frequency_hz, s.vpp_emf_v, s.offset_emf_v, s.emf_factor)
