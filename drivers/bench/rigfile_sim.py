"""The rig file's simulation section: the simulated bench's parameters, noise, flow-meter timing
and scheduled faults."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Literal

from pydantic import Field, model_validator

if TYPE_CHECKING:
    pass
from drivers.bench.rigfile_base import SENSOR_KEYS, _Strict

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
