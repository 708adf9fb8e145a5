"""Keeping a session file on disk, for the writer: /state brought up to date (its heartbeat, too,
from the flush thread), the flushes at least every `flush_interval_s`, the free space checked
at each, and a full disk: the file closed `failed`, valid up to its last flush, and
`SessionDiskFull` raised (`rig.session.space`).

`Flushing` is a part the writer owns (`SessionWriter._disk`), made once the file is laid out: it
is given the file, its /state, the writer's lock and the writer's tables by step (the same dict the
writer keeps up to date), and asks the writer through two
callables what it cannot know: the step a full disk falls in, and how to let go of the writer's
datasets.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import h5py
import numpy as np

from rig.session.layout import _S_TIME, SessionDiskFull, _fixed, _iso, _now
from rig.session.records import mark_ended
from rig.session.space import DiskRoom, _is_enospc, release_file
from rig.session.tables import _Table

__all__ = ["Flushing", "stamp_state"]


def stamp_state(state: h5py.Dataset, row: np.ndarray) -> None:
    """/state written from `row`, its `updated` time now."""
    row["updated"] = _fixed(_iso(_now()), _S_TIME)
    state[0] = row


class Flushing:
    """The open file kept on disk: whether it is open (`closed`, a full disk), the samples
    written (`samples`), the flushes and the flush thread.

    f, path : the open file and its (published) name. state, state_row : /state and its row (the
    writer changes the row's other fields; this writes it). room : the free-space check and the
    reserve. lock : the writer's lock (the flush thread takes it). tables_of : the writer's
    tables by step (those of the steps in `written`, written to and not ended, have their
    pending rows put at each flush; the writer discards a step at its end). step_now() : the
    step a full disk is reported in. drop() : the writer's datasets let go (before the file is
    released)."""

    def __init__(
        self,
        f: h5py.File,
        path: Path,
        state: h5py.Dataset,
        state_row: np.ndarray,
        room: DiskRoom,
        lock: threading.RLock,
        flush_interval_s: float,
        tables_of: dict[int, list[_Table]],
        step_now: Callable[[], int],
        drop: Callable[[], None],
    ) -> None:
        self._f, self.path, self._state, self._state_row = f, path, state, state_row
        self._room, self._lock = room, lock
        self.flush_interval_s = flush_interval_s
        self._tables_of = tables_of
        self.written: set[int] = set()  # the steps written to and not ended (rows pending)
        self._step_now, self._drop = step_now, drop
        self.closed = False
        self.full: SessionDiskFull | None = None
        self.samples = 0  # samples written
        self._dirty = False
        self._last_flush = time.monotonic()
        self._stop = threading.Event()
        self._flusher: threading.Thread | None = None

    # -- state
    def check_open(self) -> None:
        if self.full is not None:
            raise self.full
        if self.closed:
            raise ValueError(f"session {self.path.name} is closed")

    def wrote(self, step: int, n: int) -> None:
        """n samples written to step (counted in /state at the next flush)."""
        self.written.add(step)
        self.samples += n
        self._dirty = True

    def write_state(self) -> None:
        try:
            stamp_state(self._state, self._state_row)
        except (OSError, RuntimeError) as e:
            self.raise_if_full(e)
            raise

    # -- a full disk
    def _guard_space(self) -> None:
        if not self._room.enough():
            self._disk_full()

    @contextlib.contextmanager
    def full_guard(self) -> Iterator[None]:
        """Around a write to the file: a full disk met in it closes the session (raise_if_full)."""
        try:
            yield
        except (OSError, RuntimeError) as e:
            self.raise_if_full(e)
            raise

    def raise_if_full(self, e: BaseException) -> None:
        if self.full is not None:
            raise self.full from None
        if _is_enospc(e):
            self._disk_full()

    def _disk_full(self) -> None:
        """Close the file on a full disk (the reserve given back first): status `failed` with the
        reason, everything up to this flush kept; then raise SessionDiskFull (and again on every
        later call). The current step stays without a summary row: the reader calls it
        `incomplete`."""
        err = SessionDiskFull(self._room.directory, self.path, self._step_now())
        self.full = err
        self._room.give_back()
        mark_ended(self._state_row, "failed", str(err))
        self._state_row["samples"] = self.samples
        self._state_row["updated"] = _fixed(_iso(_now()), _S_TIME)
        self.closed = True
        self._stop.set()
        with contextlib.suppress(Exception):  # the file keeps its last good flush
            self._state[0] = self._state_row
            self._f.flush()
        release_file(self._f, self._drop_objects)  # every identifier let go, then the file
        raise err

    def _drop_objects(self) -> None:
        self._drop()
        self._state = None  # type: ignore[assignment]

    # -- flushing
    def put_rows(self, tb: _Table, end: int) -> None:
        try:
            tb.put_rows(self._f, end)
        except (OSError, RuntimeError) as e:
            self.raise_if_full(e)
            raise

    def put_pending(self, step: int | None = None) -> None:
        """Before a flush (and at a step's end): the rows not every channel has reached yet go
        to the file as they are, so that the file holds every sample written so far."""
        for s in (step,) if step is not None else sorted(self.written):
            for tb in self._tables_of.get(s, ()):
                if tb.buf is not None and tb.rows > tb.done:
                    self.put_rows(tb, tb.rows)

    def flush(self) -> None:
        """Write everything to disk now (the file on disk then holds all data written so far)."""
        with self._lock:
            if not self.closed:
                self.flush_locked()

    def flush_locked(self, guard: bool = True) -> None:
        if guard:
            self._guard_space()
        self.put_pending()
        self._state_row["samples"] = self.samples
        self.write_state()
        try:
            self._f.flush()
        except (OSError, RuntimeError) as e:
            self.raise_if_full(e)
            raise
        self._room.flushed()
        self._last_flush = time.monotonic()
        self._dirty = False

    def maybe_flush(self) -> None:
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush_locked()

    # -- the flush thread, and the end
    def start(self) -> None:
        """The flush thread started (also a heartbeat: /state.updated moves on while idle)."""
        self._flusher = threading.Thread(target=self._autoflush, name="session-flush", daemon=True)
        self._flusher.start()

    def _autoflush(self) -> None:
        while not self._stop.wait(self.flush_interval_s / 2):
            with self._lock:
                if self.closed:
                    return
                if time.monotonic() - self._last_flush >= self.flush_interval_s:
                    try:
                        self.flush_locked()
                    except Exception:  # noqa: BLE001 - the writer thread will see the error
                        return

    def close(self) -> None:
        """The last flush (the reserve's room given to it), the file closed, the thread told."""
        self._room.give_back()  # the last flush may use the reserve's room
        self.flush_locked(guard=False)
        self.closed = True
        self._stop.set()
        self._f.close()
        self._room.give_back()

    def join(self, timeout: float) -> None:
        """Wait for the flush thread to end (not from the flush thread itself)."""
        if self._flusher is not None and self._flusher is not threading.current_thread():
            self._flusher.join(timeout=timeout)

    def stop(self) -> None:
        """The flush thread told to end (a writer left open and collected)."""
        self._stop.set()
