"""The two ends of a run, for the Runner: the set-up before its first step (the session with every
step and channel pre-created, the listener ready, the rig in its safe state, acquisition
started) and the cleanup after its last, or after a trip, a stop or a failure (the safe state
once more, the last samples to the open step, its results and its end, what acquisition
delivered, the listener, the session and the rig closed: each call guarded, so that one
failure neither hides the others nor the outcome).
"""

from __future__ import annotations

import contextlib
import math
import time
import traceback
from collections.abc import Callable
from typing import TYPE_CHECKING

from drivers.core.timings import mark
from rig.run.control import Operator, open_operator
from rig.run import interlock
from rig.run.prompts import default_confirm
from rig.run.records import (
    Guard,
    acquisition_event,
    calibration_events,
    record_stop,
    safe_attempts_event,
    session_attrs,
)
from rig.run.results import RESULT_UNITS, RESULTS, Interrupted, RunOutcome, Trip, format_step_line
from rig.run.safety import is_instrument_error
from rig.run.run_facts import RunFacts, RunParts
from rig.run.step_results import RunCalls
from rig.run.suspend import Suspended
from rig.run.verdict import agreement, band_of

if TYPE_CHECKING:
    from rig.run.model_u import ModelU
    from rig.run.probe import CommissioningResult
    from rig.protocol.plan import Step
    from rig.session import SessionWriter

__all__ = ["RunEnds"]


