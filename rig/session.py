"""Session files (HDF5): a crash-safe writer and a reader. The layout is in docs/sessions.md.

Writer (used by the runner; one thread writes, an internal thread flushes):

    w = SessionWriter.from_plan(plan, channels={"p_h": "Pa", ...}, directory="sessions",
                                rig_text=..., params_text=..., results={"flow_mean_m3_s": "m^3/s"})
    w.begin_step(0, t_s=rig_time)
    w.write_block(0, "channels", "p_h", t, value, valid)      # or w.write(0, block)
    w.end_step(0, "completed", results={"flow_mean_m3_s": 1.9e-5}, t_s=rig_time)
    w.close("completed")                                      # or "aborted"/"failed", reason

The file is written under SWMR (single writer, multiple readers): every group and dataset is
created from the plan before SWMR is switched on (through h5py's low-level API, with shared
property lists: a few thousand objects in ~0.1 s, see benchmarks/session.py), data are appended
to chunked, resizable datasets (each step's opened at its first write), and the file is flushed
at least once a second. A `kill -9` leaves a file that opens
(h5py needs swmr=True for it; `open()` does that) with every completed step and all data up to
the last flush. Attributes cannot be changed under SWMR, so what changes while running (the
session status, the current step, the step results) lives in small datasets: `/state`,
`/summary` and `/events`. The root attributes are brought up to date when the file is closed.

Reader:

    s = rig.session.open(path)      # also opens files left by a crash
    s.meta, s.status, s.steps, s.step(3) -> DataFrame, s.summary -> DataFrame, s.events
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import re
import socket
import subprocess
import sys
import threading
import time
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import h5py
import numpy as np
import pandas as pd
from h5py import h5a, h5d, h5g, h5p, h5s, h5t

__all__ = ["SessionWriter", "Session", "StepInfo", "Channel", "open", "list_sessions",
           "sanitize_name", "session_filename", "LAYOUT_VERSION", "STATUSES", "STEP_STATUSES",
           "KINDS"]

LAYOUT_VERSION = 2         # 2: /events rows point into /event_text for their full message
#: final statuses a session can be closed with ("running" is the status while it is written)
STATUSES = ("completed", "completed_with_invalid_data", "aborted", "failed")
#: how a step can end
STEP_STATUSES = ("completed", "invalid_data", "aborted", "failed", "incomplete")
#: kinds of per-step data: measured channels, the live twin's predictions, residuals
KINDS = ("channels", "model", "residual")
#: a session whose writer has not updated /state for this long is reported as crashed
HEARTBEAT_STALE_S = 10.0

_S_STATUS, _S_REASON, _S_TIME, _S_KIND, _S_MSG = 32, 256, 32, 32, 256
_CHANNEL_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.+-]{0,63}$")

_STATE_DT = np.dtype([("status", f"S{_S_STATUS}"), ("reason", f"S{_S_REASON}"),
                      ("started", f"S{_S_TIME}"), ("ended", f"S{_S_TIME}"),
                      ("updated", f"S{_S_TIME}"), ("current_step", "i4"),
                      ("steps_done", "i4"), ("samples", "i8")])
_EVENT_DT = np.dtype([("t_s", "f8"), ("time", f"S{_S_TIME}"), ("step", "i4"),
                      ("kind", f"S{_S_KIND}"), ("message", f"S{_S_MSG}"),
                      ("text_offset", "i8"), ("text_bytes", "i8")])
#: setpoint/duration keys of a step, in the order of the summary's columns
_STEP_NUMERIC = ("frequency_hz", "vpp_v", "bias_v", "accumulator_pa", "load_kg",
                 "ramp_s", "settle_s", "measure_s")


# --------------------------------------------------------------------------------------------
# helpers

def _now() -> _dt.datetime:
    return _dt.datetime.now(_dt.timezone.utc)


def _iso(t: _dt.datetime | None) -> str:
    if t is None:
        return ""
    return t.astimezone(_dt.timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _parse_iso(s: str) -> _dt.datetime | None:
    if not s:
        return None
    try:
        return _dt.datetime.fromisoformat(s.replace("Z", "+00:00"))
    except ValueError:
        return None


def _fixed(s: Any, n: int) -> bytes:
    """UTF-8 bytes of s, cut to at most n bytes without splitting a character."""
    b = str(s).encode("utf-8")
    if len(b) <= n:
        return b
    return b[:n].decode("utf-8", "ignore").encode("utf-8")


def _text(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.bytes_):
        return bytes(v).decode("utf-8", "replace")
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return [_text(x) for x in v.tolist()]
    return v


def sanitize_name(name: str, default: str = "session") -> str:
    """A safe file-name part: ASCII letters, digits, '_', '-', '.'; no path separators, no '..',
    no leading dot; at most 64 characters."""
    s = unicodedata.normalize("NFKD", str(name)).encode("ascii", "ignore").decode("ascii")
    s = re.sub(r"[^A-Za-z0-9_.-]+", "_", s)
    while ".." in s:
        s = s.replace("..", "_")
    s = s.strip("._-")[:64].rstrip("._-")
    return s or default


def session_filename(protocol_name: str, started: _dt.datetime, suffix: str = "") -> str:
    stamp = started.astimezone(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    return f"{stamp}_{sanitize_name(protocol_name)}{suffix}.h5"


def _package_version() -> str:
    try:
        from importlib.metadata import version
        return version("meha-rig")
    except Exception:  # noqa: BLE001
        try:
            from rig import __version__
            return __version__
        except Exception:  # noqa: BLE001
            return ""


def _git_commit() -> str:
    """The commit of the source tree this package runs from, if it is a git checkout."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=3, check=False)
        return out.stdout.strip() if out.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        return ""


