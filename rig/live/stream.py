"""Live streaming to the rerun viewer (rerun-sdk 0.41): measured, model and residual series, step
boundaries and setpoints, and the sweep curve. The entity tree and the sinks are in docs/rerun.md.

    s = Stream("save", path=session_path.with_suffix(".rrd"))   # or Stream(default_sink(), ...)
    s.log_step(0, {"frequency_hz": 200, "vpp_v": 4, ...}, t_s=clock.now())
    s.log_blocks("measured", blocks)          # drivers.blocks.Block list; never blocks
    s.log_blocks("model", model_blocks); s.log_blocks("residual", residual_blocks)
    s.log_step_end(0, "completed", t_s=clock.now())
    s.log_sweep_point("load_kg", 4.0, measured_lpm=0.52, model_lpm=0.55, step=0)
    s.close()                                 # flushes; a saved .rrd gets its footer

The viewer may skip, the test never waits for it (DESIGN.md): every `log_*` call only puts an
item on a bounded queue and returns; one worker thread owns the rerun `RecordingStream`, batches
the queued blocks per entity and sends each batch with one `send_columns` call (a rerun call
costs ~50 us whatever its size). When the queue is full the *oldest* data blocks are dropped and
counted (`stats`); step, event and sweep items are never dropped. Every rerun call is made in the
worker and wrapped: an error is counted, reported once (log warning) and never raised into the
caller. The HDF5 session is written elsewhere and never drops anything.
"""
from __future__ import annotations

import atexit
import contextlib
import logging
import math
import os
import socket
import threading
import time
import warnings
import weakref
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

__all__ = ["Stream", "StreamStats", "SINKS", "KINDS", "default_sink", "has_display",
           "rrd_path_for", "entity_path", "group_of", "display_units", "to_display", "free_local_port",
           "build_blueprint", "RIG_TIME", "STEP_TIMELINE", "APPLICATION_ID"]

log = logging.getLogger("rig.live.stream")

#: the sinks a Stream can have
SINKS = ("spawn", "save", "connect", "serve", "off")
#: the kinds of series: measured (a session's "channels"), model (the twin), residual
KINDS = ("measured", "model", "residual")
_KIND_ALIASES = {"measured": "measured", "channels": "measured", "model": "model",
                 "residual": "residual"}
APPLICATION_ID = "meha-rig"
#: the timeline of every series: rig-clock time as a duration (integer nanoseconds)
RIG_TIME = "rig_time"
#: the timeline of step boundaries, setpoints and the sweep curve: the step index
STEP_TIMELINE = "step"

# SI units of a channel -> (quantity group, display units, multiplier, divisor): the value shown
# is SI value * multiplier / divisor (a divisor where it keeps decimal values exact: 4e5 Pa / 1e6
# is 0.4 MPa, while 4e5 * 1e-6 is 0.39999999999999997)
_UNITS: dict[str, tuple[str, str, float, float]] = {
    "Pa": ("pressure", "MPa", 1.0, 1e6),
    "m": ("position", "mm", 1e3, 1.0),
    "m/s": ("velocity", "mm/s", 1e3, 1.0),
    "A": ("coil", "A", 1.0, 1.0),
    "V": ("coil", "V", 1.0, 1.0),
    "m^3/s": ("flow", "L/min", 6e4, 1.0),
    "m^3": ("volume", "mL", 1e6, 1.0),
    "K": ("temperature", "K", 1.0, 1.0),
}
# the rig's own channel names (drivers/rig.py) and their groups, whatever units they come in
_NAME_GROUP = {"p_ch": "pressure", "p_h": "pressure", "p_l": "pressure", "p_acc": "pressure",
               "x_L": "position", "v_L": "velocity", "i_coil": "coil", "u_coil": "coil",
               "flow": "flow", "q": "flow", "volume": "volume"}
#: the channels of the built-in rig (drivers/rig.py), used for the blueprint when none are given
RIG_CHANNELS = {"p_ch": "Pa", "p_h": "Pa", "p_l": "Pa", "p_acc": "Pa", "x_L": "m", "v_L": "m/s",
                "i_coil": "A", "u_coil": "V", "flow": "m^3/s", "volume": "m^3"}
_GROUP_ORDER = ("pressure", "flow", "position", "velocity", "coil", "volume", "temperature",
                "other")
# setpoint names -> (display name, factor): the accumulator is shown in MPa like the pressures
_SETPOINT_DISPLAY = {"accumulator_pa": ("accumulator_mpa", "Pa")}
# keys of Step.as_dict() that are not setpoints: not plotted
_NOT_SETPOINTS = {"index", "sweep", "repeat", "label", "prompts", "ramp_s", "settle_s",
                  "measure_s"}
_KIND_COLOR = {"measured": (31, 119, 180), "model": (255, 127, 14), "residual": (44, 160, 44)}


_LIVE: "weakref.WeakSet[Stream]" = weakref.WeakSet()
_ATEXIT = False


def _close_all() -> None:
    """Streams left open at exit are closed (briefly), so a saved .rrd still gets its footer."""
    for st in list(_LIVE):
        try:
            st.close(timeout=3.0)
        except Exception:  # noqa: BLE001
            pass


