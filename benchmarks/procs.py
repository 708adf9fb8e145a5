"""How promptly `rig run` ends: after a signal at several moments, and when a child dies or hangs.

    python benchmarks/procs.py [--repeat N]

Runs protocols/smoke.yaml (a subprocess in a session of its own, as tests/rig/cli/test_signals.py
does) and prints one JSON object: for each case, the exit code, wall seconds from the signal to
the exit, from the last output line to the exit (the requirement: < 5 s), and until no process
of the run was left (children, the resource tracker). Figures depend on the machine's load.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.procs import RigRun, session_members  # noqa: E402

SMOKE = REPO / "protocols" / "smoke.yaml"


@dataclass
class Case:
    name: str
    rc: int
    signal_to_exit_s: float
    last_line_to_exit_s: float
    exit_to_nothing_left_s: float


def _until_gone(sid: int, limit_s: float = 30.0) -> float:
    t0 = time.monotonic()
    while session_members(sid) and time.monotonic() - t0 < limit_s:
        time.sleep(0.02)
    return time.monotonic() - t0


def run_case(
    name: str,
    args: list,
    moment: tuple[str, str],
    sig: int,
    target: str = "rig",
    group: bool = False,
) -> Case:
    """moment: ("line", regex) or ("child", process name); target: "rig" or a child's name."""
    with tempfile.TemporaryDirectory() as d:
        run = RigRun([SMOKE, *args, "--out", Path(d) / "out"], cwd=d)
        try:
            kind, what = moment
            if kind == "line":
                run.wait_line(what, 120)
            else:
                run.wait_child(what, 120)
            pid = run.pid if target == "rig" else run.wait_child(target, 10)
            t_sig = time.monotonic()
            if target == "rig":
                run.signal(sig, group=group)
            else:
                os.kill(pid, sig)
            rc = run.wait(180)
            left = _until_gone(run.pid)
            return Case(
                name,
                rc,
                round(run.exit_t - t_sig, 3),
                round(run.last_line_to_exit_s(), 3),
                round(left, 3),
            )
        finally:
            run.kill()


CASES = [
    (
        "sigterm_before_connect_fast",
        ["--fast"],
        ("line", "sensor silent"),
        signal.SIGTERM,
        "rig",
        False,
    ),
    ("ctrl_c_group_while_connecting", [], ("child", "meha-sim"), signal.SIGINT, "rig", True),
    ("ctrl_c_group_mid_step", [], ("line", r"^\[1/3\] "), signal.SIGINT, "rig", True),
    ("kill_9_during_set_up", [], ("child", "meha-sim"), signal.SIGKILL, "rig", False),
    *[
        (
            f"{child}_{'killed' if sig == signal.SIGKILL else 'hung'}_mid_run",
            ["--rerun", "save"],
            ("line", r"^\[1/3\] "),
            sig,
            child,
            False,
        )
        for child in ("meha-sim", "meha-twin", "rerun-stream")
        for sig in (signal.SIGKILL, signal.SIGSTOP)
    ],
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=1)
    a = ap.parse_args()
    results = [asdict(run_case(*c)) for _ in range(a.repeat) for c in CASES]
    print(
        json.dumps(
            {
                "benchmark": "procs",
                "protocol": "smoke.yaml",
                "load_average_1min": os.getloadavg()[0],
                "cases": results,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
