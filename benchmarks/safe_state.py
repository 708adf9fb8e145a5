"""Safe-state timing on the simulated rig: from the call (a trip's detection: the runner calls
`rig.safe_state()` at once) to the generator's output confirmed off and to the amplifier's
standby confirmed, with the drive on before each. Targets (issue 13): generator off <= 50 ms,
standby <= 200 ms. Prints JSON.

    python benchmarks/safe_state.py [--n 20] [--clock paced|wall]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from drivers.bench.rig import Rig


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--clock", choices=["paced", "wall"], default="paced")
    a = ap.parse_args()
    gen, amp, attempts = [], [], []
    with Rig.open(paced=a.clock == "paced") as rig:
        rig.start()
        for _ in range(a.n):
            rig.apply_drive(200.0, 4.0, 2.0)
            rig.drive_on()
            time.sleep(0.05)
            rep = rig.safe_state()
            assert rep.ok, rep.errors
            gen.append(1e3 * rep.generator_off_s)
            amp.append(1e3 * rep.standby_s)
            attempts.append(rep.attempts)
    out = {
        "clock": a.clock,
        "n": a.n,
        "generator_off_ms": {"median": round(statistics.median(gen), 1), "max": round(max(gen), 1)},
        "standby_ms": {"median": round(statistics.median(amp), 1), "max": round(max(amp), 1)},
        "targets_ms": {"generator_off": 50, "standby": 200},
        "met": max(gen) <= 50 and max(amp) <= 200,
        "requests_max": max(attempts),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