def has_display(env: Mapping[str, str] | None = None) -> bool:
    """Whether a viewer window can be opened here (DISPLAY or WAYLAND_DISPLAY is set)."""
    env = os.environ if env is None else env
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def default_sink(env: Mapping[str, str] | None = None) -> str:
    """`spawn` when a display is present, else `save` (an .rrd beside the session)."""
    return "spawn" if has_display(env) else "save"


def rrd_path_for(session_path: str | os.PathLike) -> Path:
    """The default .rrd of a session: beside its .h5, same name."""
    return Path(session_path).with_suffix(".rrd")


def group_of(channel: str, units: str = "") -> str:
    """The quantity group of a channel: pressure, position, velocity, coil, flow, volume, ..."""
    if channel in _NAME_GROUP:
        return _NAME_GROUP[channel]
    return _UNITS[units][0] if units in _UNITS else "other"


def display_units(units: str) -> tuple[str, float]:
    """(display units, factor): the value shown is about SI value x factor (Pa -> MPa, m^3/s ->
    L/min, m -> mm, m/s -> mm/s, m^3 -> mL; A, V, K and unknown units unchanged). The exact
    conversion is `to_display`."""
    u = _UNITS.get(units)
    return (u[1], u[2] / u[3]) if u else (units, 1.0)


def to_display(units: str, value: Any) -> Any:
    """SI values (float or array) in the display units of `units` (see display_units)."""
    u = _UNITS.get(units)
    if u is None:
        return value
    v = value * u[2] if u[2] != 1.0 else value
    return v / u[3] if u[3] != 1.0 else v


def entity_path(kind: str, channel: str, units: str = "") -> str:
    """/<kind>/<group>/<channel>, e.g. /measured/pressure/p_h; kind "channels" means measured."""
    k = _KIND_ALIASES.get(kind)
    if k is None:
        raise ValueError(f"kind must be one of {KINDS}, not {kind!r}")
    return f"/{k}/{group_of(channel, units)}/{channel}"


def free_local_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on `host` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _g(x: float) -> str:
    return f"{x:g}"


def build_blueprint(channels: Mapping[str, str] | None = None, sweep: bool = True) -> Any:
    """The layout sent at start: one time-series view per quantity (per display unit) with the
    measured and model series overlaid, the residuals (one view per quantity), the sweep curve,
    the setpoints and the step log."""
    import rerun.blueprint as rrb
    channels = dict(RIG_CHANNELS if channels is None else channels)
    groups: dict[str, dict[str, list[str]]] = {}     # group -> display units -> channels
    for ch, u in channels.items():
        groups.setdefault(group_of(ch, u), {}).setdefault(display_units(u)[0], []).append(ch)
    order = sorted(groups, key=lambda g: _GROUP_ORDER.index(g) if g in _GROUP_ORDER else 99)
    live, resid = [], []
    for g in order:
        per_unit = groups[g]
        for du, chans in per_unit.items():
            if len(per_unit) == 1:
                contents = [f"+ /measured/{g}/**", f"+ /model/{g}/**"]
                rcontents = [f"+ /residual/{g}/**"]
            else:   # e.g. coil: current [A] and voltage [V] in views of their own
                contents = [f"+ /{k}/{g}/{c}" for k in ("measured", "model") for c in chans]
                rcontents = [f"+ /residual/{g}/{c}" for c in chans]
            name = f"{g} [{du}]" if len(per_unit) == 1 else f"{g} {', '.join(chans)} [{du}]"
            live.append(rrb.TimeSeriesView(origin="/", contents=contents, name=name))
            resid.append(rrb.TimeSeriesView(origin="/", contents=rcontents,
                                            name=f"residual {name}"))
    side = [rrb.TimeSeriesView(origin="/sweep", contents=["+ /sweep/flow/**"], name="sweep: flow [L/min] (timeline 'step')")] \
        if sweep else []
    side += [rrb.TimeSeriesView(origin="/steps/setpoints", name="setpoints"),
             rrb.TextLogView(origin="/steps/log", name="steps")]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Grid(*live, name="measured and model", grid_columns=2),
            rrb.Vertical(rrb.Grid(*resid, name="residuals (measured - model)", grid_columns=1),
                         name="residuals"),
            rrb.Vertical(*side, name="steps and sweep"),
            column_shares=[3, 2, 2]),
        collapse_panels=False)


@dataclass
class StreamStats:
    """What the stream did (a snapshot; `Stream.stats`)."""
    sink: str
    target: str                 # the .rrd path, the URL connected to, or the served URI
    queued_blocks: int          # blocks taken in by log_blocks
    sent_blocks: int
    sent_samples: int           # valid samples handed to rerun by send_columns (whether a
                                # remote viewer got them is rerun's business: see errors)
    invalid_samples: int        # samples not sent because they were flagged invalid
    dropped_blocks: int         # dropped because the queue was full (or the sink had failed)
    dropped_samples: int
    dropped_events: int         # step/event/sweep items dropped (only if the worker is stuck)
    send_calls: int             # send_columns calls
    errors: int                 # rerun calls that raised
    first_error: str
    failed: bool                # the sink could not be set up: nothing more is sent
    notes: tuple[str, ...]      # e.g. "no display: spawn fell back to save"


