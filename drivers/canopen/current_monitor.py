"""The CiA 401 analog-input module's driver (esd CBX-AI420, the amplifier's current monitor)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Unpack

import canopen

from drivers.canopen.codes import MAPPED_TYPES, NAN, PROFILE_401
from drivers.canopen.sensor_types import MapEntry, SensorIdentity, SensorOptions, Tpdo
from drivers.canopen.sensors import CanopenSensor
from drivers.canopen.tpdo_setup import NO_LAYOUT, FrameUnpack, frame_layout


# ---------------------------------------------------------------------------- CiA 401 analog in
class CurrentMonitor(CanopenSensor):
    """CiA 401 analog-input module sampling the amplifier's current/voltage monitor outputs (§3).

    ``inputs``: the module's sub-indices of the two inputs (coil current, coil voltage); the TPDO that
    maps both (as 0x6402 INT32 or 0x6401 INT16) is used. Counts → volts → A and V by the factors given.
    """

    KIND = "current monitor"
    PROFILE = PROFILE_401

    def __init__(
        self,
        network: canopen.Network,
        node_id: int,
        channels: Sequence[str] = ("i_coil", "u_coil"),
        *,
        inputs: tuple[int, int] = (1, 2),
        volts_per_count: float,
        amps_per_volt: float,
        volts_per_volt: float,
        **kw: Unpack[SensorOptions],
    ) -> None:
        if len(channels) != 2 or len(inputs) != 2:
            raise ValueError("channels and inputs: two each (current, voltage)")
        if not all(1 <= s <= 254 for s in inputs):
            raise ValueError(f"inputs {inputs}: sub-indices 1..254")
        super().__init__(network, node_id, [(channels[0], "A"), (channels[1], "V")], **kw)
        self._unpack: FrameUnpack = NO_LAYOUT.unpack_from
        self.inputs = tuple(inputs)
        self.volts_per_count = float(volts_per_count)
        self.amps_per_volt = float(amps_per_volt)
        self.volts_per_volt = float(volts_per_volt)
        self.input_object: int | None = None
        self._ia = self._ib = 0
        self._ki = self._oi = self._ku = self._ou = NAN

    def _object(self, entries: Sequence[MapEntry]) -> int | None:
        keys = {(e.index, e.subindex) for e in entries}
        for index in (0x6402, 0x6401):
            if all((index, s) in keys for s in self.inputs):
                return index
        return None

    def _carries(self, entries: Sequence[MapEntry]) -> bool:
        return self._object(entries) is not None

    def _wanted_text(self) -> str:
        return f"inputs {self.inputs} of 0x6402 (INT32) or 0x6401 (INT16) in one TPDO"

    def _read_scaling(self, tpdo: Tpdo) -> None:
        self.input_object = self._object(tpdo.entries)

    def _build_decoder(self, tpdo: Tpdo) -> None:
        assert self.input_object is not None
        st, pos = frame_layout(self.label, tpdo, [(self.input_object, s) for s in self.inputs])
        self._unpack = st.unpack_from
        self._ia, self._ib = pos[0] or 0, pos[1] or 0
        ci, cu = self.calibration
        self._ki, self._oi = self.volts_per_count * self.amps_per_volt * ci.scale, ci.offset
        self._ku, self._ou = self.volts_per_count * self.volts_per_volt * cu.scale, cu.offset

    def decode(self, data: bytes) -> tuple[float, ...]:
        if len(data) != self.payload_bytes:
            raise self._dlc_error(data)
        r = self._unpack(data)
        return (r[self._ia] * self._ki + self._oi, r[self._ib] * self._ku + self._ou)

    def quanta(self) -> dict[str, tuple[float, float]]:
        q = ((self._ki, self._oi), (self._ku, self._ou))
        return {c: q[i] for i, (c, _u) in enumerate(self.channels) if math.isfinite(q[i][0])}

    def identity(self) -> SensorIdentity:
        out = super().identity()
        if self.input_object is not None:
            out |= {
                "inputs": [f"0x{self.input_object:04X}:{s:02X}" for s in self.inputs],
                "volts_per_count": self.volts_per_count,
            }
        return out

    def read_now(self) -> dict[str, float]:
        self._require_commissioned()
        assert self.input_object is not None
        fmt = MAPPED_TYPES[self.input_object][0]
        a, b = (self.sdo.read(self.input_object, s, fmt) for s in self.inputs)
        return {
            self.channels[0][0]: a * self._ki + self._oi,
            self.channels[1][0]: b * self._ku + self._ou,
        }
