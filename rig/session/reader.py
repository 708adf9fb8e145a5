"""The session reader: s = rig.session.open(path) (also opens files left by a crash);
    s.meta, s.status, s.steps, s.step(3) -> DataFrame, s.summary -> DataFrame, s.events
    s.measure_window(3) -> MeasureWindow, s.series(3, "p_h") -> the channel in that window

A file left by a crash keeps HDF5's "open for SWMR writing" flag, which plain HDF5 readers
refuse: `rig.session.recover` clears it once the writer is gone (`rig recover`, `rig sessions`).
Untrusted files (truncated, corrupted, foreign) give `SessionFileError`, one line naming the file.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import socket
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import h5py
import numpy as np

from drivers.core.blocks import Block

from rig.session.layout import (
    HEARTBEAT_STALE_S,
    KINDS,
    LIVE_STATUSES,
    SessionFileError,
    _first_line,
    _now,
    _parse_iso,
    _text,
    field_names,
)
from rig.session.columns import (
    Column,
    legacy_channel,
    legacy_samples,
    rows_written,
    table_rows_written,
    step_tables,
    table_channel,
)
from rig.session.frames import (
    channels_frame,
    events_frame,
    residual_windows_frame,
    safe_attempts_frame,
    summary_frame,
    suspensions_frame,
)
from rig.session.series import MeasureWindow, cut, window_of
from rig.session.stepinfo import StepInfo, step_info
from rig.session.superblock import _check_superblock

if TYPE_CHECKING:  # (imported where a frame is made: rig.session.frames)
    import pandas as pd


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True


class Session:
    """A session file opened for reading (`rig.session.open`). Works on closed files, on files
    still being written (SWMR: call `refresh()` to see new data) and on files left by a crash."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        # the superblock first: a truncated file opened for SWMR reading makes HDF5 retry its
        # reads (for minutes); SWMR only for a file whose writer is (or was) writing it
        sb = _check_superblock(self.path)
        self._swmr = sb.swmr_writing
        try:
            self._f = h5py.File(self.path, "r", swmr=self._swmr)
        except OSError as e:
            raise SessionFileError(
                f"{self.path}: cannot be opened as HDF5 ({_first_line(e)})"
            ) from None
        try:
            layout = self._f.attrs.get("layout")
        except (OSError, RuntimeError, KeyError) as e:
            self._f.close()
            raise SessionFileError(f"{self.path}: damaged ({_first_line(e)})") from None
        if layout not in ("meha-rig session", b"meha-rig session"):
            self._f.close()
            raise SessionFileError(
                f"{self.path}: not a meha-rig session file (an HDF5 file "
                f"without the session layout)"
            )
        try:
            missing = [n for n in ("state", "summary", "steps", "meta") if n not in self._f]
            if missing:
                raise KeyError(f"no /{', /'.join(missing)}")
            _check_shapes(self._f)
            self.state  # noqa: B018 - reads /state: damaged or not
            self.layout_version = int(self._f.attrs.get("layout_version", 1))
        except (OSError, RuntimeError, KeyError, ValueError, IndexError) as e:
            self._f.close()
            raise SessionFileError(f"{self.path}: damaged: {_first_line(e)}") from None

    # -- basics
    def check(self, keep: Callable[[h5py.Dataset, np.ndarray], None] = lambda d, r: None) -> None:
        """Read every dataset once (each chunk's fletcher32 checksum and deflate stream checked),
        each given to keep(dataset, rows) as read: SessionFileError names the first damaged one.
        Commands that read a whole session (report, fit, replay) call it first: fails at once."""

        def visit(name: str, obj: h5py.HLObject) -> None:
            if isinstance(obj, h5py.Dataset):
                if self._swmr:
                    obj.refresh()
                keep(obj, self._read(obj))

        try:
            self._f.visititems(visit)
        except (OSError, RuntimeError, KeyError) as e:  # a damaged group or object header
            raise SessionFileError(f"{self.path}: damaged ({_first_line(e)})") from None

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<Session {self.path.name}: {self.protocol}, {self.status}>"

    @property
    def file(self) -> h5py.File:
        return self._f

    def _ds(self, name: str) -> h5py.Dataset:
        ds = self._f[name]
        if self._swmr:
            ds.refresh()
        return ds

    def _read(self, ds: Any, sel: Any = (), name: str | None = None) -> np.ndarray:
        """ds[sel] (a dataset or its fields), a damaged chunk (fletcher32, deflate) said as
        SessionFileError."""
        try:
            return ds[sel]
        except (OSError, RuntimeError, ValueError) as e:
            raise SessionFileError(
                f"{self.path}: {name or ds.name} cannot be read, the file is "
                f"damaged ({_first_line(e)})"
            ) from None

    def refresh(self) -> None:
        """Nothing to do: every read refreshes the datasets it touches (SWMR)."""

    @property
    def state(self) -> dict[str, Any]:
        row = self._read(self._ds("state"), 0)
        return {k: _text(row[k]) for k in field_names(row.dtype)}

    @property
    def meta(self) -> dict[str, Any]:
        """Root attributes (protocol, started, operator, package_version, git_commit, host, ...)
        with the live fields (status, reason, ended, steps_done) taken from /state, plus
        `files`: the texts stored under /meta, and `sha256`: theirs."""
        d = {k: _text(v) for k, v in self._f.attrs.items()}
        st = self.state
        d["stored_status"] = st["status"]
        d["status"] = self.status
        d["reason"] = st["reason"]
        d["ended"] = st["ended"]
        d["updated"] = st["updated"]
        d["steps_done"] = st["steps_done"]
        d["samples"] = st["samples"]
        for k in ("channels", "results"):
            if isinstance(d.get(k), str):
                d[k] = json.loads(d[k])
        d["files"] = self.files
        d["sha256"] = {
            k: _text(self._f["meta"][k].attrs.get("sha256", "")) for k in self._f["meta"]
        }
        return d

    @property
    def files(self) -> dict[str, str]:
        """The files stored verbatim under /meta (protocol.yaml, rig.yaml, parameters.yaml, ...)."""
        out = {}
        for k, ds in self._f["meta"].items():
            raw = self._read(ds)
            # layout 3: shape (1,), fixed-length UTF-8
            v = (raw[0] if raw.size else b"") if isinstance(raw, np.ndarray) else raw
            out[k] = _text(v) if isinstance(v, (bytes, np.bytes_)) else str(v)
        return out

    def verify(self) -> dict[str, bool]:
        """For each /meta file, whether its text still matches its SHA-256 attribute."""
        out = {}
        for k, text in self.files.items():
            want = _text(self._f["meta"][k].attrs.get("sha256", ""))
            out[k] = hashlib.sha256(text.encode("utf-8")).hexdigest() == want
        return out

    @property
    def protocol(self) -> str:
        return _text(self._f.attrs.get("protocol", ""))

    @property
    def stored_status(self) -> str:
        """The status as written: 'running' if the writer never closed the file."""
        return self.state["status"]

    @property
    def status(self) -> str:
        """'completed', 'aborted', 'failed'; 'running' while a live writer holds it; 'crashed'
        when it was left 'running' by a writer that is gone (killed, power lost)."""
        st = self.state
        if st["status"] not in LIVE_STATUSES:
            return st["status"]
        return st["status"] if self._writer_alive(st) else "crashed"

    def _writer_alive(self, st: dict[str, Any]) -> bool:
        upd = _parse_iso(st.get("updated", ""))
        fresh = upd is not None and (_now() - upd).total_seconds() < HEARTBEAT_STALE_S
        host = _text(self._f.attrs.get("host", ""))
        pid = int(self._f.attrs.get("pid", 0) or 0)
        if host == socket.gethostname() and pid:
            return fresh and _pid_alive(pid)
        return fresh

    @property
    def crashed(self) -> bool:
        return self.status == "crashed"

    @property
    def reason(self) -> str:
        st = self.state
        if st["status"] in LIVE_STATUSES and self.status == "crashed":
            return st["reason"] or (
                f"the writer stopped without closing the file (last update {st['updated']})"
            )
        return st["reason"]

    @property
    def started(self) -> _dt.datetime | None:
        return _parse_iso(_text(self._f.attrs.get("started", "")))

    @property
    def ended(self) -> _dt.datetime | None:
        """When it was closed; for a crashed or running session, its last update."""
        st = self.state
        return _parse_iso(st["ended"]) or _parse_iso(st["updated"])

    @property
    def duration_s(self) -> float | None:
        a, b = self.started, self.ended
        return (b - a).total_seconds() if a and b else None

    @property
    def n_steps(self) -> int:
        return int(self._f.attrs.get("n_steps", len(self._f["steps"])))

    @property
    def steps_done(self) -> int:
        return int(self.state["steps_done"])

    @property
    def channels(self) -> dict[str, dict[str, str]]:
        """kind -> {channel: units}"""
        return json.loads(_text(self._f.attrs.get("channels", "{}")))

    # -- tables
    def _summary_records(self) -> np.ndarray:
        return self._read(self._ds("summary"))

    @property
    def summary(self) -> pd.DataFrame:
        """One row per ended step (index: step), setpoints, statistics and results.
        Units in `df.attrs['units']`."""
        units = json.loads(_text(self._f["summary"].attrs.get("units", "{}")))
        return summary_frame(self._summary_records(), units)

    @property
    def events(self) -> pd.DataFrame:
        arr = self._read(self._ds("events"))
        text = None
        if arr.size and "text_bytes" in (arr.dtype.names or ()) and "event_text" in self._f:
            text = self._read(self._ds("event_text")).tobytes()
        return events_frame(arr, text)

    @property
    def suspensions(self) -> pd.DataFrame:
        """The run's suspensions (rig.run.suspend): one row per `suspended` event: `step`,
        `t0_s` (the condition's rig time), `t_hold_s` (the hold reached), `t1_s` (resumed; NaN
        if the run ended suspended), `cause`, `ended` ('resumed' or 'aborted'), `hold` (the drive meanwhile). The samples with
        t0_s <= t < t1_s (t_end of the step if aborted) are in their step's data but in no
        result: the step was re-run from its settle after t1_s."""
        return suspensions_frame(self.events)

    @property
    def safe_state_attempts(self) -> pd.DataFrame:
        """Every attempt of every safe state of the run (before it, after a trip, at its end):
        `t_s` (the event's rig time), `when`, `part` (generator, amplifier), `attempt`,
        `t_start_ms` and `t_end_ms` since that safe state began, `ok`, `error`. Empty for a
        session written before the attempts were recorded."""
        return safe_attempts_frame(self.events)

    @property
    def residual_windows(self) -> pd.DataFrame:
        """The live twin's residual windows (every `window_cycles` whole pump cycles of each
        measure phase): one row per window, `step`, `t0_s`, `t1_s` and, per channel, the
        residual's `<ch>_mean`, `<ch>_amp` (half the peak-to-peak) and `<ch>_rms`, in the
        channel's SI units (`df.attrs['units']`). Empty without a twin. Read from the
        `residual_windows` events (one JSON list per step; sessions of layout 1 kept only their
        first 256 bytes, so their windows are not read)."""
        ev = self.events if "event_text" in self._f else None
        return residual_windows_frame(ev, self.channels.get("residual", {}))

    def _step_group(self, i: int) -> h5py.Group:
        names = {int(n): n for n in self._f["steps"]}
        if i not in names:
            raise IndexError(f"step {i} is not in this session (0..{self.n_steps - 1})")
        return self._f["steps"][names[i]]

    @property
    def steps(self) -> list[StepInfo]:
        recs = self._summary_records()
        rows = {int(r["index"]): r for r in recs}
        names = recs.dtype.names or ()
        alive = self.stored_status in LIVE_STATUSES and self.status in LIVE_STATUSES
        out = []
        for name in sorted(self._f["steps"], key=int):
            g = self._f["steps"][name]
            i = int(name)
            a = {k: _text(v) for k, v in g.attrs.items()}
            n = self._n_samples(g)
            cur = lambda: int(self.state["current_step"])  # noqa: E731 - read only if needed
            out.append(step_info(i, a, rows.get(i), names, n, alive, cur))
        return out

    def _tables(self, g: h5py.Group) -> list[tuple[h5py.Dataset, list[Column]]]:
        return step_tables(g, self.channels, self._swmr)

    def _written(self, ds: h5py.Dataset, okfield: str) -> int:
        return rows_written(ds, okfield, self._read)

    def step_channels(self, i: int) -> dict[str, list[str]]:
        """kind -> the channels step i has data places for (declared order first)."""
        g = self._step_group(i)
        found: dict[str, list[str]] = {}
        if self.layout_version >= 3:
            for _ds, cols in self._tables(g):
                for c in cols:
                    found.setdefault(c.kind, []).append(c.channel)
        else:
            for kind in KINDS:
                if kind in g:
                    found[kind] = list(g[kind])
        out = {}
        for kind, names in found.items():
            declared = list(self.channels.get(kind, {}))
            out[kind] = [n for n in declared if n in names] + sorted(set(names) - set(declared))
        return out

    def _n_samples(self, g: h5py.Group, kind: str = "channels") -> int:
        if self.layout_version >= 3:
            return sum(
                sum(table_rows_written(ds, [c.valid for c in cols if c.kind == kind], self._read))
                for ds, cols in self._tables(g)
            )
        return legacy_samples(g, kind, self._swmr)

    # -- data
    def channel(self, i: int, name: str, kind: str = "channels") -> Block:
        """One channel of step i as arrays (time s, value float64, valid bool)."""
        g = self._step_group(i)
        if self.layout_version >= 3:
            for ds, cols in self._tables(g):
                for c in cols:
                    if c.kind == kind and c.channel == name:
                        n = self._written(ds, c.valid)
                        return table_channel(ds, c, n, self._read, lambda: self.channel(i, name))
            raise KeyError(f"step {i} has no {kind} channel {name!r}")
        return legacy_channel(g, kind, name, self._swmr, self._read)

    def step(self, i: int, kind: str = "channels", mask_invalid: bool = True) -> pd.DataFrame:
        """Step i as a DataFrame: index `time_s` (rig clock), one column per channel (SI units,
        in `df.attrs['units']`); invalid samples are NaN unless mask_invalid=False. Channels on
        different time bases are joined on time (NaN where a channel has no sample)."""
        have = self.step_channels(i)
        if kind not in have:
            raise KeyError(f"step {i} has no {kind!r} data (has: {list(have)})")
        chans = [self.channel(i, name, kind) for name in have[kind]]
        return channels_frame(chans, mask_invalid)

    # -- lookups: a step's measure window, a channel's series in it
    def measure_window(self, i: int) -> MeasureWindow:
        """Step i's measure window on the rig clock: the runner's record (`measure_start_s`,
        `measure_end_s`), or in older sessions its `measure_s` before its end (`t_end_s`; for a
        step without an end, its last measured sample), not before its start."""
        g = self._step_group(i)
        rows = self._summary_records()
        mine = rows[rows["index"] == i] if rows.size else rows
        row = (
            {n: float(mine[n][0]) for n in field_names(mine.dtype) if mine.dtype[n].kind == "f"}
            if mine.size
            else {}
        )
        measure_s = row.get("measure_s", float(_text(g.attrs.get("measure_s", math.nan))))
        last = math.nan
        if not math.isfinite(row.get("t_end_s", math.nan)):
            ends = [
                c.t_s[-1]
                for c in (self.channel(i, n) for n in self.step_channels(i).get("channels", []))
                if c.t_s.size
            ]
            last = float(max(ends)) if ends else math.nan
        return window_of(row, measure_s, last)

    def series(
        self,
        i: int,
        name: str,
        kind: str = "channels",
        window: bool | tuple[float, float] = True,
        around: int = 0,
    ) -> Block:
        """One channel of step i (times s, values in its SI units, validity, `units`) within a
        window: True, the step's `measure_window`; a (t0_s, t1_s) pair; False, the whole step.
        around=k also takes the samples of the k steps either side in that window (a step's
        samples near its ends can be stored in its neighbour's group). KeyError if step i has
        no such channel."""
        parts = []
        for j in range(i - around, i + around + 1):  # in step order: the earlier one's first
            try:
                parts.append(self.channel(j, name, kind))
            except (KeyError, IndexError):
                if j == i:
                    raise
        if window is True:
            w = self.measure_window(i)
            t0, t1 = w.t0_s, w.t1_s
        elif window is False:
            t0, t1 = -math.inf, math.inf
        else:
            t0, t1 = float(window[0]), float(window[1])
        return cut(parts, t0, t1)


