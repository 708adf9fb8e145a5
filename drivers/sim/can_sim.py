"""Simulated CAN sensors: canopen LocalNodes on python-can's virtual bus, reading the plant.

A simulation `canopen.Network` on the same virtual channel as the master's holds one LocalNode per
sensor (object dictionaries built in code from the profiles in drivers/canopen_sensors.py, with the
factory defaults set here). Each node:

* sends a boot-up message and then heartbeats at its producer time (0x1017, SDO-writable);
* follows NMT; answers SDO; checks SDO writes to its TPDO1 parameters as CiA 301 demands (mapping
  only changed while the PDO is invalid, mapped objects must exist, be mappable, fit 64 bits) and
  re-reads its TPDO1 configuration before the next SYNC (a LocalNode's `tpdo` object does not
  follow SDO writes by itself);
* answers SYNC (a LocalNode does not by itself): if OPERATIONAL and TPDO1 is valid with
  transmission type 1, it packs the mapped objects into TPDO1 and transmits it.

Which rig time does SYNC k stand for? The SYNC frame carries only the CiA 301 counter byte. The
SYNC master and this simulation share one :class:`drivers.canbus.SyncLog` in-process: the master
records ``(k, t_k, wall_k)`` before sending SYNC k, and a node maps the counter byte it received
back to k (the latest k with that counter) and reads ``t_k``. The plant is asked for its true state
at ``t_k`` (``plant.sample`` blocks until the plant has computed that far; one call per SYNC is
shared by the five nodes). The reply is sent holding the SyncLog lock, and only if SYNC k is still
the latest: a node that is too slow drops its reply (its synchronous window has closed) rather
than let the master stamp it with the next SYNC's time.

Measurement model per channel (`Sensing`, SI units, seeded per node): value = truth + offset +
N(0, sigma), rounded to `quantum` (if > 0), then encoded in the wire format (float32 in the unit of
0x6131 for pressures; integer counts of the measuring steps of 0x6005 for position and speed, the
speed saturating at the int16 range).

Fault injection: ``silence()`` (no heartbeat, no PDOs, no SDO answers), ``stick()`` (the same
payload on every SYNC), ``bad_frames(dlc)`` (TPDO1 with the wrong length), ``resume()``.
"""
from __future__ import annotations

import struct
import threading
from dataclasses import dataclass

import canopen
import numpy as np
from canopen.sdo import SdoAbortedError

from drivers.canbus import SYNC_COB_ID, SyncLog, open_network
from drivers.canopen_sensors import (DEFAULT_POSITION_NODE, DEFAULT_PRESSURE_NODES, PRESSURE_UNITS,
                                     PositionSensor, PressureTransducer, build_od)

PDO_NOT_VALID = 1 << 31


@dataclass(frozen=True)
class Sensing:
    """A simulated channel's imperfections, SI units."""
    sigma: float = 0.0
    offset: float = 0.0
    quantum: float = 0.0


DEFAULT_SENSING: dict[str, Sensing] = {
    "p_ch": Sensing(sigma=200.0, quantum=100.0), "p_h": Sensing(sigma=200.0, quantum=100.0),
    "p_l": Sensing(sigma=200.0, quantum=100.0), "p_acc": Sensing(sigma=200.0, quantum=100.0),
    "x_L": Sensing(sigma=0.3e-6), "v_L": Sensing(sigma=1e-4),
}


class _Truth:
    """One plant sample per SYNC time, shared by the nodes (and by the SYNC master's
    ``before_sync`` in fast mode, so the plant is asked once per SYNC)."""

    def __init__(self, plant) -> None:
        self.plant = plant
        self._key: tuple | None = None
        self._vals: dict[str, float] = {}
        self._lock = threading.Lock()

    def at(self, t: float) -> dict[str, float]:
        with self._lock:
            # keyed by the plant's revision too: a value computed for SYNC k before an input
            # changed at or before t_k (in --fast the SYNC thread computes t_k before the clock
            # gets there, e.g. the piston re-centred meanwhile) is computed again
            key = (t, getattr(self.plant, "revision", 0))
            if key != self._key:
                self._vals = self.plant.sample(t)
                self._key = key
            return self._vals


