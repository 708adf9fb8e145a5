"""The CiA 301 node engine (drivers/canopen/sim/cia301.py), tested from outside: a canopen `RemoteNode`
(a client nobody here wrote) and python-can on the virtual bus, against a small generic probe
node whose object dictionary is built from CiA 301 facts in this file.

Timing tolerances: the virtual bus stamps a frame with `time.time()` when it is sent, so a SYNC's
bus time lies between the test's clock readings just before and just after sending it; every
other wait is a bounded poll (no fixed sleeps decide a result except "nothing arrived", where the
wait is several times the period that would have produced a frame).
"""

from __future__ import annotations

import struct
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from itertools import pairwise

import can
import canopen
import canopen.objectdictionary as cod
import pytest
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.canopen.sim.cia301 import Node
from drivers.canopen.sim.nodeset import NodeSet
from drivers.canopen.sim.od import (
    PDO_NOT_VALID,
    Abort,
    Access,
    DataType,
    Identity,
    ObjectDictionary,
    OdEntry,
    TpdoDefault,
    add_communication_profile,
)
from drivers.canopen.sim.wire import BusWire

U8, U16, U32, I32 = cod.UNSIGNED8, cod.UNSIGNED16, cod.UNSIGNED32, cod.INTEGER32
STR = cod.VISIBLE_STRING
PROBE_ID = 0x05


# ============================================================================ test harness
class Recorder(can.Listener):
    """Every frame the tester's bus receives, in order."""

    def __init__(self) -> None:
        self.frames: list[can.Message] = []
        self._cv = threading.Condition()

    def on_message_received(self, msg: can.Message) -> None:
        with self._cv:
            self.frames.append(msg)
            self._cv.notify_all()

    def mark(self) -> int:
        with self._cv:
            return len(self.frames)

    def of(self, cob_id: int, since: int = 0) -> list[can.Message]:
        with self._cv:
            return [m for m in self.frames[since:] if m.arbitration_id == cob_id]

    def wait(
        self,
        cob_id: int,
        n: int = 1,
        since: int = 0,
        timeout: float = 2.0,
        pred: Callable[[can.Message], bool] | None = None,
    ) -> list[can.Message]:
        """The first `n` frames with `cob_id` (and `pred`) after index `since`."""
        end = time.monotonic() + timeout
        with self._cv:
            while True:
                got = [
                    m
                    for m in self.frames[since:]
                    if m.arbitration_id == cob_id and (pred is None or pred(m))
                ]
                if len(got) >= n:
                    return got[:n]
                left = end - time.monotonic()
                if left <= 0:
                    raise AssertionError(
                        f"{len(got)} of {n} frames 0x{cob_id:X} within {timeout} s"
                    )
                self._cv.wait(left)


class Bench:
    """A tester (canopen Network) and a node set on one fresh python-can virtual channel."""

    def __init__(
        self,
        nodes: Sequence[Node],
        sampler: Callable[[float], Mapping[str, float]],
        rig_time: Callable[[can.Message], float] | None = None,
    ) -> None:
        self.channel = f"cia301-{uuid.uuid4().hex}"
        self.t0 = time.time()
        self.net = canopen.Network()
        self.net.NOTIFIER_CYCLE = 0.05  # fast disconnect (NOTES.md)
        self.net.connect(interface="virtual", channel=self.channel)
        self.rec = Recorder()
        assert self.net.notifier is not None
        self.net.notifier.add_listener(self.rec)
        self.sim_bus = can.Bus(interface="virtual", channel=self.channel)
        self.wire = BusWire(self.sim_bus, poll_s=0.02)
        self.ns = NodeSet(self.wire, nodes, sampler, rig_time or (lambda m: m.timestamp - self.t0))

    def start(self) -> None:
        self.ns.start()

    def add(self, node_id: int, od: cod.ObjectDictionary) -> canopen.RemoteNode:
        node = self.net.add_node(node_id, od)
        node.sdo.RESPONSE_TIMEOUT = 0.3
        return node

    def barrier(self, node: canopen.RemoteNode) -> None:
        """An SDO round trip: every frame the node set sent before its reply has been recorded
        (one notifier thread per side, frames handled in order)."""
        node.sdo.upload(0x1000, 0)

    def close(self) -> None:
        self.ns.close()
        self.net.disconnect()
        self.sim_bus.shutdown()


@pytest.fixture
def bench_factory() -> Iterable[Callable[..., Bench]]:
    made: list[Bench] = []

    def make(
        nodes: Sequence[Node],
        sampler: Callable[[float], Mapping[str, float]],
        rig_time: Callable[[can.Message], float] | None = None,
        start: bool = True,
    ) -> Bench:
        b = Bench(nodes, sampler, rig_time)
        made.append(b)
        if start:
            b.start()
        return b

    yield make
    for b in made:
        b.close()


# ---------------------------------------------------------------- client object dictionaries
def cvar(
    index: int, sub: int, name: str, dtype: int, access: str = "rw", pdo: bool = False
) -> cod.ODVariable:
    v = cod.ODVariable(name, index, sub)
    v.data_type = dtype
    v.access_type = access
    v.pdo_mappable = pdo
    return v


