"""The offline report's reading of a session: opening it with errors that name the file, its
provenance, the swept axis and curve groups, its series by time (`SeriesReader`), and each step's
measure window (recorded, or for older sessions estimated: `measure_window`).
"""

from __future__ import annotations

import datetime as _dt
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence, TypeAlias

import numpy as np

from rig.offline.executor import StepPoint, session_points
from rig.offline.report_data import (
    HIDDEN_EVENTS,
    SETPOINTS,
    Provenance,
    ReportError,
    Series,
    Window,
)
from rig.offline.windows import measure_window_s, recorded_window, step_window

if TYPE_CHECKING:
    import h5py
    import pandas as pd

    from drivers.core.blocks import Block

    from rig.session import Session, SessionSource, StepInfo
    from rig.session.columns import Column


TABLE_SCOPES = ("channels.", "twin.")  # a step's tables (rig.session.columns.step_tables)


class ReportSession:
    """A session as the report reads it: the session's own attributes, with the ones the reader
    recomputes on every access (`steps`, `summary`, `events`: ~1 s for the 36 steps of a
    sweep) read once, and one `SeriesReader` shared by the planning and the assembly. The report
    reads a closed file; what it shows is the file as it was opened."""

    def __init__(self, s: Session) -> None:
        self.session = s
        self._kept: dict[str, Any] = {}
        self._reader: SeriesReader | None = None
        #: the step tables as the check read them (`keep_table`), each taken by `step_series`
        self.tables: dict[str, np.ndarray] = {}

    def keep_table(self, ds: h5py.Dataset, rows: np.ndarray) -> None:
        """Session.check's `keep`: a step's table (`channels.*`, `twin.*`) as read, which
        `step_series` would read again."""
        parts = ds.name.split("/")
        if len(parts) == 4 and parts[1] == "steps" and parts[3].startswith(TABLE_SCOPES):
            self.tables[ds.name] = rows

    def _once(self, name: str) -> Any:
        if name not in self._kept:
            self._kept[name] = getattr(self.session, name)
        return self._kept[name]

    @property
    def steps(self) -> list[StepInfo]:
        return self._once("steps")

    @property
    def summary(self) -> pd.DataFrame:
        return self._once("summary")

    @property
    def events(self) -> pd.DataFrame:
        return self._once("events")

    @property
    def reader(self) -> SeriesReader:
        if self._reader is None:
            self._reader = SeriesReader(self)
        return self._reader

    def __getattr__(self, name: str) -> Any:
        return getattr(self.session, name)


#: a session the report reads: the file's own, or the report's wrapper around it
SessionLike: TypeAlias = "Session | ReportSession"


def reader_of(s: SessionLike) -> SeriesReader:
    """The session's SeriesReader: the one a ReportSession keeps, else a new one."""
    return s.reader if isinstance(s, ReportSession) else SeriesReader(s)


def open_session(path: "str | Path | SessionSource") -> ReportSession:
    """rig.session.open with errors that name the file (missing, not HDF5, not a session, no
    completed steps); a ReportSession."""
    from rig import session as S

    if isinstance(path, S.SessionSource):  # e.g. a catalog's session (rig.catalog.remote)
        p = Path(path.path)
        s = path.open_session()
    else:
        p = Path(path)
        if not p.exists():
            raise ReportError(f"{p}: no such file")
        if not p.is_file():
            raise ReportError(f"{p}: not a file")
        try:
            s = S.open(p)
        except ValueError as e:
            raise ReportError(str(e)) from None
    rs = ReportSession(s)
    try:  # a damaged file fails here, before any model runs; the step tables kept as read
        if isinstance(s, S.Session):
            s.check(rs.keep_table)
        else:  # a catalog's session: its own check
            s.check()
    except S.SessionFileError as e:
        s.close()
        raise ReportError(str(e)) from None
    except OSError as e:
        raise ReportError(
            f"{p}: not a meha-rig session file (cannot be read as HDF5: "
            f"{str(e).splitlines()[0] if str(e) else type(e).__name__})"
        ) from None
    try:
        points = session_points(rs)
    except Exception as e:  # noqa: BLE001 - a broken table, said plainly
        s.close()
        raise ReportError(f"{p}: its step summary cannot be read: {e}") from None
    if not points:
        status = s.status
        s.close()
        raise ReportError(f"{p}: no completed steps (session {status}): nothing to report")
    return rs


def iso_utc(t: _dt.datetime | None) -> str:
    return (
        ""
        if t is None
        else t.astimezone(_dt.timezone.utc)
        .isoformat(timespec="milliseconds")
        .replace("+00:00", "Z")
    )


