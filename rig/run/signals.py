"""SIGINT (Ctrl-C), SIGTERM and SIGHUP (the terminal hung up: rig.run.hangup) during a run: their
handlers only count and say so, so a second Ctrl-C cannot skip the safe state or the cleanup; the
runner stops at its next poll. The terminal found gone (the key reader read EOF) counts the same
as a SIGHUP (`lost_terminal`). SIGHUP ignored when the run started (nohup): left ignored."""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable
from types import FrameType
from typing import Union

from rig.run.hangup import LOST_TERMINAL_REASON, SIGHUP_REASON, detach_lost_terminal, sighup_ignored

__all__ = ["StopSignals", "stop_reason"]

_Handler = Union[Callable[[int, FrameType | None], object], int, None]


def stop_reason(signum: int) -> str:
    """What a stop signal means, in the session's words (0: none came, an operator's stop)."""
    if signum in (0, signal.SIGINT):
        return "interrupted by operator"
    if signum == signal.SIGHUP:
        return SIGHUP_REASON
    return f"terminated ({signal.Signals(signum).name})"


class StopSignals:
    """The run's own count of stop signals (the runner polls it); `rig.cli.stopping`'s
    CommandSignals hands them here once the run has begun."""

    def __init__(self) -> None:
        self.count = 0  # signals received
        self.reason = ""  # what the first one means
        self.signum = 0  # the first one (SIGHUP for a terminal found gone), 0 if none came

    def on_signal(self, signum: int, frame: FrameType | None) -> None:
        if signum == signal.SIGHUP:
            detach_lost_terminal()  # (before anything is written to it)
        self.count += 1
        if self.count == 1:
            self.signum = signum
            self.reason = stop_reason(signum)
            msg = (
                "\nstopping: putting the rig in its safe state and closing the session "
                "(Ctrl-C again will not skip it)\n"
            )
        else:
            msg = "\nstill stopping: the safe state and the cleanup always run\n"
        try:
            os.write(2, msg.encode())
        except OSError:
            pass

    def lost_terminal(self) -> None:
        """The terminal is gone (its input read end of file): a hangup, as if SIGHUP had come
        (unless SIGHUP is ignored: the run was meant to outlive its terminal)."""
        detach_lost_terminal()
        if sighup_ignored():
            return
        self.count += 1
        if self.count == 1:
            self.signum, self.reason = signal.SIGHUP, LOST_TERMINAL_REASON

    def install(self) -> dict[int, _Handler]:
        """Our handlers for SIGINT, SIGTERM and SIGHUP (main thread only; SIGHUP not if it is
        ignored); -> the ones they replace."""
        old: dict[int, _Handler] = {}
        if threading.current_thread() is not threading.main_thread():
            return old
        hup = () if sighup_ignored() else (signal.SIGHUP,)
        for sig in (signal.SIGINT, signal.SIGTERM, *hup):
            try:
                old[sig] = signal.signal(sig, self.on_signal)
            except (ValueError, OSError):
                pass
        return old

    @staticmethod
    def restore(old: dict[int, _Handler]) -> None:
        for sig, h in old.items():
            try:
                signal.signal(sig, h)
            except (ValueError, OSError):
                pass
