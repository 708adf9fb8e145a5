"""A recorded step's measure window on the rig clock, as the report and the fit both read it: the
session's own lookup (`Session.measure_window`, whose rule is `rig.session.series.window_of`), and
that same rule for a step whose end the caller knows better (the report's last step of an older
session, which stays open to the safe state).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from rig.offline.executor import StepPoint
from rig.session.series import MeasureWindow, window_of

if TYPE_CHECKING:
    from rig.offline.report_sessions import SessionLike


def step_window(session: SessionLike, p: StepPoint) -> MeasureWindow:
    """Step p's measure window as the session gives it (`Session.measure_window`)."""
    return session.measure_window(p.index)


def recorded_window(p: StepPoint) -> tuple[float, float] | None:
    """The measure window the runner recorded in the step's summary row (`measure_start_s`,
    `measure_end_s`; sessions from 2026-12-15 on), or None (older sessions)."""
    w = window_of(p.measured, p.measure_s, math.nan)
    return (w.t0_s, w.t1_s) if w.recorded else None


def measure_window_s(p: StepPoint, t_end_s: float | None = None) -> tuple[float, float]:
    """(t0, t1) [s]: the recorded window; in older sessions [t1 - measure_s, t1], t1 = `t_end_s`
    (default the step's end, `t_end_s` of its summary row), t0 no earlier than the step's start
    (`t_start_s`, where known): `window_of` on the step's row, its end replaced by `t_end_s`."""
    row = p.measured if t_end_s is None else {**p.measured, "t_end_s": float(t_end_s)}
    w = window_of(row, p.measure_s, math.nan)
    return w.t0_s, w.t1_s
