"""What issue 28's uncertainty costs a run. Prints one JSON object.

    python benchmarks/uncertainty.py [--steps 8]

- `model_u_s_per_step`: U_model of one step (rig/run/model_u.py: five perturbed operating
  points, 0.2 s settle + 0.1 s), wall seconds, over `--steps` distinct steps of sweep_200Hz; and
  the same as a share of the step's own rig time (settle + measure), which the background
  thread must stay under to keep ahead of a real-time run;
- `result_u_ms_per_step`: the X_U columns of one 0.5 s, 1 kHz window (rig/run/result_u.py);
- `monte_carlo_ms`: the displacement flow's Monte Carlo at 200 000 draws;
- `window_en_us_per_window`: the live interlock's E_n of one residual window (rig/live/
  window_en.py: 20 cycles at 200 Hz, 1 kHz samples, its four channels), in the runner's process.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=8)
    a = ap.parse_args()
    from drivers.bench.calibration import budgets
    from drivers.bench.rigfile import load_rig
    from model.params import ParameterSet
    from model.simulate import warm_up
    from rig.protocol import load as P
    from rig.run.model_u import ModelU, parameter_u
    from rig.run.result_u import flow_monte_carlo, result_uncertainties

    warm_up()
    plan = P.load("sweep_200Hz.yaml")
    steps = plan.steps[: a.steps]
    ps = ParameterSet()
    mu = ModelU(ps.params(), parameter_u(None, ps), [s.setpoints for s in steps], 1.0)
    t = time.perf_counter()
    for i in range(len(steps)):
        mu.get(i)
    per_step = (time.perf_counter() - t) / len(steps)
    rig_s = float(np.mean([s.settle_s + s.measure_s for s in steps]))

    cfg, _, _ = load_rig(None)
    b = budgets(cfg)
    tt = np.arange(0.0, 0.5, 1e-3)
    rng = np.random.default_rng(0)
    ok = np.ones(tt.size, bool)
    w = {
        "x_L": (tt, 0.05 * tt + rng.normal(0, 1e-6, tt.size), ok),
        "p_h": (tt, 4e5 + 1e4 * np.sin(2 * np.pi * 200 * tt), ok),
        "p_ch": (tt, 5e5 + 1e5 * np.sin(2 * np.pi * 200 * tt), ok),
        "p_acc": (tt, 4e5 + rng.normal(0, 2e3, tt.size), ok),
        "i_coil": (tt, 3 * np.sin(2 * np.pi * 200 * tt), ok),
        "flow": (tt[::66], np.full(tt[::66].size, 1.6e-5), ok[::66]),
    }
    n = 50
    t = time.perf_counter()
    for _ in range(n):
        result_uncertainties(w, 0.0, 0.5, 200.0, 1.9e-4, b)
    ru_ms = (time.perf_counter() - t) / n * 1e3
    t = time.perf_counter()
    flow_monte_carlo(w["x_L"][0], w["x_L"][1], 0.0, 0.5, 200.0, 1.9e-4, b["x_L"], n=200_000)
    mc_ms = (time.perf_counter() - t) * 1e3
    en_us = _window_en_us(b, mu.peek(0))
    print(
        json.dumps(
            {
                "benchmark": "uncertainty",
                "steps": len(steps),
                "parameters_perturbed": sorted(mu.u),
                "model_u_s_per_step": round(per_step, 4),
                "model_u_share_of_step_rig_time": round(per_step / rig_s, 3),
                "result_u_ms_per_step": round(ru_ms, 3),
                "monte_carlo_ms": round(mc_ms, 1),
                "window_en_us_per_window": round(en_us, 1),
                "loadavg_1min": os.getloadavg()[0],
            }
        )
    )


def _window_en_us(b, u_model) -> float:
    """WindowEn.judge of one 0.1 s window (its model blocks fed first), microseconds."""
    from drivers.core.blocks import Block
    from rig.live.window_en import JUDGED, WindowEn

    t = np.arange(0.0, 0.1, 1e-3)
    ok = np.ones(t.size, bool)
    blocks = [Block(ch, t, np.full(t.size, 1.0), ok, "") for ch in JUDGED]
    row = {f"{ch}_mean": 0.01 for ch in JUDGED}
    n = 2000
    we = WindowEn(b, lambda i: u_model)
    t0 = time.perf_counter()
    for _ in range(n):
        we.begin(0.0)
        we.model_blocks(blocks)
        we.judge(dict(row), 0, 0.0, 0.1)
    return (time.perf_counter() - t0) / n * 1e6


if __name__ == "__main__":
    main()
