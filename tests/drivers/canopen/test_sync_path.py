"""The simulated nodes' per-SYNC path on the hub (the burst a SYNC's answers go out in), pinned
by bytes computed by hand here: a TPDO remapped by SDO (hand-made CiA 301 frames from a plain hub
port, no client of ours), its transmission type changed, the socketcand text of a burst, a wire
queue near its limit, and the nodes' noise drawn in blocks.

Everything runs in-process on a CanHub (no socket, no thread but the caller's: the nodes answer
inline), so each SYNC's answers are in the tester's queue when `send` returns.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping

import can
import numpy as np
import pytest

from drivers.canopen.sim.cia301 import Node
from drivers.canopen.sim.hub import CanHub
from drivers.canopen.sim.hub_port import Port
from drivers.canopen.sim.nodeset import NodeSet
from drivers.canopen.sim.od import (
    PDO_NOT_VALID,
    Access,
    DataType,
    Identity,
    ObjectDictionary,
    TpdoDefault,
    add_communication_profile,
)
from drivers.canopen.sim.products import NORMALS_BLOCK, Sensing, _Channel, normals
from drivers.canopen.sim.socketcand_text import burst_bytes, frame_bytes

A, B = 0x05, 0x06  # the two probes' node-IDs


class Probe(Node):
    """A generic device: 0x6000:01 INT32 = round(plant key "x") + node-ID, 0x6001 UINT8 = 0x5A,
    0x6002 INT16 = -3, all mappable; TPDO1 0x180+id maps 0x6000:01, type 255, no event timer."""

    channels = ("x",)

    def __init__(self, node_id: int) -> None:
        od = ObjectDictionary()
        add_communication_profile(
            od,
            node_id,
            device_type=0x000F0191,
            identity=Identity(0x11, 0x22, 0x33, 0x44),
            device_name="probe",
            heartbeat_ms=0,
            tpdos=[TpdoDefault(cob_id=0x180 + node_id, mapping=(0x60000120,))],
        )
        od.array(0x6000, "x", DataType.INTEGER32, Access.RO, [0], mappable=True)
        od.var(0x6001, "status", DataType.UNSIGNED8, Access.RO, 0x5A, mappable=True)
        od.var(0x6002, "small", DataType.INTEGER16, Access.RO, -3, mappable=True)
        super().__init__(node_id, od, name=f"probe {node_id}")
        self.process_keys = frozenset({(0x6000, 1)})

    def refresh(self, sample: Mapping[str, float]) -> None:
        self.od[(0x6000, 1)].value = round(sample["x"]) + self.node_id


class HubBench:
    """A hub with the probes on their node set's inline port, a plain port (hand-made frames in
    and out) and a wire port (the socketcand text a client would read)."""

    def __init__(self, hub: CanHub, wire_bytes: int = 1 << 20) -> None:
        self.hub = hub
        self.x = -7.0
        self.ns = NodeSet(hub, [Probe(A), Probe(B)], lambda t: {"x": self.x}, lambda m: 0.0)
        self.ns.start()
        self.port: Port = hub.attach("tester")
        self.wire: Port = hub.attach_wire("client", wire_bytes)

    def frames(self) -> list[can.Message]:
        return [m for m, _ in self.port.recv_batch(0)]

    def send(self, cob_id: int, data: bytes) -> None:
        self.port.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))

    def sdo_write(self, node_id: int, index: int, sub: int, value: int, size: int) -> None:
        """An expedited download (CiA 301: ccs 1, e = s = 1, n = 4 - size), answered 0x60."""
        cmd = 0x23 | (4 - size) << 2
        body = bytes((cmd, index & 0xFF, index >> 8, sub)) + value.to_bytes(size, "little")
        self.frames()
        self.send(0x600 + node_id, body.ljust(8, b"\0"))
        (reply,) = self.frames()
        assert reply.arbitration_id == 0x580 + node_id
        assert bytes(reply.data) == bytes((0x60, index & 0xFF, index >> 8, sub, 0, 0, 0, 0))

    def sync(self) -> list[tuple[int, bytes]]:
        self.frames()
        self.send(0x80, b"")
        return [(m.arbitration_id, bytes(m.data)) for m in self.frames()]


@pytest.fixture
def tester() -> Iterator[HubBench]:
    hub = CanHub()
    t = HubBench(hub)
    yield t
    t.ns.close()
    hub.close()


def remap(t: HubBench, node_id: int, mapping: list[int], ttype: int) -> None:
    """CiA 301's order: PDO not valid, mapping count 0, the entries, the count, the type, valid."""
    cob = 0x180 + node_id
    t.sdo_write(node_id, 0x1800, 1, PDO_NOT_VALID | cob, 4)
    t.sdo_write(node_id, 0x1A00, 0, 0, 1)
    for k, m in enumerate(mapping, 1):
        t.sdo_write(node_id, 0x1A00, k, m, 4)
    t.sdo_write(node_id, 0x1A00, 0, len(mapping), 1)
    t.sdo_write(node_id, 0x1800, 2, ttype, 1)
    t.sdo_write(node_id, 0x1800, 1, cob, 4)


