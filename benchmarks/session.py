"""Session-file set-up speed: SessionWriter creation for a protocol's plan. Prints one JSON object.

    python benchmarks/session.py [--protocol sweep_200Hz.yaml] [--repeats 7]

The writer creates every step's groups and datasets (time / value / valid per channel per kind)
before it switches SWMR on (SWMR forbids creating objects later), so this is the part of a run's
set-up that grows with the plan. Timed for the runner's channels (the simulated rig's ten,
drivers.rig), without the twin (kind `channels` only) and with it (`model` and `residual` for the
channels the twin predicts, rig.live.CHANNEL_MAP), on a fresh file in a temporary directory:

    create_s           SessionWriter.from_plan(...) returning (file created, all objects made,
                       SWMR on, flushed, published under its final name): min / median / max
    first_writes_s     then one 5 ms block to every channel of step 0 (what a step's first write
                       costs: its datasets are opened there), and one more to every channel
    close_s            close("completed")

with the number of groups and datasets created. The machine's load average is reported too.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _stats(xs: list[float]) -> dict[str, float]:
    return {"min": min(xs), "median": statistics.median(xs), "max": max(xs)}


def bench(plan, channels: dict[str, str], model: dict[str, str] | None, repeats: int) -> dict:
    from rig import runner as R
    from rig import session as S
    kw = {"model": model, "residual": model} if model else {}
    create, first, close = [], [], []
    t = np.arange(5) / 1000.0
    v = np.ones(5)
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as d:
            w0 = time.perf_counter()
            w = S.SessionWriter.from_plan(plan, channels, d, results=R.RESULTS,
                                          rig_text="rig: bench\n", params_text="params: bench\n",
                                          **kw)
            w1 = time.perf_counter()
            w.begin_step(0, t_s=0.0)
            for k in range(2):
                for kind, chans in w.kinds.items():
                    for name in chans:
                        w.write_block(0, kind, name, t + 0.005 * k, v)
            w2 = time.perf_counter()
            w.close("completed")
            w3 = time.perf_counter()
            create.append(w1 - w0)
            first.append(w2 - w1)
            close.append(w3 - w2)
    n_ch = len(channels) + (2 * len(model) if model else 0)
    return {"kinds": ["channels"] + (["model", "residual"] if model else []),
            "channel_groups": len(plan.steps) * n_ch, "datasets": len(plan.steps) * n_ch * 3,
            "create_s": _stats(create), "first_writes_s": _stats(first), "close_s": _stats(close),
            "repeats": repeats}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--protocol", default="sweep_200Hz.yaml")
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args()
    from drivers.rigfile import CHANNEL_UNITS
    from rig import protocol as P
    from rig.live import CHANNEL_MAP
    plan = P.load(a.protocol)
    channels = dict(CHANNEL_UNITS)
    model = {c: u for c, u in channels.items() if c in CHANNEL_MAP}
    out: dict = {"load_average_before": os.getloadavg(), "protocol": plan.name,
                 "steps": len(plan.steps), "channels": len(channels),
                 "model_channels": len(model)}
    bench(plan, channels, None, 1)          # warm-up: imports, h5py's first file
    out["no_twin"] = bench(plan, channels, None, a.repeats)
    out["twin"] = bench(plan, channels, model, a.repeats)
    out["load_average_after"] = os.getloadavg()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
