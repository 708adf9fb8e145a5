"""Condition monitoring across sessions (`rig trend`): the same model parameters fitted on every
session, against a baseline band, and, where a session leaves it, which part most likely changed.

Pure apart from the model runs, which go through `rig.offline.executor.Executor` (here, local processes or
Dask). docs/trend.md has the method; in short:

- **Fits.** Every session is fitted on its own with `rig.offline.fit` (least squares of the model's flow
  against each completed step's measured flow, standard errors from the Jacobian), from the
  parameters the session ran with.
- **Baseline.** The first N sessions in time (`--baseline N`) or a trend JSON written earlier
  (`--baseline FILE`). Per parameter: the mean of their fitted values, each weighed by its
  standard error (inverse-variance; trend_band.weighted_mean), and the band's sigma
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

Here: the whole trend (`run_trend`). The parts, importable from here: `trend_band` (sessions,
fits, the baseline band, flags), `trend_attribution`, `trend_output` (JSON, CSV, HTML).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from rig.offline.executor import Executor
from rig.offline.fit import FitOptions, check_names
from rig.offline.trend_attribution import (
    MIN_OBSERVABLE,
    MIN_PHASES,
    SENS_STEP,
    Attribution,
    Candidate,
    attribute,
    phases_per_cycle,
    sensitivities,
)
from rig.offline.trend_band import (
    FEATURES,
    FLAG_SIGMA,
    BandParam,
    Baseline,
    Feature,
    FeatureBand,
    Point,
    SessionFit,
    SessionRecord,
    StepFeatures,
    TrendError,
    baseline_from_file,
    baseline_to_json,
    cond_key,
    feature_sigma_floor,
    fit_session,
    make_baseline,
    points,
    read_session,
)

__all__ = [
    "CANDIDATES",
    "FLAG_SIGMA",
    "SENS_STEP",
    "MIN_OBSERVABLE",
    "MIN_PHASES",
    "FEATURES",
    "Feature",
    "phases_per_cycle",
    "TrendError",
    "StepFeatures",
    "SessionRecord",
    "cond_key",
    "read_session",
    "SessionFit",
    "fit_session",
    "BandParam",
    "FeatureBand",
    "Baseline",
    "feature_sigma_floor",
    "make_baseline",
    "baseline_to_json",
    "baseline_from_file",
    "Point",
    "points",
    "Candidate",
    "Attribution",
    "sensitivities",
    "attribute",
    "TrendOptions",
    "TrendResult",
    "default_baseline_n",
    "run_trend",
]

#: the parts `rig trend` considers by default: parameter -> what it is on the rig
CANDIDATES: dict[str, str] = {
    "V_g0": "accumulator gas volume at pre-charge (accumulator pre-charge)",
    "dV_air": "entrained air content of the oil",
    "k_R": "reed valve stiffness",
    "K": "amplifier gain",
    "sig0": "rod pre-stress",
}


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


def read_records(paths: Sequence[str | os.PathLike]) -> list[SessionRecord]:
    """The sessions' records in the order they were started (a damaged file: SessionFileError,
    before anything is computed or compiled)."""
    return sorted((read_session(p) for p in paths), key=lambda r: r.started)


def run_trend(
    paths: Sequence[str | os.PathLike],
    options: TrendOptions,
    executor: Executor,
    progress: Callable[[str], None] | None = None,
    records: list[SessionRecord] | None = None,
) -> TrendResult:
    """records: the sessions already read (read_records), else read here."""
    say = progress or (lambda s: None)
    names = tuple(check_names(list(options.names)))
    from model.params import ParameterSet

    specs = ParameterSet().specs
    for c in options.candidates:
        if c not in specs:
            raise TrendError(
                f"--candidates: unknown parameter '{c}' (the parameters are in "
                f"model/parameters.yaml)"
            )
    records = records if records is not None else read_records(paths)
    if options.baseline_file is None:
        nb = (
            options.baseline_n
            if options.baseline_n is not None
            else default_baseline_n(len(records))
        )
        if not 2 <= nb <= len(records):
            raise TrendError(
                f"--baseline {nb}: allowed 2..{len(records)} (the number of sessions "
                f"given), or a trend JSON file"
            )
    fits = []
    for k, r in enumerate(records):
        say(f"[{k + 1}/{len(records)}] fitting {', '.join(names)} on {Path(r.path).name}")
        fits.append(fit_session(r.source or r.path, r, names, executor, options.fit))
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
            key = tuple(cond_key(s.conditions) for s in steps)
            if key not in cache:
                say(f"sensitivities of {', '.join(options.candidates)} at {len(steps)} steps")
                cache[key] = sensitivities(
                    steps, base, options.candidates, executor, options.fit.rtol
                )
            f0, J = cache[key]
            attrs.append(
                attribute(k, fits[k].record, baseline, f0, J, options.candidates, CANDIDATES)
            )
    return TrendResult(tuple(fits), baseline, tuple(pts), tuple(attrs), options)
