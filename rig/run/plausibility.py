"""The commissioning checks on every step, as plausibility monitors (no model run: the witnesses
against each other and against what the drive implies). Pure functions of a step's measure
window to verdicts; the runner records each as a summary column (1 plausible, 0 not, NaN not
judged) and acts on a failure as the rig file's `checks.<name>.each_step` says: flag (the column
and an event), warn (and a line on the terminal), trip (the run aborts, exit 3), off.

* flow: the meter's mean against A_L·dx_L/dt over whole pump cycles (the step's `flow_lpm`);
* pressure: p_l and p_acc (both on the low side) agree within two transmitters' accuracy; the
  pump's ripple is on p_h, not on p_l (a swapped pair shows it on p_l);
* current: the coil current's mean against the drive's bias through the amplifier's gain and
  the coil's static conductance K (sign and gain, when the bias drives at least 0.1 A);
* velocity: v_L's mean against d(x_L)/dt.

The tolerances are commissioning's (rig/run/commissioning.py `Tolerances`, docs/hardware.md),
with a wider current band: no model is run per step, only the static relation i = K·gain·U.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from rig.run.commissioning import CAUSES, WHO, Check, Tolerances, _kpa, _lpm
from rig.run.flow import flow_from_displacement
from rig.run.window_stats import thinnest, weighted_mean_std

__all__ = ["StepDrive", "step_checks", "thin_channel", "RESULT_COLUMNS", "columns", "NAMES"]

NAMES = ("flow", "pressure", "current", "velocity")
#: the CAN channels the checks read (their samples' coverage decides whether a window is judged)
CAN_READ = ("x_L", "v_L", "p_h", "p_l", "p_acc", "i_coil")

#: the summary's plausibility columns (1 plausible, 0 not, NaN not judged)
RESULT_COLUMNS: dict[str, str] = {
    f"plausible_{n}": "1" for n in ("flow", "pressure", "current", "velocity")
}

CURRENT_BAND = 2.0  # [A] measured/expected mean current within 1/2 .. 2 (K is the model's)

Window = tuple[np.ndarray, np.ndarray, np.ndarray]  # (t, value, valid)


@dataclass(frozen=True)
class StepDrive:
    frequency_hz: float
    offset_v: float
    gain: float
    conductance_a_per_v: float  # the model's K: coil current per volt at the coil, static


def _valid(w: Mapping[str, Window], ch: str) -> tuple[np.ndarray, np.ndarray]:
    if ch not in w:
        return np.empty(0), np.empty(0)
    t, v, ok = w[ch]
    sel = np.asarray(ok, bool) & np.isfinite(v)
    return np.asarray(t)[sel], np.asarray(v, float)[sel]


def _flow(
    w: Mapping[str, Window], t0: float, t1: float, d: StepDrive, area: float, tol: Tolerances
) -> Check | None:
    tf, q = _valid(w, "flow")
    tx, x = _valid(w, "x_L")
    if not q.size or tx.size < 2:
        return None
    q_m, q_sd = weighted_mean_std(tf, q)
    # the polls (15 Hz) of a flow pulsating at the pump's frequency alias: their scatter widens
    # the tolerance (at 25 Hz after 400 Hz the meter read 17 % above the displacement)
    scatter = 3 * q_sd / math.sqrt(q.size) if q.size > 1 else 0.0
    q_d, _ = flow_from_displacement(tx, x, t0, t1, d.frequency_hz, area)
    if not math.isfinite(q_d):
        return None
    allowed = (
        tol.flow_accuracy * abs(q_m)
        + tol.flow_zero_m3s
        + area * 2 * tol.position_resolution_m / max(t1 - t0, 1e-9)
        + tol.probe_flow_allowance * max(abs(q_m), abs(q_d))
        + scatter
    )
    ok = abs(q_m - q_d) <= allowed
    detail = f"the meter reads {_lpm(q_m)}, the displacement gives {_lpm(q_d)} (allowed ±{_lpm(allowed)})"
    return Check(
        "flow", WHO["flow"], ok, q_m, q_d, allowed, "m^3/s", detail, CAUSES["flow"], "flow"
    )


def _pressure(w: Mapping[str, Window], tol: Tolerances) -> Check | None:
    tl, pl = _valid(w, "p_l")
    ta, pa = _valid(w, "p_acc")
    th, ph = _valid(w, "p_h")
    if not (pl.size and pa.size and ph.size):
        return None
    (m_l, rip_l), (m_a, _), (_, rip_h) = (
        weighted_mean_std(t, v, tol.can_period_s) for t, v in ((tl, pl), (ta, pa), (th, ph))
    )
    gap = m_l - m_a
    allowed_gap = tol.rest_pair_pa("p_l", "p_acc")
    allowed_rip = tol.pressure_margin_pa  # p_l's ripple (~0.2 kPa in the model) never above p_h's
    ok = abs(gap) <= allowed_gap and rip_l <= rip_h + allowed_rip
    if rip_l > rip_h + allowed_rip:
        who, detail = (
            "pressure transmitters p_h and p_l",
            f"the pump's ripple is on p_l ({_kpa(rip_l)} rms) and not on p_h ({_kpa(rip_h)}): "
            "they look swapped",
        )
        causes = "swapped node ids (pressure.nodes.p_h and .p_l) or swapped cables"
    else:
        who = WHO["p_l"]
        detail = (
            f"p_l reads {_kpa(gap)} from p_acc, both on the low side (allowed ±{_kpa(allowed_gap)})"
        )
        causes = CAUSES["pressure"].replace("<ch>", "p_l or p_acc")
    return Check("pressure", who, ok, gap, 0.0, allowed_gap, "Pa", detail, causes, "p_l")


def _current(w: Mapping[str, Window], d: StepDrive, tol: Tolerances) -> Check | None:
    ti, i = _valid(w, "i_coil")
    expected = d.conductance_a_per_v * d.gain * d.offset_v
    if not i.size or abs(expected) < 0.1:
        return None
    i_m = weighted_mean_std(ti, i, tol.can_period_s)[0]
    g = i_m / expected
    ok = 1 / CURRENT_BAND <= g <= CURRENT_BAND
    sign = " (the sign is reversed)" if g < 0 else ""
    detail = (
        f"the coil current's mean {i_m:.3g} A where the bias gives {expected:.3g} A: "
        f"gain {g:.3g}{sign} (allowed {1 / CURRENT_BAND:.2g} .. {CURRENT_BAND:.2g})"
    )
    return Check(
        "current",
        WHO["i_coil"],
        ok,
        g,
        1.0,
        CURRENT_BAND - 1,
        "1",
        detail,
        CAUSES["i_coil"],
        "i_coil",
    )


def _velocity(
    w: Mapping[str, Window], t0: float, t1: float, d: StepDrive, tol: Tolerances
) -> Check | None:
    tv, v = _valid(w, "v_L")
    tx, x = _valid(w, "x_L")
    if not v.size or tx.size < 2:
        return None
    v_m = weighted_mean_std(tv, v, tol.can_period_s)[0]
    v_d, _ = flow_from_displacement(tx, x, t0, t1, d.frequency_hz, 1.0)
    if not math.isfinite(v_d):
        return None
    allowed = (
        tol.velocity_allowance * max(abs(v_m), abs(v_d))
        + 2 * tol.position_resolution_m / max(t1 - t0, 1e-9)
        + 2 * tol.velocity_resolution_mps
    )
    ok = abs(v_m - v_d) <= allowed
    detail = f"v_L reads {v_m * 1e3:.4g} mm/s, d(x_L)/dt gives {v_d * 1e3:.4g} mm/s (allowed ±{allowed * 1e3:.3g} mm/s)"
    who = "position sensor (x_L or v_L)"
    return Check("velocity", who, ok, v_m, v_d, allowed, "m/s", detail, CAUSES["x_L"], "x_L")


def thin_channel(
    w: Mapping[str, Window], t0: float, t1: float, tol: Tolerances
) -> tuple[str, float] | None:
    """(channel, the fraction covered) of the CAN channel whose valid samples cover least of
    [t0, t1), if that is under tol.min_coverage (SYNC slots skipped: a machine short of CPU, a
    bus that lost frames); None if every one read here covers enough. Its samples are right
    where they are, but a mean over 0.5 ms of a 0.3 s window (seen at load 16) is no result."""
    times = {ch: _valid(w, ch)[0] for ch in CAN_READ if ch in w}
    worst = thinnest(times, t0, t1, tol.can_period_s)
    return worst if worst is not None and worst[1] < tol.min_coverage else None


def step_checks(
    w: Mapping[str, Window], t0: float, t1: float, d: StepDrive, area_m2: float, tol: Tolerances
) -> list[Check]:
    """The per-step checks that can be judged on this window (a check without its channels, or
    a current check at a bias too small to judge, is left out; none on a window a CAN channel
    covers too little of: `thin_channel`)."""
    if thin_channel(w, t0, t1, tol) is not None:
        return []
    out = (
        _flow(w, t0, t1, d, area_m2, tol),
        _pressure(w, tol),
        _current(w, d, tol),
        _velocity(w, t0, t1, d, tol),
    )
    return [c for c in out if c is not None]


def columns(checks: list[Check], off: set[str]) -> dict[str, float]:
    """The summary's columns: 1 / 0 per judged check, NaN for one not judged or off."""
    got = {c.name: c for c in checks if c.name not in off}
    return {
        f"plausible_{n}": (float(got[n].ok) if n in got else math.nan)
        for n in ("flow", "pressure", "current", "velocity")
    }