class ClientOD:
    """Builds a canopen ObjectDictionary for the tester from a device's documented objects."""

    def __init__(self) -> None:
        self.od = cod.ObjectDictionary()

    def var(
        self, index: int, name: str, dtype: int, access: str = "rw", pdo: bool = False
    ) -> ClientOD:
        self.od.add_object(cvar(index, 0, name, dtype, access, pdo))
        return self

    def record(
        self, index: int, name: str, subs: Sequence[tuple[int, str, int, str, bool]]
    ) -> ClientOD:
        rec = cod.ODRecord(name, index)
        for sub, n, dtype, access, pdo in subs:
            rec.add_member(cvar(index, sub, n, dtype, access, pdo))
        self.od.add_object(rec)
        return self

    def array1(
        self, index: int, name: str, dtype: int, access: str = "ro", pdo: bool = False, n: int = 1
    ) -> ClientOD:
        """sub 0 = count, subs 1..n of one type (declared as a record for canopen)."""
        return self.record(
            index,
            name,
            [(0, "count", U8, "ro", False)]
            + [(i, f"{name} {i}", dtype, access, pdo) for i in range(1, n + 1)],
        )

    def communication(
        self,
        *,
        tpdos: int = 1,
        device_name: bool = True,
        mapping_access: str = "rw",
        map_capacity: int = 8,
    ) -> ClientOD:
        self.var(0x1000, "device type", U32, "ro").var(0x1001, "error register", U8, "ro")
        self.record(
            0x1003,
            "error history",
            [(0, "count", U8, "rw", False)]
            + [(i, f"error {i}", U32, "ro", False) for i in range(1, 5)],
        )
        self.var(0x1005, "COB-ID SYNC", U32).var(0x1006, "cycle period", U32)
        self.var(0x1007, "sync window", U32)
        if device_name:
            self.var(0x1008, "device name", STR, "const")
        self.record(0x1010, "store", [(0, "n", U8, "ro", False), (1, "save all", U32, "rw", False)])
        self.record(
            0x1011, "restore", [(0, "n", U8, "ro", False), (1, "load all", U32, "rw", False)]
        )
        self.var(0x1014, "COB-ID EMCY", U32).var(0x1015, "EMCY inhibit", U16)
        self.var(0x1017, "heartbeat", U16)
        self.record(
            0x1018,
            "identity",
            [
                (0, "n", U8, "ro", False),
                (1, "vendor", U32, "ro", False),
                (2, "product", U32, "ro", False),
                (3, "revision", U32, "ro", False),
                (4, "serial", U32, "ro", False),
            ],
        )
        self.var(0x1019, "sync counter overflow", U8)
        for n in range(tpdos):
            self.record(
                0x1800 + n,
                f"TPDO{n + 1} communication",
                [
                    (0, "highest", U8, "ro", False),
                    (1, "COB-ID", U32, "rw", False),
                    (2, "transmission type", U8, "rw", False),
                    (3, "inhibit", U16, "rw", False),
                    (5, "event timer", U16, "rw", False),
                    (6, "SYNC start", U8, "rw", False),
                ],
            )
            self.record(
                0x1A00 + n,
                f"TPDO{n + 1} mapping",
                [(0, "count", U8, mapping_access, False)]
                + [
                    (i, f"object {i}", U32, mapping_access, False)
                    for i in range(1, map_capacity + 1)
                ],
            )
        return self


# ------------------------------------------------------------------------- the probe node
PROBE_TPDO1 = TpdoDefault(
    cob_id=0x180 + PROBE_ID, transmission_type=255, event_timer_ms=0, mapping=(0x60000120,)
)


class Probe(Node):
    """A generic CiA 301 device: 0x6000:01 INT32 = round(plant key "x"), mappable; 0x6000:02
    INT32 constant 7, mappable; 0x6001 UINT8 mappable; 0x2000 rw string; 0x2001 write-only;
    0x2002 rw not mappable; 0x2003 UINT16 limited to 1..100."""

    channels = ("x",)

    def __init__(
        self, node_id: int = PROBE_ID, *, tpdo1: TpdoDefault = PROBE_TPDO1, heartbeat_ms: int = 0
    ) -> None:
        od = ObjectDictionary()
        add_communication_profile(
            od,
            node_id,
            device_type=0x000F0191,
            identity=Identity(0x11, 0x22, 0x33, 0x44),
            device_name="probe device",
            heartbeat_ms=heartbeat_ms,
            tpdos=[tpdo1, TpdoDefault(cob_id=PDO_NOT_VALID | (0x280 + node_id))],
        )
        od.array(0x6000, "x", DataType.INTEGER32, Access.RO, [0, 7], mappable=True)
        od.var(0x6001, "status", DataType.UNSIGNED8, Access.RO, 0, mappable=True)
        od.var(0x2000, "label", DataType.VISIBLE_STRING, Access.RW, "factory label")
        od.var(0x2001, "password", DataType.UNSIGNED32, Access.WO, 0)
        od.var(0x2002, "not mappable", DataType.UNSIGNED32, Access.RW, 5)
        od.var(0x2003, "limited", DataType.UNSIGNED16, Access.RW, 10, low=1, high=100)
        super().__init__(node_id, od, name="probe")
        self.process_keys = frozenset({(0x6000, 1)})

    def refresh(self, sample: Mapping[str, float]) -> None:
        self.od[(0x6000, 1)].value = round(sample["x"])


