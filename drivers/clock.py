"""The rig clock: one time base for every sample (DESIGN.md 'One clock').

Rig time is seconds since the clock started. `WallClock` follows time.monotonic(); `VirtualClock`
is advanced explicitly (the `--fast` mode: the next SYNC goes out as soon as the plant has reached
that instant). Both expose the same two calls, so nothing downstream knows which one it has.
"""
from __future__ import annotations

import threading
import time


class WallClock:
    """Real time. `sleep_until(t)` waits until rig time t (returns at once if it has passed)."""
    virtual = False

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self._t0

    def sleep_until(self, t: float) -> None:
        dt = t - self.now()
        if dt > 0:
            time.sleep(dt)


class VirtualClock:
    """Virtual time, advanced by its owner with `advance_to`; `sleep_until` returns at once
    after moving time forward (nobody waits for wall time)."""
    virtual = True

    def __init__(self) -> None:
        self._t = 0.0
        self._lock = threading.Lock()

    def now(self) -> float:
        return self._t

    def advance_to(self, t: float) -> None:
        with self._lock:
            if t > self._t:
                self._t = t

    def sleep_until(self, t: float) -> None:
        self.advance_to(t)


RigClock = WallClock | VirtualClock
