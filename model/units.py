"""Unit conversions, defined once (SI inside; these only where a value leaves in another unit)."""

from __future__ import annotations

#: volume flow: m^3/s -> L/min
M3S_TO_LPM = 60_000.0
#: pressure: Pa -> MPa
PA_TO_MPA = 1e-6
#: pressure: MPa -> Pa
MPA_TO_PA = 1e6
#: length: m -> mm, m -> um
M_TO_MM = 1e3
M_TO_UM = 1e6


def m3s_to_lpm(q_m3s: float) -> float:
    """Volume flow in L/min from m^3/s."""
    return q_m3s * M3S_TO_LPM


def lpm_to_m3s(q_lpm: float) -> float:
    """Volume flow in m^3/s from L/min."""
    return q_lpm / M3S_TO_LPM
