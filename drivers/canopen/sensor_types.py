"""The sensor drivers' public types: calibration, EMCY policy and events, SDO aborts, a TPDO's
mapping, a sensor's options and identity."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal, TypedDict

from drivers.canopen.codes import sdo_abort_meaning
from drivers.core.errors import ProtocolError


# ============================================================================ public types
@dataclass(frozen=True)
class Calibration:
    """Per channel, from the rig file: value_SI = scale * device_value_SI + offset."""

    scale: float = 1.0
    offset: float = 0.0


EmcyPolicy = Literal["flag", "warn", "trip"]


EmcyEffect = Literal["flag", "warn", "trip", "clear", "ignore"]


_RANK: dict[str, int] = {"warn": 1, "flag": 2, "trip": 3}


@dataclass(frozen=True)
class EmcyEvent:
    """An interpreted EMCY: what the node said and what it does to the sensor's channels."""

    node_id: int
    code: int
    register: int
    data: bytes
    meaning: str
    effect: EmcyEffect


class SdoAbort(ProtocolError):
    """An SDO abort from the node: names the node, the object and the abort code with its meaning."""

    def __init__(
        self, instrument: str, command: str, node_id: int, index: int, subindex: int, code: int
    ) -> None:
        self.node_id, self.index, self.subindex, self.code = node_id, index, subindex, code
        super().__init__(instrument, command, f"SDO abort 0x{code:08X} ({sdo_abort_meaning(code)})")


@dataclass(frozen=True)
class MapEntry:
    """One TPDO mapping entry as read back: object, bit length, bit offset in the frame."""

    index: int
    subindex: int
    bits: int
    offset: int

    @property
    def raw(self) -> int:
        return self.index << 16 | self.subindex << 8 | self.bits

    def __str__(self) -> str:
        return f"0x{self.index:04X}:{self.subindex:02X}/{self.bits}"


@dataclass(frozen=True)
class Tpdo:
    """The TPDO that carries the sensor's values, as read back after commissioning."""

    number: int
    cob_id: int
    trans_type: int
    entries: tuple[MapEntry, ...]

    @property
    def dlc(self) -> int:
        return (sum(e.bits for e in self.entries) + 7) // 8


# ============================================================================ drivers
class SensorOptions(TypedDict, total=False):
    """The keywords every sensor class passes on to ``CanopenSensor.__init__``."""

    name: str | None
    heartbeat_ms: int
    stuck_limit: int | None
    emcy_policy: EmcyPolicy
    calibration: Mapping[str, Calibration] | None
    od: str | None
    sdo_timeout_s: float


class SensorIdentity(TypedDict, total=False):
    """What a sensor says of itself, for `rig devices` (``CanopenSensor.identity``): the keys it
    could read; those after ``remap_refused`` belong to one sensor class each."""

    node_id: int
    kind: str
    name: str
    device_type: str  # 0x1000, hex
    profile: str  # CiA profile of 0x1000's low word
    vendor: int  # 0x1018 sub 1-4
    product: int
    revision: int
    serial: int
    vendor_name: str
    device_name: str  # 0x1008-0x100A
    hardware_version: str
    software_version: str
    tpdo: int
    cob_id: str
    dlc: int
    mapping: list[str]
    remap_refused: str
    unit: str  # the pressure transmitter's (CiA 404)
    decimals: int | None
    value_object: str
    position_step_nm: int  # the position transducer's (CiA 406)
    velocity_step_mm_s: float
    magnet_missing: bool
    inputs: list[str]  # the analogue input module's (CiA 401)
    volts_per_count: float
