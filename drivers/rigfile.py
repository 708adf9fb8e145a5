"""The rig file: which instruments, how they are reached, rates, calibration and hard limits.

A rig file is YAML, read with a safe loader and validated (unknown keys are errors). With no rig
file the built-in simulated rig (`simulated_rig.yaml` beside this module) is used: every command
works on it out of the box. A serial `port` is a device path or any pyserial URL; on the simulated
rig it is `sim` (the factory opens a pseudo-terminal pair and puts the simulated instrument on the
far end).
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator


class RigFileError(ValueError):
    """A rig file is wrong: the message names the file, the line, the field and what is allowed."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Calibration(_Strict):
    """value_SI = scale * raw + offset (raw in the unit the instrument reports)."""
    scale: float = 1.0
    offset: float = 0.0
    units: str


class CanBus(_Strict):
    interface: str = Field("virtual", description="python-can interface (socketcan, pcan, virtual...)")
    channel: str = "meha"
    bitrate: int = Field(1_000_000, ge=10_000, le=1_000_000)
    sync_hz: float = Field(1000.0, gt=0, le=10_000, description="SYNC rate = sample rate of CAN sensors")
    heartbeat_ms: int = Field(100, ge=10, le=10_000, description="producer heartbeat time of every node")
    heartbeat_timeout_s: float = Field(2.0, gt=0, le=60)


class PressureSensors(_Strict):
    nodes: dict[Literal["p_ch", "p_h", "p_l", "p_acc"], int] = {
        "p_ch": 0x11, "p_h": 0x12, "p_l": 0x13, "p_acc": 0x14}

    @model_validator(mode="after")
    def _ids(self):
        for ch, nid in self.nodes.items():
            if not 1 <= nid <= 127:
                raise ValueError(f"node id of {ch} must be 1..127, got {nid}")
        return self


class PositionSensor(_Strict):
    node_id: int = Field(0x20, ge=1, le=127)


class SerialPort(_Strict):
    port: str = Field(..., description="device path, pyserial URL, or 'sim' on the simulated rig")
    baudrate: int = Field(115200, ge=1200, le=10_000_000)
    timeout_s: float = Field(0.2, gt=0, le=10)


class Generator(SerialPort):
    max_output_v: float = Field(10.0, gt=0, le=50, description="output range into high impedance, ±V")


class Amplifier(SerialPort):
    baudrate: int = Field(460800, ge=1200, le=10_000_000)
    gain: float = Field(1.0, gt=0, le=10, description="relative gain, 1.0 nominal")
    monitor_hz: int = Field(1000, ge=10, le=20_000, description="current/voltage monitor stream rate")


class FlowMeter(SerialPort):
    device_id: int = Field(1, ge=1, le=247)
    word_order: Literal["big", "little"] = "big"
    poll_hz: float = Field(15.0, ge=1, le=50)


class Limits(_Strict):
    """The rig's hard limits; a protocol may only tighten them."""
    max_pressure_mpa: float = Field(6.0, gt=0, le=100)
    max_coil_current_a: float = Field(8.0, gt=0, le=100)
    max_vpp_v: float = Field(10.0, gt=0, le=50)
    min_frequency_hz: float = Field(0.0, ge=0)
    max_frequency_hz: float = Field(1000.0, gt=0, le=20_000)
    max_load_kg: float = Field(25.0, ge=0, le=1000)
    sensor_timeout_s: float = Field(0.5, gt=0, le=60, description="a channel silent this long trips")


class Simulation(_Strict):
    """The simulated plant's own 'true' parameters and the sensors' imperfections."""
    params: str | None = Field(None, description="parameter file for the plant (default nominal)")
    set: list[str] = Field(default_factory=list, description="NAME=VALUE overrides for the plant")
    seed: int = 0
    pressure_noise_pa: float = Field(2000.0, ge=0)
    position_noise_m: float = Field(1e-6, ge=0)
    current_noise_a: float = Field(2e-3, ge=0)
    flow_noise_lpm: float = Field(0.005, ge=0)
    accumulator_mpa: float = Field(0.4, ge=0, le=50)
    load_kg: float = Field(0.0, ge=0, le=1000)
    process: Literal["separate", "inline"] = Field(
        "separate", description="real time: run the simulated instruments and the plant in their "
        "own process (separate: as real instruments, off the rig's GIL) or in the rig's (inline); "
        "--fast always runs them inline")


class RigConfig(_Strict):
    name: str
    description: str = ""
    simulated: bool = False
    can: CanBus = CanBus()
    pressure: PressureSensors = PressureSensors()
    position: PositionSensor = PositionSensor()
    generator: Generator
    amplifier: Amplifier
    flowmeter: FlowMeter
    calibration: dict[str, Calibration] = Field(default_factory=dict)
    limits: Limits = Limits()
    simulation: Simulation | None = None

    @model_validator(mode="after")
    def _sim(self):
        if self.simulated and self.simulation is None:
            object.__setattr__(self, "simulation", Simulation())
        if not self.simulated:
            for name in ("generator", "amplifier", "flowmeter"):
                if getattr(self, name).port == "sim":
                    raise ValueError(f"{name}.port is 'sim' but the rig is not simulated "
                                     f"(set simulated: true, or give a serial port)")
        return self


def builtin_path() -> Path:
    return Path(str(resources.files("drivers").joinpath("simulated_rig.yaml")))


def _line_of(text: str, loc: tuple) -> int | None:
    """The YAML line (1-based) of a pydantic error location, as far as the document has it."""
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError:
        return None
    line = None
    for key in loc:
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                if k.value == str(key):
                    line, node = k.start_mark.line + 1, v
                    break
            else:
                return line
        elif isinstance(node, yaml.SequenceNode) and isinstance(key, int) and key < len(node.value):
            node = node.value[key]
            line = node.start_mark.line + 1
        else:
            return line
    return line


def load_rig(path: str | Path | None = None) -> tuple[RigConfig, str, Path]:
    """(config, the file's text, its path). None: the built-in simulated rig."""
    p = Path(path) if path else builtin_path()
    try:
        text = p.read_text()
    except OSError as e:
        raise RigFileError(f"{p}: cannot read rig file ({e.strerror})") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise RigFileError(f"{p}: not valid YAML: {e}") from None
    if not isinstance(doc, dict):
        raise RigFileError(f"{p}: a rig file is a mapping (name, generator, amplifier, ...)")
    try:
        return RigConfig.model_validate(doc), text, p
    except ValidationError as e:
        msgs = []
        for err in e.errors():
            loc = tuple(err["loc"])
            line = _line_of(text, loc)
            where = ".".join(str(x) for x in loc) or "(top level)"
            msgs.append(f"{p}{':' + str(line) if line else ''}: field '{where}': {err['msg']}")
        raise RigFileError("\n".join(msgs)) from None
