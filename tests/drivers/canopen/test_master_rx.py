"""drivers/canopen/master_rx.py on its own (issue 30): the master's receive path is a part given the
state it writes (a SYNC record, the per-node tracks) and the SYNC producer as a ``SyncSide``; here
its callbacks are called by hand as canopen's receive thread would call them, no bus and no
CanMaster."""

from __future__ import annotations

import math
import struct
import time

import numpy as np

from drivers.canopen.master_rx import MasterReceive
from drivers.canopen.master_types import FLAGGED, OK, _Track
from drivers.canopen.sensor_types import EmcyEvent
from drivers.canopen.sync import SyncRecord, TimeBase
from drivers.core.clock import WallClock


class _Producer:
    """A SyncSide: records the replies the receive path reports."""

    period_s = 1e-3
    answered_k = -1

    def __init__(self) -> None:
        self.replies: list[tuple[int, str]] = []

    def sent_time(self, j: int) -> float | None:
        return None

    def replied(self, k: int, key: str) -> None:
        self.replies.append((k, key))


class _Sensor:
    """A SyncSensor's receive-side members: a 2-byte INT16 TPDO in 0.5 Pa counts."""

    KIND = "test sensor"
    name, node_id, channels = "p_x", 0x11, (("p_x", "Pa"),)
    payload_bytes, stuck_limit, cob_id, heartbeat_ms = 2, None, 0x191, 100

    def decode(self, data: bytes) -> tuple[float, ...]:
        return (struct.unpack("<h", data)[0] * 0.5,)

    def reported(self, data: bytes) -> tuple[float, ...]:
        return self.decode(data)

    def on_emcy(self, code: int, register: int, data: bytes) -> EmcyEvent:
        return EmcyEvent(
            self.node_id, code, register, data, "test", "clear" if not code else "flag"
        )


def _part(capacity: int = 16) -> tuple[MasterReceive, _Track, _Producer]:
    clock, sensor, producer = WallClock(), _Sensor(), _Producer()
    track = _Track(
        sensor,  # type: ignore[arg-type]  # the receive path's members of SyncSensor only
        np.full(capacity, -1, np.int64),
        np.full((capacity, 1), np.nan),
        np.zeros(capacity, np.int8),
    )
    rx = MasterReceive(
        clock, producer, TimeBase(clock), SyncRecord(capacity), {"p_x": track}, grace_s=0.0
    )
    return rx, track, producer


def test_frames_fed_by_hand_become_blocks_at_their_sync_times():
    rx, track, producer = _part()
    cb = rx.pdo_cb(track)
    t0 = time.time()  # stamps on the host's wall clock (timebase 'host')
    for k, counts in enumerate((10, -4, 7)):
        rx.sync_cb(0x80, bytearray(), t0 + k * 1e-3)
        cb(0x191, bytearray(struct.pack("<h", counts)), t0 + k * 1e-3 + 2e-4)
    rx.sync_cb(0x80, bytearray(), t0 + 3e-3)  # SYNC 3, not answered (yet)
    (block,) = rx.read_blocks()
    # in real time nobody waits for replies: the producer is not told (the virtual clock's
    # lock-step is: test_replies_are_reported_to_the_producer_on_a_virtual_clock_only)
    assert rx.k == 3 and producer.replies == []
    assert block.channel == "p_x" and block.units == "Pa"
    assert block.value[:3].tolist() == [5.0, -2.0, 3.5] and block.valid.tolist()[:3] == [True] * 3
    assert not block.valid[3] and math.isnan(block.value[3])
    # the SYNC times as the timebase maps the stamps: 1 ms apart as stamped (1e-6 s: a float64
    # holds a wall-clock stamp of ~1.8e9 s to 2.4e-7 s, and each is added to twice)
    assert np.allclose(np.diff(block.t_s), 1e-3, rtol=0, atol=1e-6)
    assert track.received == 3 and track.missing == 1 and rx.bus_on_time == 4


def test_emcy_flags_until_its_reset_and_heartbeats_are_waited_for():
    rx, track, _ = _part()
    cb = rx.pdo_cb(track)
    emcy = rx.emcy_cb(track)
    frame = bytearray(struct.pack("<h", 2))
    rx.sync_cb(0x80, bytearray(), 1.0)
    emcy(0x91, bytearray(b"\x00\xff\x01\x00\x00\x00\x00\x00"), 1.0001)  # code 0xFF00: flags
    cb(0x191, frame, 1.0002)
    assert track.flag[0] == FLAGGED and track.flagged_by == 0xFF00
    rx.sync_cb(0x80, bytearray(), 1.001)
    emcy(0x91, bytearray(8), 1.0011)  # 0x0000: error reset
    cb(0x191, frame, 1.0012)
    assert track.flag[1] == OK and track.flagged_by is None
    assert [e.effect for e in rx.take_events()] == ["flag", "clear"] and rx.take_events() == []
    assert rx.wait_heartbeats(lambda tr: tr.hb_state == 5, timeout_s=0.01) == [track]
    rx.heartbeat_cb(track)(5)
    assert rx.wait_heartbeats(lambda tr: tr.hb_state == 5, timeout_s=5.0) == []


def test_sync_lateness_goes_to_its_bin():
    """The bus's lateness histogram (bins from 0, 0.1, 0.2, 0.5, 1, 2, 5, 10 ms; a SYNC is
    less than a period late for the slot it takes). Lateness values sit well inside their bins
    (no rounding question): 0 (the origin, twice), 0.15, 0.49 and 0.88 ms; one slot passed over."""
    rx, _, _ = _part()
    q = rx.sync.period_s  # 1 ms
    t0 = 1_000_000.0
    for stamp in (t0, t0 + q, t0 + 2 * q + 0.15e-3, t0 + 3 * q + 0.49e-3, t0 + 5 * q + 0.88e-3):
        rx.sync_cb(0x80, bytearray(), stamp)
    assert rx.late_hist.tolist() == [2, 1, 1, 1, 0, 0, 0, 0]
    assert rx.slots_missed == 1 and rx.bus_on_time == 4  # (on time: within half a period)


def test_replies_are_reported_to_the_producer_on_a_virtual_clock_only():
    """The virtual clock's lock-step waits for every node's reply to a SYNC, so each TPDO (a bad
    one too) is reported to the producer; on the wall clock nothing waits and none is."""
    from drivers.core.clock import VirtualClock

    for clock, want in ((VirtualClock(), [(0, "p_x"), (1, "p_x")]), (WallClock(), [])):
        rx, track, producer = _part()
        rx.clock = clock  # (before the callback is made: it looks once)
        cb = rx.pdo_cb(track)
        for data in (struct.pack("<h", 3), b"\x01"):  # a good frame, a bad DLC
            rx.sync_cb(0x80, bytearray(), time.time())
            cb(0x191, bytearray(data), time.time())
        assert producer.replies == want, clock
        assert track.received == 2 and track.bad_frames == 1
