"""Operator prompts of a step: on the simulated rig the plant is set directly and the prompt
answers itself; on a real rig the drive is switched off and a person confirms (unless `yes`),
asked in a helper thread while acquisition keeps being checked. Then what the rig can measure of
the actions is verified (rig.run.verify: the accumulator's p_acc): out of tolerance, the prompt is
asked again, or with `yes` the run trips naming the action."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from rig.run.results import Interrupted, Trip
from rig.run.verify import AccCheck, accumulator_tolerance_pa, measure_mean

if TYPE_CHECKING:
    from rig.run.acquisition import Acquisition
    from rig.run.drive import Drive
    from rig.protocol.plan import Prompt
    from rig.protocol.plan import Step
    from rig.run.terminal import Terminal

__all__ = ["Prompts", "ask_in_thread", "default_confirm"]


def default_confirm(text: str) -> bool:
    import click

    return bool(click.confirm(text, default=True))


def ask_in_thread(confirm: Callable[[str], bool], text: str, poll: Callable[[], object]) -> bool:
    """Ask in a helper thread while `poll()` keeps acquisition checked here; EOF or an abort
    of the question is 'not confirmed'."""
    box: dict[str, bool] = {}

    def ask() -> None:
        try:
            box["answer"] = bool(confirm(text))
        except BaseException:  # noqa: BLE001 - EOF / Abort: not confirmed
            box["answer"] = False

    th = threading.Thread(target=ask, name="operator-prompt", daemon=True)
    th.start()
    while th.is_alive():
        poll()
        time.sleep(0.01)
    return bool(box.get("answer"))


class Prompts:
    def __init__(
        self,
        drive: Drive,
        terminal: Terminal,
        *,
        simulated: bool,
        yes: bool,
        confirm: Callable[[str], bool],
        nap_s: float | None = None,
    ) -> None:
        self.drive, self.terminal = drive, terminal
        self.simulated, self.yes, self.confirm = simulated, yes, confirm
        # the wall nap between polls while p_acc is measured or x_L awaited: the runner's own
        # (Runner.poll_s; by default 10 ms on a virtual clock, 20 ms in real time)
        self.nap_s = nap_s if nap_s is not None else (0.01 if drive.rig.clock.virtual else 0.02)

    def handle(
        self,
        step: Step,
        event: Callable[[str, str], None],
        poll: Callable[[], object],
        acq: Acquisition | None = None,
    ) -> bool:
        """The step's prompts; event(kind, message) records them; -> whether the drive was
        switched off. Raises Interrupted if the operator declines, Trip (after the safe state)
        if with `yes` a verified action was not done (acq: what the check measures with)."""
        rig = self.drive.rig
        drive_was_off = False
        for p in step.prompts:
            if self.simulated:
                fn = rig.set_load if p.quantity == "load_kg" else rig.set_accumulator
                self.drive.call(f"set {p.quantity}", fn, p.value)
                self.terminal.echo(
                    f"  operator: {p.text} (simulated rig: set directly, answered automatically)"
                )
                event("prompt", f"{p.text}: set on the simulated plant")
                continue
            if self.drive.switch_off(lambda msg: event("drive", msg)):
                drive_was_off = True
            if self.yes:
                self.terminal.echo(f"  operator: {p.text} (answered yes: --yes)")
                event("prompt", f"{p.text}: answered by --yes")
                continue
            self.terminal.clear()
            with self.terminal.lent(), self.drive.passing():  # time runs while a person acts
                yes = ask_in_thread(self.confirm, f"  operator: {p.text}. Done?", poll)
            if not yes:
                event("prompt", f"{p.text}: declined")
                raise Interrupted(f"operator declined: {p.text}")
            event("prompt", f"{p.text}: confirmed by the operator")
        acc = next((p for p in step.prompts if p.kind == "accumulator"), None)
        if acc is not None and acq is not None and not self.simulated:
            self.verify_accumulator(acc, acq, event, poll)
        return drive_was_off

    def verify_accumulator(
        self,
        p: Prompt,
        acq: Acquisition,
        event: Callable[[str, str], None],
        poll: Callable[[], object],
    ) -> AccCheck:
        """p_acc (the drive off) against the pressure asked, until it is within tolerance: the
        prompt again on a terminal; with `yes` a trip."""
        rig = self.drive.rig
        tol = accumulator_tolerance_pa(rig.config)
        while True:
            with self.drive.passing():  # (a virtual clock: rig time must pass to measure)
                got = measure_mean(acq, "p_acc", self.drive.now, poll, self.nap_s)
            c = AccCheck(p.value, got, tol)
            if c.ok or not c.measured:
                word = "verified" if c.ok else "NOT VERIFIED"
                self.terminal.echo(f"  {word}: {c.describe()}, {c.tolerance()}")
                event("verify", f"{p.text}: {word}: {c.describe()}, {c.tolerance()}")
                return c
            event("verify", f"{p.text}: not done: {c.describe()}, {c.tolerance()}")
            if self.yes:
                raise self.drive.on_trip(
                    Trip(
                        "operator action",
                        f"operator action not done: {c.describe()}, {c.tolerance()}",
                        channel="p_acc",
                        value=c.measured_pa,
                        limit=c.asked_pa,
                        units="Pa",
                        t_s=self.drive.now(),
                    )
                )
            self.terminal.clear()
            with self.terminal.lent():
                text = f"  operator: {c.describe()}, {c.tolerance()}. {p.text}. Done?"
                if not ask_in_thread(self.confirm, text, poll):
                    event("prompt", f"{p.text}: declined after the check")
                    raise Interrupted(f"operator declined: {p.text} ({c.describe()})")
            event("prompt", f"{p.text}: confirmed again by the operator")
