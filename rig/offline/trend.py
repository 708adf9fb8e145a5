"""Condition monitoring across sessions (`rig trend`): the same model parameters fitted on every
session, against a baseline band, and, where a session leaves it, which part most likely changed.

Pure apart from the model runs, which go through `rig.offline.executor.Executor` (here, local processes or
Dask). docs/trend.md has the method; in short:

- **Fits.** Every session is fitted on its own with `rig.offline.fit` (least squares of the model's flow
  against each completed step's measured flow, standard errors from the Jacobian), from the
  parameters the session ran with.
- **Baseline.** The first N sessions in time (`--baseline N`) or a trend JSON written earlier
  (`--baseline FILE`). Per parameter: the mean of their fitted values and the band's sigma
  `sigma_b` = the sample standard deviation of those values (ddof 1), at least the RMS of their
  own standard errors (five sessions give a poor standard deviation; a session's own standard
  error is a floor no scatter can go under).
- **Flag.** z = (value - mean) / sqrt(sigma_b^2 + se^2); a session whose |z| >= 3 in any
  parameter is flagged.
- **Attribution.** Per step, the measured *signature*: flow, and per channel the measure
  window's mean and peak (p_ch, p_h, p_acc, coil current), each as its departure from the
  baseline sessions' mean in units of their scatter. Per candidate part, the model's
  sensitivity of the same features (its Jacobian by a +5 % forward difference, at the baseline's
  parameters, at the session's steps), in the same units. The candidate whose sensitivity
  column explains the signature best (the largest cos^2 between the two vectors: the share of
  the signature a change of that one parameter can explain) is named, with the implied change
  and the features that carry the evidence.
"""
from __future__ import annotations

import csv
import datetime as _dt
import html
import io
import json
import math
import os
from fractions import Fraction
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from model import Conditions, Params

from rig.offline.fit import FitError, FitOptions, FitResult, check_names, fit, load_sessions
from rig.offline.executor import Executor, Job, run_job

#: the parts `rig trend` considers by default: parameter -> what it is on the rig
CANDIDATES: dict[str, str] = {
    "V_g0": "accumulator gas volume at pre-charge (accumulator pre-charge)",
    "dV_air": "entrained air content of the oil",
    "k_R": "reed valve stiffness",
    "K": "amplifier gain",
    "sig0": "rod pre-stress",
}
#: a band's width in sigma
FLAG_SIGMA = 3.0
#: the relative forward step of the attribution's Jacobian: large enough that every feature's
#: change is far above the integrator's scatter (~1e-6 of the flow at rtol 1e-4, docs/offline.md),
#: small enough to stay linear over a ~10 % change
SENS_STEP = 0.05
#: a candidate whose 5 % change moves the signature by less than this many baseline sigmas (all
#: features together) cannot be seen at these steps
MIN_OBSERVABLE = 0.5


@dataclass(frozen=True)
class Feature:
    name: str
    summary_column: str            # in the session's /summary (measured, SI)
    model_key: str                 # in OperatingPoint.as_dict()
    model_factor: float            # model value x this -> the summary's unit
    unit: str
    phase_sensitive: bool = False  # a window's peak or mean of a waveform with strong harmonics


FEATURES: tuple[Feature, ...] = (
    Feature("flow", "flow_lpm", "flow_lpm", 1.0, "L/min"),
    Feature("p_ch mean", "p_ch_mean", "p_ch_mean_mpa", 1e6, "Pa", True),
    Feature("p_ch peak", "p_ch_max", "p_ch_peak_mpa", 1e6, "Pa", True),
    Feature("p_h mean", "p_h_mean", "p_h_mean_mpa", 1e6, "Pa", True),
    Feature("p_h peak", "p_h_max", "p_h_peak_mpa", 1e6, "Pa", True),
    Feature("p_acc mean", "p_acc_mean", "p_acc_mean_mpa", 1e6, "Pa"),
    Feature("i_coil peak", "i_coil_max", "i_peak_a", 1.0, "A", True),
)
#: a step whose drive frequency is locked to the sample rate (f / f_s = p / q, q small: 200 Hz at
#: 1 kHz is 1/5) samples the same q phases of every cycle, so a window's peak and mean depend on
#: where the drive's phase happens to sit on the SYNC grid (measured: i_coil peak 2.81-3.05 A and
#: p_h mean 476-635 kPa over five sessions of one 200 Hz step, against 3.149-3.152 A and
#: 484.7-485.0 kPa at 150 Hz, q = 20). Below this many phases the attribution leaves those
#: features out of the step (the band's scatter, from a few sessions, would be a poor weight).
MIN_PHASES = 20


