"""The model's first compile, cold and warm (the CLI, model.warm_up). Prints one JSON object.

    python benchmarks/compile.py [--cold 2] [--warm 3]

Cold = an empty numba cache (NUMBA_CACHE_DIR = a fresh temporary directory per run), as on a
machine that never ran the model; warm = the same cache on the next run.

- cli_model_point_cold_s / _warm_s: wall time of `rig model point --json` (the whole process:
  Python start, imports, compile or cache load, the 0.26 s operating point), each run;
- warm_up_cold / warm_up_warm: model.warm_up() in a fresh process: total and per function
  (seconds, and whether it was compiled or loaded from the cache);
- is_compiled_s: model.is_compiled() in a fresh process after `import model` (the query reads the
  cache index only), on the cold and on the warm cache;
- two_cold_processes_s: two processes warming up at once on one empty cache (the rig's simulated
  bench and its twin on a fresh machine, if nothing compiled before them): the later one's wall.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

WARM_UP = r"""
import json, time
t0 = time.perf_counter()
import model
t1 = time.perf_counter()
ready = model.is_compiled()
t2 = time.perf_counter()
steps = []
def note(p):
    if p.done:
        steps.append([p.name, p.source, round(p.entry_s, 3)])
w = model.warm_up(note)
print(json.dumps({"import_s": t1 - t0, "is_compiled": ready, "is_compiled_s": t2 - t1,
                  "warm_up_s": w.elapsed_s, "functions": steps}))
"""


def _env(cache: str) -> dict[str, str]:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in [env.get("PYTHONPATH")] if p])
    env.pop("NUMBA_DISABLE_JIT", None)
    return env


def cli_point(cache: str) -> float:
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "rig", "model", "point", "--json"],
        env=_env(cache),
        check=True,
        capture_output=True,
        timeout=900,
        cwd=ROOT,
    )
    return time.perf_counter() - t0


def warm_up(cache: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", WARM_UP],
        env=_env(cache),
        check=True,
        capture_output=True,
        text=True,
        timeout=900,
        cwd=ROOT,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def two_at_once(cache: str) -> float:
    t0 = time.perf_counter()
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", WARM_UP],
            env=_env(cache),
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        for _ in range(2)
    ]
    for p in procs:
        _, err = p.communicate(timeout=900)
        if p.returncode:
            raise RuntimeError(err.decode())
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cold", type=int, default=2, help="cold runs of each kind")
    ap.add_argument("--warm", type=int, default=3, help="warm runs of each kind")
    a = ap.parse_args()
    cold_cli: list[float] = []
    warm_cli: list[float] = []
    cold_wu: list[dict] = []
    warm_wu: list[dict] = []
    pairs: list[float] = []
    with tempfile.TemporaryDirectory(prefix="meha-compile-bench-") as tmp:
        for k in range(a.cold):
            cache = str(Path(tmp) / f"cli{k}")
            cold_cli.append(cli_point(cache))
            warm_cli.extend(cli_point(cache) for _ in range(a.warm))
            cache = str(Path(tmp) / f"wu{k}")
            cold_wu.append(warm_up(cache))
            warm_wu.extend(warm_up(cache) for _ in range(a.warm))
            pairs.append(two_at_once(str(Path(tmp) / f"pair{k}")))
    import numba

    print(
        json.dumps(
            {
                "cpus": os.cpu_count(),
                "load_avg_1min": os.getloadavg()[0],
                "numba": numba.__version__,
                "cli_model_point_cold_s": cold_cli,
                "cli_model_point_warm_s": warm_cli,
                "cli_model_point_warm_median_s": statistics.median(warm_cli),
                "warm_up_cold": cold_wu,
                "warm_up_warm_s": [w["warm_up_s"] for w in warm_wu],
                "warm_up_warm_sources": sorted({f[1] for w in warm_wu for f in w["functions"]}),
                "is_compiled_cold": [w["is_compiled"] for w in cold_wu],
                "is_compiled_warm": [w["is_compiled"] for w in warm_wu],
                "is_compiled_s": [w["is_compiled_s"] for w in cold_wu + warm_wu],
                "two_cold_processes_s": pairs,
                "targets": {"cli_model_point_cold_s": 30.0, "cli_model_point_warm_s": 3.0},
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
