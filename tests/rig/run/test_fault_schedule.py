"""The simulated rig's fault schedule from the rig file (simulation.faults): every fault the
simulators support can be rehearsed from the command line, and a channel invalid for a whole
measurement is never a silent success (trip, or invalid_data and exit 4)."""

from __future__ import annotations

import contextlib
import json

import numpy as np
import pytest
import yaml

from drivers.bench.rigfile import CHECK_NAMES
from click.testing import CliRunner

from drivers.bench.rigfile import RigFileError, builtin_path, load_rig
from drivers.bench.rigfile_sim import SIM_FAULTS
from rig import session as S
from rig.cli.run import run


def rig_file(tmp_path, faults=(), **top):
    d = yaml.safe_load(builtin_path().read_text())
    d["simulation"]["faults"] = list(faults)
    # the schedule's times are for the steps: no commissioning probe before them (its ~1 s of
    # acquisition would move every fault before the first step; rig/run/probe.py)
    d["checks"] = {n: {"commissioning": "off"} for n in CHECK_NAMES}
    d.update(top)
    f = tmp_path / "rig.yaml"
    f.write_text(yaml.safe_dump(d))
    return f


def run_smoke(tmp_path, f, clock="fast"):
    res = CliRunner().invoke(
        run,
        [
            "smoke.yaml",
            "--clock",
            clock,
            "--rig",
            str(f),
            "--rerun",
            "off",
            "--no-twin",
            "--out",
            str(tmp_path / "s"),
        ],
    )
    path = next((tmp_path / "s").glob("*.h5"))
    return res, path


@pytest.mark.parametrize("clock", ["fast", "paced", "wall"])
def test_at_s_counts_from_the_run_start_on_every_clock(tmp_path, clock):
    """On the wall clock rig time runs on while the rig connects (~3 s here): a fault at 1.0 s
    fired during the connect, before the first step, and docs/simulation.md's own example
    (at_s: 3.0) failed the connect. It counts from the start of acquisition on every clock."""
    f = rig_file(tmp_path, [{"at_s": 1.0, "instrument": "flowmeter", "fault": "sensor_fault"}])
    res, path = run_smoke(tmp_path, f, clock)
    assert res.exit_code == 4, res.output  # the steps after the fault: invalid flow
    with S.open(path) as s:
        ev = s.events
        fired = float(ev.loc[ev["kind"] == "fault_injected", "t_s"].iloc[0])
        armed = float(ev.loc[ev["kind"] == "fault_schedule", "t_s"].iloc[0])
        connected = float(ev.loc[ev["kind"] == "generator_connect", "t_s"].iloc[0])
        start = float(s.summary["t_start_s"].iloc[0])
        assert connected <= armed <= start  # armed after the connect, before the first step
        if clock == "wall":  # the schedule's 50 ms poll, and a busy machine's scheduling
            assert 1.0 <= fired - armed <= 1.5, (fired, armed)
        else:  # virtual time: the fault at its instant
            assert fired - armed == pytest.approx(1.0, abs=0.002), (fired, armed)
        assert list(s.summary["status"])[0] == "completed"


def test_flow_meter_sensor_fault_marks_every_step_and_exits_4(tmp_path):
    f = rig_file(tmp_path, [{"at_s": 0.0, "instrument": "flowmeter", "fault": "sensor_fault"}])
    res, path = run_smoke(tmp_path, f)
    assert res.exit_code == 4, res.output
    assert "completed with invalid data" in res.output
    with S.open(path) as s:
        assert s.status == "completed_with_invalid_data" and s.steps_done == 3
        assert list(s.summary["status"]) == ["invalid_data"] * 3
        ev = s.events
        assert (ev["kind"] == "invalid_data").sum() == 3
        assert (ev["kind"] == "fault_injected").sum() == 1
        assert (
            "flowmeter: sensor_fault" in ev.loc[ev["kind"] == "fault_injected", "message"].iloc[0]
        )


def test_flow_invalid_trips_when_the_rig_file_says_so(tmp_path):
    f = rig_file(
        tmp_path,
        [{"at_s": 0.0, "instrument": "flowmeter", "fault": "sensor_fault"}],
        when_invalid={"flow": "trip"},
    )
    res, path = run_smoke(tmp_path, f)
    assert res.exit_code == 3, res.output
    assert "channel invalid: flow" in res.output
    with S.open(path) as s:
        assert s.status == "aborted" and s.steps_done == 0


def test_a_silent_pressure_node_at_its_time_trips_the_run(tmp_path):
    f = rig_file(tmp_path, [{"at_s": 0.9, "instrument": "p_h", "fault": "silent"}])
    res, path = run_smoke(tmp_path, f)
    assert res.exit_code == 3, res.output
    assert "sensor silent" in res.output and "p_h" in res.output
    with S.open(path) as s:
        ev = s.events
        t_fault = float(ev.loc[ev["kind"] == "fault_injected", "t_s"].iloc[0])
        t_trip = float(ev.loc[ev["kind"] == "trip", "t_s"].iloc[0])
        # fired at its rig time (to a SYNC period), and the trip after it, within the rig
        # file's 0.5 s sensor timeout plus the master's 0.3 s TPDO-silence window
        assert 0.9 <= t_fault < 0.9 + 0.01 and t_fault < t_trip < t_fault + 0.85