def _as_text(v: str | bytes | os.PathLike) -> tuple[str, str]:
    """-> (text, source path or '')"""
    if isinstance(v, os.PathLike):
        p = Path(v)
        return p.read_bytes().decode("utf-8"), str(p)
    if isinstance(v, bytes):
        return v.decode("utf-8"), ""
    return str(v), ""


def _step_dict(step: Any) -> dict[str, Any]:
    if isinstance(step, Mapping):
        d = dict(step)
    elif hasattr(step, "as_dict"):
        d = step.as_dict()
    else:
        raise TypeError(f"a step must be a Mapping or have as_dict(), not {type(step).__name__}")
    if "accumulator_mpa" in d and "accumulator_pa" not in d:
        d["accumulator_pa"] = float(d.pop("accumulator_mpa")) * 1e6
    return d


@dataclass
class _Chan:
    """One channel of one step: its group's path; its datasets are opened at its first write
    (under SWMR) and let go when the step ends."""
    path: str
    units: str
    n: int = 0
    t: h5py.Dataset | None = None
    v: h5py.Dataset | None = None
    ok: h5py.Dataset | None = None


class _Maker:
    """Creates a session's many small objects through h5py's low-level API: one dataset-creation
    property list, one dataspace and one attribute type shared by all, no per-object Python
    wrappers. The objects are the same as h5py's high-level create_group / create_dataset(shape
    (0,), maxshape (None,), chunks, track_times=False) / attrs[...] = str would make (checked in
    tests/rig/test_session.py); the identifiers are closed at once, so that switching SWMR on does
    not have to close and reopen thousands of open objects."""

    def __init__(self, chunk: int) -> None:
        self.dcpl = h5p.create(h5p.DATASET_CREATE)
        self.dcpl.set_chunk((int(chunk),))
        self.dcpl.set_obj_track_times(False)
        self.gcpl = h5p.create(h5p.GROUP_CREATE)
        self.gcpl.set_obj_track_times(False)
        self.space = h5s.create_simple((0,), (h5s.UNLIMITED,))
        self.scalar = h5s.create_simple(())
        sdt = h5py.string_dtype("utf-8")
        self.str_file = h5t.py_create(sdt, logical=True)   # variable-length UTF-8, as h5py's attrs
        self.str_mem = h5t.py_create(sdt)
        self.types = {"f8": h5t.py_create(np.dtype("<f8"), logical=True),
                      "u1": h5t.py_create(np.dtype("u1"), logical=True)}
        self._sdt = sdt
        self._str: dict[str, np.ndarray] = {}

    def group(self, parent: Any, name: str) -> Any:
        return h5g.create(parent, name.encode("ascii"), gcpl=self.gcpl)

    def dataset(self, parent: Any, name: str, dt: str, units: str | None = None) -> None:
        d = h5d.create(parent, name.encode("ascii"), self.types[dt], self.space, dcpl=self.dcpl)
        if units is not None:
            a = h5a.create(d, b"units", self.str_file, self.scalar)
            data = self._str.get(units)
            if data is None:
                data = self._str[units] = np.array(units, dtype=self._sdt)
            a.write(data, mtype=self.str_mem)
            a.close()
        d.close()


@dataclass
class _Stats:
    n: int = 0
    s: float = 0.0
    lo: float = math.inf
    hi: float = -math.inf


# --------------------------------------------------------------------------------------------
# writer

