"""The simulated node's parts (drivers/canopen/sim/emcy.py, heartbeat.py, sdo_server.py), each
built alone from only what its constructor takes (an object dictionary, a recording `send`, a
`schedule` that keeps what it is given, a stub application), no Node, no bus, no thread. The
frames are written here by hand from CiA 301's layouts (../shared/INSTRUMENTS.md §0): EMCY
``code UINT16 LE, error register, 5 manufacturer bytes`` on 0x080+id; heartbeat ``[state]`` on
0x700+id; SDO expedited upload 0x40 -> 0x43 | (4 - n) << 2, abort 0x80 + code LE.

Times: the parts are handed `time.monotonic()` readings; the only wait (the EMCY inhibit time)
is a bounded poll until the time the part itself asked to be called back at.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Callable, Mapping

import can

from drivers.canopen.sim.emcy import EmcyProducer
from drivers.canopen.sim.heartbeat import Heartbeat
from drivers.canopen.sim.od import (
    Access,
    DataType,
    Identity,
    NmtState,
    ObjectDictionary,
    OdEntry,
    Value,
    add_communication_profile,
)
from drivers.canopen.sim.sdo_server import SdoServer
from drivers.canopen.sim.tpdo import INF, NodeStats

NODE_ID = 0x05


def node_od() -> ObjectDictionary:
    od = ObjectDictionary()
    add_communication_profile(
        od, NODE_ID, device_type=0x00040191, identity=Identity(0x11, 0x22, 0x33, 0x44)
    )
    od.array(0x6000, "x", DataType.INTEGER32, Access.RO, [0], mappable=True)
    return od


class Sent:
    """A `send` that records (COB-ID, payload) and accepts every frame."""

    def __init__(self) -> None:
        self.frames: list[tuple[int, bytes]] = []

    def __call__(
        self,
        cob_id: int,
        data: bytes,
        *,
        extended: bool = False,
        unless_sync_after: int | None = None,
    ) -> bool:
        self.frames.append((cob_id, bytes(data)))
        return True


class Scheduled:
    """A `schedule` that keeps the (time, action) pairs it is given."""

    def __init__(self) -> None:
        self.calls: list[tuple[float, Callable[[], None]]] = []

    def __call__(self, at: float, action: Callable[[], None]) -> None:
        self.calls.append((at, action))


# ------------------------------------------------------------------------------------ EMCY
def test_emcy_producer_alone_frames_register_history() -> None:
    od, sent, stats = node_od(), Sent(), NodeStats()
    emcy = EmcyProducer(od, NODE_ID, send=sent, schedule=Scheduled(), stats=stats)
    emcy.set_error("sensor", 0x5000, 0x20, b"\x07")
    emcy.set_error("sensor", 0x5000, 0x20)  # already active: nothing
    # register = the condition's bits | bit 0 (generic, while any condition is active)
    assert sent.frames == [(0x085, b"\x00\x50\x21\x07\x00\x00\x00\x00")]
    assert od.value(0x1001) == 0x21 and emcy.error_register == 0x21
    assert (od.value(0x1003, 0), od.value(0x1003, 1)) == (1, 0x5000)
    emcy.clear_error("sensor")
    assert sent.frames[-1] == (0x085, bytes(8))  # 0x0000 with the remaining register (0)
    assert not emcy.active and stats.emcy_sent == 2
    emcy.reset()
    assert od.value(0x1003, 0) == 0 and od.value(0x1003, 1) == 0


def test_emcy_producer_alone_queues_behind_the_inhibit_time() -> None:
    od, sent, scheduled = node_od(), Sent(), Scheduled()
    od[(0x1015, 0)].value = 100  # 100 x 100 µs = 10 ms
    emcy = EmcyProducer(od, NODE_ID, send=sent, schedule=scheduled, stats=NodeStats())
    t0 = time.monotonic()
    emcy.emcy(0x1234, 0x81)
    emcy.emcy(0x4321, 0x81)
    assert [d[:2] for _, d in sent.frames] == [b"\x34\x12"]  # the second one waits
    (at, flush), *_ = scheduled.calls
    assert at >= t0 + 10e-3  # no earlier than the inhibit time after the first frame
    while time.monotonic() < at:  # bounded: `at` is 10 ms after the first frame
        time.sleep(1e-3)
    flush()
    assert [d[:2] for _, d in sent.frames] == [b"\x34\x12", b"\x21\x43"]


# ------------------------------------------------------------------------------- heartbeat
def test_heartbeat_alone_boot_up_period_and_state_change() -> None:
    od, sent, stats = node_od(), Sent(), NodeStats()
    hb = Heartbeat(od, NODE_ID, send=sent, stats=stats)
    now = time.monotonic()
    hb.boot(now)
    assert sent.frames == [(0x705, b"\x00")] and hb.deadline == INF  # 0x1017 = 0: off
    od[(0x1017, 0)].value = 100  # ms
    hb.period_written(now)
    assert hb.deadline == now  # the first heartbeat at once
    hb.tick(NmtState.PRE_OPERATIONAL, now)
    assert sent.frames[-1] == (0x705, b"\x7f")
    assert abs(hb.deadline - (now + 0.1)) < 1e-9  # float sum of two exact inputs
    hb.state_changed(NmtState.OPERATIONAL, now + 0.05)
    assert sent.frames[-1] == (0x705, b"\x05") and stats.heartbeats == 2


# ------------------------------------------------------------------------------ SDO server
class App:
    """The SDO server's application: 0x6000:01 is a process object, refreshed from "x"."""

    def __init__(self, od: ObjectDictionary) -> None:
        self.od = od
        self.written_entries: list[tuple[int, int, Value]] = []

    @property
    def process_keys(self) -> frozenset[tuple[int, int]]:
        return frozenset({(0x6000, 1)})

    def refresh(self, sample: Mapping[str, float]) -> None:
        self.od[(0x6000, 1)].value = round(sample["x"])

    def check_write(self, entry: OdEntry, value: Value) -> None:
        pass

    def storable(self, entry: OdEntry) -> bool:
        return entry.access.writable

    def written(self, entry: OdEntry, value: Value) -> None:
        self.written_entries.append((entry.index, entry.sub, value))


