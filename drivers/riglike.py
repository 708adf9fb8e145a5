"""The runner's only view of a rig: what `rig.runner.Runner` calls, typed, in one place.

`drivers.rig.Rig` (every rig, simulated or real) and the tests' fake rig both conform; a test
(tests/drivers/test_riglike.py) checks every member and its parameters on both, so a method the
runner calls cannot exist on one side only (the way `drive_off` once existed on the fake only,
and every operator prompt on a real rig ended the run).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, TypedDict, runtime_checkable

from .blocks import Block
from .clock import RigClock
from .rigfile import RigConfig


@dataclass(frozen=True)
class AppliedDrive:
    """What the generator reports it applied (read back from the instrument), at rig time t_s."""
    frequency_hz: float
    vpp_v: float
    offset_v: float
    output_on: bool
    t_s: float
    gain: float                              # the amplifier's (a rig-file fact)


class AcquisitionStats(TypedDict):
    """What acquisition delivered and lost so far (counts since `start`), for the session's record."""
    can_sync_sent: int              # SYNCs the bus carried
    can_sync_skipped: int           # SYNC slots with no SYNC (producer skipped, or the bus missed)
    can_sync_slots: int             # slots of the SYNC period since the start
    can_sync_on_time: int           # SYNCs within half a period of their slot
    can_sync_late_ms_hist: list[int]
    can_sync_producer_sent: int
    can_reply_timeouts: int
    can_late_max_s: float
    can_sync_timer: str             # thread | periodic | bcm
    can_timebase: str               # host | estimate
    can_missing: int                # sensor samples missing (TPDOs absent for a SYNC)
    can_bad_frames: int
    can_invalid: int
    can_emcy: int
    can_bus_load: float             # fraction of the bit rate
    flow_polls: int
    flow_errors: int


@runtime_checkable
class RigLike(Protocol):
    config: RigConfig
    rig_text: str
    rig_path: Path
    clock: RigClock
    simulated: bool
    channels: dict[str, str]                 # channel -> SI units

    def identities(self) -> dict[str, str]: ...
    def start(self) -> None: ...
    def read_blocks(self) -> list[Block]: ...
    def check(self) -> None: ...
    def apply_drive(self, frequency_hz: float, vpp_v: float, offset_v: float) -> AppliedDrive: ...
    def drive_on(self) -> None: ...
    def drive_off(self) -> None: ...
    def safe_state(self) -> list[str]: ...
    def set_load(self, kg: float) -> None: ...
    def set_accumulator(self, pa: float) -> None: ...
    def recentre(self) -> None: ...
    def acquisition_stats(self) -> AcquisitionStats: ...
    def take_events(self) -> list[tuple[str, str, float]]: ...
    def close(self) -> None: ...


__all__ = ["RigLike", "AppliedDrive", "AcquisitionStats"]
