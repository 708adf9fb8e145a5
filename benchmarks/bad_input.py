"""How fast bad input is refused: `rig check` and `rig run --fast` on every bad protocol of
tests/rig/cli/test_bad_input.py (billion laughs, 5000 nested lists, random bytes, .inf, 1.0e+300,
NaN values, NaN bias, a 1e12 protocol against the rig, 25 h) and the worst plan (MAX_STEPS
steps, the last above the rig's load limit), and the strict reader alone on the largest
documents it takes. Prints one JSON object.

    python benchmarks/bad_input.py [--repeat 3]

- session_files: each damaged session (truncated, corrupted, crafted, foreign, random) given to
  report, replay, fit, sessions, export and trend: best wall time (target < 10 s) and exit code.
- cli: per case and command, the best of `--repeat` wall times of the whole process (start,
  imports, refusal, exit; target < 2 s) and its exit code (2 expected). The good smoke.yaml is
  timed with `rig check` for comparison (the imports are most of every figure).
- reader_max_nodes_s: model.yamlsafe.load_text on a list of MAX_NODES - 3 numbers (the node
  bound: the most work a document can ask of it); reader_1mb_s: on 1 MB (the size bound) of
  long text lines; best of --repeat.
The machine's load average is reported too: other processes share its cores.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from model import yamlsafe  # noqa: E402
from rig.protocol.schema import MAX_STEPS  # noqa: E402
from tests.rig.cli.test_bad_input import CASES, SMOKE, Case, write_case  # noqa: E402
from tests.rig.session.test_files import BAD, COMMANDS, write_session  # noqa: E402

# MAX_STEPS steps (100 x MAX_STEPS/100); the load reaches 30 kg on the last ones: the built-in
# rig allows 25 (the protocol 30), so the check expands every step before it refuses
WORST = SMOKE.replace("max_load_kg: 18.0", "max_load_kg: 30").replace(
    "  - axis: frequency_hz\n    values: [150, 200]\n  - axis: load_kg\n    values: [2]\n",
    f"  - axis: load_kg\n    values: {{start: 0, stop: 30, num: {MAX_STEPS // 100}}}\n"
    f"    inner: {{axis: frequency_hz, values: {{start: 100, stop: 200, num: 100}}}}\n",
)


def wall(args: list[str], cwd: Path, repeat: int) -> tuple[float, int]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    best, code = float("inf"), -1
    for _ in range(repeat):
        t0 = time.perf_counter()
        r = subprocess.run(
            [sys.executable, "-m", "rig", *args],
            cwd=cwd,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        best, code = min(best, time.perf_counter() - t0), r.returncode
    return round(best, 3), code


def session_files(repeat: int) -> dict[str, dict[str, object]]:
    """Every damaged session of tests/rig/session/test_files.py given to every command that
    reads sessions: best wall time of the whole process (target < 10 s) and its exit code."""
    res: dict[str, dict[str, object]] = {}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        (tmp / "good").mkdir()
        good = write_session(tmp / "good")
        for damage, (make, _said) in sorted(BAD.items()):
            bad = tmp / f"{damage}.h5"
            make(good, bad)
            for command, args in sorted(COMMANDS.items()):
                argv = [x.format(f=bad, d=tmp) for x in args]
                s, c = wall(argv, tmp, repeat)
                res[f"{damage}-{command}"] = {"s": s, "exit": c}
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    out: dict[str, object] = {"load_avg": os.getloadavg()[0]}
    cli: dict[str, dict[str, object]] = {}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        good = tmp / "good.yaml"
        good.write_text(SMOKE)
        s, c = wall(["check", "-q", str(good)], tmp, a.repeat)
        cli["good_smoke"] = {"check_s": s, "check_exit": c}
        assert WORST != SMOKE
        cases = {**CASES, "worst_plan": Case(WORST, "", None, ())}
        for name, case in sorted(cases.items()):
            sub = tmp / name
            sub.mkdir()
            p = write_case(sub, case)
            cs, cc = wall(["check", "-q", str(p)], sub, a.repeat)
            rs, rc = wall(
                ["run", str(p), "--fast", "--rerun", "off", "--out", str(sub / "s")], sub, a.repeat
            )
            cli[name] = {
                "check_s": cs,
                "check_exit": cc,
                "run_s": rs,
                "run_exit": rc,
                "session_written": (sub / "s").exists(),
            }
    out["cli"] = cli
    out["session_files"] = session_files(a.repeat)
    dense = "x: [" + ", ".join(["1234.567"] * (yamlsafe.MAX_NODES - 3)) + "]\n"
    lines = "".join(f"k{i}: {'x' * 990}\n" for i in range(yamlsafe.MAX_BYTES // 1000 - 1))
    for key, text in (("reader_max_nodes", dense), ("reader_1mb", lines)):
        best = float("inf")
        for _ in range(a.repeat):
            t0 = time.perf_counter()
            yamlsafe.load_text(text)
            best = min(best, time.perf_counter() - t0)
        out[f"{key}_s"] = round(best, 3)
        out[f"{key}_bytes"] = len(text)
    out["worst_cli_s"] = max(v for c in cli.values() for k, v in c.items() if k.endswith("_s"))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
