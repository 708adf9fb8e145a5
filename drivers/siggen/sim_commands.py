"""The simulated 33500B's command table and handlers (SOURce, OUTPut, SYSTem, DATA:ARB and the
mode parameters): a part its simulator (sim.SimSignalGenerator) owns, given the state it acts on."""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from typing import ClassVar, Literal

import numpy as np

from drivers.siggen.sim_modes import EXCLUSIVE, PARAMETERS, Modes, Parameter
from drivers.siggen.sim_scpi import (
    _NUMBER_RE,
    BLOCK_MARK,
    Handler,
    _CmdError,
    _compile,
    _match,
    _Node,
    _nr3,
    keyword,
    nargs,
    number,
)
from drivers.siggen.sim_state import (
    _CREST_PP_RMS,
    _FUNCTIONS,
    FREQ_RANGE_HZ,
    LOAD_DEFAULT_OHM,
    LOAD_RANGE_OHM,
    VPP_EMF_MIN_V,
    _State,
)
from drivers.siggen.sim_status import StatusRegisters


class ScpiCommands:
    """The instrument's command tree (`lookup`: mnemonics -> handler) and one handler per SCPI
    command, each reading and setting the waveform `state` and the `modes` (never replaced:
    *RST resets them in place), queueing errors in `status`, and calling `changed()` after a
    change the output sees. `arbs` is the volatile arbitrary-waveform memory; `blocks` the
    current message's IEEE 488.2 blocks (the simulator sets them for each message)."""

    def __init__(
        self,
        state: _State,
        modes: Modes,
        status: StatusRegisters,
        changed: Callable[[], None],
        *,
        max_output_v: float,
        conflict: Literal["clip", "refuse"],
        apply_turns_output_on: bool,
    ) -> None:
        self.state, self.modes, self.status, self._changed = state, modes, status, changed
        self.max_output_v = max_output_v
        self.conflict = conflict
        self.apply_turns_output_on = apply_turns_output_on
        self.arbs: dict[str, list[float]] = {}  # DATA:ARB volatile memory: name -> -1..1
        self.blocks: list[bytes] = []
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

    def lookup(self, mnemonics: list[str]) -> Handler | None:
        """The handler of a header's full path (its mnemonics), or None: undefined."""
        for nodes, handler in self._tree:
            if _match(nodes, mnemonics):
                return handler
        return None

    def _clip(self, value: float, lo: float, hi: float) -> float:
        """`value` within [lo, hi]; -222 queued if it was not."""
        if value < lo or value > hi:
            self.status.error(-222)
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
            nargs(args, 0, 0)
            return self.state.function
        nargs(args, 1, 1)
        f = keyword(args[0], *_FUNCTIONS.values())
        if f is None:
            raise _CmdError(-224)
        self.state.function = f
        self._changed()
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
            nargs(args, 0, 1)
            if args:
                return _nr3(number(args[0], {}, minmax=FREQ_RANGE_HZ, default=1e3)[0])
            return _nr3(self.state.frequency_hz)
        nargs(args, 1, 1)
        value, _ = number(args[0], self._FREQ_UNITS, minmax=FREQ_RANGE_HZ, default=1e3)
        self.state.frequency_hz = self._clip(value, *FREQ_RANGE_HZ)
        self._changed()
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
            nargs(args, 0, 1)
            vpp = (
                number(
                    args[0],
                    {},
                    minmax=(lo, min(hi, 2 * (self._window() - abs(s.offset_v)))),
                    default=0.1,
                )[0]
                if args
                else s.vpp_v
            )
            return _nr3(self._from_vpp(vpp, s.unit))
        nargs(args, 1, 1)
        value, is_kw = number(args[0], self._amp_units(), minmax=(lo, hi), default=0.1)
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
            self.status.error(-222)
            vpp = max(room, lo)
        s.vpp_v = vpp
        self._changed()
        return None

    def _h_offset(self, args: list[str], query: bool) -> str | None:
        s = self.state
        omax = self._offset_max()
        if query:
            nargs(args, 0, 1)
            if args:
                room = self._window() - s.vpp_v / 2
                return _nr3(number(args[0], {}, minmax=(-room, room), default=0.0)[0])
            return _nr3(s.offset_v)
        nargs(args, 1, 1)
        room = self._window() - s.vpp_v / 2
        value, _ = number(
            args[0], {"": 1.0, "V": 1.0, "MV": 1e-3}, minmax=(-room, room), default=0.0
        )
        value = self._clip(value, -omax, omax)
        if abs(value) > room * (1 + 1e-12):
            if self.conflict == "refuse":
                raise _CmdError(-221)
            self.status.error(-222)
            value = math.copysign(room, value)
        s.offset_v = value
        self._changed()
        return None

    def _h_unit(self, args: list[str], query: bool) -> str | None:
        if query:
            nargs(args, 0, 0)
            return self.state.unit
        nargs(args, 1, 1)
        u = keyword(args[0], "VPP", "VRMS", "DBM")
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
            nargs(args, 0, 3)
            s = self.state
            f, a, o = 1e3, 0.1, 0.0  # DEF: 1 kHz, 100 mVpp, 0 V [C for freq/offset]
            if len(args) > 0:
                f = number(args[0], self._FREQ_UNITS, minmax=FREQ_RANGE_HZ, default=1e3)[0]
            lo, hi = self._vpp_range()
            if len(args) > 1:
                a, kw = number(
                    args[1],
                    {"": 1.0, "VPP": 1.0, "MVPP": 1e-3, "V": 1.0, "MV": 1e-3},
                    minmax=(lo, hi),
                    default=0.1,
                )
                if not kw:
                    a = self._to_vpp(a, s.unit)
            omax = self._offset_max()
            if len(args) > 2:
                o = number(
                    args[2], {"": 1.0, "V": 1.0, "MV": 1e-3}, minmax=(-omax, omax), default=0.0
                )[0]
            s.function = function
            s.frequency_hz = self._clip(f, *FREQ_RANGE_HZ)
            s.vpp_v = self._clip(a, lo, hi)
            room = self._window() - s.vpp_v / 2
            s.offset_v = self._clip(o, -room, room)  # APPLy clips the offset, -222 [C 33210]
            if self.apply_turns_output_on:
                s.output_on = True
            self._changed()
            return None

        return handler

    def _h_apply_query(self, args: list[str], query: bool) -> str | None:
        if not query:
            raise _CmdError(-113)
        nargs(args, 0, 0)
        s = self.state
        amp = self._from_vpp(s.vpp_v, s.unit)
        return f'"{s.function} {_nr3(s.frequency_hz)},{_nr3(amp)},{_nr3(s.offset_v)}"'

    def _h_output(self, args: list[str], query: bool) -> str | None:
        if query:
            nargs(args, 0, 0)
            return "1" if self.state.output_on else "0"
        nargs(args, 1, 1)
        a = args[0].upper()
        if a in ("ON", "1"):
            self.state.output_on = True
        elif a in ("OFF", "0"):
            self.state.output_on = False
        else:
            raise _CmdError(-224 if a.isalpha() else -104)
        self._changed()
        return None

    def _h_load(self, args: list[str], query: bool) -> str | None:
        s = self.state
        if query:
            nargs(args, 0, 1)
            if args:
                return _nr3(number(args[0], {}, minmax=LOAD_RANGE_OHM, default=LOAD_DEFAULT_OHM)[0])
            return _nr3(s.load_ohm)
        nargs(args, 1, 1)
        value = number(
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
        self._changed()
        return None

    def _h_error(self, args: list[str], query: bool) -> str | None:
        if not query:
            raise _CmdError(-113)
        nargs(args, 0, 0)
        return self.status.next_error()

    # -- arbitrary waveforms: the command that takes a binary block -------------------------
    ARB_POINTS = (8, 65536)  # points per waveform [A: pymeasure's reading of the 33500]

    def _block(self, arg: str) -> bytes | None:
        """The block an argument stands for (`next_message`'s placeholder), or None."""
        if len(arg) > 2 and arg[0] == arg[-1] == BLOCK_MARK and arg[1:-1].isdigit():
            return self.blocks[int(arg[1:-1])]
        return None

    def _arb_handler(self, dac: bool) -> Handler:
        """``DATA:ARB[:DAC] <name>, <block>|<v>,<v>...``: DAC counts -32767..32767 (block: int16)
        or -1..1 (block: float32), big-endian (FORM:BORD NORM) [A]; stored in volatile memory."""

        def handler(args: list[str], query: bool) -> str | None:
            if query:
                raise _CmdError(-113)
            nargs(args, 2, self.ARB_POINTS[1] + 1)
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
        nargs(args, 0, 0)
        return ",".join(f'"{n}"' for n in self.arbs) or '""'

    def _h_arb_clear(self, args: list[str], query: bool) -> str | None:
        if query:
            raise _CmdError(-113)
        nargs(args, 0, 0)
        self.arbs.clear()
        return None

    def _h_version(self, args: list[str], query: bool) -> str | None:
        if not query:
            raise _CmdError(-113)
        return "1999.0"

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
                nargs(args, 0, 1 if p.kind == "number" else 0)
                if p.kind == "bool":
                    return "1" if getattr(m, p.attr) else "0"
                if p.kind == "keyword":
                    return str(getattr(m, p.attr))
                if args:
                    return _nr3(number(args[0], {}, minmax=p.range, default=0.0)[0])
                return _nr3(getattr(m, p.attr))
            nargs(args, 1, 1)
            self._set_param(p, args[0])
            self._changed()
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
            kw = keyword(arg, *p.keywords)
            if kw is None:
                raise _CmdError(-224)
            setattr(m, p.attr, kw)
            return
        units = {u: self._MODE_UNITS[u] for u in ("", *p.units)}
        extra = {"INFinity": math.inf} if p.inf_ok else None
        value, _ = number(arg, units, minmax=p.range, default=Modes.default(p.attr), extra=extra)
        if not math.isinf(value):
            value = self._clip(value, *p.range)
        if p.attr == "limit_high_v" and value <= m.limit_low_v:
            raise _CmdError(-221)
        if p.attr == "limit_low_v" and value >= m.limit_high_v:
            raise _CmdError(-221)
        setattr(m, p.attr, value)