def _description(protocol_text: str) -> str:
    try:
        import yaml

        doc = yaml.safe_load(protocol_text)
        return str(doc.get("description", "")) if isinstance(doc, dict) else ""
    except Exception:  # noqa: BLE001 - a description is optional
        return ""


def _files(s: SessionLike, meta: dict[str, Any], files_text: dict[str, str]) -> dict[str, dict]:
    """The session's stored files: SHA-256 as recorded, size, and whether it verifies."""
    verified = s.verify()
    sha = meta.get("sha256") or {}
    return {
        k: {
            "sha256": sha.get(k, ""),
            "bytes": len(v.encode("utf-8")),
            "verified": bool(verified.get(k, False)),
        }
        for k, v in files_text.items()
    }


def _events(s: SessionLike) -> list[dict[str, Any]]:
    """The session's events the report lists (all but the bulky HIDDEN_EVENTS)."""
    return [
        {
            "t_s": float(e["t_s"]),
            "time_utc": str(e["time"]),
            "step": int(e["step"]),
            "kind": str(e["kind"]),
            "message": str(e["message"]),
        }
        for _, e in s.events.iterrows()
        if str(e["kind"]) not in HIDDEN_EVENTS
    ]


def _stopped_at(s: SessionLike, steps: Sequence[Any], events: Sequence[dict]) -> dict[str, Any]:
    """For a session that did not complete: the step it stopped in, why, and the events that
    say so."""
    bad = [st for st in steps if st.status not in ("completed", "not run")]
    st = bad[0] if bad else None
    kinds = {"trip", "aborted", "failed", "error", "interrupted", "residual_abort"}
    stopped = {
        "step": st.index if st else None,
        "step_status": st.status if st else None,
        "step_label": (st.attrs.get("label") or "") if st else None,
        "reason": s.reason or (st.results.get("reason", "") if st else ""),
        "events": [e for e in events if e["kind"] in kinds],
    }
    if s.status == "crashed" and not stopped["reason"]:
        stopped["reason"] = "the writer stopped without closing the file (killed or lost power)"
    return stopped


def provenance(s: SessionLike) -> Provenance:
    """Who, what and how of a session; for one that did not complete, where it stopped and why."""
    meta = s.meta
    files_text = s.files
    files = _files(s, meta, files_text)
    steps = s.steps
    done = [st for st in steps if st.status == "completed"]
    events = _events(s)
    status = s.status
    # completed_with_invalid_data, completed_model_disagrees: run through, not stopped (the
    # status row gives the reason)
    stopped = _stopped_at(s, steps, events) if not status.startswith("completed") else None
    ptext = files_text.get("protocol.yaml", "")
    return Provenance(
        path=str(s.path),
        name=Path(s.path).stem,
        protocol=str(meta.get("protocol", "")),
        description=_description(ptext),
        status=status,
        reason=s.reason,
        started_utc=iso_utc(s.started),
        ended_utc=iso_utc(s.ended),
        duration_s=s.duration_s,
        n_steps=int(s.n_steps),
        steps_completed=len(done),
        package_version=str(meta.get("package_version", "")),
        git_commit=str(meta.get("git_commit", "")),
        host=str(meta.get("host", "")),
        rig=str(meta.get("rig_name", "")),
        simulated=bool(meta["rig_simulated"]) if "rig_simulated" in meta else None,
        fast=bool(meta["fast"]) if "fast" in meta else None,
        clock=str(meta["clock"]) if "clock" in meta else None,
        files=files,
        stopped_at=stopped,
        events=events,
        model_criterion=str(meta["model_criterion"]) if "model_criterion" in meta else None,
    )


def swept_axis(points: Sequence[StepPoint]) -> str:
    """The setpoint with the most distinct values (ties: frequency, load, Vpp, accumulator)."""

    def n(name: str) -> int:
        return len({round(getattr(p.conditions, name), 9) for p in points})

    return max(SETPOINTS, key=lambda a: (n(a), -SETPOINTS.index(a)))


def group_key(p: StepPoint, axis: str) -> tuple[float, ...]:
    """The other setpoints: one curve per value of them, as in the paper's figures."""
    c = p.conditions
    return tuple(round(getattr(c, a), 9) for a in SETPOINTS if a != axis)


