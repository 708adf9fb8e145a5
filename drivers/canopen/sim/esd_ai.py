"""The simulated esd CBX-AI420 analog-input module, CiA 401 (the amplifier's current monitor)."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence

from drivers.canopen.sim.cia301 import Node
from drivers.canopen.sim.od import (
    PDO_NOT_VALID,
    DataType,
    Identity,
    NmtState,
    ObjectDictionary,
    OdEntry,
    TpdoDefault,
    Value,
    add_communication_profile,
)
from drivers.canopen.sim.products import I32, RO, RW, U8, U32, Sensing, _Channel, _clamp, _rng
from drivers.canopen.sim.tpdo import INF, Tpdo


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
        event_pdos = [p for p in self._pdos.event_pdos if p.objects]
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
