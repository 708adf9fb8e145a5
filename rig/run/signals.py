"""SIGINT (Ctrl-C) and SIGTERM during a run: their handlers only count and say so, so a second
Ctrl-C cannot skip the safe state or the cleanup; the runner stops at its next poll."""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable
from types import FrameType
from typing import Union

__all__ = ["StopSignals"]

_Handler = Union[Callable[[int, FrameType | None], object], int, None]


class StopSignals:
    def __init__(self) -> None:
        self.count = 0  # signals received
        self.reason = ""  # what the first one means

    def on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.count += 1
        if self.count == 1:
            self.reason = (
                "interrupted by operator"
                if signum == signal.SIGINT
                else f"terminated ({signal.Signals(signum).name})"
            )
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

    def install(self) -> dict[int, _Handler]:
        """Our handlers for SIGINT and SIGTERM (main thread only); -> the ones they replace."""
        old: dict[int, _Handler] = {}
        if threading.current_thread() is not threading.main_thread():
            return old
        for sig in (signal.SIGINT, signal.SIGTERM):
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
