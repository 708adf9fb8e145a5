"""The runner's only view of a rig: what `rig.runner.Runner` calls, typed, in one place.

`drivers.rig.Rig` (every rig, simulated or real) and the tests' fake rig both conform; a test
(tests/drivers/test_riglike.py) checks every member and its parameters on both, so a method the
runner calls cannot exist on one side only (the way `drive_off` once existed on the fake only,
and every operator prompt on a real rig ended the run).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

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
    def acquisition_stats(self) -> dict: ...
    def take_events(self) -> list[tuple[str, str, float]]: ...
    def close(self) -> None: ...


__all__ = ["RigLike", "AppliedDrive"]
