"""The rig file: which instruments, how they are reached, rates, calibration and hard limits.

A rig file is YAML, read by the strict reader (model/yamlsafe.py: no anchors or aliases, nesting
bounded, UTF-8 text only, every number finite but `generator.load_ohm: .inf`) and validated
(unknown keys are errors; bad input is one RigFileError naming the file, line and field). With no rig
file the built-in simulated rig (`simulated_rig.yaml` beside this module) is used: every command
works on it out of the box. A serial `port` is a device path or any pyserial URL; on the simulated
rig it is `sim` (the factory opens a pseudo-terminal pair and puts the simulated instrument on the
far end).
"""

from __future__ import annotations

import re
from importlib import resources
from pathlib import Path
from typing import Literal

from typing import TYPE_CHECKING

from pydantic import Field, ValidationError, field_validator, model_validator


from model import yamlsafe

if TYPE_CHECKING:
    pass

#: every channel a rig acquires, with its SI units, by source (the one table: drivers/channels.py)
from drivers.channels import CAN_CHANNELS, CHANNEL_UNITS, FLOW_CHANNELS
from drivers.bench.rigfile_base import SENSOR_KEYS, _Strict
from drivers.bench.rigfile_channels import (
    Calibration,
    ChannelOptions,
    ChannelUncertainty,
    CurrentMonitor,
    Cylinder,
    PositionSensor,
    PressureSensors,
)
from drivers.bench.rigfile_can import CanBus
from drivers.bench.rigfile_serial import Amplifier, FlowMeter, Generator
from drivers.bench.rigfile_sim import Simulation


class RigFileError(ValueError):
    """A rig file is wrong: the message names the file, the line, the field and what is allowed."""


#: the plausibility checks (rig/run/commissioning.py, rig/run/plausibility.py; docs/hardware.md)
CHECK_NAMES = (
    "rest_pressure",
    "rest_position",
    "rest_current",
    "flow",
    "pressure",
    "current",
    "velocity",
)
#: the checks that also run on every step (the others only before the first step)
STEP_CHECKS = ("flow", "pressure", "current", "velocity")


class CheckOptions(_Strict):
    """One plausibility check: before the first step (refuse the run, warn, or off) and on
    every step (flag, warn, suspend, trip, or off)."""

    commissioning: Literal["refuse", "warn", "off"] = "refuse"
    each_step: Literal["flag", "warn", "suspend", "trip", "off"] = "trip"

    @field_validator("commissioning", "each_step", mode="before")
    @classmethod
    def _off(cls, v: object) -> object:
        return "off" if v is False else v  # YAML 1.1 reads a bare `off` as false


class RigLimits(_Strict):
    """The rig's hard limits; a protocol may only tighten them."""

    max_pressure_mpa: float = Field(6.0, gt=0, le=100)
    max_coil_current_a: float = Field(8.0, gt=0, le=100)
    max_vpp_v: float = Field(10.0, gt=0, le=50)
    min_frequency_hz: float = Field(0.0, ge=0)
    max_frequency_hz: float = Field(1000.0, gt=0, le=20_000)
    max_load_kg: float = Field(25.0, ge=0, le=1000)
    sensor_timeout_s: float = Field(
        0.5, gt=0, le=60, description="a channel silent this long trips"
    )


#: what a channel with no valid sample in a whole measurement does, unless the rig file says
WHEN_INVALID_DEFAULT: dict[str, Literal["trip", "mark"]] = {
    **{ch: "trip" for ch in CAN_CHANNELS},
    **{ch: "mark" for ch in FLOW_CHANNELS},
}


class Twin(_Strict):
    """The twin's verdict on this bench (rig/run/verdict.py): the band of a step's flow error
    where a protocol gives none (its residuals.verdict.flow_error_pct wins, null included)."""

    flow_error_band_pct: float | None = Field(
        None,
        gt=0,
        le=100_000,
        description="|measured - model flow| allowed, % of the model flow; null: the protocol's, "
        "else the default 25 %",
    )


