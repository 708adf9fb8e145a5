"""The rig's default CANopen sensor set: which driver on which node-ID."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Unpack

import canopen

from drivers.canopen.position import PositionSensor
from drivers.canopen.pressure import PressureTransducer
from drivers.canopen.sensor_types import SensorOptions
from drivers.canopen.sensors import CanopenSensor

# ---------------------------------------------------------------------------- rig defaults
DEFAULT_PRESSURE_NODES: dict[str, int] = {"p_ch": 0x11, "p_h": 0x12, "p_l": 0x13, "p_acc": 0x14}


DEFAULT_POSITION_NODE = 0x20


def rig_sensors(
    network: canopen.Network,
    pressure_nodes: Mapping[str, int] | None = None,
    position_node: int = DEFAULT_POSITION_NODE,
    **kw: Unpack[SensorOptions],
) -> list[CanopenSensor]:
    """The rig's four pressure transducers and the position sensor with default node ids."""
    nodes = pressure_nodes or DEFAULT_PRESSURE_NODES
    sensors: list[CanopenSensor] = [
        PressureTransducer(network, nid, ch, **kw) for ch, nid in nodes.items()
    ]
    sensors.append(PositionSensor(network, position_node, **kw))
    return sensors
