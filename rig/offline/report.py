"""The offline validation report (`rig report`): recorded sessions held against the model.

Two layers. First pure functions from sessions to data: provenance, the steps' measure windows,
the model runs a report needs (`plan_tasks`, all evaluated by one `rig.offline.executor.Executor.map`),
residual statistics, sweep curves; the result is a `Report` of typed dataclasses. Then rendering:
`report_json` (the JSON summary, units in every key) and `report_html` (one self-contained page,
figures as base64 PNG from matplotlib's Agg backend, no external URL).

    sessions = [open_session(p) for p in paths]
    plan = plan_tasks(sessions, options)
    results = executor.map(rig.offline.executor.run_task, plan.tasks, desc="model")
    rep = build_report(sessions, plan, results, options)
    write_report(rep, "report.html")            # and report.json beside it

Definitions (also in docs/report.md):
- measure window: the runner's (`measure_start_s`, `measure_end_s` in the summary); in older
  sessions [t1 - measure_s, t1], t1 the step's end on the rig clock (`t_end_s`), or for the
  session's last step the end of its live-twin model series (or the safe state) when earlier;
  statistics use the longest stretch of whole pump cycles in it (as the live twin does).
- residual r = measured - model, on the measured samples; bias = mean(r); RMSE = sqrt(mean(r^2));
  NRMSE = RMSE / (max - min of the measured values in the same samples), in %; R^2 = 1 -
  mean(r^2)/var(measured). "Overall" pools the samples of every completed step of a session.
  The displacement x_L is compared relative to its first sample in the window.
- flow error = 100 (measured - model)/|model| [%], measured = `flow_lpm` (from the displacement);
  not defined (null) where |model| < 0.02 L/min.

The report's rooms, their names importable from here: `report_data` (the typed data),
`report_sessions` (reading a session: provenance, series, measure windows), `report_build` (the
model runs and the data assembly), `report_json`, `report_figures` and `report_html`.
"""

from __future__ import annotations

import json
from pathlib import Path

from rig.offline.report_build import (
    Plan,
    build_report,
    default_steps,
    drive_phase,
    has_twin,
    offline_pairs,
    plan_tasks,
    rereference,
    residual_stats,
    twin_pairs,
)
from rig.offline.report_data import (
    AXIS_LABELS,
    CHANNEL_UNITS,
    CHANNELS,
    ERROR_MIN_LPM,
    FLOW_METER_TAU_S,
    FULL,
    HIDDEN_EVENTS,
    PARAMS,
    RELATIVE,
    SETPOINTS,
    UNIT_KEY,
    VARIANT_LABELS,
    Options,
    Provenance,
    Report,
    ReportError,
    Series,
    SessionReport,
    Stats,
    StepReport,
    Waveform,
    Window,
    flow_error_pct,
)
from rig.offline.report_figures import (
    AXIS_SCALE,
    WAVE_CYCLES,
    WAVE_PANELS,
    fig_ablation,
    fig_error,
    fig_sweep,
    fig_waveform,
)
from rig.offline.report_html import AXIS_FIGS, CSS, LOAD_SCRIPT, report_html
from rig.offline.report_json import report_json, step_json, variant_summary
from rig.offline.report_sessions import (
    SeriesReader,
    cycles_of,
    drive_off_s,
    group_key,
    group_label,
    measure_window,
    open_session,
    provenance,
    step_overhead_s,
    swept_axis,
)

__all__ = [
    "SETPOINTS",
    "AXIS_LABELS",
    "AXIS_SCALE",
    "AXIS_FIGS",
    "CHANNELS",
    "CHANNEL_UNITS",
    "UNIT_KEY",
    "RELATIVE",
    "WAVE_PANELS",
    "WAVE_CYCLES",
    "FLOW_METER_TAU_S",
    "ERROR_MIN_LPM",
    "FULL",
    "PARAMS",
    "VARIANT_LABELS",
    "HIDDEN_EVENTS",
    "ReportError",
    "Options",
    "Window",
    "Stats",
    "Series",
    "Waveform",
    "StepReport",
    "Provenance",
    "SessionReport",
    "Report",
    "flow_error_pct",
    "open_session",
    "provenance",
    "swept_axis",
    "group_key",
    "group_label",
    "SeriesReader",
    "step_overhead_s",
    "measure_window",
    "drive_off_s",
    "cycles_of",
    "Plan",
    "has_twin",
    "default_steps",
    "drive_phase",
    "plan_tasks",
    "residual_stats",
    "twin_pairs",
    "offline_pairs",
    "rereference",
    "build_report",
    "report_json",
    "step_json",
    "variant_summary",
    "fig_sweep",
    "fig_error",
    "fig_ablation",
    "fig_waveform",
    "CSS",
    "LOAD_SCRIPT",
    "report_html",
    "write_report",
]


def write_report(rep: Report, out: str | Path) -> tuple[Path, Path]:
    """report.html and report.json beside it."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    js = out.with_suffix(".json")
    from rig.session.outfiles import replace_file  # never written through a symlink at either name

    replace_file(js, json.dumps(report_json(rep), indent=1, allow_nan=False) + "\n")
    replace_file(out, report_html(rep))
    return out, js
