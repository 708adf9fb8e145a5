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

import math
import re
import select
import socket
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, ClassVar, Literal

import numpy as np

from drivers.siggen.sim_modes import (
    EXCLUSIVE,
    PARAMETERS,
    Carrier,
    Modes,
    Parameter,
    highest_hz,
    is_plain,
    output_emf,
)
from drivers.simkit.injection import FaultInjection, scheduled_count
from drivers.simkit.pty import call_later

VOLTAGE_WINDOW_V = 10.0  # EMF window: |offset| + Vpp/2 <= 10 V (into high Z) [C]
FREQ_RANGE_HZ = (1e-6, 20e6)  # 33511B sine [A: from the data sheet's family figure]
VPP_EMF_MIN_V = 2e-3  # 1 mVpp into 50 Ω = 2 mVpp EMF
LOAD_RANGE_OHM = (1.0, 10e3)  # [C] §1
LOAD_DEFAULT_OHM = 50.0  # [C] §1
INF_REPLY = 9.9e37  # what the instrument answers for INF [C]
SOURCE_OHM = 50.0  # fixed output impedance [C]
QUEUE_DEPTH = 20
RECEIVED_KEEP = 10_000  # command lines kept in `received`
DEFAULT_INPUT_OHM = 100e3  # HUBERT A1230 high-impedance input (§2)

_FUNCTIONS = {
    "SIN": "SINusoid",
    "SQU": "SQUare",
    "TRI": "TRIangle",
    "RAMP": "RAMP",
    "PULS": "PULSe",
    "PRBS": "PRBS",
    "NOIS": "NOISe",
    "ARB": "ARBitrary",
    "DC": "DC",
}
# Vpp / Vrms per waveform (for VOLT:UNIT VRMS|DBM); other shapes as a sine [A]
_CREST_PP_RMS = {
    "SIN": 2 * math.sqrt(2),
    "SQU": 2.0,
    "TRI": 2 * math.sqrt(3),
    "RAMP": 2 * math.sqrt(3),
}

_ERRORS = {
    -102: "Syntax error",
    -104: "Data type error",
    -108: "Parameter not allowed",
    -109: "Missing parameter",
    -113: "Undefined header",
    -131: "Invalid suffix",
    -221: "Settings conflict",
    -222: "Data out of range",
    -224: "Illegal parameter value",
    -350: "Queue overflow",
}

_NUMBER_RE = re.compile(r"^([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)\s*([A-Za-z]*)$")
_MNEMONIC_RE = re.compile(r"^([A-Z]+)(\d*)$")


BLOCK_MARK = "\x00"  # a block's placeholder in a message: MARK + its index + MARK


def next_message(buf: bytes) -> tuple[bytes, list[bytes], bytes] | None:
    """The first complete program message of `buf`: (its bytes up to the LF, each IEEE 488.2
    block replaced by a placeholder, the blocks' data, the rest of `buf`), or None while it is
    incomplete. A definite-length block ``#<n><n digits: length><data>`` holds any bytes (a LF
    in it is data); an indefinite block ``#0<data>`` runs to the LF that ends the message.
    A LF inside a quoted string still ends the message (a string cannot hold one)."""
    out, i, quote = bytearray(), 0, 0
    blocks: list[bytes] = []
    while i < len(buf):
        c = buf[i]
        if c == 0x0A:
            return bytes(out), blocks, buf[i + 1 :]
        if quote:
            quote = 0 if c == quote else quote
        elif c in (0x22, 0x27):
            quote = c
        elif c == 0x23 and i + 1 < len(buf) and buf[i + 1] == 0x30:  # #0: to the end
            end = buf.find(b"\n", i + 2)
            if end < 0:
                return None
            blocks.append(buf[i + 2 : end])
            out += f"{BLOCK_MARK}{len(blocks) - 1}{BLOCK_MARK}".encode()
            return bytes(out), blocks, buf[end + 1 :]
        elif c == 0x23 and i + 1 < len(buf) and 0x31 <= buf[i + 1] <= 0x39:
            n = buf[i + 1] - 0x30
            digits = buf[i + 2 : i + 2 + n]
            if len(digits) < n:
                return None
            if digits.isdigit():
                start = i + 2 + n
                if len(buf) < start + int(digits):
                    return None
                blocks.append(buf[start : start + int(digits)])
                out += f"{BLOCK_MARK}{len(blocks) - 1}{BLOCK_MARK}".encode()
                i = start + int(digits)
                continue
        out.append(c)
        i += 1
    return None


