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

import datetime
import math
import re
from importlib import resources
from pathlib import Path
from typing import Literal

from typing import TYPE_CHECKING

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from drivers.canopen.echo import EchoMode, resolve_echo

from model import yamlsafe

if TYPE_CHECKING:
    from drivers.flowmeter.registers import RegisterMap

#: every channel a rig acquires, with its SI units, by source (the one table: drivers/channels.py)
from drivers.channels import CAN_CHANNELS, CHANNEL_UNITS, FLOW_CHANNELS

#: the first channel of each CAN sensor (how `eds:` names a sensor)
SENSOR_KEYS = ("p_ch", "p_h", "p_l", "p_acc", "x_L", "i_coil")


class RigFileError(ValueError):
    """A rig file is wrong: the message names the file, the line, the field and what is allowed."""


class _Strict(BaseModel):
    # NaN and inf refused here too: lax floats would take the text "nan" or "1e400"
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Calibration(_Strict):
    """value = scale * reading + offset, the reading in SI units as the driver decodes it (so a
    transducer's own zero and span error are corrected here); `units` must be the channel's.
    The calibration record (docs/hardware.md): the certificate, its date and due date (ISO
    dates; past due: `rig check` and `rig run` refuse the channel) and the calibration's own
    expanded uncertainty U at coverage factor k, "0.1 %" of reading or "350 Pa" in the units."""

    scale: float = 1.0
    offset: float = 0.0
    units: str
    certificate: str | None = Field(None, min_length=1, max_length=200)
    date: datetime.date | None = Field(None, description="the calibration's date, YYYY-MM-DD")
    due: datetime.date | None = Field(None, description="the date it is due again, YYYY-MM-DD")
    U: str | None = Field(
        None, description="expanded uncertainty: '<number> %' of reading, or '<number> <units>'"
    )
    k: float = Field(2.0, ge=1, le=10, description="the coverage factor of U (2 by default)")

    @field_validator("date", "due", mode="before")
    @classmethod
    def _iso(cls, v: object) -> object:
        if v is None or (isinstance(v, datetime.date) and not isinstance(v, datetime.datetime)):
            return v
        if isinstance(v, str) and re.fullmatch(r"\d{4}-\d{2}-\d{2}", v.strip()):
            try:
                return datetime.date.fromisoformat(v.strip())
            except ValueError:
                pass
        raise ValueError(f"{v!r} is not a date: give an ISO date YYYY-MM-DD (e.g. 2027-06-01)")

    @field_validator("U")
    @classmethod
    def _u(cls, v: str | None) -> str | None:
        if v is not None:
            expanded_of(v)  # a ValueError names the form allowed
        return v

    @model_validator(mode="after")
    def _dates(self):
        if self.date is not None and self.due is not None and self.due < self.date:
            raise ValueError(f"due {self.due} is before the calibration's date {self.date}")
        return self

    def expanded(self) -> tuple[float, str] | None:
        """U as (value, unit): unit '% of reading' or the channel's units; None if not given."""
        return None if self.U is None else expanded_of(self.U)


_U_FORM = re.compile(r"\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(\S.*?)\s*")


def expanded_of(text: str) -> tuple[float, str]:
    """'0.1 %' -> (0.1, '% of reading'); '350 Pa' -> (350.0, 'Pa'). ValueError otherwise."""
    m = _U_FORM.fullmatch(text)
    value = float(m.group(1)) if m else math.nan
    if m is None or not (math.isfinite(value) and value > 0):
        raise ValueError(
            f"U {text!r}: give the expanded uncertainty as '<number> %' (of reading, e.g. "
            f"'0.1 %') or '<number> <the channel's units>' (e.g. '350 Pa'), the number > 0"
        )
    unit = m.group(2)
    return value, ("% of reading" if unit == "%" else unit)


class UncertaintyTerm(_Strict):
    """One component of a channel's uncertainty budget as the rig file gives it: a bound from a
    data sheet or the bench's own (drivers/uncertainty.py; docs/uncertainty.md)."""

    value: float = Field(..., ge=0)
    unit: str = Field(..., description="'% of span', '% of reading' or the channel's units")
    distribution: Literal["rectangular", "triangular", "normal"] = "rectangular"
    k: float = Field(2.0, ge=1, le=10, description="normal: value = k * u")
    source: str = Field(..., min_length=1, description="where the figure comes from")
    assumed: bool = False
    calibrated: bool = Field(False, description="replaced by a calibration record's U")


