"""The offline report's data assembly: the model runs a report needs (`plan_tasks`: operating
points of every variant, and waveform re-simulations for sessions without the live twin), the
measured and model series paired per step and channel, their residual statistics, and the
`Report` built from the runs' results (`build_report`).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from model import Params

from rig.offline.executor import (
    ABLATIONS,
    Job,
    StepPoint,
    WaveJob,
    job_for,
    session_params,
    session_points,
)
from rig.offline.report_checks import checks_notes
from rig.offline.report_figures import draw_waveforms
from rig.offline.report_data import (
    CHANNEL_UNITS,
    CHANNELS,
    FLOW_METER_TAU_S,
    FULL,
    PARAMS,
    RELATIVE,
    Options,
    Report,
    ReportError,
    Series,
    SessionReport,
    Stats,
    StepReport,
    Waveform,
    Window,
)
from rig.offline.report_sessions import (
    SessionLike,
    SeriesReader,
    cycles_of,
    iso_utc,
    measure_window,
    provenance,
    reader_of,
    step_overhead_s,
    swept_axis,
)

#: the model runs' results in the plan's order, or a function that waits for them
Results = Sequence[dict[str, Any]] | Callable[[], Sequence[dict[str, Any]]]

# -- model runs ----------------------------------------------------------------------------------------


@dataclass
class Plan:
    """Every model run of a report, and what each one is for."""

    tasks: list[Job | WaveJob] = field(default_factory=list)
    keys: list[tuple[int, int, str]] = field(default_factory=list)  # (session, step, variant)
    variants: list[str] = field(default_factory=list)
    windows: dict[tuple[int, int], Window] = field(default_factory=dict)
    wave_steps: dict[int, list[int]] = field(default_factory=dict)
    phase: dict[tuple[int, int], tuple[float, bool, str]] = field(default_factory=dict)
    notes: dict[int, list[str]] = field(default_factory=dict)
    params_sha256: str | None = None


def has_twin(s: SessionLike) -> bool:
    return bool(s.channels.get("model"))


def default_steps(indices: Sequence[int]) -> list[int]:
    """The first, the middle and the last completed step."""
    if not indices:
        return []
    pick = [indices[0], indices[len(indices) // 2], indices[-1]]
    return sorted(set(pick))


def drive_phase(
    reader: SeriesReader, p: StepPoint, w: Window, params: Params
) -> tuple[float, bool, str]:
    """The generator's phase from the measured coil current's fundamental (least squares over up
    to 10 cycles at the window's start) minus the model amplifier's lag arg G(j 2 pi f), eq 1 —
    as the live twin does. -> (phase, aligned, how)."""
    from model.electromagnetic import amplifier_response
    from rig.live.twin_stats import fundamental_phase

    f = p.conditions.frequency_hz
    if f <= 0:
        return 0.0, True, "no drive"
    ser = reader.window(p.index, "i_coil", "channels", w.t0_s, min(w.t1_s, w.t0_s + 10.0 / f))
    ok = np.isfinite(ser.v)
    if ok.sum() < 8:
        return 0.0, False, "not phase-aligned (too few coil current samples)"
    phi_i, amp = fundamental_phase(ser.t[ok], ser.v[ok], f)
    if not amp > 0:
        return 0.0, False, "not phase-aligned (no coil current fundamental)"
    lag = float(
        np.angle(
            amplifier_response(f, params.K, 2 * math.pi * params.fn_amp, params.zeta, params.T_lead)
        )
    )
    return phi_i - lag, True, "phase-aligned to the measured coil current's fundamental"


def _params_of(s: SessionLike, options: Options) -> tuple[Params, Params | None]:
    """The session's model parameters, and with --params those of the parameter file."""
    try:
        params = session_params(s)
        alt = session_params(s, options.params_file) if options.params_file else None
    except Exception as e:  # noqa: BLE001 - OfflineError, named
        raise ReportError(f"{e}") from None
    return params, alt


def _plan_wave_steps(plan: Plan, k: int, points: Sequence[StepPoint], options: Options) -> None:
    """Session k's steps shown as waveforms (--steps, or the default choice), and a note naming
    those asked for that did not complete."""
    indices = [p.index for p in points]
    want = list(options.steps) if options.steps is not None else default_steps(indices)
    missing = [i for i in want if i not in indices]
    plan.notes[k] = (
        [
            f"--steps {', '.join(map(str, missing))}: not completed steps of this session, no waveform"
        ]
        if missing
        else []
    )
    plan.wave_steps[k] = [i for i in want if i in indices]


def _plan_step(
    plan: Plan,
    k: int,
    p: StepPoint,
    w: Window,
    params: Params,
    alt: Params | None,
    resimulate: SeriesReader | None,
) -> None:
    """Step p's operating-point runs, one per variant, and with `resimulate` (the session's
    SeriesReader, for sessions without the live twin) its waveform re-simulation."""
    from model import Model

    for v in plan.variants:
        if v == PARAMS:
            if alt is None:
                raise ReportError("the --params variant without parameters (a bug)")
            job = job_for(p, alt)
        else:
            job = job_for(p, params, () if v == FULL else (v,))
        plan.tasks.append(job)
        plan.keys.append((k, p.index, v))
    if resimulate is None:
        return
    phase, aligned, how = drive_phase(resimulate, p, w, params)
    plan.phase[(k, p.index)] = (phase, aligned, how)
    settle, _ = Model.default_timing(p.conditions.frequency_hz)
    plan.tasks.append(
        WaveJob(
            params=params,
            conditions=p.conditions,
            t0_s=w.t0_s - settle,
            t1_s=w.t1_s,
            phase_rad=phase,
        )
    )
    plan.keys.append((k, p.index, "wave"))


def plan_tasks(sessions: Sequence[SessionLike], options: Options) -> Plan:
    """The model runs of a report: per session and completed step the full model, the four
    ablations and the --params model (operating points), and for sessions recorded without the
    live twin a waveform re-simulation of every completed step (residuals need them)."""
    plan = Plan()
    plan.variants = [FULL] + (list(ABLATIONS) if options.ablations else [])
    if options.params_file:
        pf = Path(options.params_file)
        if not pf.is_file():
            raise ReportError(f"{pf}: no such parameter file")
        plan.params_sha256 = hashlib.sha256(pf.read_bytes()).hexdigest()
        plan.variants.append(PARAMS)
    for k, s in enumerate(sessions):
        points = session_points(s)
        params, alt = _params_of(s, options)
        reader = reader_of(s)
        safe_t = [float(e["t_s"]) for _, e in s.events.iterrows() if e["kind"] == "safe_state"]
        ran = [st.index for st in s.steps if st.n_samples > 0]
        last_ran = max(ran) if ran else None
        _plan_wave_steps(plan, k, points, options)
        twin = has_twin(s)
        overhead = step_overhead_s(points, last_ran)
        for p in points:
            w = measure_window(reader, p, p.index == last_ran, safe_t, overhead)
            plan.windows[(k, p.index)] = w
            _plan_step(plan, k, p, w, params, alt, None if twin else reader)
    return plan


# -- statistics ----------------------------------------------------------------------------------------


def residual_stats(res: np.ndarray, measured: np.ndarray, units: str) -> Stats:
    """bias, RMSE, NRMSE (by the measured range, %) and R^2 over the samples where both exist."""
    ok = np.isfinite(res) & np.isfinite(measured)
    n = int(ok.sum())
    if n < 2:
        return Stats(units, n, math.nan, math.nan, math.nan, math.nan)
    r, m = res[ok], measured[ok]
    mse = float(np.mean(r * r))
    rng = float(np.ptp(m))
    var = float(np.var(m))
    return Stats(
        units,
        n,
        float(np.mean(r)),
        math.sqrt(mse),
        100.0 * math.sqrt(mse) / rng if rng > 0 else math.nan,
        1.0 - mse / var if var > 0 else math.nan,
    )


def _meter_lag(t: np.ndarray, q: np.ndarray, tau: float = FLOW_METER_TAU_S) -> np.ndarray:
    """The flow meter's damping (first-order lag) on the model's instantaneous flow."""
    from scipy.signal import lfilter

    if q.size < 2 or tau <= 0:
        return q
    a = math.exp(-float(t[1] - t[0]) / tau)
    y, _ = lfilter([1 - a], [1, -a], q, zi=[a * q[0]])
    return y


def twin_pairs(reader: SeriesReader, i: int, ch: str, w: Window) -> tuple[Series, Series]:
    """(measured, model) of the live twin in the window: model and residual share their
    timestamps (the measured ones), so measured = model + residual."""
    m = reader.window(i, ch, "model", w.t0_s, w.t1_s, around=0)
    r = reader.window(i, ch, "residual", w.t0_s, w.t1_s, around=0)
    n = min(m.t.size, r.t.size)
    if n == 0 or not np.array_equal(m.t[:n], r.t[:n]):
        t = np.intersect1d(m.t, r.t)
        mv = m.v[np.searchsorted(m.t, t)]
        rv = r.v[np.searchsorted(r.t, t)]
        return Series(t, mv + rv), Series(t, mv)
    return Series(m.t[:n], m.v[:n] + r.v[:n]), Series(m.t[:n], m.v[:n])


def offline_pairs(
    reader: SeriesReader, i: int, ch: str, w: Window, wave: dict[str, Any]
) -> tuple[Series, Series]:
    """(measured, model) with the offline re-simulation interpolated at the measured times."""
    meas = reader.window(i, ch, "channels", w.t0_s, w.t1_s)
    sig = np.asarray(wave["signals"][ch], float)
    grid = np.asarray(wave["t_s"], float)
    if ch == "flow":
        sig = _meter_lag(grid, sig)
    mv = np.interp(meas.t, grid, sig) if meas.t.size else np.empty(0)
    return meas, Series(meas.t, mv)


def rereference(meas: Series, mod: Series) -> Series:
    """The model shifted to equal the measurement at the first sample where both exist (x_L is
    compared as displacement within the window: the rig re-centres the piston between steps)."""
    ok = np.isfinite(meas.v) & np.isfinite(mod.v)
    if not ok.any():
        return mod
    j = int(np.argmax(ok))
    return Series(mod.t, mod.v - mod.v[j] + meas.v[j])


# -- the report --------------------------------------------------------------------------------------


def _step_pairs(
    reader: SeriesReader, p: StepPoint, w: Window, twin: bool, wave: dict[str, Any] | None
) -> dict[str, tuple[Series, Series]]:
    """(measured, model) of every channel with both in the step's window: the live twin's stored
    series, or the offline re-simulation `wave` (None: not run); x_L re-referenced."""
    pairs = {}
    for ch in CHANNELS:
        if twin:
            if not reader.has("model", ch):
                continue
            meas, mod = twin_pairs(reader, p.index, ch, w)
        else:
            if wave is None or not reader.has("channels", ch):
                continue
            meas, mod = offline_pairs(reader, p.index, ch, w, wave)
        if ch in RELATIVE:
            mod = rereference(meas, mod)
        pairs[ch] = (meas, mod)
    return pairs


def _waveform(
    p: StepPoint, w: Window, k: int, plan: Plan, twin: bool, pairs: dict[str, tuple[Series, Series]]
) -> Waveform:
    if twin:
        how = "live twin (stored /steps/NNN/model), phase-aligned by the twin to the measured coil current"
        aligned = True
    else:
        _, aligned, how = plan.phase.get((k, p.index), (0.0, False, "not phase-aligned"))
        how = f"offline re-simulation (model.Model, model.SineDrive), {how}"
    return Waveform(
        index=p.index,
        source="live twin" if twin else "offline re-simulation",
        phase_aligned=aligned,
        note=how,
        window=w,
        measured={c: a for c, (a, _) in pairs.items()},
        model={c: b for c, (_, b) in pairs.items()},
    )


class _ByKey:
    """The model runs' results by (session, step, variant), taken from `results` (a function
    that waits for them: the runs under way) at the first look-up."""

    def __init__(self, plan: Plan, results: Results) -> None:
        self.plan = plan
        self.results = results
        self._got: dict[tuple[int, int, str], dict[str, Any]] | None = None

    def get(self, key: tuple[int, int, str]) -> dict[str, Any] | None:
        if self._got is None:
            got = self.results() if callable(self.results) else self.results
            self._got = dict(zip(self.plan.keys, got))
        return self._got.get(key)


def _flows(k: int, sr: SessionReport, plan: Plan, by_key: _ByKey) -> None:
    """Each step's model flow and steadiness per variant."""
    for st in sr.steps:
        for v in plan.variants:
            r = by_key.get((k, st.point.index, v))
            if r is not None:
                st.flows_lpm[v] = float(r["flow_lpm"])
                st.steady[v] = bool(r["steady"])


def _session_report(k: int, s: SessionLike, plan: Plan, by_key: _ByKey) -> SessionReport:
    """Session k's report without its model flows (`_flows`): with the live twin it reads no
    model run (the stored series are the model), so it is made while they run."""
    prov = provenance(s)
    points = session_points(s)
    axis = swept_axis(points)
    reader = reader_of(s)
    twin = has_twin(s)
    steps: list[StepReport] = []
    pooled: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {c: [] for c in CHANNELS}
    waves: list[Waveform] = []
    for p in points:
        w = plan.windows[(k, p.index)]
        sr = StepReport(point=p, window=w)
        cw = cycles_of(w, p.conditions.frequency_hz)
        wave = None if twin else by_key.get((k, p.index, "wave"))
        pairs = _step_pairs(reader, p, w, twin, wave)
        for ch, (meas, mod) in pairs.items():
            sel = (meas.t >= cw.t0_s) & (meas.t <= cw.t1_s)
            res, m = meas.v[sel] - mod.v[sel], meas.v[sel]
            sr.residuals[ch] = residual_stats(res, m, CHANNEL_UNITS[ch])
            pooled[ch].append((res, m))
        steps.append(sr)
        if p.index in plan.wave_steps.get(k, []):
            waves.append(_waveform(p, w, k, plan, twin, pairs))
    overall = {}
    for ch, parts in pooled.items():
        if parts:
            overall[ch] = residual_stats(
                np.concatenate([a for a, _ in parts]),
                np.concatenate([b for _, b in parts]),
                CHANNEL_UNITS[ch],
            )
    src = (
        "live twin: the session's stored model series (/steps/NNN/model, /residual)"
        if twin
        else "offline re-simulation of every completed step (the session has no live-twin "
        "series: recorded with --no-twin)"
    )
    notes = list(plan.notes.get(k, [])) + checks_notes(s)
    if any(sr.window.estimated for sr in steps):
        notes.append(
            "the last step's measure window is estimated: it ends where the measured "
            "coil current stops (the session has no live-twin series to mark it)"
        )
    return SessionReport(
        provenance=prov,
        axis=axis,
        steps=steps,
        overall=overall,
        residual_source=src,
        waveforms=waves,
        notes=notes,
    )


def build_report(sessions: Sequence[Any], plan: Plan, results: Results, options: Options) -> Report:
    """The report of `sessions` from the model runs of `plan` (`results` in its order, or a
    function that waits for them: what needs no model run is made first, the waveform figures
    of the live twin's sessions drawn, while they run)."""
    from rig import session as S

    by_key = _ByKey(plan, results)
    out = [_session_report(k, s, plan, by_key) for k, s in enumerate(sessions)]
    draw_waveforms(out)
    for k, sr in enumerate(out):
        _flows(k, sr, plan, by_key)
    return Report(
        sessions=out,
        variants=list(plan.variants),
        params_file=options.params_file,
        params_sha256=plan.params_sha256,
        generated_utc=iso_utc(_dt.datetime.now(_dt.timezone.utc)),
        package_version=S.package_version(),
        git_commit=S.git_commit(),
    )
