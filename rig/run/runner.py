"""The runner: walks a validated protocol plan on a rig and writes one session file.

    from rig.protocol import load as protocol
    from rig.run import runner
    from drivers.bench.rig import Rig
    plan = protocol.load("smoke.yaml")
    with Rig.open(None, fast=True) as rig:          # None: the built-in simulated rig
        outcome = runner.Runner(plan, rig, out_dir="sessions").run()
    outcome.status, outcome.reason, outcome.path

What one run does (the runner owns safety):

1. The limits in force (rig/protocol/limits.py: the stricter of the protocol's and the rig's, given
   as checked by `rig.protocol.load.load_on_rig`, else computed here); every step is checked
   against them before anything moves.
2. The session file is opened (every step and channel pre-created), the rig is brought to its
   safe state (generator output off, amplifier standby) and acquisition is started.
3. Each step: the operator prompts (prompts.py), the piston re-centred if needed (stroke.py), the
   rig settles for `settle_s` counted from the moment the drive starts to change: during its
   first `ramp_s` the drive is ramped (drive.py; the first step switches it on from 0.01 Vpp);
   then measured for `measure_s`, on the rig clock: `settle_s + measure_s` (the measurement
   starts later only if the generator's settings outlast the settle: when the ramp is done).
4. Then the safe state again; the session is closed `completed`; the rig is closed.

Time: the runner never sleeps on wall time to wait for rig time. It polls `rig.read_blocks()`
(20 ms of wall sleep in real time, 10 ms in virtual time) until the rig clock reaches the end of
a ramp setting or of the settling, and the data reach the end of the measurement; on a virtual
clock it holds rig time still between those waits (drive.py `passing`), so its own work costs no
rig time on a busy machine. A step's end is written at the next step's first write (steps.py).

Safety (safety.py): every sample is checked as it arrives. A TRIP: `rig.safe_state()` at once,
then the trip is recorded (`/events`, kind `trip`), the step and the session end `aborted` with
that reason. SIGINT and SIGTERM do the same (signals.py: a second Ctrl-C cannot skip the safe
state or the cleanup). Any other exception: the safe state, the session `failed` with the reason.
Cleanup always runs and is guarded call by call. A suspender (suspend.py) holds the drive
instead: the step is re-run from its settle once it is clear (the abort conditions win).

Data (acquisition.py): every block goes to the session as it arrives, batched for ~0.25 s, split
at each step's end of measurement. After the last step's measurement and after a trip, the
samples up to the safe state are kept in the last step (not counted in its statistics). A
listener (listener.py, e.g. the live twin) hears every block and step; its model blocks take the
same buffer. Per-step results and the outcome: results.py; the session's other records:
records.py; the terminal: terminal.py. The Runner's parts, each given what it uses: a step's
results (step_results.py), the set-up and the cleanup (run_ends.py).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from drivers.bench.riglike import RigLike, SafeStateReport
from rig.run.acquisition import Acquisition, write_interval_of
from rig.run.drive import RAMP_DT_S, RAMP_MAX_STEPS, RAMP_MIN_VPP, WAIT_SLACK_S, Drive
from rig.run.flow import flow_from_displacement
from rig.protocol.limits import LimitsError, LimitsInForce, check_plan, effective_limits
from rig.run.listener import ListenerLink, RunListener
from rig.run.listener_docs import MeasureBegan, MeasureEnded, StepBegan
from rig.run.prompts import Prompts, default_confirm
from rig.run.records import model_facts, record_failed_connect
from model.units import M3S_TO_LPM
from rig.run.results import (
    RESULT_UNITS,
    RESULTS,
    Interrupted,
    RigStalled,
    RunOutcome,
    Trip,
    format_step_line,
    kept_results,
    kept_timeline,
    step_results,
)
from rig.run.run_ends import RunEnds
from rig.run.run_facts import RunFacts, RunParts
from rig.run.step_results import RunCalls, StepResults
from rig.run.safety import Monitor, classify, invalid_data
from rig.run.settle import SettleUsed, watch_and_settle
from rig.run.signals import StopSignals
from rig.run.steps import StepBook
from rig.run.stroke import StrokeKeeper
from rig.run.suspend import SuspendControl
from rig.run.terminal import Terminal

if TYPE_CHECKING:
    from rig.protocol.plan import Plan, Step
    from rig.run.control import Keys
    from rig.session import SessionWriter


__all__ = [
    "Runner",
    "RunOutcome",
    "LimitsInForce",
    "LimitsError",
    "Trip",
    "Interrupted",
    "RigStalled",
    "effective_limits",
    "check_plan",
    "step_results",
    "RESULTS",
    "RESULT_UNITS",
    "format_step_line",
    "record_failed_connect",
    "RunListener",
    "RAMP_DT_S",
    "RAMP_MAX_STEPS",
    "RAMP_MIN_VPP",
    "flow_from_displacement",
    "SafeStateReport",
    "M3S_TO_LPM",
]


class Runner:
    """Runs one plan on one (opened, connected) rig. `run()` never raises for a trip, a Ctrl-C or
    an instrument failure: it returns a RunOutcome (and the session says the same).

    out_dir: where the session goes (created if missing). yes: answer operator prompts on a real
    rig without asking. confirm(text) -> bool: how a person is asked (default click.confirm).
    echo(line): result and status lines (default: stdout, above the progress bar). progress: a
    tqdm bar on stderr (None: only if stderr is a terminal). close_rig: close the rig at the end.
    limits: the limits in force, as checked (`rig.protocol.load.load_on_rig(...).limits`; None:
    computed here from the plan and the rig file). live: a RunListener (the live twin), or None.
    keys: the operator's p/r keys (None: if stdin is the terminal in front; a Keys: that one)."""

    def __init__(
        self,
        plan: Plan,
        rig: RigLike,
        *,
        out_dir: str | os.PathLike = "sessions",
        yes: bool = False,
        confirm: Callable[[str], bool] | None = None,
        echo: Callable[[str], None] | None = None,
        progress: bool | None = None,
        params_text: str | None = None,
        area_m2: float | None = None,
        close_rig: bool = True,
        handle_signals: bool = True,
        write_interval_s: float | None = None,
        check_interval_s: float = 0.1,
        stall_timeout_s: float = 10.0,
        poll_s: float | None = None,
        attrs: dict[str, object] | None = None,
        live: RunListener | None = None,
        limits: LimitsInForce | None = None,
        keys: bool | Keys | None = None,
    ) -> None:
        self.plan, self.rig, self.live = plan, rig, live
        self.out_dir = Path(out_dir)
        self.close_rig, self.handle_signals = close_rig, handle_signals
        self.virtual = bool(rig.clock.virtual)
        self.write_interval_s = (
            write_interval_s if write_interval_s is not None else write_interval_of(self.virtual)
        )
        self.simulated = bool(rig.simulated)
        # wall nap between polls: 20 ms in real time (a sample is checked at most ~20 ms after it
        # arrives; polling every 5 ms cost the rig's process 0.1 core for nothing); 10 ms in
        # virtual time, where polling more often only slows the plant down
        self.poll_s = poll_s if poll_s is not None else (0.01 if self.virtual else 0.02)
        self.extra_attrs = dict(attrs or {})
        self.limits = limits if limits is not None else effective_limits(plan, rig.config)
        check_plan(plan, self.limits)
        self.params_text, self.area_m2 = model_facts(params_text, area_m2)
        self.terminal = Terminal(plan, echo, progress)
        self.drive = Drive(rig, self.limits, self._trip_now)
        self.prompts = Prompts(
            self.drive,
            self.terminal,
            simulated=self.simulated,
            yes=yes,
            confirm=confirm or default_confirm,
            nap_s=self.poll_s,
        )
        self._init_data_path(check_interval_s, stall_timeout_s)
        self.stroke = StrokeKeeper(plan, rig, self.prompts, self._trip_now, self.monitor)
        self._init_run_state()
        self.suspend = SuspendControl(
            plan, self.limits, rig.config, self.drive, self.terminal, self._trip_now, live=live
        )
        self.monitor.on_event = self.suspend.cond.rig_event
        if self.link is not None:
            self.link.on_warning = self.suspend.cond.warning
        self._init_ends(keys)

    def _init_data_path(self, check_interval_s: float, stall_timeout_s: float) -> None:
        """Acquisition (every sample classified against the limits), the safety monitor, the
        listener's link and the results the session holds."""
        lim, live = self.limits, self.live
        self.acq = Acquisition(self.rig.channels, lambda c: classify(c, lim))
        self.monitor = Monitor(
            self.rig,
            self.acq,
            lim,
            self._trip_now,
            check_interval_s=check_interval_s,
            stall_timeout_s=stall_timeout_s,
        )
        self.link = (
            ListenerLink(live, self.plan, self.acq.buffer, self.echo, self._trip_now)
            if live is not None
            else None
        )

    def _init_run_state(self) -> None:
        self.book = StepBook(self.plan, self.acq, self.link, self.echo, self._poll, self.poll_s)
        self._t_end = math.inf  # current step's end of measurement (split point)
        self._in_ramp = False
        self.stop = StopSignals()
        self._on_signal = self.stop.on_signal  # what a caller hands its signals to (rig run)
        self._last_write = 0.0
        self._suspendable = False  # the open step may be suspended now (rig.run.suspend)
        self._done_s = 0.0  # planned rig seconds of the steps done
        self._step_t0 = 0.0
        self.results, self.timeline = kept_results(), kept_timeline()  # the last ones only

    def _init_ends(self, keys: bool | Keys | None) -> None:
        """The parts given the rest: a step's results (_results_of), the set-up and cleanup."""
        calls = RunCalls(
            self._now,
            self.echo,
            self._write_pending,
            self._wait_until,
            self._trip_now,
            self._s,
            self._poll,
        )
        a, p = self.area_m2, self.params_text
        self._results_of = StepResults(self.rig, self.acq, a, p, self.suspend, calls)
        facts = RunFacts(
            self.plan,
            self.rig,
            self.live,
            self.out_dir,
            self.close_rig,
            self.virtual,
            self.limits,
            a,
            p,
            self.extra_attrs,
            keys,
            self.poll_s,
        )
        parts = RunParts(
            self.terminal,
            self.drive,
            self.prompts,
            self.acq,
            self.monitor,
            self.link,
            self.book,
            self.stop,
            self.suspend,
            self.results,
            self._results_of,
        )
        self._ends = RunEnds(facts, parts, calls)

    @property
    def live_stats(self) -> dict:
        """The listener's statistics, once closed ({} before)."""
        return self._ends.live_stats

    def echo(self, line: str) -> None:
        self.terminal.echo(line)

    # ---------------------------------------------------------------- the data path
    @property
    def session(self) -> SessionWriter | None:
        return self.book.session

    def _now(self) -> float:
        return float(self.rig.clock.now())

    def _s(self) -> SessionWriter:
        return self.book.s()

    def _trip_now(self, trip: Trip) -> Trip:
        trip.safe_state_errors = self.drive.safe_state()  # safe state first, record second
        trip.safe_state = self.drive.last_safe
        if trip.step is None:
            trip.step = self.book.open
        return trip

    def _poll(self) -> int:
        """Read, check, buffer and tell every block; Trip (after the safe state), Interrupted."""
        blocks = self.monitor.read(self._s(), self.book.open)
        step = self.plan.steps[self.book.open] if self.book.open is not None else None
        if self.link is not None:
            self.link.blocks(self._s(), step, blocks, time.monotonic())
        n_new = sum(len(b.t_s) for b in blocks)
        self.monitor.watch(n_new)
        if self.stop.count:
            raise Interrupted(self.stop.reason or "interrupted by operator")
        ref = self.acq.newest() if self.virtual else self._now()  # as the silence check's
        self.suspend.after_poll(self._s(), step, self._suspendable, blocks, self.acq, ref)
        if time.monotonic() - self._last_write >= self.write_interval_s:
            self._write_pending(self._t_end)  # what is past this step's end waits for the next
        return n_new

    def _wait_clock(self, T: float, step: Step) -> None:
        """Poll until the rig clock reaches T (ramp, settle; virtual time stops at T)."""
        with self.drive.passing(T):
            while True:
                self._poll()
                now = self._now()
                self._bar(step, min(now, T))
                if now >= T - 1e-9:
                    return
                time.sleep(min(self.poll_s, max(T - now, 0.0)) if not self.virtual else self.poll_s)

    def _wait_until(self, T: float, step: Step, slow: bool = False) -> None:
        """Poll until the data reach rig time T (never a wall sleep to wait for rig time)."""
        with self.drive.passing(T + WAIT_SLACK_S):
            while True:
                self._poll()
                self._bar(step, min(self._now(), T))
                if self.acq.reached(T, self._now(), slow):
                    return
                # a short wall nap between polls (never to wait for rig time): polling flat out
                # would take the GIL from the acquisition threads and slow the rig down
                time.sleep(self.poll_s)

    def _bar(self, step: Step, t_now: float) -> None:
        self.terminal.update(step, t_now - self._step_t0, self._done_s)

    def _write_pending(self, until: float = math.inf) -> None:
        """Write the buffered samples with t < until to the open step; keep the rest. The
        step before it, if it is still being closed, gets its samples first."""
        if self._in_ramp:  # not while the generator is being stepped
            return
        self._last_write = time.monotonic()
        self.book.finish_closing()
        if self.book.open is not None:
            self.book.write_to(self.book.open, until)
        if self.link is not None:
            self.link.flush(self.session)

    # ---------------------------------------------------------------- one step
    def _mark(self, what: str, step: int | None = None) -> None:
        """The run's timeline (what, step, wall, rig time): where the time goes."""
        self.timeline.append((what, step, time.monotonic(), self._now()))

    def _event(self, step: Step) -> Callable[[str, str], None]:
        s = self._s()
        return lambda kind, msg: s.event(kind, msg, t_s=self._now(), step=step.index)

    def _run_step(self, step: Step, last: bool) -> None:
        s = self._s()
        i = step.index
        self._step_t0 = self._now()
        self._mark("step", i)
        if i not in self.suspend.counts:  # (a re-run after a suspension: begun already)
            s.begin_step(i, t_s=self._step_t0)
        # the session's statistics: nothing counts until the measure start is known (from
        # begin_measure(t_m0) on, samples with t >= t_m0 count; the split at t_m1 ends it)
        s.begin_measure(i, t_s=math.inf)
        self.book.open_step(i)
        self.stroke.step_opens(i)  # the last step's travel ends before any prompt (stroke.py)
        self._t_end = math.inf
        self.acq.clear_window()
        if step.prompts:  # the previous step's line before the prompts
            self.book.finish_closing(force=True)
        t_change, t_ramp_end = self._change_drive(step)
        if step.settle_auto is None:
            t_m0 = max(t_change + step.settle_s, t_ramp_end)
            self._begin_measure(step, t_m0, t_ramp_end)
            self._mark("settle", i)
            self._wait_clock(t_m0, step)  # settle
            settled = SettleUsed(t_m0, t_m0 - t_change, None, None)
        else:
            self._begin_live(step, t_ramp_end)
            self._mark("settle", i)
            settled = self._settle_auto(step, t_change, t_ramp_end)
            t_m0 = settled.t_m0
            self._begin_measure(step, t_m0, None)
        t_m1 = t_m0 + step.measure_s
        self._mark("measure", i)
        self._wait_until(t_m1, step, slow=True)  # measure: every channel, the flow meter too
        self._suspendable = False
        self._mark("measured", i)
        results = {**self._results_of.of(step, judge=True), **settled.results()}
        self._check_invalid(i, t_m0, t_m1)
        if self.live is not None:
            self.live.emit(MeasureEnded(step, t_m0, t_m1))
            if last:  # nothing follows: give the twin a moment to finish the last step
                results.update(self._ends.last_listener_result(step, t_m1))
        self._done_s += step.duration_s
        self.results.append(results)
        self._step_measured(step, results, t_m1, last)
        self.acq.window = None

    def _begin_live(self, step: Step, t_ramp_end: float) -> None:
        """The listener told what the rig applied (at the ramp's end)."""
        if self.live is not None:
            f, vpp, off = self.drive.setting
            gain = float(self.rig.config.amplifier.gain)
            d = {"frequency_hz": f, "vpp_v": vpp, "offset_v": off, "gain": gain}
            self.live.emit(StepBegan(step, d, t_ramp_end))

    def _begin_measure(self, step: Step, t_m0: float, t_ramp_end: float | None) -> None:
        """The measure window [t_m0, t_m0 + measure_s) (t_ramp_end: the listener's step begins
        too)."""
        t_m1 = t_m0 + step.measure_s
        self.acq.narrow(t_m0, t_m1)
        self._t_end = t_m1
        self._s().begin_measure(step.index, t_s=t_m0)
        if t_ramp_end is not None:
            self._begin_live(step, t_ramp_end)
        if self.live is not None:
            self.live.emit(MeasureBegan(step, t_m0, t_m1))

    def _settle_auto(self, step: Step, t_change: float, t_ramp_end: float) -> SettleUsed:
        """settle: auto (rig.run.settle): x_L watched from the ramp's end until steady."""
        wait = lambda T: self._wait_clock(T, step)  # noqa: E731
        return watch_and_settle(
            step, t_change, t_ramp_end, self.acq, self.link, self._now, wait, self._event(step)
        )

    def _change_drive(self, step: Step) -> tuple[float, float]:
        """The prompts, the piston re-centred (stroke.py), the ramp; -> (the rig time the
        drive began to change, the rig time the ramp ended)."""
        i = step.index
        event = self._event(step)
        if i in self.suspend.counts:  # re-run after a suspension: its prompts were answered
            was_off = not self.drive.on
        else:
            was_off = self.prompts.handle(step, event, self._poll, self.acq)
        was_off = self.stroke.before_step(step, event, self._poll) or was_off  # (stroke.py)
        self._suspendable = True
        self._mark("ramp", i)
        ramp_s = step.ramp_s
        if was_off:  # back on from zero after an operator action: ramp, inside the settle
            ramp_s = max(ramp_s, min(float(self.plan.protocol.defaults.ramp_s), step.settle_s))
        t_change = self._now()  # the settle counts from the drive change on
        self._in_ramp = True  # writing waits: the settle has time for it
        try:
            t_ramp_end = self.drive.ramp(
                step, ramp_s, lambda T: self._wait_clock(T, step), lambda msg: event("drive", msg)
            )
        finally:
            self._in_ramp = False
        return t_change, t_ramp_end

    def _step_measured(
        self, step: Step, results: dict[str, float], t_m1: float, last: bool
    ) -> None:
        i = step.index
        if last:
            # keep the step open: the samples up to the safe state go in it too, but no longer
            # count towards its statistics (begin_measure(inf): "from t = inf on")
            self._write_pending(until=t_m1)
            self._s().begin_measure(i, t_s=math.inf)
            self.book.open_results = results
            self._t_end = math.inf
        else:
            # ended at the next step's first poll (or before its prompts)
            self.book.measured(step, t_m1, results)

    def _check_invalid(self, i: int, t0: float, t1: float) -> None:
        """No valid sample of a channel in the whole measurement: a trip or an invalid_data mark
        (rig.run.safety.invalid_data)."""
        trip, marked = invalid_data(self.acq.no_valid_in_window(), self.rig.config, i, t0, t1)
        if trip is not None:
            raise self._trip_now(trip)
        if marked:
            self.book.mark_invalid(i, marked, t0, t1)

    # ---------------------------------------------------------------- the run
    def run(self) -> RunOutcome:
        """The run: the set-up, the steps, the cleanup (run_ends.RunEnds.run)."""
        return self._ends.run(self._run_step, self._hold, self.handle_signals)

    def _hold(self, step: Step) -> None:
        """Suspended (the drive held): acquisition goes on into the step, nothing of it in a
        result, until the step may be re-run from its settle (rig.run.suspend)."""
        self._suspendable, self._t_end, self._in_ramp = False, math.inf, False
        self.acq.clear_window()

        def nap() -> None:
            self._bar(step, self._now())
            time.sleep(self.poll_s)

        with self.drive.passing():  # (virtual) time runs while suspended, paced by the hold
            self.suspend.hold(self._s(), step, self._poll, self._now, nap)
        self.book.finish_closing(force=True)  # the step before, if it waits still
        if self.link is not None:  # the interrupted measurement's windows are not the step's
            self.link.discard_windows(step.index)