class ChannelUncertainty(_Strict):
    """A channel's budget: its product's data-sheet components (drivers/uncertainty.py
    PRODUCTS), the span their '% of span' refers to (SI units), components replaced, added
    or removed (null)."""

    product: str | None = None
    span: float | None = Field(None, gt=0, le=1e12)
    components: dict[str, UncertaintyTerm | None] = Field(default_factory=dict)


class CanBus(_Strict):
    """The CAN bus and the rig's SYNC (drivers/canopen/master.py). On the simulated rig the bus is the
    simulated bench's (interface, channel, host and port are filled in by it)."""

    interface: str = Field(
        "socketcan",
        description="python-can interface: socketcan, pcan, kvaser, "
        "socketcand, ... (any python-can interface name)",
    )
    channel: str | int = Field(
        "can0", description="the interface's channel: can0, PCAN_USBBUS1, 0 (kvaser)"
    )
    bitrate: int = Field(1_000_000, ge=10_000, le=1_000_000)
    host: str | None = Field(None, description="socketcand server host")
    port: int | None = Field(
        None, ge=1, le=65535, description="socketcand server port (29536 by default)"
    )
    options: dict[str, str | int | float | bool] = Field(
        default_factory=dict, description="further python-can keyword arguments, passed as they are"
    )
    sync_hz: float = Field(
        1000.0, gt=0, le=10_000, description="SYNC rate = sample rate of CAN sensors"
    )
    sync_counter: int = Field(
        0,
        ge=0,
        le=240,
        description="CiA 301 0x1019: 0 = SYNC without counter "
        "(DLC 0), 2..240 = counter overflow, written to every node",
    )
    sync_window_us: int = Field(
        0,
        ge=0,
        le=1_000_000,
        description="0x1007 synchronous window written to every node (0: leave the node's)",
    )
    sync_timer: Literal["auto", "thread", "periodic", "bcm"] = Field(
        "auto",
        description="periodic: python-can send_periodic (kernel-timed on socketcan); bcm: a "
        "cyclic job of the socketcand server's broadcast manager; thread: the rig's own timing "
        "thread; auto: periodic on socketcan, bcm on socketcand, thread elsewhere",
    )
    sync_echo: Literal["auto", "second_bus", "own"] = Field(
        "auto",
        description="how the master sees its SYNC in bus order: sent on a second bus "
        "on the same channel, or on one bus opened with receive_own_messages; auto: the one "
        "the interface supports (drivers/canopen/echo.py: own on pcan and kvaser, second_bus "
        "on socketcan, socketcand and virtual)",
    )
    timebase: Literal["auto", "host", "estimate"] = Field(
        "auto",
        description="receive timestamps on the host clock (socketcan, socketcand, pcan with "
        "the uptime package) or an offset to estimate (pcan without uptime, kvaser); auto: by interface",
    )
    heartbeat_ms: int = Field(
        100, ge=10, le=10_000, description="producer heartbeat time written to every node"
    )
    heartbeat_timeout_s: float = Field(2.0, gt=0, le=60)
    heartbeat_consumer_ms: int | None = Field(
        None,
        le=65_535,
        description="heartbeat consumer time: a node whose last heartbeat is older trips "
        "(heartbeat lost), as a node silent on its TPDOs that long does; more than heartbeat_ms, "
        "at most 65535 (CiA 301 0x1016's 16 bits); default (none): 3 x heartbeat_ms",
    )

    def consumer_time_s(self) -> float:
        """The heartbeat consumer time (s): the rig file's, or 3 x the producer time."""
        ms = (
            3 * self.heartbeat_ms
            if self.heartbeat_consumer_ms is None
            else self.heartbeat_consumer_ms
        )
        return ms / 1000.0

    @field_validator("sync_echo")
    @classmethod
    def _echo(cls, v: str, info: ValidationInfo) -> str:
        resolve_echo(str(info.data.get("interface", "")), v)  # refuses what the interface cannot
        return v

    def resolved_echo(self) -> EchoMode:
        """sync_echo with auto resolved for this interface (drivers/canopen/echo.py)."""
        return resolve_echo(self.interface, self.sync_echo)

    @model_validator(mode="after")
    def _check(self):
        if self.sync_counter == 1:
            raise ValueError("sync_counter 1 is invalid in CiA 301 (0 = no counter, 2..240)")
        hc = self.heartbeat_consumer_ms
        if hc is not None and hc <= self.heartbeat_ms:
            raise ValueError(
                f"heartbeat_consumer_ms {hc}: must be more than heartbeat_ms "
                f"({self.heartbeat_ms}) and at most 65535 (ms)"
            )
        if self.interface == "socketcand" and (self.host is None):
            raise ValueError("interface socketcand needs host (and port, default 29536)")
        return self

    def python_can_kwargs(self) -> dict[str, str | int | float | bool]:
        """What python-can's `can.Bus(...)` takes for this bus (bitrate only where it applies)."""
        kw: dict[str, str | int | float | bool] = {
            "interface": self.interface,
            "channel": self.channel,
        }
        if self.interface not in ("socketcand", "virtual", "socketcan"):
            kw["bitrate"] = self.bitrate
        if self.interface == "socketcand":
            kw["host"] = str(self.host)
            kw["port"] = int(self.port or 29536)
        kw.update(self.options)
        return kw

    def resolved_timebase(self) -> str:
        if self.timebase != "auto":
            return self.timebase
        if self.interface in ("socketcan", "socketcand", "virtual"):
            return "host"
        if self.interface == "pcan":
            try:
                import uptime  # noqa: F401 - python-can makes pcan stamps epoch-based with it

                return "host"
            except ImportError:
                return "estimate"
        return "estimate"

    def resolved_timer(self) -> str:
        if self.sync_timer != "auto":
            return self.sync_timer
        if self.sync_counter:
            return "thread"  # the counter changes every frame: ours to send
        return {"socketcan": "periodic", "socketcand": "bcm"}.get(self.interface, "thread")