def probe_od() -> cod.ObjectDictionary:
    c = ClientOD().communication(tpdos=2)
    c.array1(0x6000, "x", I32, "ro", pdo=True, n=2).var(0x6001, "status", U8, "ro", pdo=True)
    c.var(0x2000, "label", STR).var(0x2001, "password", U32, "wo").var(0x2002, "not mappable", U32)
    c.var(0x2003, "limited", U16)
    return c.od


def microseconds(t: float) -> dict[str, float]:
    """A sampler whose "x" is the rig time in µs: a TPDO's value says when it was sampled."""
    return {"x": t * 1e6}


def to_sync_type(node: canopen.RemoteNode, n: int = 1, ttype: int = 1) -> canopen.pdo.PdoMap:
    """Reconfigure TPDO n in canopen's `save()` order to transmission type `ttype`."""
    tp = node.tpdo[n]
    tp.read()
    tp.trans_type = ttype
    tp.enabled = True
    tp.save()
    return tp


@pytest.fixture
def probe_bench(bench_factory: Callable[..., Bench]) -> tuple[Bench, Probe, canopen.RemoteNode]:
    probe = Probe()
    b = bench_factory([probe], microseconds, start=False)
    node = b.add(PROBE_ID, probe_od())
    b.start()
    b.rec.wait(0x700 + PROBE_ID, pred=lambda m: bytes(m.data) == b"\x00")
    return b, probe, node


# ================================================================================= the tests
def test_object_dictionary_types_and_lookups() -> None:
    od = ObjectDictionary()
    e = od.var(0x2000, "x", DataType.INTEGER16, Access.RW, -2)
    assert e.encode() == b"\xfe\xff" and e.decode(b"\x05\x00") == 5
    assert DataType.REAL32.pdo_bits == 32 and DataType.BOOLEAN.pdo_bits is None
    od.array(0x2001, "a", DataType.UNSIGNED8, Access.RO, [1, 2])
    assert od.value(0x2001, 0) == 2 and od.has_index(0x2001)
    with pytest.raises(ValueError):
        od.var(0x2000, "again", DataType.UNSIGNED8, Access.RO, 0)


def test_bootup_identity_and_segmented_upload(
    probe_bench: tuple[Bench, Probe, canopen.RemoteNode],
) -> None:
    b, _, node = probe_bench
    boot = b.rec.of(0x700 + PROBE_ID)
    assert bytes(boot[0].data) == b"\x00" and boot[0].dlc == 1
    assert node.sdo[0x1000].raw == 0x000F0191
    assert [node.sdo[0x1018][i].raw for i in (1, 2, 3, 4)] == [0x11, 0x22, 0x33, 0x44]
    assert node.sdo[0x1008].raw == "probe device"  # 12 bytes: segmented upload
    node.sdo[0x2000].raw = "a longer label, 3 segments"  # segmented download
    assert node.sdo[0x2000].raw == "a longer label, 3 segments"
    node.sdo[0x2003].raw = 42  # expedited download
    assert node.sdo[0x2003].raw == 42
    assert node.sdo[0x6000][2].raw == 7


@pytest.mark.parametrize(
    ("action", "code"),
    [
        (lambda n: n.sdo.upload(0x3000, 0), Abort.NO_OBJECT),
        (lambda n: n.sdo.upload(0x1018, 9), Abort.NO_SUB),
        (lambda n: n.sdo.download(0x1000, 0, b"\x00\x00\x00\x00"), Abort.READ_ONLY),
        (lambda n: n.sdo.upload(0x2001, 0), Abort.WRITE_ONLY),
        (lambda n: n.sdo.download(0x1017, 0, b"\x01"), Abort.LENGTH),  # 1 byte to UINT16
        (
            lambda n: n.sdo.download(0x1017, 0, b"\x01\x00\x00\x00\x00"),
            Abort.LENGTH,
        ),  # segmented, 5 bytes
        (lambda n: n.sdo.download(0x1019, 0, b"\x01"), Abort.VALUE),  # 1 is not a counter
        (lambda n: n.sdo.download(0x2003, 0, b"\x00\x01"), Abort.VALUE),  # 256 > 100
        (lambda n: n.sdo.request_response(b"\xe0\x00\x10\x00\x00\x00\x00\x00"), Abort.COMMAND),
        (
            lambda n: n.sdo.request_response(b"\xc0\x00\x10\x00\x00\x00\x00\x00"),
            Abort.COMMAND,
        ),  # block
        (
            lambda n: n.sdo.request_response(b"\x60\x00\x00\x00\x00\x00\x00\x00"),
            Abort.COMMAND,
        ),  # no transfer
        (lambda n: n.sdo.download(0x1010, 1, b"evas"), Abort.CANNOT_STORE),  # wrong signature
        (lambda n: n.sdo.download(0x1011, 1, b"daol"), Abort.CANNOT_STORE),
        (
            lambda n: n.sdo.download(0x1005, 0, struct.pack("<I", 0x40000080)),
            Abort.VALUE,
        ),  # producer
    ],
)
def test_sdo_abort_codes(
    probe_bench: tuple[Bench, Probe, canopen.RemoteNode],
    action: Callable[[canopen.RemoteNode], object],
    code: int,
) -> None:
    _, probe, node = probe_bench
    with pytest.raises(SdoAbortedError) as e:
        action(node)
    assert e.value.code == code
    assert probe.stats.sdo_aborts == 1