def phases_per_cycle(frequency_hz: float, sample_rate_hz: float) -> int:
    """How many distinct phases of the drive cycle a long record at `sample_rate_hz` takes
    (q of f / f_s = p / q in lowest terms; capped at 10000 for an incommensurate pair)."""
    if not (frequency_hz > 0 and sample_rate_hz > 0):
        return 10_000
    return Fraction(frequency_hz / sample_rate_hz).limit_denominator(10_000).denominator


class TrendError(ValueError):
    """The trend cannot be made as asked; the message names the file or option."""


# -- sessions --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class StepFeatures:
    index: int
    conditions: Conditions
    values: tuple[float, ...]      # one per FEATURES entry, NaN where the summary has none


@dataclass(frozen=True)
class SessionRecord:
    path: str
    started: _dt.datetime
    protocol: str
    status: str
    steps: tuple[StepFeatures, ...]
    sample_rate_hz: float = 1000.0  # the CAN sensors' (the SYNC rate of the session's rig file)


def _cond_key(c: Conditions) -> str:
    return (f"{c.frequency_hz:g} Hz {c.vpp_v:g} Vpp {c.bias_v:g} V {c.accumulator_pa / 1e6:g} MPa "
            f"{c.load_kg:g} kg")


def read_session(path: str | os.PathLike) -> SessionRecord:
    from rig import session as S
    from rig.offline.executor import session_points
    p = Path(path)
    s = S.open_or_raise(p, TrendError)
    with s:
        pts = session_points(s)
        steps = []
        for pt in pts:
            vals = tuple(float(pt.measured.get(f.summary_column, math.nan)) for f in FEATURES)
            steps.append(StepFeatures(pt.index, pt.conditions, vals))
        started = s.started or _dt.datetime.fromtimestamp(p.stat().st_mtime, _dt.timezone.utc)
        return SessionRecord(str(p), started, s.protocol, s.status, tuple(steps),
                             _sync_hz(s.files.get("rig.yaml", "")))


def _sync_hz(rig_text: str) -> float:
    """The SYNC rate the session's stored rig file gave (the rig file's default if it gives none)."""
    import yaml
    from drivers.rigfile import CanBus
    try:
        doc = yaml.safe_load(rig_text) or {}
        return float(doc.get("can", {}).get("sync_hz", CanBus.model_fields["sync_hz"].default))
    except (yaml.YAMLError, AttributeError, TypeError, ValueError):
        return float(CanBus.model_fields["sync_hz"].default)


# -- fits and the baseline band --------------------------------------------------------------------

@dataclass(frozen=True)
class SessionFit:
    record: SessionRecord
    values: dict[str, float]       # fitted, in the parameter file's unit
    std_errors: dict[str, float]
    units: dict[str, str]
    rms_after_lpm: float
    converged: bool
    model_evaluations: int
    params: Params                 # the fitted set (SI)


def fit_session(path: str, record: SessionRecord, names: Sequence[str], executor: Executor,
                options: FitOptions, progress: Callable[[str], None] | None = None) -> SessionFit:
    try:
        data = load_sessions([path])
        res: FitResult = fit(data, names, executor, options, progress=progress)
    except FitError as e:
        raise TrendError(f"{path}: {e}") from None
    return SessionFit(record=record, values={p.name: p.fitted for p in res.parameters},
                      std_errors={p.name: p.std_error for p in res.parameters},
                      units={p.name: p.unit for p in res.parameters},
                      rms_after_lpm=res.rms_after_lpm, converged=res.success,
                      model_evaluations=res.model_evaluations, params=res.params)


@dataclass(frozen=True)
class BandParam:
    mean: float
    sigma: float
    scatter: float                 # sample standard deviation of the baseline values
    rms_se: float                  # RMS of their standard errors
    unit: str


@dataclass(frozen=True)
class FeatureBand:
    """Per step (keyed by its conditions), per feature: the baseline sessions' mean and scatter."""
    mean: tuple[float, ...]
    sigma: tuple[float, ...]