class PressureSensors(_Strict):
    nodes: dict[Literal["p_ch", "p_h", "p_l", "p_acc"], int] = {
        "p_ch": 0x11,
        "p_h": 0x12,
        "p_l": 0x13,
        "p_acc": 0x14,
    }
    remap: dict[Literal["p_ch", "p_h", "p_l", "p_acc"], Literal["none", "real32"]] = Field(
        default_factory=dict,
        description="remap a transmitter's TPDO to 0x6130 REAL32 in "
        "pre-operational (where the device allows it, e.g. WIKA D-20-9)",
    )

    @model_validator(mode="after")
    def _ids(self):
        for ch, nid in self.nodes.items():
            if not 1 <= nid <= 127:
                raise ValueError(f"node id of {ch} must be 1..127, got {nid}")
        return self


class PositionSensor(_Strict):
    node_id: int = Field(0x20, ge=1, le=127)
    range_m: tuple[float, float] | None = Field(
        None,
        description="the transducer's measuring range as x_L reads it [low, high] (after "
        "calibration); null: it covers the cylinder's stroke",
    )

    @model_validator(mode="after")
    def _range(self):
        if self.range_m is not None and not self.range_m[0] < self.range_m[1]:
            raise ValueError(
                f"range_m must be [low, high] with low < high, got {list(self.range_m)}"
            )
        return self


class Cylinder(_Strict):
    """The cylinder's travel in x_L's coordinates (drivers/bench/stroke.py; rig/run/stroke.py plans against it): the end
    stops at low_end_m and low_end_m + stroke_m; x_L within margin_m of an end (or of the
    position sensor's range) trips; a re-centre brings x_L back to recentre_to_m."""

    stroke_m: float = Field(
        0.1,
        gt=0,
        le=10,
        description="travel between the end stops [A]: 2 l_0 (the paper's rig omits it; "
        "model/parameters.yaml l_0 = 0.05 m, the high side's fluid length at x_L = 0)",
    )
    low_end_m: float | None = Field(
        None, ge=-10, le=10, description="x_L at the low end stop (null: -stroke_m/2)"
    )
    margin_m: float = Field(0.005, ge=0, le=1, description="trip this close to an end")
    recentre: Literal["prompt"] = Field(
        "prompt",
        description="how the piston is brought back: prompt (the operator does it and "
        "presses Enter; on the simulated rig the plant does it)",
    )
    recentre_to_m: float | None = Field(
        None, ge=-10, le=10, description="x_L a re-centre brings the piston to (null: mid-stroke)"
    )
    need_factor: float = Field(
        1.2,
        ge=1,
        le=10,
        description="a step's expected travel (the model's steady flow over its whole "
        "settle + measure) times this [A: the model's flow within 20 %]",
    )

    @model_validator(mode="after")
    def _inside(self):
        from drivers.bench.stroke import travel

        travel(self, None)  # a ValueError names what does not fit
        return self


