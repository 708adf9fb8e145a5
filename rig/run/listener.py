"""The runner's listener: what beside a run is told of it (the live twin and its rerun stream,
`rig.live.residuals.Live`, is one), as a Protocol, and the runner's side of the conversation.

Like bluesky's RunEngine and its callbacks, the runner does not know what listens: it sends one
typed document per thing that happens (rig/run/listener_docs.py) through `emit`, one way. What
comes back comes only through `drain(until)`: the listener's model and residual blocks for the
session, its verdicts (an `abort` event is a trip; a warning is recorded and printed, and may
suspend: rig.run.suspend), its residual windows, and a step's results when asked; `close()` ends
it with its statistics. rig.run never imports rig.live.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from drivers.core.blocks import Block
from drivers.uncertainty import Budget
from rig.run.acquisition import SessionBuffer
from rig.run.listener_docs import (
    BlocksMeasured,
    Document,
    Drained,
    ListenerEvent,
    ModelBlocks,
    RigAttached,
    SessionOpened,
    SweepPoint,
    Until,
    WindowsDiscarded,
)
from rig.run.results import Trip
from rig.run.verdict import band_of, judge

if TYPE_CHECKING:
    from rig.protocol.plan import Plan, Step
    from rig.session import SessionWriter

__all__ = [
    "RunListener", "JudgesOnEn", "ListenerEvent", "ListenerLink", "ModelBlocks", "Document", "Drained",
    "Until", "sweep_axis",
]  # fmt: skip


@runtime_checkable
class JudgesOnEn(Protocol):
    """A listener that judges its residual windows on E_n (rig.live.window_en): given each
    channel's budget and a never-waiting look-up of each step's U_model (SI, k = 2; None while
    not yet computed: rig.run.model_u.ModelU.peek)."""

    def uncertainties(
        self, budgets: Mapping[str, Budget], u_model_of: Callable[[int], Mapping[str, float] | None]
    ) -> None: ...


@runtime_checkable
class RunListener(Protocol):
    """What the runner calls on what listens to a run: documents in, drains out, close."""

    def emit(self, doc: Document) -> None: ...
    def drain(self, until: Until | None = None) -> Drained: ...
    def close(self) -> Mapping[str, object]: ...


def sweep_axis(plan: Plan) -> str:
    """The setpoint that varies most across the plan (the sweep curve's x)."""
    names = ("frequency_hz", "load_kg", "vpp_v", "accumulator_pa", "bias_v")
    return max(names, key=lambda n: len({getattr(st.setpoints, n) for st in plan.steps}))


def _json(x: object) -> str:
    return json.dumps(x, default=str, sort_keys=True)


class ListenerLink:
    """The runner's side of one listener: its blocks into the session buffer (none for a step
    already ended), its events acted on, its per-step windows and sweep points.
    trip_now(trip) -> trip: the runner's (safe state first)."""

    def __init__(
        self,
        listener: RunListener,
        plan: Plan,
        buffer: SessionBuffer,
        echo: Callable[[str], None],
        trip_now: Callable[[Trip], Trip],
    ) -> None:
        self.listener = listener
        self.plan = plan
        self.buffer = buffer
        self.echo = echo
        self.trip_now = trip_now
        self.ended: set[int] = set()  # steps whose summary row is written
        self.axis = sweep_axis(plan)
        self.stats: dict[str, object] = {}  # the listener's statistics, from its close()
        self.busy = False  # a forced wait for a step's result is under way
        self.deadline: float | None = None  # until when a closing step's result is waited for
        self.channels: dict[str, str] = {}  # the listener's model channels (name -> units)
        self.late_blocks = 0  # its blocks that came after their step was closed
        self._events: list[ListenerEvent] = []  # drained, not yet acted on
        self._windows: list[Mapping[str, float]] = []  # drained, not yet in the session
        self.model_x: tuple[int, list[Block]] = (-1, [])  # a step's model x_L (settle: auto)
        self._polled = 0.0  # wall time of the last poll
        v = plan.protocol.residuals.verdict
        #: the twin's verdict's band in force (rig.run.verdict; the runner adds the rig file's)
        self.band_pct = band_of(v.flow_error_pct, "flow_error_pct" in v.model_fields_set, None)
        #: each step's model-flow uncertainty U_model (rig.run.model_u), set by the runner
        self.model_u: Callable[[int], float] | None = None
        #: each warning: (its window's end, its step, the window's length), for rig.run.suspend
        self.on_warning: Callable[[float, int, float], None] | None = None

    def emit(self, doc: Document) -> None:
        self.listener.emit(doc)

    def drain(self, until: Until | None = None) -> Drained:
        """Drain the listener: its blocks buffered for the session, its events and windows kept
        until acted on / written; -> what it handed back."""
        d = self.listener.drain(until)
        self.channels = dict(d.channels)
        self._events.extend(d.events)
        self._windows.extend(d.windows)
        self.write(d.blocks)
        return d

    def attach(self, rig_channels: Mapping[str, str]) -> dict[str, str]:
        """The rig's channels told; -> the listener's model channels (name -> units)."""
        self.emit(RigAttached(dict(rig_channels)))
        self.drain()
        return dict(self.channels)

    def start(
        self, s: SessionWriter, stopping: Callable[[], object], now: Callable[[], float]
    ) -> None:
        """The session exists: the listener told, its stream and its twin waited for (not
        longer once stopping() is true); what did not start is said in /events."""
        self.emit(SessionOpened(s.path))
        if not self.drain(Until("stream", 5.0, stop=stopping)).ready and not stopping():
            s.event(
                "stream",
                "the rerun stream was not ready within 5 s (or failed): the run starts without it",
                t_s=now(),
            )
        if not self.drain(Until("twin", 30.0, stop=stopping)).ready and not stopping():
            s.event(
                "twin",
                "the twin did not start within 30 s: its steps will be marked incomplete",
                t_s=now(),
            )

    def write(self, out: ModelBlocks) -> None:
        """Buffer the listener's model and residual blocks for their step of the session; they
        are written with the measured data (every write_interval_s)."""
        chans = self.channels
        for kind, i, b in out:
            if len(b.t_s) and b.channel in chans:
                if i in self.ended:  # past its step's end: the next step's ramp
                    self.late_blocks += 1
                    continue
                if kind == "model" and b.channel == "x_L" and i == self.model_x[0]:
                    self.model_x[1].append(b)
                self.buffer.add_model(i, kind, b)

    def watch_model_x(self, i: int) -> None:
        """Keep step i's model x_L blocks from now on (for its settle: auto)."""
        self.model_x = (i, [])

    def model_x_samples(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The watched step's model x_L so far: (t, x); None: none yet."""
        blocks = self.model_x[1]
        if not blocks:
            return None
        t = np.concatenate([b.t_s for b in blocks])
        x = np.concatenate([b.value for b in blocks])
        ok = np.concatenate([b.valid for b in blocks]).astype(bool) & np.isfinite(x)
        return t[ok], x[ok]

    def flush(self, session: SessionWriter | None, only_step: int | None = None) -> None:
        if session is None:
            return
        err = self.buffer.write_model(session, only_step)
        if err is not None:
            self.echo(f"warning: model data not written: {err}")

    def act_on_events(self, session: SessionWriter) -> None:
        """Warnings recorded and printed; an abort band trips the rig."""
        while self._events:
            e = self._events.pop(0)
            if e.level == "abort":
                raise self.trip_now(
                    Trip(
                        "residual",
                        f"residual interlock: {e.message} at t = {e.t_s:.4f} s",
                        channel=e.channel,
                        value=e.value,
                        limit=e.limit,
                        units="",
                        t_s=e.t_s,
                    )
                )
            session.event("residual_warning", e.message, t_s=e.t_s, step=e.step)
            self.echo(f"  warning: {e.message}")
            if self.on_warning is not None and 0 <= e.step < len(self.plan.steps):
                f = self.plan.steps[e.step].frequency_hz
                period = self.plan.protocol.residuals.window_cycles / f if f > 0 else math.inf
                self.on_warning(e.t_s, e.step, period)

    def blocks(
        self, session: SessionWriter, step: Step | None, blocks: list[Block], wall: float
    ) -> None:
        """Every block to the listener; its answers taken at 20 Hz (wall time)."""
        self.emit(BlocksMeasured(step, blocks))
        if wall - self._polled >= 0.05:
            self._polled = wall
            self.drain()
            self.act_on_events(session)

    def windows(self, session: SessionWriter, i: int) -> None:
        """The step's residual windows as one event (a JSON list of rows): one flush per step."""
        rows = [r for r in self._windows if r["step"] == i]
        if rows:
            session.event("residual_windows", _json(rows), t_s=rows[-1]["t1_s"], step=i)
        self.discard_windows(i)  # written: steps close in order (a run of hours)

    def discard_windows(self, upto_step: int) -> None:
        """No residual window of the steps up to `upto_step` kept, here or by the listener."""
        self._windows = [r for r in self._windows if r["step"] > upto_step]
        self.emit(WindowsDiscarded(upto_step))

    def results(self, session: SessionWriter, step: Step, wait_s: float) -> dict[str, float]:
        d = self.drain(Until("result", wait_s, step))
        self.act_on_events(session)
        r = dict(d.results or {})
        u = self.model_u(step.index) if self.model_u is not None else math.nan
        return {**r, **judge(r, self.band_pct), "flow_model_lpm_U": u}

    def offer_uncertainties(
        self, budgets: Mapping[str, Budget], u_model_of: Callable[[int], Mapping[str, float] | None]
    ) -> None:
        """The budgets and U_model to a listener that judges on E_n (JudgesOnEn); others
        are not told."""
        if isinstance(self.listener, JudgesOnEn):
            self.listener.uncertainties(budgets, u_model_of)

    def ready(self, step: Step) -> bool:
        """Has the listener's result for the step come (its blocks meanwhile buffered)?"""
        return self.drain(Until("arrived", 0.0, step)).ready

    def await_result(
        self, step: Step, force: bool, poll: Callable[[], object] | None, poll_s: float
    ) -> bool:
        """Close the step now? Yes once its result has come, or its deadline (3 s, or its
        measure_s if longer, from the first ask) has passed; force=True: waits for it now (5 s
        more at least), polling the rig meanwhile (poll=None: without). Never blocks otherwise."""
        ready = self.ready(step)
        if self.deadline is None:
            self.deadline = time.monotonic() + max(3.0, step.measure_s)
        deadline = self.deadline
        if not ready and force:
            deadline = max(deadline, time.monotonic() + 5.0)
            self.busy = True
            try:
                while not ready and time.monotonic() < deadline:
                    if poll is not None:
                        poll()
                    time.sleep(poll_s)
                    ready = self.ready(step)
            finally:
                self.busy = False
        return ready or force or time.monotonic() >= deadline

    def sweep_point(self, step: Step, results: Mapping[str, float]) -> None:
        self.emit(
            SweepPoint(
                self.axis,
                getattr(step.setpoints, self.axis),
                results.get("flow_lpm", math.nan),
                results.get("flow_model_lpm", math.nan),
            )
        )

    def close(
        self,
        session: SessionWriter,
        last: Step | None,
        results: Mapping[str, float] | None,
        t_s: float,
    ) -> None:
        """The last step's sweep point, then stop the listener; its statistics (the twin's
        largest lag, its errors, what the stream sent and dropped, the blocks that came after
        their step was closed) go in /events."""
        if last is not None and results is not None:
            self.sweep_point(last, results)
        self.stats = {**self.listener.close(), "late_model_blocks_dropped": self.late_blocks}
        session.event("twin", _json(self.stats), t_s=t_s)