class RunEnds:
    """The Runner's set-up and cleanup, a part it owns (`Runner._ends`), given everything it
    uses: the run's facts (`RunFacts`), the Runner's other parts (`RunParts`) and its calls
    (`RunCalls`). What it finds out is its own: `operator`, `commissioned`, `live_stats`,
    `results_units` (the session's result columns)."""

    def __init__(self, facts: RunFacts, parts: RunParts, calls: RunCalls) -> None:
        f, p = facts, parts
        self.plan, self.rig, self.live, self.out_dir = f.plan, f.rig, f.live, f.out_dir
        self.close_rig, self.virtual, self.limits = f.close_rig, f.virtual, f.limits
        self.area_m2, self.params_text, self.extra_attrs = f.area_m2, f.params_text, f.extra_attrs
        self.keys, self.poll_s = f.keys, f.poll_s
        self.terminal, self.drive, self.prompts, self.acq = p.terminal, p.drive, p.prompts, p.acq
        self.monitor, self.link, self.book, self.stop = p.monitor, p.link, p.book, p.stop
        self.suspend, self.results, self.results_of = p.suspend, p.results, p.results_of
        self.calls = calls
        self.results_units = {**RESULTS, **(RESULT_UNITS if f.live is not None else {})}
        self.operator: Operator | None = None
        self.commissioned: CommissioningResult | None = None
        self.live_stats: dict = {}  # the listener's statistics, once closed
        self._mu: ModelU | None = None

    # the last step's result, a failure: what the Runner's run ends with
    def last_listener_result(self, step: Step, t_m1: float) -> dict[str, float]:
        """The last step's result from the listener, waited for (at most 5 s of wall time)."""
        assert self.link is not None
        # on a virtual clock, hold it meanwhile: time running on for nothing took both
        # cores from the (low-priority) twin, which then missed its 5 s (seen in 1 of 4
        # --fast runs once the amplifier's stream no longer paced the clock)
        if self.virtual:  # (past the window by a few samples: the twin needs one after it)
            self.rig.clock.hold("runner-twin", max(self.calls.now(), t_m1 + 0.02))
        try:
            # the twin's model must reach the window's end: it runs on the measured
            # samples, and the window ends between two of them (the last one read may be
            # up to a sample interval before it), so read on until a sample past it
            self.calls.wait_until(t_m1 + 0.002, step)
            return self.link.results(self.calls.session(), step, wait_s=5.0)
        finally:
            if self.virtual:
                self.rig.clock.release("runner-twin")

    def failure(self, e: BaseException) -> tuple[Trip | None, str, str]:
        """Any other exception: an instrument fault from an unguarded call is a trip; anything
        else fails the run. -> (trip, status, reason)."""
        if is_instrument_error(e):
            trip = Trip("instrument fault", f"instrument fault: {e}", t_s=self.calls.now())
            trip.faults = tuple(getattr(e, "faults", ()))
            trip = self.calls.trip_now(trip)
            return trip, "aborted", trip.reason
        return None, "failed", f"{type(e).__name__}: {e}" if str(e) else type(e).__name__

    def _extra(self) -> dict[str, object]:
        """The caller's attributes and the twin's verdict's criterion (band or en)."""
        return {"model_criterion": self.book.criterion, **self.extra_attrs}

    def _start_model_u(self) -> None:
        """Each step's U_model, computed beside the run for E_n (rig.run.model_u)."""
        from model.params import ParameterSet
        from rig.run.model_u import ModelU, parameter_u

        if self.link is None:
            return
        try:
            ps = ParameterSet().override_text(self.params_text, "the session's parameters")
            u = parameter_u(self.params_text, ps)
        except Exception as e:  # noqa: BLE001 - a listener not of these parameters: E_n n/a
            self.calls.echo(f"warning: no model uncertainty, E_n not judged: {e}")
            self.link.offer_uncertainties(self.results_of.budgets(), lambda i: None)  # U_meas
            return
        steps = [s.setpoints for s in self.plan.steps]
        gain = float(self.rig.config.amplifier.gain)
        self._mu = mu = ModelU(ps.params(), u, steps, gain)
        mu.start(process=not self.virtual)  # in real time: out of the acquisition's process
        self.link.model_u = mu.get
        self.link.offer_uncertainties(self.results_of.budgets(), mu.peek)  # the windows' E_n

    def run(
        self, run_step: Callable[[Step, bool], None], hold: Callable[[Step], None], signals: bool
    ) -> RunOutcome:
        """The Runner's run: the set-up, each step (run_step(step, last); hold(step) after a
        suspension), a trip, a stop or a failure, the cleanup; -> the outcome. signals: the
        SIGINT/SIGTERM handlers installed for the run."""
        wall0 = time.monotonic()
        old_handlers = self.stop.install() if signals else {}
        status, reason = "failed", "not started"
        trip: Trip | None = None
        error: BaseException | None = None
        tb = ""
        safe_errors: list[str] = []
        cleanup_errors: list[str] = []
        wall_setup = wall_steps = rig_steps = math.nan
        try:
            self.setup()
            wall_setup = time.monotonic() - wall0
            wall_steps, rig_steps = self._walk(run_step, hold)
            status, reason = "completed", ""
        except Trip as e:
            trip, status, reason = e, "aborted", e.reason
        except Interrupted as e:
            status, reason = "aborted", str(e)
        except KeyboardInterrupt:  # signal handlers not installed (not the main thread)
            status, reason = "aborted", "interrupted by operator"
        except BaseException as e:  # noqa: BLE001 - any failure: safe state, session failed
            trip, status, reason = self.failure(e)
            error, tb = e, traceback.format_exc()
        finally:
            wall_c = time.monotonic()
            status, reason = self.cleanup(status, reason, trip, safe_errors, cleanup_errors)
            self.stop.restore(old_handlers)
        session = self.book.session
        return RunOutcome(
            status=status,
            reason=reason,
            path=session.path if session is not None else None,
            steps_done=self.book.done,
            n_steps=len(self.plan.steps),
            trip=trip,
            error=error,
            traceback=tb,
            safe_state_errors=safe_errors,
            by_hand=tuple(self.drive.by_hand),
            cleanup_errors=cleanup_errors,
            wall_setup_s=wall_setup,
            wall_steps_s=wall_steps,
            wall_cleanup_s=time.monotonic() - wall_c,
            wall_total_s=time.monotonic() - wall0,
            rig_steps_s=rig_steps,
            results=list(self.results),
        )

    def _walk(
        self, run_step: Callable[[Step, bool], None], hold: Callable[[Step], None]
    ) -> tuple[float, float]:
        """Each step in turn (a suspended one held, then run again from its settle); -> the wall
        and the rig seconds they took."""
        steps = self.plan.steps
        mark("steps")
        w1, r1 = time.monotonic(), self.calls.now()
        k = 0
        while k < len(steps):
            if self.stop.count:
                raise Interrupted(self.stop.reason)
            try:
                run_step(steps[k], k == len(steps) - 1)
                k += 1
            except Suspended:
                hold(steps[k])
        mark("steps_done")
        return time.monotonic() - w1, self.calls.now() - r1

    def _open_session(self) -> SessionWriter:
        """The session, every step and channel pre-created (the listener attached first: its
        channels are the model's)."""
        from rig.session import SessionWriter

        rig = self.rig
        self.acq.declared = dict(rig.channels)
        attrs = session_attrs(
            rig, self.limits, virtual=self.virtual, area_m2=self.area_m2, extra=self._extra()
        )
        if self.link is not None:
            self.link.attach(rig.channels)
            self._start_model_u()
        model = dict(self.link.channels) if self.link is not None else None
        from rig.run.plausibility import NAMES, RESULT_COLUMNS

        if any(rig.config.check_of(n).each_step != "off" for n in NAMES):  # the monitors' columns
            self.results_units = {**self.results_units, **RESULT_COLUMNS}
        return SessionWriter.from_plan(
            self.plan,
            self.acq.declared,
            self.out_dir,
            rig_text=rig.rig_text,
            params_text=self.params_text,
            results=self.results_units,
            attrs=attrs,
            quanta=rig.quanta(),  # the sensors' counts stored as counts (docs/sessions.md)
            **({"model": model, "residual": model} if model is not None else {}),
        )

    def setup(self) -> None:
        """The session (every step and channel pre-created), the listener ready, the rig in
        its safe state, acquisition started."""
        rig, now = self.rig, self.calls.now
        mark("setup")
        s = self.book.session = self._open_session()
        mark("session_open")
        if self.link is not None:
            v = self.plan.protocol.residuals.verdict  # the twin's verdict: the band in force
            self.link.band_pct = band_of(
                v.flow_error_pct,
                "flow_error_pct" in v.model_fields_set,
                rig.config.twin.flow_error_band_pct,
            )
            self.link.start(s, lambda: self.stop.count, now)  # a Ctrl-C cuts the waits short
        mark("live_ready")
        if self.stop.count:  # a signal during the set-up: no step is begun
            raise Interrupted(self.stop.reason)
        allowed = bool(self.extra_attrs.get("allow_expired_calibration"))
        calibration_events(s, rig.config, allowed, now())
        errs = self.drive.safe_state()
        s.event("safe_state", "initial safe state: " + ("; ".join(errs) or "ok"), t_s=now())
        if self.drive.last_safe is not None:
            safe_attempts_event(s, self.drive.last_safe, "before the run", now())
        if errs:
            raise RuntimeError(
                "could not bring the rig to its safe state before the run: " + "; ".join(errs)
            )
        self.operator = open_operator(
            s.path, self.keys, self.terminal, self.suspend.cfg.operator, self.stop.lost_terminal
        )
        self.suspend.operator = self.operator if self.suspend.cfg.operator else None
        self.drive.call("start", rig.start)
        self.acq.start(now())
        self.drive.hold_still()  # virtual time passes only while the runner waits for it
        self.monitor.last_data_wall = time.monotonic()
        self.terminal.on_lost = self.stop.lost_terminal  # (a hangup, as the keys find it)
        mark("commissioning")
        self._commission()
        mark("commissioned")
        self.terminal.open()

    def _commissioning_note(self, s: SessionWriter, line: str) -> None:
        s.event("commissioning", line, t_s=self.calls.now())
        self.calls.echo("warning: " + line)

    def _commission(self) -> None:
        """The commissioning checks (rig.run.probe): recorded; a failed one refuses the run (a
        trip before any step, after the safe state), a warned one is said."""
        from rig.run.probe import Commissioning, effects_of

        s = self.calls.session()
        c = Commissioning(
            self.rig,
            self.drive,
            self.acq,
            self.limits,
            self.area_m2,
            self.params_text,
            self.calls.poll,
            self.poll_s,
            self.monitor.verify,
            note=lambda line: self._commissioning_note(s, line),
        )
        res = self.commissioned = c.run(effects_of(self.rig))  # (rig time passes in its waits)
        s.commissioning(res.rows(), res.probe, res.samples)
        verdict = res.refusal.line() if res.refusal else "passed"
        n_ok = sum(c.ok for c in res.checks)
        s.event(
            "commissioning",
            f"{n_ok}/{len(res.checks)} checks passed: {verdict}",
            t_s=self.calls.now(),
        )
        for w in res.warnings:
            self.calls.echo("warning: " + w.line())
        if res.refusal is not None:
            ch = res.refusal.channel
            raise self.calls.trip_now(
                Trip("commissioning", res.refusal.line(), channel=ch, t_s=self.calls.now())
            )
        self.calls.echo(f"commissioning: {n_ok}/{len(res.checks)} checks passed")

    def _keep_live_stats(self, stats: dict) -> None:
        """The listener's statistics kept; a line if the twin gave steps up."""
        self.live_stats = stats
        gave_up = stats.get("twin_steps_given_up")
        if isinstance(gave_up, int) and gave_up:
            self.calls.echo(
                f"warning: the twin fell behind and gave up {gave_up} step(s): no model for "
                "them (this machine is short of CPU for the model in real time)"
            )

    def cleanup(
        self,
        status: str,
        reason: str,
        trip: Trip | None,
        safe_errors: list[str],
        cleanup_errors: list[str],
    ) -> tuple[str, str]:
        """Safe state, last samples, the open step, the session, the rig: each guarded."""
        mark("cleanup")
        errs = self.drive.safe_state()  # idempotent; after a trip it ran already, once more
        if self._mu is not None:  # ended now, waited for once the session is closed
            self._mu.stop(wait=False)
        with contextlib.suppress(Exception):
            self.suspend.release()
        if self.operator is not None:  # the terminal's mode back, the control file gone
            with contextlib.suppress(Exception):
                self.operator.close()
        safe_errors.extend(trip.safe_state_errors if trip else [])
        safe_errors.extend(e for e in errs if e not in safe_errors)
        s = self.book.session
        t_now = self._now_or_nan()
        self._terminal_done(trip)  # (after an interlock trip: the operator's reset offered)
        if s is not None and not s.closed:
            guard = Guard(cleanup_errors)
            stop = (status, reason, trip, safe_errors, t_now, self.book.open)
            record_stop(s, guard, *stop, final=self.drive.last_safe)
            # a step measured completely but not yet ended is completed
            guard("previous step", lambda: self.book.finish_closing(force=True, poll=False))
            # nothing measured is lost: what arrived up to the safe state goes to the open step
            if self.book.open is not None:
                self._close_open_step(s, guard, status, reason, t_now)
            status, reason = self._final_status(status, reason, safe_errors)
            guard("acquisition", lambda: acquisition_event(self.rig, s, t_now, self.calls.echo))
            link = self.link
            if link is not None:  # the last step's sweep point only if it was completed
                last = (
                    self.plan.steps[-1]
                    if self.results
                    and self.book.open_results is not None
                    and self.book.done == len(self.plan.steps)
                    else None
                )
                guard("live", lambda: link.close(s, last, self.book.open_results, self.calls.now()))
                self._keep_live_stats(link.stats)
            mark("session_close")
            try:
                s.close(status, reason)
            except Exception as e:  # noqa: BLE001
                cleanup_errors.append(f"session close: {type(e).__name__}: {e}")
        if self._mu is not None:
            self._mu.stop()
        mark("rig_close")
        if self.close_rig:
            try:
                self.rig.close()
            except Exception as e:  # noqa: BLE001
                cleanup_errors.append(f"rig close: {type(e).__name__}: {e}")
        mark("cleanup_done")
        return status, reason

    def _final_status(self, status: str, reason: str, safe_errors: list[str]) -> tuple[str, str]:
        """A completed run: failed if the safe state failed; completed_with_invalid_data if a step
        had no valid data of a channel; completed_model_disagrees (it wins) if a step was outside
        the twin's band (rig.run.verdict)."""
        if safe_errors and status == "completed":
            return "failed", "safe state failed: " + "; ".join(safe_errors)
        if status == "completed" and self.book.invalid:
            status = "completed_with_invalid_data"
            reason = "; ".join(
                f"step {k + 1}: no valid {', '.join(v)}"
                for k, v in sorted(self.book.invalid.items())
            )
        if status.startswith("completed") and self.book.outside:
            reason = "; ".join(filter(None, (self.book.why_outside(), reason)))
            status = "completed_model_disagrees"
        return status, reason

    def _terminal_done(self, trip: Trip | None) -> None:
        """The progress bar closed; after an interlock trip (the safe state done) the operator
        is asked (never by --yes) whether to reset the latched interlock (rig.run.interlock)."""
        self.terminal.close()
        if not interlock.tripped(trip):
            return
        p = self.prompts
        s = self.book.session

        def say(line: str) -> None:
            self.calls.echo(line)
            if s is not None and not s.closed:
                with contextlib.suppress(Exception):
                    s.event("interlock", line, t_s=self.calls.now())

        ask = interlock.confirm_no if p.confirm is default_confirm else p.confirm
        interlock.offer_reset(self.rig, yes=p.yes, confirm=ask, say=say)

    def _now_or_nan(self) -> float:
        try:
            return self.calls.now()
        except Exception:  # noqa: BLE001 - a rig whose clock cannot be read: no time
            return math.nan

    def _close_open_step(
        self, s: SessionWriter, guard: Guard, status: str, reason: str, t_now: float
    ) -> None:
        """The open step gets what arrived up to the safe state, its results and its end."""
        i = self.book.open
        assert i is not None
        step = self.plan.steps[i]
        if self.acq.window is not None and status != "completed":
            # partial results of an interrupted measurement
            guard("results", lambda: setattr(self.book, "open_results", self.results_of.of(step)))
        guard("write", lambda: self.calls.write_pending())
        # what comes after the safe state is kept but not counted in the statistics
        guard("stats", lambda: s.begin_measure(i, math.inf))
        try:
            self.acq.ingest(self.rig.read_blocks())
        except Exception as e:  # noqa: BLE001
            guard.errors.append(f"read_blocks: {type(e).__name__}: {e}")
        guard("write", lambda: self.calls.write_pending())
        st = "completed" if status == "completed" else status
        if st == "completed" and i in self.book.invalid:
            st = "invalid_data"
        if self.book.open_results and "flow_model_lpm" in self.book.open_results:
            self.book.open_results.update(agreement(self.book.open_results, self.book.criterion))
        res = {k: v for k, v in (self.book.open_results or {}).items() if k in self.results_units}
        link = self.link
        if link is not None:

            def model_data() -> None:
                link.flush(s, i)
                link.windows(s, i)

            guard("model data", model_data)
        why = (
            ""
            if st == "completed"
            else self.book.why_invalid(i)
            if st == "invalid_data"
            else reason
        )
        guard("end_step", lambda: s.end_step(i, st, results=res, t_s=t_now, reason=why))
        if st in ("completed", "invalid_data"):
            self.book.done += 1
            self.book.judged(i, self.book.open_results)
        if self.book.open_results:
            self.calls.echo(
                format_step_line(
                    step, len(self.plan.steps), self.book.open_results, st, self.book.criterion
                )
            )
        self.book.open = None
