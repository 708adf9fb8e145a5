"""Simulated CANopen products at their factory defaults, and the simulated rig's node set.

Each class is one product as its manual describes it (../shared/INSTRUMENTS.md §3-§5), built on the
CiA 301 engine in `drivers.canopen.sim.cia301`. Where the manual is silent a choice was made; every such
choice is marked [A] below and in the class docstrings (verify on the bench before relying on it).
Facts from the manuals are [C]; inferences [I].

Products and their factory defaults
-----------------------------------
Common [A] choices: heartbeat 0x1017 = 0 (off) for every product (Temposonics: [C]); no SYNC
window (0x1007 = 0); 0x1019 = 0; EMCY inhibit 0x1015 = 0; error history 0x1003 with 4 entries;
node-ID / bit rate are whatever the constructor gets (no LSS); serial number = 1000 + node-ID.
Vendor-IDs not in a manual are 0 ("not assigned"), product codes/revisions are placeholders.

* `DanfossDSTP92C` (CiA 404 pressure): device type 0x00000194 ([C] low word 0x0194, [A] high word
  0); TPDO1 0x180+id [C] with 0x1A00:01 = 0x91300120 (pressure INT32, 0x9130:01), :02 = 0x61500108
  (status UINT8, 0x6150:01), :03/:04 = 0 [C] -> DLC 5; [A] transmission type 255 with event timer
  100 ms; TPDO2-4 absent [A]. 0x6131:01 unit = bar (0x004E0000) [A], 0x6132:01 = 3 decimals [A], both
  writable [A]; value = INT32 / 10^digits in the 0x6131 unit [C]; 0x6130:01 REAL32 = the same value
  [C]. 0x6150 status [A]: 0 = valid, b0 sensor faulty (value invalid, INT32/REAL32 read 0),
  b1 overrange, b2 underrange (JUMO's documented layout, borrowed), against a measuring range of
  -1 .. 40 bar gauge [A]. `sensor_fault(True)` sets b0 and sends EMCY 0x5000 (register 0x01) [A].
* `WikaD209` (CiA 404 pressure): vendor 0x47 [C]; device type 0x00000194 [A high word];
  TPDO1 0x180+id, DLC 4, 0x1A00:01 = 0x20900020 (0x2090:00 INT32 "process value as integer") [C];
  remappable to 0x6130:01 REAL32 [C], mapping changes only in PRE-OPERATIONAL, else 0x08000022 [C];
  0x1A00:00 = 0 stops PDO data [C]; [A] type 255 + 100 ms event timer; 0x2090 scaling [A] = the
  CiA 404 rule of 0x9130 (PV x 10^(0x6132) in the 0x6131 unit), unit bar and 3 decimals [A].
  No 0x6150 status object ([I] not in the manual's object list); `sensor_fault` -> EMCY 0x5000 [A]
  and value 0. Beyond its measuring range it sends the value as measured, with no flag and no
  EMCY [A: the manual names no over-range behaviour]; the driver judges it by the rig file's range. `save`/`load` cover exactly 0x1017, 0x1800, 0x1A00, 0x6131, 0x6132, 0x61A1, 0x2330
  [C, the modelled subset of the manual's list]; 0x2330 auto-operational UINT8 (1 = on) [C object,
  A coding], default 0 [A]; 0x61A1 filter constant stored only [A].
* `JumoCANtransP` (CiA 404 pressure): TPDO1 0x180+id, DLC 5, **fixed** mapping 0x9130:01 INT32 +
  0x6150:01 status [C]: every 0x1A00 sub-index is read-only (abort 0x06010002) [C];
  status b0 sensor faulty -> value invalid, b1 overrange, b2 underrange [C]; 0x2002 EMCY repeat
  time [ms] default 1000, 0 = once [C]: while an error is active its EMCY is repeated; [A] type 255
  + 100 ms, vendor 0, unit bar, 3 decimals, range -1 .. 40 bar, `sensor_fault` -> EMCY 0x5000;
  beyond the range the status bit with the value as measured (the value is [A]).
  (The JUMO default node-ID 124 and 500 kbit/s [C] are the caller's choice here; TPDO5 of the twin
  probe models is not modelled.)
* `TemposonicsE` (CiA 406 position): TPDO1 COB-ID 0x40000180+id, type 254, inhibit 0, event timer
  1 ms, mapping 0x60200120 position INT32, 0x60300110 velocity INT16, 0x64000108 work-area state
  UINT8 -> DLC 7 [C]; TPDO2-4 0xC0000280/380/480+id (not valid) mapping magnets 2-4 [C/I]; 0x6200
  cyclic timer [ms] = 1, [A] kept equal to 0x1800:05 (a write to either sets both); heartbeat 0
  [C]; one EMCY after every boot-up [C], [A] content 0x0000 / register 0 / zeros; 0x6005:01 position
  step [0.001 µm] = 1000 (1 µm) [A], 0x6005:02 velocity step [0.01 mm/s] = 10 (0.1 mm/s) [A], both
  writable [A]; position = round(x_L / step), velocity = round(v_L / step) saturated at INT16 [A];
  0x6400 work-area state always 0 [A]; 0x6503 alarms (b0 missing magnet), 0x6504 = 0x0001 [C];
  vendor 0x40 (MTS, [C] for the T-Series, [I] for E); device type 0x00000196 [A high word];
  device name "Temposonics E" [A]; `save` answers after 25 ms [C: >= 20 ms].
  `magnet_missing(True)`: 0x6503 b0 set, EMCY 0x5000 (hardware, from the manual's code list) with
  error register 0x81 ("transducer" [C]) and manufacturer byte 0 = 0x6503 low byte [A]; position
  held at the last valid value (or 0 with ``missing_position="zero"``), velocity 0 [A];
  `magnet_missing(False)` clears 0x6503 and sends EMCY 0x0000.
* `EsdCbxAi420` (CiA 401 analog input, 4 channels, 20 bit): device type 0x00040191 ([C] low word,
  [A] high word: analog input bit 18); vendor 0x17 ([C] for the esd THERMO), product 0x23030002
  ([I] from the order number C.3030.02); TPDO1 not valid and empty [C "unused"]; TPDO2 0x280+id =
  0x6402:01, :02 INT32, TPDO3 0x380+id = 0x6402:03, :04 [C], both [A] type 255, event timer 0;
  TPDO4 not valid [A]. 0x6421:n = 7 [C], 0x6423 global interrupt enable = FALSE [A per profile],
  0x6424/0x6425 limits 0, 0x6426:n delta = 0 [C]; with 0x6423 TRUE a conversion triggers a channel
  when (b0) v > upper, (b1) v < lower, (b2) |v - last sent| >= delta, (b3) last - v >= delta,
  (b4) v - last >= delta ([A] ">=" so that delta 0 triggers every conversion, as the manual
  says); conversions every 10 ms [A]. Counts = round(V x 2^19 / 10 V), saturated at the 20-bit
  range [A]. Inputs: ch1 = coil current monitor = i x `current_monitor_v_per_a` (default 1 V/A
  [A]), ch2 = coil voltage monitor = U x `voltage_monitor_v_per_v` (default 0.1 V/V [A]), ch3/ch4
  unconnected = 0 V [A] (the A1230's monitor factors are in no manual found).

Plant channels (the node set's sampler): ``p_ch p_h p_l p_acc`` [Pa], ``x_L`` [m], ``v_L`` [m/s],
``i`` [A], ``U`` [V]. Every channel has a :class:`Sensing` (noise sigma, offset, rounding quantum
in the channel's SI unit) applied before the product's own encoding, drawn from a per-node rng
seeded with ``[seed, node_id]``.
"""

