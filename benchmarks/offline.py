"""Offline validation speed: `rig report` and `rig fit` on a recorded sweep_200Hz session. Prints
one JSON object.

    python benchmarks/offline.py [--session PATH] [--params lam_s,k_R] [--skip-report]

- session: PATH, or recorded once here with `rig run sweep_200Hz.yaml --fast --rerun off` into a
  temporary directory (36 steps; with the live twin, as a user records it).
- report: `rig report SESSION --out TMP/report.html` in a subprocess, wall seconds from start to
  exit (target < 60 s); {"error": ...} if the command is not there or fails.
- fit: the same fit three times: `--params` (default lam_s,k_R) from a start 5 % off the
  session's values (lam_s x 1.05, k_R x 0.95; the session's own values are the plant's, so the
  fit has a known way back), all steps, flows only, rtol 1e-4 (rig fit's defaults). Wall seconds
  of `rig.offline.fit.fit` alone (sessions loaded before) and its model evaluations, on
    one_in_process   Executor(workers=1): the model runs in this process (what `rig fit
                     --workers 1` does; no inter-process traffic at all),
    one_process_pool a pool of ONE worker process (the same traffic as two workers),
    two_processes    Executor(workers=2): two local worker processes (`rig fit --workers 2`).
  speedup = one_in_process / two_processes (the headline: what a user gains going from
  --workers 1 to 2; it includes the pool's overhead against none) and, apples to apples,
  speedup_pool = one_process_pool / two_processes. Target: >= 1.7.
  cpu_s: CPU seconds of this process and its worker processes over the timed fit (with other
  work on the machine, a ratio below 2 shows in cpu_s / wall_s < 2 of the two-process run).
  Warm-up: this process runs a model job before any pool exists (the pools fork from it, so the
  compiled kernel is inherited), and each pool runs 4 warm-up jobs before its timed fit.
The machine's load average is reported too: other processes share its two cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
START_FACTORS = {"lam_s": 1.05, "k_R": 0.95}


def record(out_dir: Path) -> tuple[Path, float]:
    t0 = time.perf_counter()
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "rig",
            "run",
            "sweep_200Hz.yaml",
            "--fast",
            "--rerun",
            "off",
            "--out",
            str(out_dir),
        ],
        capture_output=True,
        text=True,
        timeout=1800,
        cwd=REPO,
    )
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"recording sweep_200Hz failed ({r.returncode}):\n{r.stderr[-2000:]}")
    (path,) = out_dir.glob("*.h5")
    return path, wall


def time_report(session: Path, out_dir: Path) -> dict:
    out = out_dir / "report.html"
    cmd = [sys.executable, "-m", "rig", "report", str(session), "--out", str(out)]
    t0 = time.perf_counter()
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, cwd=REPO)
    except subprocess.TimeoutExpired:
        return {"error": "rig report did not finish in 1800 s"}
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        msg = (r.stderr or r.stdout).strip().splitlines()
        if "No such command 'report'" in r.stderr:
            return {"error": "rig report not available"}
        return {
            "error": f"rig report exited {r.returncode}: {msg[-1] if msg else ''}",
            "wall_s": wall,
        }
    return {
        "wall_s": wall,
        "target_s": 60.0,
        "met": wall < 60.0,
        "html_bytes": out.stat().st_size if out.exists() else None,
        "command": "rig report SESSION --out report.html",
    }


def one_process_pool():
    """An Executor whose map runs on a pool of ONE local process (rig.offline.executor.Executor runs
    workers=1 in-process); only for this benchmark's apples-to-apples ratio."""
    from rig.offline.executor import Executor

    ex = Executor(workers=1)
    ex._pool = ProcessPoolExecutor(max_workers=1)
    return ex


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process and of its reaped children."""
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def warm_up(ex, n: int = 4) -> None:
    from model import Conditions, load_params
    from rig.offline.fit import FitJob, run_fit_job
    from rig.offline.executor import Job

    p = load_params()
    ex.map(
        run_fit_job,
        [FitJob(Job(p, Conditions(frequency_hz=200 + k))) for k in range(n)],
        desc="warm-up",
    )


def time_fit(session: Path, names: list[str]) -> dict:
    from rig.offline.fit import FitOptions, fit
    from rig.offline.fit_data import load_sessions
    from rig.offline.executor import Executor

    data = load_sessions([session])
    start = data.params.replace(
        **{n: getattr(data.params, n) * START_FACTORS.get(n, 1.05) for n in names}
    )
    data = dataclasses.replace(data, params=start)
    with Executor(workers=1) as ex:  # compile / load the numba cache here
        warm_up(ex)
    runs, results = {}, {}
    makers = {
        "one_in_process": lambda: Executor(workers=1),
        "one_process_pool": one_process_pool,
        "two_processes": lambda: Executor(workers=2),
    }
    for key, make in makers.items():
        with make() as ex:
            warm_up(ex)
            c0 = _cpu_s()
            t0 = time.perf_counter()
            r = fit(data, names, ex, FitOptions())
            wall = time.perf_counter() - t0
        cpu = _cpu_s() - c0  # children's CPU counts once they are reaped (pool closed)
        results[key] = r
        runs[key] = {
            "wall_s": wall,
            "cpu_s": cpu,
            "load_average_1min_after": os.getloadavg()[0],
            "model_evaluations": r.model_evaluations,
            "residual_evaluations": r.residual_evaluations,
            "jacobian_evaluations": r.jacobian_evaluations,
            "ms_per_model_evaluation": 1e3 * wall / r.model_evaluations,
        }
    r = results["two_processes"]
    same = all(x == r for x in results.values())
    return {
        "session_steps": len(data.steps),
        "params": names,
        "start": {p.name: p.start for p in r.parameters},
        "fitted": {p.name: p.fitted for p in r.parameters},
        "std_error": {p.name: p.std_error for p in r.parameters},
        "units": {p.name: p.unit for p in r.parameters},
        "session_values": {n: getattr(start, n) / START_FACTORS.get(n, 1.05) for n in names},
        "rms_flow_residual_lpm": {"before": r.rms_before_lpm, "after": r.rms_after_lpm},
        "converged": r.success,
        "identical_results_on_all_three": same,
        "runs": runs,
        "speedup": runs["one_in_process"]["wall_s"] / runs["two_processes"]["wall_s"],
        "speedup_pool": runs["one_process_pool"]["wall_s"] / runs["two_processes"]["wall_s"],
        "target_speedup": 1.7,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, help="a recorded sweep_200Hz session (default: record)")
    ap.add_argument("--params", default="lam_s,k_R", help="parameters to fit")
    ap.add_argument("--skip-report", action="store_true")
    a = ap.parse_args()
    out: dict = {"cpu_count": os.cpu_count(), "load_average_start": os.getloadavg()}
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        if a.session:
            session = a.session
            out["session"] = {"path": str(session), "recorded": False}
        else:
            session, wall = record(d / "s")
            out["session"] = {
                "path": "recorded here (sweep_200Hz, --fast, twin on)",
                "record_wall_s": wall,
            }
        if not a.skip_report:
            out["report"] = time_report(session, d)
        out["fit"] = time_fit(session, [n.strip() for n in a.params.split(",") if n.strip()])
    out["load_average_end"] = os.getloadavg()
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
