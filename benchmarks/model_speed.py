"""Model speed: wall seconds per simulated second, against a scipy baseline. Prints one JSON object.

    python benchmarks/model_speed.py [--sim-s 0.5] [--repeats 5]

- model: the full model (225 Hz / 6 Vpp / 3 V / 0.4 MPa / free load), numba kernel, one core,
  after compilation, median of the repeats.
- baseline_scipy_python: scipy.integrate.solve_ivp (LSODA) on the SAME equations run as plain
  Python (the same source with NUMBA_DISABLE_JIT=1, in a subprocess), over a shorter span.
- baseline_scipy_compiled_rhs: LSODA calling the compiled right-hand side (a stronger baseline).
- flow at the default tolerance and at half of it, and their difference.
- the CLI: a warm `rig model point` and `rig model sweep --frequency 0:400:25`.
- reference_p_ch_deviation_pct: p_ch against the committed reference waveform
  (tests/model/data/reference_p_ch.npz: four cycles from the start and after 0.2 s), max |dev|
  in % of the reference's peak-to-peak, at the default tolerance.
Wall time on a shared machine measures the load as much as the code, so the model's runs and the
baselines are also timed in CPU seconds of their own thread/process (*_cpu_*), and the speed-up
is given both ways; `load_average` is the 1-minute load when the model was timed.
(The first compile, cold and warm: benchmarks/compile.py.)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

BASELINE = r"""
import json, sys, time, numpy as np
from scipy.integrate import solve_ivp
from model import Conditions, Model, load_params
from model import kernel as kn
from model.simulate import _SCALE, _drive_arrays, pack_params
span, rtol = float(sys.argv[1]), float(sys.argv[2])
m = Model(load_params()); c = Conditions()
s = m.start(c); P = pack_params(m.params, c); mode, dpar, ts, us = _drive_arrays(s.drive)
obs = np.empty(0); n = [0]
def f(t, y):
    dy = np.empty(19); n[0] += 1
    kn.rhs(t, y, P, m.flags, mode, dpar, ts, us, dy, obs)
    return dy
f(0.0, s.y); n[0] = 0                      # compile (when jitted) before timing
t0, c0 = time.perf_counter(), time.process_time()
sol = solve_ivp(f, (0.0, span), s.y, method="LSODA", rtol=rtol, atol=rtol * _SCALE)
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
print(json.dumps({"wall_s": wall, "cpu_s": cpu, "sim_s": span, "nfev": n[0], "success": bool(sol.success),
                  "x_L_end_m": float(sol.y[17, -1]), "x_p_end_m": float(sol.y[4, -1])}))
