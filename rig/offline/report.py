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
"""
from __future__ import annotations

import base64
import datetime as _dt
import hashlib
import html
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from rig.offline.executor import ABLATIONS, Job, StepPoint, WaveJob, job_for, session_params, session_points

#: setpoints in the order a tie for the swept axis is broken
SETPOINTS = ("frequency_hz", "load_kg", "vpp_v", "accumulator_pa", "bias_v")
AXIS_LABELS = {"frequency_hz": "Frequency (Hz)", "load_kg": "Load (kg)",
               "vpp_v": "Driving voltage (Vpp)", "accumulator_pa": "Accumulator pressure (MPa)",
               "bias_v": "Bias voltage (V)"}
AXIS_SCALE = {"accumulator_pa": 1e-6}          # SI -> plotted unit (MPa); others 1
AXIS_FIGS = {"frequency_hz": "Figs 3, 6, 7", "load_kg": "Figs 4, 5"}
#: residual channels (measured name) and the units of each
CHANNELS = ("p_ch", "p_h", "p_l", "p_acc", "x_L", "v_L", "i_coil", "flow")
CHANNEL_UNITS = {"p_ch": "Pa", "p_h": "Pa", "p_l": "Pa", "p_acc": "Pa", "x_L": "m",
                 "v_L": "m/s", "i_coil": "A", "flow": "m^3/s"}
UNIT_KEY = {"Pa": "Pa", "A": "A", "m": "m", "m/s": "m_s", "m^3/s": "m3_s"}
RELATIVE = {"x_L"}                     # compared as displacement from the first sample
WAVE_PANELS = (("p_ch", 1e-6, "p_ch (MPa)"), ("p_h", 1e-6, "p_h (MPa)"),
               ("i_coil", 1.0, "i_coil (A)"), ("x_L", 1e3, "x_L (mm)"))
WAVE_CYCLES = 5                        # pump cycles shown in the waveform overlays
FLOW_METER_TAU_S = 0.05                # the flow meter's first-order lag (rig.live.twin.TwinCore default)
ERROR_MIN_LPM = 0.02                   # no percentage error below this model flow
FULL, PARAMS = "full", "params"
VARIANT_LABELS = {FULL: "full model", "eddy": "no eddy current", "inertance": "no fluid inertance",
                  "bulk": "constant bulk modulus", "prestress": "constant pre-stress",
                  PARAMS: "model with --params"}
HIDDEN_EVENTS = {"residual_windows"}   # bulky per-window rows (JSON, kept whole in the file)


class ReportError(RuntimeError):
    """A report cannot be made from these inputs; the message names the file and says why."""


# ================================================================================================
# options and data

@dataclass(frozen=True)
class Options:
    steps: tuple[int, ...] | None = None       # waveform steps; None: first, middle, last
    params_file: str | None = None
    ablations: bool = True


@dataclass(frozen=True)
class Window:
    """A step's measure window on the rig clock [s]; `estimated` when its end had to be guessed."""
    t0_s: float
    t1_s: float
    estimated: bool = False


@dataclass(frozen=True)
class Stats:
    """Residual statistics of one channel over some samples (SI units of the channel)."""
    units: str
    n: int
    bias: float
    rmse: float
    nrmse_pct: float
    r2: float

    def as_dict(self) -> dict[str, Any]:
        u = UNIT_KEY.get(self.units, self.units.replace("/", "_").replace("^", ""))
        return {f"bias_{u}": self.bias, f"rmse_{u}": self.rmse, "nrmse_pct": self.nrmse_pct,
                "r2": self.r2, "n_samples": self.n}


@dataclass
class Series:
    """Samples of one channel (t [s], value SI), NaN where not valid."""
    t: np.ndarray
    v: np.ndarray


@dataclass
class Waveform:
    """Measured and model series of one step in its measure window."""
    index: int
    source: str                      # "live twin" or "offline re-simulation"
    phase_aligned: bool
    note: str
    window: Window
    measured: dict[str, Series] = field(default_factory=dict)
    model: dict[str, Series] = field(default_factory=dict)


@dataclass
class StepReport:
    point: StepPoint
    window: Window
    flows_lpm: dict[str, float] = field(default_factory=dict)    # variant -> model flow
    steady: dict[str, bool] = field(default_factory=dict)
    residuals: dict[str, Stats] = field(default_factory=dict)

    def error_pct(self, variant: str) -> float:
        return flow_error_pct(self.point.measured.get("flow_lpm", math.nan),
                              self.flows_lpm.get(variant, math.nan))


@dataclass
class Provenance:
    path: str
    name: str
    protocol: str
    description: str
    status: str
    reason: str
    started_utc: str
    ended_utc: str
    duration_s: float | None
    n_steps: int
    steps_completed: int
    package_version: str
    git_commit: str
    host: str
    rig: str
    simulated: bool | None
    fast: bool | None
    files: dict[str, dict[str, Any]]            # /meta file -> sha256, bytes, verified
    stopped_at: dict[str, Any] | None           # an unfinished session: where and why
    events: list[dict[str, Any]]


@dataclass
class SessionReport:
    provenance: Provenance
    axis: str
    steps: list[StepReport]
    overall: dict[str, Stats]
    residual_source: str
    waveforms: list[Waveform]
    notes: list[str] = field(default_factory=list)


@dataclass
class Report:
    sessions: list[SessionReport]
    variants: list[str]
    params_file: str | None
    params_sha256: str | None
    generated_utc: str
    package_version: str
    git_commit: str
    executor: str = ""
    model_runs: int = 0
    model_wall_s: float = math.nan


# ================================================================================================
# sessions

