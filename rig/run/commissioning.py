"""Commissioning checks: does the rig read what it measures? Pure functions of sample arrays to
verdicts (the runner's probe, rig/run/probe.py, gathers the samples and acts on the verdicts).

The rig measures most things twice, and the model predicts them all; a wrong byte order, two
node ids swapped, a calibration off by ten, a unit or a sign wrong, each makes two witnesses
disagree far beyond the instruments' accuracy:

* at rest (drive off, `rest_checks`): the four pressures read the same accumulator pressure (p_h
  up to the load's weight above: it holds the load), the piston is still, the coil current near
  zero;
* in a short low-level probe (rig/run/probe_checks.py): the flow meter against the displacement flow
  A_L·dx_L/dt, each pressure's rise above its rest reading and its ripple against the model's,
  the coil current's mean and ripple against the model's (the drive through the amplifier's gain:
  sign and gain), the velocity v_L against d(x_L)/dt.

When two witnesses disagree, the model says which one is wrong (the one farther from it), so the
verdict names an instrument. The tolerances (`Tolerances`) come from the instruments' data
(docs/hardware.md, "Commissioning checks"); what no data sheet gives is marked [A] there.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from drivers.bench.rigfile import CHECK_NAMES
from rig.run.window_stats import weighted_mean_std


__all__ = [
    "CHECKS",
    "Check",
    "Tolerances",
    "Series",
    "rest_checks",
    "first_failure",
    "mean_std",
    "rest_load_kg",
    "WHO",
    "CAUSES",
    "SWAPPED",
    "PRESSURES",
    "LOW_SIDE",
]

#: every commissioning check, in the order they run (the rig file's `checks.<name>`: one list)
CHECKS = CHECK_NAMES

Series = tuple[np.ndarray, np.ndarray]  #: one channel's valid samples: (t [s], value [SI])

G = 9.80665
PRESSURES = ("p_ch", "p_h", "p_l", "p_acc")
LOW_SIDE = ("p_ch", "p_l", "p_acc")  # at rest all at the accumulator's pressure

WHO = {
    "p_ch": "pressure transmitter p_ch",
    "p_h": "pressure transmitter p_h",
    "p_l": "pressure transmitter p_l",
    "p_acc": "pressure transmitter p_acc",
    "x_L": "position sensor (x_L)",
    "v_L": "position sensor (v_L)",
    "i_coil": "current monitor (i_coil)",
    "flow": "flow meter",
}

SWAPPED = "swapped node ids (pressure.nodes.{a} and .{b}) or swapped cables"

CAUSES = {
    "pressure": "calibration (calibration.<ch> scale/offset), a transmitter of another range or "
    "unit, swapped node ids (pressure.nodes) or cables",
    "flow": "byte order (flowmeter.byte_order), the register map's unit or address "
    "(flowmeter.registers), the meter's damping longer than the probe",
    "x_L": "the position's resolution (0x6005:01, calibration.x_L), the model's piston area A_L",
    "v_L": "the velocity's resolution (0x6005:02, calibration.v_L)",
    "i_coil": "the monitor's sign (wiring polarity, calibration.i_coil), its scale "
    "(current_monitor.amps_per_volt, volts_per_count), the amplifier's gain setting",
    "rest_position": "the piston drifting (a leak, a load not held), or x_L's calibration",
    "rest_current": "the amplifier not in standby, the monitor's offset or scale",
}


@dataclass(frozen=True)
class Tolerances:
    """The instruments' data the checks are judged by (docs/hardware.md lists their sources).

    pressure_accuracy: of span, each transmitter (DST P92C, D-20-9: ±0.5 % FS [A]); span_pa:
    each transmitter's span (its rig-file `range_mpa`, else 10 MPa [A]). flow_accuracy: of reading
    (Promass 83: ±0.20 % o.r. volume flow, repeatability ±0.10 %), flow_zero_m3s: its zero
    stability [A]. position_resolution_m / velocity_resolution_mps: the position sensor's
    steps (0x6005). current_accuracy / current_zero_a: the amplifier's monitor and the
    analog-input module [A]. The allowances [A]: what a one-second probe and the model add."""

    pressure_accuracy: float = 0.005
    span_pa: Mapping[str, float] = field(default_factory=dict)
    pressure_margin_pa: float = 10e3  # [A] beyond accuracy: noise, the fluid's head
    flow_accuracy: float = 0.002
    flow_zero_m3s: float = 0.01 / 60e3  # [A] 0.01 L/min
    position_resolution_m: float = 1e-6
    velocity_resolution_mps: float = 1e-4
    current_accuracy: float = 0.02  # [A]
    current_zero_a: float = 0.05  # [A]
    model_allowance: float = 0.3  # [A] of the model's predicted rise/ripple
    probe_flow_allowance: float = 0.10  # [A] a short window of a pulsating flow, ~6 meter polls
    velocity_allowance: float = 0.05  # [A] v_L's own filter against the difference quotient
    gain_band: float = 1.3  # [A] measured/model current gain within [1/band, band]
    still_mps: float = 0.5e-3  # [A] a piston "still" at rest: slower than this
    can_period_s: float = 1e-3  # the CAN sensors' sample schedule: the SYNC's (can.sync_hz)
    min_coverage: float = 0.5  # [A] a window is judged if its CAN samples cover this much of it

    def span(self, ch: str) -> float:
        return float(self.span_pa.get(ch, 10e6))

    def rest_pair_pa(self, a: str, b: str, noise_pa: float = 0.0) -> float:
        """Two transmitters reading one pressure differ by at most their accuracies, the
        margin and the noise of their means."""
        acc = self.pressure_accuracy * (self.span(a) + self.span(b))
        return acc + self.pressure_margin_pa + 3 * noise_pa


@dataclass(frozen=True)
class Check:
    """One check's verdict: what disagreed with what, by how much, and the likely causes."""

    name: str  # one of CHECKS
    instrument: str  # the instrument named (the one the model says is wrong)
    ok: bool
    measured: float
    expected: float
    tolerance: float
    units: str
    detail: str
    causes: str = ""
    channel: str = ""

    @property
    def deviation(self) -> float:
        return abs(self.measured - self.expected)

    def line(self) -> str:
        """The one line a refused run ends with."""
        tail = f"; likely causes: {self.causes}" if self.causes and not self.ok else ""
        return f"commissioning check {self.name}: {self.instrument}: {self.detail}{tail}"


