"""What a session export holds, whatever the format: channels with their sources, grouped by
acquisition and time base (`Group`), the steps' boundaries and setpoints (`StepBound`), the
provenance and stored files (`ExportData`); and the helpers every writer uses.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

#: kind names on the command line -> the session's kinds
KIND_NAMES = {"measured": "channels", "model": "model", "residual": "residual"}
KIND_LABEL = {v: k for k, v in KIND_NAMES.items()}
#: relative spread of the sample intervals below which a time base counts as uniform (TDMS
#: wf_increment): the --fast clock's stamps are multiples of 1 ms up to float rounding (~1e-13
#: relative); a real bench's receive stamps jitter by ~1e-2 and get an explicit time channel
UNIFORM_RTOL = 1e-9


class ExportError(ValueError):
    """The export cannot be made as asked; the message names the file, the option and what is
    allowed."""


@dataclass(frozen=True)
class ChannelSource:
    """Where a channel's samples came from."""

    acquisition: str  # can_sync | analog_input | flowmeter | twin | other
    instrument: str  # e.g. "pressure transmitter", "Promass 83 flow meter"
    bus: str  # "CAN (CANopen)", "RS-485 (Modbus RTU)", "model", ""
    address: str  # "node 0x12", "node 0x30 input 1", "register 2008 (PDU)", ""

    def describe(self) -> str:
        parts = [self.instrument] + [p for p in (self.address, self.bus) if p]
        return ", ".join(parts)


@dataclass(frozen=True)
class ChannelData:
    name: str
    units: str
    source: ChannelSource
    value: np.ndarray  # float64, as recorded (NaN where the writer had no reading)
    valid: np.ndarray  # bool


@dataclass(frozen=True)
class StepBound:
    """A step's boundaries on the rig clock and its setpoints."""

    index: int
    status: str
    t_start_s: float
    t_end_s: float
    measure_start_s: float
    measure_end_s: float
    setpoints: dict[str, float]
    label: str = ""
    #: the step's suspensions (rig.run.suspend): [t0_s, t1_s] each, the samples between them in
    #: the step's data but in none of its results (t1_s None: the run ended suspended)
    suspended: tuple[tuple[float, float], ...] = ()
    #: the step's results with their expanded uncertainties (X and X_U, k = 2; E_n with a
    #: twin): name -> value in UNCERTAIN_UNITS' unit (issue 28)
    results: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Group:
    """Channels of one kind sampled on one time base, the selected steps one after another."""

    kind: str  # channels | model | residual
    acquisition: str
    name: str  # unique in the export: measured_can_sync, model_twin, ...
    time_s: np.ndarray
    step: np.ndarray  # the step of each sample (int32)
    channels: tuple[ChannelData, ...]

    @property
    def comment(self) -> str:
        srcs = sorted({c.source.describe() for c in self.channels})
        return (
            f"{KIND_LABEL.get(self.kind, self.kind)} samples, acquisition {self.acquisition}"
            f" ({rate_text(self.time_s)}): " + "; ".join(srcs)
        )

    def step_slices(self) -> list[tuple[int, int, int]]:
        """(step, first sample, end sample) of each step's run of samples."""
        if self.step.size == 0:
            return []
        cut = np.flatnonzero(np.diff(self.step)) + 1
        starts = np.concatenate([[0], cut])
        ends = np.concatenate([cut, [self.step.size]])
        return [(int(self.step[a]), int(a), int(b)) for a, b in zip(starts, ends)]


@dataclass(frozen=True)
class ExportData:
    path: Path
    status: str  # completed / aborted / failed / crashed / running
    crashed: bool
    reason: str
    started: _dt.datetime | None
    provenance: dict[str, str | int | float | bool]
    files: dict[str, str]  # protocol.yaml, rig.yaml, parameters.yaml, ... verbatim
    steps: tuple[StepBound, ...]
    groups: tuple[Group, ...]


def rate_text(t: np.ndarray) -> str:
    if t.size < 2:
        return "1 sample" if t.size == 1 else "no samples"
    d = np.diff(t)
    d = d[d > 0]
    if not d.size:
        return f"{t.size} samples"
    return f"{1.0 / float(np.median(d)):.4g} Hz"


def uniform_increment(t: np.ndarray) -> float | None:
    """The sample interval if t is uniform to UNIFORM_RTOL, else None."""
    if t.size < 2:
        return None
    d = np.diff(t)
    dt = float(np.median(d))
    if dt <= 0 or np.max(np.abs(d - dt)) > UNIFORM_RTOL * dt:
        return None
    return (float(t[-1]) - float(t[0])) / (t.size - 1)


def step_comment(b: StepBound) -> str:
    """The step as one JSON object (NaN as null)."""
    d = {
        "step": b.index,
        "status": b.status,
        "label": b.label,
        "t_start_s": b.t_start_s,
        "t_end_s": b.t_end_s,
        "measure_start_s": b.measure_start_s,
        "measure_end_s": b.measure_end_s,
        **b.setpoints,
        "suspended": [[t0, t1 if math.isfinite(t1) else None] for t0, t1 in b.suspended],
        **({"results": _nulls(b.results)} if b.results else {}),
    }
    return json.dumps(
        {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}
    )


def _nulls(d: dict[str, float]) -> dict[str, float | None]:
    return {k: (v if math.isfinite(v) else None) for k, v in d.items()}


def result_units() -> dict[str, str]:
    """The units of the results an export carries with their uncertainties (rig.run.results)."""
    from rig.run.results import RESULT_UNITS, RESULTS

    units = {**RESULTS, **RESULT_UNITS}
    keep = {k for k in units if k.endswith("_U")} | {"flow_model_lpm", "flow_En", "model_agrees"}
    keep |= {k.removesuffix("_U") for k in keep}
    return {k: u for k, u in units.items() if k in keep}


def step_span(b: StepBound, groups: Iterable[Group]) -> tuple[float, float]:
    """A step's start and end on the rig clock: the summary's, else (an incomplete step of a
    crashed session) its first and last sample."""
    lo, hi = b.t_start_s, b.t_end_s
    if not (math.isfinite(lo) and math.isfinite(hi)):
        ts = [g.time_s[a:e] for g in groups for (s, a, e) in g.step_slices() if s == b.index]
        ts = [t for t in ts if t.size]
        if ts:
            lo = lo if math.isfinite(lo) else float(min(t.min() for t in ts))
            hi = hi if math.isfinite(hi) else float(max(t.max() for t in ts))
    return lo, hi