@dataclass(frozen=True)
class Baseline:
    source: str                    # "first 5 sessions" or the file
    sessions: tuple[str, ...]
    params: dict[str, BandParam]
    features: dict[str, FeatureBand]     # condition key -> band
    model_params: dict[str, float]       # the fitted parameters' baseline means, SI


def feature_sigma_floor(mean: float, unit: str) -> float:
    """The smallest scatter a feature's band may have: 1e-3 of its value (the rig-model flow
    difference is 2-3e-3, docs/offline.md, so a tighter band would weigh the model's own error
    above the part's), and at least the sensors' resolution (1 Pa, 1e-4 A, 1e-4 L/min)."""
    res = {"Pa": 1.0, "A": 1e-4, "L/min": 1e-4}.get(unit, 1e-12)
    return max(1e-3 * abs(mean), res)


def make_baseline(fits: Sequence[SessionFit], names: Sequence[str], source: str) -> Baseline:
    if len(fits) < 2:
        raise TrendError(f"--baseline: {len(fits)} session(s) in the baseline; it needs at least 2 "
                         f"(allowed: 2 .. the number of sessions given, or a trend JSON file)")
    params = {}
    for n in names:
        v = np.array([f.values[n] for f in fits])
        se = np.array([f.std_errors[n] for f in fits])
        se = se[np.isfinite(se)]
        scatter = float(np.std(v, ddof=1))
        rms_se = float(np.sqrt(np.mean(se ** 2))) if se.size else 0.0
        params[n] = BandParam(float(v.mean()), max(scatter, rms_se), scatter, rms_se,
                              fits[0].units[n])
    feats: dict[str, FeatureBand] = {}
    by_key: dict[str, list[tuple[float, ...]]] = {}
    for f in fits:
        for st in f.record.steps:
            by_key.setdefault(_cond_key(st.conditions), []).append(st.values)
    for key, rows in by_key.items():
        a = np.array(rows, dtype=float)
        if a.shape[0] < 2:
            continue
        mean = np.nanmean(a, axis=0)
        sd = np.nanstd(a, axis=0, ddof=1)
        sig = tuple(float(max(s, feature_sigma_floor(m, ft.unit)))
                    for s, m, ft in zip(sd, mean, FEATURES))
        feats[key] = FeatureBand(tuple(float(x) for x in mean), sig)
    si = {}
    from model.params import ParameterSet
    specs = ParameterSet().specs
    for n in names:
        si[n] = float(specs[n].to_si(params[n].mean))
    return Baseline(source, tuple(f.record.path for f in fits), params, feats, si)


def baseline_to_json(b: Baseline) -> dict:
    return {"source": b.source, "sessions": list(b.sessions),
            "parameters": {n: vars(p) for n, p in b.params.items()},
            "features": {k: {"mean": list(v.mean), "sigma": list(v.sigma)}
                         for k, v in b.features.items()},
            "feature_names": [f.name for f in FEATURES],
            "model_params_si": b.model_params}


def baseline_from_file(path: Path, names: Sequence[str]) -> Baseline:
    try:
        doc = json.loads(path.read_text())
        d = doc["baseline"] if "baseline" in doc else doc
        params = {n: BandParam(**d["parameters"][n]) for n in names}
        feats = {k: FeatureBand(tuple(v["mean"]), tuple(v["sigma"]))
                 for k, v in d["features"].items()}
        if d.get("feature_names") != [f.name for f in FEATURES]:
            raise KeyError("feature_names")
        return Baseline(f"{path}", tuple(d["sessions"]), params, feats,
                        {n: float(d["model_params_si"][n]) for n in names})
    except OSError as e:
        raise TrendError(f"{path}: cannot read the baseline file ({e.strerror})") from None
    except (ValueError, KeyError, TypeError) as e:
        raise TrendError(f"{path}: not a baseline of these parameters (a JSON written by rig "
                         f"trend with --params {','.join(names)}; missing or bad: {e})") from None


# -- flags -----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Point:
    session: int
    name: str
    value: float
    std_error: float
    z: float
    flagged: bool


def points(fits: Sequence[SessionFit], baseline: Baseline) -> list[Point]:
    out = []
    for k, f in enumerate(fits):
        for n, band in baseline.params.items():
            v, se = f.values[n], f.std_errors[n]
            se2 = se ** 2 if math.isfinite(se) else 0.0
            den = math.sqrt(band.sigma ** 2 + se2)
            z = (v - band.mean) / den if den > 0 else math.inf * np.sign(v - band.mean)
            out.append(Point(k, n, v, se, float(z), bool(abs(z) >= FLAG_SIGMA)))
    return out