class RigConfig(_Strict):
    name: str
    description: str = ""
    actuator_serial: str = Field(
        "",
        description="the serial number of the actuator on the bench (recorded in each "
        "session; searchable in a catalog, docs/catalog.md)",
    )
    simulated: bool = False
    can: CanBus = CanBus()
    pressure: PressureSensors = PressureSensors()
    position: PositionSensor = PositionSensor()
    cylinder: Cylinder = Cylinder()
    current_monitor: CurrentMonitor | None = None
    channels: dict[str, ChannelOptions] = Field(default_factory=dict)
    eds: dict[str, str] = Field(
        default_factory=dict,
        description="an EDS/DCF file per CAN sensor "
        "(keyed by its first channel: p_ch, x_L, i_coil)",
    )
    generator: Generator
    amplifier: Amplifier
    flowmeter: FlowMeter
    calibration: dict[str, Calibration] = Field(default_factory=dict)
    uncertainty: dict[str, ChannelUncertainty] = Field(
        default_factory=dict,
        description="per channel: the product whose data sheet gives its budget, the span, "
        "components overridden (docs/uncertainty.md)",
    )
    when_invalid: dict[str, Literal["trip", "mark"]] = Field(
        default_factory=dict,
        description="a channel with no valid sample in a whole measurement: "
        "trip (the default for pressures, position and coil current), or mark the step "
        "invalid_data and end the session completed_with_invalid_data (the flow meter's default)",
    )
    limits: RigLimits = RigLimits()
    twin: Twin = Twin()
    # Literal of a tuple: pydantic checks the keys against CHECK_NAMES; mypy takes literals only
    checks: dict[Literal[CHECK_NAMES], CheckOptions] = Field(  # type: ignore[valid-type]
        default_factory=dict,
        description="the plausibility checks before the first step and on every step "
        "(docs/hardware.md, Commissioning checks): each refuse|warn|off, and flag|warn|"
        "suspend|trip|off on every step",
    )
    simulation: Simulation | None = None

    @model_validator(mode="after")
    def _channels(self) -> "RigConfig":
        for what, names in (
            ("channels", self.channels),
            ("calibration", self.calibration),
            ("uncertainty", self.uncertainty),
            ("when_invalid", self.when_invalid),
        ):
            for ch in names:
                if ch not in CHANNEL_UNITS:
                    raise ValueError(
                        f"{what}: unknown channel {ch!r} (channels: {', '.join(CHANNEL_UNITS)})"
                    )
        for ch in self.channels:
            if ch not in CAN_CHANNELS:
                raise ValueError(
                    f"channels: {ch!r} is not a CAN channel ({', '.join(CAN_CHANNELS)})"
                )
        for ch, cal in self.calibration.items():
            if cal.units != CHANNEL_UNITS[ch]:
                raise ValueError(
                    f"calibration.{ch}.units is {cal.units!r}; {ch} is in "
                    f"{CHANNEL_UNITS[ch]} (calibrate the SI reading)"
                )
        for key in self.eds:
            if key not in SENSOR_KEYS:
                raise ValueError(
                    f"eds: {key!r} names no CAN sensor (use one of {', '.join(SENSOR_KEYS)})"
                )
        from drivers.bench.stroke import travel

        travel(self.cylinder, self.position.range_m)  # the sensor's range leaves room to move
        ids = {f"pressure {ch}": nid for ch, nid in self.pressure.nodes.items()}
        ids["position"] = self.position.node_id
        if self.current_monitor is not None:
            ids["current monitor"] = self.current_monitor.node_id
        seen: dict[int, str] = {}
        for who, nid in ids.items():
            if nid in seen:
                raise ValueError(f"node id 0x{nid:02X} is given to both {seen[nid]} and {who}")
            seen[nid] = who
        return self

    @model_validator(mode="after")
    def _ranges(self) -> "RigConfig":
        for ch, opt in self.channels.items():
            if opt.range_mpa is not None and CHANNEL_UNITS.get(ch) != "Pa":
                raise ValueError(f"channels.{ch}.range_mpa: only a pressure channel has one")
        return self

    @model_validator(mode="after")
    def _budgets(self) -> "RigConfig":
        from drivers.bench.calibration import check_uncertainty

        check_uncertainty(self)  # a ValueError names the field and what is allowed
        return self

    def range_pa_of(self, channel: str) -> tuple[float, float] | None:
        """The rig file's measuring range of a pressure channel in Pa (None: not given)."""
        opt = self.channels.get(channel)
        r = opt.range_mpa if opt is not None else None
        return None if r is None else (r[0] * 1e6, r[1] * 1e6)

    @model_validator(mode="after")
    def _checks(self) -> "RigConfig":
        for name, opt in self.checks.items():
            if name not in STEP_CHECKS and "each_step" in opt.model_fields_set:
                raise ValueError(
                    f"checks.{name}.each_step: {name} runs before the first step only "
                    f"(on every step: {', '.join(STEP_CHECKS)})"
                )
        return self

    def check_of(self, name: str) -> CheckOptions:
        return self.checks.get(name, CheckOptions())

    def when_invalid_of(self, channel: str) -> Literal["trip", "mark"]:
        return self.when_invalid.get(channel, WHEN_INVALID_DEFAULT.get(channel, "trip"))

    @model_validator(mode="after")
    def _sim(self):
        if self.simulated and self.simulation is None:
            object.__setattr__(self, "simulation", Simulation())
        if not self.simulated:
            for name in ("generator", "amplifier", "flowmeter"):
                if getattr(self, name).port == "sim":
                    raise ValueError(
                        f"{name}.port is 'sim' but the rig is not simulated "
                        f"(set simulated: true, or give a serial port)"
                    )
        return self


