"""The rerun stream in a process of its own (`StreamProcess`), and that process's main loop.
The caller side pickles onto a bounded queue and never blocks; the child runs an ordinary
`rig.live.stream.Stream` at low priority and answers once it is ready and once it has closed.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Callable, Iterable, Mapping

from drivers.core.blocks import Block

from rig.live.cpu_watch import CpuWatch
from rig.live.stream_sink import StreamStats, check_sink, kind_of

if TYPE_CHECKING:
    from multiprocessing.connection import Connection
    from multiprocessing.queues import Queue

    from rig.live.stream import Stream

log = logging.getLogger("rig.live.stream")

#: a message to the child, its fields by its tag: ("open", sink, kw), ("blocks_of", kinds'
#: blocks), ("call", name, args, kwargs), ("close",)
_Item = tuple[Any, ...]

#: how long StreamProcess.close waits for the child's answer before stopping it, and how much
#: longer at most while the child is still working (its CPU time went on in the last second:
#: at nice 5 on a loaded machine, importing rerun and writing a saved stream's tail took more
#: than 5 s; a hung child uses none and is stopped at the first)
CLOSE_TIMEOUT_S, CLOSE_WORKING_MAX_S = 5.0, 45.0
#: ... and the child's Stream waits so for its worker (within the parent's wait above)
CHILD_WORKING_MAX_S = 30.0
#: how long an orphaned stream process (the rig's process died) spends closing its sink
ORPHAN_CLOSE_S = 3.0
#: data blocks are gathered on the caller's side for this long (or COALESCE_BLOCKS of them) and
#: handed over as one item: per item the child spent ~0.2 ms (queue, pipe, unpickling), most of
#: its CPU at the ~100 log_blocks calls a second of a real-time run; a step, event or sweep item
#: sends what is gathered first (so the view lags the data by this much at most while they flow)
COALESCE_S, COALESCE_BLOCKS = 0.1, 512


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

    def __init__(self, sink: str | None = None, *, max_pending: int = 4000, **kw: object) -> None:
        import multiprocessing as mp

        self.sink = "off"
        self.notes: list[str] = []
        self._dropped = {"blocks": 0, "samples": 0, "events": 0}
        self._gathered: list[tuple[str, list[Block]]] = []  # (kind, blocks) not yet handed over
        self._gathered_n = 0
        self._gathered_t = 0.0  # (monotonic) the first's
        self._closed = False
        self._opened = False
        self._stats: StreamStats | None = None
        self._ready: bool | None = None  # the child's sink open (None: not heard)
        self._final: dict[str, Any] | None = None  # the child's last word, if it came early
        self._proc = None
        if sink is not None:
            check_sink(sink, kw)
        if sink == "off":
            self._opened = True
            return
        from drivers.core.children import spawning

        ctx = mp.get_context("spawn")
        self._q = ctx.Queue(maxsize=max(1, int(max_pending)))
        # the end of this process never waits for the queue's feeder thread (blocked for ever
        # on a full pipe when the child is gone or hung)
        self._q.cancel_join_thread()
        self._reply, w = ctx.Pipe(duplex=False)
        with spawning() as pdeath:
            self._proc = ctx.Process(
                target=_stream_main,
                name="rerun-stream",
                daemon=True,
                args=(self._q, w, os.getpid(), pdeath),
            )
            self._proc.start()
        w.close()
        if sink is not None:
            self.open(sink, **kw)

    def open(self, sink: str, **kw: object) -> "StreamProcess":
        """Make the child's Stream: sink and arguments as `Stream(sink, **kw)`."""
        if self._opened:
            raise RuntimeError("this StreamProcess is already open")
        check_sink(sink, kw)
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

    def log_blocks(self, kind: str, blocks: Iterable[Block]) -> None:
        kind_of(kind)  # (a bad kind raises here, in the caller)
        bl = [b for b in blocks if len(b.t_s)]
        if not bl or self._proc is None or self._closed:
            return
        now = time.monotonic()
        if not self._gathered:
            self._gathered_t = now
        self._gathered.append((kind, bl))
        self._gathered_n += len(bl)
        if now - self._gathered_t >= COALESCE_S or self._gathered_n >= COALESCE_BLOCKS:
            self._hand_over()

    def _hand_over(self) -> None:
        """The gathered blocks to the child, as one item."""
        if not self._gathered:
            return
        g, n = _joined(self._gathered), self._gathered_n
        self._gathered, self._gathered_n = [], 0
        self._send(("blocks_of", g), n, sum(len(b.t_s) for _, bl in g for b in bl))

    def _call(self, name: str, a: tuple, kw: dict[str, Any]) -> None:
        self._hand_over()  # (the data first, as logged)
        self._send(("call", name, a, kw))

    # the Stream's calls, forwarded as they are (their signatures are Stream's: a caller's
    # mistake is mypy's to find here, not the child's to raise)
    def log_step(
        self, index: int, setpoints: Mapping[str, object], t_s: float | None = None, label: str = ""
    ) -> None:
        self._call("log_step", (index, dict(setpoints), t_s, label), {})

    def log_step_end(
        self, index: int, status: str = "completed", t_s: float | None = None, reason: str = ""
    ) -> None:
        self._call("log_step_end", (index, status, t_s, reason), {})

    def log_event(
        self, text: str, t_s: float | None = None, level: str = "INFO", step: int | None = None
    ) -> None:
        self._call("log_event", (text, t_s, level, step), {})

    def log_sweep_point(
        self,
        axis: str,
        x: float,
        measured_lpm: float,
        model_lpm: float | None = None,
        step: int | None = None,
        t_s: float | None = None,
    ) -> None:
        self._call("log_sweep_point", (axis, x, measured_lpm, model_lpm, step, t_s), {})

    def close(self, timeout: float | None = None) -> StreamStats:
        """Send what is queued, let the child flush and close its sink, and return its stats
        (with what this side dropped added). Waits at most `timeout` (default CLOSE_TIMEOUT_S)
        for the child's answer, then stops it (SIGTERM, then SIGKILL: a hung child is ended).
        A child that has died is not waited for."""
        if self._stats is not None:
            return self._stats
        self._hand_over()  # (what is gathered, before the close request)
        self._closed = True
        got = self._stop_child(timeout) if self._proc is not None else {}
        self._stats = self._merged_stats(got)
        if self._stats.dropped_blocks or self._stats.errors:
            log.warning(
                "rerun stream: %d blocks (%d samples) dropped, %d errors",
                self._stats.dropped_blocks,
                self._stats.dropped_samples,
                self._stats.errors,
            )
        return self._stats

    def _stop_child(self, timeout: float | None) -> dict[str, Any]:
        """Ask the child to close, wait for its last word (at most `timeout`, default
        CLOSE_TIMEOUT_S), then stop it, said in `notes` if it had to be ended or had ended
        early. Returns its last word (its stats' fields), {} if none came."""
        from drivers.core.children import stop_process

        assert self._proc is not None
        wait = CLOSE_TIMEOUT_S if timeout is None else float(timeout)
        t_end = time.monotonic() + wait
        if self._proc.is_alive():
            try:
                self._q.put(("close",), timeout=min(wait, 2.0))
            except Exception:  # noqa: BLE001 - a full queue of a hung child: give up on it
                self.notes.append("rerun stream process did not take the close request")
        got = self._final if self._final is not None else self._last_word(t_end)
        # a child that answered is ending: it gets its 2 s to exit, whatever the wait took
        join_s = 2.0 if got else max(0.0, min(2.0, t_end - time.monotonic()))
        how = stop_process(self._proc, join_s=join_s)
        if how in ("terminated", "killed"):
            self.notes.append(f"rerun stream process did not finish closing in time; {how}")
        elif self._proc.exitcode not in (0, None) and not got:
            self.notes.append(f"rerun stream process ended early (exit code {self._proc.exitcode})")
        return got

    def _last_word(self, t_end: float) -> dict[str, Any]:
        """The child's answer to the close request, waited for until `t_end` (monotonic) — or,
        while the child is still working, up to CLOSE_WORKING_MAX_S past it — or the child's
        end; {} if none came (a set-up answer on the way is skipped)."""
        assert self._proc is not None
        hard_end = t_end + CLOSE_WORKING_MAX_S
        busy = CpuWatch(self._proc.pid)
        while True:
            left = t_end - time.monotonic()
            if self._reply.poll(max(0.0, min(0.2, left if left > 0 else 0.2))):
                try:
                    got = self._reply.recv()
                except EOFError:  # the child is gone
                    return {}
                if not got.get("ready"):  # (the set-up's answer, if not waited for)
                    return got
            elif not self._proc.is_alive():
                return {}
            elif left <= 0 and (time.monotonic() >= hard_end or not busy.working()):
                return {}

    def _merged_stats(self, got: dict[str, Any]) -> StreamStats:
        """The stream's stats: the child's last word over a record of zeros, with what this
        side dropped (a full queue) and its notes added."""
        base = StreamStats(
            sink=self.sink,
            target="",
            queued_blocks=0,
            sent_blocks=0,
            sent_samples=0,
            invalid_samples=0,
            dropped_blocks=0,
            dropped_samples=0,
            dropped_events=0,
            send_calls=0,
            errors=0,
            first_error="",
            notes=(),
            # the child never answered: it died or hung (a stream never opened did not fail)
            failed=self._proc is not None and self.sink != "off" and not got,
        )
        base = replace(base, **got)
        return replace(
            base,
            queued_blocks=base.queued_blocks + self._dropped["blocks"],
            dropped_blocks=base.dropped_blocks + self._dropped["blocks"],
            dropped_samples=base.dropped_samples + self._dropped["samples"],
            dropped_events=base.dropped_events + self._dropped["events"],
            notes=tuple(base.notes) + tuple(self.notes),
        )

    def __enter__(self) -> "StreamProcess":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class OrphanFlag:
    """Raised when the rig's process is gone, by a signal handler or the watch thread: a plain
    attribute, no lock. (A threading.Event deadlocked: a second SIGTERM arriving while the main
    thread's first handler held the Event's lock ran the handler again on that very thread,
    which then waited for itself; the orphan outlived a kill -9 of the rig for minutes.)"""

    def __init__(self) -> None:
        self._raised = False

    def set(self) -> None:
        self._raised = True

    def is_set(self) -> bool:
        return self._raised