def group_label(key: tuple[float, ...], axis: str) -> str:
    d = dict(zip([a for a in SETPOINTS if a != axis], key))
    parts = []
    if "vpp_v" in d:
        parts.append(f"{d['vpp_v']:g} Vpp" + (f" / {d['bias_v']:g} V" if "bias_v" in d else ""))
    elif "bias_v" in d:
        parts.append(f"bias {d['bias_v']:g} V")
    if "accumulator_pa" in d:
        parts.append(f"{d['accumulator_pa'] / 1e6:g} MPa")
    if "load_kg" in d:
        parts.append(f"{d['load_kg']:g} kg")
    if "frequency_hz" in d:
        parts.append(f"{d['frequency_hz']:g} Hz")
    return ", ".join(parts)


def _series(t: np.ndarray, v: np.ndarray, valid: np.ndarray) -> Series:
    return Series(np.asarray(t, float), np.where(valid, v, np.nan).astype(float))


def step_series(s: SessionLike, i: int) -> dict[tuple[int, str, str], Series]:
    """Every series of step i, {(i, channel, kind): Series}, each of the step's tables read once
    (layout 3 and 4: a table holds a clock's channels, or the twin's model and residual series)
    rather than once per channel, and its stamps decoded once rather than once per channel; the
    same rows as `Session.channel`, decoded by the reader's own `rows_channel` (layout 4: counts
    times their scale, derived residuals measured - model) from the table read once; a derived
    residual's measured channel is the one decoded here from the step's measured table, not read
    from the file again; a table the session's check read and the report kept
    (`ReportSession.tables`) is taken from there, not read again. {} where that cannot be done
    (older layouts, a step not stored): then the series are read one by one."""
    from rig.session.columns import rows_channel, stamps, step_tables
    from rig.session.layout import NOT_WRITTEN

    read = getattr(s, "_read", None)
    if getattr(s, "layout_version", 0) < 3 or read is None:
        return {}
    groups = s.file["steps"]
    names = {int(n): n for n in groups}
    if i not in names:
        return {}
    out: dict[tuple[int, str, str], Series] = {}
    blocks: dict[str, Block] = {}  # the step's measured channels as decoded here (first wins)
    tables: dict[str, np.ndarray] = getattr(s, "tables", {})
    step = step_tables(groups[names[i]], s.channels, bool(getattr(s, "_swmr", False)))
    step.sort(key=lambda dc: not dc[0].name.rsplit("/", 1)[-1].startswith("channels."))
    for ds, cols in step:  # the measured tables first: a derived residual needs its channel
        kept = tables.pop(ds.name, None)  # as the check read it, else read now
        rows = kept if kept is not None else read(ds, np.s_[:], ds.name)
        t = stamps(ds, rows) if cols else rows[:0]
        for c in cols:
            written = np.flatnonzero(rows[c.valid] != NOT_WRITTEN)  # as rows_written counts
            n = int(written[-1]) + 1 if written.size else 0

            def measured(c: Column = c) -> Block:  # a derived residual's measured channel
                got = blocks.get(c.channel)  # decoded above: what Session.channel gives
                return got if got is not None else s.channel(i, c.channel)

            ch = rows_channel(ds, c, rows[:n], t[:n], measured)
            if c.kind == "channels":
                blocks.setdefault(c.channel, ch)
            out[(i, c.channel, c.kind)] = _series(ch.t_s, ch.value, ch.valid)
    return out


class SeriesReader:
    """Cached reads of a session's per-step series, selected by time across neighbouring steps
    (a step's samples near its ends can be stored in the next or the previous step's group)."""

    def __init__(self, s: SessionLike) -> None:
        self.s = s
        self.kinds = s.channels
        self.indices = {st.index for st in s.steps if st.n_samples > 0}
        self._cache: dict[tuple[int, str, str], Series | None] = {}
        self._tabled: set[int] = set()  # steps whose tables were read at once (step_series)

    def raw(self, i: int, name: str, kind: str) -> Series | None:
        """Step i's whole series `name` of `kind` as stored (None if it has none)."""
        key = (i, name, kind)
        if key not in self._cache and i not in self._tabled:
            self._tabled.add(i)
            self._cache.update(step_series(self.s, i))
        if key not in self._cache:
            try:
                c = self.s.channel(i, name, kind)
                self._cache[key] = _series(c.t_s, c.value, c.valid)
            except (KeyError, IndexError):
                self._cache[key] = None
        return self._cache[key]

    def has(self, kind: str, name: str) -> bool:
        return name in self.kinds.get(kind, {})

    def window(self, i: int, name: str, kind: str, t0: float, t1: float, around: int = 1) -> Series:
        raws = [
            self.raw(j, name, kind) for j in range(i - around, i + around + 1) if j in self.indices
        ]
        parts = [p for p in raws if p is not None and p.t.size]
        if not parts:
            return Series(np.empty(0), np.empty(0))
        t = np.concatenate([p.t for p in parts])
        v = np.concatenate([p.v for p in parts])
        sel = (t >= t0) & (t <= t1)
        t, v = t[sel], v[sel]
        order = np.argsort(t, kind="stable")
        t, v = t[order], v[order]
        keep = np.concatenate([[True], np.diff(t) > 0]) if t.size else np.empty(0, bool)
        return Series(t[keep], v[keep])