from __future__ import annotations

import time
import types
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import can
import numpy as np

from drivers.canopen.sim.cia301 import Node
from drivers.canopen.sim.nodeset import NodeSet
from drivers.canopen.sim.od import (
    ERR_MANUFACTURER,
    PDO_NOT_VALID,
    RTR_NOT_ALLOWED,
    Abort,
    Access,
    DataType,
    Identity,
    NmtState,
    ObjectDictionary,
    OdEntry,
    SdoAbort,
    TpdoDefault,
    Value,
    add_communication_profile,
)
from drivers.canopen.sim.tpdo import INF, Tpdo
from drivers.canopen.sim.wire import FrameSink, Hub, Wire

__all__ = [
    "Sensing",
    "PRESSURE_UNITS",
    "DanfossDSTP92C",
    "WikaD209",
    "JumoCANtransP",
    "TemposonicsE",
    "EsdCbxAi420",
    "RIG_NODE_IDS",
    "DEFAULT_SENSING",
    "build_rig_nodes",
]

U8, U16, U32 = DataType.UNSIGNED8, DataType.UNSIGNED16, DataType.UNSIGNED32
I16, I32, F32 = DataType.INTEGER16, DataType.INTEGER32, DataType.REAL32
RO, RW = Access.RO, Access.RW

