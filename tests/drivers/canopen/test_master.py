"""Bus load, the SYNC producer and the time base (drivers/canopen/master.py). The master against the
simulated products: tests/drivers/canopen/test_master_on_hub.py."""

from __future__ import annotations

import itertools
import time

import can
import canopen
import numpy as np
import pytest

from drivers.canopen.master import CanMaster
from drivers.canopen.sync import SyncProducer, TimeBase
from drivers.canopen.network import BusLoadError, bus_load, check_bus_load, frame_bits, rig_frames
from drivers.canopen.position import PositionSensor
from drivers.canopen.pressure import PressureTransducer
from drivers.core.clock import VirtualClock, WallClock

_chan = itertools.count()


def channel() -> str:
    return f"test-canbus-{next(_chan)}"


# ------------------------------------------------------------------------------ bus load
def test_frame_bits_closed_form():
    # 34 + 8n stuffable bits, 13 fixed, floor((33 + 8n)/4) worst-case stuff bits = 55 + 10 n
    for n in range(9):
        assert frame_bits(n) == 55 + 10 * n
    assert frame_bits(8) == 135  # the textbook worst case for 8 bytes
    with pytest.raises(ValueError):
        frame_bits(9)


def test_bus_load_closed_form():
    rate, nodes_f32, pos = 1000.0, 4, 1
    frames = [(rate, 1)] + [(rate, 4)] * nodes_f32 + [(rate, 6)] * pos + [(10.0, 1)] * 5
    expected = (rate * (65 + 4 * 95 + 115) + 5 * 10.0 * 65) / 1e6
    assert bus_load(1_000_000, frames) == pytest.approx(expected, rel=1e-12)
    assert bus_load(1_000_000, frames) == pytest.approx(0.56325)
    assert rig_frames(rate, [4, 4, 4, 4, 6], [0.1] * 5, sync_counter=True) == frames
    # without the counter (the default, 0x1019 = 0) the SYNC has no data: 55 bits
    assert rig_frames(rate, [4], [0.1])[0] == (rate, 0)
    assert bus_load(500_000, []) == 0.0


def test_bus_load_refused_above_80_percent_with_what_to_change():
    # 5 nodes at 2 kHz on 1 Mbit/s: 2000 * 560 bits + heartbeats = 112.3 %
    with pytest.raises(BusLoadError) as e:
        check_bus_load(1_000_000, 2000.0, [4, 4, 4, 4, 6], [0.1] * 5, sync_counter=True)
    msg = str(e.value)
    assert e.value.load == pytest.approx((2000 * 560 + 3250) / 1e6)
    assert "112.3%" in msg and "80%" in msg
    assert "SYNC rate to at most 1422 Hz" in msg  # (0.8e6 - 3250) / 560 = 1422.8
    assert "bitrate" in msg
    # just below the limit passes and returns the load
    assert check_bus_load(1_000_000, 1422.0, [4, 4, 4, 4, 6], [0.1] * 5, sync_counter=True) < 0.8
    # the same rig on 500 kbit/s at 1 kHz: 112.6 %
    with pytest.raises(BusLoadError):
        check_bus_load(500_000, 1000.0, [4, 4, 4, 4, 6], [0.1] * 5, sync_counter=True)


def test_connect_refuses_overload_before_touching_the_bus():
    net = canopen.Network()  # not even connected: the check comes first
    sensors = [
        PressureTransducer(net, 0x11 + i, ch)
        for i, ch in enumerate(("p_ch", "p_h", "p_l", "p_acc"))
    ]
    sensors.append(PositionSensor(net, 0x20))
    # 5 nodes at 3 kHz even with 1-byte TPDOs (the least before their mappings are read):
    # 3000 * (55 + 5 * 65) bits = 114 % of 1 Mbit/s
    master = CanMaster(
        net,
        WallClock(),
        sensors,
        sync_bus=can.Bus(interface="virtual", channel=channel()),
        sync_rate_hz=3000.0,
    )
    with pytest.raises(BusLoadError, match="exceeds the 80% limit"):
        master.connect()


# ------------------------------------------------------------------------------ SYNC producer
class _Rx:
    """A second bus on the channel: every SYNC as received (data, stamp)."""

    def __init__(self, ch: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=ch)
        self.got: list[tuple[bytes, float]] = []
        self.notifier = can.Notifier(self.bus, [self._on], timeout=0.05)

    def _on(self, msg: can.Message) -> None:
        if msg.arbitration_id == 0x80:
            self.got.append((bytes(msg.data), msg.timestamp))

    def close(self) -> None:
        self.notifier.stop()
        self.bus.shutdown()


class _StallingBus:
    """A bus whose send blocks once for `stall_s` (as a GIL-starved process would)."""

    def __init__(self, bus: can.BusABC, after: int, stall_s: float) -> None:
        self.bus, self.after, self.stall_s, self.n = bus, after, stall_s, 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.n += 1
        if self.n == self.after:
            time.sleep(self.stall_s)
        self.bus.send(msg)