class SimSensorNode:
    """A LocalNode that answers SYNC with TPDO1 from the plant. Subclasses define `measure`."""
    DRIVER = PressureTransducer
    FACTORY_MAPPING: tuple[int, ...] = ()

    def __init__(self, network: canopen.Network, node_id: int, truth: _Truth, clock,
                 channels: tuple[str, ...], sensing: dict[str, Sensing], seed: int,
                 heartbeat_ms: int = 100, device_name: str = "") -> None:
        self.node_id = node_id
        self.channels = channels
        self.sensing = {c: sensing.get(c, Sensing()) for c in channels}
        self.rng = np.random.default_rng([seed, node_id])
        self.truth, self.clock = truth, clock
        objects = self.DRIVER.objects(node_id)
        od = build_od(objects)
        od[0x1008].default = device_name or f"sim {self.DRIVER.KIND}"
        od[0x1017].default = heartbeat_ms
        od[0x1018][1].default, od[0x1018][2].default = 0x00000ABC, 0x404 if self.DRIVER is PressureTransducer else 0x406
        od[0x1018][4].default = 1000 + node_id
        od[0x1A00][0].default = len(self.FACTORY_MAPPING)
        for i, entry in enumerate(self.FACTORY_MAPPING, 1):
            od[0x1A00][i].default = entry
        self.set_defaults(od)
        self.node = canopen.LocalNode(node_id, od)
        network.add_node(self.node)
        self.network = network
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)
        self._process_keys = {(m.index, m.subindex) for m in self.DRIVER.TPDO1}
        self._dirty = True
        self._packers: list[tuple[tuple[int, int], struct.Struct]] = []
        self._cob_id = 0x180 + node_id
        self._enabled = False
        self._trans_type = None
        self.silent = False
        self.stuck_payload: bytes | None = None
        self._stick_next = False
        self.bad_dlc: int | None = None
        self.sent = 0
        self.dropped_late = 0
        self.errors = 0
        self.last_error: Exception | None = None

    # -- profile-specific
    def set_defaults(self, od) -> None:
        pass

    def measure(self, truth: dict[str, float]) -> dict[tuple[int, int], float | int]:
        raise NotImplementedError

    def _noisy(self, ch: str, x: float) -> float:
        s = self.sensing[ch]
        x = x + s.offset
        if s.sigma:
            x += s.sigma * self.rng.standard_normal()
        if s.quantum:
            x = round(x / s.quantum) * s.quantum
        return x

    # -- lifecycle and faults
    def boot(self) -> None:
        """Power-on: boot-up message, then PRE-OPERATIONAL (starts the heartbeat)."""
        self.network.send_message(0x700 + self.node_id, [0])
        self.node.nmt.state = "PRE-OPERATIONAL"

    def silence(self) -> None:
        self.silent = True
        self.node.nmt.stop_heartbeat()
        self.network.unsubscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)

    def stick(self) -> None:
        self._stick_next = True

    def bad_frames(self, dlc: int | None) -> None:
        self.bad_dlc = dlc

    def resume(self) -> None:
        if self.silent:
            self.silent = False
            self.network.subscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
            self.node.nmt.start_heartbeat(self._raw(0x1017, 0))
        self.stuck_payload = None
        self._stick_next = False
        self.bad_dlc = None

    def stop(self) -> None:
        self.node.nmt.stop_heartbeat()

    # -- object dictionary access
    def _raw(self, index: int, sub: int):
        obj = self.node.object_dictionary[index]
        var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]
        return var.decode_raw(self.node.get_data(index, sub))

    def _on_read(self, index, subindex, od, **kw):
        if (index, subindex) in self._process_keys:
            return self.measure(self.truth.plant.sample(self.clock.now()))[(index, subindex)]
        return None

    def _on_write(self, index, subindex, od, data, **kw):
        if index not in (0x1800, 0x1A00):
            return
        cob = self._raw(0x1800, 1)
        if index == 0x1A00:
            if not cob & PDO_NOT_VALID:
                raise SdoAbortedError(0x06010000)        # mapping while the PDO is valid
            if subindex >= 1 and self._raw(0x1A00, 0) != 0:
                raise SdoAbortedError(0x06010000)        # entries only while sub 0 == 0
            if subindex == 0:
                n = data[0]
                if n > 8:
                    raise SdoAbortedError(0x06090031)
                bits = 0
                for i in range(1, n + 1):
                    e = self._raw(0x1A00, i)
                    idx, sub, length = e >> 16, (e >> 8) & 0xFF, e & 0xFF
                    try:
                        obj = self.node.object_dictionary[idx]
                        var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]
                    except KeyError:
                        raise SdoAbortedError(0x06020000) from None
                    if not var.pdo_mappable or len(var) != length:
                        raise SdoAbortedError(0x06040041)
                    bits += length
                if bits > 64:
                    raise SdoAbortedError(0x06040042)
        self._dirty = True

    def _reload(self) -> None:
        pdo = self.node.tpdo[1]
        pdo.read()                                       # from this node's own (SDO-written) data
        if pdo.on_message in self.network.subscribers.get(pdo.cob_id, []):
            self.network.unsubscribe(pdo.cob_id, pdo.on_message)   # read() subscribed it; not needed
        self._cob_id, self._enabled, self._trans_type = pdo.cob_id, pdo.enabled, pdo.trans_type
        self._packers = [((v.index, v.subindex), v.od.STRUCT_TYPES[v.od.data_type]) for v in pdo.map]
        self._dirty = False

    # -- SYNC (simulation network's notifier thread, through CanSimulation._on_sync)
    def answers_sync(self) -> bool:
        """OPERATIONAL, not silenced, TPDO1 valid and synchronous (transmission type 1)."""
        if self.silent or self.node.nmt.state != "OPERATIONAL":
            return False
        if self._dirty:
            self._reload()
        return bool(self._enabled and self._trans_type == 1 and self._packers)

    def tpdo(self, truth: dict[str, float]) -> tuple[int, bytes] | None:
        """(COB-ID, payload) of this node's TPDO1 for the plant's state `truth`, or None (the
        plant failed or a value is out of range: no frame, the master flags it missing)."""
        try:
            values = self.measure(truth)
            payload = b"".join(p.pack(values[key]) for key, p in self._packers)
        except Exception as e:                           # noqa: BLE001
            self.errors += 1
            self.last_error = e
            return None
        if self._stick_next:
            self.stuck_payload, self._stick_next = payload, False
        if self.stuck_payload is not None:
            payload = self.stuck_payload
        if self.bad_dlc is not None:
            payload = (payload + bytes(8))[:self.bad_dlc]
        return self._cob_id, payload


