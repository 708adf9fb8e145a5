"""How the commands that drive the rig (`rig run`, `rig devices`) stop and end: their exit codes,
Ctrl-C, SIGTERM and SIGHUP (a hangup: rig.run.hangup) from their first line to their last
(`CommandSignals`, `SetupInterrupted`), and
the exit guard that ends the process within EXIT_GUARD_S of the command's last line whatever the
interpreter's exit waits on.
"""

from __future__ import annotations

import atexit
import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import NoReturn

import click

from rig.run.hangup import detach_lost_terminal, sighup_ignored
from rig.run.signals import stop_reason

__all__ = [
    "EXIT_OK",
    "EXIT_FAILED",
    "EXIT_USAGE",
    "EXIT_TRIP",
    "EXIT_INVALID_DATA",
    "EXIT_MODEL_DISAGREES",
    "EXIT_INTERRUPTED",
    "EXIT_HANGUP",
    "EXIT_GUARD_S",
    "SetupInterrupted",
    "CommandSignals",
    "note",
    "is_program",
    "exit_command",
    "usage",
]

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_TRIP, EXIT_INVALID_DATA, EXIT_INTERRUPTED = (
    0,
    1,
    2,
    3,
    4,
    130,
)
EXIT_HANGUP = 129  # 128 + SIGHUP: the terminal hung up (the safe state reached all the same)
#: completed, but steps outside the twin's band (rig.run.verdict): completed_model_disagrees
EXIT_MODEL_DISAGREES = 5
EXIT_GUARD_S = 4.0  # the interpreter's exit after the last line, at most (then os._exit)


class SetupInterrupted(BaseException):
    """Ctrl-C, SIGTERM or SIGHUP while the command sets up (before the runner owns the signals):
    raised in the main thread by `CommandSignals`, whatever it was waiting on. A BaseException, so that
    no `except Exception` on the way swallows it."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def note(text: str) -> None:
    """`text` on stderr with one write (safe in a signal handler); nothing if it cannot."""
    try:
        os.write(2, text.encode())
    except OSError:
        pass


class CommandSignals:
    """SIGINT, SIGTERM and SIGHUP from the command's first line to its last, the same for all
    (SIGHUP left alone if it is ignored: a run under nohup outlives its terminal; a SIGHUP
    points the terminal's file descriptors at /dev/null if it is gone).

    Until `hand_to(handler)`, the first signal raises SetupInterrupted (connecting, compiling
    the model, starting the twin: every wait is cut short) and later ones are only noted, so
    the clean-up after it cannot be cut short. After `hand_to`, every signal goes to the handler
    (the runner's: it raises a flag the run acts on, and the cleanup always runs)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

    def __init__(self) -> None:
        self.signum = 0  # the first signal, 0 if none came
        self.count = 0
        self._target: Callable[[int, FrameType | None], None] | None = None
        self._old: dict[int, object] = {}

    def install(self) -> "CommandSignals":
        for sig in self.SIGNALS:
            if sig == signal.SIGHUP and sighup_ignored():
                continue
            try:
                self._old[sig] = signal.signal(sig, self)
            except (ValueError, OSError):  # not the main thread (an embedding caller)
                pass
        return self

    def restore(self) -> None:
        for sig, h in self._old.items():
            try:
                signal.signal(sig, h)  # type: ignore[arg-type]
            except (ValueError, OSError, TypeError):
                pass
        self._old.clear()

    def hand_to(self, target: Callable[[int, FrameType | None], None] | None) -> None:
        self._target = target

    @property
    def reason(self) -> str:
        return stop_reason(self.signum)

    @property
    def exit_code(self) -> int:
        """The exit code of a command these signals stopped."""
        return EXIT_HANGUP if self.signum == signal.SIGHUP else EXIT_INTERRUPTED

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        if signum == signal.SIGHUP:
            detach_lost_terminal()  # whoever gets it next: what is printed cannot fail on EIO
        self.count += 1
        if self.count == 1:
            self.signum = signum
        if self._target is not None:
            self._target(signum, frame)
            return
        if self.count == 1:
            raise SetupInterrupted(signum)
        note("\nstill stopping: the safe state and the cleanup always run\n")


_exit_code: int | None = None


def is_program() -> bool:
    """This process is `rig` itself (not a test runner invoking the command)."""
    argv0 = Path(sys.argv[0]) if sys.argv and sys.argv[0] else Path()
    return argv0.name == "rig" or Path(__file__).resolve().parents[1] in argv0.resolve().parents


def _arm_exit_guard() -> None:
    from drivers.core.children import exit_guard

    exit_guard(_exit_code if _exit_code is not None else EXIT_FAILED, EXIT_GUARD_S)


def exit_command(code: int) -> NoReturn:
    """The command's end: the interpreter's exit (atexit hooks, joins) gets EXIT_GUARD_S, then
    the process ends with this code regardless."""
    global _exit_code
    if _exit_code is None and is_program():
        atexit.register(_arm_exit_guard)  # runs first of the exit hooks (last registered)
    _exit_code = code
    raise SystemExit(code)


def usage(msg: str) -> NoReturn:
    """A usage error: `error: msg` on stderr, exit EXIT_USAGE (nothing was touched)."""
    click.echo(f"error: {msg}", err=True)
    raise SystemExit(EXIT_USAGE)
