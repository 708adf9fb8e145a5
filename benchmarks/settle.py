"""`settle: auto` against the fixed settle (issue 15): sweep_200Hz on the built-in simulated rig
in --fast (in-process Runner, no twin, no stream), once with its fixed settle and once with
`settle: auto` added to its defaults. Prints one JSON object.

    python benchmarks/settle.py [--protocol sweep_200Hz.yaml] [--tolerance-pct 0.5]

- time_ratio: the auto run's rig time of the steps / the fixed run's (the issue's target:
  <= 0.85, i.e. at least 15 % shorter)
- flow_diff_pct: every step's flow_lpm, auto against fixed, % of fixed (target: every |.| <= 1)
- median_abs_flow_diff_pct: the median of their |.| (target <= 0.2)
- settle_used_s: the settle each auto step used, and how many ended by the criterion
- fixed_settle_floor: with --fixed-settles S1,S2,..., the same protocol with every step's fixed
  settle_s set to each S (seconds): each run's time ratio and median / max |flow difference|
  against the protocol's own fixed settle. How far the flow still moves after a given settle,
  whatever decides it: no criterion that ends settling at S on average can do better than the
  fixed settle S
- fixed_repeat_*: with --repeat-fixed, a second fixed run against the first: the rig's own
  run-to-run spread of a step's flow (the simulated sensors' noise differs run to run), the floor
  under the auto-vs-fixed differences
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time

from drivers.bench.rig import Rig
from rig import session as S
from rig.protocol import load as P
from rig.run import runner as R


def run(plan: P.Plan, out_dir: str) -> dict:
    w0 = time.monotonic()
    out = R.Runner(
        plan,
        Rig.open(None, fast=True),
        out_dir=out_dir,
        yes=True,
        echo=lambda s: None,
        progress=False,
    ).run()
    wall = time.monotonic() - w0
    assert out.path is not None
    with S.open(out.path) as s:
        t = s.summary
        return {
            "status": out.status,
            "wall_s": wall,
            "rig_steps_s": out.rig_steps_s,
            "flow_lpm": [float(v) for v in t["flow_lpm"]],
            "settle_used_s": [float(v) for v in t["settle_used_s"]],
            "settle_by_criterion": [float(v) for v in t["settle_by_criterion"]],
        }


def auto_text(text: str, tol: float) -> str:
    """The protocol with `settle: auto` added to its defaults."""
    return text.replace(
        "defaults:\n", f"defaults:\n  settle: auto\n  settle_tolerance_pct: {tol}\n", 1
    )


def with_settle(text: str, settle_s: float) -> str:
    """The protocol with its defaults' settle_s set to settle_s (steps that set their own keep it)."""
    lines = text.splitlines(keepends=True)
    for i, line in enumerate(lines):
        if line.lstrip().startswith("settle_s:"):
            indent = line[: len(line) - len(line.lstrip())]
            lines[i] = f"{indent}settle_s: {settle_s}\n"
            return "".join(lines)
    raise SystemExit("the protocol has no settle_s line to replace")


def compare(runs: dict, ref: dict) -> dict:
    d = [100.0 * (q - f) / f for q, f in zip(runs["flow_lpm"], ref["flow_lpm"])]
    return {
        "time_ratio": runs["rig_steps_s"] / ref["rig_steps_s"],
        "median_abs_flow_diff_pct": statistics.median(abs(x) for x in d),
        "median_flow_diff_pct": statistics.median(d),
        "max_abs_flow_diff_pct": max(abs(x) for x in d),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--protocol", default="sweep_200Hz.yaml")
    ap.add_argument("--tolerance-pct", type=float, default=0.5)
    ap.add_argument("--repeat-fixed", action="store_true", help="a second fixed run (spread)")
    ap.add_argument("--fixed-settles", default="", help="e.g. 0.25,0.3: fixed settles to compare")
    a = ap.parse_args()
    fixed_plan = P.load(a.protocol)
    assert fixed_plan.text is not None and fixed_plan.source is not None
    auto_plan = P.parse(auto_text(fixed_plan.text, a.tolerance_pct), fixed_plan.source)
    with tempfile.TemporaryDirectory() as d:
        fixed = run(fixed_plan, d)
        auto = run(auto_plan, d)
        again = run(fixed_plan, d) if a.repeat_fixed else None
        floor = {
            f"{x:g}": compare(
                run(P.parse(with_settle(fixed_plan.text, x), fixed_plan.source), d), fixed
            )
            for x in (float(v) for v in a.fixed_settles.split(",") if v.strip())
        }
    diff = [100.0 * (q - f) / f for q, f in zip(auto["flow_lpm"], fixed["flow_lpm"])]
    ratio = auto["rig_steps_s"] / fixed["rig_steps_s"]
    med = statistics.median(abs(x) for x in diff)
    n_crit = int(sum(auto["settle_by_criterion"]))
    out = {
        "protocol": a.protocol,
        "tolerance_pct": a.tolerance_pct,
        "status": [fixed["status"], auto["status"]],
        "fixed_rig_steps_s": fixed["rig_steps_s"],
        "auto_rig_steps_s": auto["rig_steps_s"],
        "time_ratio": ratio,
        "shorter_pct": 100.0 * (1.0 - ratio),
        "flow_diff_pct": [round(x, 4) for x in diff],
        "max_abs_flow_diff_pct": max(abs(x) for x in diff),
        "median_abs_flow_diff_pct": med,
        "settle_used_s": [round(x, 4) for x in auto["settle_used_s"]],
        "mean_settle_used_s": statistics.fmean(auto["settle_used_s"]),
        "ended_by_criterion": f"{n_crit}/{len(diff)}",
        "wall_s": [fixed["wall_s"], auto["wall_s"]],
        "target": {"time_ratio_max": 0.85, "flow_diff_pct_max": 1.0, "median_max": 0.2},
    }
    if again is not None:
        rep = [100.0 * (q - f) / f for q, f in zip(again["flow_lpm"], fixed["flow_lpm"])]
        out["fixed_repeat_flow_diff_pct"] = [round(x, 4) for x in rep]
        out["fixed_repeat_max_abs_pct"] = max(abs(x) for x in rep)
        out["fixed_repeat_median_abs_pct"] = statistics.median(abs(x) for x in rep)
    if floor:
        out["fixed_settle_floor"] = floor
    out["fixed_flow_lpm"] = [round(x, 5) for x in fixed["flow_lpm"]]
    out["target_met"] = bool(ratio <= 0.85 and out["max_abs_flow_diff_pct"] <= 1.0 and med <= 0.2)
    print(json.dumps(out, indent=2, default=float))


if __name__ == "__main__":
    main()