@pytest.mark.parametrize(
    ("writes", "code"),
    [
        # mapping while the PDO is valid
        ([(0x1A00, 0, 0)], Abort.UNSUPPORTED),
        # an entry while sub 0 != 0
        ([(0x1800, 1, PDO_NOT_VALID | 0x185), (0x1A00, 1, 0x60000220)], Abort.UNSUPPORTED),
        # no such object / sub-index
        (
            [(0x1800, 1, PDO_NOT_VALID | 0x185), (0x1A00, 0, 0), (0x1A00, 1, 0x70000120)],
            Abort.NO_OBJECT,
        ),
        (
            [(0x1800, 1, PDO_NOT_VALID | 0x185), (0x1A00, 0, 0), (0x1A00, 1, 0x60000920)],
            Abort.NO_SUB,
        ),
        # not mappable; wrong length
        (
            [(0x1800, 1, PDO_NOT_VALID | 0x185), (0x1A00, 0, 0), (0x1A00, 1, 0x20020020)],
            Abort.NOT_MAPPABLE,
        ),
        (
            [(0x1800, 1, PDO_NOT_VALID | 0x185), (0x1A00, 0, 0), (0x1A00, 1, 0x60000110)],
            Abort.NOT_MAPPABLE,
        ),
        # 3 x 32 bit > 64 bit, validated at the sub 0 write
        (
            [
                (0x1800, 1, PDO_NOT_VALID | 0x185),
                (0x1A00, 0, 0),
                (0x1A00, 1, 0x60000120),
                (0x1A00, 2, 0x60000220),
                (0x1A00, 3, 0x60000120),
                (0x1A00, 0, 3),
            ],
            Abort.PDO_LENGTH,
        ),
        ([(0x1800, 1, PDO_NOT_VALID | 0x185), (0x1A00, 0, 9)], Abort.PDO_LENGTH),
        # COB-ID: other CAN-ID while valid; reserved bits; inhibit and SYNC start only while not valid
        ([(0x1800, 1, 0x186)], Abort.VALUE),
        ([(0x1800, 1, PDO_NOT_VALID | 0x00010185)], Abort.VALUE),
        ([(0x1800, 3, 10)], Abort.VALUE),
        ([(0x1800, 6, 3)], Abort.VALUE),
        ([(0x1800, 2, 241)], Abort.VALUE),
    ],
)
def test_pdo_parameter_rules(
    probe_bench: tuple[Bench, Probe, canopen.RemoteNode],
    writes: list[tuple[int, int, int]],
    code: int,
) -> None:
    _, _, node = probe_bench
    sizes = {0x1800: {1: 4, 2: 1, 3: 2, 5: 2, 6: 1}, 0x1A00: {0: 1}}
    *ok, (idx, sub, value) = writes
    for i, s, v in ok:
        n = sizes.get(i, {}).get(s, 4)
        node.sdo.download(i, s, v.to_bytes(n, "little"))
    n = sizes.get(idx, {}).get(sub, 4)
    with pytest.raises(SdoAbortedError) as e:
        node.sdo.download(idx, sub, value.to_bytes(n, "little"))
    assert e.value.code == code


def test_default_mapping_read_by_canopen(
    probe_bench: tuple[Bench, Probe, canopen.RemoteNode],
) -> None:
    _, _, node = probe_bench
    node.tpdo.read()
    tp1, tp2 = node.tpdo[1], node.tpdo[2]
    assert tp1.cob_id == 0x185 and tp1.enabled and tp1.trans_type == 255
    assert [(v.index, v.subindex, v.length) for v in tp1.map] == [(0x6000, 1, 32)]
    assert not tp2.enabled and tp2.map == []


