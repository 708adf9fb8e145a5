"""Suspend and resume: the protocol's suspenders (rig.protocol.suspend_schema) judged at every poll of
the runner, the drive held while one holds, and the step re-run from its settle once it is clear.

At each poll (`SuspendControl.after_poll`) the conditions are brought up to date from what came
in, each by its rule (rig.run.suspenders: one class per rule, fed everything observed): the
operator's pause (the terminal's p key, `rig pause`: rig.run.control), a channel silent
for its share of its trip time, an EMCY warning of a CAN node (the rig's events), the twin's
residual warning held for `residual_windows` windows in a row (the listener's windows and
warnings), the accumulator pressure (each p_acc block's mean) outside its band. When one holds
while the open step may be suspended (its prompts done, its measurement not complete), the drive
goes to the hold at once (output off: the rig's confirmed safe state; or the hold set-point,
its read-back checked), on a virtual clock with rig time held meanwhile, as for any drive change.
Then the session says so (/state `suspended` with the cause, a `suspended` event), the terminal
and the listener (the twin is told the hold's drive; the rerun view logs it) too, and
`Suspended` unwinds the step. The abort conditions are checked before (rig.run.safety, in the
same poll) and raise their Trip first: they always win.

`SuspendControl.hold` then polls on (acquisition, the session, the twin, Ctrl-C and every trip
as in any wait) until every condition has been clear for `resume_after_s` of rig time (or the
operator resumes, and none holds), and returns: the runner re-runs the step from its settle.
Suspended longer than `max_suspend_s`, or a step suspended more than `max_suspensions` times:
a trip ('suspended too long'), so the run ends aborted in the safe state. Every suspension is
recorded as it ends (a `suspension` event, a JSON record: rig.session's `suspensions`); the
samples taken meanwhile stay in the step's data and count in none of its results (the step's
statistics and its window start again with its re-run).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

from drivers.bench.riglike import RigEvent
from drivers.core.blocks import Block
from rig.run.listener_docs import RunStateChanged
from rig.run.results import Trip
from rig.protocol.suspend_schema import Suspend
from rig.run.suspenders import (
    RULES,
    Checked,
    Measured,
    ReRun,
    RigEventSeen,
    Rule,
    Seen,
    WarningSeen,
)

if TYPE_CHECKING:
    from drivers.bench.rigfile import RigConfig
    from rig.run.acquisition import Acquisition
    from rig.run.control import OperatorInput
    from rig.run.drive import Drive
    from rig.protocol.limits import LimitsInForce
    from rig.run.listener import RunListener
    from rig.protocol.plan import Plan, Step
    from rig.run.terminal import Terminal
    from rig.session import SessionWriter

__all__ = ["Suspended", "Suspension", "Conditions", "SuspendControl", "suspenders_of"]

#: on a virtual clock, with a protocol's suspenders: rig time may run at most this far past the
#: newest sample the runner has checked (a clock hold, moved on at every poll), so that the hold
#: follows a condition within 50 ms of rig time however late the runner's polls come (--fast on
#: a loaded machine: the clock ran 0.1 s and more between two polls); the clock's own hold
#: timeout (2 s of wall time) keeps a stuck runner from stopping it
PACE_S = 0.03


def suspenders_of(plan: Plan) -> Suspend:
    """The plan's suspenders: its `suspend:` block, else the operator's pause only."""
    cfg = plan.protocol.defaults.suspend
    return cfg if cfg is not None else Suspend(sensor_silent=False, emcy=False)


@dataclass
class Suspension:
    """One suspension of a step: what held (kind, cause) from rig time t0_s, the hold reached at
    t_hold_s, resumed at t1_s (NaN: not, the run ended while suspended: ended 'aborted')."""

    step: int
    kind: str
    cause: str
    t0_s: float
    t_hold_s: float
    t1_s: float = math.nan
    ended: str = ""
    hold: str = ""

    def record(self) -> str:
        return json.dumps(asdict(self), sort_keys=True, default=str)


class Suspended(Exception):
    """The open step is suspended (the drive already held): raised from the runner's poll."""

    def __init__(self, s: Suspension) -> None:
        super().__init__(f"suspended: {s.cause}")
        self.suspension = s


@dataclass
class _Held:
    cause: str
    since: float  # rig time the condition began


