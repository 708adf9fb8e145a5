"""The rig file's serial instruments: the generator, the amplifier, the flow meter and its
registers."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Literal

from pydantic import Field, model_validator

if TYPE_CHECKING:
    from drivers.flowmeter.registers import RegisterMap
from drivers.bench.rigfile_base import _Strict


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
