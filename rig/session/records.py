"""The session's small records, which change while it runs (attributes cannot under SWMR):
/state (one row, overwritten), /summary (a row per ended step: times, setpoints, statistics,
results) and /events with /event_text (a row per event, its whole message in the text).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from dataclasses import dataclass
from typing import Any, Mapping

import h5py
import numpy as np

from rig.session.layout import (
    _EVENT_DT,
    _S_KIND,
    _S_MSG,
    _S_REASON,
    _S_STATUS,
    _S_TIME,
    _STATE_DT,
    _STEP_NUMERIC,
    _fixed,
    _iso,
    _now,
    field_names,
)
from rig.session.tables import _Stats


def summary_layout(
    channels: Mapping[str, str], results: Mapping[str, str]
) -> tuple[np.dtype, dict[str, str]]:
    """/summary's record (fixed columns, setpoints, per-channel statistics, results) and its
    columns' units."""
    stat_cols = [f"{c}_{s}" for c in channels for s in ("mean", "min", "max")]
    cols: list[tuple[str, str]] = [
        ("index", "i4"),
        ("status", f"S{_S_STATUS}"),
        ("reason", f"S{_S_REASON}"),
        ("started", f"S{_S_TIME}"),
        ("ended", f"S{_S_TIME}"),
        ("t_start_s", "f8"),
        ("t_end_s", "f8"),
        ("n_samples", "i8"),
    ]
    cols += [(k, "f8") for k in _STEP_NUMERIC]
    cols += [(k, "f8") for k in stat_cols]
    cols += [(k, "f8") for k in results]
    names = [c for c, _ in cols]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise ValueError(f"summary column names collide: {sorted(dup)}")
    units = {
        "t_start_s": "s",
        "t_end_s": "s",
        "frequency_hz": "Hz",
        "vpp_v": "V",
        "bias_v": "V",
        "accumulator_pa": "Pa",
        "load_kg": "kg",
        "ramp_s": "s",
        "settle_s": "s",
        "measure_s": "s",
        "n_samples": "1",
    }
    for c, u in channels.items():
        for s in ("mean", "min", "max"):
            units[f"{c}_{s}"] = u
    units.update(results)
    return np.dtype(cols), units


@dataclass
class Records:
    """The session's small mutable datasets (attributes cannot change under SWMR)."""

    state: h5py.Dataset
    summary: h5py.Dataset
    events: h5py.Dataset
    event_text: h5py.Dataset


def create_records(
    f: h5py.File, summary_dt: np.dtype, units: Mapping[str, str], n_steps: int, deflate_level: int
) -> Records:
    st = f.create_dataset(
        "state", shape=(1,), maxshape=(1,), chunks=(1,), dtype=_STATE_DT, fletcher32=True
    )
    st.attrs["doc"] = "mutable session state, overwritten in place (attributes can't be under SWMR)"
    filt = {
        "shuffle": True,
        "compression": "gzip",
        "compression_opts": int(deflate_level),
        "fletcher32": True,
    }
    sm = f.create_dataset(
        "summary",
        shape=(0,),
        maxshape=(None,),
        chunks=(max(1, min(256, n_steps or 1)),),
        dtype=summary_dt,
        **filt,
    )
    sm.attrs["units"] = json.dumps(units)
    sm.attrs["doc"] = "one row per ended step, appended as steps end"
    ev = f.create_dataset(
        "events", shape=(0,), maxshape=(None,), chunks=(64,), dtype=_EVENT_DT, **filt
    )
    ev.attrs["doc"] = (
        "trips, prompts, operator actions and other events, appended; "
        "message holds the first 256 bytes, the whole message is "
        "event_text[text_offset:text_offset + text_bytes] (UTF-8)"
    )
    et = f.create_dataset(
        "event_text", shape=(0,), maxshape=(None,), chunks=(4096,), dtype="u1", **filt
    )
    et.attrs["doc"] = "the events' messages in full, UTF-8 bytes, appended (see /events)"
    return Records(st, sm, ev, et)


def new_state_row(started: _dt.datetime) -> np.ndarray:
    """/state of a session just begun: running, no step yet."""
    row = np.zeros((), _STATE_DT)
    row["status"] = b"running"
    row["started"] = _fixed(_iso(started), _S_TIME)
    row["current_step"] = -1
    return row


def mark_ended(row: np.ndarray, status: str, reason: str) -> None:
    """/state's row of a session ending now with status and reason."""
    row["status"] = _fixed(status, _S_STATUS)
    row["reason"] = _fixed(reason, _S_REASON)
    row["ended"] = _fixed(_iso(_now()), _S_TIME)


@dataclass(frozen=True)
class StepEnd:
    """How a step ended, for its /summary row."""

    index: int
    status: str
    reason: str
    started: str  # ISO time it began ('' if never begun)
    t_start_s: float  # rig clock
    t_end_s: float
    n_samples: int  # measured samples, all channels


def summary_row(
    dt: np.dtype,
    end: StepEnd,
    step: Mapping[str, Any],
    stats: Mapping[str, _Stats],
    results: Mapping[str, float],
) -> np.ndarray:
    """A step's /summary row: its times, setpoints, statistics and results (NaN if none)."""
    row = np.zeros((), dt)
    for name in field_names(dt):
        if dt[name].kind == "f":
            row[name] = np.nan
    row["index"] = end.index
    row["status"] = _fixed(end.status, _S_STATUS)
    row["reason"] = _fixed(end.reason, _S_REASON)
    row["started"] = _fixed(end.started, _S_TIME)
    row["ended"] = _fixed(_iso(_now()), _S_TIME)
    row["t_start_s"] = end.t_start_s
    row["t_end_s"] = end.t_end_s
    row["n_samples"] = end.n_samples
    for k in _STEP_NUMERIC:
        if isinstance(step.get(k), (int, float)) and not isinstance(step.get(k), bool):
            row[k] = float(step[k])
    for ch, st in stats.items():
        if st.n:
            row[f"{ch}_mean"] = st.s / st.n
            row[f"{ch}_min"] = st.lo
            row[f"{ch}_max"] = st.hi
    for k, v in results.items():
        row[k] = float(v)
    return row


def event_row(kind: str, message: str, t_s: float | None, step: int | None) -> np.ndarray:
    """An /events row; its text_offset and text_bytes are set where /event_text gets it."""
    row = np.zeros((), _EVENT_DT)
    row["t_s"] = math.nan if t_s is None else float(t_s)
    row["time"] = _fixed(_iso(_now()), _S_TIME)
    row["step"] = -1 if step is None else int(step)
    row["kind"] = _fixed(kind, _S_KIND)
    row["message"] = _fixed(message, _S_MSG)
    return row


def append_event(
    events: h5py.Dataset, event_text: h5py.Dataset, row: np.ndarray, message: str
) -> None:
    """Append an event: the whole message (a JSON record is often longer than the row's 256
    bytes) to /event_text, written before the row that points at it, then the row to /events."""
    text = str(message).encode("utf-8")
    k = event_text.shape[0]
    event_text.resize((k + len(text),))
    if text:
        event_text[k:] = np.frombuffer(text, dtype="u1")
    row["text_offset"], row["text_bytes"] = k, len(text)
    n = events.shape[0]
    events.resize((n + 1,))
    events[n] = row
