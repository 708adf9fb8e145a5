"""The fit's input: the completed steps of recorded sessions with a measured flow, their
setpoints, the model parameters they ran with and, for `--waveforms`, the measured samples of each
step's measure window (`load_sessions`). `rig.offline.fit` fits them.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from model import Conditions, Params

from rig.offline.executor import OfflineError, StepPoint, session_params, session_points
from rig.offline.windows import step_window

if TYPE_CHECKING:
    from rig.session import Session, SessionSource

#: waveform channels compared with --waveforms by default (a channel of both the session and the model)
WAVEFORM_CHANNELS: tuple[str, ...] = ("p_h",)
#: at most this many measured samples per step and channel (evenly thinned beyond)
MAX_WAVE_SAMPLES = 400


class FitError(ValueError):
    """The fit cannot be made as asked (unknown or non-identifiable parameter, no usable steps)."""


# -- inputs -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SessionRef:
    path: str
    sha256: str
    protocol: str
    steps_used: int


@dataclass(frozen=True)
class MeasuredWave:
    """One channel's samples over a step's measure window; time from the start of the step's
    drive ramp (the piston is recentred then), which is t = 0 of the model's run."""

    channel: str
    units: str
    t_s: np.ndarray
    value: np.ndarray

    @property
    def ptp(self) -> float:
        return float(np.ptp(self.value)) if self.value.size else math.nan


@dataclass(frozen=True)
class FitStep:
    """A recorded step as the fit sees it."""

    session: int  # index into the sessions
    index: int  # step index in its session
    conditions: Conditions
    measured_flow_lpm: float
    waves: tuple[MeasuredWave, ...] = ()


@dataclass(frozen=True)
class FitData:
    steps: tuple[FitStep, ...]
    params: Params  # what the sessions ran with (their stored parameter file)
    param_text: str | None  # that file's text (the base of the fitted file)
    sessions: tuple[SessionRef, ...]


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _measured_waves(
    session: Session, point: StepPoint, channels: Sequence[str]
) -> tuple[MeasuredWave, ...]:
    # the measure window the runner recorded (the last step's group runs on to the safe state, so
    # its t_end_s is later); older sessions: the measure_s before the step's end
    w = step_window(session, point)
    t0, t1 = w.t0_s, w.t1_s
    out = []
    for ch in channels:
        try:
            c = session.channel(point.index, ch)
        except KeyError:
            raise FitError(
                f"{session.path}: step {point.index} has no '{ch}' channel (needed by --waveforms)"
            ) from None
        t_ramp = t0 - point.lead_s
        sel = c.valid & np.isfinite(c.value) & (c.t_s >= t0) & (c.t_s <= t1)
        t, v = c.t_s[sel] - t_ramp, c.value[sel]
        if t.size > MAX_WAVE_SAMPLES:
            k = np.linspace(0, t.size - 1, MAX_WAVE_SAMPLES).round().astype(int)
            t, v = t[k], v[k]
        if t.size < 8:
            raise FitError(
                f"{session.path}: step {point.index}: only {t.size} valid '{ch}' "
                f"samples in the measure window (--waveforms needs some)"
            )
        out.append(MeasuredWave(ch, c.units, np.ascontiguousarray(t), np.ascontiguousarray(v)))
    return tuple(out)


def load_sessions(
    paths: "Sequence[str | os.PathLike[str] | SessionSource]",
    waveforms: bool = False,
    channels: Sequence[str] = WAVEFORM_CHANNELS,
) -> FitData:
    """The completed steps of every session with a finite measured flow, the sessions' model
    parameters (they must agree) and each file's SHA-256."""
    from rig import session as S

    steps: list[FitStep] = []
    refs: list[SessionRef] = []
    params: Params | None = None
    text: str | None = None
    for k, given in enumerate(paths):
        source = given if isinstance(given, S.SessionSource) else None  # a catalog's session
        path = Path(given.path if isinstance(given, S.SessionSource) else given)
        if source is None and not path.is_file():
            raise FitError(f"{path}: no such session file")
        try:
            sess = source.open_session() if source else S.open(path)
        except S.SessionFileError as e:
            raise FitError(str(e)) from None
        except (OSError, ValueError) as e:
            raise FitError(f"{path}: not a meha-rig session file ({e})") from None
        try:
            sess.check()  # a damaged file fails here, before any model runs
        except S.SessionFileError as e:
            sess.close()
            raise FitError(str(e)) from None
        with sess:
            try:
                points = session_points(sess)
                p = session_params(sess)
            except OfflineError as e:
                raise FitError(str(e)) from None
            if params is None:
                params, text = p, sess.files.get("parameters.yaml")
            elif p != params:
                diff = sorted(n for n, v in p.as_dict().items() if getattr(params, n) != v)
                raise FitError(
                    f"{path}: ran with other model parameters than {paths[0]} "
                    f"(differ: {', '.join(diff)}); fit such sessions separately"
                )
            used = 0
            for pt in points:
                q = pt.measured.get("flow_lpm", math.nan)
                if not math.isfinite(q):
                    continue
                waves = _measured_waves(sess, pt, channels) if waveforms else ()
                steps.append(FitStep(k, pt.index, pt.conditions, q, waves))
                used += 1
            sha = source.file_sha256() if source else sha256_file(path)
            refs.append(SessionRef(str(source.path if source else path), sha, sess.protocol, used))
    if not steps:
        raise FitError(f"no completed step with a measured flow in {', '.join(map(str, paths))}")
    assert params is not None
    return FitData(tuple(steps), params, text, tuple(refs))