class _CmdError(Exception):
    """Raised inside a handler: queue `code` and stop executing this message unit."""

    def __init__(self, code: int) -> None:
        super().__init__(code)
        self.code = code


def _nr3(value: float) -> str:
    """SCPI NR3 as the 33500 writes it: sign, 16 significant digits, signed 2-digit exponent."""
    if math.isinf(value) or abs(value) >= INF_REPLY:
        return "+9.900000000000000E+37"  # 9.9E+37 is not exact in binary: written literally
    return f"{value:+.15E}"


def _short(name: str) -> str:
    return "".join(c for c in name if c.isupper() or c.isdigit())


@dataclass
class _Node:
    short: str
    long: str
    optional: bool
    suffix: bool  # accepts the numeric suffix 1

    def matches(self, mnemonic: str) -> bool:
        m = _MNEMONIC_RE.match(mnemonic)
        if not m:
            return False
        letters, digits = m.groups()
        if digits and not (self.suffix and int(digits) == 1):
            return False
        return letters in (self.short, self.long)


def _compile(pattern: str) -> list[_Node]:
    """``?SOURce#:FREQuency:?CW`` -> nodes; ``?`` = optional node, ``#`` = suffix 1 allowed
    (the manual writes this ``[SOURce[1]:]FREQuency[:CW]``)."""
    nodes = []
    for part in pattern.split(":"):
        optional = part.startswith("?")
        part = part.lstrip("?")
        suffix = part.endswith("#")
        part = part.rstrip("#")
        nodes.append(_Node(_short(part).upper(), part.upper(), optional, suffix))
    return nodes


def _match(nodes: list[_Node], mnemonics: list[str]) -> bool:
    if not nodes:
        return not mnemonics
    head, rest = nodes[0], nodes[1:]
    if mnemonics and head.matches(mnemonics[0]) and _match(rest, mnemonics[1:]):
        return True
    return head.optional and _match(rest, mnemonics)


@dataclass
class _State:
    """Programmed (queried) values at the current LOAD; the EMF follows from them."""

    function: str = "SIN"
    frequency_hz: float = 1e3
    vpp_v: float = 0.1  # programmed amplitude, Vpp, referred to load_ohm
    offset_v: float = 0.0  # programmed offset, V, referred to load_ohm
    output_on: bool = False
    unit: str = "VPP"
    load_ohm: float = LOAD_DEFAULT_OHM

    @property
    def emf_factor(self) -> float:
        """Vemf / Vset = (L + 50) / L; 1 for INF."""
        return 1.0 if math.isinf(self.load_ohm) else (self.load_ohm + SOURCE_OHM) / self.load_ohm

    @property
    def vpp_emf_v(self) -> float:
        return self.vpp_v * self.emf_factor

    @property
    def offset_emf_v(self) -> float:
        return self.offset_v * self.emf_factor


Handler = Callable[[list[str], bool], "str | None"]