def test_sync_virtual_clock_is_lock_step_and_exact():
    ch = channel()
    tx, rx = can.Bus(interface="virtual", channel=ch), _Rx(ch)
    try:
        clock = VirtualClock()
        seen: list[float] = []
        sp = SyncProducer(tx, clock, 1000.0, before_sync=seen.append)
        sp.start()
        deadline = time.monotonic() + 5
        while sp.sent < 500 and time.monotonic() < deadline:
            time.sleep(0.01)
        sp.stop()
        n = sp.sent
        assert n >= 500
        t = np.array([sp.sent_time(j) for j in range(n)])
        np.testing.assert_array_equal(t, sp.t0 + np.arange(n) * 1e-3)  # t_k = t0 + k T exactly
        assert seen[:n] == list(t)  # the plant is asked for t_k before SYNC k
        assert clock.now() == pytest.approx(t[-1])
        time.sleep(0.05)
        assert len(rx.got) == n and all(d == b"" for d, _ in rx.got)  # DLC 0: no counter
    finally:
        tx.shutdown(), rx.close()


def test_sync_counter_when_asked():
    ch = channel()
    tx, rx = can.Bus(interface="virtual", channel=ch), _Rx(ch)
    try:
        sp = SyncProducer(tx, VirtualClock(), 1000.0, counter_overflow=240)
        sp.start()
        deadline = time.monotonic() + 5
        while len(rx.got) < 245 and time.monotonic() < deadline:
            time.sleep(0.01)
        sp.stop()
        assert [d[0] for d, _ in rx.got[:3]] == [1, 2, 3]  # CiA 301 counter 1..240
        assert rx.got[240][0][0] == 1
    finally:
        tx.shutdown(), rx.close()
    with pytest.raises(ValueError, match="2..240"):
        SyncProducer(tx, VirtualClock(), counter_overflow=1)


def test_sync_real_time_never_waits_and_does_not_drift():
    ch = channel()
    tx, rx = can.Bus(interface="virtual", channel=ch), _Rx(ch)
    try:
        clock = WallClock()
        # a node that never answers must not slow the SYNC: nobody is waited for in real time
        sp = SyncProducer(tx, clock, 1000.0, present=lambda: {"nobody"})
        sp.expect(["nobody"])
        sp.start()
        time.sleep(0.6)
        sp.stop()
        stamps = np.array([ts for _, ts in rx.got])
        t0_wall = stamps[0]
        k = np.arange(stamps.size)
        lateness = (stamps - t0_wall) - k * 1e-3
        assert sp.sent >= 400 and sp.skipped < 100 and sp.reply_timeouts == 0
        # absolute scheduling: no accumulated drift (a relative sleep loop would drift by the
        # sleep overshoot, ~0.1 ms per SYNC, i.e. tens of ms here); a median holds even when
        # other processes load the machine (a stall is caught up at 0.2 T spacing)
        assert np.median(lateness[-100:]) < 0.5e-3 + max(0.0, lateness[0])
        assert np.median(np.diff(stamps)) == pytest.approx(1e-3, abs=0.2e-3)
        assert sp.on_time <= sp.sent
    finally:
        tx.shutdown(), rx.close()


def test_sync_catches_up_after_a_stall_without_skipping_or_bursting():
    """A 60 ms stall in the send is made up at 0.2 T spacing: no slot skipped."""
    ch = channel()
    bus = can.Bus(interface="virtual", channel=ch)
    rx = _Rx(ch)
    try:
        sp = SyncProducer(_StallingBus(bus, after=100, stall_s=0.06), WallClock(), 1000.0)
        sp.start()
        time.sleep(0.4)
        sp.stop()
        stamps = np.array([ts for _, ts in rx.got])
        gaps = np.diff(stamps)
        assert sp.skipped == 0
        assert gaps.max() > 0.05  # the stall is in the stamps ...
        # ... and made up at >= 0.2 T between SYNCs (0.05 ms slack for the clock read and the
        # virtual bus's own stamping)
        assert gaps.min() > 0.15e-3
        assert sp.on_time < sp.sent  # the caught-up SYNCs were late
    finally:
        bus.shutdown(), rx.close()


def test_sync_skips_slots_after_a_long_stall():
    ch = channel()
    bus = can.Bus(interface="virtual", channel=ch)
    rx = _Rx(ch)
    try:
        sp = SyncProducer(_StallingBus(bus, after=20, stall_s=0.4), WallClock(), 1000.0)
        sp.start()
        time.sleep(0.6)
        sp.stop()
        # a 0.4 s stall is longer than max_late_s (0.25 s): ~400 slots are skipped, not crowded in
        assert 300 <= sp.skipped <= 450 and sp.skips
        gaps = np.diff([ts for _, ts in rx.got])
        # one 0.4 s gap, then the period again: no second gap near it (0.2 s leaves a busy
        # machine's late wake-ups room)
        assert np.sort(gaps)[-2] < 0.2
    finally:
        bus.shutdown(), rx.close()


