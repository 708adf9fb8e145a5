"""`rig report` speed on a sweep_200Hz session (issue 29: target <= 5 s). Prints one JSON object.

    python benchmarks/report.py [--session PATH] [--old TREE] [--repeats 3]

- session: PATH, or recorded once here (`rig run sweep_200Hz.yaml --fast --rerun off`, with the
  live twin, as a user records it; 36 steps).
- For this tree and, with --old TREE (a checkout of older code, e.g. `git worktree add
  /tmp/old-report bbbeec2`), for that one too, run with PYTHONPATH=TREE (the child checks that
  it imports `rig` from TREE):
  - warm-up: one untimed report (it compiles that tree's model into the numba cache if needed);
  - wall_s: `python -m rig report SESSION --out TMP/report.html` in a subprocess, start to exit,
    median (and all) of --repeats runs, each with an EMPTY model-run cache ($RIG_MODEL_CACHE, a
    fresh directory per run): every model run is made;
  - warm_wall_s: the same with the cache the previous run filled (trees with a cache only):
    the report of a session whose operating points were all computed before;
  - cpu_s_all: CPU seconds of each run, the report's process and its workers (on a loaded
    machine wall seconds say more about the others than about the report);
  - breakdown_s: one more cold report made phase by phase in a child process, as the command
    does but one phase after another (the command assembles the measured side while the model
    runs): import (rig.offline.report), read (open the session, plan the runs, read the series
    and make the statistics: `plan_tasks` + `build_report`), model (the CLI's `_run_models`),
    figures (every fig_* call of the HTML, and the waveform overlays `build_report` draws),
    render (the HTML without its figures, the JSON, writing both); and cpu_s, the CPU seconds
    of each phase (this process and its reaped workers; figures and render together).
- the trees' runs are taken in turn (this, old, this, old, ...): a load that drifts meanwhile
  weighs on both alike;
- load: the 1-min load average before each cold run and before the breakdown (other engineers
  share the 2 cores).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TARGET_S = 5.0

CHILD = r"""
import json, sys, time, resource
def cpu():
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime
c = [cpu()]
def lap():
    now = cpu()
    d, c[0] = now - c[0], now
    return d
t0 = time.perf_counter()
import rig
from rig.offline import report as R
from rig.offline import report_html as H
from rig.cli import report as CLI
t_import = time.perf_counter() - t0
cpu_s = {"import": lap()}
fig_s = [0.0, 0.0]  # wall, CPU seconds of the figures wherever they are drawn
def timed(f):
    def g(*a, **k):
        t, c0 = time.perf_counter(), cpu()
        try:
            return f(*a, **k)
        finally:
            fig_s[0] += time.perf_counter() - t
            fig_s[1] += cpu() - c0
    return g
try:  # figures drawn together (on worker processes): time the drawing of them all
    from rig.offline import report_render as RRend
    RRend.render_all = timed(RRend.render_all)
except ImportError:  # figures drawn one by one as the HTML is written
    for name in [n for n in dir(H) if n.startswith("fig_")]:
        setattr(H, name, timed(getattr(H, name)))
try:  # the waveform figures drawn with the report's data, while the model runs
    from rig.offline import report_build as RB
    RB.draw_waveforms = timed(RB.draw_waveforms)
except AttributeError:
    pass
