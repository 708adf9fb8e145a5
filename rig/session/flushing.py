"""Keeping a session file on disk, for the writer: /state brought up to date (its heartbeat, too,
from the flush thread), the flushes at least every `flush_interval_s`, the free space checked
at each, and a full disk: the file closed `failed`, valid up to its last flush, and
`SessionDiskFull` raised (`rig.session.space`).
"""

from __future__ import annotations

import contextlib
import threading
import time
from pathlib import Path

import h5py
import numpy as np

from rig.session.layout import _S_TIME, SessionDiskFull, _fixed, _iso, _now
from rig.session.records import mark_ended
from rig.session.space import DiskRoom, _is_enospc, release_file
from rig.session.tables import _Table

__all__ = ["Flushing"]


class Flushing:
    """The SessionWriter's flushing and its full disk (a base of rig.session.writer.SessionWriter,
    whose __init__ sets the parts declared here)."""

    path: Path
    flush_interval_s: float
    _f: h5py.File
    _lock: threading.RLock
    _stop: threading.Event
    _closed: bool
    _full: SessionDiskFull | None
    _room: DiskRoom
    _state: h5py.Dataset
    _summary: h5py.Dataset
    _events: h5py.Dataset
    _event_text: h5py.Dataset
    _state_row: np.ndarray
    _tables: dict[tuple[int, str], _Table]
    _tables_of: dict[int, list[_Table]]  # by step
    _written: set[int]  # the steps written to and not ended (their tables may hold rows)
    _current: int | None
    _step_ended: set[int]
    _samples: int
    _last_flush: float
    _dirty: bool

    # -- state
    def _check_open(self) -> None:
        if self._full is not None:
            raise self._full
        if self._closed:
            raise ValueError(f"session {self.path.name} is closed")

    def _write_state(self) -> None:
        self._state_row["updated"] = _fixed(_iso(_now()), _S_TIME)
        try:
            self._state[0] = self._state_row
        except (OSError, RuntimeError) as e:
            self._raise_if_full(e)
            raise

    # -- a full disk
    def _guard_space(self) -> None:
        if not self._room.enough():
            self._disk_full()

    def _raise_if_full(self, e: BaseException) -> None:
        if self._full is not None:
            raise self._full from None
        if _is_enospc(e):
            self._disk_full()

    def _disk_full(self) -> None:
        """Close the file on a full disk (the reserve given back first): status `failed` with the
        reason, everything up to this flush kept; then raise SessionDiskFull (and again on every
        later call). The current step stays without a summary row: the reader calls it
        `incomplete`."""
        if self._current is not None:
            step = self._current
        else:
            step = max(self._step_ended) if self._step_ended else -1
        err = SessionDiskFull(self._room.directory, self.path, step)
        self._full = err
        self._room.give_back()
        mark_ended(self._state_row, "failed", str(err))
        self._state_row["samples"] = self._samples
        self._state_row["updated"] = _fixed(_iso(_now()), _S_TIME)
        self._closed = True
        self._stop.set()
        with contextlib.suppress(Exception):  # the file keeps its last good flush
            self._state[0] = self._state_row
            self._f.flush()
        release_file(self._f, self._drop_objects)  # every identifier let go, then the file
        raise err

    def _drop_objects(self) -> None:
        for tb in self._tables.values():
            tb.ds = tb.buf = None
        self._state = self._summary = self._events = self._event_text = None  # type: ignore[assignment]

    # -- flushing
    def _put_rows(self, tb: _Table, end: int) -> None:
        try:
            tb.put_rows(self._f, end)
        except (OSError, RuntimeError) as e:
            self._raise_if_full(e)
            raise

    def _put_pending(self, step: int | None = None) -> None:
        """Before a flush (and at a step's end): the rows not every channel has reached yet go
        to the file as they are, so that the file holds every sample written so far."""
        for s in (step,) if step is not None else sorted(self._written):
            for tb in self._tables_of.get(s, ()):
                if tb.buf is not None and tb.rows > tb.done:
                    self._put_rows(tb, tb.rows)

    def flush(self) -> None:
        """Write everything to disk now (the file on disk then holds all data written so far)."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def _flush_locked(self, guard: bool = True) -> None:
        if guard:
            self._guard_space()
        self._put_pending()
        self._state_row["samples"] = self._samples
        self._write_state()
        try:
            self._f.flush()
        except (OSError, RuntimeError) as e:
            self._raise_if_full(e)
            raise
        self._room.flushed()
        self._last_flush = time.monotonic()
        self._dirty = False

    def _maybe_flush(self) -> None:
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self._flush_locked()

    def _autoflush(self) -> None:
        # also a heartbeat: /state.updated moves on while the writer lives, even when idle
        while not self._stop.wait(self.flush_interval_s / 2):
            with self._lock:
                if self._closed:
                    return
                if time.monotonic() - self._last_flush >= self.flush_interval_s:
                    try:
                        self._flush_locked()
                    except Exception:  # noqa: BLE001 - the writer thread will see the error
                        return