class SimPressureTransducer(SimSensorNode):
    DRIVER = PressureTransducer
    FACTORY_MAPPING = (0x61300120,)

    def __init__(self, *a, unit_code: int = 0x004E0000, **kw) -> None:
        self.unit_code = unit_code
        self.factor = PRESSURE_UNITS[unit_code][1]
        super().__init__(*a, **kw)

    def set_defaults(self, od) -> None:
        od[0x6131][1].default = self.unit_code
        od[0x6131][1].access_type = "ro"

    def measure(self, truth):
        ch = self.channels[0]
        return {(0x6130, 1): self._noisy(ch, truth[ch]) / self.factor}


class SimPositionSensor(SimSensorNode):
    DRIVER = PositionSensor
    FACTORY_MAPPING = (0x60200120, 0x60300110)

    def __init__(self, *a, position_step_nm: int = 100, velocity_step: int = 10, **kw) -> None:
        self.step_m = position_step_nm * 1e-9
        self.vstep = velocity_step * 1e-5
        self._steps = (position_step_nm, velocity_step)
        super().__init__(*a, **kw)

    def set_defaults(self, od) -> None:
        od[0x6005][1].default, od[0x6005][2].default = self._steps

    def measure(self, truth):
        x_ch, v_ch = self.channels
        x = self._noisy(x_ch, truth["x_L"])
        v = self._noisy(v_ch, truth["v_L"])
        speed = int(round(v / self.vstep))
        return {(0x6020, 1): int(round(x / self.step_m)), (0x6030, 1): max(-32768, min(32767, speed))}