INT32_MIN, INT32_MAX = -(1 << 31), (1 << 31) - 1
INT16_MIN, INT16_MAX = -(1 << 15), (1 << 15) - 1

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

EMCY_HARDWARE = 0x5000  # CiA 301 "device hardware"


@dataclass(frozen=True)
class Sensing:
    """A simulated channel's imperfections in the channel's SI unit: measured = gain * truth +
    offset + N(0, sigma), rounded to a multiple of `quantum` (if > 0)."""

    sigma: float = 0.0
    offset: float = 0.0
    quantum: float = 0.0
    gain: float = 1.0  # a % of reading error: 1 + its fraction


class _Channel:
    """One plant key read through a :class:`Sensing` with its own rng."""

    __slots__ = ("key", "sigma", "offset", "quantum", "gain", "_rng")

    def __init__(self, key: str, sensing: Sensing, rng: np.random.Generator) -> None:
        self.key = key
        self.sigma, self.offset, self.quantum = sensing.sigma, sensing.offset, sensing.quantum
        self.gain = sensing.gain
        self._rng = rng

    def read(self, sample: Mapping[str, float]) -> float:
        x = self.gain * sample[self.key] + self.offset
        if self.sigma:
            x += self.sigma * self._rng.standard_normal()
        if self.quantum:
            x = round(x / self.quantum) * self.quantum
        return x


def _clamp(v: int, lo: int, hi: int) -> int:
    return lo if v < lo else min(v, hi)


def _rng(seed: int, node_id: int) -> np.random.Generator:
    return np.random.default_rng([seed, node_id])


# ------------------------------------------------------------------------------- CiA 404 base
class _Cia404Pressure(Node):
    """A CiA 404 pressure transmitter on one plant key: PV in the 0x6131 unit with 0x6132
    decimals; subclasses choose the objects and their factory values."""

    HAS_STATUS = True
    INTEGER_KEY: tuple[int, int] = (0x9130, 1)

    def __init__(
        self,
        node_id: int,
        channel: str,
        od: ObjectDictionary,
        *,
        name: str,
        sensing: Sensing,
        seed: int,
        range_pa: tuple[float, float],
        auto_operational: bool = False,
    ) -> None:
        self.channels = (channel,)
        self.channel = channel
        self.range_pa = range_pa
        self._ch = _Channel(channel, sensing, _rng(seed, node_id))
        self._fault = False
        super().__init__(node_id, od, name=name or channel, auto_operational=auto_operational)
        self._pv = od[(0x6130, 1)]
        self._int = od[self.INTEGER_KEY]
        self._unit = od[(0x6131, 1)]
        self._digits = od[(0x6132, 1)]
        self._status = od.get(0x6150, 1) if self.HAS_STATUS else None
        keys = {self._pv.key, self._int.key}
        if self._status is not None:
            keys.add(self._status.key)
        self.process_keys = frozenset(keys)
        self._scale()

    @staticmethod
    def _add_ai_objects(
        od: ObjectDictionary, *, unit: int, digits: int, integer_9130: bool, status: bool
    ) -> None:
        od.array(0x6130, "AI input PV", F32, RO, [0.0], mappable=True)
        if integer_9130:
            od.array(0x9130, "AI input PV (integer)", I32, RO, [0], mappable=True)
        od.array(0x6131, "AI physical unit PV", U32, RW, [unit])
        od.array(0x6132, "AI decimal digits PV", U8, RW, [digits], low=0, high=6)
        if status:
            od.array(0x6150, "AI status", U8, RO, [0], mappable=True)

    def _scale(self) -> None:
        self._pa_per_unit = PRESSURE_UNITS[self._unit.as_int][1]
        self._ten_pow = 10.0**self._digits.as_int

    # hooks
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
        self._int.value = _clamp(round(pv * self._ten_pow), INT32_MIN, INT32_MAX)
        if self._status is not None:
            self._status.value = status

    def check_write(self, entry: OdEntry, value: Value) -> None:
        if entry.key == (0x6131, 1) and value not in PRESSURE_UNITS:
            raise SdoAbort(Abort.VALUE)

    def after_write(self, entry: OdEntry, value: Value) -> None:
        if entry.index in (0x6131, 0x6132):
            self._scale()

    def on_reset(self, application: bool) -> None:
        self._scale()

    def on_boot(self) -> None:
        if self._fault:
            self.set_error("sensor", EMCY_HARDWARE, 0)

    # faults
    def sensor_fault(self, on: bool) -> None:
        """Sensor element faulty: value invalid (status b0 where the product has 0x6150), EMCY
        0x5000 on, EMCY 0x0000 off."""
        with self._lock:
            self._fault = on
            if on:
                self.set_error("sensor", EMCY_HARDWARE, 0)
            else:
                self.clear_error("sensor")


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