session, out = sys.argv[1], sys.argv[2]
opts = R.Options(steps=None, params_file=None, ablations=True)
t = time.perf_counter()
s = R.open_session(session)
plan = R.plan_tasks([s], opts)
t_plan = time.perf_counter() - t
cpu_s["read"] = lap()
t = time.perf_counter()
got = CLI._run_models(plan, None, None)
t_model = time.perf_counter() - t
cpu_s["model"] = lap()
t = time.perf_counter()
rep = R.build_report([s], plan, got[0], opts)
t_build = time.perf_counter() - t
fig_built = list(fig_s)  # drawn while the report's data were assembled
cpu_s["read"] += lap() - fig_built[1]
t = time.perf_counter()
R.write_report(rep, out)
t_write = time.perf_counter() - t
cpu_s["figures_and_render"] = lap() + fig_built[1]
s.close()
print(json.dumps({
    "rig_from": rig.__file__,
    "import": t_import,
    "read": t_plan + t_build - fig_built[0],
    "model": t_model,
    "figures": fig_s[0],
    "render": t_write - (fig_s[0] - fig_built[0]),
    "model_runs": len(plan.tasks),
    "cpu_s": cpu_s,
}))
"""


def _env(tree: Path, cache: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(tree)
    env["RIG_MODEL_CACHE"] = str(cache)
    env.setdefault("NUMBA_NUM_THREADS", "1")
    return env


def record(d: Path) -> Path:
    r = subprocess.run(
        [sys.executable, "-m", "rig", "run", "sweep_200Hz.yaml", "--fast", "--rerun", "off"]
        + ["--out", str(d)],
        capture_output=True,
        text=True,
        timeout=1800,
        cwd=REPO,
    )
    if r.returncode != 0:
        raise SystemExit(f"recording sweep_200Hz failed ({r.returncode}):\n{r.stderr[-2000:]}")
    (path,) = d.glob("*.h5")
    return path


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)  # every reaped descendant (pool workers too)
    return r.ru_utime + r.ru_stime


def one_report(tree: Path, session: Path, out: Path, cache: Path) -> tuple[float, float]:
    """(wall seconds, CPU seconds of the report and its worker processes)."""
    c0 = _children_cpu_s()
    t0 = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "rig", "report", str(session), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=1800,
        cwd=tree,
        env=_env(tree, cache),
    )
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"rig report ({tree}) exited {r.returncode}:\n{r.stderr[-2000:]}")
    return wall, _children_cpu_s() - c0


def breakdown(tree: Path, session: Path, out: Path, cache: Path) -> dict:
    r = subprocess.run(
        [sys.executable, "-c", CHILD, str(session), str(out)],
        capture_output=True,
        text=True,
        timeout=1800,
        cwd=tree,
        env=_env(tree, cache),
    )
    if r.returncode != 0:
        raise SystemExit(f"breakdown ({tree}) exited {r.returncode}:\n{r.stderr[-2000:]}")
    d = json.loads(r.stdout.strip().splitlines()[-1])
    if not str(d.pop("rig_from")).startswith(str(tree)):
        raise SystemExit(f"the breakdown child did not import rig from {tree}")
    return d


def bench_trees(trees: dict[str, Path], session: Path, d: Path, repeats: int) -> dict:
    """Each tree's figures; the trees' runs taken in turn (this, old, this, old, ...), so that a
    load that drifts while they run weighs on each alike."""
    for name, tree in trees.items():  # warm-up: each tree's numba cache compiled if needed
        (d / name).mkdir()
        one_report(tree, session, d / name / "warmup.html", d / name / "cache-warmup")
    runs: dict[str, dict[str, list[tuple[float, float]]]] = {
        n: {"": [], "warm_": []} for n in trees
    }
    loads: dict[str, list[float]] = {n: [] for n in trees}
    for k in range(repeats):
        for name, tree in trees.items():
            dd, cache = d / name, d / name / f"cache-{k}"
            loads[name].append(os.getloadavg()[0])
            runs[name][""].append(one_report(tree, session, dd / f"cold{k}.html", cache))
            if (tree / "rig" / "offline" / "report_cache.py").exists():
                runs[name]["warm_"].append(one_report(tree, session, dd / f"warm{k}.html", cache))
    out = {}
    for name, tree in trees.items():
        o: dict = {"tree": str(tree)}
        for key, got in runs[name].items():
            if got:
                walls = [w for w, _ in got]
                o[f"{key}wall_s"] = statistics.median(walls)
                o[f"{key}wall_s_all"] = walls
                o[f"{key}cpu_s_all"] = [c for _, c in got]
                o[f"{key}met"] = statistics.median(walls) <= TARGET_S
        loads[name].append(os.getloadavg()[0])
        o["breakdown_s"] = breakdown(tree, session, d / name / "parts.html", d / name / "cache-p")
        o["load_average_1min"] = loads[name]  # before each cold run, then before the breakdown
        out[name] = o
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, help="a recorded sweep_200Hz session (default: record)")
    ap.add_argument("--old", type=Path, help="a checkout of older code to time the same way")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    out: dict = {"cpu_count": os.cpu_count(), "target_s": TARGET_S}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        session = a.session or record(d / "session")
        out["session"] = {"path": str(session), "recorded_here": a.session is None}
        trees = {n: t.resolve() for n, t in (("this", REPO), ("old", a.old)) if t is not None}
        out.update(bench_trees(trees, session, d, a.repeats))
    if "old" in out:
        out["speedup_cold"] = out["old"]["wall_s"] / out["this"]["wall_s"]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
