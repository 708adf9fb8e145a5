"""The default main job's CPU per second of rig time. Prints one JSON object.

    python benchmarks/main_job.py [--protocol sweep_200Hz.yaml] [--repeats 2] [--old TREE] [--busy N]

Runs README's first command after the install, `rig run PROTOCOL` (the paced clock, the twin,
the stream saved beside the session: everything a user gets by default), as `python -m rig run
PROTOCOL --out TMP` in a subprocess, and measures the CPU of the whole process tree it starts
(getrusage of the reaped children: every descendant's CPU, the processes that ended early
too) and, sampled from /proc every 0.2 s, per process name (comm). Per run:

- cpu_s, wall_s: the command from start to exit (interpreter start, imports, commissioning,
  the steps, the clean-up);
- rig_time_s: the rig time the session covers (the first step's start to the last's end, from
  the session's summary); cpu_per_rig_s = cpu_s / rig_time_s (the issue's "cores per second
  of rig time", fixed costs included);
- running_cpu_per_rig_s: from the first step's completion line on the terminal to the exit,
  CPU over the rig time of the steps after the first (a run's running cost, its start apart;
  the clean-up is counted in it, so it errs high);
- paced_factor: rig time / wall time over the same span.

The first run fills the model-run cache (the stroke plan, U_model): repeats after it are what
a user's second run costs; both are printed. `--old TREE` runs a second checkout's code the
same way in turn (PYTHONPATH=TREE), for a ratio in one sitting. `--busy N`: N CPU-bound
processes beside it. The machine's load average is printed with every run.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import re
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

TICK = os.sysconf("SC_CLK_TCK")


def _burn(stop) -> None:
    """One CPU-bound process (another user's job), until `stop` is set."""
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x += 1


def _tree(root: int) -> dict[int, tuple[str, float]]:
    """Every live descendant of root (and root): pid -> (comm, CPU s)."""
    parent: dict[int, int] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                f = open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            parent[int(d)] = int(f[1])
    want = {root}
    grew = True
    while grew:
        grew = False
        for p, pp in parent.items():
            if pp in want and p not in want:
                want.add(p)
                grew = True
    out = {}
    for p in want:
        try:
            comm = open(f"/proc/{p}/comm").read().strip()
            f = open(f"/proc/{p}/stat").read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[p] = (comm, (int(f[11]) + int(f[12])) / TICK)
    return out


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def one_run(protocol: str, tree: str | None) -> dict:
    out = tempfile.mkdtemp(prefix="main-job-")
    env = dict(os.environ, PYTHONUNBUFFERED="1")  # each line as it is printed
    if tree:
        env["PYTHONPATH"] = tree
    if Path(protocol).exists():  # (a path; a bare name is looked up by `rig run` itself)
        protocol = str(Path(protocol).resolve())
    cmd = [sys.executable, "-m", "rig", "run", protocol, "--out", out]
    seen: dict[int, tuple[str, float]] = {}
    first_step: list[float] = []  # tree CPU and wall when the first step's line came
    c0, t0 = _children_cpu_s(), time.perf_counter()
    # run in the output folder: `python -m` puts the working directory first on the path, so a
    # checkout's own rig would shadow PYTHONPATH's (an `--old` run from a worktree ran the new code)
    p = subprocess.Popen(
        cmd,
        cwd=out,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    lines: list[str] = []

    def read() -> None:
        assert p.stdout is not None
        for raw in p.stdout:
            line = raw.decode(errors="replace").rstrip().rsplit("\r", 1)[-1]  # past a progress bar
            lines.append(line)
            if not first_step and re.match(r"\[\s*1/\d+\] ", line):  # "[ 1/36] ..."
                first_step.extend((sum(c for _, c in _tree(p.pid).values()), time.perf_counter()))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    while p.poll() is None:
        seen.update(_tree(p.pid))
        time.sleep(0.2)
    reader.join(5)
    wall = time.perf_counter() - t0
    cpu = _children_cpu_s() - c0
    load = os.getloadavg()[0]
    by: dict[str, float] = {}
    for comm, c in seen.values():
        by[comm] = round(by.get(comm, 0.0) + c, 2)
    res: dict[str, object] = {
        "exit_code": p.returncode,
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
        "cpu_s_by_process_sampled": dict(sorted(by.items(), key=lambda kv: -kv[1])),
        "load_average_1min_at_end": load,
        "last_lines": lines[-3:],
    }
    sessions = sorted(Path(out).glob("*.h5"))
    if sessions:
        import rig.session as S

        with S.open(sessions[-1]) as s:
            summ = s.summary
        t_start, t_end = float(summ["t_start_s"].min()), float(summ["t_end_s"].max())
        rig_s = t_end - t_start
        res["rig_time_s"] = round(rig_s, 2)
        res["cpu_per_rig_s"] = round(cpu / rig_s, 3)
        if first_step and len(summ) > 1:
            after = t_end - float(summ["t_end_s"].iloc[0])
            res["running_cpu_per_rig_s"] = round((cpu - first_step[0]) / after, 3)
            res["paced_factor"] = round(after / (t0 + wall - first_step[1]), 3)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--protocol", default="sweep_200Hz.yaml")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--old", default=None, help="a second checkout, run the same way in turn")
    ap.add_argument("--busy", type=int, default=0, help="CPU-bound processes beside the runs")
    a = ap.parse_args()
    stop = mp.Event()
    hogs = [mp.Process(target=_burn, args=(stop,), daemon=True) for _ in range(a.busy)]
    for h in hogs:
        h.start()
    trees = {"this": None} | ({"old": a.old} if a.old else {})
    runs: dict[str, list[dict]] = {k: [] for k in trees}
    try:
        for _ in range(a.repeats):
            for name, tree in trees.items():
                runs[name].append(one_run(a.protocol, tree))
    finally:
        stop.set()
        for h in hogs:
            h.join(2)
    result: dict[str, object] = {"protocol": a.protocol, "busy_processes": a.busy, "runs": runs}
    for name, rs in runs.items():
        ok = [r for r in rs if "cpu_per_rig_s" in r]
        if ok:
            result[f"{name}_cpu_per_rig_s"] = [r["cpu_per_rig_s"] for r in ok]
            result[f"{name}_running_cpu_per_rig_s"] = [r.get("running_cpu_per_rig_s") for r in ok]
    print(json.dumps(result))


if __name__ == "__main__":
    main()
