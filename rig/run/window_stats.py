"""Statistics of a window of samples that are not evenly spaced in time.

A CAN SYNC producer that woke late catches up by sending the missed SYNCs a fraction of a period
apart (drivers/canopen/sync.py), and a stall longer than that skips slots: a window then holds
bursts of samples crowded into a few milliseconds and gaps with none. A plain sample mean gives a
burst the weight of as many periods as it has samples, all at one phase of the pump's cycle; at
load (a 50 ms stall caught up in 0.3 ms) that moved v_L's mean 9 % off d(x_L)/dt and refused
a good rig. Here each sample stands for the time to the next one, counted up to 1.5 x the window's
nominal interval: a burst shares one instant, a gap is time nobody sampled (not more weight for the
sample before it), evenly spaced samples weigh the same (the plain mean and deviation). The
nominal interval is the upper quartile of the intervals, not their median: bursts fill the lower
ones (258 of 405 intervals in one window at load 9, which made the median 0.2 ms and counted
every regular 1 ms interval as a gap), and a gap is one interval however long.
"""

from __future__ import annotations

import math

import numpy as np

#: an interval longer than this many median intervals is a gap: counted as this many
GAP_FACTOR = 1.5


def nominal_interval(dt: np.ndarray) -> float:
    """The samples' regular interval: the upper quartile of the intervals `dt` (see above)."""
    return float(np.percentile(dt, 75)) if dt.size else math.nan


def time_weights(t: np.ndarray, period_s: float | None = None) -> np.ndarray:
    """Each sample's weight: the time to the next sample, at most GAP_FACTOR x the nominal
    interval (`period_s`, the samples' schedule, e.g. the CAN SYNC period; None: estimated,
    `nominal_interval`; the last sample: the nominal interval). All ones for fewer than two
    samples or samples all at one instant."""
    t = np.asarray(t, float)
    if t.size < 2:
        return np.ones(t.size)
    dt = np.diff(t)
    nominal = nominal_interval(dt) if period_s is None else float(period_s)
    if not nominal > 0:
        return np.ones(t.size)
    w = np.empty(t.size)
    w[:-1] = np.clip(dt, 0.0, GAP_FACTOR * nominal)
    w[-1] = nominal
    return w


def weighted_mean_std(
    t: np.ndarray, v: np.ndarray, period_s: float | None = None
) -> tuple[float, float]:
    """(mean, standard deviation) of v over the time its samples cover (`time_weights`);
    (nan, nan) without samples. t and v: the same length, v finite."""
    v = np.asarray(v, float)
    if v.size == 0:
        return math.nan, math.nan
    w = time_weights(t, period_s)
    m = float(np.average(v, weights=w))
    return m, float(math.sqrt(np.average((v - m) ** 2, weights=w)))


def coverage(t: np.ndarray, t0: float, t1: float, period_s: float) -> float:
    """The fraction of [t0, t1) that samples at `t` (inside it) cover, each for the time to the
    next one up to GAP_FACTOR x `period_s` (the last: to t1, as far): 1 for a full schedule,
    0.002 for a window whose samples all came in one 0.5 ms burst (seen at load 16)."""
    t = np.asarray(t, float)
    t = t[(t >= t0) & (t < t1)]
    if t.size == 0 or not t1 > t0:
        return 0.0
    reach = GAP_FACTOR * period_s
    covered = float(np.clip(np.diff(t), 0.0, reach).sum()) + min(t1 - t[-1], reach)
    covered += min(t[0] - t0, reach)  # the schedule's first slot may fall just after t0
    return min(covered / (t1 - t0), 1.0)


def thinnest(
    times: dict[str, np.ndarray], t0: float, t1: float, period_s: float
) -> tuple[str, float] | None:
    """(name, coverage) of the channel (name -> its valid samples' times) that covers least
    of [t0, t1); None without channels."""
    got = [(name, coverage(t, t0, t1, period_s)) for name, t in times.items()]
    return min(got, key=lambda x: x[1]) if got else None
