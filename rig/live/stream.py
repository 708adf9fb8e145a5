"""Live streaming to the rerun viewer (rerun-sdk 0.41): measured, model and residual series, step
boundaries and setpoints, and the sweep curve. The entity tree and the sinks are in docs/rerun.md.

    s = Stream("save", path=session_path.with_suffix(".rrd"))   # or Stream(default_sink(), ...)
    s.log_step(0, {"frequency_hz": 200, "vpp_v": 4, ...}, t_s=clock.now())
    s.log_blocks("measured", blocks)          # drivers.core.blocks.Block list; never blocks
    s.log_blocks("model", model_blocks); s.log_blocks("residual", residual_blocks)
    s.log_step_end(0, "completed", t_s=clock.now())
    s.log_sweep_point("load_kg", 4.0, measured_lpm=0.52, model_lpm=0.55, step=0)
    s.close()                                 # flushes; a saved .rrd gets its footer

The viewer may skip, the test never waits for it (docs/design.md): every `log_*` call only puts an
item on a bounded queue and returns; one worker thread owns the rerun `RecordingStream`, batches
the queued blocks per entity and sends each batch with one `send_columns` call (a rerun call
costs ~50 us whatever its size). When the queue is full the *oldest* data blocks are dropped and
counted (`stats`); step, event and sweep items are never dropped. Every rerun call is made in the
worker and wrapped: an error is counted, reported once (log warning) and never raised into the
caller. The HDF5 session is written elsewhere and never drops anything.

This module is the `Stream`: its caller side, its queue and its worker thread. Beside it:
`stream_queue` (its queue and counters: a part the Stream owns), `stream_sink` (sinks, kinds, stats),
`stream_layout` (entity paths, display units, the blueprint), `stream_render` (the worker's rerun
calls) and `stream_process` (`StreamProcess`: the same Stream
in a child process); their public names are importable from here too.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import os
import threading
import time
import weakref
from datetime import timedelta
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, Callable, Iterable, Mapping, cast

from drivers.core.blocks import Block

if TYPE_CHECKING:
    import rerun
    from rerun.blueprint import Blueprint
from rig.live.stream_layout import (
    RIG_CHANNELS,
    RIG_TIME,
    STEP_TIMELINE,
    build_blueprint,
    display_units,
    entity_path,
    group_of,
    to_display,
)
from rig.live.cpu_watch import CpuWatch
from rig.live.stream_envelope import DEFAULT_RATE_HZ, check_rate, parse_rate
from rig.live.stream_queue import StreamQueue
from rig.live.stream_render import Renderer
from rig.live.stream_sink import (
    APPLICATION_ID,
    KINDS,
    SINKS,
    StreamStats,
    check_sink,
    default_sink,
    free_local_port,
    has_display,
    kind_of,
    resolve_sink,
    rrd_part_path,
    rrd_parts,
    rrd_path_for,
)

__all__ = [
    "Stream",
    "StreamStats",
    "SINKS",
    "KINDS",
    "default_sink",
    "has_display",
    "rrd_path_for",
    "rrd_part_path",
    "rrd_parts",
    "entity_path",
    "group_of",
    "display_units",
    "to_display",
    "free_local_port",
    "build_blueprint",
    "RIG_TIME",
    "STEP_TIMELINE",
    "APPLICATION_ID",
    "RIG_CHANNELS",
    "DEFAULT_RATE_HZ",
    "parse_rate",
]

log = logging.getLogger("rig.live.stream")

LIVE_BATCH_S = 0.25  # batch_interval_s to a viewer (spawn, connect, serve)
SAVE_BATCH_S = 5.0  # ... and to an .rrd file (fewer chunks: less footer to hold; see Stream)
#: a saved series is sent once its points span this much rig time (or a part ends, or the stream
#: closes): a chunk costs ~1.4 kB in the file (26 series: ~3.6 kB per rig second at 10 s)
SAVE_HOLD_S = 10.0
#: ... and its rows (steps, setpoints, events, the sweep curve) go out this often (wall s): at
#: 5 s a sweep_200Hz made a chunk of ~1 row each time (36 steps: 295 chunks, ~12 kB per rig s)
SAVE_ROWS_TICK_S = 30.0
SAVE_PART_S = 300.0  # a saved stream goes on in a new .rrd part this often (wall s; see Stream)
#: max_queue_blocks (a real-time sweep_200Hz queues ~1500 blocks a second): to a viewer, and to a
#: file (5 s of batching; at 2 s a soak dropped 3983 blocks at 4096 on a loaded machine)
LIVE_QUEUE_BLOCKS, SAVE_QUEUE_BLOCKS = 4096, 32768

_LIVE: "weakref.WeakSet[Stream]" = weakref.WeakSet()
_ATEXIT = False


def _close_all() -> None:
    """Streams left open at exit are closed (briefly), so a saved .rrd still gets its footer."""
    for st in list(_LIVE):
        with contextlib.suppress(Exception):  # at exit: the rest still get closed
            st.close(timeout=3.0)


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
    url : for "connect", e.g. rerun+http://127.0.0.1:9876/relay (default that; /proxy before rerun 0.47).
    bind, port : for "serve" (and the viewer's port for "spawn"); port 0 picks a free port.
    channels : {channel: SI units} used to lay out the blueprint (default: the rig's channels).
    max_queue_blocks, max_queue_samples : the queue's bounds (blocks: LIVE_QUEUE_BLOCKS, or
        SAVE_QUEUE_BLOCKS to a file, by default); beyond them the oldest data blocks
        are dropped (counted) -- or, with on_full="wait" (used by `rig replay`, never by a test),
        the caller waits for room.
    max_queue_events : step/event/sweep items queued at most (only a stuck worker reaches it;
        then the oldest are dropped and counted).
    batch_interval_s : the worker sends at most this often (per entity, one send_columns call
        per interval), so the rerun per-call cost stays small. Default 0.25 s to a viewer
        (LIVE_BATCH_S: in a real-time sweep_200Hz the stream thread took 0.10 of a core at 0.1 s,
        0.06 at 0.25 s and 0.04 at 0.5 s of the acquisition process's one GIL; the viewer lags by
        about this much), SAVE_BATCH_S to an .rrd file: every send_columns call is a chunk, and
        rerun's file encoder keeps a row per chunk in memory for the file's footer until the
        file is closed, so a saved stream's memory grows with its chunks (~2 kB each; at 0.25 s
        the stream's process grew ~8 MB a minute in a real-time sweep_200Hz, at 2 s ~2 MB).
    part_s : to an .rrd file: after this many wall seconds the file is closed (its footer
        written, that memory freed) and the stream goes on in the next part, `rrd_part_path`
        (X.rrd, X.part002.rrd, ...: one recording, which a viewer opened on all parts merges;
        the layout is in the first); default SAVE_PART_S. None: one file however long the run.
    max_call_samples : a batch larger than this is sent in several send_columns calls (each
        call holds the GIL for about its length: ~2 ms per 10k samples).
    rate_hz : None (the default): every valid sample is sent; a rate (Hz): each series is sent
        as its min/max envelope in bins of 1/rate_hz s of rig time (rig.live.stream_envelope:
        at most 2 x rate_hz points a second per series, every spike kept; the rig's CLI uses
        DEFAULT_RATE_HZ). Steps, events and the sweep curve are sent as they are.
    close_timeout_s : close() waits at most this long for the worker (a hung viewer cannot hold
        the caller; the worker is a daemon thread).
    close_working_max_s : and this much longer at most while this process's CPU time goes on
        (StreamProcess's child, whose process is the stream: rerun still writing); 0: never.
    """

    def __init__(
        self,
        sink: str = "save",
        *,
        path: str | os.PathLike | None = None,
        url: str | None = None,
        bind: str = "127.0.0.1",
        port: int | None = None,
        channels: Mapping[str, str] | None = None,
        recording_name: str | None = None,
        application_id: str = APPLICATION_ID,
        sweep: bool = True,
        max_queue_blocks: int | None = None,
        max_queue_samples: int = 2_000_000,
        on_full: str = "drop_oldest",
        batch_interval_s: float | None = None,
        part_s: float | None = SAVE_PART_S,
        close_timeout_s: float = 10.0,
        close_working_max_s: float = 0.0,
        server_memory_limit: str = "1GiB",
        max_call_samples: int = 10_000,
        max_queue_events: int = 10_000,
        env: Mapping[str, str] | None = None,
        rate_hz: float | None = None,
    ) -> None:
        check_sink(sink, {"path": path, "url": url})
        self.rate_hz = check_rate(rate_hz)
        self.requested_sink = sink
        choice = resolve_sink(sink, path=path, url=url, bind=bind, port=port, env=env)
        self.notes: list[str] = list(choice.notes)
        self.sink, self.path, self.url = choice.sink, choice.path, choice.url
        self.bind, self.port, self.target = choice.bind, choice.port, choice.target
        self.channels = dict(channels) if channels is not None else None
        self.recording_name, self.application_id = recording_name, application_id
        self.sweep = sweep
        save = self.sink == "save"
        if batch_interval_s is None:
            batch_interval_s = SAVE_BATCH_S if save else LIVE_BATCH_S
        self.batch_interval_s = float(batch_interval_s)
        self.part_s = float(part_s) if save and part_s else None
        self._part, self._part_t0 = 1, 0.0
        self.max_call_samples = max(1, int(max_call_samples))
        self.close_timeout_s, self.close_working_max_s = close_timeout_s, close_working_max_s
        self.server_memory_limit = server_memory_limit
        self._queue = q = StreamQueue(
            enabled=self.sink != "off",
            max_queue_blocks=max_queue_blocks or (SAVE_QUEUE_BLOCKS if save else LIVE_QUEUE_BLOCKS),
            max_queue_samples=max_queue_samples,
            on_full=on_full,
            max_queue_events=max_queue_events,
        )
        self.max_queue_blocks, self.max_queue_samples = q.max_queue_blocks, q.max_queue_samples
        self.on_full, self.max_queue_events = q.on_full, q.max_queue_events
        self._sweep_n = 0  # the next sweep point's default step
        self.rr: ModuleType | None = None  # the rerun module, once imported
        self.rec: rerun.RecordingStream | None = None
        self._render: Renderer | None = None
        self._worker: threading.Thread | None = None
        if self.sink != "off":  # (else the queue is ready and done at once)
            self._start()

    def _start(self) -> None:
        import rerun  # ~0.6 s: here, before the test, not in the worker

        self.rr = rerun
        try:  # < 1 ms; here rather than in the worker (it may run during shutdown)
            self._blueprint: Blueprint | None = build_blueprint(self.channels, sweep=self.sweep)
        except Exception as e:  # noqa: BLE001
            self._blueprint = None
            self._queue.error("blueprint", e)
        self._worker = threading.Thread(target=self._run, name="rerun-stream", daemon=True)
        self._worker.start()
        _LIVE.add(self)
        global _ATEXIT
        if not _ATEXIT:  # registered after rerun's own exit hooks, so it runs before them
            atexit.register(_close_all)
            _ATEXIT = True

    # ------------------------------------------------------------------ caller side (cheap)
    @property
    def enabled(self) -> bool:
        return self.sink != "off"

    def log_blocks(self, kind: str, blocks: Iterable[Block]) -> None:
        """Queue blocks (`drivers.core.blocks.Block`: channel, t_s, value, valid, units) of one kind:
        measured (or "channels"), model or residual. Returns at once. The arrays are referenced,
        not copied: do not change them afterwards. Invalid samples are not sent (the viewer draws
        its line across them; the session keeps the mask)."""
        k = kind_of(kind)
        if self.sink == "off" or self._queue.closing:
            return
        for b in blocks:
            n = len(b.t_s)
            if n == 0:
                continue
            self._queue.put(("data", (k, b)), n)

    def log_step(
        self, index: int, setpoints: Mapping[str, Any], t_s: float | None = None, label: str = ""
    ) -> None:
        """A step begins at rig time t_s: a text entry in /steps/log and the setpoints as scalar
        series /steps/setpoints/<name> (accumulator_pa shown as accumulator_mpa)."""
        self._queue.put_ctl(("step", (int(index), dict(setpoints), t_s, str(label))))

    def log_step_end(
        self, index: int, status: str = "completed", t_s: float | None = None, reason: str = ""
    ) -> None:
        """A step ended (completed, aborted, failed, incomplete): a text entry in /steps/log."""
        self._queue.put_ctl(("step_end", (int(index), str(status), t_s, str(reason))))

    def log_event(
        self, text: str, t_s: float | None = None, level: str = "INFO", step: int | None = None
    ) -> None:
        """A free text entry in /steps/log (a trip, a prompt, a warning)."""
        self._queue.put_ctl(("event", (str(text), t_s, str(level), step)))

    def log_sweep_point(
        self,
        axis: str,
        x: float,
        measured_lpm: float,
        model_lpm: float | None = None,
        step: int | None = None,
        t_s: float | None = None,
    ) -> None:
        """One point of the sweep curve (flow against the swept variable `axis`, value x), as a
        step completes: /sweep/flow/measured, /sweep/flow/model [L/min] and /sweep/x/<axis> on
        the `step` timeline (step index; the n-th point if not given) and on the timeline
        `sweep_<axis>_x1000` (round(1000 x): flow against the swept value itself)."""
        if step is None:
            step = self._sweep_n
        self._sweep_n = int(step) + 1
        self._queue.put_ctl(
            (
                "sweep",
                (
                    str(axis),
                    float(x),
                    float(measured_lpm),
                    None if model_lpm is None else float(model_lpm),
                    int(step),
                    t_s,
                ),
            )
        )

    @property
    def stats(self) -> StreamStats:
        q = self._queue
        n = q.counts()
        return StreamStats(
            sink=self.sink,
            target=self.target,
            first_error=q.first_error,
            failed=q.failed,
            notes=tuple(self.notes),
            parts=self._part,
            rate_hz=self.rate_hz,
            **n,
        )

    def wait_ready(self, timeout: float | None = None) -> bool:
        """Wait until the sink is set up (or failed). Never needed by a test."""
        return self._queue.ready.wait(timeout)

    def close(self, timeout: float | None = None) -> StreamStats:
        """Send what is queued, flush and disconnect (a saved .rrd gets its footer). Waits at most
        `timeout` (default close_timeout_s) for the worker, then returns regardless."""
        already = self._queue.begin_closing()
        if self._worker is not None and not already:
            self._join_worker(self.close_timeout_s if timeout is None else timeout)
            if self._worker.is_alive():
                msg = "rerun stream did not finish closing in time (viewer hung?); left behind"
                self.notes.append(msg)
                log.warning(msg)
        _LIVE.discard(self)
        st = self.stats
        if st.dropped_blocks or st.errors:
            log.warning(
                "rerun stream: %d blocks (%d samples) dropped, %d errors%s",
                st.dropped_blocks,
                st.dropped_samples,
                st.errors,
                f" (first: {st.first_error})" if st.first_error else "",
            )
        return st

    def _join_worker(self, timeout_s: float) -> None:
        """Wait `timeout_s` for the worker, then on while this process is still working (its CPU
        time goes on: rerun writing the tail), up to `close_working_max_s` more (0 by default:
        only a process that is the stream alone, StreamProcess's child, can tell so)."""
        assert self._worker is not None
        self._worker.join(timeout_s)
        if self.close_working_max_s <= 0:
            return
        busy, end = CpuWatch(), time.monotonic() + self.close_working_max_s
        while self._worker.is_alive() and time.monotonic() < end and busy.working():
            self._worker.join(0.2)

    def __enter__(self) -> "Stream":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ worker side
    def _call(self, what: str, fn: Callable[..., object], *a: object, **kw: object) -> bool:
        try:
            fn(*a, **kw)
            return True
        except Exception as e:  # noqa: BLE001 - the viewer never stops a test
            self._queue.error(what, e)
            return False

    def _setup(self) -> bool:
        rr = cast(ModuleType, self.rr)  # (imported by _start, before the worker)
        try:
            batcher = None
            if self.sink == "save":  # its rows (steps, setpoints, events, sweep) in few chunks
                batcher = rr.ChunkBatcherConfig(flush_tick=timedelta(seconds=SAVE_ROWS_TICK_S))
            rec = rr.RecordingStream(self.application_id, batcher_config=batcher)
            self.rec = rec
            if self.sink == "save":
                if self.path is None:
                    raise ValueError("the 'save' sink has no .rrd path")
                self.path.parent.mkdir(parents=True, exist_ok=True)
                try:
                    self._save_to(self.path)
                except BaseException:
                    with contextlib.suppress(Exception):
                        rec.disconnect()  # (its file is nameless now: stop writing it)
                    self.rec = None
                    raise
            elif self.sink == "connect":
                rec.connect_grpc(self.url)
            elif self.sink == "serve":
                if self.port is None:
                    raise ValueError("the 'serve' sink has no port")
                # RelayServerSink from rerun-sdk 0.47 on (GrpcServerSink its deprecated alias)
                server_sink = getattr(rr, "RelayServerSink", None) or rr.GrpcServerSink
                srv = server_sink(
                    bind_ip=self.bind,
                    port=int(self.port),
                    server_memory_limit=self.server_memory_limit,
                )
                rec.set_sinks(srv)
                self.target = srv.uri
            elif self.sink == "spawn":
                rec.spawn(port=int(self.port or 9876), connect=True)
        except Exception as e:  # noqa: BLE001
            self._queue.error(f"rerun sink {self.sink!r} set-up", e)
            self._queue.fail()
            return False
        hold_s = max(SAVE_HOLD_S, self.batch_interval_s) if self.sink == "save" else 0.0
        self._render = Renderer(
            rr, rec, self._call, self._queue.count, self.max_call_samples, self.rate_hz, hold_s
        )
        self._announce()
        return True

    def _save_to(self, path: Path) -> None:
        """rec's sink: a new .rrd at `path`, created new, never through a symlink planted at
        that name (rerun opens its file by name and would truncate whatever the name points
        to): rerun makes it in a private folder, then it is hard-linked to its name (refused
        if taken). A file it wrote before is closed by this (its footer written)."""
        from rig.session.outfiles import library_file

        assert self.rec is not None  # (made by _setup)
        with library_file(path) as tmp:
            self.rec.save(tmp)  # creates the file at once (rerun 0.46)
        self._part_t0 = time.monotonic()

    def _announce(self, blueprint: bool = True) -> None:
        """What a file or a viewer needs before the data: the recording's name, the layout."""
        assert self.rec is not None  # (made by _setup)
        if self.recording_name:
            self._call("recording name", self.rec.send_recording_name, self.recording_name)
        if blueprint and self._blueprint is not None:
            self._call("blueprint", self.rec.send_blueprint, self._blueprint)

    def _next_part(self) -> None:
        """Close this .rrd part (rerun holds its footer's index until then), go on in the next
        (the recording's name and the series' styles again). The layout only in the first:
        rerun keeps ~1 MB of every blueprint sent (5-s parts: +13.8 MB in 70 s with it, 0
        without); a viewer given every part takes it from there."""
        assert self.path is not None and self._render is not None and self.rec is not None
        self._call("pending points", self._render.send_pending)  # (in this part)
        if not self._call("flush", self.rec.flush, timeout_sec=max(1.0, self.close_timeout_s / 2)):
            return
        path = rrd_part_path(self.path, self._part + 1)
        try:
            self._save_to(path)
        except Exception as e:  # noqa: BLE001 - the viewer never stops a test
            self._queue.error(f"rerun part {path.name}", e)
            self.part_s = None  # (the old part stays open: go on in it)
            return
        self._part += 1
        self._render.forget_static()
        self._announce(blueprint=False)

    def _run(self) -> None:
        q = self._queue
        ok = self._setup()
        q.ready.set()
        last = 0.0
        try:
            while ok:
                q.wait_batch(last, self.batch_interval_s)  # few, large send_columns calls
                items, closing = q.take_all()
                last = time.monotonic()
                if self._render is not None:  # (the last batch: no bin held back)
                    self._render.closing = closing
                if items:
                    self._process(items)
                if self.part_s and not closing and last - self._part_t0 >= self.part_s:
                    self._next_part()
                if closing and q.is_empty():
                    break
        except Exception as e:  # noqa: BLE001
            q.error("stream worker", e)
        finally:
            if self._render is not None:  # (held envelope bins, pending points)
                self._call("the last points", self._render.flush_held)
            if self.rec is not None:
                self._call("flush", self.rec.flush, timeout_sec=max(1.0, self.close_timeout_s / 2))
                self._call("disconnect", self.rec.disconnect)
            q.finished()

    def _process(self, items: list[tuple[str, Any]]) -> None:
        assert self._render is not None  # (set up before any item is processed)
        self._render.items(items, self._queue.error)
