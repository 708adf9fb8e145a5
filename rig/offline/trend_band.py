"""`rig trend`'s sessions, fits, baseline band and flags: per session its steps' measured
features (`read_session`) and its own fit (`fit_session`); the baseline band of the first
sessions (`make_baseline`, or a trend JSON written earlier); each fitted value's z against it
(`points`). The method is in rig.offline.trend and docs/trend.md.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence, cast

import numpy as np

from model import Conditions, Params

from rig.offline.executor import Executor, session_points
from rig.offline.fit_data import FitError, load_sessions
from rig.offline.fit import FitOptions, FitResult, fit

if TYPE_CHECKING:
    from rig.session.source import SessionSource

#: a band's width in sigma
FLAG_SIGMA = 3.0


class TrendError(ValueError):
    """The trend cannot be made as asked; the message names the file or option."""


@dataclass(frozen=True)
class Feature:
    name: str
    summary_column: str  # in the session's /summary (measured, SI)
    model_key: str  # in OperatingPoint.as_dict()
    model_factor: float  # model value x this -> the summary's unit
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


# -- sessions --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StepFeatures:
    index: int
    conditions: Conditions
    values: tuple[float, ...]  # one per FEATURES entry, NaN where the summary has none


@dataclass(frozen=True)
class SessionRecord:
    path: str
    started: _dt.datetime
    protocol: str
    status: str
    steps: tuple[StepFeatures, ...]
    sample_rate_hz: float = 1000.0  # the CAN sensors' (the SYNC rate of the session's rig file)
    #: where it was read from if not a file (rig.session.SessionSource: a catalog's session)
    source: SessionSource | None = field(default=None, compare=False, repr=False)


def cond_key(c: Conditions) -> str:
    return (
        f"{c.frequency_hz:g} Hz {c.vpp_v:g} Vpp {c.bias_v:g} V {c.accumulator_pa / 1e6:g} MPa "
        f"{c.load_kg:g} kg"
    )


def read_session(path: str | os.PathLike[str] | SessionSource) -> SessionRecord:
    from rig import session as S

    source = path if isinstance(path, S.SessionSource) else None  # a catalog's session
    p = Path(source.path if source else cast("str | os.PathLike[str]", path))
    s = source.open_session() if source else S.open_or_raise(p, TrendError)
    with s:
        pts = session_points(s)
        steps = []
        for pt in pts:
            vals = tuple(float(pt.measured.get(f.summary_column, math.nan)) for f in FEATURES)
            steps.append(StepFeatures(pt.index, pt.conditions, vals))
        started = s.started or _dt.datetime.fromtimestamp(
            source.mtime_s() if source else p.stat().st_mtime, _dt.timezone.utc
        )
        return SessionRecord(
            str(source.path if source else p),
            started,
            s.protocol,
            s.status,
            tuple(steps),
            _sync_hz(s.files.get("rig.yaml", "")),
            source,
        )


def _sync_hz(rig_text: str) -> float:
    """The SYNC rate the session's stored rig file gave (the rig file's default if it gives none)."""
    import yaml
    from drivers.bench.rigfile_can import CanBus

    try:
        doc = yaml.safe_load(rig_text) or {}
        return float(doc.get("can", {}).get("sync_hz", CanBus.model_fields["sync_hz"].default))
    except (yaml.YAMLError, AttributeError, TypeError, ValueError):
        return float(CanBus.model_fields["sync_hz"].default)


# -- fits and the baseline band --------------------------------------------------------------------


@dataclass(frozen=True)
class SessionFit:
    record: SessionRecord
    values: dict[str, float]  # fitted, in the parameter file's unit
    std_errors: dict[str, float]
    units: dict[str, str]
    rms_after_lpm: float
    converged: bool
    model_evaluations: int
    params: Params  # the fitted set (SI)


def fit_session(
    path: str | os.PathLike[str] | SessionSource,
    record: SessionRecord,
    names: Sequence[str],
    executor: Executor,
    options: FitOptions,
    progress: Callable[[str], None] | None = None,
) -> SessionFit:
    try:
        data = load_sessions([path])
        res: FitResult = fit(data, names, executor, options, progress=progress)
    except FitError as e:
        raise TrendError(f"{path}: {e}") from None
    return SessionFit(
        record=record,
        values={p.name: p.fitted for p in res.parameters},
        std_errors={p.name: p.std_error for p in res.parameters},
        units={p.name: p.unit for p in res.parameters},
        rms_after_lpm=res.rms_after_lpm,
        converged=res.success,
        model_evaluations=res.model_evaluations,
        params=res.params,
    )


@dataclass(frozen=True)
class BandParam:
    mean: float
    sigma: float
    scatter: float  # sample standard deviation of the baseline values
    rms_se: float  # RMS of their standard errors
    unit: str


@dataclass(frozen=True)
class FeatureBand:
    """Per step (keyed by its conditions), per feature: the baseline sessions' mean and scatter."""

    mean: tuple[float, ...]
    sigma: tuple[float, ...]


