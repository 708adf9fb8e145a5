"""Each step result's expanded uncertainty (k = 2, the result's unit): the summary's `X_U` column
beside each result X, by the GUM's law of propagation (JCGM 100 5.1.2; docs/uncertainty.md).

Type B from the channels' budgets (drivers/uncertainty.py, as the rig file and its calibrations
give them: systematic, so not reduced by averaging); type A from the window's cycle-to-cycle
scatter. Per result:

* `flow_lpm` = A_L (x2 - x1) / (m T) (rig/run/flow.py): type A from the 2m cycle means of x_L
  about their straight line (residual s, ddof 2): u(x2 - x1) = s sqrt(2/m); type B of x1 and x2
  from the x_L budget at each, taken uncorrelated (conservative: an offset would cancel); the
  effective area's (drivers.uncertainty.AREA_L) and the window's length through the rig clock's
  rate (CLOCK). Fewer than four whole cycles: NaN (no scatter to judge).
* means (`flow_meter_lpm`, `p_h_mean_mpa`, `p_acc_mean_mpa`): type A the spread of BATCHES
  whole-cycle batch means / sqrt(BATCHES) (batches, not samples: a damped meter's readings are
  correlated); type B the budget at the mean.
* peaks (`p_ch_peak_mpa`, `p_h_peak_mpa`, `i_peak_a`): type A the standard deviation of the
  per-cycle peaks (the window's peak is one cycle's: not divided by a count); type B the budget at
  the peak.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from drivers.uncertainty import (
    AREA_L,
    CLOCK,
    K_EXPANDED,
    Budget,
    MonteCarlo,
    draw,
    draw_budget,
    law,
    monte_carlo,
)
from model.units import M3S_TO_LPM, MPA_TO_PA
from rig.run.flow import cycle_means, window_ends

__all__ = [
    "UNCERTAIN",
    "BATCHES",
    "result_uncertainties",
    "flow_u",
    "flow_terms",
    "flow_monte_carlo",
]

Window = Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]]

#: result -> (channel, scale from SI to the result's unit, kind); kind: mean, peak, abs_peak
_OF: dict[str, tuple[str, float, str]] = {
    "flow_meter_lpm": ("flow", M3S_TO_LPM, "mean"),
    "p_ch_peak_mpa": ("p_ch", 1.0 / MPA_TO_PA, "peak"),
    "p_h_peak_mpa": ("p_h", 1.0 / MPA_TO_PA, "peak"),
    "p_h_mean_mpa": ("p_h", 1.0 / MPA_TO_PA, "mean"),
    "p_acc_mean_mpa": ("p_acc", 1.0 / MPA_TO_PA, "mean"),
    "i_peak_a": ("i_coil", 1.0, "abs_peak"),
}
#: the summary's uncertainty columns (name -> units): X_U, expanded (k = 2), X's unit
UNCERTAIN: dict[str, str] = {
    "flow_lpm_U": "L/min",
    "flow_meter_lpm_U": "L/min",
    "p_ch_peak_mpa_U": "MPa",
    "p_h_peak_mpa_U": "MPa",
    "p_h_mean_mpa_U": "MPa",
    "p_acc_mean_mpa_U": "MPa",
    "i_peak_a_U": "A",
}
#: whole-cycle batches a mean's type A is judged from
BATCHES = 5


def _valid(window: Window, ch: str) -> tuple[np.ndarray, np.ndarray]:
    if ch not in window:
        return np.empty(0), np.empty(0)
    t, v, ok = window[ch]
    sel = ok.astype(bool) & np.isfinite(v)
    return np.asarray(t, float)[sel], np.asarray(v, float)[sel]


def flow_terms(
    t: np.ndarray,
    x: np.ndarray,
    t0: float,
    t1: float,
    frequency_hz: float,
    area_m2: float,
    budget: Budget,
) -> dict[str, float]:
    """The displacement flow's budget: each input's contribution c_i u_i to its standard
    uncertainty, m^3/s (module docstring): `cycle_scatter` (type A), `x_L` (its budget at both
    halves' means), `effective_area`, `clock_rate`; empty with fewer than four whole cycles."""
    c = cycle_means(t, x, t0, t1, frequency_hz)
    m = c.size // 2
    if m < 2:
        return {}
    T = 1.0 / frequency_hz
    j = np.arange(c.size)
    resid = c - np.polyval(np.polyfit(j, c, 1), j)
    s = math.sqrt(float(np.sum(resid**2)) / (c.size - 2))
    x1, x2 = float(c[:m].mean()), float(c[m:].mean())
    dx, span = x2 - x1, m * T
    u_x = law([(1.0, budget.standard_uncertainty(x1)), (1.0, budget.standard_uncertainty(x2))])
    return {
        "cycle_scatter": area_m2 / span * s * math.sqrt(2.0 / m),
        "x_L": area_m2 / span * u_x,
        "effective_area": abs(dx / span) * area_m2 * AREA_L.standard(1.0, None),
        "clock_rate": abs(area_m2 * dx / span) * CLOCK.standard(1.0, None),  # d flow/d ln span
    }


def flow_u(
    t: np.ndarray,
    x: np.ndarray,
    t0: float,
    t1: float,
    frequency_hz: float,
    area_m2: float,
    budget: Budget,
) -> float:
    """The standard uncertainty of flow_from_displacement's flow, m^3/s: the law over
    flow_terms (NaN with fewer than four whole cycles)."""
    terms = flow_terms(t, x, t0, t1, frequency_hz, area_m2, budget)
    return law([(1.0, u) for u in terms.values()]) if terms else math.nan


def flow_monte_carlo(
    t: np.ndarray,
    x: np.ndarray,
    t0: float,
    t1: float,
    frequency_hz: float,
    area_m2: float,
    budget: Budget,
    n: int = 200_000,
    seed: int = 0,
) -> MonteCarlo:
    """flow_u's propagation by Monte Carlo (JCGM 101), m^3/s: the same inputs drawn from their
    distributions (the area and the clock rectangular, each half's mean from the x_L budget's
    components plus its type A, normal with s/sqrt(m)) through flow = A (x2 - x1) / (m T)."""
    c = cycle_means(t, x, t0, t1, frequency_hz)
    m = c.size // 2
    j = np.arange(c.size)
    s = math.sqrt(float(np.sum((c - np.polyval(np.polyfit(j, c, 1), j)) ** 2)) / (c.size - 2))
    x1, x2, span = float(c[:m].mean()), float(c[m:].mean()), m / frequency_hz

    def half(xh: float):
        return lambda rng, k: xh + rng.normal(0, s / math.sqrt(m), k) + draw_budget(
            budget, xh, rng, k
        )  # fmt: skip

    inputs = {
        "A": lambda rng, k: area_m2 * (1.0 + draw(AREA_L, 1.0, None, rng, k)),
        "x1": half(x1),
        "x2": half(x2),
        "span": lambda rng, k: span * (1.0 + draw(CLOCK, 1.0, None, rng, k)),
    }
    return monte_carlo(lambda d: d["A"] * (d["x2"] - d["x1"]) / d["span"], inputs, n, seed)


def _batch_u(t: np.ndarray, v: np.ndarray, lo: float, T: float, n_cycles: int) -> float:
    """Type A of a window's mean: the spread of its whole-cycle batch means / sqrt(batches)."""
    b = min(BATCHES, n_cycles)
    if b < 2:
        return math.nan
    per = n_cycles // b
    means = []
    for k in range(b):
        sel = (t >= lo + k * per * T) & (t < lo + (k + 1) * per * T)
        if np.count_nonzero(sel):
            means.append(float(v[sel].mean()))
    if len(means) < 2:
        return math.nan
    return float(np.std(means, ddof=1)) / math.sqrt(len(means))


def _peak_u(t: np.ndarray, v: np.ndarray, lo: float, T: float, n_cycles: int) -> float:
    """Type A of a window's peak: the standard deviation of the per-cycle peaks."""
    peaks = []
    for k in range(n_cycles):
        sel = (t >= lo + k * T) & (t < lo + (k + 1) * T)
        if np.count_nonzero(sel):
            peaks.append(float(v[sel].max()))
    return float(np.std(peaks, ddof=1)) if len(peaks) >= 2 else math.nan


def _one(
    window: Window, result: str, t0: float, t1: float, f: float, budgets: Mapping[str, Budget]
) -> float:
    ch, scale, kind = _OF[result]
    t, v = _valid(window, ch)
    if t.size < 2 or f <= 0 or ch not in budgets:
        return math.nan
    lo, hi = window_ends(t, t0, t1)
    T = 1.0 / f
    n = int(math.floor((hi - lo) / T + 1e-9))
    if kind == "mean":
        x, u_a = float(v.mean()), _batch_u(t, v, lo, T, n)
    else:
        vv = np.abs(v) if kind == "abs_peak" else v
        x, u_a = float(vv.max()), _peak_u(t, vv, lo, T, n)
    u = law([(1.0, u_a), (1.0, budgets[ch].standard_uncertainty(x))])
    return K_EXPANDED * u * scale


def result_uncertainties(
    window: Window,
    t0: float,
    t1: float,
    frequency_hz: float,
    area_m2: float,
    budgets: Mapping[str, Budget],
) -> dict[str, float]:
    """The UNCERTAIN columns of one step from its measure-window samples (NaN where a result
    or its scatter cannot be judged)."""
    out = {f"{r}_U": _one(window, r, t0, t1, frequency_hz, budgets) for r in _OF}
    tx, x = _valid(window, "x_L")
    u = math.nan
    if tx.size >= 2 and frequency_hz > 0 and "x_L" in budgets:
        u = flow_u(tx, x, t0, t1, frequency_hz, area_m2, budgets["x_L"])
    out["flow_lpm_U"] = K_EXPANDED * u * M3S_TO_LPM
    return {k: out[k] for k in UNCERTAIN}


def flow_shares(flow_lpm: float, flow_lpm_U: float) -> list[tuple[str, float]]:
    """The displacement flow's budget from its summary row, largest first: each contribution's
    share of u^2 (%). The effective area's and the clock's follow from the flow alone; the rest
    is the position's (x_L's budget and the cycle-to-cycle scatter), u^2 less those two."""
    if not (math.isfinite(flow_lpm) and math.isfinite(flow_lpm_U) and flow_lpm_U > 0):
        return []
    u2 = (flow_lpm_U / K_EXPANDED) ** 2
    area = (abs(flow_lpm) * AREA_L.standard(1.0, None)) ** 2
    clock = (abs(flow_lpm) * CLOCK.standard(1.0, None)) ** 2
    shares = {
        "effective area": area,
        "x_L and cycle scatter": max(u2 - area - clock, 0.0),
        "clock": clock,
    }
    return sorted(((k, 100.0 * v / u2) for k, v in shares.items()), key=lambda kv: -kv[1])
