"""The protocol's `suspend:` block (in `defaults`): the conditions that suspend a run instead of
aborting it, how the drive is held meanwhile, and when the run resumes or gives up.

    defaults:
      suspend:
        hold: output_off          # or setpoint (hold_frequency_hz, hold_vpp_v, hold_bias_v)
        resume_after_s: 1.0       # the condition clear this long (rig time): the step is re-run
        max_suspend_s: 300        # suspended longer than this: the run aborts
        max_suspensions: 10       # a step suspended more often than this: the run aborts
        operator: true            # the operator's pause (the p key, `rig pause`)
        sensor_silent: true       # a channel silent for sensor_silent_s (< its trip time)
        sensor_silent_s: 0.25     # default: half the rig file's sensor_timeout_s
        emcy: true                # an EMCY warning of a CAN node (rig file: channels.<ch>.emcy warn)
        residual_windows: 3       # the twin's residual warning held for 3 windows (null: off)
        p_acc_min_mpa: 0.3        # the accumulator pressure outside [min, max] (each optional)
        p_acc_max_mpa: 0.5
        p_acc_tolerance_pct: 10   # or: more than 10 % off the step's accumulator_mpa (a sweep)

Without a `suspend:` block only the operator's pause suspends (with the defaults above). The
abort conditions (the limits, the trips, the residual `abort` band) are not changed by any of
this and always win. The hold set-point is checked against the limits in force like a step's.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = ["Suspend", "hold_problems"]

#: a duration in a suspend block may be at most one day (as every duration of a protocol)
_DAY_S = 86_400.0


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


class Suspend(_Strict):
    """The suspenders of a protocol and the hold (see the module's docstring)."""

    hold: Literal["output_off", "setpoint"] = Field(
        default="output_off",
        description="output_off: generator output off, amplifier standby; setpoint: the drive "
        "held at hold_frequency_hz, hold_vpp_v, hold_bias_v",
    )
    hold_frequency_hz: Annotated[float, Field(ge=0)] | None = Field(
        default=None, description="the hold's frequency, Hz (default: the step's)"
    )
    hold_vpp_v: Annotated[float, Field(ge=0)] | None = Field(
        default=None, description="the hold's amplitude, V peak-to-peak (hold: setpoint)"
    )
    hold_bias_v: float | None = Field(default=None, description="default: hold_vpp_v / 2")
    resume_after_s: Annotated[float, Field(ge=0, le=_DAY_S)] = 1.0
    max_suspend_s: Annotated[float, Field(gt=0, le=_DAY_S)] = 300.0
    max_suspensions: Annotated[int, Field(ge=1, le=1000)] = 10
    operator: bool = True
    sensor_silent: bool = True
    sensor_silent_s: Annotated[float, Field(gt=0, le=_DAY_S)] | None = None
    emcy: bool = True
    residual_windows: Annotated[int, Field(ge=1, le=10_000)] | None = None
    p_acc_min_mpa: Annotated[float, Field(ge=0)] | None = None
    p_acc_max_mpa: Annotated[float, Field(gt=0)] | None = None
    p_acc_tolerance_pct: Annotated[float, Field(gt=0, le=100)] | None = Field(
        default=None, description="p_acc more than this % off the step's accumulator_mpa"
    )

    @model_validator(mode="after")
    def _consistent(self) -> "Suspend":
        given = [
            n
            for n in ("hold_frequency_hz", "hold_vpp_v", "hold_bias_v")
            if getattr(self, n) is not None
        ]
        if self.hold == "output_off" and given:
            raise ValueError(f"{given[0]} is only for hold: setpoint (hold is output_off)")
        if self.hold == "setpoint" and self.hold_vpp_v is None:
            raise ValueError("hold: setpoint needs hold_vpp_v (V peak-to-peak, >= 0)")
        lo, hi = self.p_acc_min_mpa, self.p_acc_max_mpa
        if lo is not None and hi is not None and lo >= hi:
            raise ValueError(f"p_acc_min_mpa = {lo:g} MPa must be below p_acc_max_mpa = {hi:g} MPa")
        return self

    def hold_drive(self, frequency_hz: float) -> tuple[float, float, float] | None:
        """The hold's (frequency, vpp, bias) while the step at frequency_hz is suspended;
        None: output off."""
        if self.hold == "output_off" or self.hold_vpp_v is None:
            return None
        f = self.hold_frequency_hz if self.hold_frequency_hz is not None else frequency_hz
        b = self.hold_bias_v if self.hold_bias_v is not None else self.hold_vpp_v / 2
        return (float(f), float(self.hold_vpp_v), float(b))


def hold_problems(
    s: Suspend,
    max_vpp_v: float,
    min_frequency_hz: float,
    max_frequency_hz: float,
    max_output_v: float,
    sensor_timeout_s: float,
) -> list[tuple[str, str]]:
    """The suspend block against the limits in force: (field, message) per problem."""
    out: list[tuple[str, str]] = []
    if s.hold_vpp_v is not None and s.hold_vpp_v > max_vpp_v:
        out.append(
            ("hold_vpp_v", f"hold_vpp_v = {s.hold_vpp_v:g} V is above max_vpp_v = {max_vpp_v:g} V")
        )
    f = s.hold_frequency_hz
    if f is not None and not (min_frequency_hz <= f <= max_frequency_hz):
        out.append(
            (
                "hold_frequency_hz",
                f"hold_frequency_hz = {f:g} Hz must be between min_frequency_hz = "
                f"{min_frequency_hz:g} and max_frequency_hz = {max_frequency_hz:g} Hz",
            )
        )
    d = s.hold_drive(f if f is not None else min_frequency_hz)
    if d is not None and abs(d[2]) + d[1] / 2 > max_output_v + 1e-12:
        out.append(
            (
                "hold_bias_v",
                f"|hold_bias_v| + hold_vpp_v/2 = {abs(d[2]) + d[1] / 2:g} V is beyond the "
                f"generator's output window +-{max_output_v:g} V",
            )
        )
    if s.sensor_silent_s is not None and s.sensor_silent_s >= sensor_timeout_s:
        out.append(
            (
                "sensor_silent_s",
                f"sensor_silent_s = {s.sensor_silent_s:g} s must be below the rig's "
                f"sensor_timeout_s = {sensor_timeout_s:g} s (a silence that long trips)",
            )
        )
    return out
