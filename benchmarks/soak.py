"""A long real-time run of the simulated rig, watched from outside (issue 15, "Runs that last hours").

    python benchmarks/soak.py [--minutes 120] [--every-min 10] [--protocol sweep_200Hz.yaml]
                              [--clock paced|wall] [--out DIR]

Runs `rig run` (`python -m rig.cli.run`, the real program, in a session of its own as
tests/procs.RigRun starts it) on --protocol (default: the shipped sweep_200Hz) repeated with the
protocol's `repeats:` until its plan covers at least --minutes of rig time, with the twin on and
the stream saving an .rrd beside the session (`--twin --rerun save`). Every --every-min minutes,
and once at the end, prints one JSON line:

- rss_kb: VmRSS (/proc/PID/status) of every process of the run, by name (the rig process is
  "rig"; its children name themselves meha-sim (with --clock wall only: on the paced clock the
  simulated instruments run in the rig's process), meha-twin, rerun-stream; multiprocessing's
  resource_tracker; anything else by its /proc comm), and their total; rss_growth_pct: against
  the first sample (taken after the first --every-min minutes: start-up and the first
  compilation are not growth). Target < 5 %.
- step_overhead: per step, from the session's summary (rig time): a step's t_end_s - t_start_s
  minus its settle_s + measure_s, the gap to the next step's t_start_s, and the whole cycle
  (t_start_s to the next t_start_s: the figure the 5 % target is about); and from outside
  (outside_line_interval_overhead_s): the wall seconds between two consecutive step lines on the
  rig's stdout minus the later step's settle + measure (a step's line waits for the twin's
  result of it, so this carries the twin's jitter). Each as the median and mean of the first
  10 and the last 10 steps done, and the change of the medians in % (target: within 5 %). The
  sweep changes the load every second step (a prompt, set directly on the simulated rig) and the
  accumulator every 18th, so the medians are the figures to compare.
- twin_lag_s: the twin's lag at each step's end (the summary's twin_lag_s): median of the first
  and last 10 steps and the max so far; at the end also the twin's own max (twin_max_lag_s of
  the session's "twin" event) and late_model_blocks_dropped.
- session: the .h5 file's size, its sample count (the session's state) and bytes per sample
  (linear in samples: the same figure at every line), and the .rrd's size (outside: its files,
  the saved stream's parts summed).
- frames_lost: at the end, the session's "acquisition" event (can_missing, can_sync_skipped,
  can_bad_frames, can_invalid, flow_errors) and the rig's acquisition line as printed; before
  the end the program reports nothing, so the line count of warnings on its stdout/stderr so
  far (outside_warning_lines) and the invalid samples of the steps done.
- rerun: at the end, the stream's stats (dropped_blocks, dropped_samples, dropped_events,
  errors); before the end, nothing is reported: the .rrd's growth since the last line.
Figures depend on the machine's load (reported: os.getloadavg()).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.procs import RigRun, cmdline, comm, session_members  # noqa: E402

STEP_LINE = re.compile(r"^\[\s*(\d+)/(\d+)\] ")


def soak_protocol(src: Path, minutes: float, dest: Path) -> tuple[Path, int, float]:
    """`src` renamed soak_<name> with a top-level `repeats:` so that its plan covers at least
    `minutes` of rig time; (the file, the repeats, the plan's rig seconds)."""
    from rig.protocol import load as P

    once = P.load(src)
    repeats = max(1, math.ceil(minutes * 60.0 / once.total_s))
    text = re.sub(r"(?m)^name:\s*(\S+)", r"name: soak_\1", src.read_text())
    text = re.sub(r"(?m)^repeats:.*\n", "", text) + f"\nrepeats: {repeats}\n"
    path = dest / f"soak_{src.stem}.yaml"
    path.write_text(text)
    plan = P.load(path, allow_long=True)
    return path, repeats, plan.total_s


def vm_rss_kb(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def rss_by_name(rig_pid: int) -> dict[str, int]:
    out: dict[str, int] = {}
    for pid in sorted(session_members(rig_pid)):
        kb = vm_rss_kb(pid)
        if kb is None:
            continue
        name = (
            "rig"
            if pid == rig_pid
            else "resource_tracker"
            if "resource_tracker" in cmdline(pid)
            else comm(pid)
        )
        out[name if name not in out else f"{name}[{pid}]"] = kb
    out["total"] = sum(out.values())
    return out


def _stats(xs: list[float]) -> dict[str, float | None]:
    def med(v: list[float]) -> float | None:
        return round(statistics.median(v), 4) if v else None

    def mean(v: list[float]) -> float | None:
        return round(statistics.fmean(v), 4) if v else None

    first, last = xs[:10], xs[-10:]
    mf, ml = med(first), med(last)
    change = round(100.0 * (ml - mf) / mf, 2) if mf and ml is not None else None
    return {
        "first10_median": mf,
        "last10_median": ml,
        "first10_mean": mean(first),
        "last10_mean": mean(last),
        "median_change_pct": change,
        "n": len(xs),
    }


def _line_overheads(run: RigRun, planned: list[float]) -> list[float]:
    """Wall seconds between consecutive step lines minus the later step's settle + measure."""
    times: dict[int, float] = {}
    for t, line in list(run.out):
        m = STEP_LINE.match(line)
        if m:
            times.setdefault(int(m.group(1)), t)
    return [times[k] - times[k - 1] - planned[k - 1] for k in sorted(times) if k - 1 in times]


def _session_figures(h5: Path) -> dict:
    import rig.session as S

    with S.open(h5) as s:
        summary = s.summary
        state = s.state
        events = s.events
    done = summary[summary["status"] == "completed"]
    dur = (done["t_end_s"] - done["t_start_s"] - done["settle_s"] - done["measure_s"]).tolist()
    nxt = summary["t_start_s"].shift(-1)
    gaps = (nxt - summary["t_end_s"]).iloc[: len(done)].dropna().tolist()
    cycles = (nxt - summary["t_start_s"]).iloc[: len(done)].dropna().tolist()
    lag = done["twin_lag_s"].dropna().tolist()
    ev = {
        k: json.loads(m)
        for k, m in zip(events["kind"], events["message"])
        if k in ("acquisition", "twin")
    }
    return {
        "steps_done": int(state["steps_done"]),
        "samples": int(state["samples"]),
        "status": str(state["status"]),
        "overhead": dur,
        "gaps": gaps,
        "cycles": cycles,
        "lag": lag,
        "invalid_samples": int(done["invalid_samples"].sum()),
        "events": ev,
    }


def report(
    run: RigRun,
    out: Path,
    planned: list[float],
    t0: float,
    base: dict[str, int] | None,
    rrd_before: int,
    final: bool,
    last_rss: tuple[float, dict[str, int]] | None,
) -> dict:
    """One JSON line's figures. At the end the processes are gone: RSS is the last sample taken
    while the run was whole (every 5 s), with its time."""
    rss = rss_by_name(run.pid) if not final else (last_rss[1] if last_rss else {})
    h5s, rrds = sorted(out.glob("*.h5")), sorted(out.glob("*.rrd"))
    doc: dict = {
        "t_min": round((time.monotonic() - t0) / 60.0, 2),
        "final": final,
        "loadavg": [round(x, 2) for x in os.getloadavg()],
    }
    if rss:
        doc["rss_kb"] = rss
        if final and last_rss:
            doc["rss_sampled_at_t_min"] = round((last_rss[0] - t0) / 60.0, 2)
        if base:
            doc["rss_growth_pct"] = {
                k: round(100.0 * (v - base[k]) / base[k], 2) for k, v in rss.items() if base.get(k)
            }
    if not h5s:
        return doc
    sf = _session_figures(h5s[-1])
    size = h5s[-1].stat().st_size
    # the saved stream in parts (X.rrd, X.part002.rrd, ...: rig.live.stream.SAVE_PART_S)
    rrd = sum(p.stat().st_size for p in rrds)
    doc["steps_done"], doc["status"] = sf["steps_done"], sf["status"]
    doc["step_overhead"] = {
        "summary_step_minus_settle_measure_s": _stats(sf["overhead"]),
        "summary_gap_to_next_step_s": _stats(sf["gaps"]),
        "summary_step_cycle_s": _stats(sf["cycles"]),
        "outside_line_interval_overhead_s": _stats(_line_overheads(run, planned)),
    }
    doc["twin_lag_s"] = {**_stats(sf["lag"]), "max": max(sf["lag"], default=None)}
    doc["session"] = {
        "h5_bytes": size,
        "samples": sf["samples"],
        "bytes_per_sample": round(size / max(sf["samples"], 1), 2),
        "outside_rrd_bytes": rrd,
        "outside_rrd_parts": len(rrds),
        "outside_rrd_growth_bytes": rrd - rrd_before,
    }
    warnings = sum("warning:" in line for _, line in run.out + run.err)
    doc["frames_lost"] = {
        "outside_warning_lines": warnings,
        "invalid_samples": sf["invalid_samples"],
    }
    acq, twin = sf["events"].get("acquisition"), sf["events"].get("twin")
    if acq is not None:
        doc["frames_lost"].update(
            {
                k: acq.get(k)
                for k in (
                    "can_missing",
                    "can_sync_skipped",
                    "can_bad_frames",
                    "can_invalid",
                    "flow_errors",
                    "can_sync_sent",
                    "can_sync_slots",
                )
            }
        )
        doc["frames_lost"]["acquisition_line"] = next(
            (line.strip() for _, line in run.out if line.startswith("acquisition:")), None
        )
    if twin is not None:
        doc["twin_lag_s"]["twin_max_lag_s"] = twin.get("twin_max_lag_s")
        doc["twin_lag_s"]["twin_steps_given_up"] = twin.get("twin_steps_given_up")
        doc["twin_lag_s"]["late_model_blocks_dropped"] = twin.get("late_model_blocks_dropped")
        st = twin.get("stream") or {}
        doc["rerun"] = {
            k: st.get(k)
            for k in (
                "dropped_blocks",
                "dropped_samples",
                "dropped_events",
                "errors",
                "failed",
                "sent_blocks",
            )
        }
    if final:
        clock = [line.strip() for _, line in run.out if line.startswith("clock")]
        doc["clock_line"] = clock[-1] if len(clock) > 1 else None
    return doc


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=120.0)
    ap.add_argument("--every-min", type=float, default=10.0)
    ap.add_argument("--protocol", default="sweep_200Hz.yaml")
    ap.add_argument("--clock", choices=("paced", "wall"), default=None)
    ap.add_argument("--out", default=None, help="keep the session here (default: a temp dir)")
    a = ap.parse_args()
    from rig.protocol import load as P

    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        out = Path(a.out) if a.out else work / "out"
        proto, repeats, rig_s = soak_protocol(P.resolve(a.protocol), a.minutes, work)
        planned = [s.settle_s + s.measure_s for s in P.load(proto, allow_long=True).steps]
        print(
            json.dumps(
                {
                    "protocol": str(proto.name),
                    "repeats": repeats,
                    "steps": len(planned),
                    "plan_rig_s": round(rig_s, 1),
                }
            ),
            flush=True,
        )
        args = [proto, "--twin", "--rerun", "save", "--allow-long", "--out", out]
        if a.clock:
            args += ["--clock", a.clock]
        t0 = time.monotonic()
        run = RigRun(args, cwd=work)
        base: dict[str, int] | None = None
        rrd_before = 0
        last_rss: tuple[float, dict[str, int]] | None = None
        try:
            next_t, next_rss = t0 + a.every_min * 60.0, t0
            while run.p.poll() is None:
                time.sleep(max(0.0, min(1.0, next_t - time.monotonic())))
                now = time.monotonic()
                if now >= next_rss:
                    rss, next_rss = rss_by_name(run.pid), now + 5.0
                    # the run is whole: all its processes up (as many as at the first line)
                    if len(rss) >= max(len(base or {}), 5):
                        last_rss = (now, rss)
                if time.monotonic() >= next_t and run.p.poll() is None:
                    doc = report(run, out, planned, t0, base, rrd_before, False, last_rss)
                    base = base or doc.get("rss_kb")
                    rrd_before = doc.get("session", {}).get("outside_rrd_bytes", rrd_before)
                    print(json.dumps(doc), flush=True)
                    next_t += a.every_min * 60.0
            rc = run.wait(60)
            doc = report(run, out, planned, t0, base, rrd_before, True, last_rss)
            doc["exit_code"] = rc
            if rc != 0:
                doc["stderr_tail"] = run.stderr[-2000:]
            print(json.dumps(doc), flush=True)
            return 0 if rc == 0 else 1
        finally:
            run.kill()


if __name__ == "__main__":
    sys.exit(main())