class CurrentMonitor(_Strict):
    """The CiA 401 analog-input module that samples the amplifier's current- and voltage-monitor
    outputs on the rig's SYNC: channels i_coil [A] and u_coil [V]."""

    node_id: int = Field(0x30, ge=1, le=127)
    inputs: tuple[int, int] = Field(
        (1, 2), description="module inputs of the current and the voltage monitor"
    )
    volts_per_count: float = Field(..., gt=0, description="the module's input scale, V per count")
    amps_per_volt: float = Field(
        ..., gt=0, description="the amplifier's current-monitor factor, A per V"
    )
    volts_per_volt: float = Field(
        ..., gt=0, description="the amplifier's voltage-monitor factor, V per V"
    )


class ChannelOptions(_Strict):
    """Per CAN channel: what an EMCY of its node does, and the stuck-value check."""

    emcy: Literal["flag", "warn", "trip"] = Field(
        "flag",
        description="flag: samples invalid until "
        "the node's error reset; warn: an event only; trip: abort",
    )
    stuck_frames: int | None = Field(
        None,
        ge=2,
        description="identical frames in a row that count as a stuck sensor (null: no check)",
    )
    range_mpa: tuple[float, float] | None = Field(
        None,
        description="a pressure transmitter's measuring range [low, high] in MPa, as it reads "
        "(before calibration): a reading beyond it is out of range, i.e. over-pressure above "
        "(docs/hardware.md); null: only the transmitter's own over-range flag counts",
    )

    @model_validator(mode="after")
    def _range(self):
        r = self.range_mpa
        if r is not None and not (-0.1 <= r[0] < r[1] <= 1000):
            raise ValueError(
                f"range_mpa {list(r)}: [low, high] MPa with -0.1 <= low < high <= 1000 "
                f"(gauge pressure is never below -0.1 MPa)"
            )
        return self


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


class SerialPort(_Strict):
    port: str = Field(..., description="device path, pyserial URL, or 'sim' on the simulated rig")
    baudrate: int = Field(115200, ge=1200, le=10_000_000)
    timeout_s: float = Field(0.2, gt=0, le=10)


class Generator(SerialPort):
    max_output_v: float = Field(
        10.0, gt=0, le=50, description="output range into high impedance, ±V"
    )
    load_ohm: float = Field(
        math.inf,
        ge=1,
        allow_inf_nan=True,
        description="OUTP1:LOAD, the load the generator is told it "
        "drives: inf for the amplifier's 100 kOhm input (a 33500B ships at 50 Ohm "
        "and then delivers twice the programmed level into high impedance)",
    )

    @model_validator(mode="after")
    def _load(self):
        if not (1 <= self.load_ohm <= 10_000 or math.isinf(self.load_ohm)):
            raise ValueError(f"load_ohm must be 1..10000 Ohm or inf, got {self.load_ohm:g}")
        return self


class Amplifier(SerialPort):
    """HUBERT A1230 on its USB virtual COM port (9600 8N1, INSTRUMENTS.md §2)."""

    baudrate: int = Field(9600, ge=1200, le=10_000_000)
    timeout_s: float = Field(
        0.6,
        gt=0,
        le=10,
        description="longer than the amplifier's 500 ms "
        "frame timer, so its 0xFD answer to a split frame is read",
    )
    address: int = Field(1, ge=1, le=100, description="1..99, or 100 (answered by every amplifier)")
    input: Literal["100k", "50"] = Field(
        "100k", description="the input relay switched on before the output (100 kOhm, or 50 Ohm)"
    )
    gain: float = Field(
        1.0,
        gt=0,
        le=10,
        description="relative voltage gain, as set on the "
        "amplifier (not remotely settable): recorded with the session, used by the twin",
    )
    interlock_on_means: Literal["loop_open", "loop_closed"] = Field(
        "loop_open",
        description="what the interlock signal query 0x56 answering 1 ('on') means; the manual "
        "does not say: loop_open (the loop open, output blocked; the driver's reading [A]) or "
        "loop_closed (the loop closed, output allowed). Check it on the bench (docs/hardware.md)",
    )


