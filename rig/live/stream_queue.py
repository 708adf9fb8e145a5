"""The bounded queue between a `Stream`'s callers and its worker thread, and the counters both
sides write (rig/live/stream.py is the Stream; this is a part it owns, `Stream._queue`).

A caller's `log_*` only appends here and returns: data blocks beyond `max_queue_blocks` or
`max_queue_samples` drop the oldest data blocks (counted), or with on_full="wait" the caller waits
for room; step, event and sweep items are bounded by `max_queue_events` only (a stuck worker),
the oldest dropped and counted. The worker takes everything queued at once (`take_all`). Every wait on the queue's condition is
here: the Stream only calls these methods.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any

__all__ = ["StreamQueue"]

log = logging.getLogger("rig.live.stream")


class StreamQueue:
    """The queue (guarded by `_cv`), its bounds, and the stream's counters and state flags.
    enabled: False for a stream to no sink ("off"): its step, event and sweep items are not
    queued."""

    def __init__(
        self,
        *,
        enabled: bool,
        max_queue_blocks: int,
        max_queue_samples: int,
        on_full: str,
        max_queue_events: int,
    ) -> None:
        if on_full not in ("drop_oldest", "wait"):
            raise ValueError("on_full must be 'drop_oldest' or 'wait'")
        self.enabled = enabled
        self.max_queue_blocks = max(1, int(max_queue_blocks))
        self.max_queue_samples = max(1, int(max_queue_samples))
        self.on_full = on_full
        self.max_queue_events = max(1, int(max_queue_events))
        # the queue (guarded by _cv)
        self._cv = threading.Condition(threading.Lock())
        self._q: deque[tuple[str, Any]] = deque()
        self._q_blocks = 0
        self._q_samples = 0
        self._q_ctl = 0
        self.closing = False  # close() asked (read without the lock by the caller side)
        # counters (written under _cv or by the worker only)
        self._n = dict(
            queued_blocks=0,
            sent_blocks=0,
            sent_samples=0,
            invalid_samples=0,
            dropped_blocks=0,
            dropped_samples=0,
            dropped_events=0,
            send_calls=0,
            errors=0,
            reduced_samples=0,
        )
        self.first_error = ""
        self.failed = False  # the sink could not be set up
        self.ready = threading.Event()  # the sink set up (or failed)
        self.done = threading.Event()  # the worker gone
        if not enabled:  # no sink, no worker
            self.ready.set()
            self.done.set()

    # ------------------------------------------------------------------ caller side
    def put_ctl(self, item: tuple[str, Any]) -> None:
        """A step, event or sweep item (bounded by max_queue_events only)."""
        if not self.enabled or self.closing or self.failed or self.done.is_set():
            return
        with self._cv:
            if self._q_ctl >= self.max_queue_events:  # a hung worker: bound these too
                for i, (what, _) in enumerate(self._q):
                    if what != "data":
                        del self._q[i]
                        self._q_ctl -= 1
                        self._n["dropped_events"] += 1
                        break
            self._q.append(item)
            self._q_ctl += 1
            self._cv.notify()

    def put(self, item: tuple[str, Any], n: int) -> None:
        """A data item of n samples (the oldest dropped for room, or waited for: on_full)."""
        with self._cv:
            self._n["queued_blocks"] += 1
            if self.failed or self.done.is_set():  # no sink, or the worker is gone
                self._n["dropped_blocks"] += 1
                self._n["dropped_samples"] += n
                return
            if self.on_full == "wait":
                while (
                    (
                        self._q_blocks >= self.max_queue_blocks
                        or self._q_samples + n > self.max_queue_samples
                    )
                    and self._q_blocks
                    and not self.failed
                    and not self.done.is_set()
                ):
                    self._cv.wait(0.1)
            else:
                while self._q_blocks and (
                    self._q_blocks >= self.max_queue_blocks
                    or self._q_samples + n > self.max_queue_samples
                ):
                    self._drop_oldest_locked()
            self._q.append(item)
            self._q_blocks += 1
            self._q_samples += n
            if self._q_samples >= 10_000 or self._q_blocks >= 64:
                self._cv.notify()

    def _drop_oldest_locked(self) -> None:
        for i, (what, payload) in enumerate(self._q):
            if what == "data":
                del self._q[i]
                n = len(payload[1].t_s)
                self._q_blocks -= 1
                self._q_samples -= n
                self._n["dropped_blocks"] += 1
                self._n["dropped_samples"] += n
                return

    # ------------------------------------------------------------------ worker side
    def _clear_locked(self) -> None:
        """Empty the queue and wake every waiter (the caller holds `_cv`)."""
        self._q.clear()
        self._q_blocks = self._q_samples = self._q_ctl = 0
        self._cv.notify_all()

    def begin_closing(self) -> bool:
        """close() asked: the worker woken; -> whether it had been asked already."""
        with self._cv:
            already = self.closing
            self.closing = True
            self._cv.notify_all()
        return already

    def counts(self) -> dict[str, int]:
        """The counters, as they are now."""
        with self._cv:
            return dict(self._n)

    def wait_batch(self, last: float, interval_s: float) -> None:
        """The worker's wait: until something is queued (or closing), then, unless closing, until
        `interval_s` after `last` (monotonic s), so that a batch builds up: few, large sends."""
        with self._cv:
            while not self._q and not self.closing:
                self._cv.wait(interval_s)
            if self.closing:
                return
        dt = last + interval_s - time.monotonic()
        if dt > 0:
            with self._cv:
                self._cv.wait_for(lambda: self.closing, dt)

    def is_empty(self) -> bool:
        with self._cv:
            return not self._q

    def fail(self) -> None:
        """The sink could not be set up: nothing more is queued, what is queued is let go."""
        with self._cv:
            self.failed = True
            self._clear_locked()

    def finished(self) -> None:
        """The worker is gone: every waiter woken."""
        self.done.set()
        with self._cv:
            self._cv.notify_all()

    def take_all(self) -> tuple[list[tuple[str, Any]], bool]:
        """Everything queued, the queue emptied; and whether the stream is closing."""
        with self._cv:
            items = list(self._q)
            self._clear_locked()
            return items, self.closing

    def count(self, **n: int) -> None:
        with self._cv:
            for k, v in n.items():
                self._n[k] += v

    def error(self, what: str, e: BaseException) -> None:
        """An error of the stream counted; the first one kept and reported (log warning)."""
        with self._cv:
            self._n["errors"] += 1
            first = not self.first_error
            if first:
                self.first_error = f"{what}: {type(e).__name__}: {e}"
        if first:
            log.warning(
                "rerun stream: %s failed (%s: %s); the test goes on, further rerun "
                "errors are only counted",
                what,
                type(e).__name__,
                e,
            )
