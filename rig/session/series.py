"""What the reader gives of a step's data: a channel's series (a `drivers.core.blocks.Block`, as
the rig delivered it: channel, t_s, value, valid, units), a step's measure window (`MeasureWindow`, the runner's record or, in older sessions,
derived from the step's end), and the selection of a series by time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from drivers.core.blocks import Block


@dataclass(frozen=True)
class MeasureWindow:
    """A step's measure window on the rig clock [s]. `recorded`: the runner's record
    (`measure_start_s`, `measure_end_s` in the summary); otherwise derived: the step's
    `measure_s` before its end (`t_end_s`, or its last measured sample), not before its start."""

    t0_s: float
    t1_s: float
    recorded: bool


def _finite(x: float) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def window_of(row: Mapping[str, float], measure_s: float, last_t_s: float) -> MeasureWindow:
    """A step's measure window from its summary row (empty if it has none), its planned
    measure_s and its last measured sample's time (used when the row has no end)."""
    m0 = row.get("measure_start_s", math.nan)
    m1 = row.get("measure_end_s", math.nan)
    if _finite(m0) and _finite(m1) and m1 > m0:
        return MeasureWindow(float(m0), float(m1), True)
    t1 = row.get("t_end_s", math.nan)
    t1 = float(t1) if _finite(t1) else float(last_t_s)
    t0 = t1 - (float(measure_s) if _finite(measure_s) else 0.0)
    t_start = row.get("t_start_s", math.nan)
    if _finite(t_start):
        t0 = max(t0, float(t_start))
    return MeasureWindow(t0, t1, False)


def cut(parts: Sequence[Block], t0_s: float, t1_s: float) -> Block:
    """The samples of `parts` (one channel, from one or neighbouring steps) with t0_s <= t <=
    t1_s, in time order, each time once (the first part's sample where two share a time)."""
    first = parts[0]
    t = np.concatenate([p.t_s for p in parts])
    v = np.concatenate([p.value for p in parts])
    ok = np.concatenate([p.valid for p in parts])
    sel = (t >= t0_s) & (t <= t1_s)
    t, v, ok = t[sel], v[sel], ok[sel]
    order = np.argsort(t, kind="stable")
    t, v, ok = t[order], v[order], ok[order]
    keep = np.concatenate([[True], np.diff(t) > 0]) if t.size else np.empty(0, bool)
    return Block(first.channel, t[keep], v[keep], ok[keep], first.units)
