"""The CiA 404 pressure transducers' driver (Danfoss DST P92C, WIKA D-20-9, JUMO CANtrans p;
INSTRUMENTS.md §4)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import ClassVar, Literal, Unpack

import canopen

from drivers.canopen.codes import (
    MAPPED_TYPES,
    NAN,
    PROFILE_404,
    UNITS_303_2,
    prefix_exponent,
    unit_name,
)
from drivers.canopen.sensor_types import MapEntry, SensorIdentity, SensorOptions, Tpdo
from drivers.canopen.sensors import CanopenSensor
from drivers.canopen.tpdo_setup import NO_LAYOUT, FrameUnpack, frame_layout
from drivers.core.errors import ProtocolError

# ---------------------------------------------------------------------------- CiA 404 pressure
#: 0x6150 status (JUMO [C], Danfoss [A]) -> decoded value: b1 alone over range (+inf), b2 alone
#: under range (-inf); any other status (b0 sensor faulty, unknown bits) is looked up as NaN
_STATUS_RANGE: dict[int, float] = {0x02: math.inf, 0x04: -math.inf}


class PressureTransducer(CanopenSensor):
    """CiA 404 pressure transducer, one channel in Pa (§4; rules in the module docstring).

    ``remap="real32"`` (rig file): replace the process value entry by 0x6130:01 REAL32 (WIKA 0x2090 →
    0x6130, §4), keeping the other entries; done in PRE-OP, refused → kept as is on a fixed mapping.
    """

    KIND = "pressure transducer"
    PROFILE = PROFILE_404
    VALUES: ClassVar[tuple[tuple[int, int], ...]] = ((0x6130, 1), (0x9130, 1), (0x2090, 0))
    STATUS: ClassVar[tuple[int, int]] = (0x6150, 1)

    def __init__(
        self,
        network: canopen.Network,
        node_id: int,
        channel: str,
        *,
        remap: Literal["none", "real32"] = "none",
        range_pa: tuple[float, float] | None = None,
        **kw: Unpack[SensorOptions],
    ) -> None:
        if remap not in ("none", "real32"):
            raise ValueError(f"remap {remap!r}: 'none' or 'real32'")
        if range_pa is not None and not range_pa[0] < range_pa[1]:
            raise ValueError(f"range_pa {range_pa}: low end below high end")
        self.remap = remap
        self.range_pa = range_pa  # the measuring range, Pa as the device reads (None: unknown)
        super().__init__(network, node_id, ((channel, "Pa"),), **kw)
        self._unpack: FrameUnpack = NO_LAYOUT.unpack_from
        self.value_object: tuple[int, int] | None = None
        self.unit_code: int | None = None
        self.decimals: int | None = None
        self.factor = NAN  # device value -> Pa, before calibration
        self._iv: int = 0
        self._is: int | None = None
        self._k, self._o = NAN, 0.0
        self._lo, self._hi = -math.inf, math.inf  # range_pa in the mapped value's counts

    def _value_entry(self, entries: Sequence[MapEntry]) -> MapEntry | None:
        for e in entries:
            if (e.index, e.subindex) in self.VALUES:
                return e
        return None

    def _carries(self, entries: Sequence[MapEntry]) -> bool:
        return self._value_entry(entries) is not None

    def _wanted_text(self) -> str:
        return "0x6130:01 REAL32, 0x9130:01 INT32 or 0x2090:00 INT32"

    def _remap(self, entries: list[MapEntry]) -> list[MapEntry] | None:
        value = self._value_entry(entries)
        if self.remap != "real32" or value is None or value.index == 0x6130:
            return None
        out, offset = [], 0
        for e in entries:
            e = (
                MapEntry(0x6130, 1, 32, offset)
                if e is value
                else MapEntry(e.index, e.subindex, e.bits, offset)
            )
            out.append(e)
            offset += e.bits
        return out

    def _read_scaling(self, tpdo: Tpdo) -> None:
        value = self._value_entry(tpdo.entries)
        assert value is not None
        self.value_object = (value.index, value.subindex)
        sub = value.subindex or 1  # [A] 0x2090:00 uses 0x6131:01 / 0x6132:01
        code = self.sdo.try_read(0x6131, sub, "I")
        if code is None:
            raise ProtocolError(
                self.label, f"read 0x6131:{sub:02X}", "no physical unit object: scale unknown"
            )
        code = int(code)
        unit = UNITS_303_2.get(code >> 16 & 0xFF)
        if code & 0xFFFF or unit is None or unit[1] != "Pa":
            raise ProtocolError(
                self.label,
                f"read 0x6131:{sub:02X}",
                f"physical unit 0x{code:08X} ({unit_name(code)}) is not a pressure unit "
                f"(CiA 303-2 Pa 0x22 or bar 0x4E with a prefix)",
            )
        self.unit_code = code
        factor = unit[2] * 10.0 ** prefix_exponent(code >> 24 & 0xFF)
        if value.index != 0x6130:  # INT32: decimal digits
            digits = self.sdo.try_read(0x6132, sub, "B")
            if digits is None:
                raise ProtocolError(
                    self.label,
                    f"read 0x6132:{sub:02X}",
                    f"no decimal digits object for the INT32 value {value}: scale unknown",
                )
            self.decimals = int(digits)
            factor *= 10.0**-self.decimals
        self.factor = factor

    def _build_decoder(self, tpdo: Tpdo) -> None:
        value = self.value_object
        assert value is not None  # commission reads the scaling (and it) before the decoder
        st, pos = frame_layout(self.label, tpdo, [value, self.STATUS])
        self._unpack = st.unpack_from
        self._iv, self._is = pos[0] or 0, pos[1]
        cal = self.calibration[0]
        self._k, self._o = self.factor * cal.scale, cal.offset
        if self.range_pa is not None:  # the factor is positive (a CiA 303-2 unit, a power of ten)
            self._lo, self._hi = self.range_pa[0] / self.factor, self.range_pa[1] / self.factor

    def decode(self, data: bytes) -> tuple[float, ...]:
        if len(data) != self.payload_bytes:
            raise self._dlc_error(data)
        r = self._unpack(data)
        if self._is is not None and (status := r[self._is]):
            return (_STATUS_RANGE.get(int(status), NAN),)
        x = r[self._iv]
        if x > self._hi:
            return (math.inf,)
        if x < self._lo:
            return (-math.inf,)
        return (x * self._k + self._o,)

    def reported(self, data: bytes) -> tuple[float, ...]:
        """The reading the frame carries, calibrated, whatever its status (for a trip message
        about an out-of-range sample; never a sample value)."""
        if len(data) != self.payload_bytes:
            raise self._dlc_error(data)
        return (self._unpack(data)[self._iv] * self._k + self._o,)

    def quanta(self) -> dict[str, tuple[float, float]]:
        if self.decimals is None or not math.isfinite(self._k):  # REAL32, or not commissioned
            return {}
        return {self.channels[0][0]: (self._k, self._o)}

    def identity(self) -> SensorIdentity:
        out = super().identity()
        if self.unit_code is not None and self.value_object is not None:
            index, sub = self.value_object
            out |= {
                "unit": unit_name(self.unit_code),
                "decimals": self.decimals,
                "value_object": f"0x{index:04X}:{sub:02X}",
            }
        return out

    def read_now(self) -> dict[str, float]:
        self._require_commissioned()
        assert self.value_object is not None
        index, sub = self.value_object
        raw = self.sdo.read(index, sub, MAPPED_TYPES[index][0])
        if self._is is not None and self.sdo.read(*self.STATUS, "B"):
            return {self.channels[0][0]: NAN}
        return {self.channels[0][0]: raw * self._k + self._o}
