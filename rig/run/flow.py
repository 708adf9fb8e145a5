"""The flow measured from the cylinder piston's displacement: one definition for the runner's
step results and for the twin's measured-against-model comparison (applied to the measured and to
the model's x_L alike), so `flow_lpm`, `flow_model_lpm` and `flow_error_pct` agree.

flow = A_L (mean x over the second half - mean x over the first half) / (m / f), over the 2m
whole pump cycles of the window (sensor noise and the pulsation within a cycle average out); the
slope of a least-squares line with fewer than two cycles.
"""

from __future__ import annotations

import math

import numpy as np


def _at(t: np.ndarray, x: np.ndarray, a: float) -> float:
    """x at time a: linear interpolation, or the line through the two end samples beyond them."""
    if a < t[0]:
        return float(x[0] + (a - t[0]) * (x[1] - x[0]) / (t[1] - t[0]))
    if a > t[-1]:
        return float(x[-1] + (a - t[-1]) * (x[-1] - x[-2]) / (t[-1] - t[-2]))
    return float(np.interp(a, t, x))


def _interp_mean(t: np.ndarray, x: np.ndarray, a: float, b: float) -> float:
    """Mean over [a, b] of the linear interpolation of (t, x) (t increasing)."""
    if b <= a or t.size < 2:
        return math.nan
    inside = (t > a) & (t < b)
    tt = np.concatenate(([a], t[inside], [b]))
    xx = np.concatenate(([_at(t, x, a)], x[inside], [_at(t, x, b)]))
    return float(np.sum(0.5 * (xx[1:] + xx[:-1]) * np.diff(tt)) / (b - a))


def window_ends(t: np.ndarray, t0: float, t1: float) -> tuple[float, float]:
    """The window's ends, where the data reach them to within a sample interval (the samples are
    taken on the rig's grid, not at t0 and t1: the last one before t1 may be up to dt early)."""
    dt = float(t[-1] - t[0]) / (t.size - 1)
    lo = t0 if t[0] - t0 <= 1.01 * dt else float(t[0])
    hi = t1 if t1 - t[-1] <= 1.01 * dt else float(t[-1])
    return lo, hi


def cycle_means(
    t: np.ndarray, x: np.ndarray, t0: float, t1: float, frequency_hz: float
) -> np.ndarray:
    """The mean of x over each of the 2m whole pump cycles flow_from_displacement uses (the same
    cut of the window), in order; empty with fewer than two cycles."""
    t, x = np.asarray(t, float), np.asarray(x, float)
    ok = np.isfinite(x) & np.isfinite(t)
    t, x = t[ok], x[ok]
    if t.size < 2 or frequency_hz <= 0:
        return np.empty(0)
    lo, hi = window_ends(t, t0, t1)
    T = 1.0 / frequency_hz
    m = int(math.floor((hi - lo) / T + 1e-9)) // 2
    return np.array([_interp_mean(t, x, lo + j * T, lo + (j + 1) * T) for j in range(2 * m)])


def flow_from_displacement(
    t: np.ndarray, x: np.ndarray, t0: float, t1: float, frequency_hz: float, area_m2: float
) -> tuple[float, int]:
    """(mean flow m^3/s, whole cycles used) from displacement samples in [t0, t1). See the
    module docstring: the difference of the means of two halves of whole pump cycles."""
    t = np.asarray(t, float)
    x = np.asarray(x, float)
    ok = np.isfinite(x) & np.isfinite(t)
    t, x = t[ok], x[ok]
    if t.size < 2:
        return math.nan, 0
    lo, hi = window_ends(t, t0, t1)
    if frequency_hz > 0:
        T = 1.0 / frequency_hz
        n = int(math.floor((hi - lo) / T + 1e-9))
        m = n // 2
        if m >= 1:
            a = lo
            mid = a + m * T
            b = a + 2 * m * T
            x1 = _interp_mean(t, x, a, mid)
            x2 = _interp_mean(t, x, mid, b)
            return area_m2 * (x2 - x1) / (m * T), 2 * m
    sel = (t >= lo) & (t <= hi)
    if np.count_nonzero(sel) < 2:
        return math.nan, 0
    slope = np.polyfit(t[sel] - t[sel][0], x[sel], 1)[0]
    return area_m2 * float(slope), 0