class DanfossDSTP92C(_Cia404Pressure):
    """Danfoss DST P92C pressure transmitter, CiA 404 (factory defaults: module docstring)."""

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
        self._add_ai_objects(od, unit=unit, digits=digits, integer_9130=True, status=True)
        super().__init__(
            node_id, channel, od, name=name, sensing=sensing, seed=seed, range_pa=range_pa
        )


class WikaD209(_Cia404Pressure):
    """WIKA D-20-9 / D-21-9 pressure transmitter, CiA 404 (factory defaults: module docstring)."""

    HAS_STATUS = False
    INTEGER_KEY = (0x2090, 0)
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
        self._add_ai_objects(od, unit=unit, digits=digits, integer_9130=False, status=False)
        od.array(0x61A1, "AI filter constant", U8, RW, [0])
        super().__init__(
            node_id, channel, od, name=name, sensing=sensing, seed=seed, range_pa=range_pa
        )

    def starts_operational(self) -> bool:
        return self.od.value(0x2330) == 1

    def storable(self, entry: OdEntry) -> bool:
        return entry.index in self.STORED_INDICES and entry.access.writable

    def check_write(self, entry: OdEntry, value: Value) -> None:
        if 0x1A00 <= entry.index <= 0x1BFF and self.state is not NmtState.PRE_OPERATIONAL:
            raise SdoAbort(Abort.DEVICE_STATE)
        super().check_write(entry, value)


class JumoCANtransP(_Cia404Pressure):
    """JUMO CANtrans p pressure transmitter, CiA 404, fixed TPDO1 mapping (defaults: module
    docstring). 0x2002 [ms]: while an error is active, its EMCY is repeated at this period."""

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
        self._add_ai_objects(od, unit=unit, digits=digits, integer_9130=True, status=True)
        self._next_repeat = INF
        super().__init__(
            node_id, channel, od, name=name, sensing=sensing, seed=seed, range_pa=range_pa
        )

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
            if not self._conditions:
                self._next_repeat = INF

    def after_write(self, entry: OdEntry, value: Value) -> None:
        super().after_write(entry, value)
        if entry.index == 0x2002:
            period = self._repeat_s()
            self._next_repeat = (
                time.monotonic() + period if period > 0 and self._conditions else INF
            )
            self._plan()

    def on_reset(self, application: bool) -> None:
        super().on_reset(application)
        self._next_repeat = INF

    def product_deadline(self) -> float:
        return self._next_repeat

    def product_timer(self, now: float, ensure_refreshed: Callable[[], None]) -> Sequence[Tpdo]:
        if now >= self._next_repeat:
            period = self._repeat_s()
            if self._conditions and period > 0:
                for code, _ in self._conditions.values():
                    self._emit_emcy(code, self.error_register, b"")
                self._next_repeat = max(self._next_repeat + period, now)
            else:
                self._next_repeat = INF
        return ()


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
        self._emit_emcy(0x0000, 0, b"")  # the power-on EMCY [C], content [A]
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