@dataclass(frozen=True)
class Baseline:
    source: str  # "first 5 sessions" or the file
    sessions: tuple[str, ...]
    params: dict[str, BandParam]
    features: dict[str, FeatureBand]  # condition key -> band
    model_params: dict[str, float]  # the fitted parameters' baseline means, SI


def feature_sigma_floor(mean: float, unit: str) -> float:
    """The smallest scatter a feature's band may have: 1e-3 of its value (the rig-model flow
    difference is 2-3e-3, docs/offline.md, so a tighter band would weigh the model's own error
    above the part's), and at least the sensors' resolution (1 Pa, 1e-4 A, 1e-4 L/min)."""
    res = {"Pa": 1.0, "A": 1e-4, "L/min": 1e-4}.get(unit, 1e-12)
    return max(1e-3 * abs(mean), res)


def weighted_mean(values: np.ndarray, std_errors: np.ndarray) -> float:
    """Each session's estimate weighed by its uncertainty (issue 28): the inverse-variance mean
    sum(v / se^2) / sum(1 / se^2) where every session has a standard error (> 0), else the
    plain mean."""
    se = np.asarray(std_errors, float)
    if se.size and np.all(np.isfinite(se)) and np.all(se > 0):
        w = 1.0 / se**2
        return float(np.sum(w * values) / np.sum(w))
    return float(np.mean(values))


def make_baseline(fits: Sequence[SessionFit], names: Sequence[str], source: str) -> Baseline:
    if len(fits) < 2:
        raise TrendError(
            f"--baseline: {len(fits)} session(s) in the baseline; it needs at least 2 "
            f"(allowed: 2 .. the number of sessions given, or a trend JSON file)"
        )
    params = {}
    for n in names:
        v = np.array([f.values[n] for f in fits])
        se = np.array([f.std_errors[n] for f in fits])
        se = se[np.isfinite(se)]
        scatter = float(np.std(v, ddof=1))
        rms_se = float(np.sqrt(np.mean(se**2))) if se.size else 0.0
        params[n] = BandParam(
            weighted_mean(v, np.array([f.std_errors[n] for f in fits])),
            max(scatter, rms_se),
            scatter,
            rms_se,
            fits[0].units[n],
        )
    feats: dict[str, FeatureBand] = {}
    by_key: dict[str, list[tuple[float, ...]]] = {}
    for f in fits:
        for st in f.record.steps:
            by_key.setdefault(cond_key(st.conditions), []).append(st.values)
    for key, rows in by_key.items():
        a = np.array(rows, dtype=float)
        if a.shape[0] < 2:
            continue
        mean = np.nanmean(a, axis=0)
        sd = np.nanstd(a, axis=0, ddof=1)
        sig = tuple(
            float(max(s, feature_sigma_floor(m, ft.unit))) for s, m, ft in zip(sd, mean, FEATURES)
        )
        feats[key] = FeatureBand(tuple(float(x) for x in mean), sig)
    si = {}
    from model.params import ParameterSet

    specs = ParameterSet().specs
    for n in names:
        si[n] = float(specs[n].to_si(params[n].mean))
    return Baseline(source, tuple(f.record.path for f in fits), params, feats, si)


def baseline_to_json(b: Baseline) -> dict:
    return {
        "source": b.source,
        "sessions": list(b.sessions),
        "parameters": {n: vars(p) for n, p in b.params.items()},
        "features": {
            k: {"mean": list(v.mean), "sigma": list(v.sigma)} for k, v in b.features.items()
        },
        "feature_names": [f.name for f in FEATURES],
        "model_params_si": b.model_params,
    }


def baseline_from_file(path: Path, names: Sequence[str]) -> Baseline:
    try:
        doc = json.loads(path.read_text())
        d = doc["baseline"] if "baseline" in doc else doc
        params = {n: BandParam(**d["parameters"][n]) for n in names}
        feats = {
            k: FeatureBand(tuple(v["mean"]), tuple(v["sigma"])) for k, v in d["features"].items()
        }
        if d.get("feature_names") != [f.name for f in FEATURES]:
            raise KeyError("feature_names")
        return Baseline(
            f"{path}",
            tuple(d["sessions"]),
            params,
            feats,
            {n: float(d["model_params_si"][n]) for n in names},
        )
    except OSError as e:
        raise TrendError(f"{path}: cannot read the baseline file ({e.strerror})") from None
    except (ValueError, KeyError, TypeError) as e:
        raise TrendError(
            f"{path}: not a baseline of these parameters (a JSON written by rig "
            f"trend with --params {','.join(names)}; missing or bad: {e})"
        ) from None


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
            se2 = se**2 if math.isfinite(se) else 0.0
            den = math.sqrt(band.sigma**2 + se2)
            z = (v - band.mean) / den if den > 0 else math.inf * np.sign(v - band.mean)
            out.append(Point(k, n, v, se, float(z), bool(abs(z) >= FLAG_SIGMA)))
    return out
