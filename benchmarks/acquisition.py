"""Acquisition on the simulated rig in real time. Prints one JSON object.

    python benchmarks/acquisition.py [--seconds 10] [--rig FILE] [--busy N]

Every channel at its configured rate (the CAN sensors and the coil-current and -voltage monitors
at the 1 kHz SYNC, the flow meter polled at 15 Hz) while the plant runs in real time at
225 Hz / 6 Vpp / 3 V. The CAN bus is the simulated bench's, served as socketcand in the
simulated rig's own process, the SYNC a cyclic job of that server's broadcast manager (as
socketcand hands it to the kernel): the rig's master joins it as any python-can client.

Reports samples per second delivered per channel, samples missing or invalid, the SYNC as the
bus carried it (slots, on time = within half a period of its slot, slots missed, lateness
histogram), and the CPU share of the rig's process, the simulated rig's process, and the bus
itself (the simulated bench's socketcand threads and hub, from /proc per-thread times).
`--busy N`: N other CPU-bound processes run meanwhile (a workstation's other work).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time


def _burn(stop) -> None:
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x += 1


def _threads_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds per thread name (comm) of a process, summed over threads of one name."""
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            try:
                with open(f"/proc/{pid}/task/{tid}/stat") as f:
                    raw = f.read()
                with open(f"/proc/{pid}/task/{tid}/comm") as f:
                    name = f.read().strip()
            except OSError:
                continue
            fields = raw[raw.rindex(")") + 2 :].split()
            out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    except OSError:
        pass
    return out


def _proc_cpu_s(pid: int) -> float:
    return sum(_threads_cpu_s(pid).values())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rig", default=None)
    ap.add_argument("--busy", type=int, default=0, help="other CPU-bound processes meanwhile")
    a = ap.parse_args()
    import logging

    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
    from drivers.bench.rig import Rig

    stop = mp.Event()
    hogs = [mp.Process(target=_burn, args=(stop,), daemon=True) for _ in range(a.busy)]
    for h in hogs:
        h.start()
    try:
        with Rig.open(a.rig) as rig:
            sim_pid = rig._host.pid if rig._host is not None else None
            rig.start()
            rig.apply_drive(225.0, 6.0, 3.0)
            rig.drive_on()
            rig.read_blocks()
            counts: dict[str, list[int]] = {}
            t_first: dict[str, float] = {}
            t_last: dict[str, float] = {}
            sync0 = rig.can.stats()["sync"]
            cpu0, wall0 = _proc_cpu_s(os.getpid()), time.perf_counter()
            sim0 = _threads_cpu_s(sim_pid) if sim_pid else {}
            rig0 = rig.clock.now()
            while rig.clock.now() - rig0 < a.seconds:
                for b in rig.read_blocks():
                    c = counts.setdefault(b.channel, [0, 0])
                    c[0] += len(b)
                    c[1] += b.n_invalid
                    t_first.setdefault(b.channel, float(b.t_s[0]))
                    t_last[b.channel] = float(b.t_s[-1])
                time.sleep(0.01)
            wall = time.perf_counter() - wall0
            cpu = _proc_cpu_s(os.getpid()) - cpu0
            sim1 = _threads_cpu_s(sim_pid) if sim_pid else {}
            rig.check()
            can = rig.can.stats()
            stats = dict(rig.stats)
            # the simulated bench's own account: how late its SYNC thread carried the frames it
            # stamped at their slots (the simulation's latency, kept apart from the bus's)
            bench = rig._host.call("bus.stats") if rig._host is not None else {}
            rig.safe_state()
    finally:
        stop.set()
        for h in hogs:
            h.join(2)
    per_ch = {}
    for ch, (n, bad) in counts.items():
        span = t_last[ch] - t_first[ch]
        per_ch[ch] = {
            "samples": n,
            "invalid": bad,
            "samples_per_s": (n - 1) / span if span > 0 else 0.0,
        }
    sync = can["sync"]
    slots = sync["bus_slots"] - sync0["bus_slots"]
    on_time = sync["bus_on_time"] - sync0["bus_on_time"]
    by_thread = {k: (sim1.get(k, 0.0) - sim0.get(k, 0.0)) / wall for k in sim1}
    # the bus itself: the socketcand server's client threads and the hub (its thread names)
    bus_cpu = sum(v for k, v in by_thread.items() if k.startswith(("socketcand", "canhub")))
    print(
        json.dumps(
            {
                "seconds": a.seconds,
                "busy_processes": a.busy,
                "channels": per_ch,
                "can_samples_missing": sum(v["missing"] for v in can["nodes"].values()),
                "can_frames_bad": sum(v["bad_frames"] for v in can["nodes"].values()),
                "sync_slots": slots,
                "sync_on_time": on_time,
                "sync_on_time_pct": 100.0 * on_time / slots if slots else None,
                "sync_slots_missed": sync["bus_slots_missed"] - sync0["bus_slots_missed"],
                "sync_late_ms_hist": sync["bus_late_ms_hist"],
                "sync_gap_max_ms": 1e3 * sync["bus_gap_max_s"],
                "sync_timer": sync["timer"],
                "simulated_sync_thread": {k: v for k, v in (bench.get("jobs") or {}).items()},
                "simulated_frames_held_behind_sync": (bench.get("hub") or {}).get("held_frames"),
                "can_bus_load": can["bus_load"],
                "flowmeter_errors": stats["flow_errors"],
                "cpu_share_rig_process": cpu / wall,
                "cpu_share_simulation_process": (
                    (sum(sim1.values()) - sum(sim0.values())) / wall if sim_pid else None
                ),
                "cpu_share_bus": bus_cpu if sim_pid else None,
                "cpu_share_simulation_by_thread": {
                    k: round(v, 4) for k, v in sorted(by_thread.items(), key=lambda kv: -kv[1])[:8]
                },
                "cores": os.cpu_count(),
                "targets": {
                    "sync_on_time_pct": ">= 99.9",
                    "can_samples_per_s": 1000,
                    "flow_samples_per_s": "10-20",
                    "can_samples_missing": 0,
                },
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
