"""drivers.core.timings: the phase trace benchmarks/startup.py reads, on with RIG_TIMINGS only."""

from __future__ import annotations

import os
import subprocess
import sys

from drivers.core.timings import enabled, timing_line


def test_enabled_by_a_non_empty_non_zero_value_only():
    assert not enabled({})
    assert not enabled({"RIG_TIMINGS": ""})
    assert not enabled({"RIG_TIMINGS": "0"})
    assert enabled({"RIG_TIMINGS": "1"})


def test_a_line_is_the_phase_and_two_numbers_the_reader_splits_on_spaces():
    line = timing_line("bench up", 12.34567, 0.5)
    assert line == "timing bench_up 12.3457 0.500\n"
    assert len(line.split()) == 4


def _stderr_of_mark(value: str | None) -> str:
    env = {k: v for k, v in os.environ.items() if k != "RIG_TIMINGS"}
    if value is not None:
        env["RIG_TIMINGS"] = value
    r = subprocess.run(
        [sys.executable, "-c", "from drivers.core.timings import mark; mark('connected')"],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    return r.stderr


def test_mark_writes_its_line_with_the_trace_on_and_nothing_without():
    assert _stderr_of_mark(None) == ""
    out = _stderr_of_mark("1")
    assert out.startswith("timing connected ") and out.endswith("\n")
