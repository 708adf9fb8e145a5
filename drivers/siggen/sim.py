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

Parts
-----
The simulator owns its parts, each given what it acts on: `commands` (sim_commands.ScpiCommands:
the command table and its handlers, given the waveform state, the modes and the status),
`status` (sim_status.StatusRegisters: error queue, *ESR/*ESE/*SRE, *STB), `reply_faults`
(drivers/simkit/injection.py). It keeps the message parsing, the IEEE 488.2 common commands
and what the plant is given.

Transport and fault injection
-----------------------------
`receive(data) -> bytes` is the byte stream of drivers/simkit/pty.py; `ScpiTcpServer` serves the
same object on a raw TCP socket (the 33500B's port 5025 [C]; here an ephemeral port).
Fault injection (for tests; the queueing is simkit's `ReplyFaults`, a part the simulator owns):
`inject_error(code, message)` queues an error as if the last command had failed; `drop_replies(n)` swallows the next n reply lines (the host times out);
`delay_next_reply(s)` sends the next reply s seconds late through the attached port;
`garbage_reply(data)` sends `data` instead of the next reply line.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import replace
from functools import partial
from typing import TYPE_CHECKING, Literal, Protocol

from drivers.siggen.sim_commands import ScpiCommands
from drivers.siggen.sim_modes import Carrier, Modes, is_plain
from drivers.siggen.sim_scpi import _CmdError, nargs, next_message, split_unquoted
from drivers.siggen.sim_state import (
    DEFAULT_INPUT_OHM,
    RECEIVED_KEEP,
    SOURCE_OHM,
    VOLTAGE_WINDOW_V,
    OutputWaveform,
    _State,
    reset_to_defaults,
)
from drivers.siggen.sim_status import StatusRegisters
from drivers.simkit.injection import ReplyFaults, scheduled_count
from drivers.simkit.pty import ReplyPort, call_later

if TYPE_CHECKING:
    from drivers.simkit.plant import GeneratorWaveform


class GeneratorPlant(Protocol):
    """What the generator drives (drivers.simkit.plant.Plant, a test's fake)."""

    def set_generator(
        self,
        *,
        frequency_hz: float,
        vpp_v: float,
        offset_v: float,
        output_on: bool,
        waveform: GeneratorWaveform | None = None,
    ) -> None: ...


class SimSignalGenerator:
    """The simulated 33511B. `plant.set_generator(...)` gets every change, as delivered into
    `input_ohm`. `conflict` chooses the amplitude/offset window behaviour (module docstring)."""

    idn = "Keysight Technologies,33511B,MY00000001,SIM-2.0"

    def __init__(
        self,
        plant: GeneratorPlant | None = None,
        *,
        max_output_v: float = VOLTAGE_WINDOW_V,
        input_ohm: float = DEFAULT_INPUT_OHM,
        conflict: Literal["clip", "refuse"] = "clip",
        apply_turns_output_on: bool = True,
        rst_clears_limits: bool = True,
    ) -> None:
        self.plant = plant
        self.input_ohm = input_ohm
        self.state = _State()  # reset in place by *RST: the command handlers hold it
        self.modes = Modes()  # burst, modulation, sweep, limits (sim_modes.py); likewise
        self.rst_clears_limits = rst_clears_limits  # whether *RST switches the limits off [A]
        self.status = StatusRegisters()
        self.commands = ScpiCommands(  # (the window, conflict and APPLy settings are its own)
            self.state,
            self.modes,
            self.status,
            self._push_plant,
            max_output_v=max_output_v,
            conflict=conflict,
            apply_turns_output_on=apply_turns_output_on,
        )
        self.arbs = self.commands.arbs  # DATA:ARB volatile memory: name -> -1..1
        self._buf = b""
        self._port: ReplyPort | None = None
        self._lock = threading.RLock()
        self.reply_faults: ReplyFaults[bytes] = ReplyFaults(self._lock)
        # the last command lines, for tests (every line grew a run of hours by ~80 kB a minute)
        self.received: deque[str] = deque(maxlen=RECEIVED_KEEP)
        self._push_plant()

    # -- configuration and fault injection --------------------------------------------------
    def set_input_ohm(self, ohm: float) -> None:
        """The amplifier's input resistance (100 kΩ, or 50 Ω with its input relay)."""
        with self._lock:
            self.input_ohm = float(ohm)
            self._push_plant()

    def inject_error(self, code: int, message: str) -> None:
        with self._lock:
            self.status.error(code, message)

    def inject_scheduled(self, fault: str, value: float | None) -> None:
        """A scheduled fault (rigfile_sim.SIM_FAULTS): "error" (SCPI error `value`), "drop_replies"."""
        if fault == "error":
            self.inject_error(scheduled_count(fault, value), "Scheduled fault")
        elif fault == "drop_replies":
            self.drop_replies(scheduled_count(fault, value))
        else:
            raise ValueError(f"generator: no scheduled fault {fault!r}")

    def drop_replies(self, n: int = 1) -> None:
        """Swallow the next `n` replies (the host times out)."""
        self.reply_faults.drop(n)

    def delay_next_reply(self, seconds: float) -> None:
        """The next reply goes out `seconds` later, through the attached port."""
        self.reply_faults.delay(seconds)

    def garbage_reply(self, data: bytes) -> None:
        """The next reply is `data` instead."""
        self.reply_faults.corrupt(data)

    def clear_reply_faults(self) -> None:
        """Every queued reply fault dropped: the replies go out as they should again."""
        self.reply_faults.clear()

    def attach(self, port: ReplyPort) -> None:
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
        faults = self.reply_faults
        with self._lock:
            self._buf += data
            while (message := next_message(self._buf)) is not None:
                line, self.commands.blocks, self._buf = message
                reply = self._execute(line.decode("ascii", "replace").strip())
                if reply is None:
                    continue
                if faults.take_drop():
                    continue
                garbage = faults.take_corruption()
                if garbage is not None:
                    out += garbage
                    continue
                if self._port is not None and (delay := faults.take_delay()) is not None:
                    call_later(delay, self._port.send, (reply.encode("ascii") + b"\n",))
                    continue
                out += reply.encode("ascii") + b"\n"
        return bytes(out)

    # -- message parsing --------------------------------------------------------------------
    def _execute(self, line: str) -> str | None:
        """Execute one program message (a line); return the response line or None."""
        if not line:
            return None
        self.received.append(line)
        units = split_unquoted(line, ";")
        if units is None:
            self.status.error(-102)
            return None
        path: list[str] = []
        replies: list[str] = []
        for unit in units:
            unit = unit.strip()
            if not unit:
                if len(units) > 1:  # "A;;B" or a trailing ";" with nothing: syntax error
                    self.status.error(-102)
                continue
            head, _, arg = unit.partition(" ")
            if "\t" in head:
                head, _, more = head.partition("\t")
                arg = more + " " + arg
            head = head.upper()
            args = split_unquoted(arg.strip(), ",") if arg.strip() else []
            if args is None:
                self.status.error(-102)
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
                    handler = self.commands.lookup(full)
                    if handler is None:
                        raise _CmdError(-113)
                    path = full[:-1]
                    reply = handler(args, query)
            except _CmdError as e:
                self.status.error(e.code)
                continue
            if reply is not None:
                replies.append(reply)
        return ";".join(replies) if replies else None

    # -- IEEE 488.2 common commands ---------------------------------------------------------
    def _common(self, head: str, args: list[str]) -> str | None:
        def noargs() -> None:
            nargs(args, 0, 0)

        if head == "*IDN?":
            noargs()
            return self.idn
        if head == "*RST":
            noargs()
            m = self.modes
            limits = m.limit_on, m.limit_high_v, m.limit_low_v
            reset_to_defaults(self.state)
            reset_to_defaults(m)
            if not self.rst_clears_limits:
                m.limit_on, m.limit_high_v, m.limit_low_v = limits
            self._push_plant()
            return None
        if head == "*CLS":
            noargs()
            self.status.clear()
            return None
        if head == "*OPC":
            noargs()
            self.status.esr |= 1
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
            return f"+{self.status.take_esr()}"
        if head == "*STB?":
            noargs()
            return f"+{self.status.stb()}"
        if head in ("*ESE?", "*SRE?"):
            noargs()
            return f"+{self.status.ese if head == '*ESE?' else self.status.sre}"
        if head in ("*ESE", "*SRE"):
            nargs(args, 1, 1)
            try:
                value = int(float(args[0]))
            except ValueError:
                raise _CmdError(-104) from None
            if not 0 <= value <= 255:
                raise _CmdError(-222)
            if head == "*ESE":
                self.status.ese = value
            else:
                self.status.sre = value & ~64
            return None
        raise _CmdError(-113)

    def _push_plant(self) -> None:
        """The plant gets the sine (frequency, Vpp, offset as delivered) or, when a mode
        modulates or the limits clip it, the waveform itself (`OutputWaveform`)."""
        if self.plant is None:
            return
        d = self.delivered
        push = partial(
            self.plant.set_generator,
            frequency_hz=self.state.frequency_hz,
            vpp_v=d["vpp_v"],
            offset_v=d["offset_v"],
            output_on=self.state.output_on,
        )
        carrier = self.carrier
        if is_plain(carrier, self.modes):
            push()  # (no waveform: a plain sine)
        else:
            k = self.input_ohm / (self.input_ohm + SOURCE_OHM)
            push(waveform=OutputWaveform(carrier, replace(self.modes), k))

    @property
    def carrier(self) -> Carrier:
        s = self.state
        return Carrier(s.frequency_hz, s.vpp_emf_v, s.offset_emf_v, s.emf_factor)
