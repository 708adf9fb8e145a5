"""A step as the reader lists it (`StepInfo`, `Session.steps`): its setpoints, durations and
prompts from its group's attributes; its status, results and times from its /summary row, or,
for a step not ended, from whether it has data or is the current step and the writer is alive.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rig.session.layout import _STEP_NUMERIC, _text

__all__ = ["StepInfo", "step_info"]

# the /summary fields that are not a step's results (its times and reason are added back)
_FIXED = {"index", "status", "reason", "started", "ended", "t_start_s", "t_end_s", "n_samples"}
_SETPOINTS = ("frequency_hz", "vpp_v", "bias_v", "accumulator_pa", "load_kg")


@dataclass
class StepInfo:
    index: int
    setpoints: dict[str, float]  # frequency_hz, vpp_v, bias_v, accumulator_pa, load_kg
    settle_s: float
    measure_s: float
    ramp_s: float
    prompts: list[str]
    status: str  # completed/aborted/failed/incomplete/running/not run
    n_samples: int
    results: dict[str, Any] = field(default_factory=dict)
    attrs: dict[str, Any] = field(default_factory=dict)


def _prompts(a: Mapping[str, Any]) -> Any:
    """The step's prompts attribute: a JSON list (a text that is not JSON: itself, alone)."""
    prompts = a.get("prompts", "[]")
    try:
        return json.loads(prompts) if isinstance(prompts, str) else list(prompts)
    except ValueError:
        return [prompts]


def _ended(r: np.void, names: Sequence[str]) -> tuple[str, dict[str, Any]]:
    """A step's status and results from its /summary row."""
    status = _text(r["status"])
    results = {k: _text(r[k]) for k in names if k not in _FIXED and k not in _STEP_NUMERIC}
    results.update({k: _text(r[k]) for k in ("reason", "started", "ended", "t_start_s", "t_end_s")})
    return status, results


def step_info(
    i: int,
    a: dict[str, Any],
    row: np.void | None,
    names: Sequence[str],
    n: int,
    alive: bool,
    current_step: Callable[[], int],
) -> StepInfo:
    """Step i from its group's attributes `a` (texts decoded), its /summary row (None: not
    ended; `names`: the row's fields) and its number of samples `n`. alive: the file's writer
    is still writing it; current_step(): the step /state says is current."""
    if row is not None:
        status, results = _ended(row, names)
    else:
        results = {}
        if n or current_step() == i:
            status = "running" if alive else "incomplete"
        else:
            status = "not run"
    return StepInfo(
        index=i,
        setpoints={k: float(a[k]) for k in _SETPOINTS if k in a},
        settle_s=float(a.get("settle_s", math.nan)),
        measure_s=float(a.get("measure_s", math.nan)),
        ramp_s=float(a.get("ramp_s", math.nan)),
        prompts=_prompts(a),
        status=status,
        n_samples=n,
        results=results,
        attrs=a,
    )
