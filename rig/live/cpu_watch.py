"""Whether a process is still working: its CPU time went on within the last second. A close
that has waited its timeout waits on for a stream still writing (at nice 5 on a loaded machine
importing rerun and writing a saved stream's tail took longer than the timeout) and not for a
hung one (it uses no CPU)."""

from __future__ import annotations

import os
import time

__all__ = ["CpuWatch"]


class CpuWatch:
    """`working()`: the process's CPU time (user + system) went on in the last second (looked at
    once a second at most). pid None: this process (os.times); another's from Linux /proc;
    where that cannot be read (another system, the process gone) it is never working."""

    def __init__(self, pid: int | None = None) -> None:
        self.pid = pid
        self._last = self._cpu_s()
        self._at = time.monotonic()
        self._working = True

    def _cpu_s(self) -> float | None:
        if self.pid is None:
            t = os.times()
            return t.user + t.system
        try:
            with open(f"/proc/{self.pid}/stat", "rb") as f:
                fields = f.read().rsplit(b")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, ValueError, IndexError):
            return None

    def working(self) -> bool:
        now = time.monotonic()
        if now - self._at >= 1.0:
            cpu = self._cpu_s()
            self._working = cpu is not None and self._last is not None and cpu > self._last
            self._last, self._at = cpu, now
        return self._working
