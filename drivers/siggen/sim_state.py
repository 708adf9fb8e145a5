"""The simulated 33500B's ranges (from the manual) and its waveform settings, the state *RST
restores."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from drivers.siggen.sim_modes import Carrier, Modes, highest_hz, output_emf

VOLTAGE_WINDOW_V = 10.0  # EMF window: |offset| + Vpp/2 <= 10 V (into high Z) [C]


FREQ_RANGE_HZ = (1e-6, 20e6)  # 33511B sine [A: from the data sheet's family figure]


VPP_EMF_MIN_V = 2e-3  # 1 mVpp into 50 Ω = 2 mVpp EMF


LOAD_RANGE_OHM = (1.0, 10e3)  # [C] §1


LOAD_DEFAULT_OHM = 50.0  # [C] §1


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


def reset_to_defaults(settings: _State | Modes) -> None:
    """Every field of `settings` back to its default (*RST), in place: whoever holds the object
    (the simulator and its command handlers) sees the reset."""
    fresh = type(settings)()
    for f in fields(settings):
        setattr(settings, f.name, getattr(fresh, f.name))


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

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return self.k * output_emf(t, self.carrier, self.modes)
