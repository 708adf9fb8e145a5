"""Acquisition on the simulated rig in real time. Prints one JSON object.

    python benchmarks/acquisition.py [--seconds 10] [--rig FILE]

All channels at their configured rates (default: CAN sensors at the 1 kHz SYNC, the amplifier's
coil-current stream at 1 kHz, the flow meter polled at 15 Hz) while the plant runs in real time at
225 Hz / 6 Vpp / 3 V. Reports samples per second delivered per channel, frames/samples lost
(invalid or missing), the SYNC master's skipped slots and lateness, and the CPU share of this
process (all its threads: drivers, simulated instruments and the plant).
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rig", default=None)
    a = ap.parse_args()
    from drivers.rig import Rig

    with Rig.open(a.rig) as rig:
        rig.start()
        rig.apply_drive(225.0, 6.0, 3.0)
        rig.drive_on()
        rig.read_blocks()
        counts: dict[str, list[int]] = {}
        t_first: dict[str, float] = {}
        t_last: dict[str, float] = {}
        cpu0, wall0 = time.process_time(), time.perf_counter()
        rig0 = rig.clock.now()
        while rig.clock.now() - rig0 < a.seconds:
            for b in rig.read_blocks():
                c = counts.setdefault(b.channel, [0, 0])
                c[0] += len(b)
                c[1] += b.n_invalid
                t_first.setdefault(b.channel, float(b.t_s[0]))
                t_last[b.channel] = float(b.t_s[-1])
            time.sleep(0.01)
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
        rig.check()
        can = rig.can.stats()
        log = rig.can.log
        _, t_sync = log.sent(max(0, log.latest - 5000), log.latest + 1)
        gaps = np.diff(t_sync)
        stats = dict(rig.stats)
        rig.safe_state()
    per_ch = {}
    for ch, (n, bad) in counts.items():
        span = t_last[ch] - t_first[ch]
        per_ch[ch] = {"samples": n, "invalid": bad, "samples_per_s": (n - 1) / span if span > 0 else 0.0}
    lost_can = sum(v["missing"] + v["bad_frames"] for v in can["nodes"].values())
    print(json.dumps({
        "seconds": a.seconds,
        "channels": per_ch,
        "can_frames_lost": lost_can,
        "can_sync": can["sync"],
        "can_bus_load": can["bus_load"],
        # honest about jitter: a stall is caught up at >= T/2 spacing, each sample stamped with
        # the time its SYNC really went out (last 5000 SYNCs)
        "sync_interval_s": {"median": float(np.median(gaps)), "p01": float(np.percentile(gaps, 1)),
                            "p99": float(np.percentile(gaps, 99)), "max": float(gaps.max())},
        "amplifier_stream_lost": stats["amp_lost"],
        "flowmeter_errors": stats["flow_errors"],
        "cpu_share_of_one_core": cpu / wall,
        "cores": os.cpu_count(),
        "targets": {"can_and_coil_samples_per_s": 1000, "flow_samples_per_s": "10-20",
                    "frames_lost": 0},
    }, indent=1))


if __name__ == "__main__":
    main()