def test_tpdo_bytes_after_a_remap_by_sdo_and_a_type_change(tester: HubBench) -> None:
    t = tester
    assert t.sync() == []  # PRE-OPERATIONAL: no PDO
    remap(t, A, [0x60010008, 0x60000120, 0x60020010], 1)  # status, x, small: DLC 7
    remap(t, B, [0x60000120], 1)
    t.send(0x000, bytes((0x01, 0x00)))  # NMT start all
    # x = round(-7.0) + 5 = -2 (INT32 LE FE FF FF FF), small = -3 (INT16 LE FD FF)
    a = bytes((0x5A, 0xFE, 0xFF, 0xFF, 0xFF, 0xFD, 0xFF))
    b = (-7 + B).to_bytes(4, "little", signed=True)
    assert t.sync() == [(0x185, a), (0x186, b)]
    t.x = 1000.4  # 1005 = 0x03ED, 1006 = 0x03EE
    assert t.sync() == [
        (0x185, bytes.fromhex("5AED030000FDFF")),
        (0x186, bytes.fromhex("EE030000")),
    ]
    remap(t, A, [0x60000120], 2)  # every 2nd SYNC, counted from the write
    got = [t.sync() for _ in range(4)]
    x_b = bytes.fromhex("EE030000")
    x_a = bytes.fromhex("ED030000")
    assert got == [[(0x186, x_b)], [(0x185, x_a), (0x186, x_b)]] * 2
    t.send(0x000, bytes((0x80, B)))  # B back to PRE-OPERATIONAL: only A, on its SYNCs
    assert [t.sync() for _ in range(2)] == [[], [(0x185, x_a)]]
    stats = t.ns.stats()
    assert stats["probe 5"].tpdo_sent == 5 and stats["probe 6"].tpdo_sent == 6


def test_the_socketcand_text_of_a_sync_and_its_burst(tester: HubBench) -> None:
    t = tester
    remap(t, A, [0x60010008, 0x60000120], 1)
    remap(t, B, [0x60020010], 1)
    t.send(0x000, bytes((0x01, 0x00)))
    t.wire.take_lines(0)
    t.frames()
    t.send(0x80, b"")
    sync_stamp = t.hub._last_stamp - 2e-6  # the answers: 1 µs after it, then 1 µs apart
    got = [(m.arbitration_id, m.timestamp) for m in t.frames()]
    assert [c for c, _ in got] == [0x185, 0x186]
    text, n = t.wire.take_lines(0)
    assert n == 3
    want = b"".join(
        b"< frame %03X %d.%06d %s >" % (cid, round(s * 1e6) // 10**6, round(s * 1e6) % 10**6, d)
        for cid, s, d in [
            (0x080, sync_stamp, b""),
            (0x185, got[0][1], b"5AFEFFFFFF"),  # 0x5A, then round(-7.0) + 5 = -2 as INT32 LE
            (0x186, got[1][1], b"FDFF"),  # -3 as INT16 LE
        ]
    )
    assert text == want


def test_burst_text_is_each_frame_text_back_to_back() -> None:
    frames = [(0x185, bytes.fromhex("5AF9FFFFFF")), (0x7FF, b""), (0x001, bytes(range(8)))]
    stamps = [100.0000004, 100.9999996, 12.25]  # to the microsecond, across a second
    assert burst_bytes(frames, stamps) == (
        b"< frame 185 100.000000 5AF9FFFFFF >"
        b"< frame 7FF 101.000000  >"
        b"< frame 001 12.250000 0001020304050607 >"
    )
    assert burst_bytes(frames, stamps) == b"".join(
        frame_bytes(c, False, s, d) for (c, d), s in zip(frames, stamps)
    )


def test_a_burst_near_the_wire_limit_queues_the_frames_that_fit() -> None:
    hub = CanHub()
    try:
        sender = hub.attach("nodes")
        line = len(frame_bytes(0x185, False, time.time(), bytes(8)))  # (10-digit seconds)
        wire = hub.attach_wire("client", 2 * line + line // 2)  # two and a half frames
        assert sender.send_burst([(0x185, bytes(8))] * 3)
        text, n = wire.take_lines(0)
        assert n == 2 and len(text) == 2 * line and wire.dropped == 1
        assert sender.send_burst([(0x185, bytes(8))] * 2)  # fits whole: one block, two frames
        assert wire.queued == 2 and wire.queued_bytes == 2 * line and wire.queued_max == 2
        assert wire.take_lines(0)[1] == 2 and wire.queued == 0
    finally:
        hub.close()


def test_noise_drawn_in_blocks_is_the_scalar_draw_sequence() -> None:
    """A node's channels share one generator: reading them through `normals` gives exactly
    what one `standard_normal()` call per read gave, across block boundaries."""
    reads = 2 * NORMALS_BLOCK + 17
    shared = normals(np.random.default_rng([3, 0x11]))
    ch = [_Channel(k, Sensing(sigma=2.0, offset=0.5), shared) for k in ("p", "q")]
    rng = np.random.default_rng([3, 0x11])
    old = [_Channel(k, Sensing(sigma=2.0, offset=0.5), rng) for k in ("p", "q")]
    sample = {"p": 1.0e5, "q": -3.0}
    got = [c.read(sample) for _ in range(reads) for c in ch]
    want = [c.read(sample) for _ in range(reads) for c in old]
    assert got == want
