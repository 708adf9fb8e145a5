"""The simulated 33500B's operating modes beyond the plain waveform: burst, modulation (AM, FM,
PM, FSK, PWM), sweep, voltage limits and the trigger source; their SCPI parameters (one table,
`PARAMETERS`) and their effect on the output (`output_emf`, a pure function of time).

Written from the Keysight 33500 Series Operating and Service Guide's command forms (burst:
``[SOURce[1|2]:]BURSt:STATe|MODE|NCYCles|INTernal:PERiod|PHASe``, period 1 µs .. 8000 s, default
10 ms [C: the Guide's BURSt subsystem page]; the others as the Guide names them, their ranges and
defaults [A] where not marked). Markers as in ../shared/INSTRUMENTS.md.

Choices (the manual read as the 33210A/33220A family states it [I]):
* Burst, sweep and the modulations exclude each other: switching one on switches the others off.
* ``PWM:STAT ON`` needs the PULSe function: otherwise -221 "Settings conflict" [I].
* AM (internal source): the envelope is (1 + d·m(t))/2 of the amplitude, d the depth (0..120 %),
  m the internal modulating shape (SIN|SQU|TRI|RAMP) [I: 33220 "at 0 % depth the output is half
  the amplitude"]. An external source with nothing at the modulation input: m = 0 [A].
* FM: frequency f + dev·m(t); PM: phase + dev·m(t); FSK: f and the hop frequency alternate at
  the FSK rate (half a period each); sweep: linear, start -> stop in the sweep time, repeated.
* Burst, triggered: the internal trigger runs free from rig time 0 (a burst starts at every
  multiple of the period [A]); each burst is N cycles from the burst phase; between bursts the
  output holds the level of the burst phase. N = INF: continuous from the first trigger. With a
  trigger source other than IMMediate, or in GATed mode (nothing at the rear inputs here), no
  burst ever starts [A].
* Voltage limits (``VOLT:LIM:HIGH|LOW`` in volts at the LOAD setting, default +5 / -5 V [A]):
  while on, the output is clipped to them, and ``OUTP:LOAD`` is refused with -221 ([C] §1: LOAD
  cannot be changed while limits are on). HIGH must stay above LOW: -221 otherwise [A].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Literal

import numpy as np

Kind = Literal["bool", "number", "keyword"]
EXCLUSIVE = ("burst_on", "sweep_on", "am_on", "fm_on", "pm_on", "fsk_on", "pwm_on")


@dataclass(frozen=True)
class Parameter:
    """One SCPI parameter: its header pattern (sim.py's pattern syntax), the `Modes` attribute,
    its kind, and for numbers the range (MIN/MAX) and the allowed unit suffixes, for keywords
    the manual's spellings."""

    pattern: str
    attr: str
    kind: Kind
    range: tuple[float, float] = (0.0, 0.0)
    units: tuple[str, ...] = ()
    keywords: tuple[str, ...] = ()
    inf_ok: bool = False


def _num(pattern: str, attr: str, lo: float, hi: float, *units: str, inf_ok: bool = False):
    return Parameter(pattern, attr, "number", (lo, hi), units, inf_ok=inf_ok)


_SHAPES = ("SINusoid", "SQUare", "TRIangle", "RAMP")
_HZ = ("HZ", "KHZ", "MHZ")
PARAMETERS: tuple[Parameter, ...] = (
    Parameter("?SOURce#:BURSt:STATe", "burst_on", "bool"),
    Parameter("?SOURce#:BURSt:MODE", "burst_mode", "keyword", keywords=("TRIGgered", "GATed")),
    _num("?SOURce#:BURSt:NCYCles", "burst_ncycles", 1, 1e8, inf_ok=True),
    _num("?SOURce#:BURSt:INTernal:PERiod", "burst_period_s", 1e-6, 8000, "S", "MS", "US"),
    _num("?SOURce#:BURSt:PHASe", "burst_phase_deg", -360, 360),
    Parameter("?SOURce#:AM:STATe", "am_on", "bool"),
    _num("?SOURce#:AM:DEPTh", "am_depth_pct", 0, 120, "PCT"),
    Parameter("?SOURce#:AM:SOURce", "am_source", "keyword", keywords=("INTernal", "EXTernal")),
    _num("?SOURce#:AM:INTernal:FREQuency", "am_freq_hz", 1e-6, 1e6, *_HZ),
    Parameter("?SOURce#:AM:INTernal:FUNCtion", "am_shape", "keyword", keywords=_SHAPES),
    Parameter("?SOURce#:FM:STATe", "fm_on", "bool"),
    _num("?SOURce#:FM:DEViation", "fm_dev_hz", 1e-6, 10e6, *_HZ),
    _num("?SOURce#:FM:INTernal:FREQuency", "fm_freq_hz", 1e-6, 1e6, *_HZ),
    Parameter("?SOURce#:PM:STATe", "pm_on", "bool"),
    _num("?SOURce#:PM:DEViation", "pm_dev_deg", 0, 360),
    _num("?SOURce#:PM:INTernal:FREQuency", "pm_freq_hz", 1e-6, 1e6, *_HZ),
    Parameter("?SOURce#:FSKey:STATe", "fsk_on", "bool"),
    _num("?SOURce#:FSKey:FREQuency", "fsk_freq_hz", 1e-6, 20e6, *_HZ),
    _num("?SOURce#:FSKey:INTernal:RATE", "fsk_rate_hz", 1e-3, 1e6, *_HZ),
    Parameter("?SOURce#:PWM:STATe", "pwm_on", "bool"),
    Parameter("?SOURce#:SWEep:STATe", "sweep_on", "bool"),
    _num("?SOURce#:SWEep:TIME", "sweep_time_s", 1e-3, 250e3, "S", "MS"),
    _num("?SOURce#:FREQuency:STARt", "sweep_start_hz", 1e-6, 20e6, *_HZ),
    _num("?SOURce#:FREQuency:STOP", "sweep_stop_hz", 1e-6, 20e6, *_HZ),
    Parameter("?SOURce#:VOLTage:LIMit:STATe", "limit_on", "bool"),
    _num("?SOURce#:VOLTage:LIMit:HIGH", "limit_high_v", -10, 10, "V", "MV"),
    _num("?SOURce#:VOLTage:LIMit:LOW", "limit_low_v", -10, 10, "V", "MV"),
    Parameter(
        "TRIGger#:SOURce", "trigger_source", "keyword", keywords=("IMMediate", "EXTernal", "BUS")
    ),
)


@dataclass
class Modes:
    """The modes' settings, at their *RST values [A unless the module docstring says]."""

    burst_on: bool = False
    burst_mode: str = "TRIG"
    burst_ncycles: float = 1.0
    burst_period_s: float = 0.01  # [C] default 10 ms
    burst_phase_deg: float = 0.0
    am_on: bool = False
    am_depth_pct: float = 100.0
    am_source: str = "INT"
    am_freq_hz: float = 100.0
    am_shape: str = "SIN"
    fm_on: bool = False
    fm_dev_hz: float = 100.0
    fm_freq_hz: float = 10.0
    pm_on: bool = False
    pm_dev_deg: float = 180.0
    pm_freq_hz: float = 10.0
    fsk_on: bool = False
    fsk_freq_hz: float = 100.0
    fsk_rate_hz: float = 10.0
    pwm_on: bool = False
    sweep_on: bool = False
    sweep_time_s: float = 1.0
    sweep_start_hz: float = 100.0
    sweep_stop_hz: float = 1e3
    limit_on: bool = False
    limit_high_v: float = 5.0
    limit_low_v: float = -5.0
    trigger_source: str = "IMM"

    @staticmethod
    def default(name: str) -> float:
        """The *RST value of a numeric parameter (its DEF)."""
        default = next(f.default for f in fields(Modes) if f.name == name)
        if not isinstance(default, int | float):  # a keyword one, or no default (MISSING)
            raise TypeError(f"{name}: no numeric default ({default!r})")
        return float(default)

    @property
    def any_on(self) -> bool:
        return any(getattr(self, a) for a in EXCLUSIVE)


@dataclass(frozen=True)
class Carrier:
    """The programmed waveform as EMF: frequency, Vpp, offset; `emf_factor` converts the limits
    (programmed volts at the LOAD setting) to EMF."""

    frequency_hz: float
    vpp_emf_v: float
    offset_emf_v: float
    emf_factor: float


def _shape(name: str, x: np.ndarray) -> np.ndarray:
    """A unit modulating shape (-1..1) at phase x (cycles)."""
    frac = np.mod(x, 1.0)
    if name == "SQU":
        return np.where(frac < 0.5, 1.0, -1.0)
    if name == "TRI":
        return 1.0 - 4.0 * np.abs(frac - 0.5)
    if name == "RAMP":
        return 2.0 * frac - 1.0
    return np.sin(2.0 * math.pi * x)


def _phase_rad(t: np.ndarray, c: Carrier, m: Modes) -> np.ndarray:
    """The carrier's phase under FM, PM, FSK or sweep (each starting from rig time 0)."""
    f = c.frequency_hz
    if m.fm_on:  # f + dev sin(2 pi fm t): phase 2 pi f t - (dev / fm) cos(2 pi fm t)
        return 2 * math.pi * f * t - (m.fm_dev_hz / m.fm_freq_hz) * np.cos(
            2 * math.pi * m.fm_freq_hz * t
        )
    if m.pm_on:
        return 2 * math.pi * f * t + math.radians(m.pm_dev_deg) * _shape("SIN", m.pm_freq_hz * t)
    if m.fsk_on:  # half of each rate period at f, the other half at the hop frequency
        period = 1.0 / m.fsk_rate_hz
        k, r = np.floor(t / period), np.mod(t, period)
        t_a = k * period / 2 + np.minimum(r, period / 2)
        t_b = k * period / 2 + np.maximum(r - period / 2, 0.0)
        return 2 * math.pi * (f * t_a + m.fsk_freq_hz * t_b)
    if m.sweep_on:
        tau, T = np.mod(t, m.sweep_time_s), m.sweep_time_s
        f0, f1 = m.sweep_start_hz, m.sweep_stop_hz
        return 2 * math.pi * (f0 * tau + (f1 - f0) * tau * tau / (2 * T))
    return 2 * math.pi * f * t


def output_emf(t: np.ndarray, c: Carrier, m: Modes) -> np.ndarray:
    """The generator's output EMF [V] at rig times `t` (a sine carrier) under `m`."""
    t = np.asarray(t, dtype=float)
    half = c.vpp_emf_v / 2
    if m.burst_on:
        phase0 = math.radians(m.burst_phase_deg)
        idle = np.full_like(t, c.offset_emf_v + half * math.sin(phase0))
        if m.burst_mode != "TRIG" or m.trigger_source != "IMM":
            v = idle  # no trigger or gate ever arrives
        else:
            tau = np.mod(t, m.burst_period_s)
            live = np.isinf(m.burst_ncycles) | (tau * c.frequency_hz < m.burst_ncycles)
            if np.isinf(m.burst_ncycles):
                tau = t
            v = np.where(
                live,
                c.offset_emf_v + half * np.sin(2 * math.pi * c.frequency_hz * tau + phase0),
                idle,
            )
    else:
        env = np.ones_like(t)
        if m.am_on:
            d = m.am_depth_pct / 100.0
            mod = _shape(m.am_shape, m.am_freq_hz * t) if m.am_source == "INT" else 0.0 * t
            env = (1.0 + d * mod) / 2.0
        v = c.offset_emf_v + half * env * np.sin(_phase_rad(t, c, m))
    if m.limit_on:
        v = np.clip(v, m.limit_low_v * c.emf_factor, m.limit_high_v * c.emf_factor)
    return v


def is_plain(c: Carrier, m: Modes) -> bool:
    """True when the output is the carrier's sine itself (nothing modulates or clips it)."""
    if m.any_on:
        return False
    if not m.limit_on:
        return True
    top, bottom = c.offset_emf_v + c.vpp_emf_v / 2, c.offset_emf_v - c.vpp_emf_v / 2
    return bottom >= m.limit_low_v * c.emf_factor and top <= m.limit_high_v * c.emf_factor


def highest_hz(c: Carrier, m: Modes) -> float:
    """The highest frequency in the output (for the plant's sampling step)."""
    f = c.frequency_hz
    if m.fm_on:
        f += m.fm_dev_hz
    if m.fsk_on:
        f = max(f, m.fsk_freq_hz)
    if m.sweep_on:
        f = max(m.sweep_start_hz, m.sweep_stop_hz)
    if m.am_on:
        f += m.am_freq_hz
    return f