def mean_std(
    s: Series | None, t0: float = -math.inf, t1: float = math.inf, period_s: float | None = None
) -> tuple[float, float, int]:
    """(mean, standard deviation, samples) of a series' finite values in [t0, t1), over the time
    they cover (rig/run/window_stats.py: a burst of samples crowded together is not weighed as
    many periods)."""
    if s is None:
        return math.nan, math.nan, 0
    t, v = np.asarray(s[0], float), np.asarray(s[1], float)
    sel = (t >= t0) & (t < t1) & np.isfinite(v)
    n = int(np.count_nonzero(sel))
    if n == 0:
        return math.nan, math.nan, 0
    m, sd = weighted_mean_std(t[sel], v[sel], period_s)
    return m, sd, n


def _mpa(x: float) -> str:
    return f"{x / 1e6:.3f} MPa"


def _kpa(x: float) -> str:
    return f"{x / 1e3:.1f} kPa"


def _lpm(x: float) -> str:
    return f"{x * 60e3:.4g} L/min"


# ---------------------------------------------------------------------------------- at rest
def _rest_pressures(rest: Mapping[str, Series], tol: Tolerances, load_pa: float) -> list[Check]:
    """The low side's transmitters within their accuracies of their median; p_h between it and
    `load_pa` (the heaviest load's weight on the piston) above it."""
    out: list[Check] = []
    means = {ch: mean_std(rest.get(ch)) for ch in PRESSURES if ch in rest}
    low = [ch for ch in LOW_SIDE if ch in means and means[ch][2]]
    if not low:
        return out
    ref = float(np.median([means[ch][0] for ch in low]))
    for ch in [*low, *(["p_h"] if "p_h" in means and means["p_h"][2] else [])]:
        m, sd, n = means[ch]
        others = [o for o in low if o != ch] or low
        t = tol.rest_pair_pa(ch, others[0], sd / math.sqrt(max(n, 1)))
        d = m - ref
        hi = t + (load_pa if ch == "p_h" else 0.0)
        who = ", ".join(o for o in low if o != ch) or "the low side"
        if ch == "p_h":
            detail = (
                f"p_h reads {_mpa(m)} at rest, the low side ({who}) {_mpa(ref)}: "
                f"{_kpa(d)} above it (allowed {_kpa(-t)} .. {_kpa(hi)}: the load's weight)"
            )
        else:
            detail = (
                f"{ch} reads {_mpa(m)} at rest where {who} read {_mpa(ref)}: "
                f"{_kpa(d)} apart (allowed ±{_kpa(t)})"
            )
        cause = CAUSES["pressure"].replace("<ch>", ch)
        out.append(
            Check("rest_pressure", WHO[ch], -t <= d <= hi, m, ref, t, "Pa", detail, cause, ch)
        )
    return out