# ---------------------------------------------------------------------------- esd AI420
class EsdCbxAi420(Node):
    """esd CAN-CBX-AI420, CiA 401 analog input module, 4 channels, 20 bit (defaults: module
    docstring). Channel 1 reads the amplifier's current monitor (plant key `i` [A]), channel 2 its
    voltage monitor (`U` [V]); 3 and 4 are open (0 V)."""

    FULL_SCALE_V = 10.0
    COUNTS_PER_FULL_SCALE = 1 << 19
    COUNT_MIN, COUNT_MAX = -(1 << 19), (1 << 19) - 1

    def __init__(
        self,
        node_id: int,
        *,
        name: str = "i_coil",
        current_key: str = "i",
        voltage_key: str = "U",
        sensing: Mapping[str, Sensing] | None = None,
        seed: int = 0,
        current_monitor_v_per_a: float = 1.0,
        voltage_monitor_v_per_v: float = 0.1,
        conversion_period_s: float = 0.01,
        identity: Identity | None = None,
    ) -> None:
        self.channels = (current_key, voltage_key)
        sensing = sensing or {}
        rng = _rng(seed, node_id)
        self._i = _Channel(current_key, sensing.get(current_key, Sensing()), rng)
        self._u = _Channel(voltage_key, sensing.get(voltage_key, Sensing()), rng)
        self.current_monitor_v_per_a = current_monitor_v_per_a
        self.voltage_monitor_v_per_v = voltage_monitor_v_per_v
        self.conversion_period_s = conversion_period_s
        self._counts_per_v = self.COUNTS_PER_FULL_SCALE / self.FULL_SCALE_V
        od = ObjectDictionary()
        tpdos = [
            TpdoDefault(cob_id=PDO_NOT_VALID | (0x180 + node_id), transmission_type=255),
            TpdoDefault(
                cob_id=0x280 + node_id, transmission_type=255, mapping=(0x64020120, 0x64020220)
            ),
            TpdoDefault(
                cob_id=0x380 + node_id, transmission_type=255, mapping=(0x64020320, 0x64020420)
            ),
            TpdoDefault(cob_id=PDO_NOT_VALID | (0x480 + node_id), transmission_type=255),
        ]
        add_communication_profile(
            od,
            node_id,
            device_type=0x00040191,
            identity=identity or Identity(0x00000017, 0x23030002, 0x00010000, 1000 + node_id),
            device_name="CAN-CBX-AI420",
            tpdos=tpdos,
        )
        self._inputs = od.array(
            0x6402, "read analog input 32 bit [counts]", I32, RO, [0] * 4, mappable=True
        )
        od.array(0x6421, "analog input interrupt trigger selection", U8, RW, [7] * 4)
        od.var(0x6423, "analog input global interrupt enable", DataType.BOOLEAN, RW, False)
        od.array(0x6424, "analog input interrupt upper limit [counts]", I32, RW, [0] * 4)
        od.array(0x6425, "analog input interrupt lower limit [counts]", I32, RW, [0] * 4)
        od.array(0x6426, "analog input interrupt delta [counts]", U32, RW, [0] * 4)
        super().__init__(node_id, od, name=name)
        self.process_keys = frozenset(e.key for e in self._inputs)
        self._last_sent = [0, 0, 0, 0]
        self._next_conversion = INF

    def _counts(self, volts: float) -> int:
        return _clamp(round(volts * self._counts_per_v), self.COUNT_MIN, self.COUNT_MAX)

    def refresh(self, sample: Mapping[str, float]) -> None:
        v1 = self._i.read(sample) * self.current_monitor_v_per_a
        v2 = self._u.read(sample) * self.voltage_monitor_v_per_v
        self._inputs[0].value = self._counts(v1)
        self._inputs[1].value = self._counts(v2)
        self._inputs[2].value = 0
        self._inputs[3].value = 0

    def _interrupts_on(self) -> bool:
        return bool(self.od.value(0x6423)) and self.state is NmtState.OPERATIONAL

    def _arm(self) -> None:
        self._next_conversion = time.monotonic() if self._interrupts_on() else INF

    def after_write(self, entry: OdEntry, value: Value) -> None:
        if entry.index == 0x6423:
            self._arm()
            self._plan()

    def _set_state(self, new: NmtState) -> None:
        super()._set_state(new)
        self._arm()
        self._plan()

    def on_reset(self, application: bool) -> None:
        self._next_conversion = INF
        self._last_sent = [0, 0, 0, 0]

    def product_deadline(self) -> float:
        return self._next_conversion

    def _triggered(self, ch: int, v: int) -> bool:
        od = self.od
        sel = od.int_value(0x6421, ch + 1)
        last = self._last_sent[ch]
        delta = od.int_value(0x6426, ch + 1)
        return bool(
            (sel & 0x01 and v > od.int_value(0x6424, ch + 1))
            or (sel & 0x02 and v < od.int_value(0x6425, ch + 1))
            or (sel & 0x04 and abs(v - last) >= delta)
            or (sel & 0x08 and last - v >= delta)
            or (sel & 0x10 and v - last >= delta)
        )

    def product_timer(self, now: float, ensure_refreshed: Callable[[], None]) -> Sequence[Tpdo]:
        if now < self._next_conversion:
            return ()
        if not self._interrupts_on():
            self._next_conversion = INF
            return ()
        nxt = self._next_conversion + self.conversion_period_s
        self._next_conversion = nxt if nxt > now else now + self.conversion_period_s
        event_pdos = [p for p in self._event_pdos if p.objects]
        if not event_pdos:
            return ()
        ensure_refreshed()
        due: list[Tpdo] = []
        for p in event_pdos:
            chans = [self._inputs.index(e) for e in p.objects if e in self._inputs]
            if any(self._triggered(ch, self._inputs[ch].as_int) for ch in chans):
                for ch in chans:
                    self._last_sent[ch] = self._inputs[ch].as_int
                due.append(p)
        return due


