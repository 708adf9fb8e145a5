"""The flow meter's poll rate against its manual's timing, with and without the scan list.
Prints one JSON object.

    python benchmarks/flowmeter.py [--readings 45] [--poll-hz 15]

The simulated Promass (drivers/flowmeter/sim.py) at its manual's timing — reply delay 10 ms
(register 4916), direct access 25-50 ms a request, the scan list's buffer 3-5 ms; the reply
leaves after the longer of delay and access — on a pseudo-terminal, at its factory settings; the
driver (drivers/flowmeter/driver.py) reads it:

- ``scan_list``: after `commission` (the scan list written once, one request a reading from 5051);
- ``direct``: the per-quantity reads (volume flow, totaliser, status: three requests).

For each: readings back to back (``max_hz``: readings / wall seconds), then `poll(poll_hz)` on the
wall clock (``at_poll_hz``: the rate it reached, readings / the span of their stamps), the
requests a reading, and the driver's own estimate at the manual's worst case including the line's
time at 19200 baud (``estimated_hz``; a pty carries the bytes without line time, so the measured
rates leave that out: on RS-485 a scan-list reading spends ~17 ms on the wire). The target is the
rig file's ``poll_hz`` (15).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from drivers.core.clock import WallClock
from drivers.flowmeter.driver import FlowMeter
from drivers.flowmeter.sim import SimFlowMeter


class SteadyPlant:
    """1.2 L/min, the volume growing with it: what the meter needs of a plant."""

    FLOW_M3S = 2e-5

    def samples(self, t: np.ndarray, keys: object = None) -> dict[str, np.ndarray]:
        # (`keys`: the meter asks for "flow" only; this plant has two values and gives both)
        t = np.asarray(t, dtype=float)
        return {"flow": np.full(t.shape, self.FLOW_M3S), "volume": self.FLOW_M3S * t}

    def sample(self, t: float) -> dict[str, float]:
        return {"flow": self.FLOW_M3S, "volume": self.FLOW_M3S * t}


def run(sim: SimFlowMeter, meter: FlowMeter, readings: int, poll_hz: float) -> dict:
    before = sim.requests
    t0 = time.monotonic()
    rs = [meter.read() for _ in range(readings)]
    wall = time.monotonic() - t0
    per_reading = (sim.requests - before) / readings
    polled = meter.poll(poll_hz, readings)
    span = polled[-1].t_s - polled[0].t_s
    ok = sum(r.valid for r in rs) + sum(r.valid for r in polled)
    return {
        "requests_per_reading": per_reading,
        "max_hz": round(readings / wall, 2),
        "at_poll_hz": round((readings - 1) / span, 2) if span > 0 else None,
        "estimated_hz": round(meter.reachable_hz or 0.0, 2),
        "valid": f"{ok}/{2 * readings}",
        "meets_poll_hz": bool(readings / wall >= poll_hz and (meter.reachable_hz or 0) >= poll_hz),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--readings", type=int, default=45)
    ap.add_argument("--poll-hz", type=float, default=15.0)
    a = ap.parse_args()
    clock = WallClock()
    out: dict = {"poll_hz": a.poll_hz, "readings": a.readings, "timing": "manual"}
    with SimFlowMeter(SteadyPlant(), clock, seed=1) as sim:
        out["sim_timing_ms"] = {
            "reply_delay": sim.reply_delay_s * 1e3,
            "direct_access": [x * 1e3 for x in sim.direct_access_s],
            "scan_access": [x * 1e3 for x in sim.scan_access_s],
        }
        # a pty carries no parity bit: the port opens 8N1, the simulated meter is 8E1 regardless
        port = FlowMeter.open(sim.path, clock, timeout_s=0.3, parity="N")
        try:
            direct = FlowMeter(port.transport, clock, timeout_s=0.3)
            direct.reachable_hz = direct.reachable_poll_hz(sim.reply_delay_s)
            out["direct"] = run(sim, direct, a.readings, a.poll_hz)
            scan = FlowMeter(port.transport, clock, timeout_s=0.3)
            out["commission"] = scan.commission(a.poll_hz)
            out["scan_list"] = run(sim, scan, a.readings, a.poll_hz)
            out["scan_list_writes"] = sim.write_requests
        finally:
            port.close()
    out["load_1min"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