class FlowMeter(SerialPort):
    """A Modbus RTU flow meter on RS-485 (INSTRUMENTS.md §6-§7); the defaults are an E+H Promass
    83's factory settings."""

    preset: Literal["PROMASS_83", "SITRANS_F_MASS_6000"] = Field(
        "PROMASS_83",
        description="the register map (addresses, types, units, status) of the product",
    )
    baudrate: int = Field(19200, ge=1200, le=10_000_000)
    timeout_s: float = Field(0.2, gt=0, le=10)
    device_id: int = Field(
        247, ge=1, le=247, description="Modbus address (the Promass ships at 247)"
    )
    parity: Literal["E", "O", "N"] = Field("E", description="8E1 at the factory")
    stopbits: Literal[1, 2] = 1
    byte_order: Literal["0-1-2-3", "3-2-1-0", "2-3-0-1", "1-0-3-2"] = Field(
        "1-0-3-2",
        description="of a float's bytes on the wire (E+H register 4915's coding: byte 3 the "
        "most significant, listed as sent; the factory 1-0-3-2 is C D A B)",
    )
    poll_hz: float = Field(15.0, ge=1, le=50)
    function_code: Literal[3, 4] | None = Field(
        None, description="03 holding or 04 input registers (default: the preset's)"
    )
    registers: dict[str, Register | None] = Field(
        default_factory=dict,
        description="the register map, quantity by quantity (volume_flow, "
        "totalizer, status, mass_flow, temperature, identity): each replaces the preset's entry; "
        "null removes an optional one",
    )
    status_ok: list[int] | None = Field(
        None,
        description="status values that mean 'measurement "
        "valid' (default: the preset's; Promass 83: 1)",
    )

    def register_map(self) -> "RegisterMap":
        """The preset with this file's entries (addresses, types, units) applied."""
        from drivers.flowmeter.registers import PRESETS, custom_map, quantity

        entries = {
            n: (None if r is None else quantity(n, r.address, r.type, r.unit, r.registers))
            for n, r in self.registers.items()
        }
        return custom_map(
            PRESETS[self.preset],
            entries,
            function_code=self.function_code,
            status_ok=None if self.status_ok is None else frozenset(self.status_ok),
        )

    @model_validator(mode="after")
    def _map(self):
        self.register_map()  # a ValueError here names the quantity and what is allowed
        return self


class Register(_Strict):
    """One quantity in the flow meter's map, as its manual gives it."""

    address: int = Field(
        ...,
        ge=0,
        le=65535,
        description="0-based PDU address as on the wire (E+H 'register 2009' is 2008)",
    )
    type: Literal["float32", "float64", "int16", "uint16", "string"] = "float32"
    unit: str = Field(
        "",
        description="the meter's unit: L/min, L/s, L/h, mL/min, m³/s, m³/h (flow); "
        "L, mL, m³ (totaliser); kg/s, kg/h (mass flow); °C; none for status/identity",
    )
    registers: int = Field(0, ge=0, le=125, description="a string's length in registers")


class Limits(_Strict):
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


#: the faults a simulated rig's schedule may inject, by instrument: fault -> what `value` is (or None)
CAN_FAULTS: dict[str, str | None] = {
    "silent": None,  # the node unplugged: no TPDO, heartbeat, SDO or EMCY
    "resume": None,  # undo silent, stuck and bad_frames
    "stuck": None,  # every TPDO repeats its last payload
    "bad_frames": "DLC of every TPDO from now on (bytes, 0..8)",
    "emcy": "EMCY error code (e.g. 0x5000 device hardware)",
}
SIM_FAULTS: dict[str, dict[str, str | None]] = {
    **{ch: dict(CAN_FAULTS) for ch in SENSOR_KEYS},
    "plant": {
        "pressure_offset_p_ch": "Pa added to the true p_ch",
        "pressure_offset_p_h": "Pa added to the true p_h",
        "pressure_offset_p_l": "Pa added to the true p_l",
        "pressure_offset_p_acc": "Pa added to the true p_acc",
    },
    "amplifier": {
        "over_temperature": None,
        "short_circuit": None,
        "overcurrent_pos": None,
        "overcurrent_neg": None,
        "hardware_failure": None,
        "interlock": None,
        "interlock_closed": None,  # the loop closed again (a latched trip stays latched)
        "clear": None,
        "drop_replies": "replies to drop",
        "corrupt_reply": None,
    },
    "generator": {
        "error": "SCPI error code put in the error queue (e.g. -222)",
        "drop_replies": "replies to drop",
    },
    "flowmeter": {
        "sensor_fault": None,
        "sensor_ok": None,
        "exception": "Modbus exception code (1..4) of the next reply",
        "drop_replies": "replies to drop",
        "corrupt_reply": None,
    },
}