# ---------------------------------------------------------------------------- the rig's set
#: the simulated rig's node-IDs by name
#: the simulated rig's transmitters: -1..100 bar (both products come in 100 bar ranges), so a
#: pressure above any of the rig's trip limits (the built-in rig's is 6 MPa) is still measured [A]
RIG_PRESSURE_RANGE_PA = (-1e5, 100e5)
RIG_NODE_IDS: Mapping[str, int] = types.MappingProxyType(
    {"p_ch": 0x11, "p_h": 0x12, "p_l": 0x13, "p_acc": 0x14, "x_L": 0x20, "i_coil": 0x30}
)

#: channel imperfections of the simulated rig (SI units of each plant key) [A]
DEFAULT_SENSING: Mapping[str, Sensing] = types.MappingProxyType(
    {
        "p_ch": Sensing(sigma=200.0),
        "p_h": Sensing(sigma=200.0),
        "p_l": Sensing(sigma=200.0),
        "p_acc": Sensing(sigma=200.0),
        "x_L": Sensing(sigma=0.3e-6),
        "v_L": Sensing(sigma=1e-4),
        "i": Sensing(sigma=2e-3),
        "U": Sensing(sigma=5e-3),
    }
)


def build_rig_nodes(
    wire: Wire | Hub | Callable[[FrameSink], Wire],
    sampler: Callable[[float], Mapping[str, float]],
    rig_time: Callable[[can.Message], float],
    *,
    nodes: Mapping[str, int] = RIG_NODE_IDS,
    seed: int = 0,
    sensing: Mapping[str, Sensing] | None = None,
    current_monitor_v_per_a: float = 1.0,
    voltage_monitor_v_per_v: float = 0.1,
) -> NodeSet:
    """The built-in simulated rig's CAN nodes, all at factory defaults: two Danfoss DST P92C
    (p_ch, p_h), two WIKA D-20-9 (p_l, p_acc), one Temposonics E (x_L, v_L) and one esd
    CAN-CBX-AI420 (i_coil: coil current and voltage monitors). `wire`: as for `NodeSet` (a hub
    gets a port named "can-nodes"). `nodes`: node-ID per name (a name left out is not built).
    `sensing`: by plant key (p_ch p_h p_l p_acc x_L v_L i U); "i_coil" is taken for "i" when
    "i" is not given. Call `start()` on the result to power them on."""
    s = {**DEFAULT_SENSING, **(sensing or {})}
    if sensing and "i_coil" in sensing and "i" not in sensing:
        s["i"] = sensing["i_coil"]
    built: list[Node] = []
    for name in ("p_ch", "p_h"):
        if name in nodes:
            built.append(
                DanfossDSTP92C(
                    nodes[name],
                    name,
                    sensing=s.get(name, Sensing()),
                    seed=seed,
                    range_pa=RIG_PRESSURE_RANGE_PA,
                )
            )
    for name in ("p_l", "p_acc"):
        if name in nodes:
            built.append(
                WikaD209(
                    nodes[name],
                    name,
                    sensing=s.get(name, Sensing()),
                    seed=seed,
                    range_pa=RIG_PRESSURE_RANGE_PA,
                )
            )
    if "x_L" in nodes:
        built.append(TemposonicsE(nodes["x_L"], sensing=s, seed=seed))
    if "i_coil" in nodes:
        built.append(
            EsdCbxAi420(
                nodes["i_coil"],
                sensing=s,
                seed=seed,
                current_monitor_v_per_a=current_monitor_v_per_a,
                voltage_monitor_v_per_v=voltage_monitor_v_per_v,
            )
        )
    unknown = set(nodes) - set(RIG_NODE_IDS)
    if unknown:
        raise ValueError(f"unknown rig node names {sorted(unknown)}")
    return NodeSet(wire, built, sampler, rig_time)
