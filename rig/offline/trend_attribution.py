"""`rig trend`'s attribution: which candidate part most likely changed in a flagged session.
The measured signature (each step's features against the baseline band, in its sigmas) held
against each candidate's model sensitivity (a forward difference at the baseline's parameters):
the candidate whose sensitivity explains the signature best (the largest cos^2) is named.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Mapping, Sequence

import numpy as np

from model import Params

from rig.offline.executor import Executor, Job, run_job
from rig.offline.trend_band import FEATURES, Baseline, SessionRecord, StepFeatures, cond_key

#: the relative forward step of the attribution's Jacobian: large enough that every feature's
#: change is far above the integrator's scatter (~1e-6 of the flow at rtol 1e-4, docs/offline.md),
#: small enough to stay linear over a ~10 % change
SENS_STEP = 0.05
#: a candidate whose 5 % change moves the signature by less than this many baseline sigmas (all
#: features together) cannot be seen at these steps
MIN_OBSERVABLE = 0.5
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


@dataclass(frozen=True)
class Candidate:
    name: str
    part: str
    explained: float  # cos^2 of signature and sensitivity: 0..1
    implied_change_pct: float  # the change of this parameter that fits the signature best
    norm: float  # |sensitivity| for a 5 % change, in baseline sigmas
    observable: bool


@dataclass(frozen=True)
class Attribution:
    session: int
    signature_norm: float  # |signature| in baseline sigmas
    ranking: tuple[Candidate, ...]  # best first
    evidence: tuple[str, ...]

    @property
    def best(self) -> Candidate | None:
        return next((c for c in self.ranking if c.observable), None)


def _features(op: Mapping[str, float]) -> np.ndarray:
    return np.array([float(op[f.model_key]) * f.model_factor for f in FEATURES])


def sensitivities(
    steps: Sequence[StepFeatures],
    base: Params,
    candidates: Sequence[str],
    executor: Executor,
    rtol: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(model features at `base`, [step, feature]; d features / d ln(candidate) by a forward
    difference of SENS_STEP, [candidate, step, feature]) at the steps' conditions."""
    sets = [base] + [base.replace(**{c: getattr(base, c) * (1 + SENS_STEP)}) for c in candidates]
    jobs = [Job(p, st.conditions, rtol=rtol) for p in sets for st in steps]
    outs = executor.map(run_job, jobs, desc="sensitivity")
    n = len(steps)
    f = np.array([_features(o) for o in outs]).reshape(len(sets), n, len(FEATURES))
    return f[0], (f[1:] - f[0]) / SENS_STEP


def _signature(
    record: SessionRecord, baseline: Baseline, J: np.ndarray
) -> tuple[np.ndarray, np.ndarray, list[str]] | None:
    """The session's features in baseline sigmas over its steps that match a baseline step, the
    sensitivities in the same sigmas [candidate, features] and each feature's label; None if no
    step matches. Features without a band, and phase-sensitive ones at too few samples per
    cycle, count as 0."""
    rows: list[np.ndarray] = []
    sig_rows: list[np.ndarray] = []
    labels: list[str] = []
    for si, st in enumerate(record.steps):
        band = baseline.features.get(cond_key(st.conditions))
        if band is None:
            continue
        x = np.array(st.values)
        m, s = np.array(band.mean), np.array(band.sigma)
        ok = np.isfinite(x) & np.isfinite(m) & (s > 0)
        if phases_per_cycle(st.conditions.frequency_hz, record.sample_rate_hz) < MIN_PHASES:
            ok &= ~np.array([ft.phase_sensitive for ft in FEATURES])
        sig_rows.append(np.where(ok, (x - m) / s, 0.0))
        rows.append(np.where(ok[None, :], J[:, si, :] / s[None, :], 0.0))
        labels.extend(f"step {st.index} ({cond_key(st.conditions)}) {ft.name}" for ft in FEATURES)
    if not rows:
        return None
    return np.concatenate(sig_rows), np.concatenate(rows, axis=1), labels


def _candidates(
    candidates: Sequence[str], parts: Mapping[str, str], Js: np.ndarray, sig: np.ndarray
) -> list[Candidate]:
    """Each candidate's share of the signature its sensitivity explains, the change that
    implies, and whether a SENS_STEP change is observable at these steps."""
    ss = float(sig @ sig)
    cands = []
    for c, col in zip(candidates, Js):
        cc = float(col @ col)
        norm = math.sqrt(cc) * SENS_STEP
        if cc <= 0 or ss <= 0:
            cands.append(Candidate(c, parts.get(c, c), 0.0, math.nan, norm, False))
            continue
        a = float(col @ sig) / cc
        cands.append(
            Candidate(
                c,
                parts.get(c, c),
                float((col @ sig) ** 2 / (cc * ss)),
                100.0 * a,
                norm,
                norm >= MIN_OBSERVABLE,
            )
        )
    return cands


def _evidence(
    ranking: Sequence[Candidate],
    candidates: Sequence[str],
    Js: np.ndarray,
    sig: np.ndarray,
    labels: Sequence[str],
) -> list[str]:
    """The lines that back the ranking: the largest deviations against what the best candidate
    predicts, its share against the next one's, and the candidates these steps cannot see."""
    ss = float(sig @ sig)
    ev: list[str] = []
    best = next((c for c in ranking if c.observable), None)
    if best is not None:
        col = Js[list(candidates).index(best.name)]
        pred = col * best.implied_change_pct / 100.0
        for j in np.argsort(-np.abs(sig))[:4]:
            ev.append(
                f"{labels[j]}: {sig[j]:+.1f} sigma from the baseline; a {best.implied_change_pct:+.1f} % "
                f"change of {best.name} gives {pred[j]:+.1f} sigma"
            )
        runner = next((c for c in ranking if c.observable and c.name != best.name), None)
        ev.append(
            f"{best.name} explains {100 * best.explained:.0f} % of the signature "
            f"({math.sqrt(ss):.1f} sigma over {sig.size} features)"
            + (f"; next {runner.name} {100 * runner.explained:.0f} %" if runner else "")
        )
    unseen = [c.name for c in ranking if not c.observable]
    if unseen:
        ev.append(
            f"not observable at these steps (a 5 % change moves the features by less than "
            f"{MIN_OBSERVABLE} sigma): {', '.join(unseen)}"
        )
    return ev


def attribute(
    k: int,
    record: SessionRecord,
    baseline: Baseline,
    f0: np.ndarray,
    J: np.ndarray,
    candidates: Sequence[str],
    parts: Mapping[str, str],
) -> Attribution:
    got = _signature(record, baseline, J)
    if got is None:
        return Attribution(k, math.nan, (), ("no step of this session matches a baseline step",))
    sig, Js, labels = got
    cands = _candidates(candidates, parts, Js, sig)
    ranking = tuple(sorted(cands, key=lambda c: (not c.observable, -c.explained)))
    ev = _evidence(ranking, candidates, Js, sig, labels)
    return Attribution(k, math.sqrt(float(sig @ sig)), ranking, tuple(ev))
