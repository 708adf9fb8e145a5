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
