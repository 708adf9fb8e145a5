"""The offline report as JSON (`report_json`): every session's provenance, model variants,
residual statistics, waveforms and steps, units in every key, NaN as null, and the definitions.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from rig.offline.executor import ABLATIONS
from rig.offline.report_data import (
    ERROR_MIN_LPM,
    FULL,
    PARAMS,
    VARIANT_LABELS,
    Provenance,
    Report,
    SessionReport,
    StepReport,
    num,
)


def _clean(x: Any) -> Any:
    """NaN/inf -> None (valid JSON), numpy scalars -> Python."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def step_json(sr: StepReport, variants: Sequence[str]) -> dict[str, Any]:
    p, c = sr.point, sr.point.conditions
    d: dict[str, Any] = {
        "step": p.index,
        "label": p.label,
        "status": p.status,
        "frequency_hz": c.frequency_hz,
        "vpp_v": c.vpp_v,
        "bias_v": c.bias_v,
        "accumulator_mpa": c.accumulator_pa / 1e6,
        "load_kg": c.load_kg,
        "measure_window_s": [sr.window.t0_s, sr.window.t1_s],
        "measure_window_estimated": sr.window.estimated,
        "flow_lpm": num(p.measured, "flow_lpm"),
        "flow_meter_lpm": num(p.measured, "flow_meter_lpm"),
        **{f"{k}_U": num(p.measured, f"{k}_U") for k in ("flow_lpm", "flow_meter_lpm")},
        "flow_En": num(p.measured, "flow_En"),  # the live twin's, within the uncertainties
        "flow_live_model_lpm": num(p.measured, "flow_model_lpm"),
        "flow_live_error_pct": num(p.measured, "flow_error_pct"),
        "flow_model_lpm": sr.flows_lpm.get(FULL, math.nan),
        "flow_error_pct": sr.error_pct(FULL),
        "model_steady": sr.steady.get(FULL),
    }
    abl = [v for v in variants if v in ABLATIONS]
    if abl:
        d["flow_ablated_lpm"] = {v: sr.flows_lpm.get(v, math.nan) for v in abl}
        d["flow_ablated_error_pct"] = {v: sr.error_pct(v) for v in abl}
    if PARAMS in variants:
        d["flow_params_model_lpm"] = sr.flows_lpm.get(PARAMS, math.nan)
        d["flow_params_error_pct"] = sr.error_pct(PARAMS)
    d["residuals"] = {ch: st.as_dict() for ch, st in sr.residuals.items()}
    return d


def variant_summary(steps: Sequence[StepReport], variant: str) -> dict[str, Any]:
    """Flow errors of one model variant over a session's steps."""
    e = np.array([sr.error_pct(variant) for sr in steps])
    d = np.array(
        [num(sr.point.measured, "flow_lpm") - sr.flows_lpm.get(variant, math.nan) for sr in steps]
    )
    ok, okd = np.isfinite(e), np.isfinite(d)
    return {
        "label": VARIANT_LABELS[variant],
        "flow_error_rms_pct": float(np.sqrt(np.mean(e[ok] ** 2))) if ok.any() else math.nan,
        "flow_error_mean_abs_pct": float(np.mean(np.abs(e[ok]))) if ok.any() else math.nan,
        "flow_error_rms_lpm": float(np.sqrt(np.mean(d[okd] ** 2))) if okd.any() else math.nan,
        "steps_with_error": int(ok.sum()),
    }


def _provenance_json(pv: Provenance) -> dict[str, Any]:
    """A session's provenance as the report's JSON keys."""
    return {
        "name": pv.name,
        "path": pv.path,
        "protocol": pv.protocol,
        "description": pv.description,
        "status": pv.status,
        "reason": pv.reason,
        "stopped_at": pv.stopped_at,
        "started_utc": pv.started_utc,
        "ended_utc": pv.ended_utc,
        "duration_s": pv.duration_s,
        "n_steps": pv.n_steps,
        "steps_completed": pv.steps_completed,
        "package_version": pv.package_version,
        "git_commit": pv.git_commit,
        "host": pv.host,
        "rig": pv.rig,
        "rig_simulated": pv.simulated,
        "fast": pv.fast,
        "files": pv.files,
        "events": pv.events,
        "model_criterion": pv.model_criterion,
    }


def session_json(sr: SessionReport, variants: Sequence[str]) -> dict[str, Any]:
    """One session of the report: provenance, swept axis, variants, residuals, waveforms, steps."""
    return {
        **_provenance_json(sr.provenance),
        "swept_axis": sr.axis,
        "residual_source": sr.residual_source,
        "notes": sr.notes,
        "model_variants": {v: variant_summary(sr.steps, v) for v in variants},
        "residuals_overall": {ch: st.as_dict() for ch, st in sr.overall.items()},
        "waveforms": [
            {
                "step": w.index,
                "source": w.source,
                "phase_aligned": w.phase_aligned,
                "note": w.note,
                "measure_window_s": [w.window.t0_s, w.window.t1_s],
            }
            for w in sr.waveforms
        ],
        "steps": [step_json(s, variants) for s in sr.steps],
    }


def report_json(rep: Report) -> dict[str, Any]:
    sessions = [session_json(sr, rep.variants) for sr in rep.sessions]
    return _clean(
        {
            "report": {
                "generated_utc": rep.generated_utc,
                "package_version": rep.package_version,
                "git_commit": rep.git_commit,
                "executor": rep.executor,
                "model_runs": rep.model_runs,
                "model_wall_s": rep.model_wall_s,
                "model_runs_cached": rep.model_runs_cached,
                "params_file": rep.params_file,
                "params_sha256": rep.params_sha256,
                "model_variants": {v: VARIANT_LABELS[v] for v in rep.variants},
            },
            "definitions": {
                "flow_lpm": "measured: A_L dx_L/dt over whole pump cycles of the measure window (the session summary)",
                "flow_model_lpm": "offline model operating point (rig.offline.executor.job_for: bias equilibrium, default settle, whole-cycle mean)",
                "flow_error_pct": f"100 (measured - model)/|model|; null where |model| < {ERROR_MIN_LPM} L/min",
                "residual": "measured - model on the measured samples of the measure window's whole pump cycles; x_L relative to its first sample",
                "bias": "mean residual (channel's SI unit in the key)",
                "rmse": "root mean square residual (SI unit in the key)",
                "nrmse_pct": "RMSE / (max - min of the measured values in the same samples), %",
                "r2": "1 - mean(residual^2) / variance(measured), dimensionless",
                "residuals_overall": "the same statistics over the pooled samples of every completed step",
            },
            "sessions": sessions,
        }
    )
