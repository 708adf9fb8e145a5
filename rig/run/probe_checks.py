"""The commissioning probe's checks (rig/run/commissioning.py says why): pure functions of the
probe's measured and model samples to verdicts.

* flow: the meter's mean against A_L·dx_L/dt over the judged window (rig/run/flow.py);
* pressure: each transmitter's ripple (offset-free) and its rise above its rest reading against
  the model's; a pair that fits once swapped is named as a pair;
* current: i_coil's mean (its sign: the drive's bias) and its swing against the model's, i.e.
  the drive through the amplifier's gain;
* velocity: v_L's mean against d(x_L)/dt.

Where two witnesses disagree the model names the culprit: the one farther from it in ratio.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from rig.run.commissioning import (
    CAUSES,
    LOW_SIDE,
    PRESSURES,
    SWAPPED,
    WHO,
    Check,
    Series,
    Tolerances,
    _kpa,
    _lpm,
    mean_std,
)
from rig.run.flow import flow_from_displacement
from rig.run.window_stats import thinnest, weighted_mean_std

__all__ = ["Probe", "probe_checks", "SWAP_FIT"]

#: a pair of pressures is named as swapped when, swapped, each is within this many allowances of
#: the other's model (the served bench's ripple, sampled 5 times a cycle, scatters by ~50 %)
SWAP_FIT = 2.0


@dataclass(frozen=True)
class Probe:
    """What the probe's checks compare: the measured and the model's samples (on rig time),
    the rest readings, the window judged, the drive's frequency and the piston's area."""

    measured: Mapping[str, Series]
    model: Mapping[str, Series]
    rest: Mapping[str, Series]
    t0: float
    t1: float
    frequency_hz: float
    area_m2: float


def _at(model: Series | None, t: np.ndarray) -> np.ndarray:
    if model is None or len(model[0]) < 2:
        return np.full(t.shape, np.nan)
    return np.interp(t, model[0], model[1], left=np.nan, right=np.nan)


def _rise_ripple(
    p: Probe, ch: str, s: Series, tol: Tolerances
) -> tuple[float, float, float, float, float]:
    """(measured rise, measured ripple, model rise, model ripple, rest noise) of pressure
    `s` (a channel's samples, or another's: a swap is tried that way). The rise is from the
    channel's own rest reading (its zero error cancels); p_h's from the low side's (its rest
    reading may hold a pressure trapped behind the closed outlet reed: not a zero)."""
    t, v = np.asarray(s[0], float), np.asarray(s[1], float)
    sel = (t >= p.t0) & (t < p.t1) & np.isfinite(v)
    r_mean, r_sd, _ = mean_std(p.rest.get(ch))
    if ch == "p_h":
        low = [mean_std(p.rest.get(c))[0] for c in LOW_SIDE if c in p.rest]
        low = [x for x in low if math.isfinite(x)]
        r_mean = float(np.median(low)) if low else r_mean
    m = _at(p.model.get(ch), t[sel])
    if ch == "p_h" and "p_acc" in p.model and len(p.model["p_acc"][1]):
        model_rest = float(p.model["p_acc"][1][0])
    else:
        model_rest = float(p.model[ch][1][0]) if ch in p.model and len(p.model[ch][1]) else math.nan
    # over the time the samples cover, the model at the same instants and weights
    T = tol.can_period_s
    v_mean, ripple = weighted_mean_std(t[sel], v[sel], T)
    meas_rise = v_mean - r_mean
    ripple = math.sqrt(max(ripple**2 - r_sd**2, 0.0)) if math.isfinite(r_sd) else ripple
    ok = np.isfinite(m)
    m_mean, mod_ripple = weighted_mean_std(t[sel][ok], m[ok], T)
    mod_rise = m_mean - model_rest
    return meas_rise, ripple, mod_rise, mod_ripple, r_sd if math.isfinite(r_sd) else 0.0


def _pressure_check(p: Probe, ch: str, s: Series, tol: Tolerances) -> Check:
    """The ripple against the model's (offset-free: the model's allowance, the noise, the
    margin); the rise against the model's (p_h's against the low side: two transmitters'
    accuracies more, and the load the model was run with may be wrong by the trapped pressure)."""
    rise, rip, mrise, mrip, noise = _rise_ripple(p, ch, s, tol)
    k = tol.model_allowance + tol.pressure_accuracy
    allowed = k * mrip + 3 * noise + tol.pressure_margin_pa
    allowed_rise = k * abs(mrise) + 3 * noise + tol.pressure_margin_pa
    allowed_rise += tol.rest_pair_pa("p_h", "p_l") if ch == "p_h" else 0.0
    e_rip, e_rise = abs(rip - mrip), abs(rise - mrise)
    ok = (
        math.isfinite(e_rip)
        and math.isfinite(e_rise)
        and e_rip <= allowed
        and e_rise <= allowed_rise
    )
    worst = (
        e_rip / allowed
        if not math.isfinite(e_rise) or e_rip / allowed >= e_rise / allowed_rise
        else e_rise / allowed_rise
    )
    detail = (
        f"{ch} rose {_kpa(rise)} with a ripple of {_kpa(rip)} where the model predicts "
        f"{_kpa(mrise)} and {_kpa(mrip)}: the ripple {_kpa(e_rip)} off (allowed {_kpa(allowed)}), "
        f"the rise {_kpa(e_rise)} (allowed {_kpa(allowed_rise)})"
    )
    return Check(
        "pressure",
        WHO[ch],
        ok,
        worst,
        0.0,
        1.0,
        "1",
        detail,
        CAUSES["pressure"].replace("<ch>", ch),
        ch,
    )


def _pressures(p: Probe, tol: Tolerances) -> list[Check]:
    """Each pressure against the model; a pair of which one at least fails and both fit once
    swapped is named as a pair (swapped node ids or cables)."""
    chans = [ch for ch in PRESSURES if ch in p.measured and ch in p.model]
    first = {ch: _pressure_check(p, ch, p.measured[ch], tol) for ch in chans}
    out = dict(first)
    for a, b in itertools.combinations(chans, 2):
        if first[a].ok and first[b].ok:
            continue
        sa = _pressure_check(p, a, p.measured[b], tol)
        sb = _pressure_check(p, b, p.measured[a], tol)
        # swapped, they fit far better: within twice their allowance, and half as far off
        was, now = max(first[a].measured, first[b].measured), max(sa.measured, sb.measured)
        if not (now <= SWAP_FIT and now <= 0.5 * was):
            continue
        who = f"pressure transmitters {a} and {b}"
        for ch in (a, b):
            why = f"they look swapped (each fits the other's model); {first[ch].detail}"
            out[ch] = replace(
                out[ch], ok=False, instrument=who, detail=why, causes=SWAPPED.format(a=a, b=b)
            )
    return [out[ch] for ch in chans]


def _nearer_model(a: float, b: float, model: float) -> int:
    """0 if a is nearer the model than b (in ratio, signs counted), else 1."""

    def far(x: float) -> float:
        if not math.isfinite(x):
            return math.inf
        if model == 0 or not math.isfinite(model):
            return abs(x)
        r = x / model
        return math.inf if r <= 0 else abs(math.log(r))

    return 0 if far(a) <= far(b) else 1


def _flow(p: Probe, tol: Tolerances) -> Check | None:
    if "flow" not in p.measured or "x_L" not in p.measured:
        return None
    q_m, q_sd, n = mean_std(p.measured["flow"], p.t0, p.t1)
    tx, x = p.measured["x_L"]
    q_d, _ = flow_from_displacement(tx, x, p.t0, p.t1, p.frequency_hz, p.area_m2)
    q_mod = math.nan
    if "x_L" in p.model:
        q_mod, _ = flow_from_displacement(*p.model["x_L"], p.t0, p.t1, p.frequency_hz, p.area_m2)
    big = max(abs(q_m), abs(q_d)) if math.isfinite(q_m) and math.isfinite(q_d) else math.nan
    dur = max(p.t1 - p.t0, 1e-9)
    allowed = (
        tol.flow_accuracy * abs(q_m if math.isfinite(q_m) else 0.0)
        + tol.flow_zero_m3s
        + p.area_m2 * 2 * tol.position_resolution_m / dur
        + tol.probe_flow_allowance * (big if math.isfinite(big) else 0.0)
        + (3 * q_sd / math.sqrt(n) if n > 1 else 0.0)  # the polls' scatter: a pulsating flow
    )
    ok = n > 0 and math.isfinite(q_d) and abs(q_m - q_d) <= allowed
    culprit = "flow" if ok or _nearer_model(q_d, q_m, q_mod) == 0 else "x_L"
    if n == 0:
        culprit = "flow"
    ratio = q_m / q_d if q_d else math.nan
    if n == 0:
        detail = (
            f"the meter gave no valid reading in the probe, the piston's displacement gives "
            f"{_lpm(q_d)} (the model {_lpm(q_mod)})"
        )
        return Check(
            "flow", WHO["flow"], False, q_m, q_d, allowed, "m^3/s", detail, CAUSES["flow"], "flow"
        )
    detail = (
        f"the meter reads {_lpm(q_m)}, the piston's displacement gives {_lpm(q_d)} "
        f"(ratio {ratio:.3g}; the model {_lpm(q_mod)}): {_lpm(abs(q_m - q_d))} apart "
        f"(allowed {_lpm(allowed)})"
    )
    return Check(
        "flow", WHO[culprit], ok, q_m, q_d, allowed, "m^3/s", detail, CAUSES[culprit], culprit
    )


def _velocity(p: Probe, tol: Tolerances) -> Check | None:
    if "v_L" not in p.measured or "x_L" not in p.measured:
        return None
    v_m, _, n = mean_std(p.measured["v_L"], p.t0, p.t1, tol.can_period_s)
    v_d, _ = flow_from_displacement(*p.measured["x_L"], p.t0, p.t1, p.frequency_hz, 1.0)
    v_mod, _, _ = mean_std(p.model.get("v_L"), p.t0, p.t1)
    dur = max(p.t1 - p.t0, 1e-9)
    allowed = (
        (tol.velocity_allowance * max(abs(v_m), abs(v_d)) if n and math.isfinite(v_d) else 0.0)
        + 2 * tol.position_resolution_m / dur
        + 2 * tol.velocity_resolution_mps
    )
    ok = n > 0 and math.isfinite(v_d) and abs(v_m - v_d) <= allowed
    culprit = "v_L" if ok or _nearer_model(v_d, v_m, v_mod) == 0 else "x_L"
    detail = (
        f"v_L reads {v_m * 1e3:.4g} mm/s, d(x_L)/dt gives {v_d * 1e3:.4g} mm/s (the model "
        f"{v_mod * 1e3:.4g} mm/s): {abs(v_m - v_d) * 1e3:.3g} mm/s apart "
        f"(allowed {allowed * 1e3:.3g} mm/s)"
    )
    return Check(
        "velocity", WHO[culprit], ok, v_m, v_d, allowed, "m/s", detail, CAUSES[culprit], culprit
    )


def _current(p: Probe, tol: Tolerances) -> Check | None:
    if "i_coil" not in p.measured or "i_coil" not in p.model:
        return None
    t, v = np.asarray(p.measured["i_coil"][0], float), np.asarray(p.measured["i_coil"][1], float)
    sel = (t >= p.t0) & (t < p.t1) & np.isfinite(v)
    m = _at(p.model["i_coil"], t[sel])
    okm = np.isfinite(m)
    if not okm.any():
        return None
    ts = t[sel][okm]  # over the time the samples cover, the model at the same instants
    mm, ms = weighted_mean_std(ts, m[okm], tol.can_period_s)
    vm, vs = weighted_mean_std(ts, v[sel][okm], tol.can_period_s)
    # the gain measured/model from the drive's mean (its sign: the bias's) and its swing (the
    # phase between the model and the probe is not known to a fraction of a pump cycle)
    g_mean = vm / mm if mm else math.nan
    g_ac = vs / ms if ms else math.nan
    band = tol.gain_band * (1 + tol.current_accuracy)
    lo = 1 / band
    ok = all(math.isfinite(g) and lo <= g <= band for g in (g_mean, g_ac))
    sign = " (the sign is reversed)" if (g_mean < 0 or g_ac < 0) else ""
    detail = (
        f"i_coil has a mean {vm:.3g} A and a swing {vs:.3g} A rms where the drive through "
        f"the amplifier's gain gives {mm:.3g} A and {ms:.3g} A: gain {g_mean:.3g} and "
        f"{g_ac:.3g}{sign} (allowed {lo:.2f} .. {band:.2f})"
    )
    return Check(
        "current", WHO["i_coil"], ok, g_mean, 1.0, band - 1, "1", detail, CAUSES["i_coil"], "i_coil"
    )


#: the CAN channels the probe's checks read (their samples' coverage decides whether it is judged)
CAN_READ = ("x_L", "v_L", "p_ch", "p_h", "p_l", "p_acc", "i_coil")


def thin_channel(p: Probe, tol: Tolerances) -> tuple[str, float] | None:
    """(channel, fraction) of the CAN channel that covers least of the judged window, if under
    tol.min_coverage: then the probe is no verdict on the sensors (rig/run/window_stats.py)."""
    times = {ch: np.asarray(p.measured[ch][0], float) for ch in CAN_READ if ch in p.measured}
    worst = thinnest(times, p.t0, p.t1, tol.can_period_s)
    return worst if worst is not None and worst[1] < tol.min_coverage else None


def probe_checks(p: Probe, tol: Tolerances) -> list[Check]:
    """The probe's checks: flow, the pressures, the coil current, the velocity (none if a CAN
    channel covers too little of the window: `thin_channel`)."""
    if thin_channel(p, tol) is not None:
        return []
    out: list[Check] = []
    for c in (_flow(p, tol), *_pressures(p, tol), _current(p, tol), _velocity(p, tol)):
        if c is not None:
            out.append(c)
    return out
