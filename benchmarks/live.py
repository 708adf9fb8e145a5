"""The live twin over a real-time run. Prints one JSON object.

    python benchmarks/live.py [--protocol sweep_200Hz.yaml] [--rerun save|off] [--rig FILE]

Runs the protocol in real time on the simulated rig with the twin and the rerun stream, and
reports: the twin's lag (rig seconds between the newest measured sample and what the model has
reached) at its largest and at the end of each step, whether it grows from step to step, CAN
frames lost, and the CPU share (of one core, over the run) of the acquisition process (drivers,
runner, session writer, rerun stream; and the simulated instruments and plant when the rig file
runs them inline), of the rerun stream's own process (`rig run` puts it there; sampled every
0.5 s, so its last half second is not counted), of the simulated rig's own process (the default
in real time) and of the twin's process; `cpu_share_children`: every child process of the rig's
by name (U_model's background too), `cpu_share_pipeline` all together; `steps_only`: the same
from the first step's start to the listener's close (commissioning, the session's set-up and the
clean-up left out: a run's fixed costs), the running cost of a test.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time


def _proc_cpu_s(pid: int | str = "self", tid: int | None = None) -> float:
    path = f"/proc/{pid}/task/{tid}/stat" if tid else f"/proc/{pid}/stat"
    try:
        f = open(path).read().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _burn(stop) -> None:
    """One CPU-bound process (a workstation's other work), until `stop` is set."""
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x += 1


def _by_thread(cpu: dict, wall: float) -> dict:
    out: dict[str, float] = {}
    for (name, _), v in cpu.items():
        key = (
            "CAN notifier"
            if name.startswith("Notifier")
            else ("CAN heartbeats" if name.startswith("Cyclic") else name)
        )
        out[key] = out.get(key, 0.0) + v / wall
    return {k: round(v, 3) for k, v in sorted(out.items(), key=lambda kv: -kv[1]) if v >= 0.005}


def _children_share(children: dict, wall: float) -> dict[str, float]:
    out: dict[str, float] = {}
    for comm, c0, c1 in children.values():
        out[comm] = round(out.get(comm, 0.0) + (c1 - c0) / wall, 3)
    return out


def _steps_share(snaps: list, children: dict) -> dict[str, object] | None:
    """CPU shares from the first step's start to the listener's close (a child started in
    between: all of its CPU; one gone before the end: up to its last reading)."""
    if len(snaps) < 2:
        return None
    (t0, c0, k0), (t1, c1, k1) = snaps[0], snaps[1]
    dt = t1 - t0
    by: dict[str, float] = {}
    for pid, (comm, _, last) in children.items():
        end = k1.get(pid, last)
        end = last if end != end else end
        by[comm] = by.get(comm, 0.0) + (end - k0.get(pid, 0.0)) / dt
    acq = (c1 - c0) / dt
    return {
        "wall_s": round(dt, 2),
        "acquisition_process": round(acq, 3),
        "children": {k: round(v, 3) for k, v in by.items()},
        "pipeline": round(acq + sum(by.values()), 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--protocol", default="sweep_200Hz.yaml")
    ap.add_argument("--rerun", default="save", choices=["save", "off"])
    ap.add_argument("--busy", type=int, default=0, help="other CPU-bound processes meanwhile")
    ap.add_argument("--rig", default=None, help="a rig file (default: the built-in simulated rig)")
    a = ap.parse_args()
    import multiprocessing as mp

    stop_hogs = mp.Event()
    hogs = [mp.Process(target=_burn, args=(stop_hogs,), daemon=True) for _ in range(a.busy)]
    for h in hogs:
        h.start()
    from drivers.bench.rig import Rig
    from rig.live.residuals import make_live
    from rig.protocol.load import load
    from rig.run.runner import Runner

    plan = load(a.protocol)
    live = make_live(plan, rerun=a.rerun)
    out = tempfile.mkdtemp(prefix="live-bench-")
    rig = Rig.open(a.rig)
    cpu0, wall0 = _proc_cpu_s(), time.perf_counter()
    twin_pid = live.twin._proc.pid
    twin0 = _proc_cpu_s(twin_pid)
    sim_pid = rig._host.pid if rig._host is not None else None  # the simulated rig's process
    sim0 = _proc_cpu_s(sim_pid) if sim_pid else float("nan")
    stream_cpu = {}

    thread_cpu: dict[tuple[str, int], float] = {}

    sim_last = [float("nan")]
    stream_proc = {"pid": None, "cpu": float("nan")}  # the rerun stream's process (rig run's)

    children: dict[int, tuple[str, float, float]] = {}  # child pid -> (comm, first, last CPU s)

    passes = [0]

    def watch_children() -> None:
        passes[0] += 1
        for task in os.listdir("/proc/self/task"):
            try:
                pids = open(f"/proc/self/task/{task}/children").read().split()
            except OSError:
                continue
            for pid in pids:
                try:
                    comm = open(f"/proc/{pid}/comm").read().strip()
                except OSError:
                    continue
                v = _proc_cpu_s(pid)
                if v == v:
                    # one started since the first look: its whole life (its start's CPU too)
                    born = 0.0 if passes[0] > 1 else v
                    first = children.get(int(pid), (comm, born, v))[1]
                    children[int(pid)] = (comm, first, v)

    def watch():  # every thread's CPU (the stream worker's too), until the end
        while not done.is_set():
            watch_children()
            if sim_pid:  # (the simulated rig's process ends with the rig)
                v = _proc_cpu_s(sim_pid)
                if v == v:
                    sim_last[0] = v
            spid = getattr(live.stream, "pid", None) if live.stream is not None else None
            if spid:
                v = _proc_cpu_s(spid)
                if v == v:
                    stream_proc["pid"], stream_proc["cpu"] = spid, v
            for t in threading.enumerate():
                v = _proc_cpu_s("self", t.native_id)
                if v == v:
                    thread_cpu[(t.name, t.native_id)] = v
                    if "rerun" in t.name.lower() or t.name.lower().startswith("stream"):
                        stream_cpu[t.native_id] = v
            done.wait(0.5)

    done = threading.Event()
    w = threading.Thread(target=watch, daemon=True)
    w.start()
    twin_end = [float("nan")]
    orig_close = live.close

    def close_and_measure():
        twin_end[0] = _proc_cpu_s(twin_pid)
        return orig_close()

    live.close = close_and_measure
    # the steps alone (from the first step's start to the listener's close): commissioning, the
    # session's set-up and the clean-up are fixed costs of a run, the steps its running cost
    steps_cpu: list[tuple[float, float, dict[int, float]]] = []

    def snap() -> tuple[float, float, dict[int, float]]:
        watch_children()
        return time.perf_counter(), _proc_cpu_s(), {p: _proc_cpu_s(p) for p in children}

    orig_begin = live.begin_step

    def begin_and_measure(*args, **kwargs):
        if not steps_cpu:
            steps_cpu.append(snap())
        return orig_begin(*args, **kwargs)

    live.begin_step = begin_and_measure
    orig_close2 = live.close

    def close_and_measure_steps():
        if steps_cpu:
            steps_cpu.append(snap())
        return orig_close2()

    live.close = close_and_measure_steps
    runner = Runner(plan, rig, out_dir=out, live=live, progress=False, echo=lambda s: None)
    outcome = runner.run()
    wall = time.perf_counter() - wall0
    cpu = _proc_cpu_s() - cpu0
    sim_cpu = (sim_last[0] - sim0) if sim_pid else float("nan")
    done.set()
    lags = [live.lag_at_step_end.get(i, float("nan")) for i in range(len(plan.steps))]
    import numpy as np
    import rig.session as S

    with S.open(outcome.path) as s:
        summ = s.summary
        complete = int((summ["model_complete"] == 1.0).sum())
        err = summ["flow_error_pct"].abs()
        invalid: dict[str, int] = {}  # samples flagged invalid in the session file
        for st in s.steps:
            for ch in s.channels.get("channels", {}):
                c = s.channel(st.index, ch)
                invalid[ch] = invalid.get(ch, 0) + int(np.count_nonzero(c.valid == 0))
    can = rig.can.stats()
    acq = rig.acquisition_stats()
    log = rig.can.log  # every SYNC of the run (the ring holds 65 s)
    ks = max(0, log.latest - log.capacity + 1)
    _, t_sync = log.sent(ks, log.latest + 1)
    gaps = np.diff(t_sync)
    t0_run, t1_run = float(summ["t_start_s"].min()), float(summ["t_end_s"].max())
    big = np.where(gaps > 0.02)[0]
    in_run = [(float(t_sync[j]), float(gaps[j])) for j in big if t0_run <= t_sync[j] <= t1_run]
    stats = getattr(runner, "live_stats", {})
    half = len(lags) // 2
    stop_hogs.set()
    for h in hogs:
        h.join(2)
    print(
        json.dumps(
            {
                "busy_processes": a.busy,
                "rig_file": a.rig or "built-in",
                "protocol": plan.name,
                "status": outcome.status,
                "steps": len(plan.steps),
                "rig_time_s": plan.total_s,
                "wall_s": wall,
                "twin_max_lag_s": stats.get("twin_max_lag_s"),
                "twin_lag_at_step_end_s": lags,
                "twin_lag_grows": (sum(lags[half:]) / max(1, len(lags) - half))
                > 1.5 * (sum(lags[:half]) / max(1, half)) + 0.05,
                "steps_model_complete": complete,
                "flow_error_pct_abs_median": float(err.median()),
                "flow_error_pct_abs_max": float(err.max()),
                # the pump-chamber pressure residual (real-time phase errors show here first)
                "p_ch_residual_rmse_kpa_median": float(summ["res_p_ch_rmse"].median() / 1e3),
                "p_ch_residual_rmse_kpa_max": float(summ["res_p_ch_rmse"].max() / 1e3),
                "can_frames_lost": sum(
                    v["missing"] + v["bad_frames"] for v in can["nodes"].values()
                ),
                "can_sync": can["sync"],
                "sync_on_time_pct": 100.0
                * can["sync"]["bus_on_time"]
                / max(1, can["sync"]["bus_slots"]),
                "acquisition": acq,
                # stalls of the SYNC (a gap over 20 ms), inside the steps and in all (set-up, clean-up)
                "sync_gaps_over_20ms_in_steps": {
                    "n": len(in_run),
                    "largest_s": max((g for _, g in in_run), default=0.0),
                },
                "sync_gaps_over_20ms_in_all": {
                    "n": int(big.size),
                    "largest_s": float(gaps.max()) if gaps.size else 0.0,
                    "first_at_s": [round(float(t_sync[j]), 3) for j in big[:8]],
                },
                "run_span_s": [t0_run, t1_run],
                "flowmeter_errors": rig.stats.get("flow_errors"),
                "invalid_samples_in_session": invalid,
                "simulation_process": "separate" if sim_pid else "inline",
                "cpu_share_acquisition_process": cpu / wall,
                "cpu_share_simulation_process": sim_cpu / wall if sim_pid else None,
                "cpu_share_by_thread": _by_thread(thread_cpu, wall),
                "cpu_share_stream_thread": sum(stream_cpu.values()) / wall if stream_cpu else None,
                "cpu_share_stream_process": stream_proc["cpu"] / wall
                if stream_proc["pid"]
                else None,
                "cpu_share_twin_process": (twin_end[0] - twin0) / wall,
                # every child process of the rig's (by its name; CPU from the run's start, or
                # all of it for one started since; the last half second of each not counted): the twin, the stream, the simulated
                # rig, U_model's background (a real-time run's)
                "cpu_share_children": _children_share(children, wall),
                "cpu_share_pipeline": (cpu + sum(v - c0 for _, c0, v in children.values())) / wall,
                "steps_only": _steps_share(steps_cpu, children),
                "stream": stats.get("stream"),
                "session": str(outcome.path),
                "targets": {"twin_max_lag_s": "< 1", "twin_lag_grows": False, "frames_lost": 0},
            },
            indent=1,
            default=str,
        )
    )


if __name__ == "__main__":
    main()
