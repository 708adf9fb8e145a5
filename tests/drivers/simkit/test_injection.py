"""The reply faults a simulator owns (drivers/simkit/injection.py: ReplyFaults): each queued fault
is handed back once, to one reply, in the order it was asked for; `clear` drops them all."""

from __future__ import annotations

from drivers.simkit.injection import ReplyFaults


def test_each_fault_is_taken_once_in_order():
    f: ReplyFaults[str] = ReplyFaults()
    f.drop(2)
    f.corrupt("first")
    f.corrupt("second")
    f.delay(0.5)
    assert [f.take_drop() for _ in range(3)] == [True, True, False]
    assert [f.take_corruption() for _ in range(3)] == ["first", "second", None]
    assert [f.take_delay() for _ in range(2)] == [0.5, None]


def test_clear_drops_every_queued_fault():
    f: ReplyFaults[bytes] = ReplyFaults()
    f.drop(3)
    f.corrupt(b"garbage")
    f.delay(1.0)
    f.clear()
    assert (f.take_drop(), f.take_corruption(), f.take_delay()) == (False, None, None)
