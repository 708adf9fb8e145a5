"""OS-level names for the simulated rig's threads, so that per-thread CPU time (/proc, top -H,
py-spy) says which instrument spends it: Python's thread names stay inside Python."""

from __future__ import annotations

import ctypes
import sys

_PR_SET_NAME = 15


def name_this_thread(name: str) -> None:
    """Set the calling thread's kernel name (Linux: at most 15 bytes; elsewhere nothing)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL(None).prctl(_PR_SET_NAME, name.encode()[:15], 0, 0, 0)
    except (OSError, AttributeError):
        pass
