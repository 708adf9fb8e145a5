"""A command's phases, traced for benchmarks/startup.py: with the environment variable
`RIG_TIMINGS` set (to anything but "" or "0"), `mark(phase)` writes one line to stderr,
`timing <phase> <t_s> <cpu_s>` (CLOCK_MONOTONIC and this process's CPU, both in seconds); unset,
it does nothing but test one boolean read once at import.
"""

from __future__ import annotations

import os
import sys
import time

__all__ = ["enabled", "mark", "timing_line"]


def enabled(environ: dict[str, str] | os._Environ[str] = os.environ) -> bool:
    """Whether the trace is on in `environ`."""
    return environ.get("RIG_TIMINGS", "") not in ("", "0")


_ON = enabled()


def timing_line(phase: str, t_s: float, cpu_s: float) -> str:
    """The trace's line of one phase (no spaces in `phase`: the reader splits on them)."""
    return f"timing {phase.replace(' ', '_')} {t_s:.4f} {cpu_s:.3f}\n"


def mark(phase: str) -> None:
    """The moment `phase` is reached, on stderr if the trace is on."""
    if _ON:
        sys.stderr.write(timing_line(phase, time.monotonic(), time.process_time()))
        sys.stderr.flush()
