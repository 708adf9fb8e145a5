"""The live twin in a process of its own (`TwinProcess`) and that process's loop (`_worker`):
the runner's calls only queue and return; the child, at low priority, runs a
`rig.live.twin.TwinCore` and sends back model and residual blocks, results, errors and its lag.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # (the core is imported in the child)
    from drivers.core.blocks import Block
    from rig.live.twin import StepInput


#: the twin's nice value: the rig's own (0). The twin is the product (the stream, a view, runs at
#: nice 5); at nice 10 two CPU-bound neighbours starved it: 0.65-1.2 s behind at load 3-4, 11 s
#: at load 9. It needs ~0.1 core, in bursts that leave the acquisition's threads their wake-ups.
TWIN_NICE = 0
#: while the model is behind the data, its blocks go to the rig's process at most this often
#: (wall s): each chunk of 20 ms gave 20 blocks, ~1000 a second to pickle, send and write
SEND_S = 0.05


def _worker(inq, outq, params_dict, drive, parent_pid: int, pdeath: bool, max_behind_s: float):
    # first: no Ctrl-C (the rig's process owns it), and end with the rig's process, whatever
    # this one is doing (the warm-up compiles the model for seconds)
    from drivers.core.children import child_init

    child_init(parent_pid, pdeath=pdeath, name="meha-twin")
    outq.cancel_join_thread()  # the end never waits for a reader that stopped reading
    if TWIN_NICE:
        try:
            os.nice(TWIN_NICE)
        except OSError:
            pass
    from model import Params
    from rig.live.twin import TwinCore

    core = TwinCore(Params(**params_dict), drive=drive, max_behind_s=max_behind_s)
    core.warm_up()
    outq.put(("ready", None, None))
    finishing: set[int] = set()
    last_lag = last_out = 0.0
    while True:
        try:
            busy = core.step_compute()
        except Exception as e:  # noqa: BLE001 - report, keep serving
            outq.put(("error", core.current, repr(e)))
            busy = False
            st = core.steps.get(core.current) if core.current is not None else None
            if st is not None:
                st.pending.clear()
        now = time.monotonic()
        # the blocks go whenever the model has caught up with the data, else every SEND_S
        if _send(core, outq, finishing, not busy or now - last_out >= SEND_S):
            last_out = now
        if now - last_lag > 0.1:
            outq.put(("lag", core.current, core.lag_s()))
            last_lag = now
        try:
            msg = inq.get(timeout=0 if busy else 0.02)
        except queue.Empty:
            continue
        while msg is not None:
            kind, arg = msg
            if kind == "stop":
                _send(core, outq, finishing, True)
                outq.put(("stopped", None, None))
                return _exit_now()
            if kind == "step":
                core.begin_step(arg)
            elif kind == "blocks":
                core.feed(arg)
            elif kind == "measure":
                core.set_measure_window(*arg)
                finishing.add(arg[0])
            try:
                msg = inq.get_nowait()
            except queue.Empty:
                msg = None


def _exit_now() -> None:
    """The twin's process ends now, once asked to stop: its last blocks and word are for a
    reader that has stopped reading (close() asks once it has the twin's statistics), and an
    interpreter's teardown (numba's, llvmlite's) took 0.7-0.8 s at load 9. (A test replaces it.)"""
    os._exit(0)


def _send(core, outq, finishing: set[int], flush: bool) -> bool:
    """To the rig's process: the steps given up, the results of the steps in `finishing` (their
    measure windows known) that are complete, and before them (or with `flush`) the model and
    residual blocks computed so far, in one message, a channel's consecutive pieces joined.
    True if the blocks went."""
    after: list[tuple[str, int, dict | None]] = []
    for i in core.take_given_up():
        finishing.discard(i)
        after.append(("given_up", i, None))
    for i in list(finishing):
        r = core.finish_step(i)
        if r is not None:
            after.append(("result", i, r))
            finishing.discard(i)
    if flush or after:
        out = core.take_output()
        if out:
            outq.put(("blocks", None, packed(out)))
    for item in after:
        outq.put(item)
    return flush or bool(after)


def packed(items: list[tuple[str, int, Block]]) -> list[tuple[str, int, Block]]:
    """(kind, step, block) items with each channel's consecutive pieces (same kind and step,
    each after the one before) joined into one block, in the order of their first piece: one
    pickle and one session write instead of one per poll's piece (each answered chunk cuts
    every pending block)."""
    from drivers.core.blocks import Block

    runs: dict[tuple[str, int, str], list[Block]] = {}
    order: list[tuple[tuple[str, int, str], list[Block]]] = []
    for kind, i, b in items:
        key = (kind, i, b.channel)
        run = runs.get(key)
        if run is not None and len(b.t_s) and len(run[-1].t_s) and b.t_s[0] <= run[-1].t_s[-1]:
            run = None  # not after it (never seen): a piece of its own
        if run is None:
            run = runs[key] = []
            order.append((key, run))
        run.append(b)
    return [(k[0], k[1], r[0] if len(r) == 1 else Block.concat(r)) for k, r in order]


#: a started twin that says nothing for this long is taken as hung (it reports every 0.1 s; on a
#: loaded 2-core machine it may be starved for a while, hence the margin)
SILENT_S = 10.0
#: the steps whose results are kept (the runner takes a step's result as the step closes, at most
#: a few steps later; all of them grew the rig process by ~5 kB a step in a run of hours)
KEEP_RESULTS = 64


class TwinProcess:
    """The twin in a separate process. Every call returns at once."""

    def __init__(self, params, *, drive: str = "voltage", max_behind_s: float | None = None):
        from drivers.core.children import spawning
        from rig.live.twin import MAX_BEHIND_S

        ctx = mp.get_context("spawn")
        self._in, self._out = ctx.Queue(), ctx.Queue()
        # the end of this process never waits for the feeder thread of `_in`: with the twin
        # gone or hung it blocks for ever on a full pipe (seen: > 7 min in the exit handler)
        self._in.cancel_join_thread()
        self._gone: str | None = None  # why the twin's process ended early
        self._closed: str | None = None  # how close() ended it
        self._stop_asked = False  # ask_stop() (or close()) has sent the stop
        self._heard = time.monotonic()  # when it last said anything
        self._silent_since: float | None = None  # silent (see `alive`) since, if it is now
        with spawning() as pdeath:
            self._proc = ctx.Process(
                target=_worker,
                name="meha-twin",
                daemon=True,
                args=(
                    *(self._in, self._out, params.as_dict(), drive, os.getpid(), pdeath),
                    MAX_BEHIND_S if max_behind_s is None else max_behind_s,
                ),
            )
            self._proc.start()
        self.lag_s = 0.0
        self.max_lag_s = 0.0
        self.errors: list[str] = []
        self.results: dict[int, dict] = {}
        #: steps the twin gave up (too far behind: rig.live.twin.MAX_BEHIND_S), the last ones
        self.given_up: dict[int, None] = {}
        self.given_up_total = 0
        self.ready = False
        self._batch: list = []
        self._batch_t = time.monotonic()

    def feed(self, blocks, batch_s: float = 0.05) -> None:
        """Queue blocks for the twin; they go over in batches every batch_s (wall time), so the
        pickling costs the acquisition process one call per batch, not per poll."""
        self._batch.extend(blocks)
        now = time.monotonic()
        if self._batch and now - self._batch_t >= batch_s:
            self._flush_batch(now)

    @property
    def alive(self) -> bool:
        """The twin's process is running and answering. Once it has ended (killed, crashed),
        for good: nothing more is queued for it, nobody waits for its results, and the reason is
        in `errors`. Silent for SILENT_S after its start (it reports its lag every 0.1 s: hung,
        or starved of the CPU), only while it is: no measured blocks are queued for it (a queue
        nobody reads only grows) and nobody waits for its results, but it is still told each
        step, so that once it answers again it goes on with the newest ones (the steps it has
        no data for are given up: rig.live.twin.MAX_BEHIND_S); each silence is in `errors`.
        In a 2-hour soak a twin starved for 10 s by a neighbour was dropped for the remaining
        118 minutes when a silence was for good."""
        if self._gone is not None:
            return False
        if not self._proc.is_alive():
            self._gone = f"the twin's process ended (exit code {self._proc.exitcode})"
            self.errors.append(self._gone)
            return False
        silent = self.ready and time.monotonic() - self._heard > SILENT_S and self._out.empty()
        if silent and self._silent_since is None:
            self._silent_since = self._heard
            self.errors.append(f"the twin's process stopped answering (nothing for {SILENT_S:g} s)")
        return not silent

    def _heard_again(self, now: float) -> None:
        if self._silent_since is not None:
            self.errors.append(
                f"the twin's process answered again after {now - self._silent_since:.1f} s"
            )
            self._silent_since = None
        self._heard = now

    def _put(self, item: tuple) -> None:
        """Blocks only while the twin answers; a step's start and measure window while its
        process runs (see `alive`)."""
        if self._closed is not None:
            return
        answering = self.alive  # (marks the process gone if it has ended)
        if self._gone is None and (answering or item[0] != "blocks"):
            self._in.put(item)

    def _flush_batch(self, now: float | None = None) -> None:
        if self._batch:
            self._put(("blocks", [b for _, _, b in packed([("", 0, b) for b in self._batch])]))
            self._batch = []
        self._batch_t = time.monotonic() if now is None else now

    def begin_step(self, inp: StepInput) -> None:
        self._flush_batch()
        self._put(("step", inp))

    def end_measure(self, index: int, t0: float, t1: float) -> None:
        self._flush_batch()
        self._put(("measure", (index, t0, t1)))

    def poll(self) -> list[tuple[str, int, Block]]:
        """Model and residual blocks ready so far: [(kind, step, Block)]."""
        out: list[tuple[str, int, Block]] = []
        while True:
            try:
                kind, i, x = self._out.get_nowait()
            except queue.Empty:
                return out
            self._heard_again(time.monotonic())
            if kind == "blocks":
                out.extend(x)
            elif kind in ("model", "residual"):
                out.append((kind, i, x))
            elif kind == "lag":
                self.lag_s = float(x)
                self.max_lag_s = max(self.max_lag_s, self.lag_s)
            elif kind == "result":
                self.results[i] = x
                while len(self.results) > KEEP_RESULTS:  # a run of hours: only the last steps'
                    del self.results[next(iter(self.results))]
            elif kind == "given_up":
                self.given_up_total += 1
                self.given_up[i] = None
                while len(self.given_up) > KEEP_RESULTS:
                    del self.given_up[next(iter(self.given_up))]
            elif kind == "error":
                self.errors.append(f"step {i}: {x}")
            elif kind == "ready":
                self.ready = True

    def wait_result(self, index: int, timeout_s: float) -> tuple[dict | None, list]:
        """Wait (wall time) for a step's result; returns it (None if it did not come) and the
        blocks that arrived meanwhile."""
        self._flush_batch()
        t_end = time.monotonic() + timeout_s
        got = []
        while (
            index not in self.results
            and index not in self.given_up
            and time.monotonic() < t_end
            and self.alive
        ):
            got += self.poll()
            time.sleep(0.005)
        got += self.poll()
        return self.results.get(index), got

    def ask_stop(self) -> None:
        """Ask the twin's process to stop, without waiting (close() waits): so that it ends
        while its caller closes something else."""
        if self._closed is None and not self._stop_asked:
            self._stop_asked = True
            self._put(("stop", None))

    def close(self, timeout_s: float = 3.0) -> str:
        """Stop the twin's process: asked to stop (unless ask_stop() has), then (after
        `timeout_s`, at once if it never got ready: it has nothing to give) SIGTERM, then
        SIGKILL. Returns how it ended."""
        from drivers.core.children import stop_process

        if self._closed is not None:
            return self._closed
        self.ask_stop()
        self._closed = stop_process(self._proc, join_s=timeout_s if self.ready else 0.0)
        self._in.close()
        return self._closed
