"""The simulated Temposonics E position sensor, CiA 406 (INSTRUMENTS.md §5)."""

from __future__ import annotations

from collections.abc import Mapping

from drivers.canopen.sim.cia301 import Node
from drivers.canopen.sim.od import (
    ERR_MANUFACTURER,
    PDO_NOT_VALID,
    RTR_NOT_ALLOWED,
    Identity,
    ObjectDictionary,
    OdEntry,
    TpdoDefault,
    Value,
    add_communication_profile,
)
from drivers.canopen.sim.products import (
    EMCY_HARDWARE,
    I16,
    I32,
    INT16_MAX,
    INT16_MIN,
    INT32_MAX,
    INT32_MIN,
    RO,
    RW,
    U8,
    U16,
    U32,
    Sensing,
    _Channel,
    _clamp,
    _rng,
)


# ---------------------------------------------------------------------------- Temposonics E
class TemposonicsE(Node):
    """MTS Temposonics E-Series position sensor, CiA 406 (factory defaults: module docstring).

    Plant keys x_L [m] (position) and v_L [m/s] (velocity)."""

    ALARM_MAGNET = 0x0001
    MAGNET_EMCY = EMCY_HARDWARE
    MAGNET_REGISTER = ERR_MANUFACTURER  # + generic bit 0 -> 0x81 "transducer"

    def __init__(
        self,
        node_id: int,
        *,
        name: str = "x_L",
        position_key: str = "x_L",
        velocity_key: str = "v_L",
        sensing: Mapping[str, Sensing] | None = None,
        seed: int = 0,
        position_step: int = 1000,
        velocity_step: int = 10,
        missing_position: str = "hold",
        identity: Identity | None = None,
        store_delay_s: float = 0.025,
    ) -> None:
        if missing_position not in ("hold", "zero"):
            raise ValueError("missing_position must be 'hold' or 'zero'")
        self.channels = (position_key, velocity_key)
        sensing = sensing or {}
        rng = _rng(seed, node_id)
        self._x = _Channel(position_key, sensing.get(position_key, Sensing()), rng)
        self._v = _Channel(velocity_key, sensing.get(velocity_key, Sensing()), rng)
        self.missing_position = missing_position
        self._missing = False
        od = ObjectDictionary()
        tpdos = [
            TpdoDefault(
                cob_id=RTR_NOT_ALLOWED | (0x180 + node_id),
                transmission_type=254,
                event_timer_ms=1,
                mapping=(0x60200120, 0x60300110, 0x64000108),
            )
        ]
        for n in (2, 3, 4):
            tpdos.append(
                TpdoDefault(
                    cob_id=PDO_NOT_VALID | RTR_NOT_ALLOWED | (0x80 + 0x100 * n + node_id),
                    transmission_type=254,
                    event_timer_ms=1,
                    mapping=(0x60200020 | n << 8, 0x60300010 | n << 8, 0x64000008 | n << 8),
                )
            )
        add_communication_profile(
            od,
            node_id,
            device_type=0x00000196,
            identity=identity or Identity(0x00000040, 0x45000000, 0x00010000, 1000 + node_id),
            device_name="Temposonics E",
            heartbeat_ms=0,
            tpdos=tpdos,
        )
        od.var(0x6005, "measuring step settings: highest sub-index", U8, RO, 2)
        od.var(0x6005, "position step [0.001 um]", U32, RW, position_step, sub=1, low=1)
        od.var(0x6005, "velocity step [0.01 mm/s]", U32, RW, velocity_step, sub=2, low=1)
        od.array(0x6020, "position value [steps]", I32, RO, [0, 0, 0, 0], mappable=True)
        od.array(0x6030, "velocity value [steps]", I16, RO, [0, 0, 0, 0], mappable=True)
        od.array(0x6400, "work area state", U8, RO, [0, 0, 0, 0], mappable=True)
        od.var(0x6200, "cyclic timer [ms]", U16, RW, 1)
        od.var(0x6501, "measuring step [0.001 um]", U32, RO, position_step)
        od.var(0x6503, "alarms", U16, RO, 0, mappable=True)
        od.var(0x6504, "supported alarms", U16, RO, self.ALARM_MAGNET)
        od.var(0x6505, "warnings", U16, RO, 0, mappable=True)
        od.var(0x6506, "supported warnings", U16, RO, 0)
        super().__init__(node_id, od, name=name, store_delay_s=store_delay_s)
        self._pos = od[(0x6020, 1)]
        self._vel = od[(0x6030, 1)]
        self._alarms = od[(0x6503, 0)]
        self.process_keys = frozenset({self._pos.key, self._vel.key, (0x6400, 1), self._alarms.key})
        self._scale()

    def _scale(self) -> None:
        self._m_per_step = self.od.int_value(0x6005, 1) * 1e-9
        self._mps_per_step = self.od.int_value(0x6005, 2) * 1e-5
        self.od[(0x6501, 0)].value = self.od.value(0x6005, 1)

    def refresh(self, sample: Mapping[str, float]) -> None:
        if self._missing:
            if self.missing_position == "zero":
                self._pos.value = 0
            self._vel.value = 0
            return
        x = self._x.read(sample)
        v = self._v.read(sample)
        self._pos.value = _clamp(round(x / self._m_per_step), INT32_MIN, INT32_MAX)
        self._vel.value = _clamp(round(v / self._mps_per_step), INT16_MIN, INT16_MAX)

    def after_write(self, entry: OdEntry, value: Value) -> None:
        if entry.index == 0x6005:
            self._scale()
        elif entry.index == 0x6200:  # [A] 0x6200 = 0x1800:05
            e = self.od[(0x1800, 5)]
            e.value = value
            self._after_local_change(e)
        elif entry.key == (0x1800, 5):
            self.od[(0x6200, 0)].value = value

    def on_reset(self, application: bool) -> None:
        self._scale()
        self._alarms.value = self.ALARM_MAGNET if self._missing else 0

    def on_boot(self) -> None:
        self._errors.emit(0x0000, 0, b"")  # the power-on EMCY [C], content [A]
        if self._missing:
            self.set_error(
                "magnet", self.MAGNET_EMCY, self.MAGNET_REGISTER, bytes((self.ALARM_MAGNET,))
            )

    def magnet_missing(self, on: bool) -> None:
        """Position magnet lost (True) or back (False)."""
        with self._lock:
            self._missing = on
            alarms = self._alarms.as_int
            self._alarms.value = (
                (alarms | self.ALARM_MAGNET) if on else (alarms & ~self.ALARM_MAGNET)
            )
            if on:
                self._vel.value = 0
                if self.missing_position == "zero":
                    self._pos.value = 0
                self.set_error(
                    "magnet",
                    self.MAGNET_EMCY,
                    self.MAGNET_REGISTER,
                    bytes((int(self._alarms.value) & 0xFF,)),
                )
            else:
                self.clear_error("magnet")
