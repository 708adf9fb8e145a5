"""The reply faults a simulator owns (drivers/simkit/injection.py: ReplyFaults): each queued fault
is handed back once, to one reply, in the order it was asked for; `clear` drops them all."""

from __future__ import annotations

import threading

from drivers.simkit.injection import ReplyFaults


def test_each_fault_is_taken_once_in_order():
    f: ReplyFaults[str] = ReplyFaults(threading.Lock())
    f.drop(2)
    f.corrupt("first")
    f.corrupt("second")
    f.delay(0.5)
    assert [f.take_drop() for _ in range(3)] == [True, True, False]
    assert [f.take_corruption() for _ in range(3)] == ["first", "second", None]
    assert [f.take_delay() for _ in range(2)] == [0.5, None]


def test_clear_drops_every_queued_fault():
    f: ReplyFaults[bytes] = ReplyFaults(threading.Lock())
    f.drop(3)
    f.corrupt(b"garbage")
    f.delay(1.0)
    f.clear()
    assert (f.take_drop(), f.take_corruption(), f.take_delay()) == (False, None, None)


def test_queueing_takes_the_owners_lock():
    """A fault asked for from another thread waits for the reply in progress (the owner's lock
    held by its reply path) and lands on the next whole reply."""
    lock = threading.Lock()
    f: ReplyFaults[str] = ReplyFaults(lock)
    with lock:  # a reply in progress
        t = threading.Thread(target=f.drop, args=(1,))
        t.start()
        t.join(0.2)
        assert t.is_alive() and not f.take_drop()  # not in this reply
    t.join(5.0)
    assert not t.is_alive() and f.take_drop()  # the next one
