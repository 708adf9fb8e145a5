"""The rig clock: virtual time and its holds (drivers/core/clock.py)."""

from __future__ import annotations

import threading
import time

from drivers.core.clock import VirtualClock, WallClock


def test_advance_stops_at_a_hold_until_it_is_moved_on():
    clock = VirtualClock()
    clock.hold("flowmeter", 0.5)
    seen = []

    def poller():
        assert clock.wait_until(0.5)
        seen.append(clock.now())  # the clock stands at the held instant while we act
        time.sleep(0.05)
        seen.append(clock.now())
        clock.hold("flowmeter", 2.0)

    th = threading.Thread(target=poller)
    th.start()
    clock.advance_to(1.0)  # blocks until the poller moved its hold on
    th.join()
    assert seen == [0.5, 0.5]
    assert clock.now() == 1.0
    assert clock.hold_timeouts == 0


def test_release_lets_time_pass_and_an_abandoned_hold_times_out():
    clock = VirtualClock(hold_timeout_s=0.1)
    clock.hold("a", 0.2)
    threading.Timer(0.05, clock.release, ("a",)).start()
    clock.advance_to(0.3)
    assert clock.now() == 0.3 and clock.hold_timeouts == 0
    clock.hold("b", 0.4)  # never moved on: passed after hold_timeout_s
    t0 = time.monotonic()
    clock.advance_to(0.5)
    assert clock.now() == 0.5 and clock.hold_timeouts == 1
    assert 0.09 < time.monotonic() - t0 < 1.0


def test_wait_until_wakes_when_time_passes_and_honours_stop():
    clock = VirtualClock()
    stop = threading.Event()
    got = []
    th = threading.Thread(target=lambda: got.append(clock.wait_until(1.0, stop)))
    th.start()
    clock.advance_to(0.5)
    time.sleep(0.02)
    assert not got  # not yet
    clock.advance_to(1.0)
    th.join(1.0)
    assert got == [True]
    th = threading.Thread(target=lambda: got.append(clock.wait_until(5.0, stop)))
    th.start()
    stop.set()
    th.join(1.0)
    assert got == [True, False]


def test_wall_clock_holds_are_no_ops():
    clock = WallClock()
    clock.hold("x", 0.0)
    clock.release("x")
    assert clock.now() >= 0.0


def test_at_wall_gives_the_reading_at_a_stamp_not_the_reading_now():
    """A frame stamped while the clock read 0.1 s is at rig time 0.1 s however far the clock
    has moved on since (a simulated node stalled past the master's reply timeout)."""
    clock = VirtualClock()
    assert clock.at_wall(time.time()) == 0.0  # never set: its reading
    before = time.time()
    clock.advance_to(0.1)
    stamp = time.time()  # the SYNC put on the bus at 0.1
    time.sleep(0.002)  # (time.time() moves on: the next setting's wall time is later)
    clock.advance_to(0.2)
    clock.advance_to(0.3)
    assert clock.now() == 0.3
    assert clock.at_wall(stamp) == 0.1
    assert clock.at_wall(time.time()) == 0.3
    assert clock.at_wall(before - 1.0) == 0.1  # before its first setting: the oldest known


def test_at_wall_looks_back_over_a_bounded_history():
    from drivers.core import clock as mod

    clock = VirtualClock()
    early = time.time() - 1.0
    for k in range(1, mod._HISTORY + 10):  # nine settings more than the ring holds
        clock.advance_to(k * 1e-3)
    # settings 1..9 have left the ring: a stamp before them gets the oldest kept, the 10th
    assert clock.at_wall(early) == 10e-3
