"""The simulated CiA 404 pressure transducers: Danfoss DST P92C, WIKA D-20-9, JUMO CANtrans p
(INSTRUMENTS.md §4)."""

from __future__ import annotations

import time
import types
from collections.abc import Callable, Mapping, Sequence
from typing import Protocol

from drivers.canopen.sim.cia301 import Node
from drivers.canopen.sim.od import (
    Abort,
    Access,
    Identity,
    NmtState,
    ObjectDictionary,
    OdEntry,
    SdoAbort,
    TpdoDefault,
    Value,
    add_communication_profile,
)
from drivers.canopen.sim.products import (
    EMCY_HARDWARE,
    F32,
    I32,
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
from drivers.canopen.sim.tpdo import INF, Tpdo

#: CiA 303-2 unit codes of 0x6131 (prefix << 24 | unit << 16) -> (symbol, pascal per unit);
#: the prefix byte is a signed power of ten (0x03 = 10^3, 0xFD = 10^-3) [A: bit-level coding]
PRESSURE_UNITS: Mapping[str | int, tuple[str, float]] = types.MappingProxyType(
    {
        0x004E0000: ("bar", 1e5),
        0x00220000: ("Pa", 1.0),
        0x03220000: ("kPa", 1e3),
        0x06220000: ("MPa", 1e6),
        0xFD4E0000: ("mbar", 1e2),
    }
)


UNIT_BAR = 0x004E0000


#: status bits of 0x6150 (JUMO [C]; Danfoss [A])
STATUS_SENSOR_FAULT = 0x01


STATUS_OVERRANGE = 0x02


STATUS_UNDERRANGE = 0x04


# ----------------------------------------------------------------------- the CiA 404 input
class ErrorReporter(Protocol):
    """Where the CiA 404 input reports its sensor fault: its node's error conditions (EMCY)."""

    def set_error(self, name: str, code: int, register_bits: int, data: bytes = b"") -> None: ...

    def clear_error(self, name: str) -> None: ...


class Cia404Input:
    """The CiA 404 analog input a pressure transmitter owns, on one plant key: PV (0x6130:01
    REAL32 and the integer object `integer_key`) in the 0x6131 unit with 0x6132 decimals, the
    status 0x6150:01 where the product has it, its range flags against `range_pa` and the sensor
    fault, reported to `errors`. A part of its node (`Node.add_part`): the node's hooks call it,
    under the node's lock."""

    def __init__(
        self,
        od: ObjectDictionary,
        channel: _Channel,
        errors: ErrorReporter,
        *,
        range_pa: tuple[float, float],
        integer_key: tuple[int, int],
        has_status: bool,
    ) -> None:
        self.range_pa = range_pa
        self._ch = channel
        self._errors = errors
        self._fault = False
        self._pv = od[(0x6130, 1)]
        self._int = od[integer_key]
        self._unit = od[(0x6131, 1)]
        self._digits = od[(0x6132, 1)]
        self._status = od.get(0x6150, 1) if has_status else None
        keys = {self._pv.key, self._int.key}
        if self._status is not None:
            keys.add(self._status.key)
        self.process_keys = frozenset(keys)
        self.rescale()

    @staticmethod
    def add_objects(
        od: ObjectDictionary, *, unit: int, digits: int, integer_9130: bool, status: bool
    ) -> None:
        """The CiA 404 input objects, at their factory values."""
        od.array(0x6130, "AI input PV", F32, RO, [0.0], mappable=True)
        if integer_9130:
            od.array(0x9130, "AI input PV (integer)", I32, RO, [0], mappable=True)
        od.array(0x6131, "AI physical unit PV", U32, RW, [unit])
        od.array(0x6132, "AI decimal digits PV", U8, RW, [digits], low=0, high=6)
        if status:
            od.array(0x6150, "AI status", U8, RO, [0], mappable=True)

    def rescale(self) -> None:
        """The unit 0x6131 and decimals 0x6132 as they are now (after a write or a reset)."""
        self._pa_per_unit = PRESSURE_UNITS[self._unit.as_int][1]
        self._ten_pow = 10.0**self._digits.as_int

    def refresh(self, sample: Mapping[str, float]) -> None:
        p = self._ch.read(sample)  # Pa
        lo, hi = self.range_pa
        status = 0
        if self._fault:
            status = STATUS_SENSOR_FAULT
            pv = 0.0
        else:
            pv = p / self._pa_per_unit
            if p > hi:
                status |= STATUS_OVERRANGE
            elif p < lo:
                status |= STATUS_UNDERRANGE
        self._pv.value = pv
        n = round(pv * self._ten_pow)
        self._int.value = n if INT32_MIN <= n <= INT32_MAX else _clamp(n, INT32_MIN, INT32_MAX)
        if self._status is not None:
            self._status.value = status

    def check_write(self, entry: OdEntry, value: Value) -> None:
        if entry.key == (0x6131, 1) and value not in PRESSURE_UNITS:
            raise SdoAbort(Abort.VALUE)

    def after_write(self, entry: OdEntry, value: Value) -> None:
        if entry.index in (0x6131, 0x6132):
            self.rescale()

    def on_reset(self, application: bool) -> None:
        self.rescale()

    def on_boot(self) -> None:
        """A fault that persists through a reset is reported again."""
        if self._fault:
            self._errors.set_error("sensor", EMCY_HARDWARE, 0)

    def sensor_fault(self, on: bool) -> None:
        self._fault = on
        if on:
            self._errors.set_error("sensor", EMCY_HARDWARE, 0)
        else:
            self._errors.clear_error("sensor")


def _pressure_tpdo1(
    node_id: int, mapping: tuple[int, ...], *, capacity: int = 8, access: Access = RW
) -> TpdoDefault:
    # [A] event driven, 100 ms event timer
    return TpdoDefault(
        cob_id=0x180 + node_id,
        transmission_type=255,
        event_timer_ms=100,
        mapping=mapping,
        map_capacity=capacity,
        mapping_access=access,
    )


class DanfossDSTP92C(Node):
    """Danfoss DST P92C pressure transmitter, CiA 404 (factory defaults: module docstring), its
    measurement a :class:`Cia404Input`."""

    def __init__(
        self,
        node_id: int,
        channel: str = "p_ch",
        *,
        name: str = "",
        sensing: Sensing = Sensing(),
        seed: int = 0,
        range_pa: tuple[float, float] = (-1e5, 40e5),
        unit: int = UNIT_BAR,
        digits: int = 3,
        identity: Identity | None = None,
    ) -> None:
        od = ObjectDictionary()
        add_communication_profile(
            od,
            node_id,
            device_type=0x00000194,
            identity=identity or Identity(0x00000000, 0x00000092, 0x00010000, 1000 + node_id),
            device_name="DST P92C",
            tpdos=[_pressure_tpdo1(node_id, (0x91300120, 0x61500108), capacity=4)],
        )
        Cia404Input.add_objects(od, unit=unit, digits=digits, integer_9130=True, status=True)
        super().__init__(node_id, od, name=name or channel)
        self.channels = (channel,)
        self.channel = channel
        self._ai = Cia404Input(
            od,
            _Channel(channel, sensing, _rng(seed, node_id)),
            self,
            range_pa=range_pa,
            integer_key=(0x9130, 1),
            has_status=True,
        )
        self.add_part(self._ai)  # (its hooks: the CiA 404 input's)

    def sensor_fault(self, on: bool) -> None:
        """Sensor element faulty: value invalid (status b0), EMCY 0x5000 on, 0x0000 off."""
        with self._lock:
            self._ai.sensor_fault(on)


class WikaD209(Node):
    """WIKA D-20-9 / D-21-9 pressure transmitter, CiA 404 (factory defaults: module docstring),
    its measurement a :class:`Cia404Input` (no status object)."""

    #: the objects `save`/`load` cover (the modelled part of the manual's list)
    STORED_INDICES = frozenset({0x1017, 0x1800, 0x1A00, 0x6131, 0x6132, 0x61A1, 0x2330})

    def __init__(
        self,
        node_id: int,
        channel: str = "p_l",
        *,
        name: str = "",
        sensing: Sensing = Sensing(),
        seed: int = 0,
        range_pa: tuple[float, float] = (-1e5, 40e5),
        unit: int = UNIT_BAR,
        digits: int = 3,
        identity: Identity | None = None,
    ) -> None:
        od = ObjectDictionary()
        add_communication_profile(
            od,
            node_id,
            device_type=0x00000194,
            identity=identity or Identity(0x00000047, 0x00000209, 0x00010000, 1000 + node_id),
            device_name="D-20-9",
            tpdos=[_pressure_tpdo1(node_id, (0x20900020,))],
        )
        od.var(0x2090, "process value as integer", I32, RO, 0, mappable=True)
        od.var(0x2330, "auto-operational (1 = on)", U8, RW, 0, low=0, high=1)
        Cia404Input.add_objects(od, unit=unit, digits=digits, integer_9130=False, status=False)
        od.array(0x61A1, "AI filter constant", U8, RW, [0])
        super().__init__(node_id, od, name=name or channel)
        self.channels = (channel,)
        self.channel = channel
        self._ai = Cia404Input(
            od,
            _Channel(channel, sensing, _rng(seed, node_id)),
            self,
            range_pa=range_pa,
            integer_key=(0x2090, 0),
            has_status=False,
        )
        self.add_part(self._ai)  # (its hooks: the CiA 404 input's, then the product's own)

    def check_write(self, entry: OdEntry, value: Value) -> None:
        if 0x1A00 <= entry.index <= 0x1BFF and self.state is not NmtState.PRE_OPERATIONAL:
            raise SdoAbort(Abort.DEVICE_STATE)
        super().check_write(entry, value)

    def sensor_fault(self, on: bool) -> None:
        """Sensor element faulty: value invalid (read 0), EMCY 0x5000 on, 0x0000 off."""
        with self._lock:
            self._ai.sensor_fault(on)

    def starts_operational(self) -> bool:
        return self.od.value(0x2330) == 1

    def storable(self, entry: OdEntry) -> bool:
        return entry.index in self.STORED_INDICES and entry.access.writable


class JumoCANtransP(Node):
    """JUMO CANtrans p pressure transmitter, CiA 404, fixed TPDO1 mapping (defaults: module
    docstring), its measurement a :class:`Cia404Input`. 0x2002 [ms]: while an error is active,
    its EMCY is repeated at this period."""

    def __init__(
        self,
        node_id: int = 124,
        channel: str = "p_ch",
        *,
        name: str = "",
        sensing: Sensing = Sensing(),
        seed: int = 0,
        range_pa: tuple[float, float] = (-1e5, 40e5),
        unit: int = UNIT_BAR,
        digits: int = 3,
        identity: Identity | None = None,
    ) -> None:
        od = ObjectDictionary()
        add_communication_profile(
            od,
            node_id,
            device_type=0x00000194,
            identity=identity or Identity(0x00000000, 0x00902910, 0x00010000, 1000 + node_id),
            device_name="CANtrans p",
            tpdos=[_pressure_tpdo1(node_id, (0x91300120, 0x61500108), capacity=2, access=RO)],
        )
        od.var(0x2002, "EMCY repeat time [ms]", U16, RW, 1000)
        Cia404Input.add_objects(od, unit=unit, digits=digits, integer_9130=True, status=True)
        self._next_repeat = INF
        super().__init__(node_id, od, name=name or channel)
        self.channels = (channel,)
        self.channel = channel
        self._ai = Cia404Input(
            od,
            _Channel(channel, sensing, _rng(seed, node_id)),
            self,
            range_pa=range_pa,
            integer_key=(0x9130, 1),
            has_status=True,
        )
        self.add_part(self._ai)  # (its hooks: the CiA 404 input's, then the EMCY repeat's)

    def after_write(self, entry: OdEntry, value: Value) -> None:
        super().after_write(entry, value)
        if entry.index == 0x2002:
            period = self._repeat_s()
            self._next_repeat = (
                time.monotonic() + period if period > 0 and self._errors.active else INF
            )
            self._plan()

    def on_reset(self, application: bool) -> None:
        super().on_reset(application)
        self._next_repeat = INF

    def sensor_fault(self, on: bool) -> None:
        """Sensor element faulty: value invalid (status b0), EMCY 0x5000 on, 0x0000 off."""
        with self._lock:
            self._ai.sensor_fault(on)

    # the EMCY repeat
    def _repeat_s(self) -> float:
        return self.od.int_value(0x2002) * 1e-3

    def set_error(self, name: str, code: int, register_bits: int, data: bytes = b"") -> None:
        with self._lock:
            super().set_error(name, code, register_bits, data)
            period = self._repeat_s()
            self._next_repeat = time.monotonic() + period if period > 0 else INF
            self._plan()

    def clear_error(self, name: str) -> None:
        with self._lock:
            super().clear_error(name)
            if not self._errors.active:
                self._next_repeat = INF

    def product_deadline(self) -> float:
        return self._next_repeat

    def product_timer(self, now: float, ensure_refreshed: Callable[[], None]) -> Sequence[Tpdo]:
        if now >= self._next_repeat:
            period = self._repeat_s()
            if self._errors.active and period > 0:
                for code in self._errors.active_codes():
                    self._errors.emit(code, self.error_register, b"")
                self._next_repeat = max(self._next_repeat + period, now)
            else:
                self._next_repeat = INF
        return ()
