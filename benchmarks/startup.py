"""A `rig run`'s fixed costs, phase by phase: its start (to the first step) and its end. One JSON object.

    python benchmarks/startup.py [--protocol smoke.yaml] [--clocks wall,paced] [--repeats 2]
                                 [--old TREE] [--warmup 1]

Runs `python -m rig run PROTOCOL --clock CLOCK --out TMP` (the built-in simulated rig, the twin and
the stream saved beside the session: a user's defaults) with `RIG_TIMINGS=1`, which makes the
command trace its phases on stderr (drivers/core/timings.py: `timing <phase> <t_s> <cpu_s>`). Each
line the command prints is stamped here as it arrives, with the CPU of the whole process tree at
that moment (every live descendant's utime+stime and that of the children it has reaped, read
from /proc): a phase's CPU is the tree's between its two ends, the simulated bench, the twin and
the stream included. Phases (wall and CPU, seconds):

- first_output: the command's start to its first printed line (the interpreter, imports, the
  protocol's and the rig file's checks);
- bench_up: connect's start to the simulated bench's process ready (wall clock only);
- connect: from there to the rig connected (the CAN master, the serial instruments, identities);
- live_up: the rig connected to the session open and the twin and stream ready;
- commissioning: the drive-off checks and the probe;
- steps: the first step's start to the last's end;
- cleanup: the safe state, the last step closed, the twin and stream closed, the session closed
  (compaction), the rig closed;
- exit: the command's last line to its exit.

A code without the trace (`--old` a tree from before it) is timed from its printed lines only:
first_output, `connected` (connect: bench_up with it), the `commissioning:` line (live_up with
commissioning), the first and last step lines, `safe state:` (cleanup) and the exit: the same
spans summed where the trace is finer (`coarse` in each run, for both codes).

`--old TREE` runs a second checkout's code (PYTHONPATH=TREE) in turn with this one (old, new,
old, new); `--warmup` runs of each, not counted, first (a tree's first run compiles the model
into its own cache). Then `--serves` runs of `rig sim serve --json` each, in turn: to its
JSON line (the bench up) and from a SIGTERM to its exit. The machine's load average is printed
with every run.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TICK = os.sysconf("SC_CLK_TCK")
HERE = Path(__file__).resolve().parents[1]

#: fine phases: (name, from mark, to mark)
FINE = (
    ("first_output", "start", "first_output"),
    ("bench_up", "connect", "bench_up"),
    ("connect", "bench_up", "connected"),
    ("live_up", "connected", "live_ready"),
    ("commissioning", "commissioning", "commissioned"),
    ("steps", "steps", "steps_done"),
    ("cleanup", "cleanup", "cleanup_done"),
    ("exit", "last_printed", "exit"),
    ("start_to_steps", "start", "steps"),  # the fixed cost before the first step, all of it
    ("steps_done_to_exit", "steps_done", "exit"),  # ... and after the last
)
#: coarse phases from printed lines, for any code
COARSE = (
    ("first_output", "start", "first_output"),
    ("connect", "first_output", "line_connected"),
    ("live_and_commissioning", "line_connected", "line_commissioning"),
    ("to_first_step_line", "line_commissioning", "line_first_step"),
    ("steps_lines", "line_first_step", "line_last_step"),
    ("cleanup_lines", "line_last_step", "line_safe_state"),
    ("exit", "last_printed", "exit"),
    ("start_to_first_step_line", "start", "line_first_step"),
    ("last_step_line_to_exit", "line_last_step", "exit"),
)


def loadavg() -> str:
    return " ".join(open("/proc/loadavg").read().split()[:3])


def tree_cpu(root: int) -> float:
    """CPU seconds of root and every live descendant, with what each has reaped."""
    parent: dict[int, int] = {}
    cpu: dict[int, float] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            f = open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parent[int(d)] = int(f[1])
        cpu[int(d)] = sum(int(x) for x in f[11:15]) / TICK
    want, grew = {root}, True
    while grew:
        grew = False
        for p, pp in parent.items():
            if pp in want and p not in want:
                want.add(p)
                grew = True
    return sum(cpu.get(p, 0.0) for p in want)


def _line_marks(line: str, marks: dict[str, float], t: float) -> None:
    """The printed-line marks a line sets (the first occurrence each; the last step's: its last)."""
    if "first_output" not in marks:
        marks["first_output"] = t
    if line.startswith("connected in "):
        marks.setdefault("line_connected", t)
    if line.startswith("commissioning: "):
        marks.setdefault("line_commissioning", t)
    m = re.match(r"\[(\d+)/(\d+)\]", line)
    if m:
        marks.setdefault("line_first_step", t)
        marks["line_last_step"] = t
    if line.startswith("safe state: "):
        marks.setdefault("line_safe_state", t)
    marks["last_printed"] = t


def run_once(tree: str | None, protocol: str, clock: str) -> dict:
    """One `rig run`: its marks (wall, tree CPU), its phases, its exit code and load."""
    env = {**os.environ, "RIG_TIMINGS": "1", "PYTHONDONTWRITEBYTECODE": "1"}
    if tree:
        env["PYTHONPATH"] = tree + os.pathsep + env.get("PYTHONPATH", "")
    load0 = loadavg()
    with tempfile.TemporaryDirectory(prefix="startup-") as tmp:
        cmd = [sys.executable, "-m", "rig", "run", protocol, "--clock", clock, "--out", tmp]
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.monotonic()
        p = subprocess.Popen(
            cmd, cwd=tmp, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        marks: dict[str, float] = {"start": t0}
        cpus: dict[str, float] = {"start": 0.0}
        lines: list[str] = []
        assert p.stdout is not None
        for line in p.stdout:
            t = time.monotonic()
            c = tree_cpu(p.pid)
            if line.startswith("timing "):
                _, phase, t_s, _cpu = line.split()
                marks.setdefault(phase, float(t_s))
                cpus.setdefault(phase, c)
                continue
            lines.append(line.rstrip("\n"))
            before = set(marks)
            _line_marks(line, marks, t)
            for k in set(marks) - before | {"last_printed"}:
                cpus[k] = c
        rc = p.wait()
        marks["exit"] = time.monotonic()
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)
    cpus["exit"] = cpu
    return {
        "code": tree or "this tree",
        "clock": clock,
        "exit_code": rc,
        "load_before": load0,
        "load_after": loadavg(),
        "wall_s": round(marks["exit"] - t0, 3),
        "cpu_s": round(cpu, 3),
        "phases": _phases(FINE, marks, cpus),
        "coarse": _phases(COARSE, marks, cpus),
        "tail": lines[-2:],
    }


def serve_once(tree: str | None) -> dict:
    """`rig sim serve --json`: to its JSON line (the bench up), then SIGTERM to its exit."""
    import signal

    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    if tree:
        env["PYTHONPATH"] = tree + os.pathsep + env.get("PYTHONPATH", "")
    load0 = loadavg()
    with tempfile.TemporaryDirectory(prefix="startup-serve-") as tmp:
        cmd = [sys.executable, "-m", "rig", "sim", "serve", "--json", "--state", f"{tmp}/s.json"]
        t0 = time.monotonic()
        p = subprocess.Popen(
            cmd, cwd=tmp, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
        )
        assert p.stdout is not None
        p.stdout.readline()
        t1 = time.monotonic()
        time.sleep(1.0)
        t2 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        rc = p.wait()
        t3 = time.monotonic()
    return {
        "code": tree or "this tree",
        "exit_code": rc,
        "load_before": load0,
        "up_s": round(t1 - t0, 3),
        "sigterm_to_exit_s": round(t3 - t2, 3),
    }


def _phases(spec, marks: dict[str, float], cpus: dict[str, float]) -> dict[str, dict]:
    out = {}
    for name, a, b in spec:
        if a == "bench_up" and a not in marks:  # an inline bench (paced): connect from its start
            a = "connect"
        if a in marks and b in marks:
            out[name] = {
                "wall_s": round(marks[b] - marks[a], 3),
                "cpu_s": round(cpus[b] - cpus[a], 3),
            }
    return out


def _median(runs: list[dict], key: str) -> dict[str, dict]:
    names = {n for r in runs for n in r[key]}
    return {
        n: {
            f: round(statistics.median(r[key][n][f] for r in runs if n in r[key]), 3)
            for f in ("wall_s", "cpu_s")
        }
        for n in sorted(names)
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--protocol", default="smoke.yaml")
    ap.add_argument("--clocks", default="wall,paced")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--old", default=None, metavar="TREE")
    ap.add_argument("--serves", type=int, default=2, help="`rig sim serve` runs of each code")
    a = ap.parse_args()
    codes = ([a.old] if a.old else []) + [None]
    clocks = a.clocks.split(",")
    for _ in range(a.warmup):
        for code in codes:
            run_once(code, a.protocol, clocks[0])
    runs = []
    for _ in range(a.repeats):
        for clock in clocks:
            for code in codes:
                r = run_once(code, a.protocol, clock)
                print(json.dumps(r), file=sys.stderr)
                runs.append(r)
    serves = [serve_once(code) for _ in range(a.serves) for code in codes]
    for r in serves:
        print(json.dumps(r), file=sys.stderr)
    summary = {
        f"{code or 'this tree'} {clock}": {
            "phases": _median(
                [r for r in runs if r["code"] == (code or "this tree") and r["clock"] == clock],
                "phases",
            ),
            "coarse": _median(
                [r for r in runs if r["code"] == (code or "this tree") and r["clock"] == clock],
                "coarse",
            ),
        }
        for code in codes
        for clock in clocks
    }
    out = {"protocol": a.protocol, "runs": runs, "median": summary, "serve": serves}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
