"""The documents a run sends its listener, one frozen dataclass per kind, and what the listener
hands back when the runner drains it (rig/run/listener.py: the seam).

The documents go one way, runner -> listener (`RunListener.emit`), in the order things happen:

    RigAttached        the rig's channels (name -> SI units), before the session exists
    SessionOpened      the session file exists (the listener opens its stream beside it)
    StepBegan          a step's drive applied, as read back, at the ramp's end
    BlocksMeasured     every block of measured data as it arrives
    MeasureBegan       a step's measure window [t0_s, t1_s) begins (t1_s: its planned end)
    MeasureEnded       the measure window closed [t0_s, t1_s]
    WindowsDiscarded   the steps up to `upto_step` are stored, or a measurement was interrupted:
                       the listener keeps none of their residual windows
    SweepPoint         a step's measured and model flow, on the sweep's axis
    RunStateChanged    the run suspended (the drive held) or resumed (rig.run.suspend)

What comes back comes only through `RunListener.drain(until)` (and the statistics of `close`):
a `Drained` of the model/residual blocks for the session, the verdicts (`ListenerEvent`: a warning
is recorded and may suspend, an abort trips the rig: the residual interlock needs this channel,
which bluesky's one-way callbacks do not have), the residual windows closed since the last drain,
the listener's model channels, and, as `until` asked, a step's results or a readiness.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Protocol

from drivers.core.blocks import Block

if TYPE_CHECKING:
    from rig.protocol.plan import Step

__all__ = [
    "BlocksMeasured",
    "Document",
    "Drained",
    "ListenerEvent",
    "MeasureBegan",
    "MeasureEnded",
    "ModelBlocks",
    "RigAttached",
    "RunStateChanged",
    "SessionOpened",
    "StepBegan",
    "SweepPoint",
    "Until",
    "WindowsDiscarded",
]

#: the listener's blocks for the session: (kind 'model' | 'residual', step index, block)
ModelBlocks = Sequence[tuple[str, int, Block]]


class ListenerEvent(Protocol):
    """A listener's verdict at rig time t_s: level 'warn' (recorded) or 'abort' (a trip)."""

    @property
    def level(self) -> str: ...
    @property
    def step(self) -> int: ...
    @property
    def t_s(self) -> float: ...
    @property
    def channel(self) -> str: ...
    @property
    def value(self) -> float: ...
    @property
    def limit(self) -> float: ...
    @property
    def message(self) -> str: ...


@dataclass(frozen=True)
class RigAttached:
    channels: Mapping[str, str]  # the rig's channel -> SI units


@dataclass(frozen=True)
class SessionOpened:
    h5_path: Path


@dataclass(frozen=True)
class StepBegan:
    step: Step
    applied: Mapping[str, float]  # frequency_hz, vpp_v, offset_v (read back), gain
    t_apply_s: float


@dataclass(frozen=True)
class BlocksMeasured:
    step: Step | None  # None: between steps
    blocks: Sequence[Block]


@dataclass(frozen=True)
class MeasureBegan:
    step: Step
    t0_s: float
    t1_s: float = math.inf  # its planned end: no residual window runs past it


@dataclass(frozen=True)
class MeasureEnded:
    step: Step
    t0_s: float
    t1_s: float


@dataclass(frozen=True)
class WindowsDiscarded:
    upto_step: int


@dataclass(frozen=True)
class SweepPoint:
    axis: str
    x: float
    measured_lpm: float
    model_lpm: float  # NaN: no model result


@dataclass(frozen=True)
class RunStateChanged:
    state: Literal["suspended", "resumed"]
    cause: str
    step: Step
    t_s: float
    drive: tuple[float, float, float] | None  # the hold's (frequency_hz, vpp_v, offset_v)
    output_on: bool


Document = (
    RigAttached
    | SessionOpened
    | StepBegan
    | BlocksMeasured
    | MeasureBegan
    | MeasureEnded
    | WindowsDiscarded
    | SweepPoint
    | RunStateChanged
)


def _never() -> bool:
    return False


@dataclass(frozen=True)
class Until:
    """What a drain waits for (wall time, at most timeout_s; no longer once stop() is true):
    "stream" (the listener's stream ready), "twin" (its model loaded), "result" (step's results,
    computed then: model incomplete if they did not come), "arrived" (whether step's result has
    come: never waits)."""

    what: Literal["stream", "twin", "result", "arrived"]
    timeout_s: float = 0.0
    step: Step | None = None
    stop: Callable[[], object] = _never


@dataclass(frozen=True)
class Drained:
    """What the listener hands back, each item once: its blocks for the session, its verdicts,
    its closed residual windows (rows: step, t0_s, t1_s, <channel>_<stat>), its model channels
    (name -> units), whether what `until` waited for is there (True with no `until`), and the
    step's results for `Until("result")`."""

    blocks: ModelBlocks = ()
    events: Sequence[ListenerEvent] = ()
    windows: Sequence[Mapping[str, float]] = ()
    channels: Mapping[str, str] = field(default_factory=dict)
    ready: bool = True
    results: Mapping[str, float] | None = None