def test_sync_periodic_timer_uses_python_can_send_periodic():
    ch = channel()
    tx, rx = can.Bus(interface="virtual", channel=ch), _Rx(ch)
    try:
        sp = SyncProducer(tx, WallClock(), 500.0, timer="periodic")
        sp.start()
        time.sleep(0.3)
        sp.stop()
        time.sleep(0.05)  # (a frame in the notifier)
        n = len(rx.got)
        time.sleep(0.1)
        assert len(rx.got) == n  # stopped
        # python-can's periodic task on the virtual bus (a thread): about 150 in 0.3 s at 500 Hz;
        # a loaded machine may delay its thread, so only a third is required
        assert n >= 50 and all(d == b"" for d, _ in rx.got)
    finally:
        tx.shutdown(), rx.close()
    with pytest.raises(ValueError, match="periodic"):
        SyncProducer(tx, VirtualClock(), timer="periodic")


# ------------------------------------------------------------------------------ time base
def test_timebase_host_and_estimated_offsets():
    clock = WallClock()
    host = TimeBase(clock, "host")
    now = time.time()
    assert host.rig_time(now) == pytest.approx(clock.now(), abs=2e-3)
    # an adapter clock 1000 s behind the host's, frames seen 50..500 us after their stamp
    est = TimeBase(clock, "estimate")
    for delay in (500e-6, 50e-6, 200e-6):
        est.observe(time.time() - 1000.0 - delay)
    assert est.offset_s == pytest.approx(1000.0 + 50e-6, abs=1e-4)  # the smallest delay wins
    assert est.rig_time(time.time() - 1000.0) == pytest.approx(clock.now(), abs=2e-3)
    with pytest.raises(ValueError):
        TimeBase(clock, "boot")


# ------------------------------------------------------------------------------ heartbeat
@pytest.mark.parametrize("consumer_s, lost", [(None, True), (1.0, False)])
def test_heartbeat_consumer_time_default_3x_producer_or_as_set(consumer_s, lost):
    """A heartbeat 0.5 s old: lost at the default consumer time (3 x 100 ms), not at 1 s."""
    net = canopen.Network()
    sync_bus = can.Bus(interface="virtual", channel=channel())
    try:
        sensor = PressureTransducer(net, 0x11, "p_ch", heartbeat_ms=100)
        master = CanMaster(
            net, WallClock(), [sensor], sync_bus=sync_bus, heartbeat_consumer_s=consumer_s
        )
        tr = master._tracks["p_ch"]
        tr.hb_last, tr.hb_state = time.monotonic() - 0.5, 5
        msgs = [e.detail for e in master.faults()]
        want = f"consumer time {0.3 if consumer_s is None else consumer_s:.3f} s"
        assert any("heartbeat lost" in m and want in m for m in msgs) is lost, msgs
        assert ("p_ch" in master._present()) is not lost
    finally:
        sync_bus.shutdown()


@pytest.mark.parametrize("bus_stalled, lost", [(False, True), (True, False)])
def test_a_heartbeat_is_lost_while_the_bus_carries_frames_not_when_all_of_it_stalls(
    bus_stalled, lost, monkeypatch
):
    """A heartbeat 0.5 s old while the SYNC runs: lost when the latest SYNC came just now (the
    node alone is silent); not when the latest SYNC is as old (the whole path stalled: this
    host's receiving, or a starved simulated bench; the rig's sensor timeout judges that)."""
    net = canopen.Network()
    sync_bus = can.Bus(interface="virtual", channel=channel())
    try:
        sensor = PressureTransducer(net, 0x11, "p_ch", heartbeat_ms=100)
        master = CanMaster(net, WallClock(), [sensor], sync_bus=sync_bus)
        monkeypatch.setattr(type(master.sync), "running", property(lambda self: True))
        now = time.monotonic()
        tr = master._tracks["p_ch"]
        tr.hb_last, tr.hb_state = now - 0.5, 5
        master.rx.k, master.rx._k_wall = 10, now - (0.45 if bus_stalled else 0.0)
        msgs = [e.detail for e in master.faults()]
        assert any("heartbeat lost" in m for m in msgs) is lost, msgs
    finally:
        sync_bus.shutdown()


def test_virtual_lock_step_asks_who_is_present_only_while_a_reply_is_missing():
    """On the master's inline bus every reply to a SYNC is in before its send returns: the
    lock-step then does not ask which nodes' heartbeats are current (the master's _present,
    ~2 % of the SYNC thread, issue 29); while one is missing it does, and waits for those."""
    clock = VirtualClock()
    asked: list[int] = []

    class _Answering:  # a bus whose nodes answer inline, as the hub's
        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            for key in replying:
                sp.replied(sp._waiting_k, key)

    def present() -> set[str]:
        asked.append(1)
        return {"a", "b"}

    replying = ["a", "b"]
    sp = SyncProducer(_Answering(), clock, 1000.0, present=present, reply_timeout_s=0.05)
    sp.expect(["a", "b"])
    sp.start()
    try:
        deadline = time.monotonic() + 5
        while sp.sent < 50 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sp.sent >= 50 and asked == [] and sp.reply_timeouts == 0
        replying[:] = ["a"]  # b stops answering: who is present is asked, b waited for once
        n = sp.sent
        while sp.sent < n + 5 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert asked and sp.reply_timeouts == 1
    finally:
        sp.stop()