def test_p_h_driven_beyond_its_range_trips_over_pressure_at_that_sample(tmp_path):
    """Issue 26: +10 MPa on p_h (beyond the simulated Danfoss' -1..100 bar range: its status
    says overrange, b1) against smoke's 4 MPa limit. It trips as over-pressure at the first
    over-range sample, not as 'sensor silent' 0.5 s later (what it did); the trip's time is that
    sample's time as recorded."""
    f = rig_file(
        tmp_path,
        [{"at_s": 0.4, "instrument": "plant", "fault": "pressure_offset_p_h", "value": 10e6}],
    )
    res, path = run_smoke(tmp_path, f)
    assert res.exit_code == 3, res.output
    assert "over-pressure: p_h:" in res.output and "reported over range" in res.output
    assert "sensor range -0.1..10 MPa" in res.output and "sensor silent:" not in res.output
    with S.open(path) as s:
        ev = s.events
        t_fault = float(ev.loc[ev["kind"] == "fault_injected", "t_s"].iloc[0])
        trip = ev.loc[ev["kind"] == "trip"].iloc[0]
        assert "over-pressure" in trip["message"]
        ch = s.channel(0, "p_h")
    bad = np.flatnonzero(~ch.valid)
    assert bad.size, "no over-range sample recorded"
    t_bad = float(ch.t_s[bad[0]])
    # every sample before it valid (the pressure was in range), it after the fault fired (to a
    # SYNC period: the fault and the SYNC are stamped by two threads on one virtual clock)
    assert ch.valid[: bad[0]].all() and t_bad >= t_fault - 1e-3
    # the trip is at that very sample (both are rig times of one SYNC: exact)
    assert float(trip["t_s"]) == t_bad
    assert t_bad - t_fault < 0.05  # a generous budget: the old trip came 0.5 s later


@pytest.mark.parametrize(
    "entry, words",
    [
        ({"at_s": 1, "instrument": "valve", "fault": "silent"}, ["valve", "one of"]),
        ({"at_s": 1, "instrument": "p_h", "fault": "explode"}, ["explode", "silent"]),
        ({"at_s": 1, "instrument": "generator", "fault": "error"}, ["needs a value"]),
        ({"at_s": 1, "instrument": "p_h", "fault": "silent", "value": 3}, ["takes no value"]),
        ({"at_s": -1, "instrument": "p_h", "fault": "silent"}, ["at_s"]),
    ],
)
def test_bad_fault_entries_are_refused_naming_the_field(tmp_path, entry, words):
    f = rig_file(tmp_path, [entry])
    with pytest.raises(RigFileError) as e:
        load_rig(f)
    msg = str(e.value)
    assert str(f) in msg and "simulation.faults" in msg
    for w in words:
        assert w in msg


def test_every_fault_of_the_vocabulary_is_carried_out():
    """Each instrument/fault pair of SIM_FAULTS on a built simulation: none is unimplemented."""
    from drivers.core.clock import VirtualClock
    from drivers.bench.simulated import build
    from drivers.bench.faults import apply

    cfg, _t, _p = load_rig()
    with contextlib.ExitStack() as stack:
        sim = build(cfg, VirtualClock(), stack)
        targets = {
            "plant": sim.plant,
            **{
                k: v
                for k, v in sim.instruments.items()
                if k in ("generator", "amplifier", "flowmeter")
            },
        }
        targets.update(
            {k: sim.instruments["can"][k] for k in ("p_ch", "p_h", "p_l", "p_acc", "x_L", "i_coil")}
        )
        for inst, kinds in SIM_FAULTS.items():
            for fault, needs in kinds.items():
                value = None
                if needs is not None:
                    value = {"bad_frames": 3, "emcy": 0x5000, "error": -222, "exception": 4}.get(
                        fault, 1.0
                    )
                apply(targets, inst, fault, value)


@pytest.mark.parametrize("mute", ["generator", "amplifier"])
def test_a_mute_instrument_trips_and_the_other_one_is_safe_before_its_first_retry(tmp_path, mute):
    """The generator (amplifier) stops answering mid-run, then the pressure jumps over the limit
    (or the runner finds the generator mute first): a trip, and the safe state after it has the
    other part confirmed before the mute one's first attempt had ended, every attempt on record
    (issue 26: standby once waited for every generator retry)."""
    from drivers.bench.safe_state import SAFE_ATTEMPTS

    other = "amplifier" if mute == "generator" else "generator"
    faults = [
        {"at_s": 0.4, "instrument": mute, "fault": "drop_replies", "value": 1e6},
        {"at_s": 0.45, "instrument": "plant", "fault": "pressure_offset_p_h", "value": 5e6},
    ]
    res, path = run_smoke(tmp_path, rig_file(tmp_path, faults))
    assert res.exit_code == 3, res.output
    with S.open(path) as s:
        assert s.status == "aborted" and "trip" in s.reason, s.reason
        ev = s.events
        recs = [json.loads(m) for m in ev.loc[ev["kind"] == "safe_state_attempts", "message"]]
    after = next(r for r in recs if r["when"] == "after the trip")["attempts"]
    tries = [a for a in after if a["part"] == mute]
    [done] = [a for a in after if a["part"] == other]
    assert done["ok"] and done["t_end_ms"] < tries[0]["t_end_ms"], after
    assert [a["attempt"] for a in tries] == list(range(1, SAFE_ATTEMPTS + 1))
    assert not any(a["ok"] for a in tries)
