"""No false alarm: on the built-in simulated rig every shipped protocol passes every commissioning
check (at its first step's accumulator pressure and load, with its limits), quiet and with one
core busy; and a whole run's session records the checks passed."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from rig.protocol import load as protocol
from rig.protocol.limits import effective_limits
from rig.run.probe import check_rig

ROOT = Path(__file__).resolve().parents[3]
PROTOCOLS = sorted((ROOT / "protocols").glob("*.yaml"))


@pytest.fixture(scope="module")
def fast_rig():
    import model

    model.warm_up()  # (before connect: loading the kernel holds the GIL ~1 s)
    from drivers.bench.rig import Rig

    rig = Rig.open(None, fast=True)
    try:
        yield rig
    finally:
        rig.close()


def _failed(res) -> list[str]:
    return [c.line() for c in res.checks if not c.ok]


@pytest.mark.parametrize("path", PROTOCOLS, ids=lambda p: p.stem)
def test_every_shipped_protocol_passes_the_checks(fast_rig, path):
    plan = protocol.load(path)
    sp = plan.steps[0].setpoints
    fast_rig.set_accumulator(sp.accumulator_mpa * 1e6)
    fast_rig.set_load(sp.load_kg)
    res = check_rig(fast_rig, effective_limits(plan, fast_rig.config))
    assert len(res.checks) == 13 and not _failed(res), _failed(res)
    assert res.refusal is None and res.probe is not None


def test_the_checks_and_monitors_pass_with_one_core_busy_on_the_paced_clock(tmp_path):
    """A whole smoke run on the paced clock beside a CPU-bound process: the commissioning
    checks pass and every step is plausible on every monitor."""
    import model

    model.warm_up()
    import rig.session as S
    from drivers.bench.rig import Rig
    from rig.run.runner import Runner

    plan = protocol.load(ROOT / "protocols/smoke.yaml")
    lines: list[str] = []
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        with Rig.open(None, paced=True) as rig:
            out = Runner(plan, rig, out_dir=tmp_path, progress=False, echo=lines.append).run()
    finally:
        hog.kill()
        hog.wait()
    assert out.status == "completed", out.reason
    assert "commissioning: 13/13 checks passed" in lines
    with S.open(out.path) as s:
        cols = s.summary[[f"plausible_{n}" for n in ("flow", "pressure", "current", "velocity")]]
    assert (cols.to_numpy() == 1.0).all(), cols


def test_a_whole_smoke_run_records_the_checks_passed(tmp_path):
    import h5py

    import model

    model.warm_up()
    from drivers.bench.rig import Rig
    from rig.run.runner import Runner

    plan = protocol.load(ROOT / "protocols/smoke.yaml")
    lines: list[str] = []
    with Rig.open(None, fast=True) as rig:
        out = Runner(plan, rig, out_dir=tmp_path, progress=False, echo=lines.append).run()
    assert out.status == "completed", out.reason
    assert "commissioning: 13/13 checks passed" in lines
    with h5py.File(out.path, "r") as f:
        rows = f["commissioning/checks"][:]
    assert len(rows) == 13 and {r["result"] for r in rows} == {b"pass"}
    # the report's lines on them (rig/offline/report_checks.py)
    import rig.session as S
    from rig.offline.report_checks import checks_notes

    with S.open(out.path) as s:
        notes = checks_notes(s)
    assert notes[0] == "commissioning checks: 13 passed, 0 failed, 0 off"
    assert "plausibility flow: plausible in 3 of 3 step(s)" in notes


def test_a_check_turned_off_is_recorded_and_not_run(tmp_path):
    import yaml

    from drivers.bench.rig import Rig
    from drivers.bench.rigfile import builtin_path

    doc = yaml.safe_load(builtin_path().read_text())
    doc["checks"] = {"current": {"commissioning": "off"}}
    f = tmp_path / "rig.yaml"
    f.write_text(yaml.safe_dump(doc))
    with Rig.open(f, fast=True) as rig:
        res = check_rig(rig, effective_limits(protocol.load(PROTOCOLS[0]), rig.config))
    assert "current" not in {c.name for c in res.checks} and len(res.checks) == 12
    (off,) = [r for r in res.rows() if r["result"] == "off"]
    assert off["check"] == "current"


def _meter_off_by_ten(tmp_path, each_step: str) -> Path:
    """The built-in rig with the meter's readings x10 and the commissioning's flow check off:
    only the per-step monitor is left to see it."""
    import yaml

    from drivers.bench.rigfile import builtin_path

    doc = yaml.safe_load(builtin_path().read_text())
    doc["calibration"] = {"flow": {"scale": 10.0, "units": "m^3/s"}}
    doc["checks"] = {"flow": {"commissioning": "off", "each_step": each_step}}
    f = tmp_path / f"rig_{each_step}.yaml"
    f.write_text(yaml.safe_dump(doc))
    return f


@pytest.mark.parametrize("each_step", ["trip", "warn", "suspend"])
def test_the_per_step_monitor_trips_or_warns_on_a_meter_off_by_ten(tmp_path, each_step):
    import model

    model.warm_up()
    import rig.session as S
    from drivers.bench.rig import Rig
    from rig.run.runner import Runner

    text = (ROOT / "protocols/smoke.yaml").read_text()
    if each_step == "suspend":  # re-run once, then the run gives up
        text = text.replace(
            "  ramp_s: 0.05\n",
            "  ramp_s: 0.05\n  suspend: {resume_after_s: 0.1, max_suspensions: 1}\n",
        )
    (tmp_path / "smoke.yaml").write_text(text)
    plan = protocol.load(tmp_path / "smoke.yaml")
    lines: list[str] = []
    with Rig.open(_meter_off_by_ten(tmp_path, each_step), fast=True) as rig:
        out = Runner(plan, rig, out_dir=tmp_path, progress=False, echo=lines.append).run()
    with S.open(out.path) as s:
        summary, events = s.summary, s.events
    if each_step == "trip":  # the first step's end: the run aborts, exit 3 (a trip)
        assert out.status == "aborted" and out.trip is not None and out.trip.kind == "plausibility"
        assert "step 1: plausibility check flow: flow meter" in out.reason
        assert out.steps_done == 0
    elif each_step == "suspend":  # held, re-run, held again: past max_suspensions, a trip
        assert out.status == "aborted" and out.trip is not None, out.reason
        assert "suspended more than max_suspensions = 1" in out.reason
        assert (events["kind"] == "suspended").sum() == 2 and out.steps_done == 0
        assert any("SUSPENDED step 1" in x and "plausibility check flow" in x for x in lines)
    else:  # every step warned and recorded, the session completed
        assert out.status == "completed", out.reason
        assert sum("plausibility check flow: flow meter" in x for x in lines) == 3
        assert list(summary["plausible_flow"]) == [0.0, 0.0, 0.0]
        assert list(summary["plausible_pressure"]) == [1.0, 1.0, 1.0]
        assert (events["kind"] == "plausibility").sum() == 3
        from rig.offline.report_checks import checks_notes

        with S.open(out.path) as s:
            assert "plausibility flow: NOT plausible in step(s) 1, 2, 3" in checks_notes(s)


def test_an_uncharged_accumulator_is_not_probed(fast_rig):
    fast_rig.set_accumulator(0.05e6)  # below the 0.1 MPa the probe needs
    try:
        res = check_rig(fast_rig, effective_limits(protocol.load(PROTOCOLS[0]), fast_rig.config))
    finally:
        fast_rig.set_accumulator(0.4e6)
    assert res.probe is None  # nothing was driven
    assert res.refusal is not None and res.refusal.instrument == "accumulator (p_acc)"
    assert "charge the accumulator" in res.refusal.line()