class CanSimulation:
    """The rig's five simulated CAN sensors on their own network on the virtual channel."""

    def __init__(self, plant, log: SyncLog, clock, *, channel: str = "meha",
                 bitrate: int = 1_000_000, pressure_nodes: dict[str, int] | None = None,
                 position_node: int = DEFAULT_POSITION_NODE,
                 sensing: dict[str, Sensing] | None = None, seed: int = 0,
                 heartbeat_ms: int = 100, pressure_unit: int = 0x004E0000,
                 position_step_nm: int = 100, velocity_step: int = 10, bus=None) -> None:
        # bus: an open python-can bus (the two-process pipe bus when the simulated rig runs in
        # its own process); default: the virtual channel, in this process
        self.network = open_network(channel, bitrate=bitrate, bus=bus)
        self.truth = _Truth(plant)
        sensing = {**DEFAULT_SENSING, **(sensing or {})}
        common = dict(truth=self.truth, clock=clock, sensing=sensing, seed=seed,
                      heartbeat_ms=heartbeat_ms)
        self.nodes: dict[str, SimSensorNode] = {}
        for ch, nid in (pressure_nodes or DEFAULT_PRESSURE_NODES).items():
            self.nodes[ch] = SimPressureTransducer(self.network, nid, channels=(ch,),
                                                   unit_code=pressure_unit, **common)
        self.nodes["x_L"] = SimPositionSensor(self.network, position_node, channels=("x_L", "v_L"),
                                              position_step_nm=position_step_nm,
                                              velocity_step=velocity_step, **common)
        self.log = log
        self.network.subscribe(SYNC_COB_ID, self._on_sync)

    def _on_sync(self, can_id, data, timestamp) -> None:
        """Every node's answer to one SYNC (the nodes share the bus and this notifier thread, as
        the five LocalNodes would): SYNC k found once from its counter byte, the plant asked once
        for t_k, each node's TPDO1 packed, then all sent while SYNC k is still the latest (a
        late answer is dropped: its synchronous window has closed)."""
        log = self.log
        k = log.k_of_counter(data[0] if len(data) else None)
        if k is None:
            return
        nodes = [n for n in self.nodes.values() if n.answers_sync()]
        if not nodes:
            return
        try:
            truth = self.truth.at(log.time_of(k))
        except Exception as e:                           # noqa: BLE001 - the plant failed
            for n in nodes:
                n.errors += 1
                n.last_error = e
            return
        frames = [(n, n.tpdo(truth)) for n in nodes]
        with log.lock:
            if log.latest != k:                          # synchronous window closed
                for n, _ in frames:
                    n.dropped_late += 1
                return
            for n, f in frames:
                if f is not None:
                    self.network.send_message(*f)
                    n.sent += 1

    def boot(self) -> None:
        for n in self.nodes.values():
            n.boot()

    def plant_at(self, t: float) -> dict[str, float]:
        """The plant's true values at rig time t (cached: pass this as the CAN master's
        ``before_sync`` in fast mode, so the plant reaches t_k before SYNC k and is asked once)."""
        return self.truth.at(t)

    def close(self) -> None:
        for n in self.nodes.values():
            n.stop()
        self.network.disconnect()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
