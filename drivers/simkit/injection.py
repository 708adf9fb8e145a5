"""The reply faults every serial simulator offers its tests and the fault schedule, written once:
drop the next n replies, delay the next reply, corrupt the next reply.

What a corruption does is the simulator's own (a wrong command byte, a flipped CRC bit, a line of
garbage): `ReplyFaults` only queues what was asked for, in order, and hands it back one reply at a
time. It is a part its simulator owns (the generator's, the amplifier's and
the flow meter's simulators'), called with the simulator's own lock held: the simulator's public
`drop_replies`, `delay_next_reply`, `corrupt_next_reply` (or `garbage_reply`) and
`clear_reply_faults` take its lock and queue here; its reply path takes them, under the same lock.
"""

from __future__ import annotations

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
    """The queued reply faults of one simulator. It holds no lock: its owner calls it with its
    own lock held (the queueing from a test's or the schedule's thread, the taking in its reply
    path), so that a fault asked for lands on a whole reply."""

    def __init__(self) -> None:
        self._drop = 0
        self._delay: list[float] = []
        self._corrupt: list[C] = []

    def drop(self, n: int) -> None:
        """Swallow the next `n` replies."""
        self._drop += n

    def delay(self, seconds: float) -> None:
        """The next reply goes out `seconds` later than it would."""
        self._delay.append(seconds)

    def corrupt(self, how: C) -> None:
        """The next reply not yet corrupted is corrupted `how` (the simulator's meaning)."""
        self._corrupt.append(how)

    def clear(self) -> None:
        """Every queued reply fault dropped."""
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