# -- attribution -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Candidate:
    name: str
    part: str
    explained: float               # cos^2 of signature and sensitivity: 0..1
    implied_change_pct: float      # the change of this parameter that fits the signature best
    norm: float                    # |sensitivity| for a 5 % change, in baseline sigmas
    observable: bool


@dataclass(frozen=True)
class Attribution:
    session: int
    signature_norm: float          # |signature| in baseline sigmas
    ranking: tuple[Candidate, ...]  # best first
    evidence: tuple[str, ...]

    @property
    def best(self) -> Candidate | None:
        return next((c for c in self.ranking if c.observable), None)


def _features(op: Mapping[str, float]) -> np.ndarray:
    return np.array([float(op[f.model_key]) * f.model_factor for f in FEATURES])


def sensitivities(steps: Sequence[StepFeatures], base: Params, candidates: Sequence[str],
                  executor: Executor, rtol: float) -> tuple[np.ndarray, np.ndarray]:
    """(model features at `base`, [step, feature]; d features / d ln(candidate) by a forward
    difference of SENS_STEP, [candidate, step, feature]) at the steps' conditions."""
    sets = [base] + [base.replace(**{c: getattr(base, c) * (1 + SENS_STEP)}) for c in candidates]
    jobs = [Job(p, st.conditions, rtol=rtol) for p in sets for st in steps]
    outs = executor.map(run_job, jobs, desc="sensitivity")
    n = len(steps)
    f = np.array([_features(o) for o in outs]).reshape(len(sets), n, len(FEATURES))
    return f[0], (f[1:] - f[0]) / SENS_STEP


def attribute(k: int, record: SessionRecord, baseline: Baseline, f0: np.ndarray, J: np.ndarray,
              candidates: Sequence[str], parts: Mapping[str, str]) -> Attribution:
    rows: list[np.ndarray] = []
    sig_rows: list[np.ndarray] = []
    labels: list[str] = []
    for si, st in enumerate(record.steps):
        band = baseline.features.get(_cond_key(st.conditions))
        if band is None:
            continue
        x = np.array(st.values)
        m, s = np.array(band.mean), np.array(band.sigma)
        ok = np.isfinite(x) & np.isfinite(m) & (s > 0)
        if phases_per_cycle(st.conditions.frequency_hz, record.sample_rate_hz) < MIN_PHASES:
            ok &= ~np.array([ft.phase_sensitive for ft in FEATURES])
        sig_rows.append(np.where(ok, (x - m) / s, 0.0))
        rows.append(np.where(ok[None, :], J[:, si, :] / s[None, :], 0.0))
        labels.extend(f"step {st.index} ({_cond_key(st.conditions)}) {ft.name}" for ft in FEATURES)
    if not rows:
        return Attribution(k, math.nan, (), ("no step of this session matches a baseline step",))
    sig = np.concatenate(sig_rows)
    Js = np.concatenate(rows, axis=1)              # [candidate, features]
    ss = float(sig @ sig)
    cands = []
    for c, col in zip(candidates, Js):
        cc = float(col @ col)
        norm = math.sqrt(cc) * SENS_STEP
        if cc <= 0 or ss <= 0:
            cands.append(Candidate(c, parts.get(c, c), 0.0, math.nan, norm, False))
            continue
        a = float(col @ sig) / cc
        cands.append(Candidate(c, parts.get(c, c), float((col @ sig) ** 2 / (cc * ss)),
                               100.0 * a, norm, norm >= MIN_OBSERVABLE))
    ranking = tuple(sorted(cands, key=lambda c: (not c.observable, -c.explained)))
    ev: list[str] = []
    best = next((c for c in ranking if c.observable), None)
    if best is not None:
        col = Js[list(candidates).index(best.name)]
        pred = col * best.implied_change_pct / 100.0
        for j in np.argsort(-np.abs(sig))[:4]:
            ev.append(f"{labels[j]}: {sig[j]:+.1f} sigma from the baseline; a {best.implied_change_pct:+.1f} % "
                      f"change of {best.name} gives {pred[j]:+.1f} sigma")
        runner = next((c for c in ranking if c.observable and c.name != best.name), None)
        ev.append(f"{best.name} explains {100 * best.explained:.0f} % of the signature "
                  f"({math.sqrt(ss):.1f} sigma over {sig.size} features)"
                  + (f"; next {runner.name} {100 * runner.explained:.0f} %" if runner else ""))
    unseen = [c.name for c in ranking if not c.observable]
    if unseen:
        ev.append(f"not observable at these steps (a 5 % change moves the features by less than "
                  f"{MIN_OBSERVABLE} sigma): {', '.join(unseen)}")
    return Attribution(k, math.sqrt(ss), ranking, tuple(ev))


