"""The twin's process fed as the runner feeds it, in real time. Prints one JSON object.

    python benchmarks/twin_feed.py [--seconds 5]

Starts a `TwinProcess`, begins one 200 Hz step and, every 20 ms of wall time (the runner's
real-time poll), gives it that poll's samples of ten channels at 1 kHz (synthetic sines: the
model's answer is not judged here), polling its answers as the runner does; then closes the
measure window and waits for the step's result.

Reported: CPU seconds of this process (the rig's side: queueing, pickling, unpickling; and making
the synthetic blocks) and of the twin's process over the feeding, the blocks and samples that came
back, whether the result came, the twin's largest lag, and the load.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from drivers.bench.fake import CHANNELS  # the fake rig's channels and units


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        s = f.read().rsplit(")", 1)[1].split()
    return (int(s[11]) + int(s[12])) / os.sysconf("SC_CLK_TCK")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    a = ap.parse_args()
    from drivers.core.blocks import Block
    from model import load_params
    from rig.live.twin import StepInput
    from rig.live.twin_process import TwinProcess

    twin = TwinProcess(load_params())
    t_end = time.monotonic() + 120.0  # (a first run compiles the model)
    while not twin.ready and time.monotonic() < t_end:
        twin.poll()
        time.sleep(0.05)
    twin.begin_step(StepInput(0, 0.0, 200.0, 6.0, 3.0, 1.0, 0.4e6, 0.0))
    cpu0, twin0 = time.process_time(), _cpu_s(twin._proc.pid)
    wall0, k, samples, blocks = time.monotonic(), 0, 0, 0
    while (now := time.monotonic() - wall0) < a.seconds:
        n = int(now * 1000)
        if n > k:
            t = np.arange(k, n) * 1e-3
            wave = np.sin(2 * np.pi * 200.0 * t)
            twin.feed([Block(c, t, wave, np.ones(t.size, bool), u) for c, u in CHANNELS.items()])
            k = n
        out = twin.poll()
        samples += sum(len(b) for _, _, b in out)
        blocks += len(out)
        time.sleep(0.02)
    twin.end_measure(0, 0.5, a.seconds - 0.1)
    result, more = twin.wait_result(0, 60.0)
    samples += sum(len(b) for _, _, b in more)
    blocks += len(more)
    cpu, twin_cpu = time.process_time() - cpu0, _cpu_s(twin._proc.pid) - twin0
    twin.close()
    print(
        json.dumps(
            {
                "seconds": a.seconds,
                "cpu_s_this_process": round(cpu, 3),
                "cpu_s_twin_process": round(twin_cpu, 3),
                "blocks_back": blocks,
                "model_and_residual_samples_back": samples,
                "result": result is not None,
                "twin_max_lag_s": twin.max_lag_s,
                "load": os.getloadavg(),
            }
        )
    )


if __name__ == "__main__":
    main()