class Stream:
    """A rerun stream that never blocks or slows its caller.

    Parameters
    ----------
    sink : "spawn" (a viewer on this machine; only with a display), "save" (an .rrd file at
        `path`), "connect" (a viewer or server at `url`), "serve" (a gRPC server on this machine
        for viewers to connect to: binds `bind`, 127.0.0.1 by default, port `port`), "off".
        "spawn" with no display is not tried: it falls back to "save" at `path` with a warning
        (to "off" if no path is given).
    path : the .rrd file for "save" (use `rrd_path_for(session.h5)`).
    url : for "connect", e.g. rerun+http://127.0.0.1:9876/proxy (default that).
    bind, port : for "serve" (and the viewer's port for "spawn"); port 0 picks a free port.
    channels : {channel: SI units} used to lay out the blueprint (default: the rig's channels).
    max_queue_blocks, max_queue_samples : the queue's bounds; beyond them the oldest data blocks
        are dropped (counted) -- or, with on_full="wait" (used by `rig replay`, never by a test),
        the caller waits for room.
    max_queue_events : step/event/sweep items queued at most (only a stuck worker reaches it;
        then the oldest are dropped and counted).
    batch_interval_s : the worker sends at most this often (per entity, one send_columns call
        per interval), so the rerun per-call cost stays small. 0.25 s: in a real-time
        sweep_200Hz the stream thread took 0.10 of a core at 0.1 s, 0.06 at 0.25 s and 0.04 at
        0.5 s of the acquisition process's one GIL; the viewer lags by about this much.
    max_call_samples : a batch larger than this is sent in several send_columns calls (each
        call holds the GIL for about its length: ~2 ms per 10k samples).
    close_timeout_s : close() waits at most this long for the worker (a hung viewer cannot hold
        the caller; the worker is a daemon thread).
    """

    def __init__(self, sink: str = "save", *, path: str | os.PathLike | None = None,
                 url: str | None = None, bind: str = "127.0.0.1", port: int | None = None,
                 channels: Mapping[str, str] | None = None, recording_name: str | None = None,
                 application_id: str = APPLICATION_ID, sweep: bool = True,
                 max_queue_blocks: int = 4096, max_queue_samples: int = 2_000_000,
                 on_full: str = "drop_oldest", batch_interval_s: float = 0.25,
                 close_timeout_s: float = 10.0, server_memory_limit: str = "1GiB",
                 max_call_samples: int = 10_000, max_queue_events: int = 10_000,
                 env: Mapping[str, str] | None = None) -> None:
        _check_sink(sink, {"path": path, "url": url})
        if on_full not in ("drop_oldest", "wait"):
            raise ValueError("on_full must be 'drop_oldest' or 'wait'")
        self.requested_sink = sink
        self.notes: list[str] = []
        if sink == "spawn" and not has_display(env):
            if path is not None:
                msg = (f"no display (DISPLAY/WAYLAND_DISPLAY unset): not spawning a viewer; "
                       f"saving to {path} instead")
                sink = "save"
            else:
                msg = "no display (DISPLAY/WAYLAND_DISPLAY unset) and no .rrd path: rerun off"
                sink = "off"
            self.notes.append(msg)          # also in stats.notes, for the terminal
            warnings.warn(msg, RuntimeWarning, stacklevel=2)
        if sink == "connect":
            url = url or "rerun+http://127.0.0.1:9876/proxy"
        self.sink = sink
        self.path = Path(path) if path is not None else None
        self.url = url
        self.bind = bind
        if sink == "serve":
            port = free_local_port(bind if bind not in ("0.0.0.0", "") else "127.0.0.1") \
                if port == 0 else (9876 if port is None else int(port))
        self.port = port
        self.channels = dict(channels) if channels is not None else None
        self.recording_name = recording_name
        self.application_id = application_id
        self.sweep = sweep
        self.max_queue_blocks = max(1, int(max_queue_blocks))
        self.max_queue_samples = max(1, int(max_queue_samples))
        self.on_full = on_full
        self.batch_interval_s = float(batch_interval_s)
        self.max_call_samples = max(1, int(max_call_samples))
        self.max_queue_events = max(1, int(max_queue_events))
        self.close_timeout_s = float(close_timeout_s)
        self.server_memory_limit = server_memory_limit
        self.target = ""
        if sink == "save":
            self.target = str(self.path)
        elif sink == "connect":
            self.target = str(url)
        elif sink == "serve":
            host = bind or "0.0.0.0"
            self.target = f"rerun+http://{host}:{self.port}/proxy"

        # the queue (guarded by _cv)
        self._cv = threading.Condition(threading.Lock())
        self._q: deque[tuple[str, Any]] = deque()
        self._q_blocks = 0
        self._q_samples = 0
        self._q_ctl = 0
        self._closing = False
        self._closed = False
        # counters (written under _cv or by the worker only)
        self._n = dict(queued_blocks=0, sent_blocks=0, sent_samples=0, invalid_samples=0,
                       dropped_blocks=0, dropped_samples=0, dropped_events=0, send_calls=0,
                       errors=0)
        self._first_error = ""
        self._failed = False
        self._ready = threading.Event()
        self._done = threading.Event()
        self._sweep_n = 0
        self._static_sent: set[str] = set()
        self.rr: Any = None
        self.rec: Any = None
        self._worker: threading.Thread | None = None
        if sink != "off":
            import rerun  # noqa: F401  - ~0.6 s: here, before the test, not in the worker
            self.rr = rerun
            try:        # < 1 ms; here rather than in the worker (it may run during shutdown)
                self._blueprint = build_blueprint(self.channels, sweep=self.sweep)
            except Exception as e:  # noqa: BLE001
                self._blueprint = None
                self._error("blueprint", e)
            self._worker = threading.Thread(target=self._run, name="rerun-stream", daemon=True)
            self._worker.start()
            _LIVE.add(self)
            global _ATEXIT
            if not _ATEXIT:     # registered after rerun's own exit hooks, so it runs before them
                atexit.register(_close_all)
                _ATEXIT = True
        else:
            self._ready.set()
            self._done.set()

    # ------------------------------------------------------------------ caller side (cheap)
    @property
    def enabled(self) -> bool:
        return self.sink != "off"

    def log_blocks(self, kind: str, blocks: Iterable[Any]) -> None:
        """Queue blocks (`drivers.blocks.Block`: channel, t_s, value, valid, units) of one kind:
        measured (or "channels"), model or residual. Returns at once. The arrays are referenced,
        not copied: do not change them afterwards. Invalid samples are not sent (the viewer draws
        its line across them; the session keeps the mask)."""
        k = _KIND_ALIASES.get(kind)
        if k is None:
            raise ValueError(f"kind must be one of {KINDS}, not {kind!r}")
        if self.sink == "off" or self._closing:
            return
        for b in blocks:
            n = len(b.t_s)
            if n == 0:
                continue
            self._put(("data", (k, b)), n)

    def log_step(self, index: int, setpoints: Mapping[str, Any], t_s: float | None = None,
                 label: str = "") -> None:
        """A step begins at rig time t_s: a text entry in /steps/log and the setpoints as scalar
        series /steps/setpoints/<name> (accumulator_pa shown as accumulator_mpa)."""
        self._put_ctl(("step", (int(index), dict(setpoints), t_s, str(label))))

    def log_step_end(self, index: int, status: str = "completed", t_s: float | None = None,
                     reason: str = "") -> None:
        """A step ended (completed, aborted, failed, incomplete): a text entry in /steps/log."""
        self._put_ctl(("step_end", (int(index), str(status), t_s, str(reason))))

    def log_event(self, text: str, t_s: float | None = None, level: str = "INFO",
                  step: int | None = None) -> None:
        """A free text entry in /steps/log (a trip, a prompt, a warning)."""
        self._put_ctl(("event", (str(text), t_s, str(level), step)))

    def log_sweep_point(self, axis: str, x: float, measured_lpm: float,
                        model_lpm: float | None = None, step: int | None = None,
                        t_s: float | None = None) -> None:
        """One point of the sweep curve (flow against the swept variable `axis`, value x), as a
        step completes: /sweep/flow/measured, /sweep/flow/model [L/min] and /sweep/x/<axis> on
        the `step` timeline (step index; the n-th point if not given) and on the timeline
        `sweep_<axis>_x1000` (round(1000 x): flow against the swept value itself)."""
        if step is None:
            step = self._sweep_n
        self._sweep_n = int(step) + 1
        self._put_ctl(("sweep", (str(axis), float(x), float(measured_lpm),
                                 None if model_lpm is None else float(model_lpm), int(step),
                                 t_s)))

    def _put_ctl(self, item: tuple[str, Any]) -> None:
        if self.sink == "off" or self._closing or self._failed or self._done.is_set():
            return
        with self._cv:
            if self._q_ctl >= self.max_queue_events:      # a hung worker: bound these too
                for i, (what, _) in enumerate(self._q):
                    if what != "data":
                        del self._q[i]
                        self._q_ctl -= 1
                        self._n["dropped_events"] += 1
                        break
            self._q.append(item)
            self._q_ctl += 1
            self._cv.notify()

    def _put(self, item: tuple[str, Any], n: int) -> None:
        with self._cv:
            self._n["queued_blocks"] += 1
            if self._failed or self._done.is_set():     # no sink, or the worker is gone
                self._n["dropped_blocks"] += 1
                self._n["dropped_samples"] += n
                return
            if self.on_full == "wait":
                while (self._q_blocks >= self.max_queue_blocks
                       or self._q_samples + n > self.max_queue_samples) and self._q_blocks \
                        and not self._failed and not self._done.is_set():
                    self._cv.wait(0.1)
            else:
                while self._q_blocks and (self._q_blocks >= self.max_queue_blocks
                                          or self._q_samples + n > self.max_queue_samples):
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

    @property
    def stats(self) -> StreamStats:
        with self._cv:
            n = dict(self._n)
        return StreamStats(sink=self.sink, target=self.target, first_error=self._first_error,
                           failed=self._failed, notes=tuple(self.notes), **n)

    def wait_ready(self, timeout: float | None = None) -> bool:
        """Wait until the sink is set up (or failed). Never needed by a test."""
        return self._ready.wait(timeout)

    def close(self, timeout: float | None = None) -> StreamStats:
        """Send what is queued, flush and disconnect (a saved .rrd gets its footer). Waits at most
        `timeout` (default close_timeout_s) for the worker, then returns regardless."""
        with self._cv:
            already = self._closing
            self._closing = True
            self._cv.notify_all()
        if self._worker is not None and not already:
            self._worker.join(self.close_timeout_s if timeout is None else timeout)
            if self._worker.is_alive():
                msg = "rerun stream did not finish closing in time (viewer hung?); left behind"
                self.notes.append(msg)
                log.warning(msg)
        self._closed = True
        _LIVE.discard(self)
        st = self.stats
        if st.dropped_blocks or st.errors:
            log.warning("rerun stream: %d blocks (%d samples) dropped, %d errors%s",
                        st.dropped_blocks, st.dropped_samples, st.errors,
                        f" (first: {st.first_error})" if st.first_error else "")
        return st

    def __enter__(self) -> "Stream":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ worker side
    def _error(self, what: str, e: BaseException) -> None:
        with self._cv:
            self._n["errors"] += 1
            first = not self._first_error
            if first:
                self._first_error = f"{what}: {type(e).__name__}: {e}"
        if first:
            log.warning("rerun stream: %s failed (%s: %s); the test goes on, further rerun "
                        "errors are only counted", what, type(e).__name__, e)

    def _call(self, what: str, fn: Any, *a: Any, **kw: Any) -> bool:
        try:
            fn(*a, **kw)
            return True
        except Exception as e:  # noqa: BLE001 - the viewer never stops a test
            self._error(what, e)
            return False

    def _setup(self) -> bool:
        rr = self.rr
        try:
            rec = rr.RecordingStream(self.application_id)
            self.rec = rec
            if self.sink == "save":
                from rig.session.outfiles import library_file
                self.path.parent.mkdir(parents=True, exist_ok=True)
                # created new, never through a symlink planted at that name (rerun opens its
                # file by name and would truncate whatever the name points to): rerun makes it
                # in a private folder, then it is hard-linked to its name (refused if taken)
                try:
                    with library_file(self.path) as tmp:
                        rec.save(tmp)          # creates the file at once (rerun 0.46)
                except BaseException:
                    with contextlib.suppress(Exception):
                        rec.disconnect()       # (its file is nameless now: stop writing it)
                    self.rec = None
                    raise
            elif self.sink == "connect":
                rec.connect_grpc(self.url)
            elif self.sink == "serve":
                srv = rr.GrpcServerSink(bind_ip=self.bind, port=int(self.port),
                                        server_memory_limit=self.server_memory_limit)
                rec.set_sinks(srv)
                self.target = srv.uri
            elif self.sink == "spawn":
                rec.spawn(port=int(self.port or 9876), connect=True)
        except Exception as e:  # noqa: BLE001
            self._error(f"rerun sink {self.sink!r} set-up", e)
            with self._cv:
                self._failed = True
                self._q.clear()
                self._q_blocks = self._q_samples = self._q_ctl = 0
                self._cv.notify_all()
            return False
        if self.recording_name:
            self._call("recording name", rec.send_recording_name, self.recording_name)
        if self._blueprint is not None:
            self._call("blueprint", rec.send_blueprint, self._blueprint)
        return True

    def _run(self) -> None:
        ok = self._setup()
        self._ready.set()
        last = 0.0
        try:
            while ok:
                with self._cv:
                    while not self._q and not self._closing:
                        self._cv.wait(self.batch_interval_s)
                    closing = self._closing
                if not closing:   # let a batch build up: few, large send_columns calls
                    dt = last + self.batch_interval_s - time.monotonic()
                    if dt > 0:
                        with self._cv:
                            self._cv.wait_for(lambda: self._closing, dt)
                with self._cv:
                    items = list(self._q)
                    self._q.clear()
                    self._q_blocks = self._q_samples = self._q_ctl = 0
                    self._cv.notify_all()
                    closing = self._closing
                last = time.monotonic()
                if items:
                    self._process(items)
                if closing:
                    with self._cv:
                        if not self._q:
                            break
        except Exception as e:  # noqa: BLE001
            self._error("stream worker", e)
        finally:
            if self.rec is not None:
                self._call("flush", self.rec.flush, timeout_sec=max(1.0, self.close_timeout_s / 2))
                self._call("disconnect", self.rec.disconnect)
            self._done.set()
            with self._cv:
                self._cv.notify_all()

    def _process(self, items: list[tuple[str, Any]]) -> None:
        data: dict[str, list[Any]] = {}
        units: dict[str, tuple[str, str, str]] = {}
        ctl = []
        for what, payload in items:
            if what == "data":
                k, b = payload
                p = entity_path(k, b.channel, b.units)
                data.setdefault(p, []).append(b)
                units[p] = (k, b.channel, b.units)
            else:
                ctl.append((what, payload))
        for p, blocks in data.items():
            self._send_series(p, *units[p], blocks)
        for what, payload in ctl:
            try:
                getattr(self, f"_do_{what}")(*payload)
            except Exception as e:  # noqa: BLE001
                self._error(what, e)

    def _static_series(self, p: str, kind: str, name: str) -> None:
        if p in self._static_sent:
            return
        self._static_sent.add(p)
        rr = self.rr
        self._call("series style", self.rec.log, p,
                   rr.SeriesLines(names=[name], colors=[_KIND_COLOR.get(kind, (128, 128, 128))],
                                  widths=[1.5]), static=True)

    def _send_series(self, p: str, kind: str, channel: str, units: str, blocks: list[Any]) -> None:
        rr = self.rr
        du, _ = display_units(units)
        t = np.concatenate([np.asarray(b.t_s, dtype=np.float64) for b in blocks])
        v = np.concatenate([np.asarray(b.value, dtype=np.float64) for b in blocks])
        ok = np.concatenate([np.asarray(b.valid, dtype=bool) for b in blocks])
        ok &= np.isfinite(v) & np.isfinite(t)
        n_bad = int(ok.size - np.count_nonzero(ok))
        with self._cv:
            self._n["invalid_samples"] += n_bad
            self._n["sent_blocks"] += len(blocks)
        if not ok.any():
            return
        t, v = t[ok], v[ok]
        self._static_series(p, kind, f"{channel} {kind} [{du}]")
        ns = np.rint(t * 1e9).astype(np.int64).view("timedelta64[ns]")
        v = to_display(units, v)
        # at most max_call_samples per call: a send_columns call holds the GIL for about its
        # length (~2 ms per 10k samples), and acquisition threads must not wait behind it
        for a in range(0, v.size, self.max_call_samples):
            z = slice(a, a + self.max_call_samples)
            if self._call("send_columns", self.rec.send_columns, p,
                          indexes=[rr.TimeColumn(RIG_TIME, duration=ns[z])],
                          columns=rr.Scalars.columns(scalars=v[z])):
                with self._cv:
                    self._n["send_calls"] += 1
                    self._n["sent_samples"] += int(v[z].size)

    def _set_times(self, t_s: float | None, step: int | None) -> None:
        rec = self.rec
        rec.reset_time()
        if t_s is not None and math.isfinite(t_s):
            rec.set_time(RIG_TIME, duration=np.timedelta64(int(round(t_s * 1e9)), "ns"))
        if step is not None:
            rec.set_time(STEP_TIMELINE, sequence=int(step))

    def _do_step(self, index: int, setpoints: dict[str, Any], t_s: float | None,
                 label: str) -> None:
        rr, rec = self.rr, self.rec
        self._set_times(t_s, index)
        parts = []
        for k, v in setpoints.items():
            if k in _NOT_SETPOINTS:
                continue
            try:
                x = float(v)
            except (TypeError, ValueError):
                continue
            name, u = _SETPOINT_DISPLAY.get(k, (k, ""))
            x = to_display(u, x)
            parts.append(f"{name}={_g(x)}")
            p = f"/steps/setpoints/{name}"
            if p not in self._static_sent:
                self._static_sent.add(p)
                rec.log(p, rr.SeriesPoints(names=[name], marker_sizes=[3.0]), static=True)
            rec.log(p, rr.Scalars(x))
        text = f"step {index} begins" + (f" ({label})" if label else "") + ": " + ", ".join(parts)
        rec.log("/steps/log", rr.TextLog(text, level="INFO"))
        rec.reset_time()

    def _do_step_end(self, index: int, status: str, t_s: float | None, reason: str) -> None:
        rr, rec = self.rr, self.rec
        self._set_times(t_s, index)
        level = "INFO" if status == "completed" else "WARN"
        rec.log("/steps/log", rr.TextLog(f"step {index} {status}" + (f": {reason}" if reason
                                                                      else ""), level=level))
        rec.reset_time()

    def _do_event(self, text: str, t_s: float | None, level: str, step: int | None) -> None:
        self._set_times(t_s, step)
        self.rec.log("/steps/log", self.rr.TextLog(text, level=level))
        self.rec.reset_time()

    def _do_sweep(self, axis: str, x: float, measured: float, model: float | None, step: int,
                  t_s: float | None) -> None:
        rr, rec = self.rr, self.rec
        idx = [rr.TimeColumn(STEP_TIMELINE, sequence=[step]),
               rr.TimeColumn(f"sweep_{axis}_x1000", sequence=[int(round(x * 1000))])]
        if t_s is not None and math.isfinite(t_s):
            idx.append(rr.TimeColumn(RIG_TIME, duration=np.array([int(round(t_s * 1e9))],
                                                                  dtype="timedelta64[ns]")))
        series = [("/sweep/flow/measured", measured, "measured"), ("/sweep/flow/model", model,
                                                                    "model")]
        for p, val, kind in series:
            if val is None or not math.isfinite(val):
                continue
            if p not in self._static_sent:
                self._static_sent.add(p)
                rec.log(p, rr.SeriesPoints(names=[f"flow {kind} [L/min]"],
                                           colors=[_KIND_COLOR[kind]], marker_sizes=[4.0]),
                        static=True)
            rec.send_columns(p, indexes=idx, columns=rr.Scalars.columns(scalars=[val]))
        rec.send_columns(f"/sweep/x/{axis}", indexes=idx, columns=rr.Scalars.columns(scalars=[x]))


