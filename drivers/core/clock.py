"""The rig clock: one time base for every sample (docs/design.md, 'One clock').

Rig time is seconds since the clock started. `WallClock` follows time.monotonic(); `VirtualClock`
is advanced explicitly (the `--fast` mode: the next SYNC goes out as soon as the plant has reached
that instant). Both expose the same calls, so nothing downstream knows which one it has.

Holds (virtual time only): an acquisition thread that must act at rig time t (poll the flow meter,
read the amplifier's next block) calls ``hold(name, t)``: the clock may reach t but not pass it
until that thread moves its hold on. So in --fast every instrument is read at the rig time it
would be read in real time, however slowly the machine runs the threads, and a busy machine
cannot make virtual time run away from an instrument and trip its silence check. A hold that is
not moved on within ``hold_timeout_s`` of wall time is passed (counted in ``hold_timeouts``):
a hung thread never freezes the rig; its own timeouts and the silence checks report it.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Literal

#: how many of the virtual clock's recent settings `at_wall` looks back over
_HISTORY = 4096


class WallClock:
    """Real time. `sleep_until(t)` waits until rig time t (returns at once if it has passed)."""

    virtual: Literal[False] = False

    def __init__(self, origin: float | None = None) -> None:
        # origin: the time.monotonic() reading that is rig time 0 (CLOCK_MONOTONIC is one clock
        # for every process of the machine, so a child process given it keeps the same rig time)
        self._t0 = time.monotonic() if origin is None else float(origin)

    @property
    def origin(self) -> float:
        return self._t0

    def now(self) -> float:
        return time.monotonic() - self._t0

    def wall_offset(self, tries: int = 7) -> float:
        """Rig time minus host wall time (time.time(), the stamp base of most CAN interfaces),
        from the tightest of a few back-to-back readings (a thread switch between two reads
        would put its length into the offset)."""
        best = (math.inf, 0.0)
        for _ in range(tries):
            w0 = time.time()
            r = self.now()
            w1 = time.time()
            if w1 - w0 < best[0]:
                best = (w1 - w0, r - 0.5 * (w0 + w1))
        return best[1]

    def realtime_factor(self) -> float:
        """Rig seconds per wall second: 1.0 by definition."""
        return 1.0

    def sleep_until(self, t: float) -> None:
        dt = t - self.now()
        if dt > 0:
            time.sleep(dt)

    def hold(self, name: str, t: float) -> None:
        """Real time waits for nobody."""

    def release(self, name: str) -> None:
        pass


class VirtualClock:
    """Virtual time, advanced by its owner with `advance_to`; `sleep_until` returns at once
    after moving time forward (nobody waits for wall time).

    ``paced=True``: never ahead of wall time. `advance_to(t)` first waits until t seconds of wall
    time have passed since the clock's anchor; when the machine cannot keep up, virtual time
    falls behind, and once it is more than ``max_lag_s`` behind the anchor moves (the simulation
    runs slower than real time rather than racing to catch up). `realtime_factor()` says how fast
    it ran: rig seconds per wall second since the first advance (1.0 = real time)."""

    virtual: Literal[True] = True

    def __init__(
        self, hold_timeout_s: float = 2.0, *, paced: bool = False, max_lag_s: float = 0.25
    ) -> None:
        self._t = 0.0
        self._cv = threading.Condition()
        self._holds: dict[str, float] = {}
        self._waiters: list[tuple[float, threading.Event]] = []
        self.hold_timeout_s = hold_timeout_s
        self.hold_timeouts = 0
        self.paced = paced
        self.max_lag_s = max_lag_s
        self._anchor: float | None = None  # time.monotonic() at which rig time 0 is due
        self._first: tuple[float, float] | None = None  # (wall, rig time) at the first advance
        self.lag_s = 0.0  # wall time lost to a machine that fell behind
        # (host wall time, rig time) of each recent setting, a ring: at_wall's history
        self._hist: list[tuple[float, float]] = [(-math.inf, 0.0)] * _HISTORY
        self._n_set = 0

    def now(self) -> float:
        return self._t

    def at_wall(self, stamp: float) -> float:
        """The rig time this clock read at host wall time `stamp` (time.time() base: a frame's
        bus stamp). A simulated node that answers a SYNC late, after the clock moved on (a busy
        machine stalled its thread past the master's reply timeout), samples the plant at the
        SYNC's own rig time, not at the clock's reading when it got round to it. Before the
        recent history kept: its oldest setting."""
        with self._cv:
            n = self._n_set
            if n == 0:
                return self._t
            oldest = max(n - _HISTORY, 0)
            for j in range(n - 1, oldest - 1, -1):
                w, t = self._hist[j % _HISTORY]
                if w <= stamp:
                    return t
            return self._hist[oldest % _HISTORY][1]

    def realtime_factor(self) -> float:
        """Rig seconds per wall second since the first advance (nan before the second)."""
        if self._first is None:
            return math.nan
        wall = time.monotonic() - self._first[0]
        return (self._t - self._first[1]) / wall if wall > 0 else math.nan

    def _pace(self, t: float) -> None:
        """Paced: wait until rig time t is due on the wall; re-anchor when far behind."""
        now = time.monotonic()
        if self._anchor is None:
            self._anchor = now - self._t
            self._first = (now, self._t)
        due = self._anchor + t
        if due > now:
            time.sleep(due - now)
        elif now - due > self.max_lag_s:
            self.lag_s += now - due
            self._anchor = now - t

    def hold(self, name: str, t: float) -> None:
        """The clock may reach t but not pass it until `name` holds a later time or releases."""
        with self._cv:
            self._holds[name] = float(t)
            self._cv.notify_all()

    def release(self, name: str) -> None:
        with self._cv:
            self._holds.pop(name, None)
            self._cv.notify_all()

    def advance_to(self, t: float, wait: bool = True) -> None:
        """Move time to t, first only as far as the earliest hold while one is below t (paced:
        not before t is due on the wall). wait=False: only as far as the holds allow, at once
        (a caller that is itself the holders' thread: the fake rig's reads)."""
        if self.paced and t > self._t:
            self._pace(t)
        with self._cv:
            deadline = None
            while True:
                limit = min(self._holds.values(), default=math.inf)
                if limit >= t:
                    break
                if limit > self._t:
                    self._set(limit)  # holders waiting for `limit` may go on
                if not wait:
                    return
                if deadline is None:
                    deadline = time.monotonic() + self.hold_timeout_s
                left = deadline - time.monotonic()
                if left <= 0:
                    self.hold_timeouts += 1
                    break
                self._cv.wait(left)
            if t > self._t:
                self._set(t)

    def _set(self, t: float) -> None:
        self._t = t
        self._hist[self._n_set % _HISTORY] = (time.time(), t)
        self._n_set += 1
        if self._waiters:  # wake only those whose time has come
            keep = []
            for tw, ev in self._waiters:
                if tw <= t:
                    ev.set()
                else:
                    keep.append((tw, ev))
            self._waiters = keep

    def wait_until(self, t: float, stop: threading.Event | None = None) -> bool:
        """Block until the clock reaches t (False if `stop` is set first). Woken exactly when
        time passes t, not by polling, so a holder releases its hold without delay."""
        with self._cv:
            if self._t >= t:
                return True
            ev = threading.Event()
            self._waiters.append((t, ev))
        while not ev.wait(0.05):
            if stop is not None and stop.is_set():
                with self._cv:
                    self._waiters = [w for w in self._waiters if w[1] is not ev]
                return False
        return True

    def sleep_until(self, t: float) -> None:
        self.advance_to(t)


RigClock = WallClock | VirtualClock
