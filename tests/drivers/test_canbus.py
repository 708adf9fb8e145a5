"""Bus load, the SYNC log and the SYNC master (drivers/canbus.py)."""
from __future__ import annotations

import itertools
import time

import canopen
import numpy as np
import pytest

from drivers.canbus import (BusLoadError, CanMaster, SyncLog, SyncMaster, bus_load, check_bus_load,
                            frame_bits, open_network, rig_frames)
from drivers.canopen_sensors import rig_sensors
from drivers.clock import VirtualClock, WallClock

_chan = itertools.count()


def channel() -> str:
    return f"test-canbus-{next(_chan)}"


# ------------------------------------------------------------------------------ bus load
def test_frame_bits_closed_form():
    # 34 + 8n stuffable bits, 13 fixed, floor((33 + 8n)/4) worst-case stuff bits = 55 + 10 n
    for n in range(9):
        assert frame_bits(n) == 55 + 10 * n
    assert frame_bits(8) == 135                     # the textbook worst case for 8 bytes
    with pytest.raises(ValueError):
        frame_bits(9)


def test_bus_load_closed_form():
    rate, nodes_f32, pos = 1000.0, 4, 1
    frames = [(rate, 1)] + [(rate, 4)] * nodes_f32 + [(rate, 6)] * pos + [(10.0, 1)] * 5
    expected = (rate * (65 + 4 * 95 + 115) + 5 * 10.0 * 65) / 1e6
    assert bus_load(1_000_000, frames) == pytest.approx(expected, rel=1e-12)
    assert bus_load(1_000_000, frames) == pytest.approx(0.56325)
    assert rig_frames(rate, [4, 4, 4, 4, 6], [0.1] * 5) == frames
    assert bus_load(500_000, []) == 0.0


def test_bus_load_refused_above_80_percent_with_what_to_change():
    # 5 nodes at 2 kHz on 1 Mbit/s: 2000 * 560 bits + heartbeats = 112.3 %
    with pytest.raises(BusLoadError) as e:
        check_bus_load(1_000_000, 2000.0, [4, 4, 4, 4, 6], [0.1] * 5)
    msg = str(e.value)
    assert e.value.load == pytest.approx((2000 * 560 + 3250) / 1e6)
    assert "112.3%" in msg and "80%" in msg
    assert "SYNC rate to at most 1422 Hz" in msg          # (0.8e6 - 3250) / 560 = 1422.8
    assert "bitrate" in msg
    # just below the limit passes and returns the load
    assert check_bus_load(1_000_000, 1422.0, [4, 4, 4, 4, 6], [0.1] * 5) < 0.8
    # the same rig on 500 kbit/s at 1 kHz: 112.6 %
    with pytest.raises(BusLoadError):
        check_bus_load(500_000, 1000.0, [4, 4, 4, 4, 6], [0.1] * 5)


def test_connect_refuses_overload_before_touching_the_bus():
    net = canopen.Network()                       # not even connected: the check comes first
    master = CanMaster(net, WallClock(), rig_sensors(net), sync_rate_hz=2000.0)
    with pytest.raises(BusLoadError, match="exceeds the 80% limit"):
        master.connect()


# ------------------------------------------------------------------------------ SYNC log
def test_sync_log_counter_and_wall_lookup():
    log = SyncLog(capacity=256, counter_overflow=240)
    for k in range(600):
        log.record(k, 0.001 * k, 100.0 + 0.001 * k)
    assert log.counter(0) == 1 and log.counter(239) == 240 and log.counter(240) == 1
    assert log.k_of_counter(log.counter(599)) == 599
    assert log.k_of_counter(log.counter(598)) == 598
    assert log.k_at_wall(100.0 + 0.001 * 599 + 1e-6) == 599
    assert log.k_at_wall(100.0 + 0.001 * 598 + 0.0005) == 598
    assert log.k_at_wall(50.0) is None
    ks, t = log.sent(590, 600)
    assert list(ks) == list(range(590, 600)) and np.allclose(t, 0.001 * ks)
    with pytest.raises(KeyError):
        log.time_of(10)                          # overwritten in the ring
    # skipped slots (no SYNC sent) are never a frame's SYNC
    log.record(605, 0.605, 100.605)
    assert log.k_at_wall(100.6035) == 599
    ks, _ = log.sent(598, 606)
    assert list(ks) == [598, 599, 605]