def test_sync_type1_samples_at_sync_time(
    probe_bench: tuple[Bench, Probe, canopen.RemoteNode],
) -> None:
    b, probe, node = probe_bench
    tp = node.tpdo[1]
    tp.read()
    tp.add_variable(0x6000, 2)  # x, then the constant 7
    tp.trans_type = 1
    tp.save()
    node.nmt.state = "OPERATIONAL"
    start = b.rec.mark()
    windows = []
    for _ in range(8):
        before = time.time()
        b.net.sync.transmit()  # DLC 0 (0x1019 = 0)
        after = time.time()
        windows.append((before, after))
    frames = b.rec.wait(0x185, n=8, since=start)
    b.barrier(node)
    assert len(b.rec.of(0x185, since=start)) == 8  # one TPDO per SYNC, none extra
    for (before, after), f in zip(windows, frames, strict=True):
        assert f.dlc == 8
        x_us, const = struct.unpack("<ii", f.data)
        t_sample = b.t0 + x_us * 1e-6
        # the SYNC's bus stamp lies in [before, after]; the value is rounded to 1 µs
        assert before - 1e-6 <= t_sample <= after + 1e-6
        assert const == 7
    assert probe.stats.tpdo_sent == 8 and probe.stats.dropped_late == 0
    assert b.ns.sync_samples == 8  # one plant sample per SYNC


def test_sync_length_checked_against_1019(
    probe_bench: tuple[Bench, Probe, canopen.RemoteNode],
) -> None:
    b, probe, node = probe_bench
    to_sync_type(node)
    node.nmt.state = "OPERATIONAL"
    start = b.rec.mark()
    b.net.sync.transmit(3)  # DLC 1 while 0x1019 = 0
    err = node.emcy.wait(0x8240, timeout=1.0)
    assert err is not None and err.register & 0x11 == 0x11  # generic + communication
    b.barrier(node)
    assert b.rec.of(0x185, since=start) == []  # no PDO for that SYNC
    node.sdo[0x1019].raw = 4  # counter 1..4
    start = b.rec.mark()
    for k in (1, 2, 3):
        b.net.sync.transmit(k)
    b.rec.wait(0x185, n=3, since=start)
    assert node.emcy.log[-1].code == 0x0000  # condition reset by a good SYNC
    start = b.rec.mark()
    b.net.sync.transmit()  # DLC 0 now wrong
    assert node.emcy.wait(0x8240, timeout=1.0) is not None
    b.barrier(node)
    assert b.rec.of(0x185, since=start) == []
    assert probe.stats.sync_errors == 2


def sends_per_sync(
    b: Bench, node: canopen.RemoteNode, cob_id: int, counters: Sequence[int | None]
) -> list[bool]:
    """Send one SYNC per counter (None: DLC 0) and say after which a TPDO came."""
    out = []
    for c in counters:
        start = b.rec.mark()
        b.net.sync.transmit(c)
        b.barrier(node)
        out.append(bool(b.rec.of(cob_id, since=start)))
    return out


def test_every_nth_sync(probe_bench: tuple[Bench, Probe, canopen.RemoteNode]) -> None:
    b, _, node = probe_bench
    to_sync_type(node, ttype=3)
    node.nmt.state = "OPERATIONAL"
    # counted from when the node became OPERATIONAL: the 3rd, 6th, 9th SYNC
    assert sends_per_sync(b, node, 0x185, [None] * 9) == [False, False, True] * 3


def test_sync_start_value(probe_bench: tuple[Bench, Probe, canopen.RemoteNode]) -> None:
    b, _, node = probe_bench
    node.sdo[0x1019].raw = 8
    tp = node.tpdo[1]
    tp.read()
    tp.trans_type = 2
    tp.sync_start_value = 5
    tp.save()
    node.nmt.state = "OPERATIONAL"
    counters = [1, 2, 3, 4, 5, 6, 7, 8, 1, 2]
    got = sends_per_sync(b, node, 0x185, counters)
    # first on the SYNC whose counter is 5, then every 2nd
    assert [c for c, g in zip(counters, got, strict=True) if g] == [5, 7, 1]


def test_acyclic_sync_type0_sends_on_change(bench_factory: Callable[..., Bench]) -> None:
    level = {"x": 5.0}
    probe = Probe()
    b = bench_factory([probe], lambda t: dict(level), start=False)
    node = b.add(PROBE_ID, probe_od())
    b.start()
    to_sync_type(node, ttype=0)
    node.nmt.state = "OPERATIONAL"
    assert sends_per_sync(b, node, 0x185, [None, None]) == [True, False]
    level["x"] = 6.0
    assert sends_per_sync(b, node, 0x185, [None, None]) == [True, False]


def test_tpdo_only_in_operational_and_sdo_silent_in_stopped(
    probe_bench: tuple[Bench, Probe, canopen.RemoteNode],
) -> None:
    b, _, node = probe_bench
    to_sync_type(node)
    assert sends_per_sync(b, node, 0x185, [None]) == [False]  # PRE-OPERATIONAL
    node.nmt.state = "OPERATIONAL"
    assert sends_per_sync(b, node, 0x185, [None]) == [True]
    node.nmt.state = "STOPPED"
    node.sdo.RESPONSE_TIMEOUT = 0.1
    start = b.rec.mark()
    b.net.sync.transmit()
    with pytest.raises(SdoCommunicationError):
        node.sdo.upload(0x1000, 0)
    assert b.rec.of(0x185, since=start) == [] and b.rec.of(0x585, since=start) == []
    node.nmt.state = "PRE-OPERATIONAL"
    assert node.sdo[0x1000].raw == 0x000F0191