def builtin_path() -> Path:
    return Path(str(resources.files("drivers").joinpath("simulated_rig.yaml")))


#: the fields of a rig file where `.inf` is a value (as yamlsafe.field_name writes them)
INFINITE_FIELDS = ("generator.load_ohm",)


def load_rig(path: str | Path | None = None) -> tuple[RigConfig, str, Path]:
    """(config, the file's text, its path). None: the built-in simulated rig. Raises
    RigFileError: `file:line: field 'a.b': what is wrong and what is allowed`."""
    p = Path(path) if path else builtin_path()
    try:
        text = yamlsafe.read_text(p)
        doc = yamlsafe.load_text(text, allow_inf=INFINITE_FIELDS)
    except OSError as e:
        raise RigFileError(f"{p}: cannot read rig file ({e.strerror or e})") from None
    except yamlsafe.YamlInputError as e:
        raise RigFileError(
            f"{p}{':' + str(e.line) if e.line else ''}: field "
            f"'{e.field or '(top level)'}': {e.message}"
        ) from None
    if not isinstance(doc.data, dict):
        raise RigFileError(f"{p}: a rig file is a mapping (name, generator, amplifier, ...)")
    try:
        return RigConfig.model_validate(doc.data), text, p
    except ValidationError as e:
        msgs = []
        for err in e.errors():
            loc = tuple(err["loc"]) or _field_in(err["msg"])
            line = yamlsafe.line_of(doc.root, loc)
            where = ".".join(str(x) for x in loc) or "(top level)"
            msgs.append(f"{p}{':' + str(line) if line else ''}: field '{where}': {err['msg']}")
        raise RigFileError("\n".join(msgs)) from None


def _field_in(msg: str) -> tuple[str, ...]:
    """The field a whole-file check names first ('calibration.p_h.U ...'), to find its line."""
    m = re.match(r"(?:Value error, )?([A-Za-z_]\w*(?:\.\w+)+)\b", msg)
    loc = tuple(m.group(1).split(".")) if m else ()
    return loc if loc and loc[0] in RigConfig.model_fields else ()