# ------------------------------------------------------------------------ in its own process
#: how long StreamProcess.close waits for the child's answer before stopping it
CLOSE_TIMEOUT_S = 5.0
#: how long an orphaned stream process (the rig's process died) spends closing its sink
ORPHAN_CLOSE_S = 3.0


class StreamProcess:
    """A `Stream` in a process of its own, with the same caller side (`log_*`, `close`,
    `enabled`). Why: rerun's `send_columns` holds the GIL while it converts a batch (~2 ms per
    10k samples); in the rig's process that showed, in live runs, as 12-130 ms stalls of the SYNC
    master (5 of the 6 gaps over 12 ms in one timed run overlapped a batch being sent, none a
    session write). Here the caller only pickles the blocks onto a bounded queue (a feeder
    thread does it); the child runs an ordinary Stream (its own bounded queue, batching, the
    sink) at low priority (nice 5: the viewer may lag and drop, acquisition may not). Never
    blocks: a full queue drops the newest item and counts it (the child's Stream drops its
    oldest as before). The child ignores Ctrl-C (the rig closes it after the safe state, so a
    saved .rrd gets its footer) and closes its Stream when the rig's process dies.

    `StreamProcess()` starts the process (it imports rerun at once); `open(sink, **Stream
    arguments)` then makes the Stream (the sink is checked here, at once: a bad name or URL
    raises). `StreamProcess(sink, ...)` does both."""

    def __init__(self, sink: str | None = None, *, max_pending: int = 4000, **kw: Any) -> None:
        import multiprocessing as mp
        self.sink = "off"
        self.notes: list[str] = []
        self._dropped = {"blocks": 0, "samples": 0, "events": 0}
        self._closed = False
        self._opened = False
        self._stats: StreamStats | None = None
        self._ready: bool | None = None             # the child's sink open (None: not heard)
        self._final: dict[str, Any] | None = None   # the child's last word, if it came early
        self._proc = None
        if sink is not None:
            _check_sink(sink, kw)
        if sink == "off":
            self._opened = True
            return
        from drivers.children import spawning
        ctx = mp.get_context("spawn")
        self._q = ctx.Queue(maxsize=max(1, int(max_pending)))
        # the end of this process never waits for the queue's feeder thread (blocked for ever
        # on a full pipe when the child is gone or hung)
        self._q.cancel_join_thread()
        self._reply, w = ctx.Pipe(duplex=False)
        with spawning() as pdeath:
            self._proc = ctx.Process(target=_stream_main, name="rerun-stream", daemon=True,
                                     args=(self._q, w, os.getpid(), pdeath))
            self._proc.start()
        w.close()
        if sink is not None:
            self.open(sink, **kw)

    def open(self, sink: str, **kw: Any) -> "StreamProcess":
        """Make the child's Stream: sink and arguments as `Stream(sink, **kw)`."""
        if self._opened:
            raise RuntimeError("this StreamProcess is already open")
        _check_sink(sink, kw)
        self._opened = True
        self.sink = sink
        if sink == "off":
            return self
        self._send(("open", sink, kw))
        return self

    @property
    def enabled(self) -> bool:
        return self.sink != "off"

    def wait_ready(self, timeout_s: float = 5.0) -> bool:
        """Wait (at most timeout_s) until the child has imported rerun and opened its sink: the
        runner starts acquiring after that, so that the second or so of CPU the import takes does
        not fall in the first steps. False if it failed or did not answer in time (the stream is
        best effort: the run goes on either way)."""
        if self._proc is None or not self._opened or self.sink == "off":
            return True
        if self._ready is None and self._final is None and self._reply.poll(timeout_s):
            try:
                got = self._reply.recv()
            except EOFError:
                got = {}
            if got.get("ready"):
                self._ready = True
            else:
                self._final = got
        return bool(self._ready)

    @property
    def answered(self) -> bool:
        """The child has answered its set-up (ready, failed, or gone): no use waiting longer."""
        return bool(self._ready) or self._final is not None

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def _send(self, item: tuple, n_blocks: int = 0, n_samples: int = 0) -> None:
        if self._proc is None or self._closed:
            return
        import queue
        try:
            self._q.put_nowait(item)
        except queue.Full:
            if n_blocks:
                self._dropped["blocks"] += n_blocks
                self._dropped["samples"] += n_samples
            else:
                self._dropped["events"] += 1

    def log_blocks(self, kind: str, blocks: Iterable[Any]) -> None:
        if _KIND_ALIASES.get(kind) is None:
            raise ValueError(f"kind must be one of {KINDS}, not {kind!r}")
        bl = [b for b in blocks if len(b.t_s)]
        if bl:
            self._send(("blocks", kind, bl), len(bl), sum(len(b.t_s) for b in bl))

    def log_step(self, *a: Any, **kw: Any) -> None:
        self._send(("call", "log_step", a, kw))

    def log_step_end(self, *a: Any, **kw: Any) -> None:
        self._send(("call", "log_step_end", a, kw))

    def log_event(self, *a: Any, **kw: Any) -> None:
        self._send(("call", "log_event", a, kw))

    def log_sweep_point(self, *a: Any, **kw: Any) -> None:
        self._send(("call", "log_sweep_point", a, kw))

    def close(self, timeout: float | None = None) -> StreamStats:
        """Send what is queued, let the child flush and close its sink, and return its stats
        (with what this side dropped added). Waits at most `timeout` (default CLOSE_TIMEOUT_S)
        for the child's answer, then stops it (SIGTERM, then SIGKILL: a hung child is ended).
        A child that has died is not waited for."""
        if self._stats is not None:
            return self._stats
        self._closed = True
        got: dict[str, Any] = {}
        if self._proc is not None:
            from drivers.children import stop_process
            wait = CLOSE_TIMEOUT_S if timeout is None else float(timeout)
            t_end = time.monotonic() + wait
            if self._proc.is_alive():
                try:
                    self._q.put(("close",), timeout=min(wait, 2.0))
                except Exception:  # noqa: BLE001 - a full queue of a hung child: give up on it
                    self.notes.append("rerun stream process did not take the close request")
            if self._final is not None:
                got = self._final
            else:
                while True:
                    left = t_end - time.monotonic()
                    if self._reply.poll(max(0.0, min(0.2, left))):
                        try:
                            got = self._reply.recv()
                        except EOFError:            # the child is gone
                            got = {}
                            break
                        if not got.get("ready"):    # (the set-up's answer, if not waited for)
                            break
                        got = {}
                    elif left <= 0 or not self._proc.is_alive():
                        break
            how = stop_process(self._proc, join_s=max(0.0, min(2.0, t_end - time.monotonic())))
            if how in ("terminated", "killed"):
                self.notes.append(f"rerun stream process did not finish closing in time; {how}")
            elif self._proc.exitcode not in (0, None) and not got:
                self.notes.append(f"rerun stream process ended early (exit code "
                                  f"{self._proc.exitcode})")
        base = {"sink": self.sink, "target": "", "queued_blocks": 0, "sent_blocks": 0,
                "sent_samples": 0, "invalid_samples": 0, "dropped_blocks": 0,
                "dropped_samples": 0, "dropped_events": 0, "send_calls": 0, "errors": 0,
                "first_error": "", "notes": (),
                # the child never answered: it died or hung (a stream never opened did not fail)
                "failed": self._proc is not None and self.sink != "off" and not got}
        base.update(got)
        base["queued_blocks"] += self._dropped["blocks"]
        base["dropped_blocks"] += self._dropped["blocks"]
        base["dropped_samples"] += self._dropped["samples"]
        base["dropped_events"] += self._dropped["events"]
        base["notes"] = tuple(base["notes"]) + tuple(self.notes)
        self._stats = StreamStats(**base)
        if self._stats.dropped_blocks or self._stats.errors:
            log.warning("rerun stream: %d blocks (%d samples) dropped, %d errors",
                        self._stats.dropped_blocks, self._stats.dropped_samples, self._stats.errors)
        return self._stats

    def __enter__(self) -> "StreamProcess":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _check_sink(sink: str, kw: Mapping[str, Any]) -> None:
    if sink not in SINKS:
        raise ValueError(f"rerun sink must be one of {', '.join(SINKS)}, not {sink!r}")
    if sink == "save" and kw.get("path") is None:
        raise ValueError("rerun sink 'save' needs a path for the .rrd file")
    url = kw.get("url")
    if sink == "connect" and url and not url.startswith(("rerun://", "rerun+http://",
                                                            "rerun+https://")):
        raise ValueError(f"rerun URL must start with rerun://, rerun+http:// or "
                         f"rerun+https:// (e.g. rerun+http://127.0.0.1:9876/proxy), not {url!r}")