def test_heartbeat_write_takes_effect_and_follows_nmt(
    probe_bench: tuple[Bench, Probe, canopen.RemoteNode],
) -> None:
    b, _, node = probe_bench
    hb = 0x700 + PROBE_ID
    time.sleep(0.15)
    assert b.rec.of(hb)[1:] == []  # 0x1017 = 0: only the boot-up
    start = b.rec.mark()
    node.sdo[0x1017].raw = 20
    frames = b.rec.wait(hb, n=4, since=start, timeout=1.0)
    assert {bytes(f.data) for f in frames} == {b"\x7f"}
    # 4 heartbeats span 3 periods of 20 ms (first one at once); the timer thread's wake-up
    # jitter is well below a period
    span = frames[3].timestamp - frames[0].timestamp
    assert 0.045 < span < 0.09
    node.nmt.state = "OPERATIONAL"
    node.nmt.wait_for_heartbeat(timeout=1.0)
    assert node.nmt.state == "OPERATIONAL"
    start = b.rec.mark()
    node.nmt.state = "STOPPED"
    assert bytes(b.rec.wait(hb, since=start)[0].data) == b"\x04"


def test_heartbeats_go_out_with_the_syncs_when_the_timer_thread_cannot_serve_them(
    bench_factory: Callable[..., Bench], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The nodes' timers are served after every SYNC by the thread carrying it too: a timer
    thread kept from the node set's lock (SYNCs carried back to back by a starved bench) delays
    no heartbeat. Here the timer thread does nothing at all: the heartbeats come with the
    SYNCs, one per period."""
    monkeypatch.setattr(NodeSet, "_run", lambda self: None)
    probe = Probe()
    b = bench_factory([probe], microseconds, start=False)
    node = b.add(PROBE_ID, probe_od())
    b.start()
    node.sdo[0x1017].raw = 20  # ms
    start = b.rec.mark()
    for _ in range(10):  # each SYNC more than a period after the one before: a heartbeat due
        b.net.sync.transmit()
        time.sleep(0.025)  # (a loaded machine only makes the gaps longer)
    b.barrier(node)
    beats = b.rec.of(0x700 + PROBE_ID, since=start)
    # one per SYNC carried (the first SYNC may come before the first one is due): no wall-time
    # bound, so a loaded machine cannot miss it
    assert len(beats) >= 9, len(beats)
    assert {bytes(f.data) for f in beats} == {b"\x7f"}


def test_reset_node_restores_stored_values_and_load(
    probe_bench: tuple[Bench, Probe, canopen.RemoteNode],
) -> None:
    b, _, node = probe_bench
    hb = 0x700 + PROBE_ID
    node.sdo[0x1017].raw = 30
    node.sdo[0x2000].raw = "stored label"
    node.store()  # `save` to 0x1010:01
    node.sdo[0x1017].raw = 0
    node.sdo[0x2000].raw = "volatile"
    start = b.rec.mark()
    node.nmt.state = "RESET"
    frames = b.rec.wait(hb, n=3, since=start)
    assert [bytes(f.data) for f in frames] == [b"\x00", b"\x7f", b"\x7f"]
    # the stored 30 ms (the timer keeps its schedule: on a busy machine one late beat shortens
    # the next gap and lengthens its own)
    assert 0.015 < frames[2].timestamp - frames[1].timestamp < 0.2
    assert node.sdo[0x2000].raw == "stored label"
    assert node.sdo[0x1010][1].raw == 1 and node.sdo[0x1011][1].raw == 1
    node.restore()  # `load`: defaults after the next reset
    assert node.sdo[0x1017].raw == 30  # not yet
    start = b.rec.mark()
    node.nmt.state = "RESET"
    b.rec.wait(hb, since=start, pred=lambda m: bytes(m.data) == b"\x00")
    assert node.sdo[0x1017].raw == 0
    assert node.sdo[0x2000].raw == "factory label"


def test_reset_communication_keeps_application_values(
    probe_bench: tuple[Bench, Probe, canopen.RemoteNode],
) -> None:
    b, _, node = probe_bench
    node.sdo[0x1017].raw = 25
    node.sdo[0x2000].raw = "kept"
    to_sync_type(node)
    start = b.rec.mark()
    node.nmt.state = "RESET COMMUNICATION"
    b.rec.wait(0x700 + PROBE_ID, since=start, pred=lambda m: bytes(m.data) == b"\x00")
    assert node.sdo[0x1017].raw == 0
    assert node.sdo[0x1800][2].raw == 255
    assert node.sdo[0x2000].raw == "kept"


def test_event_timer_and_inhibit(probe_bench: tuple[Bench, Probe, canopen.RemoteNode]) -> None:
    b, _, node = probe_bench
    tp = node.tpdo[1]
    tp.read()
    tp.event_timer = 5
    tp.save()
    node.nmt.state = "OPERATIONAL"
    frames = b.rec.wait(0x185, n=20, timeout=2.0)
    gaps = sorted(b2.timestamp - a.timestamp for a, b2 in pairwise(frames))
    # median period 5 ms; a wall-clock timer thread on a loaded 2-core machine wakes late at
    # times (absolute schedule, so the median stays near 5 ms): 3-8 ms says 'the 5 ms timer'
    assert 0.003 < gaps[len(gaps) // 2] < 0.008
    node.nmt.state = "PRE-OPERATIONAL"
    tp.event_timer = 1
    tp.inhibit_time = 100  # 10 ms
    tp.save()
    start = b.rec.mark()
    node.nmt.state = "OPERATIONAL"
    frames = b.rec.wait(0x185, n=8, since=start, timeout=2.0)
    gaps = [b2.timestamp - a.timestamp for a, b2 in pairwise(frames)]
    assert min(gaps) >= 0.0095  # never inside the inhibit time
    assert sorted(gaps)[len(gaps) // 2] < 0.013


def test_emcy_injection_inhibit_and_error_history(
    probe_bench: tuple[Bench, Probe, canopen.RemoteNode],
) -> None:
    b, probe, node = probe_bench
    node.sdo[0x1015].raw = 500  # 50 ms
    probe.emcy(0x1234, 0x81, b"\x01\x02")
    probe.emcy(0x4321, 0x81, b"")
    first = node.emcy.wait(0x1234, timeout=1.0)
    second = node.emcy.wait(0x4321, timeout=1.0)
    assert first is not None and first.register == 0x81 and first.data == b"\x01\x02\x00\x00\x00"
    assert second is not None and second.timestamp - first.timestamp >= 0.045
    frames = b.rec.of(0x85)
    assert all(f.dlc == 8 for f in frames)
    assert node.sdo[0x1001].raw == 0x81
    assert node.sdo[0x1003][0].raw == 2 and node.sdo[0x1003][1].raw == 0x4321
    node.sdo[0x1003][0].raw = 0
    assert node.sdo[0x1003][0].raw == 0


def test_silence_stick_bad_frames(bench_factory: Callable[..., Bench]) -> None:
    level = {"x": 1.0}
    probe = Probe(heartbeat_ms=10)
    b = bench_factory([probe], lambda t: dict(level), start=False)
    node = b.add(PROBE_ID, probe_od())
    b.start()
    to_sync_type(node)
    node.nmt.state = "OPERATIONAL"
    probe.stick()
    payloads = []
    for v in (2.0, 3.0, 4.0):
        level["x"] = v
        start = b.rec.mark()
        b.net.sync.transmit()
        payloads.append(bytes(b.rec.wait(0x185, since=start)[0].data))
    assert payloads == [struct.pack("<i", 2)] * 3  # the payload when stuck
    probe.resume()
    probe.bad_frames(3)
    start = b.rec.mark()
    b.net.sync.transmit()
    assert b.rec.wait(0x185, since=start)[0].dlc == 3
    probe.silence()
    time.sleep(0.03)  # frames already on the bus drain
    start = b.rec.mark()
    b.net.sync.transmit()
    node.sdo.RESPONSE_TIMEOUT = 0.1
    with pytest.raises(SdoCommunicationError):
        node.sdo.upload(0x1000, 0)
    time.sleep(0.05)  # 5 heartbeat periods
    assert [
        m for m in b.rec.frames[start:] if m.arbitration_id != 0x605 and m.arbitration_id != 0x80
    ] == []
    probe.resume()
    b.rec.wait(0x705, since=start)
    start = b.rec.mark()
    b.net.sync.transmit()
    assert b.rec.wait(0x185, since=start)[0].dlc == 4


class StubWire:
    """A wire that knows how many SYNCs the bus has carried (as the hub does)."""

    def __init__(self) -> None:
        self.bus_syncs = 0
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message, *, unless_sync_after: int | None = None) -> bool:
        if unless_sync_after is not None and self.bus_syncs > unless_sync_after:
            return False
        self.sent.append(msg)
        return True


#: the rig time's origin: each test's start (the `microseconds` sampler's INTEGER32 holds
#: 2147 s of it; since this module's import it overflowed when a slow suite (37 min beside two
#: spinners) reached these tests after 35.8 min, and every TPDO was a sample error)
_T0 = [time.time()]


@pytest.fixture(autouse=True)
def _rig_time_from_the_tests_start() -> None:
    _T0[0] = time.time()


def since_start(msg: can.Message) -> float:
    """Rig time [s] of a frame: its bus stamp since this test began."""
    return msg.timestamp - _T0[0]


def std(cob_id: int, data: bytes = b"", timestamp: float | None = None) -> can.Message:
    return can.Message(
        arbitration_id=cob_id,
        data=data,
        is_extended_id=False,
        timestamp=time.time() if timestamp is None else timestamp,
    )


def test_late_reply_dropped_and_counted() -> None:
    wire = StubWire()
    probe = Probe(tpdo1=TpdoDefault(cob_id=0x185, transmission_type=1, mapping=(0x60000120,)))
    with NodeSet(wire, [probe], microseconds, since_start) as ns:
        ns.start()
        ns.on_frame(std(0x000, b"\x01\x00"), 0)
        wire.bus_syncs = 1
        ns.on_frame(std(0x080), 1)
        assert [m.arbitration_id for m in wire.sent][-1] == 0x185
        wire.bus_syncs = 3  # SYNC 3 already on the bus ...
        ns.on_frame(std(0x080), 2)  # ... when SYNC 2 is answered
        assert [m.arbitration_id for m in wire.sent][-1] == 0x185 and len(
            [m for m in wire.sent if m.arbitration_id == 0x185]
        ) == 1
        stats = ns.stats()["probe"]
        assert stats.tpdo_sent == 1 and stats.dropped_late == 1


def test_sync_window_drops_a_slow_reply() -> None:
    wire = StubWire()
    probe = Probe(tpdo1=TpdoDefault(cob_id=0x185, transmission_type=1, mapping=(0x60000120,)))
    with NodeSet(wire, [probe], microseconds, since_start) as ns:
        ns.start()
        ns.on_frame(std(0x000, b"\x01\x00"), 0)
        probe.od[(0x1007, 0)].value = 1000  # 1 ms window
        ns.on_frame(std(0x080, timestamp=time.time() - 0.005), 1)  # received 5 ms ago
        ns.on_frame(std(0x080), 2)
        s = ns.stats()["probe"]
        assert s.dropped_window == 1 and s.tpdo_sent == 1


def test_node_set_routing_and_lookup() -> None:
    wire = StubWire()
    a, c = Probe(0x05), Probe(0x06)
    c.name = "other"
    with NodeSet(wire, [a, c], microseconds, since_start) as ns:
        assert ns.node(0x06) is c and ns["probe"] is a and ns["x"] is a
        ns.start()
        ids = [m.arbitration_id for m in wire.sent]
        assert ids == [0x705, 0x706]  # boot-ups
        ns.on_frame(std(0x000, b"\x01\x06"), 0)  # start node 6 only
        assert a.state.name == "PRE_OPERATIONAL" and c.state.name == "OPERATIONAL"
        ns.on_frame(std(0x606, b"\x40\x00\x10\x00\x00\x00\x00\x00"), 0)
        assert wire.sent[-1].arbitration_id == 0x586 and wire.sent[-1].data[0] == 0x43
    with pytest.raises(ValueError):
        NodeSet(wire, [Probe(0x05), Probe(0x05)], microseconds, since_start)


def test_from_canopen_od() -> None:
    od = ObjectDictionary.from_canopen(probe_od())
    e = od[(0x6000, 1)]
    assert isinstance(e, OdEntry) and e.dtype is DataType.INTEGER32 and e.pdo_mappable
    assert od[(0x2001, 0)].access is Access.WO


@pytest.mark.parametrize("given", ["hub", "factory"])
def test_canhub_if_present(given: str) -> None:
    """Over the hub (drivers/canopen/sim/hub.py), which counts SYNCs when it carries them: replies to
    SYNCs overtaken by a newer one are refused and counted, never delivered late. The node set
    is given the hub itself, or a function attaching its port."""
    canhub = pytest.importorskip("drivers.canopen.sim.hub")
    hub_bus = pytest.importorskip("drivers.canopen.sim.hub_bus")
    hub = canhub.CanHub()
    probe = Probe(tpdo1=TpdoDefault(cob_id=0x185, transmission_type=1, mapping=(0x60000120,)))
    wire = hub if given == "hub" else (lambda sink: hub.attach("sim", sink))
    ns = NodeSet(wire, [probe], microseconds, since_start, port_name="sim")
    bus = hub_bus.HubBus(hub)
    try:
        ns.start()
        net = canopen.Network(bus)
        net.NOTIFIER_CYCLE = 0.05
        net.connect()
        try:
            node = net.add_node(PROBE_ID, probe_od())
            assert node.sdo[0x1000].raw == 0x000F0191
            got: list[bytes] = []
            net.subscribe(0x185, lambda cid, data, ts: got.append(bytes(data)))
            node.nmt.state = "OPERATIONAL"
            for _ in range(3):  # one at a time: all answered
                net.sync.transmit()
                node.sdo.upload(0x1000, 0)  # barrier
            assert len(got) == 3
            for _ in range(20):  # back to back: some overtaken
                net.sync.transmit()
            node.sdo.upload(0x1000, 0)
            s = ns.stats()["probe"]
            assert s.tpdo_sent + s.dropped_late == 23
            assert len(got) == s.tpdo_sent
            assert hub.stats()["ports"]["sim"]["dropped_by_window"] == s.dropped_late
        finally:
            net.disconnect()
    finally:
        ns.close()
        hub.close()


def test_an_octet_string_entry_encodes_bytes_only():
    entry = OdEntry(0x2000, 0, "blob", DataType.OCTET_STRING, Access.RW, b"\x01\x02")
    assert entry.encode() == b"\x01\x02"
    assert entry.encode(bytearray(b"\x03")) == b"\x03"
    with pytest.raises(TypeError, match="0x2000:00"):
        entry.encode(3)  # bytes(3) would be three zero bytes on the wire