class SessionWriter:
    """Writes one session file. Create it with the whole plan (the steps and every channel name):
    under SWMR nothing can be created once writing has begun.

    Parameters
    ----------
    directory : where the file goes (created if missing); default `sessions`.
    protocol_name : names the file: `<UTC start>_<name>.h5` (sanitised; never overwrites:
        `_2`, `_3`, ... are added when a file of that name exists).
    steps : the plan's steps (`rig.protocol.Step`, or Mappings with the same keys).
    channels : measured channel name -> units (SI), e.g. {"p_h": "Pa", "q": "m^3/s"}.
    model, residual : the same for the live twin's predictions and the residuals (optional;
        their datasets are pre-created too, so they must be known now).
    results : per-step result name -> units, the summary's extra columns, given at end_step.
    protocol_text, rig_text, params_text : stored verbatim under /meta with their SHA-256
        (text, bytes, or a path to read). `meta` adds more such files by name.
    operator, started : recorded as root attributes (started defaults to now, UTC).
    flush_interval_s : the file is flushed at least this often while open (default 0.5 s).
    """

    def __init__(self, directory: str | os.PathLike = "sessions", protocol_name: str = "session",
                 steps: Sequence[Any] = (), channels: Mapping[str, str] | None = None, *,
                 model: Mapping[str, str] | None = None,
                 residual: Mapping[str, str] | None = None,
                 results: Mapping[str, str] | None = None,
                 protocol_text: str | bytes | os.PathLike | None = None,
                 rig_text: str | bytes | os.PathLike | None = None,
                 params_text: str | bytes | os.PathLike | None = None,
                 meta: Mapping[str, str | bytes | os.PathLike] | None = None,
                 operator: str = "", started: _dt.datetime | None = None,
                 attrs: Mapping[str, Any] | None = None,
                 git_commit: str | None = None,
                 flush_interval_s: float = 0.5, chunk_samples: int = 8192,
                 autoflush: bool = True) -> None:
        self._lock = threading.RLock()
        self._closed = True
        self.protocol_name = str(protocol_name)
        self.started = started or _now()
        self.flush_interval_s = float(flush_interval_s)
        kinds = {"channels": dict(channels or {})}
        if model:
            kinds["model"] = dict(model)
        if residual:
            kinds["residual"] = dict(residual)
        for kind, chans in kinds.items():
            for name, units in chans.items():
                if not _CHANNEL_RE.match(name):
                    raise ValueError(f"{kind} channel name {name!r}: use letters, digits, _ . + - "
                                     f"(at most 64, no '/')")
                if not isinstance(units, str):
                    raise ValueError(f"{kind} channel {name!r}: units must be a string")
        self.kinds = kinds
        self.results = dict(results or {})
        self.steps = [_step_dict(s) for s in steps]
        self.n_steps = len(self.steps)
        self._width = max(3, len(str(max(self.n_steps - 1, 0))))
        files: dict[str, str | bytes | os.PathLike] = {}
        if protocol_text is not None:
            files["protocol.yaml"] = protocol_text
        if rig_text is not None:
            files["rig.yaml"] = rig_text
        if params_text is not None:
            files["parameters.yaml"] = params_text
        for k, v in (meta or {}).items():
            files[sanitize_name(k, "meta")] = v

        # -- summary columns: fixed, setpoints, per-channel statistics, results
        stat_cols = [f"{c}_{s}" for c in kinds["channels"] for s in ("mean", "min", "max")]
        cols: list[tuple[str, str]] = [
            ("index", "i4"), ("status", f"S{_S_STATUS}"), ("reason", f"S{_S_REASON}"),
            ("started", f"S{_S_TIME}"), ("ended", f"S{_S_TIME}"), ("t_start_s", "f8"),
            ("t_end_s", "f8"), ("n_samples", "i8")]
        cols += [(k, "f8") for k in _STEP_NUMERIC]
        cols += [(k, "f8") for k in stat_cols]
        cols += [(k, "f8") for k in self.results]
        names = [c for c, _ in cols]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"summary column names collide: {sorted(dup)}")
        self._summary_dt = np.dtype(cols)
        units = {"t_start_s": "s", "t_end_s": "s", "frequency_hz": "Hz", "vpp_v": "V",
                 "bias_v": "V", "accumulator_pa": "Pa", "load_kg": "kg", "ramp_s": "s",
                 "settle_s": "s", "measure_s": "s", "n_samples": "1"}
        for c, u in kinds["channels"].items():
            for s in ("mean", "min", "max"):
                units[f"{c}_{s}"] = u
        units.update(self.results)

        # -- create the file (never overwrite)
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        self.path = self._create(d)
        f = self._f
        try:
            a = f.attrs
            a["layout"] = "meha-rig session"
            a["layout_version"] = LAYOUT_VERSION
            a["protocol"] = self.protocol_name
            a["started"] = _iso(self.started)
            a["status_dataset"] = "/state"   # status, reason, ended live there (see docs)
            a["operator"] = str(operator)
            a["package_version"] = _package_version()
            a["git_commit"] = _git_commit() if git_commit is None else git_commit
            a["host"] = socket.gethostname()
            a["pid"] = os.getpid()
            a["python"] = sys.version.split()[0]
            a["h5py_version"] = h5py.version.version
            a["hdf5_version"] = h5py.version.hdf5_version
            a["n_steps"] = self.n_steps
            a["channels"] = json.dumps(kinds)
            a["results"] = json.dumps(self.results)
            for k, v in (attrs or {}).items():
                a[str(k)] = v

            m = f.create_group("meta")
            for name, v in files.items():
                text, src = _as_text(v)
                ds = m.create_dataset(name, data=text, dtype=h5py.string_dtype("utf-8"))
                ds.attrs["sha256"] = hashlib.sha256(text.encode("utf-8")).hexdigest()
                ds.attrs["bytes"] = len(text.encode("utf-8"))
                ds.attrs["source"] = src

            st = f.create_dataset("state", shape=(1,), maxshape=(1,), chunks=(1,), dtype=_STATE_DT)
            st.attrs["doc"] = "mutable session state, overwritten in place (attributes can't be under SWMR)"
            self._state = st
            self._state_row = np.zeros((), _STATE_DT)
            self._state_row["status"] = b"running"
            self._state_row["started"] = _fixed(_iso(self.started), _S_TIME)
            self._state_row["current_step"] = -1

            sm = f.create_dataset("summary", shape=(0,), maxshape=(None,),
                                  chunks=(max(1, min(256, self.n_steps or 1)),), dtype=self._summary_dt)
            sm.attrs["units"] = json.dumps(units)
            sm.attrs["doc"] = "one row per ended step, appended as steps end"
            self._summary = sm
            ev = f.create_dataset("events", shape=(0,), maxshape=(None,), chunks=(64,), dtype=_EVENT_DT)
            ev.attrs["doc"] = ("trips, prompts, operator actions and other events, appended; "
                               "message holds the first 256 bytes, the whole message is "
                               "event_text[text_offset:text_offset + text_bytes] (UTF-8)")
            self._events = ev
            et = f.create_dataset("event_text", shape=(0,), maxshape=(None,), chunks=(4096,),
                                  dtype="u1")
            et.attrs["doc"] = "the events' messages in full, UTF-8 bytes, appended (see /events)"
            self._event_text = et

            # the steps: thousands of small objects, made through the low-level API (_Maker)
            mk = _Maker(int(chunk_samples))
            self._chans: dict[tuple[int, str, str], _Chan] = {}
            steps_g = mk.group(f.id, "steps")
            for i, sd in enumerate(self.steps):
                sname = self._sname(i)
                gid = mk.group(steps_g, sname)
                ga = h5py.AttributeManager(h5py.Group(gid))
                for k, v in sd.items():
                    if v is None:
                        continue
                    if isinstance(v, (list, tuple, dict)):
                        ga[k] = json.dumps(list(v) if isinstance(v, tuple) else v)
                    else:
                        ga[k] = v
                ga["index"] = i
                for kind, chans in kinds.items():
                    kg = mk.group(gid, kind)
                    for name, u in chans.items():
                        cg = mk.group(kg, name)
                        mk.dataset(cg, "time", "f8", "s")
                        mk.dataset(cg, "value", "f8", u)
                        mk.dataset(cg, "valid", "u1")
                        cg.close()
                        self._chans[(i, kind, name)] = _Chan(f"/steps/{sname}/{kind}/{name}", u)
                    kg.close()
                del ga
                gid.close()
            steps_g.close()
            self._write_state()
            f.swmr_mode = True
            f.flush()
            self.path = self._publish(self.path)
        except BaseException:
            f.close()
            try:
                self.path.unlink()
            except OSError:
                pass
            raise
        self._closed = False
        self._last_flush = time.monotonic()
        self._dirty = False
        self._current: int | None = None
        self._step_started: dict[int, tuple[str, float]] = {}
        self._step_ended: set[int] = set()
        self._measure_from: dict[int, float] = {}
        self._stats: dict[int, dict[str, _Stats]] = {}
        self._samples = 0
        self._stop = threading.Event()
        self._flusher: threading.Thread | None = None
        if autoflush:
            self._flusher = threading.Thread(target=self._autoflush, name="session-flush",
                                             daemon=True)
            self._flusher.start()

    @classmethod
    def from_plan(cls, plan: Any, channels: Mapping[str, str], directory: str | os.PathLike = "sessions",
                  **kw: Any) -> "SessionWriter":
        """A writer for a `rig.protocol.Plan`: its name, steps, protocol text and operator."""
        kw.setdefault("protocol_text", plan.text)
        kw.setdefault("operator", getattr(plan.protocol, "operator", ""))
        return cls(directory, plan.name, plan.steps, channels, **kw)

    # -- file creation
    def _free_name(self, d: Path, start: int = 1) -> tuple[int, Path]:
        for k in range(start, 10_000):
            p = d / session_filename(self.protocol_name, self.started, "" if k == 1 else f"_{k}")
            if not p.exists():
                return k, p
        raise FileExistsError(f"no free session file name in {d}")

    def _create(self, d: Path) -> Path:
        """Create the file under a hidden temporary name; `_publish` gives it its real name once
        it is complete enough to survive a crash (SWMR on, flushed)."""
        for k in range(10_000):
            tmp = d / f".{session_filename(self.protocol_name, self.started)}.{os.getpid()}.{k}.part"
            try:
                # "x": create, fail if it exists (O_EXCL)
                self._f = h5py.File(tmp, "x", libver="latest")
                return tmp
            except FileExistsError:
                continue
            except OSError:
                if tmp.exists():
                    continue
                raise
        raise FileExistsError(f"cannot create a temporary file in {d}")

    def _publish(self, tmp: Path) -> Path:
        """Link the finished temporary file to its session name, never replacing a file."""
        k = 1
        while True:
            k, final = self._free_name(tmp.parent, k)
            try:
                os.link(tmp, final)          # fails if `final` exists: no overwrite, no race
            except FileExistsError:
                k += 1
                continue
            except OSError:                  # no hard links here: check, then rename
                if final.exists():
                    k += 1
                    continue
                os.rename(tmp, final)
                return final
            os.unlink(tmp)
            return final

    def _sname(self, i: int) -> str:
        return f"{i:0{self._width}d}"

    # -- state
    def _write_state(self) -> None:
        self._state_row["updated"] = _fixed(_iso(_now()), _S_TIME)
        self._state[0] = self._state_row

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"session {self.path.name} is closed")

    def _check_step(self, i: int) -> None:
        if not (0 <= i < self.n_steps):
            raise IndexError(f"step {i} is not in the plan (0..{self.n_steps - 1})")

    def begin_step(self, i: int, t_s: float | None = None) -> None:
        """Mark step i as running (t_s: its start on the rig clock)."""
        with self._lock:
            self._check_open()
            self._check_step(i)
            if i in self._step_ended:
                raise ValueError(f"step {i} has already ended")
            self._current = i
            self._step_started[i] = (_iso(_now()), math.nan if t_s is None else float(t_s))
            self._stats.setdefault(i, {})
            self._state_row["current_step"] = i
            self._write_state()
            self._maybe_flush()

    def begin_measure(self, i: int, t_s: float) -> None:
        """From rig time t_s on, samples of step i count towards its summary statistics
        (without it, every sample of the step counts)."""
        with self._lock:
            self._check_step(i)
            self._measure_from[i] = float(t_s)

    def write_block(self, step: int, kind: str, channel: str, t: Any, value: Any,
                    valid: Any = None, units: str | None = None) -> None:
        """Append samples of one channel to a step. kind: 'channels' | 'model' | 'residual'.
        t: rig-clock seconds; value: SI units; valid: bool mask (default all valid)."""
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        v = np.asarray(value, dtype=np.float64).reshape(-1)
        ok = (np.ones(t.shape, np.uint8) if valid is None
              else np.asarray(valid).astype(np.uint8, copy=False).reshape(-1))
        if not (t.shape == v.shape == ok.shape):
            raise ValueError(f"{channel}: time, value and valid differ in length "
                             f"({t.size}, {v.size}, {ok.size})")
        with self._lock:
            self._check_open()
            try:
                ch = self._chans[(step, kind, channel)]
            except KeyError:
                self._check_step(step)
                if kind not in self.kinds:
                    raise ValueError(f"kind {kind!r} was not declared (declared: "
                                     f"{list(self.kinds)})") from None
                raise ValueError(f"{kind} channel {channel!r} was not declared (declared: "
                                 f"{list(self.kinds[kind])})") from None
            if units is not None and units != ch.units:
                raise ValueError(f"{channel}: units {units!r}, but the channel was declared in "
                                 f"{ch.units!r}")
            if step in self._step_ended:
                raise ValueError(f"step {step} has already ended")
            n, m = ch.n, t.size
            if m:
                if ch.t is None:                 # the step's first samples: open its datasets
                    fid, base = self._f.id, ch.path.encode("ascii")
                    ch.t, ch.v, ch.ok = (h5py.Dataset(h5d.open(fid, base + leaf))
                                         for leaf in (b"/time", b"/value", b"/valid"))
                for ds, arr in ((ch.t, t), (ch.v, v), (ch.ok, ok)):
                    ds.resize((n + m,))
                    ds[n:n + m] = arr
                ch.n = n + m
                self._samples += m
                self._dirty = True
                if kind == "channels":
                    self._stat(step, channel, t, v, ok)
            self._maybe_flush()

    def write(self, step: int, block: Any, kind: str = "channels") -> None:
        """Append a block (anything with channel, t_s, value, valid, units: drivers.blocks.Block)."""
        self.write_block(step, kind, block.channel, block.t_s, block.value, block.valid,
                         getattr(block, "units", None))

    def _stat(self, step: int, channel: str, t: np.ndarray, v: np.ndarray, ok: np.ndarray) -> None:
        sel = ok.astype(bool) & np.isfinite(v)
        t0 = self._measure_from.get(step)
        if t0 is not None:
            sel &= t >= t0
        if not sel.any():
            return
        x = v[sel]
        st = self._stats.setdefault(step, {}).setdefault(channel, _Stats())
        st.n += x.size
        st.s += float(x.sum())
        st.lo = min(st.lo, float(x.min()))
        st.hi = max(st.hi, float(x.max()))

    def end_step(self, i: int, status: str = "completed", results: Mapping[str, float] | None = None,
                 reason: str = "", t_s: float | None = None) -> None:
        """End step i: append its row to /summary (setpoints, statistics, results) and flush.
        status: 'completed', 'aborted', 'failed' or 'incomplete'. Unknown result names are errors."""
        with self._lock:
            self._check_open()
            self._check_step(i)
            if i in self._step_ended:
                raise ValueError(f"step {i} has already ended")
            if status not in STEP_STATUSES:
                raise ValueError(f"step status must be one of {STEP_STATUSES}, not {status!r}")
            results = dict(results or {})
            unknown = set(results) - set(self.results)
            if unknown:
                raise ValueError(f"results not declared: {sorted(unknown)} (declared: "
                                 f"{list(self.results)})")
            row = np.zeros((), self._summary_dt)
            for name in self._summary_dt.names:
                if self._summary_dt[name].kind == "f":
                    row[name] = np.nan
            sd = self.steps[i]
            started, t0 = self._step_started.get(i, ("", math.nan))
            row["index"] = i
            row["status"] = _fixed(status, _S_STATUS)
            row["reason"] = _fixed(reason, _S_REASON)
            row["started"] = _fixed(started, _S_TIME)
            row["ended"] = _fixed(_iso(_now()), _S_TIME)
            row["t_start_s"] = t0
            row["t_end_s"] = math.nan if t_s is None else float(t_s)
            row["n_samples"] = sum(c.n for (s, k, _n), c in self._chans.items()
                                   if s == i and k == "channels")
            for k in _STEP_NUMERIC:
                if isinstance(sd.get(k), (int, float)) and not isinstance(sd.get(k), bool):
                    row[k] = float(sd[k])
            for ch, st in self._stats.get(i, {}).items():
                if st.n:
                    row[f"{ch}_mean"] = st.s / st.n
                    row[f"{ch}_min"] = st.lo
                    row[f"{ch}_max"] = st.hi
            for k, v in results.items():
                row[k] = float(v)
            n = self._summary.shape[0]
            self._summary.resize((n + 1,))
            self._summary[n] = row
            self._step_ended.add(i)
            for (s, _k, _n), c in self._chans.items():     # nothing more goes to this step
                if s == i:
                    c.t = c.v = c.ok = None
            if status in ("completed", "invalid_data"):      # run through, its data on record
                self._state_row["steps_done"] += 1
            if self._current == i:
                self._current = None
                self._state_row["current_step"] = -1
            self._state_row["samples"] = self._samples
            self._write_state()
            self._flush_locked()

    def event(self, kind: str, message: str, t_s: float | None = None, step: int | None = None) -> None:
        """Record an event (a trip, a prompt answered, ...) in /events and flush at once."""
        with self._lock:
            self._check_open()
            row = np.zeros((), _EVENT_DT)
            row["t_s"] = math.nan if t_s is None else float(t_s)
            row["time"] = _fixed(_iso(_now()), _S_TIME)
            row["step"] = -1 if step is None else int(step)
            row["kind"] = _fixed(kind, _S_KIND)
            row["message"] = _fixed(message, _S_MSG)
            text = str(message).encode("utf-8")
            # the whole message (a JSON record is often longer than the row's 256 bytes) goes
            # to /event_text, written before the row that points at it
            k = self._event_text.shape[0]
            self._event_text.resize((k + len(text),))
            if text:
                self._event_text[k:] = np.frombuffer(text, dtype="u1")
            row["text_offset"], row["text_bytes"] = k, len(text)
            n = self._events.shape[0]
            self._events.resize((n + 1,))
            self._events[n] = row
            self._flush_locked()

    # -- flushing
    def flush(self) -> None:
        """Write everything to disk now (the file on disk then holds all data written so far)."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def _flush_locked(self) -> None:
        self._state_row["samples"] = self._samples
        self._write_state()
        self._f.flush()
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

    # -- closing
    def close(self, status: str = "completed", reason: str = "") -> Path:
        """End the session: status 'completed', 'aborted' or 'failed' (with the reason). A step
        still running is ended as 'incomplete' (completed session) or with the session's status.
        Returns the file's path. Calling it again does nothing."""
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, not {status!r}")
        with self._lock:
            if self._closed:
                return self.path
            if self._current is not None:
                self.end_step(self._current, "incomplete" if status == "completed" else status,
                              reason=reason)
            ended = _iso(_now())
            self._state_row["status"] = _fixed(status, _S_STATUS)
            self._state_row["reason"] = _fixed(reason, _S_REASON)
            self._state_row["ended"] = _fixed(ended, _S_TIME)
            self._flush_locked()
            self._closed = True
            self._stop.set()
            self._f.close()
        if self._flusher is not None and self._flusher is not threading.current_thread():
            self._flusher.join(timeout=5)
        return self.path

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(self, et: Any, ev: Any, tb: Any) -> None:
        if self._closed:
            return
        if et is None:
            self.close("completed")
        elif issubclass(et, KeyboardInterrupt):
            self.close("aborted", "interrupted (Ctrl-C)")
        else:
            self.close("failed", f"{et.__name__}: {ev}")

    def __del__(self) -> None:  # pragma: no cover - a last resort; the runner closes explicitly
        try:
            if not self._closed:
                self._stop.set()
        except Exception:  # noqa: BLE001
            pass