# ------------------------------------------------------------------------------ SYNC master
def _sync_frames(net):
    got = []
    net.subscribe(0x80, lambda cid, data, ts: got.append((bytes(data), ts)))
    return got


def test_sync_master_virtual_clock_times_are_exact():
    ch = channel()
    tx, rx = open_network(ch), open_network(ch)
    try:
        clock = VirtualClock()
        got = _sync_frames(rx)
        sm = SyncMaster(tx, clock, 1000.0)
        sm.start()
        deadline = time.monotonic() + 5
        while sm.sent < 500 and time.monotonic() < deadline:
            time.sleep(0.01)
        sm.stop()
        n = sm.sent
        ks, t = sm.log.sent(0, n)
        assert n >= 500
        np.testing.assert_array_equal(t, sm.t0 + ks * 1e-3)      # t_k = t0 + k T exactly
        assert clock.now() == pytest.approx(t[-1])
        time.sleep(0.05)
        assert len(got) == n
        assert [d[0] for d, _ in got[:3]] == [1, 2, 3]          # CiA 301 counter 1..240
        assert got[240][0][0] == 1
    finally:
        tx.disconnect(), rx.disconnect()


def test_sync_master_catches_up_after_a_stall_without_skipping_or_bursting():
    """A 60 ms stall (here: the SyncLog lock held, as a GIL-starved process would) is made up at
    0.2 T spacing: no slot skipped, every SYNC stamped when it really went out."""
    ch = channel()
    tx = open_network(ch)
    try:
        sm = SyncMaster(tx, WallClock(), 1000.0)
        sm.start()
        time.sleep(0.1)
        with sm.log.lock:
            time.sleep(0.06)
        time.sleep(0.3)
        sm.stop()
        ks, t = sm.log.sent(0, sm.log.latest + 1)
        gaps = np.diff(t)
        assert sm.skipped == 0
        assert np.array_equal(ks, np.arange(ks.size))          # every slot sent, in order
        assert gaps.max() > 0.05                                # the stall is in the stamps ...
        # ... and made up: >= 0.2 T between SYNCs (0.05 ms slack for the clock read in the send)
        assert gaps.min() > 0.15e-3
        late_end = t[-1] - (sm.t0 + ks[-1] * 1e-3)
        assert late_end < 5e-3                                  # caught up well before the end
    finally:
        tx.disconnect()


def test_sync_master_real_time_does_not_drift():
    ch = channel()
    tx, rx = open_network(ch), open_network(ch)
    try:
        clock = WallClock()
        got = _sync_frames(rx)
        sm = SyncMaster(tx, clock, 1000.0)
        sm.start()
        time.sleep(0.6)
        sm.stop()
        ks, t = sm.log.sent(0, sm.log.latest + 1)
        lateness = t - (sm.t0 + ks * 1e-3)
        assert len(ks) >= 400 and sm.skipped < 100
        assert lateness.min() >= 0.0
        # absolute scheduling: no accumulated drift (a relative sleep loop would drift by the
        # sleep overshoot, ~0.1 ms per SYNC, i.e. tens of ms here); the bound on the median holds
        # even when other processes load the machine (a stall is caught up at T/2 spacing)
        assert np.median(lateness) < 0.5e-3
        assert np.median(lateness[-100:]) < 0.5e-3
        assert np.median(np.diff(t)) == pytest.approx(1e-3, abs=0.2e-3)
        time.sleep(0.05)
        assert len(got) == len(ks)
    finally:
        tx.disconnect(), rx.disconnect()
