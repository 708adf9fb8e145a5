"""A recorded step's measure window on the rig clock, as the report and the fit both read it.
(rig.session is to gain a Session.measure_window; until then this is the one lookup.)
"""

from __future__ import annotations

import math

from rig.offline.executor import StepPoint


def recorded_window(p: StepPoint) -> tuple[float, float] | None:
    """The measure window the runner recorded in the step's summary row (`measure_start_s`,
    `measure_end_s`; sessions from 2026-12-15 on), or None (older sessions)."""
    m0 = float(p.measured.get("measure_start_s", math.nan))
    m1 = float(p.measured.get("measure_end_s", math.nan))
    if math.isfinite(m0) and math.isfinite(m1) and m1 > m0:
        return m0, m1
    return None


def measure_window_s(p: StepPoint, t_end_s: float | None = None) -> tuple[float, float]:
    """(t0, t1) [s]: the recorded window; in older sessions [t1 - measure_s, t1], t1 = `t_end_s`
    (default the step's end, `t_end_s` of its summary row), t0 no earlier than the step's start
    (`t_start_s`, where known)."""
    rec = recorded_window(p)
    if rec is not None:
        return rec
    t1 = float(p.measured.get("t_end_s", math.nan)) if t_end_s is None else float(t_end_s)
    t_start = float(p.measured.get("t_start_s", math.nan))
    measure = p.measure_s if math.isfinite(p.measure_s) else 0.0
    return max(t1 - measure, t_start), t1