def request(*data: int) -> can.Message:
    return can.Message(arbitration_id=0x600 + NODE_ID, data=bytes(data) + bytes(8 - len(data)))


def test_sdo_server_alone_upload_download_abort() -> None:
    od, sent = node_od(), Sent()
    app = App(od)
    sdo = SdoServer(
        od, NODE_ID, app, send=sent, schedule=Scheduled(), stats=NodeStats(), tpdos={}, stored={}
    )
    sdo.on_sdo(request(0x40, 0x00, 0x10, 0x00), lambda: {})  # read 0x1000:00, 4 bytes
    assert sent.frames[-1] == (0x585, b"\x43\x00\x10\x00\x91\x01\x04\x00")
    sdo.on_sdo(request(0x40, 0x00, 0x60, 0x01), lambda: {"x": -2.0})  # a process object
    assert sent.frames[-1] == (0x585, b"\x43\x00\x60\x01" + struct.pack("<i", -2))
    sdo.on_sdo(request(0x2B, 0x17, 0x10, 0x00, 0xE8, 0x03), lambda: {})  # 0x1017 = 1000 ms
    assert sent.frames[-1] == (0x585, b"\x60\x17\x10\x00\x00\x00\x00\x00")
    assert od.value(0x1017) == 1000 and app.written_entries == [(0x1017, 0, 1000)]
    sdo.on_sdo(request(0x23, 0x00, 0x10, 0x00, 1, 2, 3, 4), lambda: {})  # 0x1000 is read-only
    assert sent.frames[-1] == (0x585, b"\x80\x00\x10\x00" + struct.pack("<I", 0x06010002))
    assert od.value(0x1000) == 0x00040191 and len(app.written_entries) == 1
