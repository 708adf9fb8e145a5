"""The session's steps during a run: which one is open (its samples are written to it), which
one is measured and closing, which had no valid data of a channel; ending each in the session
with its summary row and its result line.

A step's end is deferred from the end of its measurement to the next step's first write after
its ramp (or before its prompts), so that the drive change of the next step is not held up by
the writing: the settle has the time. A result line on the terminal therefore means: that step
is in the file.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from rig.run.acquisition import Acquisition
from rig.run.listener import ListenerLink
from rig.run.results import format_step_line
from rig.run.verdict import agreement, is_outside, judged_on_en

if TYPE_CHECKING:
    from rig.protocol.plan import Plan, Step
    from rig.session import SessionWriter

__all__ = ["StepBook", "Closing"]


@dataclass
class Closing:
    """A step measured, its summary row not yet written (deferred to the next step's writes)."""

    index: int
    t_end: float
    results: dict[str, float]
    step: Step


class StepBook:
    """poll(): the runner's (a forced wait for a listener's result keeps the rig polled)."""

    def __init__(
        self,
        plan: Plan,
        acq: Acquisition,
        link: ListenerLink | None,
        echo: Callable[[str], None],
        poll: Callable[[], object],
        poll_s: float,
    ) -> None:
        self.plan, self.acq, self.link, self.echo = plan, acq, link, echo
        self.poll, self.poll_s = poll, poll_s
        self.session: SessionWriter | None = None
        self.open: int | None = None  # the step the samples go to
        self.open_results: dict[str, float] | None = None
        self.closing: Closing | None = None
        self.invalid: dict[int, list[str]] = {}  # step -> channels with no valid sample
        self.done = 0  # steps ended completed or invalid_data
        self.outside: list[int] = []  # steps the twin's verdict puts outside its band
        self.band_pct = math.nan  # the band they were judged against
        #: the verdict's criterion (residuals.verdict.criterion: band, or en: |E_n| <= 1)
        self.criterion = plan.protocol.residuals.verdict.criterion
        self.outside_en: list[int] = []  # those of them judged on their E_n

    def s(self) -> SessionWriter:
        assert self.session is not None, "the session is not open"
        return self.session

    def write_to(self, i: int, until: float) -> None:
        """The buffered samples with t < until to step i."""
        if self.session is not None:
            self.acq.buffer.write_measured(self.session, i, until, self.acq.declared)

    def open_step(self, i: int) -> None:
        self.open, self.open_results = i, None

    def measured(self, step: Step, t_end: float, results: dict[str, float]) -> None:
        """A step (not the last) measured: closed at the next write (_finish_closing)."""
        if self.closing is not None:  # the one before still waits for the twin
            self.finish_closing(force=True)
        self.closing = Closing(step.index, t_end, results, step)
        self.open = None

    def mark_invalid(self, i: int, names: list[str], t0: float, t1: float) -> None:
        self.invalid[i] = names
        self.s().event(
            "invalid_data",
            f"step {i + 1}: no valid sample of {', '.join(names)} in "
            f"its measurement ({t0:.3f} .. {t1:.3f} s)",
            t_s=t1,
            step=i,
        )

    def judged(self, i: int, results: dict[str, float] | None) -> None:
        """A step ended with its results: outside the twin's band, it is noted."""
        if results is not None and is_outside(results) and i not in self.outside:
            self.outside.append(i)
            if judged_on_en(results):
                self.outside_en.append(i)
            else:
                self.band_pct = results.get("model_band_pct", math.nan)

    def why_outside(self) -> str:
        """'the model disagrees: steps 3, 5 outside the twin's band (flow error beyond ±25 %)'"""
        n = len(self.outside)
        steps = ", ".join(str(k + 1) for k in self.outside[:8]) + (
            f" and {n - 8} more" if n > 8 else ""
        )
        band = self.band_pct
        if self.criterion == "en":
            n_en = len(self.outside_en)
            how = f"{n_en} beyond their uncertainty (|E_n| > 1)" if n_en else ""
            if n_en < n:
                how += ", " * bool(how) + f"{n - n_en} without an E_n beyond the band ±{band:g} %"
            return f"the model disagrees: step(s) {steps} outside the twin's verdict ({how})"
        return (
            f"the model disagrees: step(s) {steps} outside the twin's band (flow error beyond "
            f"±{band:g} %): an operator action not done (load, accumulator) or a model off"
        )

    def why_invalid(self, i: int) -> str:
        return f"no valid {', '.join(self.invalid[i])}"

    def finish_closing(self, force: bool = False, poll: bool = True) -> None:
        """End the closing step: its samples (t < its end of measurement), its summary row
        (flushed), its result line. With a listener, the step also waits for the listener's
        result: at each poll (never holding acquisition back) up to a deadline; force=True
        waits for it now, polling the rig meanwhile (poll=False: without, after the safe state),
        and marks it model-incomplete if it does not come."""
        c, link = self.closing, self.link
        if c is None or (link is not None and link.busy):
            return
        # its samples first, whether or not the listener's result has come: the caller writes
        # what is left to the open step (a step waiting for the twin once lost its later samples
        # to the next step's group)
        self.write_to(c.index, c.t_end)
        if link is not None and "flow_model_lpm" not in c.results:
            if not link.await_result(c.step, force, self.poll if poll else None, self.poll_s):
                return
            c.results.update(link.results(self.s(), c.step, wait_s=0.0))
            c.results.update(agreement(c.results, self.criterion))  # E_n (rig.run.verdict)
        self.closing = None
        if link is not None:
            link.deadline = None
            link.sweep_point(c.step, c.results)
        self.write_to(c.index, c.t_end)
        if link is not None:
            link.flush(self.session, c.index)
            link.windows(self.s(), c.index)
            link.ended.add(c.index)
        st = "invalid_data" if c.index in self.invalid else "completed"
        self.s().end_step(
            c.index,
            st,
            results=c.results,
            t_s=c.t_end,
            reason="" if st == "completed" else self.why_invalid(c.index),
        )
        self.done += 1
        self.judged(c.index, c.results)
        self.echo(format_step_line(c.step, len(self.plan.steps), c.results, st, self.criterion))
