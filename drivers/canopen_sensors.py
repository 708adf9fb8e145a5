"""Drivers (the CANopen master side) for the rig's SYNC-driven CAN sensors.

Both devices are CiA 301 nodes with the predefined connection set: TPDO1 at COB-ID 0x180 + id,
SDO at 0x600/0x580 + id, heartbeat at 0x700 + id (producer time 0x1017, configured here; default
100 ms, consumer time in drivers/canbus.py 3x that). The driver sets TPDO1 to transmission type 1
(synchronous, every SYNC; COB-ID SYNC 0x80) and writes its mapping by SDO, then reads it back.
Event-timer transmission (types 254/255 with 0x1800:5), which the devices also support, is not
used: an event-timed sample has no SYNC and so no time on the rig clock.

Pressure transducer (CiA 404 measuring device), channels p_ch, p_h, p_l, p_acc
------------------------------------------------------------------------------
* 0x6130:1  AI input process value, REAL32, in the unit of 0x6131:1; mapped in TPDO1
            (mapping entry 0x61300120): TPDO1 = 4 bytes, little-endian IEEE 754 float32.
* 0x6131:1  AI physical unit, UNSIGNED32, CiA 303-2 coding (prefix << 24 | unit << 16):
            Pa 0x00220000, kPa 0x03220000, MPa 0x06220000, bar 0x004E0000, mbar 0xFD4E0000.
            Read at connect; the driver scales to Pa (bar -> x 1e5). The simulated ones use bar.
* A NaN or infinite process value (a sensor's way to say "no reading") is flagged invalid.

Position sensor (CiA 406 linear encoder, MTS Temposonics style), channels x_L, v_L
-------------------------------------------------------------------------------
* 0x6020:1  position value, INTEGER32, in position steps         } TPDO1 = 6 bytes:
* 0x6030:1  speed value, INTEGER16, in velocity steps              } <int32 pos><int16 speed>
* 0x6005:1  position measuring step, UNSIGNED32, in nm  (e.g. 100 -> 0.1 um per count)
* 0x6005:2  velocity measuring step, UNSIGNED32, in 0.01 mm/s (e.g. 10 -> 0.1 mm/s per count)
            Both read at connect: x_L [m] = pos * step1 * 1e-9, v_L [m/s] = speed * step2 * 1e-5.
  With 0.1 um steps the int32 spans +-214 m; with 0.1 mm/s the int16 spans +-3.28 m/s.

Identity: 0x1008 device name (VISIBLE_STRING), 0x1018:1..4 vendor, product, revision, serial.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import canopen
from canopen import objectdictionary as odm
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.errors import InstrumentTimeout, ProtocolError

U8, U16, U32, I16, I32, F32, STR = (odm.UNSIGNED8, odm.UNSIGNED16, odm.UNSIGNED32, odm.INTEGER16,
                                    odm.INTEGER32, odm.REAL32, odm.VISIBLE_STRING)

#: CiA 303-2 physical unit codes -> factor to SI (Pa)
PRESSURE_UNITS: dict[int, tuple[str, float]] = {
    0x00220000: ("Pa", 1.0), 0x03220000: ("kPa", 1e3), 0x06220000: ("MPa", 1e6),
    0x004E0000: ("bar", 1e5), 0xFD4E0000: ("mbar", 1e2),
}


@dataclass(frozen=True)
class Mapped:
    """One TPDO1 entry: object index/subindex, its data type, struct code and bit length."""
    index: int
    subindex: int
    data_type: int
    fmt: str

    @property
    def bits(self) -> int:
        return struct.calcsize("<" + self.fmt) * 8


# ---------------------------------------------------------------------------- object dictionary
def _var(name, index, sub, dtype, access="rw", default=None, mappable=False):
    v = odm.ODVariable(name, index, sub)
    v.data_type, v.access_type, v.default, v.pdo_mappable = dtype, access, default, mappable
    return v


def _record(name, index, members, sub0_access="ro"):
    r = odm.ODRecord(name, index)
    r.add_member(_var("highest sub-index", index, 0, U8, sub0_access, max(m[0] for m in members)))
    for sub, mname, dtype, access, default in members:
        r.add_member(_var(mname, index, sub, dtype, access, default, mappable=index >= 0x6000))
    return r


def communication_objects(node_id: int, device_name: str = "") -> list:
    """The CiA 301 objects both devices share (one place for both drivers and the simulators)."""
    return [
        _var("device type", 0x1000, 0, U32, "ro", 0),
        _var("error register", 0x1001, 0, U8, "ro", 0),
        _var("COB-ID SYNC", 0x1005, 0, U32, "rw", 0x80),
        _var("device name", 0x1008, 0, STR, "const", device_name),
        _var("producer heartbeat time", 0x1017, 0, U16, "rw", 100),
        _record("identity", 0x1018, [(1, "vendor id", U32, "ro", 0), (2, "product code", U32, "ro", 0),
                                     (3, "revision", U32, "ro", 0), (4, "serial number", U32, "ro", 0)]),
        _record("TPDO1 communication", 0x1800, [
            (1, "COB-ID", U32, "rw", 0x180 + node_id), (2, "transmission type", U8, "rw", 1),
            (3, "inhibit time", U16, "rw", 0), (5, "event timer", U16, "rw", 0),
            (6, "SYNC start value", U8, "rw", 0)]),
        _record("TPDO1 mapping", 0x1A00, [(i, f"mapped object {i}", U32, "rw", 0) for i in range(1, 9)],
                sub0_access="rw"),
    ]


def build_od(objects: list) -> odm.ObjectDictionary:
    od = odm.ObjectDictionary()
    for o in objects:
        od.add_object(o)
    return od


# ---------------------------------------------------------------------------- drivers
class CanopenSensor:
    """A SYNC-driven CANopen sensor: NMT via canopen, SDO configuration, TPDO1 decoding.

    The network is injected; construction adds a RemoteNode to it. ``decode`` is the hot path
    (called by drivers.canbus.CanMaster for every TPDO1): one struct.unpack_from and a scale.
    """
    KIND = "sensor"
    TPDO1: tuple[Mapped, ...] = ()

    def __init__(self, network: canopen.Network, node_id: int, channels: tuple[tuple[str, str], ...],
                 *, name: str | None = None, heartbeat_ms: int = 100, stuck_limit: int | None = 500,
                 sdo_timeout_s: float = 0.3) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"node id {node_id} outside 1..127")
        self.node_id = node_id
        self.channels = channels
        self.name = name or channels[0][0]
        self.heartbeat_ms = int(heartbeat_ms)
        self.stuck_limit = stuck_limit
        self.cob_id = 0x180 + node_id
        self._struct = struct.Struct("<" + "".join(m.fmt for m in self.TPDO1))
        self.payload_bytes = self._struct.size
        self._scale: tuple[float, ...] = (1.0,) * len(self.TPDO1)
        self.node = canopen.RemoteNode(node_id, build_od(self.objects(node_id)))
        self.node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
        network.add_node(self.node)

    @classmethod
    def objects(cls, node_id: int) -> list:
        return communication_objects(node_id)

    @property
    def label(self) -> str:
        return f"{self.KIND} node 0x{self.node_id:02X} ({self.name})"

    # -- SDO helpers with typed errors
    def _sdo(self, what: str, fn):
        try:
            return fn()
        except SdoCommunicationError as e:
            raise InstrumentTimeout(self.label, f"SDO {what}", f"no SDO response ({e})") from e
        except SdoAbortedError as e:
            raise ProtocolError(self.label, f"SDO {what}", f"SDO aborted: {e}") from e

    def sdo_read(self, index: int, sub: int = 0):
        obj = self.node.sdo[index]
        var = obj if sub == 0 and isinstance(obj, canopen.sdo.SdoVariable) else obj[sub]
        return self._sdo(f"read 0x{index:04X}:{sub}", lambda: var.raw)

    def sdo_write(self, index: int, sub: int, value) -> None:
        obj = self.node.sdo[index]
        var = obj if sub == 0 and isinstance(obj, canopen.sdo.SdoVariable) else obj[sub]
        self._sdo(f"write 0x{index:04X}:{sub}", lambda: setattr(var, "raw", value))

    # -- configuration (node in PRE-OPERATIONAL)
    def configure(self) -> None:
        """Heartbeat producer time, device scaling, TPDO1 = declared mapping on every SYNC."""
        self.sdo_write(0x1017, 0, self.heartbeat_ms)
        self._read_scaling()
        tpdo = self.node.tpdo[1]
        self._sdo("read TPDO1", lambda: tpdo.read())
        tpdo.clear()
        for m in self.TPDO1:
            tpdo.add_variable(m.index, m.subindex, m.bits)
        tpdo.cob_id = self.cob_id
        tpdo.trans_type = 1
        tpdo.enabled = True
        self._sdo("write TPDO1", lambda: tpdo.save())
        self._sdo("read back TPDO1", lambda: tpdo.read())
        got = [(v.index, v.subindex, v.length) for v in tpdo.map]
        want = [(m.index, m.subindex, m.bits) for m in self.TPDO1]
        if got != want or tpdo.trans_type != 1 or not tpdo.enabled or tpdo.cob_id != self.cob_id:
            raise ProtocolError(self.label, "configure TPDO1",
                                f"read back mapping {got}, type {tpdo.trans_type}, enabled "
                                f"{tpdo.enabled}, COB-ID 0x{tpdo.cob_id:X}; wanted {want}, type 1")
        # decoding is done by CanMaster's raw subscription; drop canopen's own PDO callback
        subs = self.node.network.subscribers.get(self.cob_id, [])
        if tpdo.on_message in subs:
            self.node.network.unsubscribe(self.cob_id, tpdo.on_message)

    def _read_scaling(self) -> None:
        pass

    # -- decoding (hot path)
    def decode(self, data: bytes) -> tuple[float, ...]:
        if len(data) != self.payload_bytes:
            raise ProtocolError(self.label, f"TPDO1 0x{self.cob_id:03X}",
                                f"DLC {len(data)}, expected {self.payload_bytes}", bytes(data))
        raw = self._struct.unpack_from(data)
        return tuple(r * s for r, s in zip(raw, self._scale))

    # -- for `rig devices`
    def identity(self) -> dict:
        return dict(node_id=self.node_id, kind=self.KIND, name=self.sdo_read(0x1008),
                    vendor=self.sdo_read(0x1018, 1), product=self.sdo_read(0x1018, 2),
                    revision=self.sdo_read(0x1018, 3), serial=self.sdo_read(0x1018, 4),
                    state=self.node.nmt.state)

    def read_now(self) -> dict[str, float]:
        """A live reading by SDO (not on the rig clock; for display only)."""
        raw = [self.sdo_read(m.index, m.subindex) for m in self.TPDO1]
        return {ch: r * s for (ch, _), r, s in zip(self.channels, raw, self._scale)}


class PressureTransducer(CanopenSensor):
    """CiA 404 pressure transducer: one channel in Pa (see the module docstring)."""
    KIND = "pressure transducer"
    TPDO1 = (Mapped(0x6130, 1, F32, "f"),)

    def __init__(self, network: canopen.Network, node_id: int, channel: str, **kw) -> None:
        super().__init__(network, node_id, ((channel, "Pa"),), **kw)
        self.unit = "?"

    @classmethod
    def objects(cls, node_id: int) -> list:
        return communication_objects(node_id) + [
            _record("AI input PV", 0x6130, [(1, "AI input PV 1", F32, "ro", 0.0)]),
            _record("AI physical unit PV", 0x6131, [(1, "AI physical unit PV 1", U32, "rw", 0x004E0000)]),
        ]

    def _read_scaling(self) -> None:
        code = self.sdo_read(0x6131, 1)
        if code not in PRESSURE_UNITS:
            raise ProtocolError(self.label, "read 0x6131:1", f"unsupported physical unit 0x{code:08X} "
                                f"(known: {', '.join(u for u, _ in PRESSURE_UNITS.values())})")
        self.set_unit(code)

    def set_unit(self, code: int) -> None:
        """Scale from the CiA 303-2 unit code of 0x6131:1 (read from the device at connect)."""
        self.unit, factor = PRESSURE_UNITS[code]
        self._scale = (factor,)


class PositionSensor(CanopenSensor):
    """CiA 406 / Temposonics-style position sensor: channels x_L [m] and v_L [m/s]."""
    KIND = "position sensor"
    TPDO1 = (Mapped(0x6020, 1, I32, "i"), Mapped(0x6030, 1, I16, "h"))

    def __init__(self, network: canopen.Network, node_id: int,
                 channels: tuple[str, str] = ("x_L", "v_L"), *, stuck_limit: int | None = 1000,
                 **kw) -> None:
        super().__init__(network, node_id, ((channels[0], "m"), (channels[1], "m/s")),
                         stuck_limit=stuck_limit, **kw)
        self.position_step_m = self.velocity_step_m_s = None

    @classmethod
    def objects(cls, node_id: int) -> list:
        return communication_objects(node_id) + [
            _record("position value", 0x6020, [(1, "position value 1", I32, "ro", 0)]),
            _record("speed value", 0x6030, [(1, "speed value 1", I16, "ro", 0)]),
            _record("measuring step settings", 0x6005, [(1, "position step nm", U32, "ro", 100),
                                                        (2, "velocity step 0.01mm/s", U32, "ro", 10)]),
        ]

    def _read_scaling(self) -> None:
        step_nm, step_v = self.sdo_read(0x6005, 1), self.sdo_read(0x6005, 2)
        if step_nm <= 0 or step_v <= 0:
            raise ProtocolError(self.label, "read 0x6005", f"measuring steps {step_nm} nm, "
                                f"{step_v} x 0.01 mm/s: must be positive")
        self.set_steps(step_nm, step_v)

    def set_steps(self, position_step_nm: int, velocity_step: int) -> None:
        """Scale from 0x6005:1 [nm] and 0x6005:2 [0.01 mm/s] (read from the device at connect)."""
        self.position_step_m = position_step_nm * 1e-9
        self.velocity_step_m_s = velocity_step * 1e-5
        self._scale = (self.position_step_m, self.velocity_step_m_s)


DEFAULT_PRESSURE_NODES: dict[str, int] = {"p_ch": 0x11, "p_h": 0x12, "p_l": 0x13, "p_acc": 0x14}
DEFAULT_POSITION_NODE = 0x20


def rig_sensors(network: canopen.Network, pressure_nodes: dict[str, int] | None = None,
                position_node: int = DEFAULT_POSITION_NODE, **kw) -> list[CanopenSensor]:
    """The rig's five CAN sensors with their default node ids (override per rig file)."""
    nodes = pressure_nodes or DEFAULT_PRESSURE_NODES
    sensors: list[CanopenSensor] = [PressureTransducer(network, nid, ch, **kw) for ch, nid in nodes.items()]
    sensors.append(PositionSensor(network, position_node, **kw))
    return sensors


__all__ = ["CanopenSensor", "PressureTransducer", "PositionSensor", "Mapped", "PRESSURE_UNITS",
           "communication_objects", "build_od", "rig_sensors", "DEFAULT_PRESSURE_NODES",
           "DEFAULT_POSITION_NODE"]