def _on_orphan_handler(orphaned: OrphanFlag) -> Callable[..., None]:
    """A handler that raises `orphaned` (once) and makes sure the process ends ORPHAN_CLOSE_S
    later, finished or not: SIGALRM, whose default action ends it (no lock taken, no thread
    started: it may run inside a signal handler)."""
    import signal

    def on_orphan(*_: object) -> None:
        if not orphaned.is_set():
            orphaned.set()
            signal.alarm(int(math.ceil(ORPHAN_CLOSE_S + 0.5)))

    return on_orphan


def _child_setup(parent_pid: int, pdeath: bool) -> OrphanFlag:
    """First: no Ctrl-C (the rig closes the stream after the safe state). When the rig's process
    dies the sink is closed (a saved .rrd gets its footer) within ORPHAN_CLOSE_S, then the
    process ends: SIGTERM from the kernel (PR_SET_PDEATHSIG) or the watch thread only raise the
    flag returned, which the main loop reads; a timer makes sure of the end. Then nice 5, and
    rerun (and the Stream) imported."""
    import signal

    from drivers.core.children import child_init

    orphaned = OrphanFlag()
    on_orphan = _on_orphan_handler(orphaned)
    signal.signal(signal.SIGTERM, on_orphan)  # also the rig's terminate(): close, end
    child_init(
        parent_pid,
        pdeath=pdeath,
        death_signal=signal.SIGTERM,
        on_orphan=on_orphan,
        name="rerun-stream",
    )
    try:
        os.nice(5)  # acquisition first: the viewer may lag (and drop), the rig may not
    except OSError:
        pass
    import rerun  # noqa: F401 - warm: the import costs about a second of CPU, spent now

    import rig.live.stream  # noqa: F401 - (and the model's constants it uses), at nice 5 too

    return orphaned


