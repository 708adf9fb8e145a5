"""The CiA 406 position sensor's driver (Temposonics E; INSTRUMENTS.md §5)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import ClassVar, Unpack

import canopen

from drivers.canopen.codes import NAN, PROFILE_406, emcy_meaning
from drivers.canopen.sensor_types import (
    _RANK,
    EmcyEffect,
    EmcyEvent,
    MapEntry,
    SensorIdentity,
    SensorOptions,
    Tpdo,
)
from drivers.canopen.sensors import CanopenSensor
from drivers.canopen.tpdo_setup import NO_LAYOUT, FrameUnpack, frame_layout
from drivers.core.errors import ProtocolError


# ---------------------------------------------------------------------------- CiA 406 position
class PositionSensor(CanopenSensor):
    """CiA 406 Temposonics-style position sensor: x_L [m] (and v_L [m/s]) (§5).

    Commissioning disables the shipped 1 ms event timer (type 254 → 1, timer 0) and enables the
    heartbeat; 0x6005 steps are read once; 0x6503 bit 0 (missing magnet) is read at commissioning.
    """

    KIND = "position sensor"
    PROFILE = PROFILE_406
    EMCY_TABLE: ClassVar[Mapping[int, str]] = {
        0x0000: "error reset or no error",
        0x3100: "main voltage",
        0x5000: "device hardware",
        0x6300: "data set",
        0x8100: "communication",
        0x8110: "CAN overrun (objects lost)",
        0x8120: "CAN in error or heartbeat error",
        0x8130: "life guard or heartbeat error",
        0x8140: "recovered from bus off",
        0x8150: "CAN ID collision",
        0x8210: "PDO not processed due to length error",
        0xFF00: "magnet missing",  # 0xFF00 [A]
    }
    POSITION, VELOCITY, AREA = (0x6020, 1), (0x6030, 1), (0x6400, 1)

    def __init__(
        self,
        network: canopen.Network,
        node_id: int,
        channels: Sequence[str] = ("x_L", "v_L"),
        **kw: Unpack[SensorOptions],
    ) -> None:
        if not 1 <= len(channels) <= 2:
            raise ValueError("channels: (position,) or (position, velocity)")
        units = ("m", "m/s")
        super().__init__(network, node_id, [(c, units[i]) for i, c in enumerate(channels)], **kw)
        self._unpack: FrameUnpack = NO_LAYOUT.unpack_from
        self.position_step_nm: int | None = None
        self.velocity_step: int | None = None  # in 0.01 mm/s
        self.magnet_missing = False
        self._power_on_pending = True
        self._ix: int = 0
        self._iv: int | None = None
        self._ia: int | None = None
        self._kx = self._ox = self._kv = self._ov = NAN
        self._nan: tuple[float, ...] = (NAN,) * len(self.channels)

    def expect_power_on(self) -> None:
        """The node was reset: its next EMCY is the meaningless power-on one (§5) until commissioned."""
        self._power_on_pending = True
        self._commissioned = False

    def _carries(self, entries: Sequence[MapEntry]) -> bool:
        keys = {(e.index, e.subindex) for e in entries}
        return self.POSITION in keys

    def _wanted_text(self) -> str:
        return "0x6020:01 position"

    def _read_scaling(self, tpdo: Tpdo) -> None:
        keys = {(e.index, e.subindex) for e in tpdo.entries}
        if len(self.channels) > 1 and self.VELOCITY not in keys:
            raise ProtocolError(
                self.label,
                f"TPDO{tpdo.number} mapping",
                f"channel {self.channels[1][0]} needs 0x6030:01 velocity, mapping is "
                f"{', '.join(map(str, tpdo.entries))}",
            )
        step = int(self.sdo.read(0x6005, 1, "I"))
        vstep = int(self.sdo.read(0x6005, 2, "I")) if len(self.channels) > 1 else 1
        if step <= 0 or vstep <= 0:
            raise ProtocolError(
                self.label,
                "read 0x6005",
                f"measuring steps {step} × 0.001 µm, {vstep} × 0.01 mm/s: must be positive",
            )
        self.position_step_nm, self.velocity_step = step, vstep
        alarms = self.sdo.try_read(0x6503, 0, "H")
        self.magnet_missing = bool(alarms is not None and int(alarms) & 0x0001)

    def _build_decoder(self, tpdo: Tpdo) -> None:
        st, pos = frame_layout(self.label, tpdo, [self.POSITION, self.VELOCITY, self.AREA])
        self._unpack = st.unpack_from
        self._ix, self._iv, self._ia = (
            pos[0] or 0,
            pos[1] if len(self.channels) > 1 else None,
            pos[2],
        )
        cx = self.calibration[0]
        self._kx, self._ox = (self.position_step_nm or 0) * 1e-9 * cx.scale, cx.offset
        if len(self.channels) > 1:
            cv = self.calibration[1]
            self._kv, self._ov = (self.velocity_step or 0) * 1e-5 * cv.scale, cv.offset
        self._nan = (NAN,) * len(self.channels)

    def decode(self, data: bytes) -> tuple[float, ...]:
        if len(data) != self.payload_bytes:
            raise self._dlc_error(data)
        r = self._unpack(data)
        if self.magnet_missing or (self._ia is not None and int(r[self._ia]) & 0x01):
            return self._nan
        if self._iv is None:
            return (r[self._ix] * self._kx + self._ox,)
        return (r[self._ix] * self._kx + self._ox, r[self._iv] * self._kv + self._ov)

    def quanta(self) -> dict[str, tuple[float, float]]:
        q = ((self._kx, self._ox), (self._kv, self._ov))
        return {c: q[i] for i, (c, _u) in enumerate(self.channels) if math.isfinite(q[i][0])}

    def on_emcy(self, code: int, register: int, data: bytes) -> EmcyEvent:
        meaning = emcy_meaning(code, self.EMCY_TABLE)
        effect: EmcyEffect
        if code == 0:
            self.magnet_missing = False
            effect = "clear"
        elif self._power_on_pending and not self._commissioned:
            self._power_on_pending = False
            meaning, effect = (
                f"power-on EMCY (no meaningful content, §5); code reads {meaning}",
                "ignore",
            )
        elif code == 0xFF00 or register & 0x80:
            self.magnet_missing = True
            meaning = f"{meaning}; position invalid (magnet missing / transducer error)"
            effect = self.emcy_policy if _RANK[self.emcy_policy] >= _RANK["flag"] else "flag"
        else:
            effect = self.emcy_policy
        return EmcyEvent(self.node_id, code, register, bytes(data), meaning, effect)

    def identity(self) -> SensorIdentity:
        out = super().identity()
        if self.position_step_nm is not None:
            out |= {
                "position_step_nm": self.position_step_nm,
                "velocity_step_mm_s": (self.velocity_step or 0) * 0.01,
                "magnet_missing": self.magnet_missing,
            }
        return out

    def read_now(self) -> dict[str, float]:
        self._require_commissioned()
        alarms = self.sdo.try_read(0x6503, 0, "H")
        invalid = self.magnet_missing or bool(alarms is not None and int(alarms) & 1)
        x = NAN if invalid else int(self.sdo.read(0x6020, 1, "i")) * self._kx + self._ox
        out = {self.channels[0][0]: x}
        if len(self.channels) > 1:
            v = NAN if invalid else int(self.sdo.read(0x6030, 1, "h")) * self._kv + self._ov
            out[self.channels[1][0]] = v
        return out
