"""What the Runner hands the part that sets a run up and cleans it up (rig/run/run_ends.py):
the run's facts, fixed before it starts (`RunFacts`), and the Runner's other parts it works with
(`RunParts`); its calls back into the Runner are `RunCalls` (rig/run/step_results.py)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from drivers.bench.riglike import RigLike
from rig.protocol.limits import LimitsInForce

if TYPE_CHECKING:
    from rig.protocol.plan import Plan
    from rig.run.acquisition import Acquisition
    from rig.run.control import Keys
    from rig.run.drive import Drive
    from rig.run.listener import ListenerLink, RunListener
    from rig.run.prompts import Prompts
    from rig.run.safety import Monitor
    from rig.run.signals import StopSignals
    from rig.run.step_results import StepResults
    from rig.run.steps import StepBook
    from rig.run.suspend import SuspendControl
    from rig.run.terminal import Terminal

__all__ = ["RunFacts", "RunParts"]


@dataclass(frozen=True)
class RunFacts:
    """The run's facts: its plan and rig, its listener, where its session goes, whether the rig
    is closed after it, the clock's kind, the limits, the model's piston area and parameters,
    the session's extra attributes, the operator's keys and the poll interval."""

    plan: Plan
    rig: RigLike
    live: RunListener | None
    out_dir: Path
    close_rig: bool
    virtual: bool
    limits: LimitsInForce
    area_m2: float
    params_text: str
    extra_attrs: dict[str, object]
    keys: bool | Keys | None
    poll_s: float


@dataclass(frozen=True)
class RunParts:
    """The Runner's parts the set-up and cleanup work with (each owned by the Runner)."""

    terminal: Terminal
    drive: Drive
    prompts: Prompts
    acq: Acquisition
    monitor: Monitor
    link: ListenerLink | None
    book: StepBook
    stop: StopSignals
    suspend: SuspendControl
    results: deque[dict[str, float]]  # the last steps' (rig.run.results.kept_results)
    results_of: StepResults
