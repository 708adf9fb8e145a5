"""Runner speed on the built-in simulated rig. Prints one JSON object.

    python benchmarks/runner.py [--repeats 2] [--protocol sweep_200Hz.yaml] [--skip-fast] [--skip-real-time]

- real_time: a REAL-TIME run of a small protocol (4 steps x (0.6 s settle, of which the first
  0.1 s is the drive ramp, + 1 s measure) = 6.4 s of rig time), or of --protocol, on the
  simulated rig (no twin, no stream), median of the repeats. A step's planned time is its
  settle + measure (the ramp runs inside the settle), so the planned time is the protocol's total
  settle + measure time, and the overhead ratio is wall time / that (target <= 1.05), given
  three ways:
    steps_ratio        the steps alone (first step begun .. last measurement done)
    run_ratio          the whole Runner.run(): session set-up, initial safe state, start of
                       acquisition, the steps, final safe state, session and rig closed
    with_connect_ratio the same plus Rig.open (building the simulation, connecting)
  run_ratio_to_settle_measure is issue 4's target read literally (wall time of the whole run /
  the protocol's total settle + measure time): the same as run_ratio now that the ramps are part
  of the settle, printed on its own with its per-run values (runs[].run_ratio) so that it can be
  checked directly. Also: the set-up, cleanup and connect seconds on their own.
- fast_sweep_200Hz: `rig run protocols/sweep_200Hz.yaml --fast` in a subprocess
  (`python -m rig.cli.run`, the same command), wall seconds from start to exit (target < 60 s),
  with the session's status and the rig time it covered.
The machine's load average is reported too: other processes share its two cores.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

SMALL = textwrap.dedent("""\
    name: bench_rt
    description: "runner overhead: 4 steps x (0.6 s settle with a 0.1 s ramp in it + 1 s measure)"
    limits: {max_pressure_mpa: 4.0, max_coil_current_a: 5.0, max_vpp_v: 8.0,
             min_frequency_hz: 1.0, max_frequency_hz: 450.0, max_load_kg: 18.0}
    defaults: {frequency_hz: 200, accumulator_mpa: 0.4, settle_s: 0.6, measure_s: 1.0,
               ramp_s: 0.1}
    sweeps:
      - axis: vpp_v
        values: [3, 4, 5, 6]
    """)


def real_time(repeats: int, protocol: str | None = None) -> dict:
    from drivers.bench.rig import Rig
    from rig.protocol import load as P
    from rig.run import runner as R

    runs = []
    with tempfile.TemporaryDirectory() as d:
        plan = P.load(protocol) if protocol else P.parse(SMALL, Path(d) / "bench_rt.yaml")
        for _ in range(repeats):
            w0 = time.monotonic()
            rig = Rig.open(None, fast=False)
            connect = time.monotonic() - w0
            out = R.Runner(plan, rig, out_dir=d, progress=False, echo=lambda s: None).run()
            runs.append(
                {
                    "status": out.status,
                    "reason": out.reason,
                    "connect_s": connect,
                    "setup_s": out.wall_setup_s,
                    "steps_s": out.wall_steps_s,
                    "cleanup_s": out.wall_cleanup_s,
                    "run_s": out.wall_total_s,
                    "rig_steps_s": out.rig_steps_s,
                }
            )
    total = plan.total_s
    settle_measure = math.fsum(st.settle_s + st.measure_s for st in plan.steps)
    for r in runs:
        r["run_ratio"] = r["run_s"] / settle_measure
        r["steps_ratio"] = r["steps_s"] / settle_measure
    ok = [r for r in runs if r["status"] == "completed"]
    med = (lambda k: statistics.median(r[k] for r in ok)) if ok else (lambda k: float("nan"))
    res = {
        "protocol": protocol or "4 steps x (0.6 s settle with a 0.1 s ramp in it + 1 s measure)",
        "settle_measure_s": settle_measure,
        "ramps_in_settle_s": plan.ramp_s,
        "run_ratio_to_settle_measure": med("run_s") / settle_measure,
        "run_ratio_to_settle_measure_range": (
            [min(r["run_ratio"] for r in ok), max(r["run_ratio"] for r in ok)] if ok else []
        ),
        "planned_s": total,
        "repeats": repeats,
        "completed": len(ok),
        "steps_ratio": med("steps_s") / total,
        "run_ratio": med("run_s") / total,
        "with_connect_ratio": (med("connect_s") + med("run_s")) / total,
        "rig_time_ratio": med("rig_steps_s") / total,
        "setup_s": med("setup_s"),
        "cleanup_s": med("cleanup_s"),
        "connect_s": med("connect_s"),
        "target_ratio": 1.05,
        "runs": runs,
    }
    res["steps_ratio_ok"] = res["steps_ratio"] <= 1.05
    res["run_ratio_ok"] = res["run_ratio"] <= 1.05
    res["run_ratio_to_settle_measure_ok"] = res["run_ratio_to_settle_measure"] <= 1.05
    return res


def fast_sweep() -> dict:
    from rig import session as S

    with tempfile.TemporaryDirectory() as d:
        w0 = time.monotonic()
        p = subprocess.run(
            [
                sys.executable,
                "-m",
                "rig.cli.run",
                str(REPO / "protocols" / "sweep_200Hz.yaml"),
                "--fast",
                "--out",
                d,
            ],
            capture_output=True,
            text=True,
            cwd=d,
            timeout=600,
        )
        wall = time.monotonic() - w0
        files = sorted(Path(d).glob("*.h5"))
        status, steps, rig_s = "no session", 0, float("nan")
        if files:
            with S.open(files[0]) as s:
                status, steps = s.status, s.steps_done
                summ = s.summary
                if len(summ):
                    rig_s = float(summ["t_end_s"].max() - summ["t_start_s"].min())
    return {
        "command": "rig run protocols/sweep_200Hz.yaml --fast",
        "wall_s": wall,
        "exit_code": p.returncode,
        "status": status,
        "steps_done": steps,
        "rig_time_s": rig_s,
        "target_s": 60.0,
        "ok": p.returncode == 0 and wall < 60.0,
        "stderr_tail": p.stderr.strip().splitlines()[-3:] if p.returncode else [],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--skip-fast", action="store_true")
    ap.add_argument("--skip-real-time", action="store_true")
    ap.add_argument(
        "--protocol",
        default=None,
        help="real-time run of this protocol instead of the small built-in one "
        "(e.g. sweep_200Hz.yaml; no twin, no stream)",
    )
    a = ap.parse_args()
    out: dict = {"load_average_before": os.getloadavg()}
    if not a.skip_real_time:
        out["real_time"] = real_time(a.repeats, a.protocol)
    if not a.skip_fast:
        out["fast_sweep_200Hz"] = fast_sweep()
    out["load_average_after"] = os.getloadavg()
    print(json.dumps(out, indent=2, default=float))


if __name__ == "__main__":
    main()
