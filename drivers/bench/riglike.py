"""The runner's only view of a rig: what `rig.run.runner.Runner` calls, typed, in one place.

`drivers.bench.rig.Rig` (every rig, simulated or real) and the tests' fake rig both conform; a test
(tests/drivers/bench/test_riglike.py) checks every member and its parameters on both, so a method the
runner calls cannot exist on one side only (the way `drive_off` once existed on the fake only,
and every operator prompt on a real rig ended the run).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, TypedDict, runtime_checkable

from drivers.core.blocks import Block
from drivers.core.clock import RigClock
from drivers.bench.rigfile import RigConfig


@dataclass(frozen=True)
class AppliedDrive:
    """What the generator reports it applied (read back from the instrument), at rig time t_s."""

    frequency_hz: float
    vpp_v: float
    offset_v: float
    output_on: bool
    t_s: float
    gain: float  # the amplifier's (a rig-file fact)


#: what the operator does by hand when the rig cannot put itself in its safe state
BY_HAND = {
    "generator": "press the signal generator's Output key (its light goes off), or pull "
    "the BNC cable from the amplifier's input",
    "amplifier": "press the amplifier's standby key or switch it off at its mains switch",
}


@dataclass(frozen=True)
class SafeAttempt:
    """One attempt at one part of the safe state (generator output off, amplifier standby):
    which part, its attempt number (1, 2, ...), when it began and ended in wall seconds since
    the safe state began (a trip's detection), and its outcome ("" if confirmed, else why not)."""

    part: str  # generator | amplifier
    attempt: int
    t_start_s: float
    t_end_s: float
    error: str = ""

    @property
    def ok(self) -> bool:
        return not self.error


@dataclass(frozen=True)
class SafeStateReport:
    """Generator output off and amplifier standby, each confirmed by a read-back and retried,
    independently of each other (drivers/bench/safe_state.py). Times are wall seconds from the
    start of the safe state to each confirmation (None: not confirmed); `errors` says what
    failed, `by_hand` what the operator must do about it, `log` every attempt."""

    errors: tuple[str, ...] = ()
    generator_off_s: float | None = 0.0
    standby_s: float | None = 0.0
    attempts: int = 2  # requests tried, retries included
    log: tuple[SafeAttempt, ...] = ()  # every attempt of each part, in the order they ended

    @property
    def ok(self) -> bool:
        return not self.errors

    @property
    def by_hand(self) -> tuple[str, ...]:
        return tuple(
            v
            for k, v in BY_HAND.items()
            if (self.generator_off_s if k == "generator" else self.standby_s) is None
        )


@dataclass(frozen=True)
class RigEvent:
    """Something an instrument said that the session keeps: its kind ("emcy",
    "fault_injected"), the text as written to the session's events, the rig time it arrived,
    and what the rig file makes of it (an EMCY's effect: flag | warn | trip | clear | ignore;
    "" for an event with no such setting)."""

    kind: str
    message: str
    t_s: float
    effect: str = ""


class AcquisitionStats(TypedDict):
    """What acquisition delivered and lost so far (counts since `start`), for the session's record."""

    can_sync_sent: int  # SYNCs the bus carried
    can_sync_skipped: int  # SYNC slots with no SYNC (producer skipped, or the bus missed)
    can_sync_slots: int  # slots of the SYNC period since the start
    can_sync_on_time: int  # SYNCs within half a period of their slot
    can_sync_late_ms_hist: dict[str, int]  # SYNCs by how late they were: ms band -> count
    can_sync_producer_sent: int
    can_reply_timeouts: int
    can_late_max_s: float
    can_sync_timer: str  # thread | periodic | bcm
    can_timebase: str  # host | estimate
    can_missing: int  # sensor samples missing (TPDOs absent for a SYNC)
    can_bad_frames: int
    can_invalid: int
    can_emcy: int
    can_bus_load: float | None  # fraction of the bit rate (None: not checked yet)
    flow_polls: int
    flow_errors: int


@runtime_checkable
class RigLike(Protocol):
    config: RigConfig
    rig_text: str
    rig_path: Path
    clock: RigClock
    simulated: bool
    channels: dict[str, str]  # channel -> SI units

    def identities(self) -> dict[str, str]: ...
    def quanta(self) -> dict[str, tuple[float, float]]: ...  # channel -> (scale, offset) of counts
    def start(self) -> None: ...
    def read_blocks(self) -> list[Block]: ...
    def check(self, *, fresh: bool = False) -> None: ...  # fresh: ask the amplifier now
    def apply_drive(self, frequency_hz: float, vpp_v: float, offset_v: float) -> AppliedDrive: ...
    def drive_on(self) -> None: ...
    def drive_off(self) -> None: ...
    def safe_state(self) -> SafeStateReport: ...
    def set_load(self, kg: float) -> None: ...
    def set_accumulator(self, pa: float) -> None: ...
    def recentre(self) -> None: ...
    def reset_interlock(self) -> bool: ...
    def acquisition_stats(self) -> AcquisitionStats: ...
    def take_events(self) -> list[RigEvent]: ...
    def close(self) -> None: ...


__all__ = [
    "RigLike",
    "RigEvent",
    "AppliedDrive",
    "AcquisitionStats",
    "SafeAttempt",
    "SafeStateReport",
    "BY_HAND",
]