#: the tables and the fields every reader needs (a /summary of strings gave tracebacks)
_TABLES: dict[str, tuple[str, ...]] = {
    "state": ("status", "steps_done"),
    "summary": ("index", "status"),  # (t_start_s and t_end_s since layout 3)
    "events": ("t_s", "kind", "message"),
}


def _check_shapes(f: h5py.File) -> None:
    """ValueError naming the first object of the layout that has the wrong kind or fields."""
    for name in ("steps", "meta"):
        if not isinstance(f.get(name, getlink=False), h5py.Group):
            raise ValueError(f"/{name} is not a group")
    for name, fields in _TABLES.items():
        ds = f.get(name)
        if ds is None and name == "events":
            continue
        if not isinstance(ds, h5py.Dataset) or ds.ndim != 1:
            raise ValueError(f"/{name} is not a one-dimensional table")
        lacking = [k for k in fields if k not in (ds.dtype.names or ())]
        if lacking:
            raise ValueError(f"/{name} is not a table with the fields {', '.join(lacking)}")
    for step in f["steps"].values():
        if not isinstance(step, h5py.Group):
            raise ValueError(f"{step.name} is not a group")


def open(path: str | os.PathLike) -> Session:  # noqa: A001 - rig.session.open, as in the issue
    """Open a session file for reading (also one still being written, or left by a crash)."""
    return Session(path)


def open_or_raise(path: str | os.PathLike, error: type[Exception]) -> Session:
    """`open`, for a command given a file: an absent file or one that is not a session raises
    `error` with one line naming the file."""
    p = Path(path)
    if not p.is_file():
        raise error(f"{p}: no such session file")
    try:
        return Session(p)
    except (OSError, ValueError) as e:
        raise error(f"{p}: not a meha-rig session file ({e})") from None
