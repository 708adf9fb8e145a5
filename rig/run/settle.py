"""`settle: auto`: a step leaves settling once the measured flow is steady from cycle to cycle (and
the twin's predicted flow too, when a live twin gives it in time), not before its settle_min_s
and at the latest at its settle_max_s (both counted from the drive change, like settle_s).

Steady: the flow from the piston displacement x_L (rig.run.flow.flow_from_displacement, the
step result's own definition) over each of the last three windows of `estimate_cycles(f)` whole
pump cycles (ending at the newest sample), the newest compared with the two before it: the
largest difference, in % of the newest, is the drift; below the step's settle_tolerance_pct it is
steady. A window is a few whole cycles (at least 2, and 50 ms' worth), so the sensor noise of a
single cycle does not decide. Decided at each poll of the runner (at most every SETTLE_CHECK_S of
rig time): on the --fast virtual clock, which the runner's polls advance, the same data give the
same decision.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from rig.run.flow import flow_from_displacement

if TYPE_CHECKING:
    from rig.run.acquisition import Acquisition
    from rig.run.listener import ListenerLink
    from rig.protocol.plan import Step

__all__ = ["watch_and_settle", "SettleUsed", "drift_pct", "estimate_cycles", "settle_auto"]

#: rig seconds between two looks at the drift
SETTLE_CHECK_S = 0.01
#: the windows compared
WINDOWS = 3

Samples = tuple[np.ndarray, np.ndarray]


def estimate_cycles(frequency_hz: float) -> int:
    """Whole pump cycles per flow estimate: 50 ms' worth, at least 2."""
    return max(2, math.ceil(0.05 * frequency_hz - 1e-9))


def drift_pct(t: np.ndarray, x: np.ndarray, t_from: float, frequency_hz: float) -> float:
    """The flow's drift (%) over the last WINDOWS windows of x_L samples (t, x) taken since
    t_from (the ramp's end); NaN while there are too few."""
    ok = np.isfinite(t) & np.isfinite(x) & (t >= t_from)
    t, x = t[ok], x[ok]
    if frequency_hz <= 0 or t.size < 4:
        return math.nan
    span = estimate_cycles(frequency_hz) / frequency_hz
    t_end = float(t[-1])
    if t_end - WINDOWS * span < float(t[0]) - 1e-9:
        return math.nan
    q = [
        flow_from_displacement(t, x, t_end - (j + 1) * span, t_end - j * span, frequency_hz, 1.0)[0]
        for j in range(WINDOWS)
    ]
    if not all(math.isfinite(v) for v in q) or q[0] == 0:
        return math.nan
    return 100.0 * max(abs(v - q[0]) for v in q[1:]) / abs(q[0])


@dataclass
class SettleUsed:
    """How a step's settle ended: its measure start and its summary columns (rig.run.results
    RESULTS: settle_used_s, settle_by_criterion, settle_twin)."""

    t_m0: float
    used_s: float
    by_criterion: bool | None  # None: a fixed settle
    twin: bool | None  # None: no twin (or a fixed settle)

    def results(self) -> dict[str, float]:
        def flag(b: bool | None) -> float:
            return math.nan if b is None else float(b)

        return {
            "settle_used_s": self.used_s,
            "settle_by_criterion": flag(self.by_criterion),
            "settle_twin": flag(self.twin),
        }


def settle_auto(
    step: Step,
    t_change: float,
    t_ramp_end: float,
    *,
    now: Callable[[], float],
    wait_clock: Callable[[float], None],
    measured: Callable[[], Samples],
    model: Callable[[], Samples | None] | None,
) -> SettleUsed:
    """Wait (polling the rig through wait_clock) until the step is steady, between its bounds.
    measured(): the x_L samples since the ramp's end; model(): the twin's (None: no twin)."""
    a = step.settle_auto
    assert a is not None
    f = step.frequency_hz
    t_min = max(t_change + a.min_s, t_ramp_end)
    t_max = max(t_change + a.max_s, t_ramp_end)
    wait_clock(t_min)
    while True:
        t = now()
        if t >= t_max - 1e-9:
            return SettleUsed(t_max, t_max - t_change, False, None if model is None else False)
        tm, xm = measured()
        d = drift_pct(tm, xm, t_ramp_end, f)
        if d < a.tolerance_pct:
            twin = _twin_steady(model, float(tm[-1]), t_ramp_end, f, a.tolerance_pct)
            if twin is not False or model is None:
                # the twin steady too, or it gave nothing usable in time: the measured alone
                return SettleUsed(t, t - t_change, True, None if model is None else bool(twin))
        wait_clock(min(t + SETTLE_CHECK_S, t_max))


def watch_and_settle(
    step: Step,
    t_change: float,
    t_ramp_end: float,
    acq: Acquisition,
    link: ListenerLink | None,
    now: Callable[[], float],
    wait_clock: Callable[[float], None],
    event: Callable[[str, str], None],
) -> SettleUsed:
    """The runner's settle: auto: acquisition's window holds x_L from the ramp's end on (the
    runner narrows it to the measurement after), the listener's model x_L is kept; a twin that
    gave nothing usable in time is said in /events."""
    acq.window = (t_ramp_end, math.inf)
    if link is not None:
        link.watch_model_x(step.index)
    used = settle_auto(
        step,
        t_change,
        t_ramp_end,
        now=now,
        wait_clock=wait_clock,
        measured=lambda: acq.samples("x_L"),
        model=link.model_x_samples if link is not None else None,
    )
    if used.twin is False and used.by_criterion:
        event(
            "settle",
            f"step {step.index + 1}: the twin gave no usable flow in time: "
            "settled on the measured flow alone",
        )
    return used


def _twin_steady(
    model: Callable[[], Samples | None] | None, t_end: float, t_from: float, f: float, tol: float
) -> bool | None:
    """Is the twin's x_L steady up to (about) t_end? None: no usable model data."""
    got = model() if model is not None else None
    if got is None or not got[0].size:
        return None
    t, x = got
    span = estimate_cycles(f) / f if f > 0 else math.inf
    if float(t[-1]) < t_end - span:  # behind by more than a window: not usable in time
        return None
    t, x = t[t <= t_end], x[t <= t_end]  # compared over the same cycles as the measured
    d = drift_pct(t, x, t_from, f)
    return None if not math.isfinite(d) else bool(d < tol)