def _stream_main(q: Any, reply: Any, parent_pid: int, pdeath: bool = False) -> None:
    import queue
    import signal
    # first: no Ctrl-C (the rig closes the stream after the safe state). When the rig's process
    # dies the sink is closed (a saved .rrd gets its footer) within ORPHAN_CLOSE_S, then the
    # process ends, finished or not: SIGTERM from the kernel (PR_SET_PDEATHSIG) or the watch
    # thread only raise a flag the loop below reads; a timer makes sure of the end
    from drivers.children import child_init
    orphaned = threading.Event()

    def on_orphan(*_: Any) -> None:
        if not orphaned.is_set():
            orphaned.set()
            end = threading.Timer(ORPHAN_CLOSE_S + 0.5, os._exit, (0,))
            end.daemon = True
            end.start()

    signal.signal(signal.SIGTERM, on_orphan)          # also the rig's terminate(): close, end
    child_init(parent_pid, pdeath=pdeath, death_signal=signal.SIGTERM, on_orphan=on_orphan,
               name="rerun-stream")
    try:
        os.nice(5)           # acquisition first: the viewer may lag (and drop), the rig may not
    except OSError:
        pass
    import rerun  # noqa: F401 - warm: the import costs about a second of CPU, spent now
    s = None
    orphan = False
    try:
        while True:
            if orphaned.is_set():                      # the rig's process died: close the sink
                orphan = True
                break
            try:
                item = q.get(timeout=0.1)
            except queue.Empty:
                continue
            except (EOFError, OSError):
                orphan = True
                break
            if item[0] == "close":
                break
            if item[0] == "open":
                try:
                    s = Stream(item[1], **item[2])
                except Exception as e:  # noqa: BLE001 - reported as a failed stream, never raised
                    reply.send({"failed": True, "errors": 1,
                                "first_error": f"set-up: {type(e).__name__}: {e}"})
                    return
                reply.send({"ready": True})
            elif s is None:
                continue                               # (nothing is sent before open)
            elif item[0] == "blocks":
                s.log_blocks(item[1], item[2])
            else:
                getattr(s, item[1])(*item[2], **item[3])
    finally:
        if s is None:
            st = None
        else:
            st = s.close(timeout=ORPHAN_CLOSE_S if orphan else None)   # an orphan: briefly
        try:
            reply.send({} if st is None else dict(st.__dict__))
        except Exception:  # noqa: BLE001 - nobody left to tell
            pass
    if orphan:
        os._exit(0)     # (no waiting for the queue's feeder or the viewer's threads)