# --------------------------------------------------------------------------------------------
# reader

@dataclass
class StepInfo:
    index: int
    setpoints: dict[str, float]           # frequency_hz, vpp_v, bias_v, accumulator_pa, load_kg
    settle_s: float
    measure_s: float
    ramp_s: float
    prompts: list[str]
    status: str                           # completed/aborted/failed/incomplete/running/not run
    n_samples: int
    results: dict[str, Any] = field(default_factory=dict)
    attrs: dict[str, Any] = field(default_factory=dict)


@dataclass
class Channel:
    name: str
    units: str
    time: np.ndarray
    value: np.ndarray
    valid: np.ndarray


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
        try:
            self._f = h5py.File(self.path, "r", swmr=True)
            self._swmr = True
        except OSError:
            self._f = h5py.File(self.path, "r")
            self._swmr = False
        if self._f.attrs.get("layout") not in ("meha-rig session", b"meha-rig session"):
            self._f.close()
            raise ValueError(f"{self.path}: not a meha-rig session file")

    # -- basics
    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *exc: Any) -> None:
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

    def refresh(self) -> None:
        """Nothing to do: every read refreshes the datasets it touches (SWMR)."""

    @property
    def state(self) -> dict[str, Any]:
        row = self._ds("state")[0]
        return {k: _text(row[k]) for k in row.dtype.names}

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
        d["sha256"] = {k: _text(self._f["meta"][k].attrs.get("sha256", "")) for k in self._f["meta"]}
        return d

    @property
    def files(self) -> dict[str, str]:
        """The files stored verbatim under /meta (protocol.yaml, rig.yaml, parameters.yaml, ...)."""
        out = {}
        for k, ds in self._f["meta"].items():
            v = ds[()]
            out[k] = v.decode("utf-8") if isinstance(v, bytes) else str(v)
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
        if st["status"] != "running":
            return st["status"]
        return "running" if self._writer_alive(st) else "crashed"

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
        if st["status"] == "running" and self.status == "crashed":
            return st["reason"] or (f"the writer stopped without closing the file "
                                    f"(last update {st['updated']})")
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
        return self._ds("summary")[()]

    @property
    def summary(self) -> pd.DataFrame:
        """One row per ended step (index: step), setpoints, statistics and results.
        Units in `df.attrs['units']`."""
        arr = self._summary_records()
        df = pd.DataFrame.from_records(arr) if arr.size else pd.DataFrame(
            {n: pd.Series(dtype=arr.dtype[n].str if arr.dtype[n].kind != "S" else object)
             for n in arr.dtype.names})
        for c in df.columns:
            if arr.dtype[c].kind == "S":
                df[c] = [_text(x) for x in df[c]]
        df = df.set_index("index")
        df.attrs["units"] = json.loads(_text(self._f["summary"].attrs.get("units", "{}")))
        return df

    @property
    def events(self) -> pd.DataFrame:
        arr = self._ds("events")[()]
        names = list(arr.dtype.names or _EVENT_DT.names)
        df = pd.DataFrame.from_records(arr) if arr.size else pd.DataFrame(columns=names)
        for c in ("time", "kind", "message"):
            if arr.size:
                df[c] = [_text(x) for x in df[c]]
        if arr.size and "text_bytes" in names and "event_text" in self._f:
            # layout 2: the whole message (layout 1 files keep their first 256 bytes only)
            text = self._ds("event_text")[()].tobytes()
            full = []
            for m, o, nb in zip(df["message"], arr["text_offset"], arr["text_bytes"]):
                chunk = text[int(o):int(o) + int(nb)]
                full.append(chunk.decode("utf-8", "replace") if len(chunk) == nb else m)
            df["message"] = full
        return df.drop(columns=[c for c in ("text_offset", "text_bytes") if c in df.columns])

    @property
    def residual_windows(self) -> pd.DataFrame:
        """The live twin's residual windows (every `window_cycles` whole pump cycles of each
        measure phase): one row per window, `step`, `t0_s`, `t1_s` and, per channel, the
        residual's `<ch>_mean`, `<ch>_amp` (half the peak-to-peak) and `<ch>_rms`, in the
        channel's SI units (`df.attrs['units']`). Empty without a twin. Read from the
        `residual_windows` events (one JSON list per step; sessions of layout 1 kept only their
        first 256 bytes, so their windows are not read)."""
        rows: list[dict[str, Any]] = []
        ev = self.events if "event_text" in self._f else pd.DataFrame(columns=["kind", "message"])
        for msg in ev.loc[ev["kind"] == "residual_windows", "message"]:
            try:
                rows.extend(json.loads(msg))
            except ValueError:
                continue
        df = pd.DataFrame(rows)
        units = {}
        chans = self.channels.get("residual", {})
        for c in df.columns:
            base = c.rsplit("_", 1)[0]
            if c in ("t0_s", "t1_s"):
                units[c] = "s"
            elif base in chans:
                units[c] = chans[base]
        df.attrs["units"] = units
        return df

    def _step_group(self, i: int) -> h5py.Group:
        names = {int(n): n for n in self._f["steps"]}
        if i not in names:
            raise IndexError(f"step {i} is not in this session (0..{self.n_steps - 1})")
        return self._f["steps"][names[i]]

    @property
    def steps(self) -> list[StepInfo]:
        rows = {int(r["index"]): r for r in self._summary_records()}
        names = self._summary_records().dtype.names or ()
        fixed = {"index", "status", "reason", "started", "ended", "t_start_s", "t_end_s", "n_samples"}
        running = self.stored_status == "running"
        alive = running and self.status == "running"
        out = []
        for name in sorted(self._f["steps"], key=int):
            g = self._f["steps"][name]
            i = int(name)
            a = {k: _text(v) for k, v in g.attrs.items()}
            prompts = a.get("prompts", "[]")
            try:
                prompts = json.loads(prompts) if isinstance(prompts, str) else list(prompts)
            except ValueError:
                prompts = [prompts]
            n = self._n_samples(g)
            if i in rows:
                r = rows[i]
                status = _text(r["status"])
                results = {k: _text(r[k]) for k in names if k not in fixed and k not in _STEP_NUMERIC}
                results.update({k: _text(r[k]) for k in ("reason", "started", "ended",
                                                         "t_start_s", "t_end_s")})
            else:
                results = {}
                cur = int(self.state["current_step"])
                if n or cur == i:
                    status = "running" if alive else "incomplete"
                else:
                    status = "not run"
            sp = {k: float(a[k]) for k in ("frequency_hz", "vpp_v", "bias_v", "accumulator_pa",
                                            "load_kg") if k in a}
            out.append(StepInfo(index=i, setpoints=sp, settle_s=float(a.get("settle_s", math.nan)),
                                measure_s=float(a.get("measure_s", math.nan)),
                                ramp_s=float(a.get("ramp_s", math.nan)), prompts=prompts,
                                status=status, n_samples=n, results=results, attrs=a))
        return out

    def _n_samples(self, g: h5py.Group, kind: str = "channels") -> int:
        if kind not in g:
            return 0
        total = 0
        for cg in g[kind].values():
            ds = cg["value"]
            if self._swmr:
                ds.refresh()
            total += ds.shape[0]
        return total

    # -- data
    def channel(self, i: int, name: str, kind: str = "channels") -> Channel:
        """One channel of step i as arrays (time s, value, valid bool)."""
        g = self._step_group(i)[kind][name]
        ds = [g[n] for n in ("time", "value", "valid")]
        if self._swmr:
            for d in ds:
                d.refresh()
        n = min(d.shape[0] for d in ds)  # a crash can leave them a block apart
        t, v, ok = (d[:n] for d in ds)
        return Channel(name, _text(ds[1].attrs.get("units", "")), t, v, ok.astype(bool))

    def step(self, i: int, kind: str = "channels", mask_invalid: bool = True) -> pd.DataFrame:
        """Step i as a DataFrame: index `time_s` (rig clock), one column per channel (SI units,
        in `df.attrs['units']`); invalid samples are NaN unless mask_invalid=False. Channels on
        different time bases are joined on time (NaN where a channel has no sample)."""
        g = self._step_group(i)
        if kind not in g:
            raise KeyError(f"step {i} has no {kind!r} data (has: {list(g)})")
        declared = list(self.channels.get(kind, {}))
        names = [n for n in declared if n in g[kind]] + sorted(set(g[kind]) - set(declared))
        chans = [self.channel(i, name, kind) for name in names]
        units = {c.name: c.units for c in chans}
        if not chans:
            df = pd.DataFrame(index=pd.Index([], name="time_s", dtype="f8"))
        else:
            vals = {}
            for c in chans:
                v = c.value.copy()
                if mask_invalid:
                    v[~c.valid] = np.nan
                vals[c.name] = v
            t0 = chans[0].time
            if all(c.time.shape == t0.shape and np.array_equal(c.time, t0) for c in chans):
                df = pd.DataFrame(vals, index=pd.Index(t0, name="time_s"))
            else:
                series = []
                for c in chans:
                    s = pd.Series(vals[c.name], index=c.time, name=c.name)
                    series.append(s[~s.index.duplicated(keep="last")])
                df = pd.concat(series, axis=1).sort_index()
                df.index.name = "time_s"
        df.attrs["units"] = units
        return df


def open(path: str | os.PathLike) -> Session:  # noqa: A001 - rig.session.open, as in the issue
    """Open a session file for reading (also one still being written, or left by a crash)."""
    return Session(path)


def list_sessions(directory: str | os.PathLike = "sessions") -> list[Path]:
    d = Path(directory)
    if d.is_file():
        return [d]
    return sorted(p for p in d.glob("*.h5") if p.is_file())
