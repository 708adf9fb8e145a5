"""A step's results, for the Runner: what rig.run.results and rig.run.result_u compute from the
measurement window (with each channel's uncertainty budget), and the per-step plausibility
checks (rig.run.plausibility) acted on as the rig file says: flagged, warned, a trip or a
suspension.

`StepResults` is a part the Runner owns (`Runner._results_of`), given what it reads: the rig (its
rig file), the acquisition's window, the run's area and parameters, the suspender, and the
Runner's calls (`RunCalls`: its clock, its session, its echo and its trip).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from drivers.bench.riglike import RigLike
from drivers.uncertainty import Budget
from rig.run.acquisition import Acquisition
from rig.run.result_u import result_uncertainties
from rig.run.results import Trip, step_results
from rig.run.suspend import SuspendControl

if TYPE_CHECKING:
    from rig.protocol.plan import Step
    from rig.session import SessionWriter

__all__ = ["RunCalls", "StepResults"]


@dataclass(frozen=True)
class RunCalls:
    """The Runner's data path, as its parts call it back."""

    now: Callable[[], float]  # the rig clock (s)
    echo: Callable[[str], None]  # a line above the progress bar
    write_pending: Callable[[], None]  # the buffered samples to the open step
    wait_until: Callable[[float, Step], None]  # poll until the data reach rig time T
    trip_now: Callable[[Trip], Trip]  # the safe state at once; the trip to raise
    session: Callable[[], SessionWriter]  # the open session
    poll: Callable[[], int]  # read, check, buffer and tell every block


class StepResults:
    """A step's results (`of(step, judge)`); rig: the rig (its rig file); acq: the acquisition
    (its measurement window); area_m2, params_text: the run's piston area and model parameters;
    suspend: the suspender (a plausibility check may suspend); calls: the Runner's."""

    def __init__(
        self,
        rig: RigLike,
        acq: Acquisition,
        area_m2: float,
        params_text: str,
        suspend: SuspendControl,
        calls: RunCalls,
    ) -> None:
        self.rig, self.acq, self.area_m2, self.params_text = rig, acq, area_m2, params_text
        self.suspend, self.calls = suspend, calls
        self._budgets_of: dict[str, Budget] | None = None
        self._k_a_per_v: float | None = None

    def of(self, step: Step, judge: bool = False) -> dict[str, float]:
        """The step's results; judge: its plausibility too (rig.run.plausibility), acted on."""
        if self.acq.window is None:
            return {}
        t0, t1 = self.acq.window
        data = self.acq.window_data()
        return {
            **step_results(data, t0, t1, step.frequency_hz, self.area_m2),
            **result_uncertainties(data, t0, t1, step.frequency_hz, self.area_m2, self.budgets()),
            "measure_start_s": float(t0),
            "measure_end_s": float(t1),
            **(self._plausible(step, data, t0, t1) if judge else {}),
        }

    def budgets(self) -> dict[str, Budget]:
        """Each channel's uncertainty budget (the rig file's, its calibrations'), read once."""
        if self._budgets_of is None:
            from drivers.bench.calibration import budgets

            self._budgets_of = budgets(self.rig.config)
        return self._budgets_of

    def _plausible(self, step: Step, data: dict, t0: float, t1: float) -> dict[str, float]:
        """The per-step plausibility checks: the summary's columns; a failure flagged (an
        event), warned (and a line) or a trip, as the rig file's checks.<name>.each_step says."""
        from rig.run import plausibility as pl

        eff = {n: self.rig.config.check_of(n).each_step for n in pl.NAMES}
        if all(e == "off" for e in eff.values()):
            return {}
        f, _, off = step.setpoints.drive()
        d = pl.StepDrive(f, off, float(self.rig.config.amplifier.gain), self._conductance())
        tol = self._tolerances()
        checks = pl.step_checks(data, t0, t1, d, self.area_m2, tol)
        s, now = self.calls.session(), self.calls.now()
        thin = pl.thin_channel(data, t0, t1, tol)
        if thin is not None:  # no verdict: said, on record, the columns NaN (not judged)
            line = (
                f"step {step.index + 1}: plausibility not judged: {thin[0]}'s samples cover "
                f"{100 * thin[1]:.0f} % of the measurement window (CAN SYNC slots skipped: this "
                "machine is short of CPU for the rig)"
            )
            s.event("plausibility", line, t_s=now, step=step.index)
            self.calls.echo("warning: " + line)
        for c in checks:
            e = eff[c.name]
            if c.ok or e == "off":
                continue
            line = f"step {step.index + 1}: plausibility " + c.line().removeprefix("commissioning ")
            s.event("plausibility", f"{e}: {line}", t_s=now, step=step.index)
            if e == "warn":
                self.calls.echo("warning: " + line)
            elif e == "trip":
                raise self.calls.trip_now(Trip("plausibility", line, channel=c.channel, t_s=now))
            elif e == "suspend":  # held, the step re-run (max_suspensions bounds a lasting one)
                raise self.suspend.suspend_now(s, step, "plausibility", line)
        return pl.columns(checks, {n for n, e in eff.items() if e == "off"})

    def _conductance(self) -> float:
        """The model's K (A per V at the coil), from the run's parameters."""
        if self._k_a_per_v is None:
            from model.params import ParameterSet

            ps = ParameterSet().override_text(self.params_text, "the session's parameters")
            self._k_a_per_v = float(ps.params().K)
        return self._k_a_per_v

    def _tolerances(self):  # (rig.run.commissioning.Tolerances, from the rig file's ranges)
        from rig.run.probe import tolerances_of

        return tolerances_of(self.rig)
