"""The reply faults every serial simulator offers its tests and the fault schedule, written once:
drop the next n replies, delay the next reply, corrupt the next reply.

What a corruption does is the simulator's own (a wrong command byte, a flipped CRC bit, a line of
garbage): `ReplyFaults` only queues what was asked for, in order, and hands it back one reply at a
time. It is a part its simulator owns (the generator's, the amplifier's and
the flow meter's simulators'), given the simulator's own lock: queueing (`drop`, `delay`,
`corrupt`, `clear`: what the simulator's public `drop_replies`, `delay_next_reply`,
`corrupt_next_reply` or `garbage_reply` and `clear_reply_faults` call, from a test's or the
schedule's thread) takes that lock here; the `take_*` calls are made by the simulator's reply
path with that lock already held, so that a fault asked for lands on a whole reply.
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from typing import Generic, TypeVar

#: what the simulator queues to describe one corruption (a kind name, the bytes to send ...)
C = TypeVar("C")


def scheduled_count(fault: str, value: float | None) -> int:
    """The whole number a scheduled fault takes (the rig file checked it is there; a call
    without one names the fault rather than failing on `int(None)`)."""
    if value is None:
        raise ValueError(f"fault {fault!r} needs a value")
    return int(value)


class ReplyFaults(Generic[C]):
    """The queued reply faults of one simulator; `lock`: the simulator's (see the module)."""

    def __init__(self, lock: AbstractContextManager[object]) -> None:
        self._lock = lock
        self._drop = 0
        self._delay: list[float] = []
        self._corrupt: list[C] = []

    def drop(self, n: int) -> None:
        """Swallow the next `n` replies."""
        with self._lock:
            self._drop += n

    def delay(self, seconds: float) -> None:
        """The next reply goes out `seconds` later than it would."""
        with self._lock:
            self._delay.append(seconds)

    def corrupt(self, how: C) -> None:
        """The next reply not yet corrupted is corrupted `how` (the simulator's meaning)."""
        with self._lock:
            self._corrupt.append(how)

    def clear(self) -> None:
        """Every queued reply fault dropped."""
        with self._lock:
            self._drop = 0
            self._delay.clear()
            self._corrupt.clear()

    def take_drop(self) -> bool:
        """Whether this reply is to be dropped (counts it)."""
        if self._drop:
            self._drop -= 1
            return True
        return False

    def take_corruption(self) -> C | None:
        """The corruption queued for this reply, if any."""
        return self._corrupt.pop(0) if self._corrupt else None

    def take_delay(self) -> float | None:
        """The extra delay queued for this reply, if any."""
        return self._delay.pop(0) if self._delay else None
