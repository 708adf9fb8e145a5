"""The cylinder's stroke while a run goes on: every x_L sample against the travel's trip
limits, and re-centring before a step that would not fit in what is left (what each step needs:
rig.protocol.stroke).

The runner (StrokeKeeper) re-centres before any step whose need (scaled by how far the last
steps ran over the model's travel: overrun) is more than the room left from the measured x_L:
on the simulated rig the plant re-centres before every step (as before: the twin and the fit
start each step at x_L = 0); on a real rig the drive goes off and the operator is
asked; with --yes nobody is there to ask, and the run trips before the step, naming why. After a
re-centre the measured x_L must leave room for the step. Every x_L sample outside the travel's
trip limits (an end, or the sensor's range, less the margin) trips at once (check_blocks).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from drivers.bench.stroke import Travel, travel_of
from rig.protocol.stroke import StepTravel, step_travel
from rig.run.prompts import ask_in_thread
from rig.run.results import Interrupted, Trip

if TYPE_CHECKING:
    from drivers.bench.riglike import RigLike
    from drivers.core.blocks import Block
    from rig.protocol.plan import Plan, Step
    from rig.run.prompts import Prompts
    from rig.run.safety import Monitor

MOVED_M = 1e-3  # a step that moved x_L more than this shows the direction (noise: ~1 um)
LEARN_M = 5e-3  # a step the model expects to move x_L this far tells how far steps run over
OVERRUN_STEPS = 4  # the ratio over the last steps that told it: a starved runner or a bench
# whose flow is larger than the model's (0.355 m of room, ~0.06 m a step: a few steps' memory)
FRESH_WAIT_S = 2.0  # wall seconds to wait for an x_L sample after a re-centre


def position_trip(blocks: Iterable[Block], tr: Travel) -> tuple[Trip | None, float, float]:
    """The earliest valid x_L sample outside the trip limits, as a Trip; and the newest valid
    x_L (value, rig time; nan, -inf if none)."""
    x_last, t_last = math.nan, -math.inf
    worst: tuple[float, float] | None = None
    for b in blocks:
        if b.channel != "x_L" or not len(b.t_s):
            continue
        good = b.valid & np.isfinite(b.value)
        if good.any():
            k = int(np.flatnonzero(good)[-1])
            if b.t_s[k] >= t_last:
                x_last, t_last = float(b.value[k]), float(b.t_s[k])
        out = good & ((b.value < tr.low_m) | (b.value > tr.high_m))
        if out.any():
            k = int(np.argmax(out))
            if worst is None or b.t_s[k] < worst[0]:
                worst = (float(b.t_s[k]), float(b.value[k]))
    if worst is None:
        return None, x_last, t_last
    t, x = worst
    hi = x > tr.high_m
    lim, end = (tr.high_m, tr.high_end_m) if hi else (tr.low_m, tr.low_end_m)
    msg = (
        f"position limit: x_L = {x:.4f} m {'above' if hi else 'below'} {lim:.4f} m (the "
        f"cylinder's end stop at {end:.4f} m, or the position sensor's range, less margin_m "
        f"{tr.margin_m:g} m) at t = {t:.4f} s"
    )
    return Trip("position limit", msg, channel="x_L", value=x, limit=lim, units="m", t_s=t), x, t


class StrokeKeeper:
    """The runner's hand on the stroke: checks every x_L sample (the Monitor calls
    check_blocks), and before each step re-centres if the step would not fit (before_step)."""

    def __init__(
        self,
        plan: Plan,
        rig: RigLike,
        prompts: Prompts,
        trip_now: Callable[[Trip], Trip],
        monitor: Monitor | None = None,
    ) -> None:
        self.plan, self.rig, self.prompts, self.trip_now = plan, rig, prompts, trip_now
        if monitor is not None:  # every x_L sample checked as it arrives
            monitor.stroke = self.check_blocks
        self.travel = travel_of(rig.config)
        self.factor = float(rig.config.cylinder.need_factor)
        self.x_m, self.t_x = math.nan, -math.inf  # the newest valid x_L
        self.direction = 1  # x_L's motion under positive flow (learnt from the data)
        self.overruns: list[float] = []  # travel / the model's, of the last steps (_learn)
        self._last: tuple[float, int, float] | None = None  # the last step's start x_L,
        # flow sign, and the travel the model expects of it [m] (StepTravel.travel_m)
        self._open: int | None = None  # the step the runner has open
        self._waiting = False  # ... and not changed its drive yet (_between)
        self._off_early = False  # the drive went off while waiting (a real rig)

    def check_blocks(self, blocks: Iterable[Block], step: int | None = None) -> Trip | None:
        """x_L against the trip limits (the Trip, not raised); and between steps (`step`, the
        open one, has not changed its drive yet) what the wait needs (_between)."""
        trip, x, t = position_trip(blocks, self.travel)
        if t >= self.t_x:
            self.x_m, self.t_x = x, t
        if step is not None:
            self.step_opens(step)  # (the runner tells it first: step_opens)
        if trip is None and step is not None and (self._waiting or self.rig.simulated):
            trip = self._between(self.plan.steps[step])
        return trip

    def step_opens(self, index: int) -> None:
        """Step `index` opens: the last step's motion ends here (_learn), before its prompts.
        An operator's action moves the piston (an accumulator recharge restarts the
        hydraulics: x_L back to 0 on the served bench) and may come before the first poll
        sees the step open: learnt from there, a recharge once counted as 25 times the
        model's travel and tripped a run on `stroke`."""
        if index != self._open:
            self._learn()
            self._open, self._waiting = index, True

    def _between(self, step: Step) -> Trip | None:
        """The runner may wait here (for the twin's result, before a step's prompts: up to
        seconds of rig time in --fast) with the last step's drive still on. On a real rig the
        drive goes off now if the step's prompts will switch it off anyway (the piston would run
        on); on the simulated rig its operator keeps the piston off the ends (re-centres it
        once it has used half the room; and at any time 90 % of it, which no step planned from
        the re-centre position uses: need <= room, travel ~ need / need_factor; in --fast the
        rig clock may run on past a step's end while the runner catches up with the data)."""
        from rig.run.safety import rig_error_trip

        tr, drive, x = self.travel, self.prompts.drive, self.x_m
        try:
            if self.rig.simulated:
                d = 1 if x >= tr.recentre_to_m else -1
                used = abs(x - tr.recentre_to_m) / tr.room_m(tr.recentre_to_m, d)  # (nan: not)
                if used > (0.5 if self._waiting else 0.9):
                    self.rig.recentre()
            elif step.prompts and drive.on:
                self.rig.drive_off()
                drive.on, self._off_early = False, True
        except Exception as e:  # an instrument's fault trips; any other propagates
            trip = rig_error_trip(e, float(self.rig.clock.now()), "between steps")
            if trip is None:
                raise
            return trip
        return None

    def _learn(self) -> None:
        """From the last step (its drive change to the first poll of the next step): the
        direction, if x_L moved more than MOVED_M with its flow's sign; and how far it ran
        over the model's travel, if the model expects LEARN_M or more (overrun)."""
        if self._last is None or not math.isfinite(self.x_m) or not math.isfinite(self._last[0]):
            return
        x0, sign, expected_m = self._last
        dx = self.x_m - x0
        if sign and abs(dx) > MOVED_M:
            self.direction = int(np.sign(dx)) * sign
        if sign and expected_m >= LEARN_M:
            self.overruns = [*self.overruns, abs(dx) / expected_m][-OVERRUN_STEPS:]
        self._last = None

    @property
    def overrun(self) -> float:
        """How many times the model's travel the last steps moved x_L (at least 1): the
        drive on for longer than planned (a runner short of CPU waits on with it), or a
        bench whose flow is larger than the model's."""
        return max([1.0, *self.overruns])

    def need(self, step: Step) -> StepTravel:
        """What `step` needs of the stroke: the model's travel x need_factor (rig.protocol.
        stroke), x the overrun the last steps showed."""
        st = step_travel(step, self.factor)
        return replace(st, need_m=st.need_m * self.overrun)

    def _fresh(self, after: float, poll: Callable[[], object]) -> float:
        """A valid x_L sample newer than rig time `after` (polling; nan if none came)."""
        deadline = time.monotonic() + FRESH_WAIT_S
        with self.prompts.drive.passing():  # (a virtual clock: rig time must pass for one)
            while self.t_x <= after and time.monotonic() < deadline:
                poll()
                time.sleep(min(0.01, self.prompts.nap_s))  # (the runner's nap, at most 10 ms)
        return self.x_m if self.t_x > after else math.nan

    def _trip(self, msg: str, x: float, limit: float) -> Trip:
        t = float(self.rig.clock.now())
        return self.trip_now(
            Trip("stroke", msg, channel="x_L", value=x, limit=limit, units="m", t_s=t)
        )

    def before_step(
        self, step: Step, event: Callable[[str, str], None], poll: Callable[[], object]
    ) -> bool:
        """Re-centre if the step would not fit; -> whether the drive was switched off for it.
        Raises Trip (cannot re-centre, or the re-centre did not leave room) or Interrupted."""
        self.step_opens(step.index)  # (if the runner did not say so: it ends here)
        self._waiting = False  # (its drive changes now)
        if self.rig.simulated:  # the plant re-centres before every step, as it always has
            self.prompts.drive.call("recentre", self.rig.recentre)
            return False
        if self._off_early:  # (_between)
            event("drive", "drive off while the runner waited to ask the operator")
        st = self.need(step)
        d = self.direction * (st.direction or 1)
        x = self._fresh(float(self.rig.clock.now()), poll)  # after the prompts: where it is now
        x = x if math.isfinite(x) else self.x_m
        room = self.travel.room_m(x, d)
        switched, self._off_early = self._off_early, False
        if st.need_m > room:
            switched = self._recentre(step, st, x, room, d, event, poll) or switched
        self._last = (self.x_m, st.direction, st.travel_m)
        return switched

    def _recentre(
        self,
        step: Step,
        st: StepTravel,
        x: float,
        room: float,
        d: int,
        event: Callable[[str, str], None],
        poll: Callable[[], object],
    ) -> bool:
        tr = self.travel
        over = self.overrun
        ran = f" (x {over:.2f}: the last steps ran {over:.2f} times the model's travel)"
        why = (
            f"step {step.index} needs {st.need_m:.3f} m of stroke{ran if over > 1 else ''}, "
            f"{room:.3f} m left at x_L = {x:.4f} m (trips outside {tr.low_m:.3f} .. "
            f"{tr.high_m:.3f} m)"
        )
        event("stroke", f"{why}: re-centre")
        switched = self.prompts.drive.switch_off(lambda msg: event("drive", msg))
        if self.prompts.yes:
            raise self._trip(
                f"stroke: {why}; re-centring needs the operator (cylinder.recentre: "
                f"{tr.recentre}) and --yes asks no one: re-centre the piston and run the rest",
                x,
                room,
            )
        text = (
            f"  operator: re-centre the cylinder (x_L now {x:.3f} m of {tr.low_end_m:.3f} .. "
            f"{tr.high_end_m:.3f} m, to about {tr.recentre_to_m:.3f} m; {why}) and press Enter"
        )
        self.prompts.terminal.clear()
        with self.prompts.terminal.lent(), self.prompts.drive.passing():  # a person acts
            yes = ask_in_thread(self.prompts.confirm, text, poll)
        if not yes:
            event("stroke", "re-centre declined")
            raise Interrupted(
                f"operator declined to re-centre the cylinder before step {step.index}"
            )
        x1 = self._fresh(float(self.rig.clock.now()), poll)
        left = tr.room_m(x1, d) if math.isfinite(x1) else math.nan
        if not (math.isfinite(x1) and tr.inside(x1) and left >= st.need_m):
            raise self._trip(
                f"stroke: after the operator's re-centre x_L = {x1:.4f} m: {left:.3f} m left, "
                f"step {step.index} needs {st.need_m:.3f} m (the piston was not re-centred)",
                x1,
                st.need_m,
            )
        event("stroke", f"re-centred by the operator: x_L {x:.4f} -> {x1:.4f} m")
        self.prompts.terminal.echo(f"  re-centred: x_L {x:.4f} -> {x1:.4f} m")
        return switched
