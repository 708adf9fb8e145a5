"""The rig file's sensor and channel sections: calibrations, uncertainties, the pressure and
position sensors, the cylinder, the current monitor, the channel options."""

from __future__ import annotations

import datetime
import math
import re
from typing import TYPE_CHECKING, Literal

from pydantic import Field, field_validator, model_validator

if TYPE_CHECKING:
    pass
from drivers.bench.rigfile_base import _Strict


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