class SimSignalGenerator(FaultInjection[bytes]):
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
        """One fault of the rig file's schedule (drivers.bench.rigfile.SIM_FAULTS["generator"]):
        "error" puts SCPI error `value` in the queue, "drop_replies" swallows `value` replies."""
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

    # -- limits in programmed units ---------------------------------------------------------
    def _vpp_range(self) -> tuple[float, float]:
        f = self.state.emf_factor
        return VPP_EMF_MIN_V / f, 2 * self.max_output_v / f

    def _offset_max(self) -> float:
        return (self.max_output_v - VPP_EMF_MIN_V / 2) / self.state.emf_factor

    def _window(self) -> float:
        """|offset| + Vpp/2 limit in programmed volts at the current LOAD."""
        return self.max_output_v / self.state.emf_factor

    # -- amplitude units --------------------------------------------------------------------
    def _to_vpp(self, value: float, unit: str) -> float:
        crest = _CREST_PP_RMS.get(self.state.function, 2 * math.sqrt(2))
        if unit == "VPP":
            return value
        if unit == "VRMS":
            return value * crest
        load = self.state.load_ohm  # DBM: P = Vrms² / L
        return math.sqrt(1e-3 * 10 ** (value / 10) * load) * crest

    def _from_vpp(self, vpp: float, unit: str) -> float:
        crest = _CREST_PP_RMS.get(self.state.function, 2 * math.sqrt(2))
        if unit == "VPP":
            return vpp
        if unit == "VRMS":
            return vpp / crest
        return 10 * math.log10((vpp / crest) ** 2 / self.state.load_ohm / 1e-3)

    # -- handlers ---------------------------------------------------------------------------
    def _h_function(self, args: list[str], query: bool) -> str | None:
        if query:
            self._nargs(args, 0, 0)
            return self.state.function
        self._nargs(args, 1, 1)
        f = self._keyword(args[0], *_FUNCTIONS.values())
        if f is None:
            raise _CmdError(-224)
        self.state.function = f
        self._push_plant()
        return None

    _FREQ_UNITS: ClassVar[dict[str, float]] = {
        "": 1.0,
        "HZ": 1.0,
        "KHZ": 1e3,
        "MHZ": 1e6,
        "MAHZ": 1e6,
        "UHZ": 1e-6,
    }

    def _h_frequency(self, args: list[str], query: bool) -> str | None:
        if query:
            self._nargs(args, 0, 1)
            if args:
                return _nr3(self._number(args[0], {}, minmax=FREQ_RANGE_HZ, default=1e3)[0])
            return _nr3(self.state.frequency_hz)
        self._nargs(args, 1, 1)
        value, _ = self._number(args[0], self._FREQ_UNITS, minmax=FREQ_RANGE_HZ, default=1e3)
        self.state.frequency_hz = self._clip(value, *FREQ_RANGE_HZ)
        self._push_plant()
        return None

    def _amp_units(self) -> dict[str, float]:
        return {
            "": 1.0,
            "VPP": 1.0,
            "MVPP": 1e-3,
            "V": 1.0,
            "MV": 1e-3,
            "VRMS": 1.0,
            "MVRMS": 1e-3,
            "DBM": 1.0,
        }

    def _h_amplitude(self, args: list[str], query: bool) -> str | None:
        s = self.state
        lo, hi = self._vpp_range()
        if query:
            self._nargs(args, 0, 1)
            vpp = (
                self._number(
                    args[0],
                    {},
                    minmax=(lo, min(hi, 2 * (self._window() - abs(s.offset_v)))),
                    default=0.1,
                )[0]
                if args
                else s.vpp_v
            )
            return _nr3(self._from_vpp(vpp, s.unit))
        self._nargs(args, 1, 1)
        value, is_kw = self._number(args[0], self._amp_units(), minmax=(lo, hi), default=0.1)
        if is_kw:
            vpp = value
        else:
            m = _NUMBER_RE.match(args[0])
            suffix = m.group(2).upper() if m else ""
            unit = {"VPP": "VPP", "MVPP": "VPP", "VRMS": "VRMS", "MVRMS": "VRMS", "DBM": "DBM"}.get(
                suffix, s.unit
            )
            if unit == "DBM" and math.isinf(s.load_ohm):
                raise _CmdError(-221)
            vpp = self._to_vpp(value, unit)
        vpp = self._clip(vpp, lo, hi)
        room = 2 * (self._window() - abs(s.offset_v))
        if vpp > room * (1 + 1e-12):
            if self.conflict == "refuse":
                raise _CmdError(-221)
            self._error(-222)
            vpp = max(room, lo)
        s.vpp_v = vpp
        self._push_plant()
        return None

    def _h_offset(self, args: list[str], query: bool) -> str | None:
        s = self.state
        omax = self._offset_max()
        if query:
            self._nargs(args, 0, 1)
            if args:
                room = self._window() - s.vpp_v / 2
                return _nr3(self._number(args[0], {}, minmax=(-room, room), default=0.0)[0])
            return _nr3(s.offset_v)
        self._nargs(args, 1, 1)
        room = self._window() - s.vpp_v / 2
        value, _ = self._number(
            args[0], {"": 1.0, "V": 1.0, "MV": 1e-3}, minmax=(-room, room), default=0.0
        )
        value = self._clip(value, -omax, omax)
        if abs(value) > room * (1 + 1e-12):
            if self.conflict == "refuse":
                raise _CmdError(-221)
            self._error(-222)
            value = math.copysign(room, value)
        s.offset_v = value
        self._push_plant()
        return None

    def _h_unit(self, args: list[str], query: bool) -> str | None:
        if query:
            self._nargs(args, 0, 0)
            return self.state.unit
        self._nargs(args, 1, 1)
        u = self._keyword(args[0], "VPP", "VRMS", "DBM")
        if u is None:
            raise _CmdError(-224)
        if u == "DBM" and math.isinf(self.state.load_ohm):
            raise _CmdError(-221)
        self.state.unit = u
        return None

    def _apply_handler(self, function: str) -> Handler:
        def handler(args: list[str], query: bool) -> str | None:
            if query:
                raise _CmdError(-113)
            self._nargs(args, 0, 3)
            s = self.state
            f, a, o = 1e3, 0.1, 0.0  # DEF: 1 kHz, 100 mVpp, 0 V [C for freq/offset]
            if len(args) > 0:
                f = self._number(args[0], self._FREQ_UNITS, minmax=FREQ_RANGE_HZ, default=1e3)[0]
            lo, hi = self._vpp_range()
            if len(args) > 1:
                a, kw = self._number(
                    args[1],
                    {"": 1.0, "VPP": 1.0, "MVPP": 1e-3, "V": 1.0, "MV": 1e-3},
                    minmax=(lo, hi),
                    default=0.1,
                )
                if not kw:
                    a = self._to_vpp(a, s.unit)
            omax = self._offset_max()
            if len(args) > 2:
                o = self._number(
                    args[2], {"": 1.0, "V": 1.0, "MV": 1e-3}, minmax=(-omax, omax), default=0.0
                )[0]
            s.function = function
            s.frequency_hz = self._clip(f, *FREQ_RANGE_HZ)
            s.vpp_v = self._clip(a, lo, hi)
            room = self._window() - s.vpp_v / 2
            s.offset_v = self._clip(o, -room, room)  # APPLy clips the offset, -222 [C 33210]
            if self.apply_turns_output_on:
                s.output_on = True
            self._push_plant()
            return None

        return handler

    def _h_apply_query(self, args: list[str], query: bool) -> str | None:
        if not query:
            raise _CmdError(-113)
        self._nargs(args, 0, 0)
        s = self.state
        amp = self._from_vpp(s.vpp_v, s.unit)
        return f'"{s.function} {_nr3(s.frequency_hz)},{_nr3(amp)},{_nr3(s.offset_v)}"'

    def _h_output(self, args: list[str], query: bool) -> str | None:
        if query:
            self._nargs(args, 0, 0)
            return "1" if self.state.output_on else "0"
        self._nargs(args, 1, 1)
        a = args[0].upper()
        if a in ("ON", "1"):
            self.state.output_on = True
        elif a in ("OFF", "0"):
            self.state.output_on = False
        else:
            raise _CmdError(-224 if a.isalpha() else -104)
        self._push_plant()
        return None

    def _h_load(self, args: list[str], query: bool) -> str | None:
        s = self.state
        if query:
            self._nargs(args, 0, 1)
            if args:
                return _nr3(
                    self._number(args[0], {}, minmax=LOAD_RANGE_OHM, default=LOAD_DEFAULT_OHM)[0]
                )
            return _nr3(s.load_ohm)
        self._nargs(args, 1, 1)
        value = self._number(
            args[0],
            {"": 1.0, "OHM": 1.0, "KOHM": 1e3},
            minmax=LOAD_RANGE_OHM,
            default=LOAD_DEFAULT_OHM,
            extra={"INFinity": math.inf},
        )[0]
        if not math.isinf(value):
            value = self._clip(value, *LOAD_RANGE_OHM)
        if s.unit == "DBM" and math.isinf(value):
            raise _CmdError(-221)
        if self.modes.limit_on:  # LOAD cannot change while the limits are on [C] §1
            raise _CmdError(-221)
        vpp_emf, off_emf = s.vpp_emf_v, s.offset_emf_v  # the real output does not change
        s.load_ohm = value
        s.vpp_v, s.offset_v = vpp_emf / s.emf_factor, off_emf / s.emf_factor
        self._push_plant()
        return None

    def _h_error(self, args: list[str], query: bool) -> str | None:
        if not query:
            raise _CmdError(-113)
        self._nargs(args, 0, 0)
        if not self.errors:
            return '+0,"No error"'
        code, message = self.errors.popleft()
        return f'{code:+d},"{message}"'

    # -- arbitrary waveforms: the command that takes a binary block -------------------------
    ARB_POINTS = (8, 65536)  # points per waveform [A: pymeasure's reading of the 33500]

    def _block(self, arg: str) -> bytes | None:
        """The block an argument stands for (`next_message`'s placeholder), or None."""
        if len(arg) > 2 and arg[0] == arg[-1] == BLOCK_MARK and arg[1:-1].isdigit():
            return self._blocks[int(arg[1:-1])]
        return None

    def _arb_handler(self, dac: bool) -> Handler:
        """``DATA:ARB[:DAC] <name>, <block>|<v>,<v>...``: DAC counts -32767..32767 (block: int16)
        or -1..1 (block: float32), big-endian (FORM:BORD NORM) [A]; stored in volatile memory."""

        def handler(args: list[str], query: bool) -> str | None:
            if query:
                raise _CmdError(-113)
            self._nargs(args, 2, self.ARB_POINTS[1] + 1)
            name, full = args[0].upper(), 32767.0 if dac else 1.0
            if not re.fullmatch(r"[A-Z][A-Z0-9_]{0,11}", name):
                raise _CmdError(-224)
            block = self._block(args[1]) if len(args) == 2 else None
            if block is not None:
                width, fmt = (2, ">i2") if dac else (4, ">f4")
                if len(block) % width:
                    raise _CmdError(-104)
                values = [float(v) for v in np.frombuffer(block, dtype=fmt)]
            else:
                try:
                    values = [float(a) for a in args[1:]]
                except ValueError:
                    raise _CmdError(-104) from None
            lo, hi = self.ARB_POINTS
            if not lo <= len(values) <= hi or any(abs(v) > full for v in values):
                raise _CmdError(-222)
            self.arbs[name] = [v / full for v in values]
            return None

        return handler

    def _h_arb_catalog(self, args: list[str], query: bool) -> str | None:
        if not query:
            raise _CmdError(-113)
        self._nargs(args, 0, 0)
        return ",".join(f'"{n}"' for n in self.arbs) or '""'

    def _h_arb_clear(self, args: list[str], query: bool) -> str | None:
        if query:
            raise _CmdError(-113)
        self._nargs(args, 0, 0)
        self.arbs.clear()
        return None

    def _h_version(self, args: list[str], query: bool) -> str | None:
        if not query:
            raise _CmdError(-113)
        return "1999.0"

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

    # -- burst, modulation, sweep, limits (sim_modes.PARAMETERS) ----------------------------
    _MODE_UNITS: ClassVar[dict[str, float]] = {
        "": 1.0,
        "HZ": 1.0,
        "KHZ": 1e3,
        "MHZ": 1e6,
        "S": 1.0,
        "MS": 1e-3,
        "US": 1e-6,
        "V": 1.0,
        "MV": 1e-3,
        "PCT": 1.0,
    }

    def _param_handler(self, p: Parameter) -> Handler:
        def handler(args: list[str], query: bool) -> str | None:
            m = self.modes
            if query:
                self._nargs(args, 0, 1 if p.kind == "number" else 0)
                if p.kind == "bool":
                    return "1" if getattr(m, p.attr) else "0"
                if p.kind == "keyword":
                    return str(getattr(m, p.attr))
                if args:
                    return _nr3(self._number(args[0], {}, minmax=p.range, default=0.0)[0])
                return _nr3(getattr(m, p.attr))
            self._nargs(args, 1, 1)
            self._set_param(p, args[0])
            self._push_plant()
            return None

        return handler

    def _set_param(self, p: Parameter, arg: str) -> None:
        m = self.modes
        if p.kind == "bool":
            a = arg.upper()
            if a not in ("ON", "OFF", "1", "0"):
                raise _CmdError(-224 if a.isalpha() else -104)
            on = a in ("ON", "1")
            if on and p.attr == "pwm_on" and self.state.function != "PULS":
                raise _CmdError(-221)  # PWM modulates a pulse only [I]
            if on and p.attr in EXCLUSIVE:  # one of burst, sweep, modulation at a time [I]
                for other in EXCLUSIVE:
                    setattr(m, other, False)
            setattr(m, p.attr, on)
            return
        if p.kind == "keyword":
            kw = self._keyword(arg, *p.keywords)
            if kw is None:
                raise _CmdError(-224)
            setattr(m, p.attr, kw)
            return
        units = {u: self._MODE_UNITS[u] for u in ("", *p.units)}
        extra = {"INFinity": math.inf} if p.inf_ok else None
        value, _ = self._number(
            arg, units, minmax=p.range, default=Modes.default(p.attr), extra=extra
        )
        if not math.isinf(value):
            value = self._clip(value, *p.range)
        if p.attr == "limit_high_v" and value <= m.limit_low_v:
            raise _CmdError(-221)
        if p.attr == "limit_low_v" and value >= m.limit_high_v:
            raise _CmdError(-221)
        setattr(m, p.attr, value)