class Fault(_Strict):
    """One entry of a simulated rig's fault schedule: `at_s` after the rig starts acquiring (the
    run's start, on every clock), `instrument` suffers `fault` (SIM_FAULTS lists them), with
    `value` where it takes one."""

    at_s: float = Field(..., ge=0, le=86_400)
    instrument: str
    fault: str
    value: float | None = None

    @model_validator(mode="after")
    def _known(self):
        kinds = SIM_FAULTS.get(self.instrument)
        if kinds is None:
            raise ValueError(
                f"instrument {self.instrument!r} is not one the simulation can fault "
                f"(one of {', '.join(SIM_FAULTS)})"
            )
        if self.fault not in kinds:
            raise ValueError(
                f"{self.instrument}: fault {self.fault!r} is not simulated (one of "
                f"{', '.join(kinds)})"
            )
        needs = kinds[self.fault]
        if needs is not None and self.value is None:
            raise ValueError(f"{self.instrument}.{self.fault} needs a value: {needs}")
        if needs is None and self.value is not None:
            raise ValueError(f"{self.instrument}.{self.fault} takes no value")
        if self.value is not None and not math.isfinite(self.value):
            raise ValueError(f"{self.instrument}.{self.fault}: value must be finite")
        return self


class SimFlowMeterTiming(_Strict):
    """The simulated flow meter's timing; the defaults are its manual's (E+H Promass: reply
    delay 10 ms, register 4916; direct access 25-50 ms a request, the scan list's buffer 3-5 ms)."""

    reply_delay_ms: float = Field(10.0, ge=0, le=100, description="register 4916 at power-on")
    direct_access_ms: tuple[float, float] = Field(
        (25.0, 50.0), description="[low, high] of a register read directly (uniform)"
    )
    scan_access_ms: tuple[float, float] = Field(
        (3.0, 5.0), description="[low, high] of a read from the scan list's data area (5051-)"
    )

    @model_validator(mode="after")
    def _ranges(self):
        for name in ("direct_access_ms", "scan_access_ms"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi <= 1000:
                raise ValueError(f"{name} must be [low, high] with 0 <= low <= high <= 1000 ms")
        return self


class Simulation(_Strict):
    """The simulated plant's own 'true' parameters and the sensors' imperfections."""

    params: str | None = Field(None, description="parameter file for the plant (default nominal)")
    set: list[str] = Field(default_factory=list, description="NAME=VALUE overrides for the plant")
    seed: int = 0
    pressure_noise_pa: float = Field(2000.0, ge=0)
    position_noise_m: float = Field(1e-6, ge=0)
    current_noise_a: float = Field(2e-3, ge=0)
    flow_noise_lpm: float = Field(0.005, ge=0)
    sensor_errors: Literal["none", "budget"] = Field(
        "none",
        description="budget: each simulated sensor's own error (a gain and an offset) drawn, "
        "seeded by `seed`, from its channel's uncertainty budget (docs/uncertainty.md); none: "
        "only the noise above",
    )
    flowmeter: SimFlowMeterTiming = Field(
        default_factory=SimFlowMeterTiming,
        description="the simulated flow meter's reply delay and access times (default: its manual's)",
    )
    accumulator_mpa: float = Field(0.4, ge=0, le=50)
    load_kg: float = Field(0.0, ge=0, le=1000)
    faults: list[Fault] = Field(
        default_factory=list,
        description="a fault schedule: "
        "[{at_s: 3.0, instrument: p_h, fault: silent}, ...] (rehearse a "
        "trip or an interlock without Python; SIM_FAULTS lists them)",
    )
    clock: Literal["paced", "wall"] = Field(
        "paced",
        description="`rig run`'s clock on this simulated rig: paced (virtual time never "
        "ahead of the wall: on a machine too busy for real time the simulation runs slower and "
        "says so, and no sample is lost) or wall (true real time, the simulated instruments in "
        "their own process, as real ones: the benchmarks' mode); `rig run --clock` overrides it",
    )
    process: Literal["separate", "inline"] = Field(
        "separate",
        description="real time: run the simulated instruments and the plant in their "
        "own process (separate: as real instruments, off the rig's GIL) or in the rig's (inline); "
        "--fast always runs them inline",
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
    limits: Limits = Limits()
    twin: Twin = Twin()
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
        return self.checks.get(name, CheckOptions())  # type: ignore[call-overload]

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