@dataclass
class _Child:
    """The child's state, read by its final answer whatever ended the loop."""

    stream: Stream | None = None  # the Stream, once opened
    orphan: bool = False  # the rig's process is gone


def _serve(q: Queue[_Item], reply: Connection, orphaned: OrphanFlag, child: _Child) -> None:
    """Take items off the queue until "close" (or the rig's process is gone): open the Stream,
    hand it blocks and calls. After a failed set-up (answered here) it returns at once."""
    import queue

    from rig.live.stream import Stream

    while True:
        if orphaned.is_set():  # the rig's process died: close the sink
            child.orphan = True
            return
        try:
            item = q.get(timeout=0.1)
        except queue.Empty:
            continue
        except (EOFError, OSError):
            child.orphan = True
            return
        if item[0] == "close":
            return
        if item[0] == "open":
            try:
                child.stream = Stream(
                    item[1], **{"close_working_max_s": CHILD_WORKING_MAX_S, **item[2]}
                )
            except Exception as e:  # noqa: BLE001 - reported as a failed stream, never raised
                reply.send(
                    {"failed": True, "errors": 1, "first_error": f"set-up: {type(e).__name__}: {e}"}
                )
                return
            reply.send({"ready": True})
        elif child.stream is None:
            continue  # (nothing is sent before open)
        elif item[0] == "blocks_of":
            for kind, blocks in item[1]:
                child.stream.log_blocks(kind, blocks)
        else:
            getattr(child.stream, item[1])(*item[2], **item[3])  # one of its log_* methods