def _rest_position(rest: Mapping[str, Series], tol: Tolerances) -> list[Check]:
    if "x_L" not in rest or len(rest["x_L"][0]) < 2:
        return []
    t, x = rest["x_L"]
    dur = float(t[-1] - t[0])
    k = max(1, len(t) // 5)
    v = (float(np.mean(x[-k:])) - float(np.mean(x[:k]))) / max(dur * 0.8, 1e-9)
    allowed = tol.still_mps + 4 * tol.position_resolution_m / max(dur, 1e-9)
    detail = (
        f"the piston moves at {v * 1e3:.3g} mm/s with the drive off "
        f"(still: below {allowed * 1e3:.3g} mm/s)"
    )
    c = CAUSES["rest_position"]
    return [
        Check(
            "rest_position", WHO["x_L"], abs(v) <= allowed, v, 0.0, allowed, "m/s", detail, c, "x_L"
        )
    ]


def _rest_current(rest: Mapping[str, Series], tol: Tolerances) -> list[Check]:
    m, sd, n = mean_std(rest.get("i_coil"))
    if not n:
        return []
    allowed = tol.current_zero_a + 3 * sd / math.sqrt(n)
    detail = f"the coil current is {m:.3g} A with the drive off (allowed ±{allowed:.3g} A)"
    c = CAUSES["rest_current"]
    return [
        Check(
            "rest_current",
            WHO["i_coil"],
            abs(m) <= allowed,
            m,
            0.0,
            allowed,
            "A",
            detail,
            c,
            "i_coil",
        )
    ]


def rest_checks(
    rest: Mapping[str, Series],
    tol: Tolerances,
    max_load_kg: float,
    area_m2: float,
    piston_kg: float,
) -> list[Check]:
    """Drive off: the pressures agree (p_h between the low side and the load's weight above it),
    the piston is still, the coil current near zero."""
    load_pa = (max_load_kg + piston_kg) * G / area_m2
    return [
        *_rest_pressures(rest, tol, load_pa),
        *_rest_position(rest, tol),
        *_rest_current(rest, tol),
    ]


def rest_load_kg(
    rest: Mapping[str, Series], area_m2: float, piston_kg: float, max_kg: float
) -> float:
    """The load the piston holds, from p_h's rest reading above the low side's (0..max_kg)."""
    if "p_h" not in rest:
        return 0.0
    low = [mean_std(rest[ch])[0] for ch in LOW_SIDE if ch in rest]
    low = [x for x in low if math.isfinite(x)]
    ph = mean_std(rest["p_h"])[0]
    if not low or not math.isfinite(ph):
        return 0.0
    kg = (ph - float(np.median(low))) * area_m2 / G - piston_kg
    return float(min(max(kg, 0.0), max_kg))


def first_failure(checks: list[Check]) -> Check | None:
    """The failed check a refusal names: the one farthest outside its tolerance, in units of
    it (a swapped pair's both lines are one finding)."""
    bad = [c for c in checks if not c.ok]
    if not bad:
        return None

    def how_far(c: Check) -> float:
        if c.name == "pressure":  # measured: the worst deviation in units of its allowance
            return c.measured
        if c.units == "1":  # a gain: how far outside its band, as a ratio
            g = c.measured
            return (
                math.inf
                if not math.isfinite(g) or g <= 0
                else abs(math.log(g)) / math.log(1 + c.tolerance)
            )
        return c.deviation / c.tolerance if c.tolerance > 0 else math.inf

    return max(bad, key=how_far)