# -- the whole trend -------------------------------------------------------------------------------

@dataclass(frozen=True)
class TrendOptions:
    names: tuple[str, ...]
    baseline_n: int | None = None
    baseline_file: Path | None = None
    candidates: tuple[str, ...] = tuple(CANDIDATES)
    fit: FitOptions = field(default_factory=FitOptions)


@dataclass(frozen=True)
class TrendResult:
    fits: tuple[SessionFit, ...]
    baseline: Baseline
    points: tuple[Point, ...]
    attributions: tuple[Attribution, ...]
    options: TrendOptions

    def flagged(self) -> list[int]:
        return sorted({p.session for p in self.points if p.flagged})


def default_baseline_n(n_sessions: int) -> int:
    """Half the sessions, at least 2 and at most 5."""
    return max(2, min(5, n_sessions // 2))


def run_trend(paths: Sequence[str | os.PathLike], options: TrendOptions, executor: Executor,
              progress: Callable[[str], None] | None = None) -> TrendResult:
    say = progress or (lambda s: None)
    names = tuple(check_names(list(options.names)))
    from model.params import ParameterSet
    specs = ParameterSet().specs
    for c in options.candidates:
        if c not in specs:
            raise TrendError(f"--candidates: unknown parameter '{c}' (the parameters are in "
                             f"model/parameters.yaml)")
    records = sorted((read_session(p) for p in paths), key=lambda r: r.started)
    if options.baseline_file is None:
        nb = options.baseline_n if options.baseline_n is not None else default_baseline_n(len(records))
        if not 2 <= nb <= len(records):
            raise TrendError(f"--baseline {nb}: allowed 2..{len(records)} (the number of sessions "
                             f"given), or a trend JSON file")
    fits = []
    for k, r in enumerate(records):
        say(f"[{k + 1}/{len(records)}] fitting {', '.join(names)} on {Path(r.path).name}")
        fits.append(fit_session(r.path, r, names, executor, options.fit))
    if options.baseline_file is not None:
        baseline = baseline_from_file(options.baseline_file, names)
    else:
        baseline = make_baseline(fits[:nb], names, f"the first {nb} sessions")
    pts = points(fits, baseline)
    flagged = sorted({p.session for p in pts if p.flagged})
    attrs = []
    if flagged:
        base = fits[0].params.replace(**baseline.model_params)
        cache: dict[tuple[str, ...], tuple[np.ndarray, np.ndarray]] = {}
        for k in flagged:
            steps = fits[k].record.steps
            key = tuple(_cond_key(s.conditions) for s in steps)
            if key not in cache:
                say(f"sensitivities of {', '.join(options.candidates)} at {len(steps)} steps")
                cache[key] = sensitivities(steps, base, options.candidates, executor,
                                           options.fit.rtol)
            f0, J = cache[key]
            attrs.append(attribute(k, fits[k].record, baseline, f0, J, options.candidates,
                                   CANDIDATES))
    return TrendResult(tuple(fits), baseline, tuple(pts), tuple(attrs), options)


# -- output ----------------------------------------------------------------------------------------

def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def to_json(res: TrendResult) -> dict:
    rows = []
    for k, f in enumerate(res.fits):
        params: dict[str, dict[str, object]] = {}
        row: dict[str, object] = {"session": Path(f.record.path).name, "path": f.record.path,
               "started": f.record.started.isoformat(), "protocol": f.record.protocol,
               "status": f.record.status, "converged": f.converged,
               "rms_flow_residual_lpm": _num(f.rms_after_lpm),
               "model_evaluations": f.model_evaluations, "parameters": params}
        for p in (p for p in res.points if p.session == k):
            params[p.name] = {"value": p.value, "std_error": _num(p.std_error),
                                         "z": _num(p.z), "flagged": p.flagged,
                                         "unit": f.units[p.name]}
        row["flagged"] = any(bool(v["flagged"]) for v in params.values())
        a = next((a for a in res.attributions if a.session == k), None)
        if a is not None:
            row["attribution"] = {
                "most_likely": a.best.name if a.best else None,
                "part": a.best.part if a.best else None,
                "signature_sigma": _num(a.signature_norm),
                "ranking": [{"parameter": c.name, "part": c.part, "explained": c.explained,
                             "implied_change_pct": _num(c.implied_change_pct),
                             "sensitivity_sigma_per_5pct": _num(c.norm), "observable": c.observable}
                            for c in a.ranking],
                "evidence": list(a.evidence)}
        rows.append(row)
    return {"parameters": list(res.options.names), "flag_sigma": FLAG_SIGMA,
            "baseline": baseline_to_json(res.baseline), "sessions": rows,
            "flagged": [Path(res.fits[k].record.path).name for k in res.flagged()],
            "method": ("per session: rig fit (least squares of the model flow against the "
                       "measured flow per step); band: baseline mean +- 3 sigma_b, sigma_b = "
                       "max(sample std of the baseline fits, RMS of their standard errors); "
                       "flag: |value - mean| / sqrt(sigma_b^2 + se^2) >= 3; attribution: cos^2 "
                       "of the measured feature signature and each candidate's model sensitivity "
                       "(docs/trend.md)")}


def to_csv(res: TrendResult) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    head = ["session", "started", "protocol", "status"]
    for n in res.options.names:
        u = res.baseline.params[n].unit
        head += [f"{n} [{u}]", f"{n}_std_error [{u}]", f"{n}_z", f"{n}_flagged"]
    head += ["flagged", "most_likely_part", "explained"]
    w.writerow(head)
    for k, f in enumerate(res.fits):
        row: list[object] = [Path(f.record.path).name, f.record.started.isoformat(),
                             f.record.protocol, f.record.status]
        pts = {p.name: p for p in res.points if p.session == k}
        for n in res.options.names:
            p = pts[n]
            row += [repr(p.value), repr(p.std_error), f"{p.z:.3f}", int(p.flagged)]
        a = next((a for a in res.attributions if a.session == k), None)
        best = a.best if a else None
        row += [int(any(p.flagged for p in pts.values())), best.name if best else "",
                f"{best.explained:.3f}" if best else ""]
        w.writerow(row)
    return buf.getvalue()


def _svg_plot(res: TrendResult, name: str) -> str:
    W, H, L, R, T, B = 720, 260, 80, 20, 20, 50
    band = res.baseline.params[name]
    ts = [f.record.started.timestamp() for f in res.fits]
    t0 = ts[0]
    xs = [t - t0 for t in ts]
    pts = [p for p in res.points if p.name == name]
    ys = [p.value for p in pts]
    es = [p.std_error if math.isfinite(p.std_error) else 0.0 for p in pts]
    lo = min([y - e for y, e in zip(ys, es)] + [band.mean - 3.5 * band.sigma])
    hi = max([y + e for y, e in zip(ys, es)] + [band.mean + 3.5 * band.sigma])
    if hi <= lo:
        hi, lo = lo + 1, lo - 1
    xr = (max(xs) - min(xs)) or 1.0
    X = lambda x: L + (W - L - R) * (x - min(xs)) / xr                       # noqa: E731
    Y = lambda y: T + (H - T - B) * (hi - y) / (hi - lo)                     # noqa: E731
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" '
           f'viewBox="0 0 {W} {H}" role="img" aria-label="{html.escape(name)} against session time">']
    out.append(f'<rect x="{L}" y="{Y(band.mean + 3 * band.sigma):.1f}" width="{W - L - R}" '
               f'height="{Y(band.mean - 3 * band.sigma) - Y(band.mean + 3 * band.sigma):.1f}" '
               f'fill="#cfe8cf"><title>baseline band: mean +- 3 sigma</title></rect>')
    out.append(f'<line x1="{L}" x2="{W - R}" y1="{Y(band.mean):.1f}" y2="{Y(band.mean):.1f}" '
               f'stroke="#4a4" stroke-dasharray="4 3"/>')
    out.append(f'<line x1="{L}" x2="{L}" y1="{T}" y2="{H - B}" stroke="#333"/>'
               f'<line x1="{L}" x2="{W - R}" y1="{H - B}" y2="{H - B}" stroke="#333"/>')
    for y in (lo, band.mean, hi):
        out.append(f'<text x="{L - 6}" y="{Y(y) + 4:.1f}" text-anchor="end" font-size="11">'
                   f'{y:.5g}</text>')
    for x, y, e, p, f in zip(xs, ys, es, pts, res.fits):
        c = "#c00" if p.flagged else "#036"
        out.append(f'<line x1="{X(x):.1f}" x2="{X(x):.1f}" y1="{Y(y - e):.1f}" y2="{Y(y + e):.1f}" '
                   f'stroke="{c}"/>')
        out.append(f'<circle cx="{X(x):.1f}" cy="{Y(y):.1f}" r="{5 if p.flagged else 3.5}" fill="{c}">'
                   f'<title>{html.escape(Path(f.record.path).name)}: {y:.6g} +- {e:.2g}, '
                   f'z = {p.z:+.1f}{" FLAGGED" if p.flagged else ""}</title></circle>')
    out.append(f'<text x="{(L + W - R) / 2}" y="{H - 12}" text-anchor="middle" font-size="12">'
               f'session time, s from {html.escape(res.fits[0].record.started.isoformat())}</text>')
    out.append(f'<text x="14" y="{(T + H - B) / 2}" font-size="12" transform="rotate(-90 14 '
               f'{(T + H - B) / 2})" text-anchor="middle">{html.escape(name)} '
               f'[{html.escape(band.unit)}]</text></svg>')
    return "".join(out)


def to_html(res: TrendResult) -> str:
    e = html.escape
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>rig trend</title>"
             "<style>body{font-family:sans-serif;margin:2em;max-width:60em}"
             "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 6px;"
             "font-size:13px}.flag{color:#c00;font-weight:bold}</style></head><body>",
             f"<h1>Actuator health: {e(', '.join(res.options.names))} across "
             f"{len(res.fits)} sessions</h1>",
             f"<p>Baseline: {e(res.baseline.source)}. Band: mean ± {FLAG_SIGMA:g} σ; a session "
             f"is flagged where |value − mean| / √(σ<sub>b</sub>² + se²) ≥ {FLAG_SIGMA:g}.</p>"]
    for n in res.options.names:
        b = res.baseline.params[n]
        parts.append(f"<h2>{e(n)}</h2><p>baseline {b.mean:.6g} {e(b.unit)}, σ<sub>b</sub> "
                     f"{b.sigma:.3g} (scatter {b.scatter:.3g}, RMS standard error {b.rms_se:.3g})"
                     f"</p>" + _svg_plot(res, n))
    parts.append("<h2>Sessions</h2><table><tr><th>session</th><th>started</th>" +
                 "".join(f"<th>{e(n)}</th><th>z</th>" for n in res.options.names) +
                 "<th>most likely</th></tr>")
    for k, f in enumerate(res.fits):
        pts = {p.name: p for p in res.points if p.session == k}
        a = next((a for a in res.attributions if a.session == k), None)
        best = a.best if a else None
        cells = "".join(
            f"<td>{pts[n].value:.6g} ± {pts[n].std_error:.2g}</td>"
            f"<td class='{'flag' if pts[n].flagged else ''}'>{pts[n].z:+.1f}</td>"
            for n in res.options.names)
        parts.append(f"<tr><td>{e(Path(f.record.path).name)}</td><td>{e(f.record.started.isoformat())}"
                     f"</td>{cells}<td>{e(best.part + ' (' + best.name + ')') if best else ''}</td></tr>")
    parts.append("</table>")
    for a in res.attributions:
        f = res.fits[a.session]
        parts.append(f"<h3>{e(Path(f.record.path).name)}: "
                     f"{e(a.best.part + ' (' + a.best.name + ')') if a.best else 'no candidate'}</h3>"
                     "<table><tr><th>candidate</th><th>part</th><th>explained</th>"
                     "<th>implied change</th><th>σ per 5 %</th></tr>")
        for c in a.ranking:
            parts.append(f"<tr><td>{e(c.name)}</td><td>{e(c.part)}</td>"
                         f"<td>{100 * c.explained:.0f} %</td><td>{c.implied_change_pct:+.1f} %</td>"
                         f"<td>{c.norm:.2g}{'' if c.observable else ' (not observable)'}</td></tr>")
        parts.append("</table><ul>" + "".join(f"<li>{e(x)}</li>" for x in a.evidence) + "</ul>")
    parts.append("</body></html>")
    return "\n".join(parts)
