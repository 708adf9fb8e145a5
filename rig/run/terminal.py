"""The run on the terminal: result and status lines (stdout, above the progress bar) and a tqdm
progress bar of rig time on stderr (only if stderr is a terminal, unless told), its status line
saying whether the run is suspended and which keys the operator has (p: pause, r: resume).
A terminal that hung up (a write fails with EIO: rig.run.hangup) is let go: what would be
written goes nowhere, and `on_lost` says so (the runner stops: a hangup)."""

from __future__ import annotations

import contextlib

import math
import sys
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

from rig.run.hangup import lost_by

if TYPE_CHECKING:
    from tqdm import tqdm

    from rig.run.control import Keys

    from rig.protocol.plan import Plan, Step

__all__ = ["Terminal"]


class Terminal:
    """echo(line): where lines go (default: stdout, above the bar). progress: show the bar
    (None: only if stderr is a terminal)."""

    def __init__(
        self, plan: Plan, echo: Callable[[str], None] | None = None, progress: bool | None = None
    ) -> None:
        self.plan = plan
        self._echo = echo
        self.progress = progress
        self.bar: tqdm | None = None
        self._bar_last = -math.inf
        self._bar_step = -1
        self.note = ""  # the status line's end: the keys, or SUSPENDED and why
        self.key_reader: Keys | None = None  # the operator's keys (rig.run.control), if any
        self.on_lost: Callable[[], None] | None = None  # the terminal hung up (once)

    @contextlib.contextmanager
    def _writing(self) -> Iterator[None]:
        """A write to the terminal: one that fails because the terminal hung up lets it go
        (on_lost, once); any other failure is raised as before."""
        try:
            yield
        except OSError as e:
            if not lost_by(e):
                raise
            self.bar = None  # (its file is /dev/null now)
            if self.on_lost is not None:
                on_lost, self.on_lost = self.on_lost, None
                on_lost()

    def echo(self, line: str) -> None:
        if self._echo is not None:
            self._echo(line)
            return
        with self._writing():
            try:
                from tqdm import tqdm

                tqdm.write(line, file=sys.stdout)
            except OSError:
                raise
            except Exception:  # noqa: BLE001
                print(line)
            sys.stdout.flush()

    def open(self) -> None:
        show = self.progress if self.progress is not None else sys.stderr.isatty()
        if not show:
            return
        from tqdm import tqdm

        with self._writing():
            self._open_bar(tqdm)

    def _open_bar(self, tqdm: type) -> None:
        self.bar = tqdm(
            total=round(self.plan.total_s, 3),
            unit="s",
            file=sys.stderr,
            leave=False,
            mininterval=0.25,
            dynamic_ncols=True,
            bar_format="{desc} |{bar}| {n:.1f}/{total:.1f} s",
        )

    def update(self, step: Step, into_s: float, done_s: float) -> None:
        """into_s: rig seconds into this step; done_s: planned rig seconds of the steps done."""
        if self.bar is None:
            return
        wall = time.monotonic()
        # a terminal is slow: 4 updates a second, and one at each new step
        if wall - self._bar_last < 0.25 and step.index == self._bar_step:
            return
        self._bar_last, self._bar_step = wall, step.index
        into = min(max(into_s, 0.0), step.duration_s)
        total = self.plan.total_s
        done = min(done_s + into, total)
        left = max(total - done, 0.0)
        self.bar.n = round(done, 3)
        bar = self.bar
        with self._writing():
            bar.set_description_str(
                f"step {step.index + 1}/{len(self.plan.steps)}, {left:.1f} s of rig time left"
                + self.note,
                refresh=False,
            )
            bar.refresh()

    def keys(self, on: bool) -> None:
        """The operator's keys work in this run: said in the status line."""
        self.note = " (p: pause)" if on else ""

    def suspended(self, cause: str | None, keys: bool) -> None:
        """The status line says SUSPENDED and why (None: running again), at its next update."""
        if cause is None:
            self.keys(keys)
        else:
            self.note = f" SUSPENDED: {cause[:60]}" + (" (r: resume)" if keys else "")
        self._bar_last = -math.inf

    def lent(self) -> contextlib.AbstractContextManager[object]:
        """The terminal lent to an operator prompt (the keys' mode undone meanwhile)."""
        return self.key_reader.lent() if self.key_reader is not None else contextlib.nullcontext()

    def clear(self) -> None:
        if self.bar is not None:
            bar = self.bar
            with self._writing():
                bar.clear()

    def close(self) -> None:
        if self.bar is not None:
            with contextlib.suppress(Exception):
                self.bar.close()
            self.bar = None
