"""The test suite's wall time, quiet or beside CPU-bound processes. Prints one JSON object.

    python benchmarks/suite.py [--busy N] [--lane all|fast] [--log FILE] [-- extra pytest arguments]

Runs README's test command (`pytest -q`, or the fast lane `pytest -q -m "not system"`) in this
checkout with N processes beside it that only spin (`--busy 2`: the "two CPU-bound processes"
of issues 27 and 29; each in a session of its own, as another user's job would be, at nice 0),
and reports the wall seconds, pytest's own summary line (passed / failed counts), the load
average before and after, and the CPU seconds the suite's processes used (children of this
process, the workers and every `rig` they started, less the spinners'). The spinners are stopped however this ends.

`--by-process`: where the suite's CPU goes. Every Python process the suite starts (workers,
`rig` subprocesses, the simulated bench, twin and stream processes, any helper interpreter) logs
its own CPU seconds (all its threads) as it exits, through a `sitecustomize` put first on
PYTHONPATH; printed summed by kind (the process's name, or `rig <command>`, or `pytest worker`)
with counts, the ten tests whose child processes took the most, and the share of the suite's
CPU the log accounts for (a process killed by a signal, or one whose test replaced PYTHONPATH,
is not in it; one that ends by os._exit is).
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

#: logs this interpreter's CPU at exit (--by-process); PYTEST_CURRENT_TEST is the test that
#: started it (inherited from the worker's environment)
SITECUSTOMIZE = """
import atexit, json, os, sys, time
_t0 = time.monotonic()
_test = os.environ.get("PYTEST_CURRENT_TEST", "").rsplit(" ", 1)[0]
def _log():
    try:
        comm = open("/proc/self/comm").read().strip()
    except OSError:
        comm = "?"
    rec = {"pid": os.getpid(), "comm": comm, "argv": sys.argv[:4], "test": _test,
           "cpu_s": time.process_time(), "wall_s": time.monotonic() - _t0,
           "worker": bool(os.environ.get("PYTEST_XDIST_WORKER")) and not _test}
    fd = os.open(os.environ["MEHA_PROC_LOG"], os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)
    os.write(fd, (json.dumps(rec) + "\\n").encode())
    os.close(fd)
_done = []
def _once():
    if not _done:
        _done.append(1)
        _log()
atexit.register(_once)
_real_exit = os._exit
def _exit(code):  # the simulated bench's process ends by os._exit: no atexit there
    try:
        _once()
    finally:
        _real_exit(code)
os._exit = _exit
"""


def _kind(rec: dict) -> str:
    argv = [str(a) for a in rec["argv"]]
    if rec.get("worker") and "pytest" not in " ".join(argv[:1]):
        return "pytest worker"
    if argv and argv[0].endswith(("/rig", "rig/__main__.py")):  # `rig ...`, `python -m rig ...`
        sub = next((a for a in argv[1:] if not a.startswith("-")), "")
        return f"rig {sub}".strip()
    if rec["comm"] not in ("python", "python3", "?"):
        return rec["comm"]
    return " ".join(a.rsplit("/", 1)[-1] for a in argv[:2])[:40]


def _by_process(log: Path, total: float) -> dict[str, object]:
    recs = [json.loads(ln) for ln in log.read_text().splitlines() if ln.strip()]
    kinds: dict[str, list[float]] = {}
    tests: dict[str, float] = {}
    for r in recs:
        k = kinds.setdefault(_kind(r), [0, 0.0])
        k[0] += 1
        k[1] += r["cpu_s"]
        if r["test"]:
            tests[r["test"]] = tests.get(r["test"], 0.0) + r["cpu_s"]
    logged = sum(r["cpu_s"] for r in recs)
    return {
        "processes": len(recs),
        "cpu_s_logged": round(logged, 1),
        "share_of_suite_cpu": round(logged / total, 3) if total else None,
        "by_kind": {
            k: {"count": int(n), "cpu_s": round(c, 1)}
            for k, (n, c) in sorted(kinds.items(), key=lambda kv: -kv[1][1])
        },
        "tests_children_cpu_s": {
            t: round(c, 1) for t, c in sorted(tests.items(), key=lambda kv: -kv[1])[:10]
        },
    }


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
    ap.add_argument("--by-process", action="store_true", help="where the CPU goes (above)")
    ap.add_argument("pytest_args", nargs="*", help="more pytest arguments (after --)")
    a = ap.parse_args()
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider"]
    if a.lane == "fast":
        cmd += ["-m", "not system"]
    cmd += a.pytest_args
    env = dict(os.environ)
    proc_log = None
    if a.by_process:
        import tempfile

        site = Path(tempfile.mkdtemp(prefix="suite-site-"))
        (site / "sitecustomize.py").write_text(SITECUSTOMIZE)
        proc_log = site / "processes.jsonl"
        env["MEHA_PROC_LOG"] = str(proc_log)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(site), env.get("PYTHONPATH")]))
    spin = _spinners(a.busy)
    load0 = os.getloadavg()
    t0 = time.monotonic()
    try:
        res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, env=env)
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
    cpu_suite = round(ru.ru_utime + ru.ru_stime - spin_cpu, 1)
    extra = {"by_process": _by_process(proc_log, cpu_suite)} if proc_log else {}
    print(
        json.dumps(
            extra
            | {
                "benchmark": "suite",
                "lane": a.lane,
                "busy_processes": a.busy,
                "command": " ".join(cmd[1:]),
                "wall_s": round(wall, 1),
                "exit_code": res.returncode,
                "summary": _summary(res.stdout),
                "failed": failed,
                "cpu_s_suite": cpu_suite,
                "cpu_s_busy": round(spin_cpu, 1),
                "load_before": [round(x, 2) for x in load0],
                "load_after": [round(x, 2) for x in os.getloadavg()],
                "cpu_count": os.cpu_count(),
            }
        )
    )


if __name__ == "__main__":
    main()
