"""A CI-sized soak (issue 15, "Runs that last hours"): 310 short steps on the simulated rig in
--fast, in this process, with this process's memory sampled every 50 steps: the session file
is complete and the resident memory does not grow with the steps. (The long real-time soak, with
the twin and the stream, is benchmarks/soak.py.)"""

from __future__ import annotations

import re
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

from drivers.bench.rig import Rig
from rig import session as S
from rig.protocol import load as P
from rig.run import runner as R

#: 5 frequencies x 62 repeats = 310 steps of 0.02 s settle (the 0.01 s ramp in it) + 0.15 s
#: measure, 53 s of rig time. 0.15 s: the 15 Hz flow meter's readings are stamped anywhere in
#: their poll period (drivers/bench/rig.py), so two may be up to 2/15 s apart; with 0.1 s a step
#: sometimes had no flow reading (completed with invalid data)
SOAK = textwrap.dedent("""\
    name: ci_soak
    description: "CI soak: 310 short steps, 150-250 Hz repeated 62 times"
    limits: {max_pressure_mpa: 4.0, max_coil_current_a: 5.0, max_vpp_v: 8.0,
             min_frequency_hz: 1.0, max_frequency_hz: 450.0, max_load_kg: 18.0}
    defaults: {vpp_v: 4, accumulator_mpa: 0.4, load_kg: 0, settle_s: 0.02, measure_s: 0.15,
               ramp_s: 0.01}
    sweeps:
      - axis: frequency_hz
        values: [150, 175, 200, 225, 250]
        repeats: 62
    """)
N_STEPS = 310
EVERY = 50

#: RSS growth allowed from the sample after step 50 to the last (after step 300). Measured on
#: the simulated rig in --fast (2026-12, this machine, two runs each): +4.6 and +4.9 MB over
#: those 250 steps with the SYNC producer's port of the simulated bus not listening (patched in
#: for the measurement), and +105 MB (~0.42 MB a step, linear) as it is: the in-process
#: simulated bus queues every frame for that port, which never reads. 30 MB: six times the
#: first, well under the second.
MAX_GROWTH_KB = 30 * 1024

_STEP = re.compile(r"^\[\s*(\d+)/\d+\] ")


def _rss_kb() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise AssertionError("no VmRSS in /proc/self/status")


@dataclass(frozen=True)
class Soak:
    path: Path
    status: str
    reason: str
    rss_kb: dict[int, int]  # after step N (every EVERY steps): this process's VmRSS


@pytest.fixture(scope="module")
def soak(tmp_path_factory) -> Soak:
    """The soak, run once for the tests below."""
    tmp = tmp_path_factory.mktemp("soak")
    plan = P.parse(SOAK, tmp / "ci_soak.yaml")
    assert len(plan.steps) == N_STEPS
    rss: dict[int, int] = {}

    def echo(line: str) -> None:
        m = _STEP.match(line)
        if m and int(m.group(1)) % EVERY == 0:
            rss[int(m.group(1))] = _rss_kb()

    out = R.Runner(
        plan, Rig.open(None, fast=True), out_dir=tmp, yes=True, live=None, echo=echo, progress=False
    ).run()
    return Soak(Path(out.path), out.status, out.reason, rss)


def test_310_short_steps_complete_the_file(soak):
    assert soak.status == "completed", soak.reason
    with S.open(soak.path) as s:
        assert s.status == "completed"
        assert s.n_steps == N_STEPS and s.steps_done == N_STEPS
        t = s.summary
        assert len(t) == N_STEPS and (t["status"] == "completed").all()
        assert (t["n_samples"] > 0).all()


# (found leaking, 103.5 MB over these steps: the SYNC bus's hub port queued every frame of the bus)
def test_rss_does_not_grow_over_310_steps(soak):
    rss = soak.rss_kb
    assert sorted(rss) == list(range(EVERY, N_STEPS + 1, EVERY))
    growth = rss[max(rss)] - rss[EVERY]
    assert growth < MAX_GROWTH_KB, (
        f"RSS grew {growth / 1024:.1f} MB from step {EVERY} to {max(rss)}: {rss}"
    )