@dataclass(frozen=True)
class OutputWaveform:
    """What the amplifier input receives when the output is not a plain sine: volts at rig times
    `t` (the EMF of `sim_modes.output_emf` times the input divider `k`); `max_step_s` is the
    sampling step that resolves it (1/64 of its fastest period)."""

    carrier: Carrier
    modes: Modes
    k: float

    @property
    def max_step_s(self) -> float:
        return 1.0 / (64.0 * max(highest_hz(self.carrier, self.modes), 1e-3))

    def __call__(self, t: Any) -> Any:
        return self.k * output_emf(t, self.carrier, self.modes)


class ScpiTcpServer:
    """`sim` on a raw SCPI TCP socket (the 33500B's LAN port 5025 [C]; here `port=0`, an
    ephemeral port): LF framing, one client at a time, clients served one after another.
    `address` is (host, port); `close()` stops the thread and closes every socket. Replies
    delayed by `delay_next_reply` go to the client connected when they fall due."""

    def __init__(self, sim: SimSignalGenerator, host: str = "127.0.0.1", port: int = 0) -> None:
        self.sim = sim
        self._listen = socket.create_server((host, port))
        self._listen.setblocking(False)
        self._client: socket.socket | None = None
        self._send_lock = threading.Lock()
        self._stopping = False
        self._wake_r, self._wake_w = socket.socketpair()
        sim.attach(self)
        self._thread = threading.Thread(target=self._run, name="scpi-tcp", daemon=True)
        self._thread.start()

    @property
    def address(self) -> tuple[str, int]:
        host, port = self._listen.getsockname()[:2]
        return host, port

    @property
    def resource(self) -> str:
        """The VISA resource name of this socket."""
        host, port = self.address
        return f"TCPIP0::{host}::{port}::SOCKET"

    def send(self, data: bytes) -> None:
        with self._send_lock:
            if self._client is not None:
                try:
                    self._client.sendall(data)
                except OSError:
                    pass

    def _run(self) -> None:
        while not self._stopping:
            r, _, _ = select.select([self._listen, self._wake_r], [], [])
            if self._stopping or self._wake_r in r:
                break
            try:
                conn, _ = self._listen.accept()
            except (BlockingIOError, OSError):
                continue
            conn.setblocking(True)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.sim.new_connection()
            with self._send_lock:
                self._client = conn
            try:
                self._serve(conn)
            finally:
                with self._send_lock:
                    self._client = None
                conn.close()

    def _serve(self, conn: socket.socket) -> None:
        while not self._stopping:
            r, _, _ = select.select([conn, self._wake_r], [], [])
            if self._stopping or self._wake_r in r:
                return
            try:
                data = conn.recv(65536)
            except OSError:
                return
            if not data:
                return
            reply = self.sim.receive(data)
            if reply:
                self.send(reply)

    def close(self) -> None:
        if self._stopping:
            return
        self._stopping = True
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        self._thread.join(timeout=2.0)
        for s in (self._listen, self._wake_r, self._wake_w):
            s.close()

    def __enter__(self) -> ScpiTcpServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