class Conditions:
    """The suspenders' conditions: the rules of rig.run.suspenders (one class each) built from
    the suspend block, fed everything observed, plus the operator's pause. Level conditions
    (operator, sensor silent, p_acc) are in `active` while they hold; events (EMCY, residual)
    are `pending` until acted on. `clear_t`: the rig time since which nothing holds."""

    def __init__(self, cfg: Suspend, limits: LimitsInForce, config: RigConfig) -> None:
        self.cfg, self.limits, self.config = cfg, limits, config
        self.rules: list[Rule] = [r(cfg, limits, config) for r in RULES if r.enabled(cfg)]
        self.active: dict[str, _Held] = {}
        self.pending: list[tuple[str, _Held]] = []
        self.clear_t = -math.inf
        self.operator_resume = False  # the operator asked to resume (skips resume_after_s)

    # -- the board the rules report to
    def set(self, kind: str, on: bool, cause: str, t: float) -> None:
        if on and kind not in self.active:
            self.active[kind] = _Held(cause, t)
        elif not on and kind in self.active:
            del self.active[kind]
            if not self.active:
                self.clear_t = t

    def event(self, kind: str, cause: str, t: float) -> None:
        self.pending.append((kind, _Held(cause, t)))
        self.clear_t = max(self.clear_t, t)  # clear from the event on (it is an instant)

    def holds(self, kind: str) -> bool:
        return kind in self.active

    def _observe(self, seen: Seen) -> None:
        for rule in self.rules:
            rule.observe(seen, self)

    # -- inputs
    def pause(self, t: float, how: str) -> None:
        self.operator_resume = False
        self.set("operator", True, f"operator pause ({how})", t)

    def resume(self, t: float) -> None:
        self.operator_resume = True
        self.set("operator", False, "", t)

    def resumed(self) -> None:
        """The step is re-run: the operator's resume is used, its windows count afresh."""
        self.operator_resume = False
        self._observe(ReRun())

    def rig_event(self, ev: RigEvent) -> None:
        """An instrument's event (an EMCY whose code the rig file makes a warning suspends)."""
        self._observe(RigEventSeen(ev))

    def warning(self, t_window_end: float, step: int, period_s: float) -> None:
        """A residual warning of the twin at the end of its window (period_s long)."""
        self._observe(WarningSeen(t_window_end, step, period_s))

    def blocks(self, blocks: Iterable[Block], step: Step | None) -> None:
        """A poll's blocks (the accumulator pressure's band)."""
        self._observe(Measured(blocks, step))

    def silence(self, acq: Acquisition, ref: float) -> None:
        """A channel quiet for its share of its trip time (the trip itself is safety's)."""
        self._observe(Checked(acq, ref))

    # -- what to do
    def first(self) -> tuple[str, _Held] | None:
        """The condition to suspend on (the earliest), or None."""
        cands = list(self.pending) + list(self.active.items())
        return min(cands, key=lambda kc: kc[1].since) if cands else None


