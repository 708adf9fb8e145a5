"""The test suite's wall time, quiet or beside CPU-bound processes. Prints one JSON object.

    python benchmarks/suite.py [--busy N] [--lane all|fast] [--log FILE] [-- extra pytest arguments]

Runs README's test command (`pytest -q`, or the fast lane `pytest -q -m "not system"`) in this
checkout with N processes beside it that only spin (`--busy 2`: the "two CPU-bound processes"
of issues 27 and 29; each in a session of its own, as another user's job would be, at nice 0),
and reports the wall seconds, pytest's own summary line (passed / failed counts), the load
average before and after, and the CPU seconds the suite's processes used (children of this
process, the workers and every `rig` they started, less the spinners'). The spinners are stopped however this ends.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SPIN = "while True: pass"


def _spinners(n: int) -> list[subprocess.Popen[bytes]]:
    return [
        subprocess.Popen([sys.executable, "-c", SPIN], start_new_session=True) for _ in range(n)
    ]


def _cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _summary(out: str) -> str:
    lines = [ln for ln in out.splitlines() if " in " in ln and ("passed" in ln or "failed" in ln)]
    return lines[-1].strip("= ") if lines else ""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--busy", type=int, default=0, help="CPU-bound processes beside the suite")
    ap.add_argument("--lane", choices=("all", "fast"), default="all")
    ap.add_argument("--log", type=Path, help="write pytest's whole output to this file")
    ap.add_argument("pytest_args", nargs="*", help="more pytest arguments (after --)")
    a = ap.parse_args()
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider"]
    if a.lane == "fast":
        cmd += ["-m", "not system"]
    cmd += a.pytest_args
    spin = _spinners(a.busy)
    load0 = os.getloadavg()
    t0 = time.monotonic()
    try:
        res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    finally:
        spin_cpu = 0.0
        for p in spin:
            spin_cpu += _cpu_s(p.pid)
            p.kill()
            p.wait()
    wall = time.monotonic() - t0
    if a.log is not None:
        a.log.write_text(res.stdout + res.stderr, encoding="utf-8")
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    failed = [ln for ln in res.stdout.splitlines() if ln.startswith(("FAILED", "ERROR"))]
    print(
        json.dumps(
            {
                "benchmark": "suite",
                "lane": a.lane,
                "busy_processes": a.busy,
                "command": " ".join(cmd[1:]),
                "wall_s": round(wall, 1),
                "exit_code": res.returncode,
                "summary": _summary(res.stdout),
                "failed": failed,
                "cpu_s_suite": round(ru.ru_utime + ru.ru_stime - spin_cpu, 1),
                "cpu_s_busy": round(spin_cpu, 1),
                "load_before": [round(x, 2) for x in load0],
                "load_after": [round(x, 2) for x in os.getloadavg()],
                "cpu_count": os.cpu_count(),
            }
        )
    )


if __name__ == "__main__":
    main()