"""


def run_baseline(span: float, rtol: float, compiled: bool) -> dict:
    env = dict(os.environ)
    if not compiled:
        env["NUMBA_DISABLE_JIT"] = "1"
    out = subprocess.run(
        [sys.executable, "-c", BASELINE, str(span), str(rtol)],
        env=env,
        capture_output=True,
        text=True,
        timeout=3600,
    )
    if out.returncode:
        raise RuntimeError(out.stderr)
    d = json.loads(out.stdout.strip().splitlines()[-1])
    d["wall_s_per_sim_s"] = d["wall_s"] / d["sim_s"]
    d["cpu_s_per_sim_s"] = d["cpu_s"] / d["sim_s"]
    return d


REFERENCE = Path(__file__).resolve().parents[1] / "tests" / "model" / "data" / "reference_p_ch.npz"


def reference_deviation_pct(m, c) -> dict[str, float]:
    """p_ch at the default tolerance against the committed reference (its grid: four cycles of
    200 samples from each window's start), max |dev| in % of the reference's peak-to-peak."""
    import numpy as np

    out = {}
    ref = np.load(REFERENCE)
    period = 1.0 / c.frequency_hz
    for t0 in (0.0, 0.2):
        p_ref = ref[f"p_ch_pa_from_{t0:g}_s"]
        t = t0 + np.arange(p_ref.size) * (period / 200)
        s = m.start(c)
        if t0 > 0:
            s, _ = m.advance(s, t0, t_out=np.array([t0]), signals=False)
        _, r = m.advance(s, float(t[-1]), t_out=t)
        out[f"from_{t0:g}_s"] = float(100 * np.max(np.abs(r["p_ch"] - p_ref)) / np.ptp(p_ref))
    return out


def timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, timeout=600)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-s", type=float, default=0.5, help="simulated seconds per model run")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument(
        "--baseline-s", type=float, default=0.05, help="simulated span of the baselines"
    )
    a = ap.parse_args()

    import numpy as np
    from model import Conditions, Model, load_params

    c = Conditions(frequency_hz=225, vpp_v=6, bias_v=3, accumulator_pa=0.4e6, load_kg=0)
    import model

    model.warm_up()  # compile / load the cache
    m = Model(load_params())
    walls, cpus, steps = [], [], 0
    load = os.getloadavg()[0]
    for _ in range(a.repeats):
        s = m.start(c)
        t0, c0 = time.perf_counter(), time.thread_time()
        s, _ = m.advance(s, a.sim_s, t_out=np.array([a.sim_s]), signals=False)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.thread_time() - c0)
        steps = s.steps
    model_rate = statistics.median(walls) / a.sim_s
    model_cpu_rate = statistics.median(cpus) / a.sim_s
    deviation = reference_deviation_pct(m, c)
    # the same span with the kernel, to compare end states with the baseline
    s, _ = m.advance(m.start(c), a.baseline_s, t_out=np.array([a.baseline_s]), signals=False)
    x_p_model = float(s.y[4])

    base_py = run_baseline(a.baseline_s, m.rtol, compiled=False)
    base_c = run_baseline(a.baseline_s, m.rtol, compiled=True)

    flow = m.operating_point(c).flow_lpm
    flow_half = Model(load_params(), rtol=m.rtol / 2).operating_point(c).flow_lpm

    point_s = min(
        timed([sys.executable, "-m", "rig", "model", "point", "--json"]) for _ in range(3)
    )
    sweep_s = timed([sys.executable, "-m", "rig", "model", "sweep", "--frequency", "0:400:25"])

    print(
        json.dumps(
            {
                "conditions": {
                    "frequency_hz": 225,
                    "vpp_v": 6,
                    "bias_v": 3,
                    "accumulator_mpa": 0.4,
                    "load_kg": 0,
                },
                "rtol": m.rtol,
                "load_average": load,
                "wall_s_per_sim_s": model_rate,
                "cpu_s_per_sim_s": model_cpu_rate,
                "model_runs_wall_s": walls,
                "model_runs_cpu_s": cpus,
                "model_steps_per_sim_s": steps / a.sim_s,
                "realtime_factor": 1.0 / model_rate,
                "baseline_scipy_python": base_py,
                "baseline_scipy_compiled_rhs": base_c,
                "speedup_vs_scipy_python": base_py["wall_s_per_sim_s"] / model_rate,
                "speedup_vs_scipy_compiled_rhs": base_c["wall_s_per_sim_s"] / model_rate,
                "speedup_vs_scipy_python_cpu": base_py["cpu_s_per_sim_s"] / model_cpu_rate,
                "reference_p_ch_deviation_pct": deviation,
                "x_p_end_model_vs_scipy_um": (x_p_model - base_py["x_p_end_m"]) * 1e6,
                "flow_lpm": flow,
                "flow_lpm_half_rtol": flow_half,
                "flow_converged_pct": 100 * abs(flow - flow_half) / abs(flow_half),
                "cli_model_point_warm_s": point_s,
                "cli_sweep_0_400_25_s": sweep_s,
                "targets": {
                    "wall_s_per_sim_s": 0.02,
                    "speedup_vs_scipy_python": 500,
                    "reference_p_ch_deviation_pct": 0.1,
                    "flow_converged_pct": 0.5,
                    "cli_model_point_warm_s": 3.0,
                    "cli_sweep_0_400_25_s": 30.0,
                },
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
