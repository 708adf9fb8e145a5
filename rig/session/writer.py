"""The session writer (used by the runner; one thread writes, an internal thread flushes):

    w = SessionWriter.from_plan(plan, channels={"p_h": "Pa", ...}, directory="sessions",
                                rig_text=..., params_text=..., results={"flow_mean_m3_s": "m^3/s"})
    w.begin_step(0, t_s=rig_time)
    w.write_block(0, "channels", "p_h", t, value, valid)      # or w.write(0, block)
    w.end_step(0, "completed", results={"flow_mean_m3_s": 1.9e-5}, t_s=rig_time)
    w.close("completed")                                      # or "aborted"/"failed", reason

The file is written under SWMR (single writer, multiple readers): every group and dataset is
created from the plan before SWMR is switched on (`rig.session.create`, see
benchmarks/session.py), data are appended to chunked, resizable datasets (each step's opened at
its first write), and the file is flushed at least once a second. A `kill -9` leaves a file
that opens (h5py needs swmr=True for it; `open()` does that) with every completed step and all
data up to the last flush. Attributes cannot be changed under SWMR, so what changes while
running (the session status, the current step, the step results) lives in small datasets:
`/state`, `/summary` and `/events`. The root attributes are brought up to date when the file is
closed.

A full disk (`rig.session.space`): the writer closes the session (`failed`, valid up to its
last flush) and raises `SessionDiskFull`. The writer's parts, each given what it needs and owned
by it: `_in`, appending.py (the sample path: blocks checked, rows to the tables, the statistics)
and `_disk`, flushing.py (/state, the flushes and their thread, a full disk).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import math
import os
import threading
from pathlib import Path
from types import TracebackType
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike

from drivers.core.blocks import Block

from rig.session.appending import Appending
from rig.session.flushing import Flushing, stamp_state
from rig.session.create import (
    Provenance,
    StepsPlan,
    by_step,
    create_steps,
    meta_files,
    write_meta,
    write_root_attrs,
)
from rig.session.layout import (
    _S_REASON,
    DEFLATE_LEVEL,
    MAX_CHUNK_SAMPLES,
    RESERVE_BYTES,
    STATUSES,
    STEP_STATUSES,
    Clock,
    _iso,
    _now,
    _step_dict,
    declared_kinds,
    clock_of_channels,
    default_clocks,
    storage_dtype,
)
from rig.session.commissioning import create_commissioning
from rig.session.counts import check_quanta, scale_attrs
from rig.session.derived import Witness
from rig.session.freelists import release_free_lists
from rig.session.naming import create_part_file, publish
from rig.session.records import (
    StepEnd,
    append_event,
    create_records,
    event_row,
    mark_ended,
    new_state_row,
    summary_layout,
    summary_row,
)
from rig.session.space import DiskRoom, abandon_file, compact_file
from rig.session.tables import _Stats


class SessionWriter:
    """Writes one session file. Create it with the whole plan (the steps and every channel name):
    under SWMR nothing can be created once writing has begun.

    Parameters
    ----------
    directory : where the file goes (created if missing); default `sessions`.
    protocol_name : names the file: `<UTC start>_<name>.h5` (sanitised; never overwrites:
        `_2`, `_3`, ... are added when a file of that name exists).
    steps : the plan's steps (`rig.protocol.load.Step`, or Mappings with the same keys).
    channels : measured channel name -> units (SI), e.g. {"p_h": "Pa", "q": "m^3/s"}.
    model, residual : the same for the live twin's predictions and the residuals (optional;
        their datasets are pre-created too, so they must be known now).
    results : per-step result name -> units, the summary's extra columns, given at end_step.
    protocol_text, rig_text, params_text : stored verbatim under /meta with their SHA-256
        (text, bytes, or a path to read). `meta` adds more such files by name.
    operator, started : recorded as root attributes (started defaults to now, UTC).
    flush_interval_s : the file is flushed at least this often while open (default 0.5 s).
    clocks : name -> Clock(rate_hz, channels): channels stamped on one clock share one time
        dataset per step (model and residual series share theirs); default `default_clocks`
        (the CAN SYNC at 1 kHz, the flow meter at 15 Hz). A channel in no clock has its own.
    dtypes : channel -> "f4" | "f8", the stored width of its values (default `storage_dtype`).
    quanta : measured channel -> (scale, offset) where its values are integer counts x scale +
        offset (`RigLike.quanta()`): stored as int32 counts, each checked to give the value back
        bit for bit (one that does not is stored in full: rig.session.counts).
    chunk_samples : the longest chunk; each series' chunk is its step's expected samples.
    reserve_bytes : kept free in a reserve file beside the session, given back to close the file
        when the disk fills (0: none; the free-space check at every flush remains).
    compact : at close, copy the file without the space its flushes left behind
        (`space.compact_file`).
    """

    def __init__(
        self,
        directory: str | os.PathLike = "sessions",
        protocol_name: str = "session",
        steps: Sequence[Any] = (),
        channels: Mapping[str, str] | None = None,
        *,
        model: Mapping[str, str] | None = None,
        residual: Mapping[str, str] | None = None,
        results: Mapping[str, str] | None = None,
        protocol_text: str | bytes | os.PathLike | None = None,
        rig_text: str | bytes | os.PathLike | None = None,
        params_text: str | bytes | os.PathLike | None = None,
        meta: Mapping[str, str | bytes | os.PathLike] | None = None,
        operator: str = "",
        started: _dt.datetime | None = None,
        attrs: Mapping[str, Any] | None = None,
        git_commit: str | None = None,
        flush_interval_s: float = 0.5,
        chunk_samples: int = MAX_CHUNK_SAMPLES,
        autoflush: bool = True,
        clocks: Mapping[str, Clock] | None = None,
        dtypes: Mapping[str, str] | None = None,
        quanta: Mapping[str, tuple[float, float]] | None = None,
        deflate_level: int = DEFLATE_LEVEL,
        reserve_bytes: int = RESERVE_BYTES,
        compact: bool = True,
    ) -> None:
        self._lock = threading.RLock()
        self.protocol_name = str(protocol_name)
        self.started = started or _now()
        self.flush_interval_s = float(flush_interval_s)
        self._declare(channels, model, residual, results, steps, clocks, dtypes)
        #: measured channel -> (scale, offset): its values are counts (rig.session.counts)
        self.quanta = {c: q for c, q in check_quanta(quanta).items() if c in self.kinds["channels"]}
        files = meta_files(protocol_text, rig_text, params_text, meta)
        self._summary_dt, units = summary_layout(self.kinds["channels"], self.results)
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        self._f, self.path = create_part_file(d, self.protocol_name, self.started)
        try:
            self._lay_out(files, units, operator, git_commit, attrs, chunk_samples, deflate_level)
        except BaseException as e:
            abandon_file(self._f, self.path, d, e)
            raise
        self.compact = bool(compact)
        self.compacted = False
        self._start_running(autoflush, DiskRoom(d, self.path, int(reserve_bytes)))

    def _declare(
        self,
        channels: Mapping[str, str] | None,
        model: Mapping[str, str] | None,
        residual: Mapping[str, str] | None,
        results: Mapping[str, str] | None,
        steps: Sequence[Any],
        clocks: Mapping[str, Clock] | None,
        dtypes: Mapping[str, str] | None,
    ) -> None:
        """The plan as the file will hold it: channels by kind (names checked), their clocks and
        stored widths, the results' units, the steps."""
        self.kinds = kinds = declared_kinds(channels, model, residual)
        all_names = list(dict.fromkeys(n for chans in kinds.values() for n in chans))
        self.clocks = dict(default_clocks(all_names) if clocks is None else clocks)
        self._clock_of = clock_of_channels(self.clocks, all_names)
        self.dtypes = {c: storage_dtype(c, dtypes) for c in all_names}
        self.results = dict(results or {})
        self._witness = Witness(set(kinds.get("residual", {})))
        self.steps = [_step_dict(s) for s in steps]
        self.n_steps = len(self.steps)
        self._width = max(3, len(str(max(self.n_steps - 1, 0))))

    def _lay_out(
        self,
        files: Mapping[str, str | bytes | os.PathLike],
        units: Mapping[str, str],
        operator: str,
        git_commit: str | None,
        attrs: Mapping[str, Any] | None,
        chunk_samples: int,
        deflate_level: int,
    ) -> None:
        """Everything the new file holds before SWMR is switched on (the root attributes,
        /meta, the records, every step's tables, /state); then SWMR on, the file flushed and
        published under its name."""
        # the counted channels' scales, once (rig.session.counts)
        scales = scale_attrs(self.quanta, self.kinds.get("model", {}))
        prov = Provenance(
            self.protocol_name,
            self.started,
            operator,
            git_commit,
            self.n_steps,
            self.kinds,
            self.results,
            {**dict(attrs or {}), **scales},
        )
        write_root_attrs(self._f, prov)
        write_meta(self._f, files)
        self._set_up_records(units, deflate_level)
        self._tables, self._chans = create_steps(
            self._f,
            StepsPlan(
                self.steps,
                self.kinds,
                self._clock_of,
                self.clocks,
                self.dtypes,
                chunk_samples,
                deflate_level,
                self.quanta,
            ),
            self._sname,
        )
        self._tables_of, self._table_keys_of = by_step(self._tables)
        self._chans_of, self._chan_keys_of = by_step(self._chans, lambda k: k[1] == "channels")
        stamp_state(self._state, self._state_row)
        self._f.swmr_mode = True
        self._f.flush()
        self.path = publish(self.path, self.protocol_name, self.started)

    def _set_up_records(self, units: Mapping[str, str], deflate_level: int) -> None:
        rec = create_records(self._f, self._summary_dt, units, self.n_steps, deflate_level)
        self._state, self._summary = rec.state, rec.summary
        self._events, self._event_text = rec.events, rec.event_text
        self._state_row = new_state_row(self.started)
        self._commissioning = create_commissioning(self._f, deflate_level)

    def _start_running(self, autoflush: bool, room: DiskRoom) -> None:
        """The steps' bookkeeping, and the parts: the file kept on disk, the sample path."""
        self._current: int | None = None
        self._step_started: dict[int, tuple[str, float]] = {}
        self._step_ended: set[int] = set()
        self._measure_from: dict[int, float] = {}
        self._stats: dict[int, dict[str, _Stats]] = {}
        self._disk = Flushing(
            self._f,
            self.path,
            self._state,
            self._state_row,
            room,
            self._lock,
            self.flush_interval_s,
            self._tables_of,
            self._step_now,
            self._drop_objects,
        )
        self._in = Appending(
            self.kinds,
            self.n_steps,
            self._chans,
            self._measure_from,
            self._stats,
            self._step_ended,
            self._witness,
            self._lock,
            self._disk,
        )
        if autoflush:
            self._disk.start()

    def _step_now(self) -> int:
        """The step a full disk falls in: the current one, else the last ended (-1: none)."""
        if self._current is not None:
            return self._current
        return max(self._step_ended) if self._step_ended else -1

    def _drop_objects(self) -> None:
        for tb in self._tables.values():
            tb.ds = tb.buf = None
        self._state = self._summary = self._events = self._event_text = None  # type: ignore[assignment]

    # -- samples (appending.py), flushes (flushing.py)
    def write_block(
        self,
        step: int,
        kind: str,
        channel: str,
        t: ArrayLike,
        value: ArrayLike,
        valid: ArrayLike | None = None,
        units: str | None = None,
    ) -> None:
        """Append samples of one channel to a step. kind: 'channels' | 'model' | 'residual'.
        t: rig-clock seconds; value: SI units; valid: bool mask (default all valid)."""
        self._in.write_block(step, kind, channel, t, value, valid, units)

    def write(self, step: int, block: Block, kind: str = "channels") -> None:
        """Append a block (drivers.core.blocks.Block: channel, t_s, value, valid, units)."""
        self._in.write(step, block, kind)

    def flush(self) -> None:
        """Write everything to disk now (the file on disk then holds all data written so far)."""
        self._disk.flush()

    @classmethod
    def from_plan(
        cls,
        plan: Any,
        channels: Mapping[str, str],
        directory: str | os.PathLike = "sessions",
        **kw: Any,
    ) -> "SessionWriter":
        """A writer for a `rig.protocol.load.Plan`: its name, steps, protocol text and operator."""
        kw.setdefault("protocol_text", plan.text)
        kw.setdefault("operator", getattr(plan.protocol, "operator", ""))
        return cls(directory, plan.name, plan.steps, channels, **kw)

    def _sname(self, i: int) -> str:
        return f"{i:0{self._width}d}"

    # -- steps
    def begin_step(self, i: int, t_s: float | None = None) -> None:
        """Mark step i as running (t_s: its start on the rig clock)."""
        with self._lock:
            self._disk.check_open()
            self._in.check_running(i)
            self._current = i
            self._step_started[i] = (_iso(_now()), math.nan if t_s is None else float(t_s))
            self._stats.setdefault(i, {})
            self._state_row["current_step"] = i
            self._disk.write_state()
            self._disk.maybe_flush()

    def begin_measure(self, i: int, t_s: float) -> None:
        """From rig time t_s on, samples of step i count towards its summary statistics
        (without it, every sample of the step counts)."""
        with self._lock:
            self._in.check_step(i)
            self._measure_from[i] = float(t_s)

    def end_step(
        self,
        i: int,
        status: str = "completed",
        results: Mapping[str, float] | None = None,
        reason: str = "",
        t_s: float | None = None,
    ) -> None:
        """End step i: append its row to /summary (setpoints, statistics, results) and flush.
        status: 'completed', 'aborted', 'failed' or 'incomplete'. Unknown result names are errors."""
        with self._lock:
            self._disk.check_open()
            self._in.check_running(i)
            if status not in STEP_STATUSES:
                raise ValueError(f"step status must be one of {STEP_STATUSES}, not {status!r}")
            results = dict(results or {})
            unknown = set(results) - set(self.results)
            if unknown:
                raise ValueError(
                    f"results not declared: {sorted(unknown)} (declared: {list(self.results)})"
                )
            row = self._summary_row(i, status, reason, t_s, results)
            n = self._summary.shape[0]
            with self._disk.full_guard():
                self._summary.resize((n + 1,))
                self._summary[n] = row
            self._close_step(i, status)

    def _summary_row(
        self, i: int, status: str, reason: str, t_s: float | None, results: Mapping[str, float]
    ) -> np.ndarray:
        started, t0 = self._step_started.get(i, ("", math.nan))
        n = sum(c.n for c in self._chans_of.get(i, ()))
        return summary_row(
            self._summary_dt,
            StepEnd(i, status, reason, started, t0, math.nan if t_s is None else float(t_s), n),
            self.steps[i],
            self._stats.get(i, {}),
            results,
        )

    def _close_step(self, i: int, status: str) -> None:
        """After step i's summary row: its pending rows to the file, its tables let go, /state
        brought up to date, flushed."""
        self._step_ended.add(i)
        self._disk.put_pending(i)
        for tb in self._tables_of.pop(i, ()):  # nothing more goes to this step
            tb.ds, tb.buf = None, None
        # its tables and channels let go: kept, a soak's 8000 steps grew the rig's memory by
        # their sample counters (~22 a step, 0.7 kB; tracemalloc, 2026-12-24)
        for tkey in self._table_keys_of.pop(i, ()):
            del self._tables[tkey]
        for ckey in self._chan_keys_of.pop(i, ()):
            del self._chans[ckey]
        self._chans_of.pop(i, None)
        release_free_lists()  # what HDF5 freed of them, back to the heap (rig.session.freelists)
        self._disk.written.discard(i)
        self._witness.drop(i)
        for kept in (self._stats, self._step_started, self._measure_from):  # in /summary now
            kept.pop(i, None)
        if status in ("completed", "invalid_data"):  # run through, its data on record
            self._state_row["steps_done"] += 1
        if self._current == i:
            self._current = None
            self._state_row["current_step"] = -1
        self._state_row["samples"] = self._disk.samples
        self._disk.write_state()
        self._disk.flush_locked()

    def event(
        self, kind: str, message: str, t_s: float | None = None, step: int | None = None
    ) -> None:
        """Record an event (a trip, a prompt answered, ...) in /events and flush at once."""
        with self._lock:
            self._disk.check_open()
            with self._disk.full_guard():
                append_event(
                    self._events, self._event_text, event_row(kind, message, t_s, step), message
                )
            self._disk.flush_locked()

    def commissioning(self, checks: Sequence[Mapping[str, Any]], probe: Any, samples: Any) -> None:
        """The checks before the first step to /commissioning (rig.session.commissioning)."""
        with self._lock:
            self._disk.check_open()
            with self._disk.full_guard():
                self._commissioning.append(checks, probe, samples)
            self._disk.flush_locked()

    def discard_measure(self, i: int) -> None:
        """Step i's measurement so far does not count (a suspended step, re-run from its
        settle): its statistics start again at its next begin_measure."""
        with self._lock:
            self._in.check_step(i)
            self._stats[i] = {}
            self._measure_from[i] = math.inf

    def set_suspended(self, cause: str | None) -> None:
        """/state says `suspended` with the cause (None: `running` again), flushed at once."""
        with self._lock:
            self._disk.check_open()
            self._state_row["status"] = b"suspended" if cause is not None else b"running"
            self._state_row["reason"] = (cause or "").encode("utf-8")[:_S_REASON]
            self._disk.write_state()
            self._disk.flush_locked()

    # -- closing
    def close(self, status: str = "completed", reason: str = "") -> Path:
        """End the session: status 'completed', 'aborted' or 'failed' (with the reason). A step
        still running is ended as 'incomplete' (completed session) or with the session's status.
        Returns the file's path. Calling it again does nothing."""
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, not {status!r}")
        with self._lock:
            if self._disk.closed:  # also after a full disk: closed there, as `failed`
                return self.path
            if self._current is not None:
                self.end_step(
                    self._current, "incomplete" if status == "completed" else status, reason=reason
                )
            mark_ended(self._state_row, status, reason)
            self._disk.close()
            if self.compact:
                self.compacted = compact_file(self.path)
        self._disk.join(timeout=5)
        return self.path

    @property
    def closed(self) -> bool:
        return self._disk.closed

    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._disk.closed:
            return
        if et is None:
            self.close("completed")
        elif issubclass(et, KeyboardInterrupt):
            self.close("aborted", "interrupted (Ctrl-C)")
        else:
            self.close("failed", f"{et.__name__}: {ev}")

    def __del__(self) -> None:  # pragma: no cover - a last resort; the runner closes explicitly
        with contextlib.suppress(Exception):  # at interpreter exit nothing can be reported
            if not self._disk.closed:  # (no _disk: the writer was never made)
                self._disk.stop()