class SuspendControl:
    """The runner's side of suspend and resume. trip_now(trip) -> trip: the runner's (safe state
    first). operator: the terminal's keys and the control file (rig.run.control), or None."""

    def __init__(
        self,
        plan: Plan,
        limits: LimitsInForce,
        config: RigConfig,
        drive: Drive,
        terminal: Terminal,
        trip_now: Callable[[Trip], Trip],
        operator: OperatorInput | None = None,
        live: RunListener | None = None,
    ) -> None:
        self.cfg = suspenders_of(plan)
        self.cond = Conditions(self.cfg, limits, config)
        self.drive, self.terminal, self.trip_now = drive, terminal, trip_now
        self.operator = operator if self.cfg.operator else None
        self.live = live
        self.current: Suspension | None = None
        self.done: list[Suspension] = []
        self.counts: dict[int, int] = {}  # step -> suspensions
        self._looked = -math.inf  # wall time the operator's input was last read
        clock = drive.rig.clock
        self._pace = clock if clock.virtual and plan.protocol.defaults.suspend else None

    # -- every poll
    def after_poll(
        self,
        session: SessionWriter,
        step: Step | None,
        suspendable: bool,
        blocks: list[Block],
        acq: Acquisition,
        ref: float,
    ) -> None:
        """Bring the conditions up to date (ref: the rig time silence is judged at); while not
        suspended and the step may be: hold the drive and raise Suspended if one holds."""
        cond = self.cond
        now = self.drive.now()
        if self._pace is not None and math.isfinite(ref):
            self._pace.hold("runner-suspend", ref + PACE_S)
        self._operator_input(session, now)
        cond.blocks(blocks, step)
        cond.silence(acq, ref)
        # an event while the step may not be suspended (its prompts, its measurement done: a
        # twin's warning often comes after it) suspends the next step that may be
        if self.current is not None or not suspendable or step is None:
            return
        got = cond.first()
        if got is None:
            return
        kind, held = got
        cond.pending.clear()
        raise Suspended(self._suspend(session, step, kind, held, now))

    def _operator_input(self, session: SessionWriter, now: float) -> None:
        """The terminal's keys and `rig pause`/`rig resume`, read at most every 0.1 s (wall)."""
        if self.operator is None:
            return
        wall = time.monotonic()
        if wall - self._looked < 0.1:
            return
        self._looked = wall
        for what, how in self.operator.take():
            if what == "pause" and "operator" not in self.cond.active:
                self.cond.pause(now, how)
            elif what == "resume" and "operator" in self.cond.active:
                self.cond.resume(now)
                session.event("operator", f"resume asked ({how})", t_s=now)
            elif what == "resume" and self.current is not None:
                self.cond.operator_resume = True
        self.operator.state(self.current.cause if self.current is not None else None, now)

    def _suspend(
        self, session: SessionWriter, step: Step, kind: str, held: _Held, now: float
    ) -> Suspension:
        """The drive to the hold at once, then the records."""
        hold = self.cfg.hold_drive(step.frequency_hz)
        with self.drive.frozen():
            if hold is None:
                errs = self.drive.safe_state()
                if errs:
                    raise self.trip_now(
                        Trip(
                            "safe state",
                            "hold: the safe state failed: " + "; ".join(errs),
                            t_s=self.drive.now(),
                            step=step.index,
                        )
                    )
                what = "output off (generator output off, amplifier standby)"
            else:
                self.drive.apply(*hold)
                what = f"at {hold[0]:g} Hz, {hold[1]:g} Vpp, bias {hold[2]:g} V"
            t_hold = self.drive.now()
        s = Suspension(step.index, kind, held.cause, held.since, t_hold, hold=what)
        self.current = s
        if self.operator is not None:
            self.operator.state(held.cause, t_hold)
        self.counts[step.index] = self.counts.get(step.index, 0) + 1
        session.discard_measure(step.index)
        session.set_suspended(held.cause)
        ms = 1000 * (t_hold - held.since)
        session.event(
            "suspended",
            f"step {step.index + 1}: {held.cause}; drive held {what} {ms:.0f} ms after it",
            t_s=held.since,
            step=step.index,
        )
        self.terminal.suspended(held.cause, self.operator is not None)
        self.terminal.echo(
            f"  SUSPENDED step {step.index + 1} at t = {held.since:.3f} s: {held.cause}; "
            f"drive held {what}" + ("; r: resume" if self.operator is not None else "")
        )
        if self.live is not None:
            f, vpp, off = hold if hold is not None else (step.frequency_hz, 0.0, 0.0)
            self.live.emit(
                RunStateChanged(
                    "suspended", held.cause, step, t_hold, (f, vpp, off), hold is not None
                )
            )
        return s

    def suspend_now(self, session: SessionWriter, step: Step, kind: str, cause: str) -> Suspended:
        """A condition judged at the end of a measurement (a plausibility monitor's, rig.run.
        plausibility): the drive held now; raise what this returns (the step is re-run)."""
        now = self.drive.now()
        return Suspended(self._suspend(session, step, kind, _Held(cause, now), now))

    # -- the hold
    def hold(
        self,
        session: SessionWriter,
        step: Step,
        poll: Callable[[], object],
        now: Callable[[], float],
        nap: Callable[[], None],
    ) -> None:
        """Poll until the step may be re-run (returns) or the run must end (raises: a trip past
        max_suspend_s or max_suspensions, Interrupted on Ctrl-C, any trip of the polls)."""
        s = self.current
        assert s is not None
        try:
            self._wait_clear(s, step, poll, now, nap)
        except BaseException:
            s.ended = "aborted"
            self._end(session, s)
            raise
        s.t1_s, s.ended = now(), "resumed"
        self._end(session, s)
        why = (
            "the operator resumed"
            if self.cond.operator_resume
            else (f"clear for {self.cfg.resume_after_s:g} s")
        )
        session.set_suspended(None)
        session.event(
            "resumed",
            f"step {step.index + 1}: {why} after {s.t1_s - s.t0_s:.3f} s suspended: "
            "re-run from its settle",
            t_s=s.t1_s,
            step=step.index,
        )
        self.terminal.suspended(None, self.operator is not None)
        self.terminal.echo(f"  resumed at t = {s.t1_s:.3f} s ({why}): step {step.index + 1} re-run")
        if self.live is not None:
            self.live.emit(RunStateChanged("resumed", why, step, s.t1_s, None, False))
        self.cond.resumed()

    def _wait_clear(
        self,
        s: Suspension,
        step: Step,
        poll: Callable[[], object],
        now: Callable[[], float],
        nap: Callable[[], None],
    ) -> None:
        cfg, cond = self.cfg, self.cond
        if self.counts.get(step.index, 0) > cfg.max_suspensions:
            raise self._give_up(
                s,
                f"step {step.index + 1} suspended more than "
                f"max_suspensions = {cfg.max_suspensions} times",
            )
        while True:
            poll()
            t = now()
            if t - s.t0_s > cfg.max_suspend_s:
                why = "; ".join(h.cause for h in cond.active.values()) or s.cause
                raise self._give_up(
                    s, f"suspended for more than max_suspend_s = {cfg.max_suspend_s:g} s ({why})"
                )
            if not cond.active and not cond.pending:
                if cond.operator_resume or t - max(cond.clear_t, s.t0_s) >= cfg.resume_after_s:
                    return
            cond.pending.clear()  # an event while held: held on from it (clear_t)
            nap()

    def release(self) -> None:
        """The run is over: the clock no longer paced by its polls."""
        if self._pace is not None:
            self._pace.release("runner-suspend")

    def _give_up(self, s: Suspension, why: str) -> Trip:
        return self.trip_now(
            Trip(
                "suspended too long",
                f"suspended too long: {why}",
                t_s=self.drive.now(),
                step=s.step,
            )
        )

    def _end(self, session: SessionWriter, s: Suspension) -> None:
        self.current = None
        self.done.append(s)
        session.event("suspension", s.record(), t_s=s.t0_s, step=s.step)
        if self.operator is not None:
            self.operator.state(None, self.drive.now())
