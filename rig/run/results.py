"""What a run produces: each step's results (the summary's extra columns), its result line, and
the run's outcome with the exceptions that end a run (a trip, an interrupt, a stalled rig).

`RESULTS` names the per-step results and their units; `step_results` computes them from the
measure window's samples.

Per-step results (the summary's extra columns, `RESULTS`): `flow_lpm` is the mean of
A_L·dx_L/dt over whole pump cycles of the measure window, computed from the displacement channel
`x_L`: the window is cut to n = floor(measure_s·f) whole cycles, split into two halves of m =
floor(n/2) cycles each, and flow = A_L·(mean x over the 2nd half − mean x over the 1st half)/(m/f)
(the means are integrals of the linearly interpolated signal, so the pump ripple cancels over whole
cycles and sensor noise averages out). A_L is the model's effective piston area,
`model.load_params().A_L` (nominal parameter file), so the measured flow is only as right as that
area. With fewer than two cycles the slope of a least-squares line is used. `flow_meter_lpm` is the
mean of the flow meter's valid readings in the window. Peaks and means are over valid samples.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from model.units import M3S_TO_LPM, MPA_TO_PA

from drivers.bench.riglike import SafeStateReport
from rig.run.flow import flow_from_displacement
from rig.run.result_u import UNCERTAIN
from rig.run.verdict import (
    AGREEMENT_UNITS,
    VERDICT_UNITS,
    agreement_words,
    is_outside,
    judged_on_en,
    verdict_word,
)

if TYPE_CHECKING:
    from rig.protocol.plan import Step

__all__ = [
    "kept_results",
    "kept_timeline",
    "RESULTS",
    "RESULT_UNITS",
    "M3S_TO_LPM",
    "Trip",
    "Interrupted",
    "RigStalled",
    "RunOutcome",
    "step_results",
    "format_step_line",
    "safe_timing",
]

#: what the runner keeps in memory of the steps done (every step is in the session's /summary):
#: the last results, and the timeline's last marks, so that a run of hours does not grow with
#: its steps (a soak: ~1.5 KB a step before). The timeline: a few hundred steps' marks (20 000
#: grew a 2-hour soak's rig process ~3 MB before they were reached; tracemalloc, 2026-12-24)
KEEP_RESULTS = 64
KEEP_TIMELINE = 2_000

Mark = tuple[str, "int | None", float, float]  # what, step, wall, rig time


def kept_results() -> deque[dict[str, float]]:
    return deque(maxlen=KEEP_RESULTS)


def kept_timeline() -> deque[Mark]:
    return deque(maxlen=KEEP_TIMELINE)


#: the per-step results written to the session summary (name -> units)
RESULTS: dict[str, str] = {
    "flow_lpm": "L/min",  # A_L * dx_L/dt over whole pump cycles of the measure window
    "flow_meter_lpm": "L/min",  # mean of the flow meter's readings in the measure window
    "p_ch_peak_mpa": "MPa",
    "p_h_peak_mpa": "MPa",
    "p_h_mean_mpa": "MPa",
    "p_acc_mean_mpa": "MPa",
    "i_peak_a": "A",  # peak of |coil current|
    "flow_cycles": "1",  # whole pump cycles used for flow_lpm
    "measure_samples": "1",  # samples (all channels) in the measure window
    "invalid_samples": "1",  # of them, flagged invalid
    "measure_start_s": "s",  # the measure window on the rig clock (the last step's group
    "measure_end_s": "s",  #   stays open to the safe state: its t_end_s is later)
    "settle_used_s": "s",  # the settle used: drive change .. measure start (rig.run.settle)
    "settle_by_criterion": "1",  # settle: auto: 1 ended by the criterion, 0 by settle_max_s
    "settle_twin": "1",  # settle: auto with a twin: 1 its flow steady too, 0 the measured alone
    **UNCERTAIN,  # each result's expanded uncertainty X_U (k = 2, X's unit; rig.run.result_u)
}

#: per-step results a listener's model (the live twin) adds to the session's summary table
#: (name -> units); rig.live.residuals fills them
RESULT_UNITS: dict[str, str] = {
    "flow_model_lpm": "L/min",
    "flow_error_lpm": "L/min",
    "flow_error_pct": "%",
    "model_complete": "1",
    "twin_lag_s": "s",
    **{
        f"res_{ch}_rmse": u
        for ch, u in (
            ("p_ch", "Pa"),
            ("p_h", "Pa"),
            ("p_l", "Pa"),
            ("p_acc", "Pa"),
            ("i_coil", "A"),
            ("v_L", "m/s"),
        )
    },
    **{f"res_{ch}_bias": u for ch, u in (("p_h", "Pa"), ("i_coil", "A"))},
    **VERDICT_UNITS,  # the twin's verdict on the step (rig.run.verdict)
    **AGREEMENT_UNITS,  # E_n: the verdict within the uncertainties (rig.run.verdict)
}


class Trip(Exception):
    """A limit or a fault stopped the run (the rig was put in its safe state first)."""

    def __init__(
        self,
        kind: str,
        message: str,
        *,
        channel: str = "",
        value: float = math.nan,
        limit: float = math.nan,
        units: str = "",
        t_s: float = math.nan,
        step: int | None = None,
    ) -> None:
        self.kind, self.channel, self.value, self.limit = kind, channel, value, limit
        self.units, self.t_s, self.step = units, t_s, step
        self.safe_state_errors: list[str] = []
        self.safe_state: SafeStateReport | None = None  # the safe state this trip ran
        self.faults: tuple[str, ...] = ()  # an instrument fault's names (e.g. "interlock_open")
        super().__init__(message)

    @property
    def reason(self) -> str:
        return f"trip: {self}"


def safe_timing(rep: SafeStateReport) -> str:
    """'generator output off in 12 ms, amplifier standby in 45 ms' (from the trip's detection)."""

    def one(what: str, t: float | None) -> str:
        return f"{what} in {1e3 * t:.0f} ms" if t is not None else f"{what} NOT CONFIRMED"

    return (
        one("generator output off", rep.generator_off_s)
        + ", "
        + one("amplifier standby", rep.standby_s)
        + f" ({rep.attempts} requests)"
    )


class Interrupted(Exception):
    """Ctrl-C (SIGINT) or SIGTERM."""


class RigStalled(RuntimeError):
    """The rig delivered no data for a long (wall) time: its clock or acquisition stopped."""


@dataclass
class RunOutcome:
    status: str  # completed / aborted / failed
    reason: str
    path: Path | None
    steps_done: int
    n_steps: int
    trip: Trip | None = None
    error: BaseException | None = None
    traceback: str = ""
    safe_state_errors: list[str] = field(default_factory=list)
    by_hand: tuple[str, ...] = ()  # what the operator must do when the safe state failed
    cleanup_errors: list[str] = field(default_factory=list)
    wall_setup_s: float = math.nan  # session created, safe state, acquisition started
    wall_steps_s: float = math.nan  # first step begun .. last measurement done
    wall_cleanup_s: float = math.nan  # safe state, drain, session and rig closed
    wall_total_s: float = math.nan
    rig_steps_s: float = math.nan  # rig time from the first step's start to the last measurement
    results: list[dict[str, float]] = field(default_factory=list)  # the last KEEP_RESULTS steps'

    @property
    def ok(self) -> bool:
        return self.status == "completed"


def step_results(
    window: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
    t0: float,
    t1: float,
    frequency_hz: float,
    area_m2: float,
) -> dict[str, float]:
    """The RESULTS of one step from its measure-window samples: channel -> (t, value, valid)."""

    def valid(ch: str) -> tuple[np.ndarray, np.ndarray]:
        if ch not in window:
            return np.empty(0), np.empty(0)
        t, v, ok = window[ch]
        sel = ok.astype(bool) & np.isfinite(v)
        return t[sel], v[sel]

    def peak(ch: str, scale: float = 1.0, absolute: bool = False) -> float:
        _, v = valid(ch)
        if not v.size:
            return math.nan
        return float((np.abs(v) if absolute else v).max()) / scale

    def mean(ch: str, scale: float = 1.0) -> float:
        _, v = valid(ch)
        return float(v.mean()) / scale if v.size else math.nan

    tx, x = valid("x_L")
    flow, cycles = flow_from_displacement(tx, x, t0, t1, frequency_hz, area_m2)
    n = sum(int(w[0].size) for w in window.values())
    bad = sum(int(w[2].size - np.count_nonzero(w[2])) for w in window.values())
    return {
        "flow_lpm": flow * M3S_TO_LPM,
        "flow_meter_lpm": mean("flow", 1.0 / M3S_TO_LPM),
        "p_ch_peak_mpa": peak("p_ch", MPA_TO_PA),
        "p_h_peak_mpa": peak("p_h", MPA_TO_PA),
        "p_h_mean_mpa": mean("p_h", MPA_TO_PA),
        "p_acc_mean_mpa": mean("p_acc", MPA_TO_PA),
        "i_peak_a": peak("i_coil", absolute=True),
        "flow_cycles": float(cycles),
        "measure_samples": float(n),
        "invalid_samples": float(bad),
    }


def _f(x: float | None, fmt: str) -> str:
    return "n/a" if x is None or not math.isfinite(x) else format(x, fmt)


def _pm(r: dict[str, float], name: str, fmt: str) -> str:
    """' ± U' where the result's expanded uncertainty X_U is known, else ''."""
    u = r.get(f"{name}_U")
    return "" if u is None or not math.isfinite(u) else f" ± {format(u, fmt)}"


#: below this model flow the step line gives the flow error in L/min, not in % (+284.6 % of
#: 0.001 L/min says nothing; the smallest flows of the paper's sweeps are ~0.14 L/min)
FLOW_ERROR_ABS_BELOW_LPM = 0.02


def _flow_error(r: dict[str, float]) -> str:
    model, meas = r.get("flow_model_lpm"), r.get("flow_lpm")
    if model is not None and meas is not None and abs(model) < FLOW_ERROR_ABS_BELOW_LPM:
        return f"error {_f(meas - model, '+.3f')} L/min"
    return f"error {_f(r.get('flow_error_pct'), '+.1f')} %"


def format_step_line(
    step: Step, n_steps: int, r: dict[str, float], status: str = "", criterion: str = "band"
) -> str:
    """One line per step: setpoints with units, mean flow, peak pressures, peak current; with
    the twin its flow and verdict (criterion: the protocol's residuals.verdict.criterion)."""
    sp = step.setpoints
    w = len(str(n_steps))
    head = (
        f"[{step.index + 1:>{w}}/{n_steps}] {sp.frequency_hz:g} Hz  {sp.vpp_v:g} Vpp  "
        f"bias {sp.bias_v:g} V  acc {sp.accumulator_mpa:g} MPa  load {sp.load_kg:g} kg"
    )
    tail = (
        f"flow {_f(r.get('flow_lpm'), '.3f')}{_pm(r, 'flow_lpm', '.3f')} L/min"
        f" (meter {_f(r.get('flow_meter_lpm'), '.3f')}{_pm(r, 'flow_meter_lpm', '.3f')})"
        f"  peak p_ch {_f(r.get('p_ch_peak_mpa'), '.3f')} MPa"
        f"  p_h {_f(r.get('p_h_peak_mpa'), '.3f')} MPa  i {_f(r.get('i_peak_a'), '.2f')} A"
    )
    if r.get("flow_model_lpm") is not None and "flow_model_lpm" in r:
        if r.get("model_complete", 1.0) >= 1.0:
            tail += f"  | model {_f(r.get('flow_model_lpm'), '.3f')} L/min, {_flow_error(r)}"
            on_en = judged_on_en(r)  # which criterion judged (residuals.verdict.criterion)
            if is_outside(r) and not on_en:  # the twin's verdict (rig.run.verdict)
                tail += f" OUTSIDE ±{r.get('model_band_pct', math.nan):g} %"
            if words := agreement_words(r):  # E_n (rig.run.verdict.agreement)
                tail += f"; {words}" + (" (the verdict, on E_n)" if on_en else "")
            elif criterion == "en":  # no E_n: the band judged it (never passed unseen)
                tail += f"; no E_n: {verdict_word(r)} on the band"
        else:
            tail += "  | model incomplete (the twin did not catch up)"
    line = f"{head}  ->  {tail}"
    if status and status != "completed":
        line += f"  [{status}]"
    return line
