"""What `Rig.status()` reads for `rig devices`: each instrument's identity, state and a few live
readings, typed (SI or the unit in the field's name), and as the JSON `rig devices --json` prints.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class GeneratorStatus:
    """The generator's settings as read back (levels at the load it is set to, `load_ohm`)."""

    identity: str
    output_on: bool
    function: str
    frequency_hz: float
    vpp_v: float
    offset_v: float
    load_ohm: float


@dataclass(frozen=True)
class AmplifierStatus:
    """The amplifier's relays and faults, its gain (a rig-file fact), and the coil's current and
    voltage from the current-monitor node (NaN where that node gave none)."""

    identity: str
    enabled: bool
    input: Literal["100k", "50"] | None
    gain: float
    faults: tuple[str, ...]
    temperature_c: float
    current_a: float
    voltage_v: float


@dataclass(frozen=True)
class FlowmeterStatus:
    identity: str
    flow_lpm: float
    total_l: float
    status: int


@dataclass(frozen=True)
class CanNodeStatus:
    """One CAN node: the channels it carries and one SDO reading of each, in SI."""

    channels: tuple[str, ...]
    readings: dict[str, float]


@dataclass(frozen=True)
class CanStatus:
    bus_load: float  # fraction of the bit rate the commissioned PDOs and the SYNC take
    sync_hz: float
    nodes: dict[str, CanNodeStatus]  # by node id, "0x11"


@dataclass(frozen=True)
class RigStatus:
    generator: GeneratorStatus
    amplifier: AmplifierStatus
    flowmeter: FlowmeterStatus
    can: CanStatus

    def to_json(self) -> dict[str, object]:
        """The JSON object `rig devices --json` prints (tuples as lists)."""
        return dataclasses.asdict(self)


__all__ = [
    "RigStatus",
    "GeneratorStatus",
    "AmplifierStatus",
    "FlowmeterStatus",
    "CanStatus",
    "CanNodeStatus",
]