def open_session(path: str | Path) -> Any:
    """rig.session.open with errors that name the file (missing, not HDF5, not a session, no
    completed steps)."""
    from rig import session as S
    p = Path(path)
    if not p.exists():
        raise ReportError(f"{p}: no such file")
    if not p.is_file():
        raise ReportError(f"{p}: not a file")
    try:
        s = S.open(p)
    except ValueError as e:
        raise ReportError(str(e)) from None
    try:
        s.check()                 # a damaged file fails here, before any model runs
    except S.SessionFileError as e:
        s.close()
        raise ReportError(str(e)) from None
    except OSError as e:
        raise ReportError(f"{p}: not a meha-rig session file (cannot be read as HDF5: "
                          f"{str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    try:
        points = session_points(s)
    except Exception as e:                       # noqa: BLE001 - a broken table, said plainly
        s.close()
        raise ReportError(f"{p}: its step summary cannot be read: {e}") from None
    if not points:
        status = s.status
        s.close()
        raise ReportError(f"{p}: no completed steps (session {status}): nothing to report")
    return s


def _iso(t: _dt.datetime | None) -> str:
    return "" if t is None else t.astimezone(_dt.timezone.utc).isoformat(
        timespec="milliseconds").replace("+00:00", "Z")


def _description(protocol_text: str) -> str:
    try:
        import yaml
        doc = yaml.safe_load(protocol_text)
        return str(doc.get("description", "")) if isinstance(doc, dict) else ""
    except Exception:                            # noqa: BLE001 - a description is optional
        return ""


def provenance(s: Any) -> Provenance:
    """Who, what and how of a session; for one that did not complete, where it stopped and why."""
    meta = s.meta
    files_text = s.files
    verified = s.verify()
    sha = meta.get("sha256") or {}
    files = {k: {"sha256": sha.get(k, ""), "bytes": len(v.encode("utf-8")),
                 "verified": bool(verified.get(k, False))} for k, v in files_text.items()}
    steps = s.steps
    done = [st for st in steps if st.status == "completed"]
    ev = s.events
    events = []
    for _, e in ev.iterrows():
        if str(e["kind"]) in HIDDEN_EVENTS:
            continue
        events.append({"t_s": float(e["t_s"]), "time_utc": str(e["time"]),
                       "step": int(e["step"]), "kind": str(e["kind"]),
                       "message": str(e["message"])})
    status = s.status
    stopped = None
    if status != "completed":
        bad = [st for st in steps if st.status not in ("completed", "not run")]
        st = bad[0] if bad else None
        kinds = {"trip", "aborted", "failed", "error", "interrupted", "residual_abort"}
        stopped = {"step": st.index if st else None, "step_status": st.status if st else None,
                   "step_label": (st.attrs.get("label") or "") if st else None,
                   "reason": s.reason or (st.results.get("reason", "") if st else ""),
                   "events": [e for e in events if e["kind"] in kinds]}
        if status == "crashed" and not stopped["reason"]:
            stopped["reason"] = "the writer stopped without closing the file (killed or lost power)"
    ptext = files_text.get("protocol.yaml", "")
    return Provenance(
        path=str(s.path), name=Path(s.path).stem, protocol=str(meta.get("protocol", "")),
        description=_description(ptext), status=status, reason=s.reason,
        started_utc=_iso(s.started), ended_utc=_iso(s.ended), duration_s=s.duration_s,
        n_steps=int(s.n_steps), steps_completed=len(done),
        package_version=str(meta.get("package_version", "")),
        git_commit=str(meta.get("git_commit", "")), host=str(meta.get("host", "")),
        rig=str(meta.get("rig_name", "")),
        simulated=bool(meta["rig_simulated"]) if "rig_simulated" in meta else None,
        fast=bool(meta["fast"]) if "fast" in meta else None,
        files=files, stopped_at=stopped, events=events)


def swept_axis(points: Sequence[StepPoint]) -> str:
    """The setpoint with the most distinct values (ties: frequency, load, Vpp, accumulator)."""
    def n(name: str) -> int:
        return len({round(getattr(p.conditions, name), 9) for p in points})
    return max(SETPOINTS, key=lambda a: (n(a), -SETPOINTS.index(a)))


def group_key(p: StepPoint, axis: str) -> tuple[float, ...]:
    """The other setpoints: one curve per value of them, as in the paper's figures."""
    c = p.conditions
    return tuple(round(getattr(c, a), 9) for a in SETPOINTS if a != axis)


def group_label(key: tuple[float, ...], axis: str) -> str:
    d = dict(zip([a for a in SETPOINTS if a != axis], key))
    parts = []
    if "vpp_v" in d:
        parts.append(f"{d['vpp_v']:g} Vpp" + (f" / {d['bias_v']:g} V" if "bias_v" in d else ""))
    elif "bias_v" in d:
        parts.append(f"bias {d['bias_v']:g} V")
    if "accumulator_pa" in d:
        parts.append(f"{d['accumulator_pa'] / 1e6:g} MPa")
    if "load_kg" in d:
        parts.append(f"{d['load_kg']:g} kg")
    if "frequency_hz" in d:
        parts.append(f"{d['frequency_hz']:g} Hz")
    return ", ".join(parts)


class _Reader:
    """Cached reads of a session's per-step series, selected by time across neighbouring steps
    (a step's samples near its ends can be stored in the next or the previous step's group)."""

    def __init__(self, s: Any) -> None:
        self.s = s
        self.kinds = s.channels
        self.indices = {st.index for st in s.steps if st.n_samples > 0}
        self._cache: dict[tuple[int, str, str], Series | None] = {}

    def _raw(self, i: int, name: str, kind: str) -> Series | None:
        key = (i, name, kind)
        if key not in self._cache:
            try:
                c = self.s.channel(i, name, kind)
                v = np.where(c.valid, c.value, np.nan).astype(float)
                self._cache[key] = Series(np.asarray(c.time, float), v)
            except (KeyError, IndexError):
                self._cache[key] = None
        return self._cache[key]

    def has(self, kind: str, name: str) -> bool:
        return name in self.kinds.get(kind, {})

    def window(self, i: int, name: str, kind: str, t0: float, t1: float,
               around: int = 1) -> Series:
        parts = [self._raw(j, name, kind) for j in range(i - around, i + around + 1)
                 if j in self.indices]
        parts = [p for p in parts if p is not None and p.t.size]
        if not parts:
            return Series(np.empty(0), np.empty(0))
        t = np.concatenate([p.t for p in parts])
        v = np.concatenate([p.v for p in parts])
        sel = (t >= t0) & (t <= t1)
        t, v = t[sel], v[sel]
        order = np.argsort(t, kind="stable")
        t, v = t[order], v[order]
        keep = np.concatenate([[True], np.diff(t) > 0]) if t.size else np.empty(0, bool)
        return Series(t[keep], v[keep])


def _nominal_s(p: StepPoint) -> float:
    """A step's planned rig time: settle + measure (+ the ramp, in sessions recorded before the
    ramp became part of the settle)."""
    return p.lead_s + (p.measure_s if math.isfinite(p.measure_s) else 0.0)


def step_overhead_s(points: Sequence[StepPoint], last: int | None) -> float:
    """The least time a step took beyond its planned time (t_end_s - t_start_s -
    nominal) among the session's other steps: the steps without operator prompts take that."""
    over = [float(p.measured.get("t_end_s", math.nan)) - float(p.measured.get("t_start_s", math.nan))
            - _nominal_s(p) for p in points if p.index != last]
    over = [x for x in over if math.isfinite(x) and x >= 0]
    return min(over) if over else 0.0


def measure_window(reader: _Reader, p: StepPoint, last: bool, safe_state_t: Sequence[float],
                   overhead_s: float = 0.0) -> Window:
    """The measure window the runner recorded (`measure_start_s`, `measure_end_s`); in older
    sessions [t1 - measure_s, t1]: t1 is the step's end (`t_end_s`). The session's last step stays open
    until the safe state, so there t1 is the end of its live-twin model series (the twin stops at
    the end of the measure window) or, without one, `estimated`: the step's start + its planned
    time (settle + measure) + the least overhead of the other steps, at most the safe state."""
    t_end = float(p.measured.get("t_end_s", math.nan))
    t_start = float(p.measured.get("t_start_s", math.nan))
    m0 = float(p.measured.get("measure_start_s", math.nan))
    m1 = float(p.measured.get("measure_end_s", math.nan))
    if math.isfinite(m0) and math.isfinite(m1) and m1 > m0:
        return Window(m0, m1, False)            # recorded by the runner (sessions from 2026-12-15)
    measure = p.measure_s if math.isfinite(p.measure_s) else 0.0
    estimated = False
    if last:
        m = reader._raw(p.index, "x_L", "model") if reader.has("model", "x_L") else None
        if m is not None and np.isfinite(m.v).any():
            t_end = min(t_end, float(m.t[np.isfinite(m.v)][-1]))
        else:
            off = drive_off_s(reader, p, t_start, t_end)
            if off is None:
                later = [t for t in safe_state_t if t >= t_start]
                off = min([t_start + _nominal_s(p) + overhead_s] + later[:1])
            t_end = min(t_end, off)
            estimated = True
    return Window(max(t_end - measure, t_start), t_end, estimated)


def drive_off_s(reader: _Reader, p: StepPoint, t0: float, t1: float) -> float | None:
    """When the drive stopped in [t0, t1], from the measured coil current: the end of the last
    pump period whose peak-to-peak current is at least half the step's median; None if it cannot
    be told (no current, no drive, or it never stopped)."""
    f = p.conditions.frequency_hz
    ser = reader.window(p.index, "i_coil", "channels", t0, t1, around=0)
    ok = np.isfinite(ser.v)
    if f <= 0 or ok.sum() < 16:
        return None
    t, v = ser.t[ok], ser.v[ok]
    period = 1.0 / f
    k = np.floor((t - t[0]) / period).astype(int)
    edges = np.flatnonzero(np.diff(k)) + 1
    starts = np.concatenate([[0], edges])
    ptp = np.maximum.reduceat(v, starts) - np.minimum.reduceat(v, starts)
    if ptp.size < 4:
        return None
    on = ptp >= 0.5 * float(np.median(ptp))
    if on[-1] or not on.any():
        return None
    j = int(np.flatnonzero(on)[-1])
    return float(t[0] + (k[starts[j]] + 1) * period)


def cycles_of(w: Window, frequency_hz: float) -> Window:
    """The longest stretch of whole pump cycles in the window, ending at its end."""
    if frequency_hz <= 0:
        return w
    period = 1.0 / frequency_hz
    n = int(math.floor((w.t1_s - w.t0_s) / period + 1e-9))
    return Window(w.t1_s - n * period, w.t1_s, w.estimated) if n > 0 else w


# ================================================================================================
# model runs

@dataclass
class Plan:
    """Every model run of a report, and what each one is for."""
    tasks: list[Job | WaveJob] = field(default_factory=list)
    keys: list[tuple[int, int, str]] = field(default_factory=list)   # (session, step, variant)
    variants: list[str] = field(default_factory=list)
    windows: dict[tuple[int, int], Window] = field(default_factory=dict)
    wave_steps: dict[int, list[int]] = field(default_factory=dict)
    phase: dict[tuple[int, int], tuple[float, bool, str]] = field(default_factory=dict)
    notes: dict[int, list[str]] = field(default_factory=dict)
    params_sha256: str | None = None


def has_twin(s: Any) -> bool:
    return bool(s.channels.get("model"))


def default_steps(indices: Sequence[int]) -> list[int]:
    """The first, the middle and the last completed step."""
    if not indices:
        return []
    pick = [indices[0], indices[len(indices) // 2], indices[-1]]
    return sorted(set(pick))


def drive_phase(reader: _Reader, p: StepPoint, w: Window, params: Any) -> tuple[float, bool, str]:
    """The generator's phase from the measured coil current's fundamental (least squares over up
    to 10 cycles at the window's start) minus the model amplifier's lag arg G(j 2 pi f), eq 1 —
    as the live twin does. -> (phase, aligned, how)."""
    from model.electromagnetic import amplifier_response
    from rig.live.twin import fundamental_phase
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
    lag = float(np.angle(amplifier_response(f, params.K, 2 * math.pi * params.fn_amp,
                                            params.zeta, params.T_lead)))
    return phi_i - lag, True, "phase-aligned to the measured coil current's fundamental"


def plan_tasks(sessions: Sequence[Any], options: Options) -> Plan:
    """The model runs of a report: per session and completed step the full model, the four
    ablations and the --params model (operating points), and for sessions recorded without the
    live twin a waveform re-simulation of every completed step (residuals need them)."""
    from model import Model
    plan = Plan()
    plan.variants = [FULL] + (list(ABLATIONS) if options.ablations else [])
    alt = None
    if options.params_file:
        pf = Path(options.params_file)
        if not pf.is_file():
            raise ReportError(f"{pf}: no such parameter file")
        plan.params_sha256 = hashlib.sha256(pf.read_bytes()).hexdigest()
        plan.variants.append(PARAMS)
    for k, s in enumerate(sessions):
        points = session_points(s)
        try:
            params = session_params(s)
            if options.params_file:
                alt = session_params(s, options.params_file)
        except Exception as e:                   # noqa: BLE001 - OfflineError, named
            raise ReportError(f"{e}") from None
        reader = _Reader(s)
        safe_t = [float(e["t_s"]) for _, e in s.events.iterrows() if e["kind"] == "safe_state"]
        ran = [st.index for st in s.steps if st.n_samples > 0]
        last_ran = max(ran) if ran else None
        indices = [p.index for p in points]
        want = list(options.steps) if options.steps is not None else default_steps(indices)
        missing = [i for i in want if i not in indices]
        plan.notes[k] = ([f"--steps {', '.join(map(str, missing))}: not completed steps of this "
                          f"session, no waveform"] if missing else [])
        plan.wave_steps[k] = [i for i in want if i in indices]
        twin = has_twin(s)
        overhead = step_overhead_s(points, last_ran)
        for p in points:
            w = measure_window(reader, p, p.index == last_ran, safe_t, overhead)
            plan.windows[(k, p.index)] = w
            for v in plan.variants:
                if v == PARAMS:
                    job = job_for(p, alt)
                else:
                    job = job_for(p, params, () if v == FULL else (v,))
                plan.tasks.append(job)
                plan.keys.append((k, p.index, v))
            if not twin:
                phase, aligned, how = drive_phase(reader, p, w, params)
                plan.phase[(k, p.index)] = (phase, aligned, how)
                settle, _ = Model.default_timing(p.conditions.frequency_hz)
                plan.tasks.append(WaveJob(params=params, conditions=p.conditions,
                                          t0_s=w.t0_s - settle, t1_s=w.t1_s, phase_rad=phase))
                plan.keys.append((k, p.index, "wave"))
    return plan


# ================================================================================================
# statistics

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
    return Stats(units, n, float(np.mean(r)), math.sqrt(mse),
                 100.0 * math.sqrt(mse) / rng if rng > 0 else math.nan,
                 1.0 - mse / var if var > 0 else math.nan)


def flow_error_pct(measured_lpm: float, model_lpm: float) -> float:
    if not (math.isfinite(measured_lpm) and math.isfinite(model_lpm)) or abs(model_lpm) < ERROR_MIN_LPM:
        return math.nan
    return 100.0 * (measured_lpm - model_lpm) / abs(model_lpm)


def _meter_lag(t: np.ndarray, q: np.ndarray, tau: float = FLOW_METER_TAU_S) -> np.ndarray:
    """The flow meter's damping (first-order lag) on the model's instantaneous flow."""
    from scipy.signal import lfilter
    if q.size < 2 or tau <= 0:
        return q
    a = math.exp(-float(t[1] - t[0]) / tau)
    y, _ = lfilter([1 - a], [1, -a], q, zi=[a * q[0]])
    return y


def twin_pairs(reader: _Reader, i: int, ch: str, w: Window) -> tuple[Series, Series]:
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


def offline_pairs(reader: _Reader, i: int, ch: str, w: Window,
                  wave: dict[str, Any]) -> tuple[Series, Series]:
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


# ================================================================================================
# the report

def build_report(sessions: Sequence[Any], plan: Plan, results: Sequence[dict[str, Any]],
                 options: Options) -> Report:
    from rig import session as S
    by_key = dict(zip(plan.keys, results))
    out = []
    for k, s in enumerate(sessions):
        prov = provenance(s)
        points = session_points(s)
        axis = swept_axis(points)
        reader = _Reader(s)
        twin = has_twin(s)
        steps: list[StepReport] = []
        pooled: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {c: [] for c in CHANNELS}
        waves: list[Waveform] = []
        for p in points:
            w = plan.windows[(k, p.index)]
            sr = StepReport(point=p, window=w)
            for v in plan.variants:
                r = by_key.get((k, p.index, v))
                if r is not None:
                    sr.flows_lpm[v] = float(r["flow_lpm"])
                    sr.steady[v] = bool(r["steady"])
            cw = cycles_of(w, p.conditions.frequency_hz)
            wave = by_key.get((k, p.index, "wave"))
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
                sel = (meas.t >= cw.t0_s) & (meas.t <= cw.t1_s)
                res, m = meas.v[sel] - mod.v[sel], meas.v[sel]
                sr.residuals[ch] = residual_stats(res, m, CHANNEL_UNITS[ch])
                pooled[ch].append((res, m))
            steps.append(sr)
            if p.index in plan.wave_steps.get(k, []):
                if twin:
                    how = "live twin (stored /steps/NNN/model), phase-aligned by the twin to the measured coil current"
                    aligned = True
                else:
                    _, aligned, how = plan.phase.get((k, p.index), (0.0, False, "not phase-aligned"))
                    how = f"offline re-simulation (model.Model, model.SineDrive), {how}"
                waves.append(Waveform(index=p.index, source="live twin" if twin else "offline re-simulation",
                                      phase_aligned=aligned, note=how, window=w,
                                      measured={c: a for c, (a, _) in pairs.items()},
                                      model={c: b for c, (_, b) in pairs.items()}))
        overall = {}
        for ch, parts in pooled.items():
            if parts:
                overall[ch] = residual_stats(np.concatenate([a for a, _ in parts]),
                                             np.concatenate([b for _, b in parts]),
                                             CHANNEL_UNITS[ch])
        src = ("live twin: the session's stored model series (/steps/NNN/model, /residual)" if twin
               else "offline re-simulation of every completed step (the session has no live-twin "
                    "series: recorded with --no-twin)")
        notes = list(plan.notes.get(k, []))
        if any(sr.window.estimated for sr in steps):
            notes.append("the last step's measure window is estimated: it ends where the measured "
                         "coil current stops (the session has no live-twin series to mark it)")
        out.append(SessionReport(provenance=prov, axis=axis, steps=steps, overall=overall,
                                 residual_source=src, waveforms=waves, notes=notes))
    return Report(sessions=out, variants=list(plan.variants), params_file=options.params_file,
                  params_sha256=plan.params_sha256,
                  generated_utc=_iso(_dt.datetime.now(_dt.timezone.utc)),
                  package_version=S._package_version(), git_commit=S._git_commit())


# ================================================================================================
# JSON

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


def _num(d: dict[str, Any], k: str) -> float:
    v = d.get(k, math.nan)
    return float(v) if v is not None else math.nan


def step_json(sr: StepReport, variants: Sequence[str]) -> dict[str, Any]:
    p, c = sr.point, sr.point.conditions
    d: dict[str, Any] = {
        "step": p.index, "label": p.label, "status": p.status,
        "frequency_hz": c.frequency_hz, "vpp_v": c.vpp_v, "bias_v": c.bias_v,
        "accumulator_mpa": c.accumulator_pa / 1e6, "load_kg": c.load_kg,
        "measure_window_s": [sr.window.t0_s, sr.window.t1_s],
        "measure_window_estimated": sr.window.estimated,
        "flow_lpm": _num(p.measured, "flow_lpm"),
        "flow_meter_lpm": _num(p.measured, "flow_meter_lpm"),
        "flow_live_model_lpm": _num(p.measured, "flow_model_lpm"),
        "flow_live_error_pct": _num(p.measured, "flow_error_pct"),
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
    d = np.array([_num(sr.point.measured, "flow_lpm") - sr.flows_lpm.get(variant, math.nan)
                  for sr in steps])
    ok, okd = np.isfinite(e), np.isfinite(d)
    return {"label": VARIANT_LABELS[variant],
            "flow_error_rms_pct": float(np.sqrt(np.mean(e[ok] ** 2))) if ok.any() else math.nan,
            "flow_error_mean_abs_pct": float(np.mean(np.abs(e[ok]))) if ok.any() else math.nan,
            "flow_error_rms_lpm": float(np.sqrt(np.mean(d[okd] ** 2))) if okd.any() else math.nan,
            "steps_with_error": int(ok.sum())}


def report_json(rep: Report) -> dict[str, Any]:
    sessions = []
    for sr in rep.sessions:
        pv = sr.provenance
        sessions.append({
            "name": pv.name, "path": pv.path, "protocol": pv.protocol,
            "description": pv.description, "status": pv.status, "reason": pv.reason,
            "stopped_at": pv.stopped_at, "started_utc": pv.started_utc, "ended_utc": pv.ended_utc,
            "duration_s": pv.duration_s, "n_steps": pv.n_steps,
            "steps_completed": pv.steps_completed, "package_version": pv.package_version,
            "git_commit": pv.git_commit, "host": pv.host, "rig": pv.rig,
            "rig_simulated": pv.simulated, "fast": pv.fast, "files": pv.files,
            "events": pv.events, "swept_axis": sr.axis, "residual_source": sr.residual_source,
            "notes": sr.notes,
            "model_variants": {v: variant_summary(sr.steps, v) for v in rep.variants},
            "residuals_overall": {ch: st.as_dict() for ch, st in sr.overall.items()},
            "waveforms": [{"step": w.index, "source": w.source, "phase_aligned": w.phase_aligned,
                           "note": w.note, "measure_window_s": [w.window.t0_s, w.window.t1_s]}
                          for w in sr.waveforms],
            "steps": [step_json(s, rep.variants) for s in sr.steps],
        })
    return _clean({
        "report": {"generated_utc": rep.generated_utc, "package_version": rep.package_version,
                   "git_commit": rep.git_commit, "executor": rep.executor,
                   "model_runs": rep.model_runs, "model_wall_s": rep.model_wall_s,
                   "params_file": rep.params_file, "params_sha256": rep.params_sha256,
                   "model_variants": {v: VARIANT_LABELS[v] for v in rep.variants}},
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
    })


# ================================================================================================
# figures (matplotlib, Agg)

def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _style(ax, xlabel: str, ylabel: str) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, linestyle=":", linewidth=0.6)
    ax.tick_params(direction="in", top=True, right=True)


def _png(fig, dpi: int = 90) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    _plt().close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
VARIANT_STYLE = {FULL: ("tab:red", "-"), "eddy": ("tab:blue", "--"),
                 "inertance": ("tab:green", "-."), "bulk": ("tab:purple", ":"),
                 "prestress": ("tab:orange", (0, (5, 1, 1, 1))), PARAMS: ("black", "--")}


def _curves(sr: SessionReport) -> list[tuple[str, list[StepReport]]]:
    groups: dict[tuple, list[StepReport]] = {}
    for s in sr.steps:
        groups.setdefault(group_key(s.point, sr.axis), []).append(s)
    out = []
    for key in sorted(groups):
        ss = sorted(groups[key], key=lambda s: getattr(s.point.conditions, sr.axis))
        out.append((group_label(key, sr.axis), ss))
    return out


def _x(s: StepReport, axis: str) -> float:
    return getattr(s.point.conditions, axis) * AXIS_SCALE.get(axis, 1.0)


def _each_curve(plt, sessions: Sequence[SessionReport], axis: str, multi: bool):
    """(session number, colour, label, steps, x) of every curve: one per session and group of
    the other setpoints, colours cycling over all of them."""
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    n = 0
    for si, sr in enumerate(sessions):
        for label, ss in _curves(sr):
            yield (si, colours[n % len(colours)], f"{sr.provenance.name}: {label}" if multi else label,
                   ss, [_x(s, axis) for s in ss])
            n += 1


def fig_sweep(sessions: Sequence[SessionReport], axis: str, variants: Sequence[str],
              multi: bool) -> str:
    """Flow against the swept variable: measured (markers) and model (lines), one curve per
    session and group of the other setpoints (Figs 3-7)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    n = 0
    for si, c, lab, ss, x in _each_curve(plt, sessions, axis, multi):
        n += 1
        ax.plot(x, [_num(s.point.measured, "flow_lpm") for s in ss], MARKERS[si % len(MARKERS)],
                color=c, markersize=5, label=f"{lab} measured")
        ax.plot(x, [s.flows_lpm.get(FULL, math.nan) for s in ss], "-", color=c, linewidth=1.2,
                label=f"{lab} model")
        if PARAMS in variants:
            ax.plot(x, [s.flows_lpm.get(PARAMS, math.nan) for s in ss], "--", color=c,
                    linewidth=1.0, label=f"{lab} model (--params)")
    _style(ax, AXIS_LABELS[axis], "Flow rate (L min$^{-1}$)")
    ax.set_ylim(bottom=0)
    ax.legend(frameon=False, fontsize=6.5, ncol=2 if n > 4 else 1)
    fig.tight_layout()
    return _png(fig)


def fig_error(sessions: Sequence[SessionReport], axis: str, variants: Sequence[str],
              multi: bool) -> str:
    """Flow error (measured - model)/model against the swept variable (Fig 9)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    n = 0
    for si, c, lab, ss, x in _each_curve(plt, sessions, axis, multi):
        n += 1
        ax.plot(x, [s.error_pct(FULL) for s in ss], "-" + MARKERS[si % len(MARKERS)], color=c,
                markersize=4, label=lab)
        if PARAMS in variants:
            ax.plot(x, [s.error_pct(PARAMS) for s in ss], "--", color=c, linewidth=1.0,
                    label=f"{lab} (--params)")
    ax.axhline(0.0, color="0.5", linewidth=0.8)
    _style(ax, AXIS_LABELS[axis], "Flow rate error (%)")
    ax.legend(frameon=False, fontsize=6.5, ncol=2 if n > 4 else 1)
    fig.tight_layout()
    return _png(fig)


def fig_ablation(sr: SessionReport, variants: Sequence[str], error: bool) -> str:
    """Figs 8 (flow) and 9 (error): every model variant, one panel per group of setpoints."""
    plt = _plt()
    curves = _curves(sr)
    ncol = min(3, len(curves))
    nrow = math.ceil(len(curves) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.3 * ncol, 2.7 * nrow), squeeze=False)
    for ax, (label, ss) in zip(axes.flat, curves):
        x = [_x(s, sr.axis) for s in ss]
        if not error:
            ax.plot(x, [_num(s.point.measured, "flow_lpm") for s in ss], "ko", markersize=4,
                    markerfacecolor="none", label="measured")
        for v in variants:
            col, ls = VARIANT_STYLE[v]
            y = [s.error_pct(v) if error else s.flows_lpm.get(v, math.nan) for s in ss]
            ax.plot(x, y, color=col, linestyle=ls, marker=".", linewidth=1.1, label=VARIANT_LABELS[v])
        if error:
            ax.axhline(0.0, color="0.5", linewidth=0.8)
        _style(ax, AXIS_LABELS[sr.axis], "Flow error (%)" if error else "Flow (L min$^{-1}$)")
        ax.set_title(label, fontsize=8)
        ax.xaxis.label.set_size(8)
        ax.yaxis.label.set_size(8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(curves):]:
        ax.set_visible(False)
    axes.flat[0].legend(frameon=False, fontsize=6)
    fig.tight_layout()
    return _png(fig)


def _decimate(t: np.ndarray, v: np.ndarray, n: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    if t.size <= n:
        return t, v
    k = int(math.ceil(t.size / n))
    return t[::k], v[::k]


def fig_waveform(w: Waveform, frequency_hz: float) -> str:
    """Measured against model in the step's last WAVE_CYCLES pump cycles (x_L over the whole
    measure window)."""
    plt = _plt()
    panels = [p for p in WAVE_PANELS if p[0] in w.measured]
    fig, axes = plt.subplots(len(panels), 1, figsize=(6.4, 1.55 * len(panels) + 0.5),
                             squeeze=False)
    t1 = w.window.t1_s
    t0 = t1 - WAVE_CYCLES / frequency_hz if frequency_hz > 0 else w.window.t0_s
    for ax, (ch, scale, label) in zip(axes[:, 0], panels):
        lo = w.window.t0_s if ch == "x_L" else t0
        for ser, style, lab in ((w.measured[ch], dict(color="k", marker=".", markersize=3,
                                                      linewidth=0.8), "measured"),
                                (w.model[ch], dict(color="tab:red", linewidth=1.2), "model")):
            sel = (ser.t >= lo) & (ser.t <= t1)
            t, v = _decimate(ser.t[sel], ser.v[sel])
            ax.plot((t - t1) * 1e3, v * scale, label=lab, **style)
        ax.set_ylabel(label, fontsize=8)
        ax.grid(True, linestyle=":", linewidth=0.6)
        ax.tick_params(direction="in", top=True, right=True, labelsize=7)
    axes[-1, 0].set_xlabel("Time before the end of the measure window (ms)", fontsize=8)
    axes[0, 0].legend(frameon=False, fontsize=7, loc="upper right")
    fig.tight_layout()
    return _png(fig)


# ================================================================================================
# HTML

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;
max-width:1150px;color:#222;line-height:1.4;padding:0 1em}
h1{font-size:1.6em}h2{margin-top:2em;border-bottom:1px solid #ccc}h3{margin-top:1.4em}
table{border-collapse:collapse;font-size:.82em;margin:.6em 0}
td,th{border:1px solid #ccc;padding:.2em .45em;text-align:right}
th{background:#f3f3f3}td.l,th.l{text-align:left}
.bad{color:#b00;font-weight:bold}.note{color:#555;font-size:.9em}
figure{margin:1em 0}figcaption{font-size:.85em;color:#444}
img{max-width:100%;height:auto;border:1px solid #eee}
.side{display:flex;gap:1.5em;flex-wrap:wrap}.side>div{flex:1 1 420px;min-width:0}
"""

#: marks each image as loaded (naturalWidth > 0) in the DOM: tests render the page in headless
#: Chromium and read these attributes
LOAD_SCRIPT = """
<script>
function markImages(){var im=document.images,ok=0;for(var k=0;k<im.length;k++){
var g=im[k].complete&&im[k].naturalWidth>0;im[k].setAttribute('data-loaded',g?'1':'0');if(g)ok++;}
document.body.setAttribute('data-images-total',String(im.length));
document.body.setAttribute('data-images-loaded',String(ok));}
window.addEventListener('load',markImages);
</script>
"""


def _e(x: Any) -> str:
    return html.escape(str(x))


def _f(x: Any, fmt: str = ".4g") -> str:
    if x is None:
        return "–"
    try:
        v = float(x)
    except (TypeError, ValueError):
        return _e(x)
    return "–" if not math.isfinite(v) else format(v, fmt)


def _table(head: Sequence[str], rows: Sequence[Sequence[Any]], left: int = 0) -> str:
    h = "".join(f"<th{' class=l' if j < left else ''}>{_e(c)}</th>" for j, c in enumerate(head))
    body = "".join("<tr>" + "".join(f"<td{' class=l' if j < left else ''}>{c}</td>"
                                    for j, c in enumerate(r)) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def _img(b64: str, caption: str, alt: str) -> str:
    return (f'<figure><img alt="{_e(alt)}" src="data:image/png;base64,{b64}">'
            f"<figcaption>{caption}</figcaption></figure>")


def _provenance_html(pv: Provenance) -> str:
    st = pv.status
    cls = "" if st == "completed" else " class=bad"
    rows = [("file", _e(pv.path)), ("protocol", _e(f"{pv.protocol} — {pv.description}")),
            ("status", f"<span{cls}>{_e(st)}</span>" + (f": {_e(pv.reason)}" if pv.reason else "")),
            ("steps completed", f"{pv.steps_completed} of {pv.n_steps}"),
            ("started / ended (UTC)", _e(f"{pv.started_utc} / {pv.ended_utc or '–'}")),
            ("duration", f"{_f(pv.duration_s, '.1f')} s"),
            ("rig", _e(f"{pv.rig}" + (" (simulated" + (", fast" if pv.fast else "") + ")"
                                      if pv.simulated else ""))),
            ("package version / git commit", _e(f"{pv.package_version} / {pv.git_commit or '–'}")),
            ("host", _e(pv.host))]
    for name, d in pv.files.items():
        ok = "" if d["verified"] else ' <span class=bad>(does not match its stored hash)</span>'
        rows.append((f"/meta/{name} SHA-256", f"<code>{_e(d['sha256'])}</code>{ok}"))
    out = _table(["", ""], [(_e(a), b) for a, b in rows], left=2)
    if pv.stopped_at:
        sa = pv.stopped_at
        where = (f"step {sa['step']} ({sa['step_status']})" if sa.get("step") is not None
                 else "before any step")
        out += f"<p class=bad>Stopped at {_e(where)}: {_e(sa.get('reason') or 'no reason recorded')}</p>"
        if sa.get("events"):
            out += _table(["t (s)", "step", "kind", "message"],
                          [(_f(e["t_s"], ".3f"), e["step"], _e(e["kind"]), _e(e["message"]))
                           for e in sa["events"]], left=0)
    return out


def _steps_html(sr: SessionReport, variants: Sequence[str]) -> str:
    head = ["step", "f (Hz)", "Vpp (V)", "bias (V)", "acc (MPa)", "load (kg)", "measured (L/min)",
            "meter (L/min)", "live twin (L/min)", "model (L/min)", "error (%)"]
    abl = [v for v in variants if v in ABLATIONS]
    head += [f"{VARIANT_LABELS[v]} (L/min)" for v in abl]
    if PARAMS in variants:
        head += ["--params model (L/min)", "--params error (%)"]
    rows = []
    for s in sr.steps:
        c, m = s.point.conditions, s.point.measured
        r = [str(s.point.index), _f(c.frequency_hz, "g"), _f(c.vpp_v, "g"), _f(c.bias_v, "g"),
             _f(c.accumulator_pa / 1e6, "g"), _f(c.load_kg, "g"), _f(m.get("flow_lpm"), ".4f"),
             _f(m.get("flow_meter_lpm"), ".4f"), _f(m.get("flow_model_lpm"), ".4f"),
             _f(s.flows_lpm.get(FULL), ".4f") + ("" if s.steady.get(FULL, True) else " (not steady)"),
             _f(s.error_pct(FULL), "+.2f")]
        r += [_f(s.flows_lpm.get(v), ".4f") for v in abl]
        if PARAMS in variants:
            r += [_f(s.flows_lpm.get(PARAMS), ".4f"), _f(s.error_pct(PARAMS), "+.2f")]
        rows.append(r)
    return _table(head, rows)


def _stats_cells(st: Stats) -> list[str]:
    return [_f(st.bias, ".4g"), _f(st.rmse, ".4g"), _f(st.nrmse_pct, ".3g"), _f(st.r2, ".4f"),
            str(st.n)]


def _residuals_html(sr: SessionReport) -> str:
    head = ["channel", "unit", "bias", "RMSE", "NRMSE (% of range)", "R²", "samples"]
    rows = [[_e(ch), _e(st.units)] + _stats_cells(st) for ch, st in sr.overall.items()]
    out = "<h4>Overall (pooled over every completed step)</h4>" + _table(head, rows, left=2)
    rows = []
    for s in sr.steps:
        for ch, st in s.residuals.items():
            rows.append([str(s.point.index), _e(ch), _e(st.units)] + _stats_cells(st))
    out += ("<details><summary>Per step and channel</summary>"
            + _table(["step"] + head, rows, left=3) + "</details>")
    return out


def _variants_html(sr: SessionReport, variants: Sequence[str]) -> str:
    rows = []
    for v in variants:
        d = variant_summary(sr.steps, v)
        rows.append([_e(d["label"]), _f(d["flow_error_rms_pct"], ".3g"),
                     _f(d["flow_error_mean_abs_pct"], ".3g"), _f(d["flow_error_rms_lpm"], ".4f"),
                     str(d["steps_with_error"])])
    return _table(["model", "RMS flow error (%)", "mean |error| (%)", "RMS error (L/min)",
                   "steps"], rows, left=1)


def report_html(rep: Report) -> str:
    multi = len(rep.sessions) > 1
    parts = [f"<!DOCTYPE html><html lang=en><head><meta charset=utf-8>"
             f"<title>MEHA validation report</title><style>{CSS}</style></head><body>"]
    names = ", ".join(s.provenance.name for s in rep.sessions)
    parts.append(f"<h1>MEHA validation report</h1><p>{_e(names)}</p>"
                 f"<p class=note>Generated {_e(rep.generated_utc)} by meha-rig "
                 f"{_e(rep.package_version)} (commit {_e(rep.git_commit or '–')}); "
                 f"{rep.model_runs} model runs on {_e(rep.executor)} in "
                 f"{_f(rep.model_wall_s, '.1f')} s."
                 + (f" --params {_e(rep.params_file)} (SHA-256 <code>{_e(rep.params_sha256)}</code>)."
                    if rep.params_file else "") + "</p>")
    # provenance, side by side
    parts.append("<h2>Sessions</h2><div class=side>")
    for sr in rep.sessions:
        parts.append(f"<div><h3>{_e(sr.provenance.name)}</h3>{_provenance_html(sr.provenance)}"
                     + "".join(f"<p class=note>{_e(n)}</p>" for n in sr.notes) + "</div>")
    parts.append("</div>")
    # sweep curves, one figure per swept axis across sessions
    parts.append("<h2>Flow: measured against model</h2>"
                 "<p class=note>Markers: measured flow (from the displacement, the session "
                 "summary's flow_lpm); lines: the offline model's operating point at the step's "
                 "setpoints. One curve per group of the other setpoints"
                 + (" and per session" if multi else "") + ".</p>")
    axes = sorted({sr.axis for sr in rep.sessions}, key=SETPOINTS.index)
    for axis in axes:
        ss = [sr for sr in rep.sessions if sr.axis == axis]
        figs = AXIS_FIGS.get(axis, "")
        parts.append(_img(fig_sweep(ss, axis, rep.variants, multi),
                          f"Flow rate against {AXIS_LABELS[axis].split(' (')[0].lower()}"
                          + (f", as in the paper's {figs}" if figs else ""), f"sweep {axis}"))
        parts.append(_img(fig_error(ss, axis, rep.variants, multi),
                          "Flow rate error 100 (measured − model)/model against the swept "
                          "variable, as in the paper's Fig 9", f"error {axis}"))
    # per session: tables, ablations, residuals, waveforms
    for sr in rep.sessions:
        name = _e(sr.provenance.name)
        parts.append(f"<h2>{name}: steps</h2>" + _steps_html(sr, rep.variants))
        if len(rep.variants) > 1:
            parts.append(f"<h3>{name}: model variants (Figs 8–9)</h3>"
                         + _variants_html(sr, rep.variants))
            parts.append(_img(fig_ablation(sr, rep.variants, error=False),
                              "Flow rate: measured and every model variant (Fig 8)",
                              f"ablation flow {sr.provenance.name}"))
            parts.append(_img(fig_ablation(sr, rep.variants, error=True),
                              "Flow rate error of every model variant (Fig 9)",
                              f"ablation error {sr.provenance.name}"))
        parts.append(f"<h3>{name}: residual statistics</h3><p class=note>Source: "
                     f"{_e(sr.residual_source)}. Residual = measured − model over the whole pump "
                     f"cycles of each step's measure window; NRMSE = RMSE / (max − min of the "
                     f"measured values); R² = 1 − mean(r²)/var(measured); x_L relative to its "
                     f"first sample. SI units.</p>" + _residuals_html(sr))
        parts.append(f"<h3>{name}: waveforms</h3>")
        by_index = {s.point.index: s for s in sr.steps}
        for w in sr.waveforms:
            c = by_index[w.index].point.conditions
            cap = (f"Step {w.index}: {c.frequency_hz:g} Hz, {c.vpp_v:g} Vpp / {c.bias_v:g} V, "
                   f"{c.accumulator_pa / 1e6:g} MPa, {c.load_kg:g} kg. Model: {_e(w.note)}.")
            parts.append(_img(fig_waveform(w, c.frequency_hz), cap,
                              f"waveform {sr.provenance.name} step {w.index}"))
    parts.append(LOAD_SCRIPT + "</body></html>")
    return "\n".join(parts)


def write_report(rep: Report, out: str | Path) -> tuple[Path, Path]:
    """report.html and report.json beside it."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    js = out.with_suffix(".json")
    from rig.session.outfiles import replace_file      # never written through a symlink at either name
    replace_file(js, json.dumps(report_json(rep), indent=1, allow_nan=False) + "\n")
    replace_file(out, report_html(rep))
    return out, js