def _joined(gathered: list[tuple[str, list[Block]]]) -> list[tuple[str, list[Block]]]:
    """Gathered (kind, blocks) joined into one block per kind and channel, in order, before
    they are pickled: the pickling (the caller's feeder thread) and unpickling (the child) cost
    ~10 us a block, a join ~3 us an array. (So this flavour's stats count joined blocks;
    samples are as logged.)"""
    from drivers.core.blocks import Block

    by: dict[tuple[str, str, str], list[Block]] = {}
    for kind, bl in gathered:
        for b in bl:
            by.setdefault((kind, b.channel, b.units), []).append(b)
    out: dict[str, list[Block]] = {}
    for (kind, _, _), bl in by.items():
        out.setdefault(kind, []).append(bl[0] if len(bl) == 1 else Block.concat(bl))
    return list(out.items())


def _finish(child: _Child, reply: Connection) -> bool:
    """Close the Stream (an orphan's briefly) and send its stats ({} if it never opened).
    True if nothing of it is left running (its sink flushed and closed, or never opened)."""
    s = child.stream
    st = None if s is None else s.close(timeout=ORPHAN_CLOSE_S if child.orphan else None)
    last = {} if st is None else dict(st.__dict__)
    if last:  # (the rerun import at its start included: about a second)
        t = os.times()
        last["cpu_s"] = t.user + t.system
    with contextlib.suppress(Exception):  # nobody left to tell
        reply.send(last)
    return not _worker_left()


def _worker_left() -> bool:
    """A Stream's worker (rig/live/stream.py's thread "rerun-stream") still running: its close
    timed out while it wrote."""
    import threading

    return any(t.name == "rerun-stream" and t.is_alive() for t in threading.enumerate())


def _stream_main(q: Queue[_Item], reply: Connection, parent_pid: int, pdeath: bool = False) -> None:
    orphaned = _child_setup(parent_pid, pdeath)
    child = _Child()
    try:
        _serve(q, reply, orphaned, child)
    finally:
        done = _finish(child, reply)
    # its sink closed and its last word sent (or the rig's process gone): the process ends at
    # once, without waiting for the queue's feeder or the viewer's threads, nor an interpreter's
    # teardown with rerun loaded (1.7 s of a smoke run's clean-up at load 12); a worker still
    # writing (its close timed out) gets the ordinary exit
    if child.orphan or done:
        os._exit(0)
