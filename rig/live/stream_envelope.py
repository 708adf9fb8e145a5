"""The rate of the rerun stream: every series sent in full, or as its min/max envelope.

At a rate of HZ bins a second, rig time is cut into bins of 1/HZ s (aligned on t = 0, so the
bins do not depend on how the samples came in blocks or batches); of each bin's valid samples
the stream sends only the smallest and the largest, each at its own sample time (one point when
they are the same sample). So no spike is hidden: every sample lies between its bin's two points,
and the extremes are real samples, at their own times. A series gets at most 2 x HZ points a
second whatever its sample rate (a slower channel, e.g. the flow meter's, keeps its samples:
one per bin). The HDF5 session keeps every sample; this is the view's rate only.

    env = Envelope(bin_s=1 / 20)       # one per entity
    t, v = env.push(t_s, values)       # the closed bins' points; the open bin is held back
    t, v = env.flush()                 # at the end: the open bin's points
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "DEFAULT_RATE_HZ",
    "MAX_RATE_HZ",
    "MIN_RATE_HZ",
    "Envelope",
    "check_rate",
    "envelope",
    "parse_rate",
]

#: the stream's default rate (bins a second): 20 -> at most 40 points a second per series; a
#: paced sweep_200Hz's saved stream: 29 kB per second of rig time, 417 kB at full rate
#: (benchmarks/stream_size.py, docs/rerun.md)
DEFAULT_RATE_HZ = 20.0
#: the rates allowed (`--rerun-rate`): from 1 bin a second to 1000 (the rig's 1 kHz)
MIN_RATE_HZ, MAX_RATE_HZ = 1.0, 1000.0


def parse_rate(text: str) -> float | None:
    """A `--rerun-rate` value: "full" -> None (every sample), else the rate in Hz, a number from
    MIN_RATE_HZ to MAX_RATE_HZ. ValueError, saying the allowed values, otherwise."""
    s = str(text).strip().lower()
    if s == "full":
        return None
    try:
        hz = float(s)
    except ValueError:
        hz = math.nan
    if not (MIN_RATE_HZ <= hz <= MAX_RATE_HZ):
        raise ValueError(
            f"must be 'full' or a rate in Hz from {MIN_RATE_HZ:g} to {MAX_RATE_HZ:g}, not {text!r}"
        )
    return hz


def check_rate(rate_hz: float | None) -> float | None:
    """A stream's rate_hz: None (every sample) or a number > 0, as a float; ValueError else."""
    if rate_hz is None:
        return None
    if not float(rate_hz) > 0:
        raise ValueError(f"rate_hz must be > 0 or None (every sample), not {rate_hz!r}")
    return float(rate_hz)


def envelope(t: np.ndarray, v: np.ndarray, bin_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The min/max envelope of samples (t, v) (finite, t in seconds, in time order) in bins of
    `bin_s` seconds aligned on t = 0: per bin its smallest and its largest sample (the first of
    equal smallest, the last of equal largest), each at its own time, in time order; one point
    when a bin's min and max are the same sample."""
    if t.size == 0:
        return t, v
    k = np.floor(t / bin_s).astype(np.int64)
    order = np.lexsort((v, k))  # by bin, then by value (stable: ties in time order)
    ks = k[order]
    first = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    last = np.r_[first[1:] - 1, ks.size - 1]
    idx = np.unique(np.concatenate([order[first], order[last]]))  # sorted: time order
    return t[idx], v[idx]


class Envelope:
    """The envelope of one series as its samples arrive (`envelope`, bins of `bin_s`). The bin
    the newest sample is in may still get samples: it is held back until a later sample lies
    beyond it (or `flush`). Samples older than a bin already sent make points of their own
    (their bin's envelope then has more than two points: still every extreme)."""

    def __init__(self, bin_s: float) -> None:
        if not bin_s > 0:
            raise ValueError(f"bin_s must be > 0, not {bin_s!r}")
        self.bin_s = float(bin_s)
        self._t = np.empty(0)
        self._v = np.empty(0)

    @property
    def held(self) -> int:
        """Samples held back (the open bin's)."""
        return int(self._t.size)

    def push(self, t: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Take samples (finite, seconds); the points of the bins now closed."""
        t = np.concatenate([self._t, np.asarray(t, dtype=np.float64)])
        v = np.concatenate([self._v, np.asarray(v, dtype=np.float64)])
        if t.size > 1 and np.any(t[1:] < t[:-1]):
            o = np.argsort(t, kind="stable")
            t, v = t[o], v[o]
        if t.size == 0:
            return t, v
        k = np.floor(t / self.bin_s)  # non-decreasing, as t is
        cut = int(np.searchsorted(k, k[-1], side="left"))  # the newest bin's first sample
        self._t, self._v = t[cut:], v[cut:]
        return envelope(t[:cut], v[:cut], self.bin_s)

    def flush(self) -> tuple[np.ndarray, np.ndarray]:
        """The points of the bin held back (nothing is held after)."""
        t, v = self._t, self._v
        self._t, self._v = np.empty(0), np.empty(0)
        return envelope(t, v, self.bin_s)
