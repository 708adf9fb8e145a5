"""The drive: the rig's actions on the generator and the amplifier during a run — the safe state,
a setting checked by its read-back, the ramp from one step's drive to the next, and every rig
call guarded so that an instrument fault is a trip.

Ramp settings are spaced RAMP_DT_S (20 ms) apart, or 1.5x the time one generator setting takes
if that is longer, 2 to RAMP_MAX_STEPS of them; a ramp from zero starts at RAMP_MIN_VPP.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, TypeVar

from drivers.bench.riglike import RigLike, SafeStateReport
from rig.protocol.limits import LimitsInForce
from rig.run.results import Trip
from rig.run.safety import readback_trip, rig_error_trip

if TYPE_CHECKING:
    from rig.protocol.plan import Step

__all__ = ["Drive", "RAMP_DT_S", "RAMP_MAX_STEPS", "RAMP_MIN_VPP", "WAIT_SLACK_S"]

#: generator settings during a ramp: one every RAMP_DT_S at least, between 2 and RAMP_MAX_STEPS
RAMP_DT_S = 0.02
RAMP_MAX_STEPS = 10
#: lowest amplitude the generator is set to when a ramp starts from zero (it refuses 0 Vpp)
RAMP_MIN_VPP = 0.01

T = TypeVar("T")

#: how far virtual time may run past T while the runner waits for the data to reach T: the flow
#: meter's 0.1 s (acquisition.reached), a CAN node 0.3 s late (tests), the SYNC master's 0.25 s
WAIT_SLACK_S = 0.5


class Drive:
    """The rig's drive during one run. on_trip(trip) -> trip: the runner's (safe state first,
    then the trip is recorded); every Trip raised here has been through it."""

    def __init__(
        self, rig: RigLike, limits: LimitsInForce, on_trip: Callable[[Trip], Trip]
    ) -> None:
        self.rig = rig
        self.limits = limits
        self.on_trip = on_trip
        self.virtual = bool(rig.clock.virtual)
        self.on = False  # generator output and amplifier enabled
        self.setting = (0.0, 0.0, 0.0)  # last applied (frequency, vpp, offset)
        self.apply_cost = 0.0  # rig seconds one generator setting takes (smoothed)
        self.last_safe: SafeStateReport | None = None
        self.by_hand: dict[str, None] = {}  # what the operator must do (ordered, no repeats)

    def now(self) -> float:
        return float(self.rig.clock.now())

    def safe_state(self) -> list[str]:
        """Generator output off, amplifier standby (never raises); -> the errors. Virtual time
        runs free from here (nothing the safe state does waits on the runner)."""
        self.let_go()
        try:
            rep = self.rig.safe_state()
        except Exception as e:  # noqa: BLE001 - safe_state never raises, but be sure
            rep = SafeStateReport(
                errors=(f"safe_state raised {type(e).__name__}: {e}",),
                generator_off_s=None,
                standby_s=None,
            )
        self.on = False
        self.last_safe = rep
        self.by_hand.update(dict.fromkeys(rep.by_hand))
        return list(rep.errors)

    def call(self, what: str, fn: Callable[..., T], *a: object) -> T:
        """A rig call whose instrument fault is a trip (after the safe state)."""
        try:
            return fn(*a)
        except Exception as e:
            trip = rig_error_trip(e, self.now(), what)
            if trip is not None:
                raise self.on_trip(trip) from e
            raise

    def hold_still(self) -> None:
        """On a virtual clock: rig time stands still while the runner works (between its waits),
        so that a busy machine's stall costs wall time, never rig time: `--fast` gives the same
        rig time on any machine (it stretched 32.4 s of plan to 54 s at load 5)."""
        if self.virtual:
            self.rig.clock.hold("runner", self.now())

    def let_go(self) -> None:
        if self.virtual:
            self.rig.clock.release("runner")

    @contextlib.contextmanager
    def passing(self, until: float = math.inf) -> Iterator[None]:
        """Rig time may pass up to `until` meanwhile (a wait for rig time, a suspension, an
        operator's answer); held still again after."""
        if not self.virtual:
            yield
            return
        self.rig.clock.hold("runner", until)
        try:
            yield
        finally:
            self.hold_still()

    @contextlib.contextmanager
    def frozen(self) -> Iterator[float]:
        """On a virtual clock: rig time stands still while the instruments are set (a drive
        change is an instant in rig time, the one the twin is told). Otherwise a loaded
        machine's stall between the setting and the runner's reading of the clock let virtual
        time run on, and the twin took a drive change up to 0.7 s late (every x_L sample of the
        step then fell before its reference). Yields the rig time now."""
        if not self.virtual:
            yield self.now()
            return
        t = self.now()
        self.rig.clock.hold("runner-apply", t)
        try:
            yield t
        finally:
            self.rig.clock.release("runner-apply")

    def apply(self, f: float, vpp: float, off: float) -> float:
        """Set the generator, check the read-back against the limits; -> the rig time applied."""
        t_a = self.now()
        with self.frozen():
            got = self.call("apply_drive", self.rig.apply_drive, f, vpp, off)
        cost = max(self.now() - t_a, 0.0)
        self.apply_cost = cost if self.apply_cost == 0 else 0.7 * self.apply_cost + 0.3 * cost
        trip = readback_trip(got, self.limits)
        if trip is not None:
            raise self.on_trip(trip)
        self.setting = (f, vpp, off)
        return float(got.t_s)

    def switch_on(self, step: Step, ramp_s: float, event: Callable[[str], None]) -> None:
        """From (almost) zero amplitude at the new frequency; output on once that is set."""
        f1, v1, b1 = step.setpoints.drive()
        if ramp_s > 0:
            self.apply(f1, min(RAMP_MIN_VPP, v1), 0.0)
        else:
            self.apply(f1, v1, b1)
        with self.frozen():
            self.call("drive_on", self.rig.drive_on)
        self.on = True
        event("drive on (amplifier enabled, generator output on)")

    def switch_off(self, event: Callable[[str], None]) -> bool:
        """Off for an operator's action (if on); -> whether it was on."""
        if not self.on:
            return False
        self.call("drive_off", self.rig.drive_off)
        self.on = False
        event("drive off for an operator action")
        return True

    def ramp(
        self,
        step: Step,
        ramp_s: float,
        wait_clock: Callable[[float], None],
        event: Callable[[str], None],
    ) -> float:
        """From the previous drive to this step's over ramp_s (switching the drive on, on the
        first step, is part of it); wait_clock(T) polls the rig until rig time T; -> the rig
        time the ramp ends."""
        f1, v1, b1 = step.setpoints.drive()
        t0 = self.now()
        if not self.on:
            self.switch_on(step, ramp_s, event)
        f0, v0, b0 = self.setting
        if (f0, v0, b0) == (f1, v1, b1):
            return max(t0 + ramp_s, self.now()) if ramp_s > 0 else self.now()
        if ramp_s <= 0:
            return self.apply(f1, v1, b1)
        # one setting every RAMP_DT_S, but never closer than 1.5x what one setting takes (the
        # generator's settings are serial round trips: ~10-40 ms each), 2..RAMP_MAX_STEPS of them
        ta = self.now()
        left = max(t0 + ramp_s - ta, 0.0)
        dt = max(RAMP_DT_S, 1.5 * self.apply_cost)
        n = int(min(RAMP_MAX_STEPS, max(2, math.floor(left / dt + 1e-9))))
        t_last = ta
        for k in range(1, n + 1):
            if k > 1:
                wait_clock(ta + (k - 1) * left / n)
            a = k / n
            t_last = self.apply(f0 + (f1 - f0) * a, v0 + (v1 - v0) * a, b0 + (b1 - b0) * a)
        return max(t0 + ramp_s, t_last)