def _nominal_s(p: StepPoint) -> float:
    """A step's planned rig time: settle + measure (+ the ramp, in sessions recorded before the
    ramp became part of the settle)."""
    return p.lead_s + (p.measure_s if math.isfinite(p.measure_s) else 0.0)


def step_overhead_s(points: Sequence[StepPoint], last: int | None) -> float:
    """The least time a step took beyond its planned time (t_end_s - t_start_s -
    nominal) among the session's other steps: the steps without operator prompts take that."""
    over = [
        float(p.measured.get("t_end_s", math.nan))
        - float(p.measured.get("t_start_s", math.nan))
        - _nominal_s(p)
        for p in points
        if p.index != last
    ]
    over = [x for x in over if math.isfinite(x) and x >= 0]
    return min(over) if over else 0.0


def measure_window(
    reader: SeriesReader,
    p: StepPoint,
    last: bool,
    safe_state_t: Sequence[float],
    overhead_s: float = 0.0,
) -> Window:
    """The measure window the runner recorded (`measure_start_s`, `measure_end_s`); in older
    sessions [t1 - measure_s, t1]: t1 is the step's end (`t_end_s`). The session's last step stays open
    until the safe state, so there t1 is the end of its live-twin model series (the twin stops at
    the end of the measure window) or, without one, `estimated`: the step's start + its planned
    time (settle + measure) + the least overhead of the other steps, at most the safe state."""
    rec = recorded_window(p)
    if rec is not None:  # what Session.measure_window gives then, without reading the file again
        return Window(rec[0], rec[1], False)
    if not last:
        w = step_window(reader.s, p)
        return Window(w.t0_s, w.t1_s, False)
    t_end = float(p.measured.get("t_end_s", math.nan))
    t_start = float(p.measured.get("t_start_s", math.nan))
    m = reader.raw(p.index, "x_L", "model") if reader.has("model", "x_L") else None
    if m is not None and np.isfinite(m.v).any():
        t0, t1 = measure_window_s(p, min(t_end, float(m.t[np.isfinite(m.v)][-1])))
        return Window(t0, t1, False)
    off = drive_off_s(reader, p, t_start, t_end)
    if off is None:
        later = [t for t in safe_state_t if t >= t_start]
        off = min([t_start + _nominal_s(p) + overhead_s] + later[:1])
    t0, t1 = measure_window_s(p, min(t_end, off))
    return Window(t0, t1, True)


def drive_off_s(reader: SeriesReader, p: StepPoint, t0: float, t1: float) -> float | None:
    """When the drive stopped in [t0, t1], from the measured coil current: the end of the last
    pump period whose peak-to-peak current is at least half the step's median; None if it cannot
    be told (no current, no drive, or it never stopped)."""
    f = p.conditions.frequency_hz
    ser = reader.window(p.index, "i_coil", "channels", t0, t1, around=0)
    ok = np.isfinite(ser.v)
    if f <= 0 or ok.sum() < 16:
        return None
    t, v = ser.t[ok], ser.v[ok]
    period = 1.0 / f
    k = np.floor((t - t[0]) / period).astype(int)
    edges = np.flatnonzero(np.diff(k)) + 1
    starts = np.concatenate([[0], edges])
    ptp = np.maximum.reduceat(v, starts) - np.minimum.reduceat(v, starts)
    if ptp.size < 4:
        return None
    on = ptp >= 0.5 * float(np.median(ptp))
    if on[-1] or not on.any():
        return None
    j = int(np.flatnonzero(on)[-1])
    return float(t[0] + (k[starts[j]] + 1) * period)


def cycles_of(w: Window, frequency_hz: float) -> Window:
    """The longest stretch of whole pump cycles in the window, ending at its end."""
    if frequency_hz <= 0:
        return w
    period = 1.0 / frequency_hz
    n = int(math.floor((w.t1_s - w.t0_s) / period + 1e-9))
    return Window(w.t1_s - n * period, w.t1_s, w.estimated) if n > 0 else w
