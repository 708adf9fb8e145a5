"""The cylinder's stroke: `rig check` refuses a step that cannot fit, the runner re-centres (asks
the operator on a real rig) before a step that would not fit, and x_L near an end trips."""

from __future__ import annotations

import re
import textwrap

import numpy as np
import pytest
from click.testing import CliRunner

from drivers.bench.fake import A_L, FakeRig
from drivers.bench.rigfile import RigFileError, builtin_path, load_rig
from drivers.bench.stroke import travel_of
from rig import session as S
from rig.protocol import load as P
from rig.run import runner as R
from tests.rig.run.test_suspend import WarningListener


def rig_file(tmp_path, cylinder: str, position: str = "{node_id: 0x20}") -> str:
    """The built-in simulated rig with another cylinder (and position sensor)."""
    text = builtin_path().read_text()
    text = re.sub(r"(?m)^cylinder: .*$", f"cylinder: {cylinder}", text)
    text = re.sub(r"(?m)^position: .*$", f"position: {position}", text)
    p = tmp_path / "rig.yaml"
    p.write_text(text)
    return str(p)


def protocol_text(freqs="[150, 175, 200, 225]", vpp=6, settle=0.4, measure=0.5) -> str:
    return textwrap.dedent(f"""\
        name: stroke
        description: "stroke test"
        limits: {{max_pressure_mpa: 4, max_coil_current_a: 5, max_vpp_v: 8, min_frequency_hz: 1,
                  max_frequency_hz: 450, max_load_kg: 18}}
        defaults: {{vpp_v: {vpp}, bias_v: {vpp / 2}, accumulator_mpa: 0.4, load_kg: 0,
                    settle_s: {settle}, measure_s: {measure}, ramp_s: 0.1}}
        sweeps:
          - axis: frequency_hz
            values: {freqs}
        """)


def protocol(tmp_path, **kw) -> str:
    p = tmp_path / "p.yaml"
    p.write_text(protocol_text(**kw))
    return str(p)


def runner(tmp_path, rig, proto=None, **kw) -> R.Runner:
    plan = P.load(proto or protocol(tmp_path))
    kw.setdefault("echo", lambda line: None)
    if not rig.simulated:  # the accumulator charged as the protocols ask (0.4 MPa): the rig
        rig.acc_pa = 4e5  # checks p_acc after the prompt (rig.run.verify)
    return R.Runner(
        plan,
        rig,
        out_dir=tmp_path / "s",
        poll_s=0.0,
        progress=False,
        params_text="fake: 1\n",
        area_m2=A_L,
        **kw,
    )


def run(tmp_path, rig, proto=None, **kw):
    r = runner(tmp_path, rig, proto, **kw)
    return r.plan, r.run()


# ------------------------------------------------------------------------ the rig file
def test_the_travel_of_the_builtin_rig_and_the_defaults():
    c, _, _ = load_rig(None)
    tr = travel_of(c)
    assert (tr.low_end_m, tr.high_end_m) == (-0.04, pytest.approx(0.36))
    assert (tr.low_m, tr.high_m) == (pytest.approx(-0.035), pytest.approx(0.355))
    assert tr.recentre_to_m == 0.0
    # a rig file without a cylinder: the default, 0.1 m centred on x_L = 0 [A]
    default = type(c.cylinder)()
    assert default.stroke_m == 0.1 and default.margin_m == 0.005


def test_a_recentre_position_where_x_l_trips_is_refused(tmp_path):
    f = rig_file(tmp_path, "{stroke_m: 0.1, recentre_to_m: 0.048}")
    with pytest.raises(RigFileError, match="recentre_to_m"):
        load_rig(f)
    # the sensor's range narrows the travel: nothing left to move in is one clear line
    f = rig_file(tmp_path, "{stroke_m: 0.1}", "{node_id: 0x20, range_m: [0.045, 0.2]}")
    with pytest.raises(RigFileError, match="nothing left to move in"):
        load_rig(f)


# ------------------------------------------------------------------------ rig check
def test_rig_check_prints_each_steps_need_and_refuses_a_step_that_cannot_fit(tmp_path):
    from rig.cli.protocols import check

    proto = protocol(tmp_path)
    ok = CliRunner().invoke(check, [proto])
    assert ok.exit_code == 0, ok.output
    assert "stroke" in ok.output and "[m]" in ok.output
    assert re.search(r"stroke needed: up to 0\.1\d\d m a step", ok.output)
    small = rig_file(tmp_path, "{stroke_m: 0.1}")  # 0.045 m from mid-stroke to the trip limit
    bad = CliRunner().invoke(check, [proto, "--rig", small])
    assert bad.exit_code == 2
    lines = [ln for ln in bad.output.splitlines() if "needs" in ln]
    assert len(lines) == 4  # one line per step, each naming the need and what is available
    assert re.search(r"step 0 \(150 Hz.*needs 0\.\d+ m of stroke.*0\.045 m is available", lines[0])
    assert "Traceback" not in bad.output


# ------------------------------------------------------------------------ the position trip
def test_x_l_near_an_end_trips_with_the_reading_and_the_limit(tmp_path):
    # a real rig (the fake) whose piston moves faster than the model expects: at 25 Hz the
    # model's flow needs ~0.04 m over the step, the fake's x_L grows 0.12 m/s: past 0.355 m
    rig = FakeRig(simulated=False)
    proto = protocol(tmp_path, freqs="[25]", settle=2.0, measure=1.5)
    plan, out = run(tmp_path, rig, proto, confirm=lambda text: True)
    assert out.status == "aborted"
    assert out.trip is not None and out.trip.kind == "position limit"
    assert re.search(r"x_L = 0\.355\d m above 0\.3550 m .*end stop at 0\.3600 m", out.reason)
    assert out.trip.limit == pytest.approx(0.355)
    assert "generator" not in out.safe_state_errors  # the safe state ran, cleanly
    assert not rig.gen["on"] and not rig.amp_on


# ------------------------------------------------------------------------ re-centring
def short_rig(tmp_path) -> FakeRig:
    """A real rig (the fake) with 0.2 m of stroke: trips outside -0.035 .. 0.155 m."""
    f = rig_file(tmp_path, "{stroke_m: 0.2, low_end_m: -0.04, recentre_to_m: 0.0}")
    return FakeRig(simulated=False, rig_file=f)


def operator(rig, asked, moves=True, declines=False):
    """The test as the operator: confirms the protocol's prompts; asked to re-centre, notes
    the question and pushes the piston back (the fake's x_L to 0), or not, or declines."""

    def confirm(text):
        if "re-centre" not in text:
            return True
        asked.append(text)
        if moves:
            rig.recentre()
        return not declines

    return confirm


def test_a_real_rig_asks_to_recentre_before_a_step_that_would_not_fit(tmp_path):
    rig = short_rig(tmp_path)  # each 0.9 s step at 6 Vpp moves x_L 0.108 m
    asked: list[str] = []
    plan, out = run(tmp_path, rig, confirm=operator(rig, asked))
    assert out.status == "completed", out.reason
    # after each step only 0.155 - 0.108 m is left: every step but the first is re-centred
    assert len(asked) == 3
    assert re.match(r"  operator: re-centre the cylinder \(x_L now 0\.10\d m of -0\.040", asked[0])
    assert "press Enter" in asked[0]
    names = rig.names()
    assert names.count("drive_off") == 3 and "recentre" in names  # (the fake's operator)
    with S.open(out.path) as s:
        ev = s.events
        msgs = ev.loc[ev["kind"] == "stroke", "message"].tolist()
    assert sum("re-centred by the operator" in m for m in msgs) == 3


def test_with_yes_nobody_is_there_to_recentre_and_the_run_trips_before_the_step(tmp_path):
    rig = short_rig(tmp_path)
    plan, out = run(tmp_path, rig, yes=True)
    assert out.status == "aborted" and out.trip is not None and out.trip.kind == "stroke"
    assert "--yes asks no one" in out.reason and "step 1 needs" in out.reason
    assert out.steps_done == 1  # the first step fitted
    assert not rig.gen["on"] and not rig.amp_on


def test_a_recentre_that_did_not_happen_trips(tmp_path):
    rig = short_rig(tmp_path)
    asked: list[str] = []
    plan, out = run(tmp_path, rig, confirm=operator(rig, asked, moves=False))
    assert out.status == "aborted" and out.trip is not None and out.trip.kind == "stroke"
    assert "was not re-centred" in out.reason and len(asked) == 1


def test_a_declined_recentre_aborts(tmp_path):
    rig = short_rig(tmp_path)
    plan, out = run(tmp_path, rig, confirm=operator(rig, [], declines=True))
    assert out.status == "aborted" and "declined to re-centre" in out.reason


def test_the_direction_is_learnt_from_the_data(tmp_path):
    """A bench whose x_L falls under positive flow: after the first step the runner plans
    towards the low end (planning upwards, the third step would run into the low limit)."""
    f = rig_file(tmp_path, "{stroke_m: 0.6, recentre_to_m: 0.0}")  # trips outside +-0.295 m
    rig = FakeRig(simulated=False, rig_file=f)
    rig.V_PER_VPP = -0.02  # x_L: 0, -0.108, -0.216, ...
    asked: list[str] = []
    plan, out = run(tmp_path, rig, confirm=operator(rig, asked))
    assert out.status == "completed", out.reason
    assert len(asked) == 1 and "x_L now -0.21" in asked[0]


def test_steps_that_ran_over_the_models_travel_make_the_next_needs_larger(tmp_path):
    """A real rig (the fake) whose piston runs ~10x the model's travel at 25 Hz (as a starved
    runner's drive on for longer, or a bench with more flow than the model, would): from the
    first step on the runner asks for the needs scaled by that, and re-centres before the
    step that would run into the end (planned from the model alone, step 3 trips at 0.355 m)."""
    rig = FakeRig(simulated=False)  # 0.108 m a step; the model's need ~0.01 m
    asked: list[str] = []
    proto = protocol(tmp_path, freqs="[25, 25.5, 26, 26.5, 27]")
    plan, out = run(tmp_path, rig, proto, confirm=operator(rig, asked))
    assert out.status == "completed", out.reason
    assert len(asked) == 1 and "x_L now 0.32" in asked[0]  # before step 3, x_L 3 x 0.108 m
    assert re.search(r"the last steps ran \d+\.\d\d times the model's travel", asked[0])


class SlowTwin(WarningListener):
    """A listener whose step results come late: before a step's prompts the runner waits for
    them (up to seconds), the last step's drive still on."""

    def __init__(self, late_polls: int) -> None:
        super().__init__(lambda i, attempt, k: False)
        self.late_polls, self.asked = late_polls, 0

    def result_ready(self, step):
        self.asked += 1
        return self.asked > self.late_polls


def test_the_drive_goes_off_while_the_runner_waits_to_ask(tmp_path):
    """Real rig: the wait for a late twin before a step's prompts does not pump the piston on
    (0.5 s at 6 Vpp would be 0.06 m of stroke)."""
    rig = FakeRig(simulated=False)
    proto = protocol_text(freqs="[200]").replace("axis: frequency_hz", "axis: load_kg")
    proto_path = tmp_path / "p2.yaml"
    proto = proto.replace("load_kg: 0,", "load_kg: 0, frequency_hz: 200,")
    proto_path.write_text(proto.replace("values: [200]", "values: [0, 2]"))
    plan, out = run(tmp_path, rig, str(proto_path), live=SlowTwin(50), confirm=operator(rig, []))
    assert out.status == "completed", out.reason
    with S.open(out.path) as s:
        ev = s.events
        early = ev[ev["message"].str.contains("drive off while the runner waited")]
        assert list(early["step"]) == [1]
        x = s.channel(1, "x_L")
        t_on = float(
            ev[(ev["step"] == 1) & ev["message"].str.startswith("drive on")]["t_s"].iloc[0]
        )
    wait = x.t_s < t_on  # from step 1's start to its drive back on: the wait and the prompt
    # on this virtual clock the wait costs no rig time (the runner holds it: rig/run/drive.py
    # passing), so the piston cannot run on here; on a real rig's wall clock it would, and the
    # drive went off at once (the event above)
    assert wait.sum() >= 1
    # the runner sees the step open at its first poll: the fake's 10 ms at 0.12 m/s, 1.2 mm
    assert np.ptp(x.value[wait]) < 3e-3


def test_a_prompt_that_moves_the_piston_teaches_no_direction(tmp_path):
    """An accumulator recharge restarts the hydraulics (on the served bench x_L goes back to 0):
    that jump is not the step's motion (it once made the runner plan downwards and refuse)."""
    rig = short_rig(tmp_path)
    asked: list[str] = []
    recentre_prompt = operator(rig, asked)

    def confirm(text):
        if "accumulator" in text:
            rig.recentre()  # the recharge: the piston back to x_L = 0
            m = re.search(r"([0-9.]+) MPa", text)  # ... and charged as asked (rig.run.verify)
            rig.acc_pa = float(m.group(1)) * 1e6 if m else rig.acc_pa
            return True
        return recentre_prompt(text)

    proto = protocol_text(freqs="[200]").replace("axis: frequency_hz", "axis: accumulator_mpa")
    proto = proto.replace("accumulator_mpa: 0.4,", "frequency_hz: 200,")
    p = tmp_path / "acc.yaml"
    p.write_text(proto.replace("values: [200]", "values: [0.4, 0.6]"))
    plan, out = run(tmp_path, rig, str(p), confirm=confirm)
    assert out.status == "completed", out.reason
    assert asked == []  # the recharge left the room the step needs


def recharging(rig):
    """The operator of an accumulator prompt: the recharge restarts the hydraulics (x_L back to
    0, as on the served bench) and charges as asked; at once, before the runner polls again."""

    def confirm(text):
        if m := re.search(r"accumulator to ([0-9.]+) MPa", text):
            rig.recentre()
            rig.acc_pa = float(m.group(1)) * 1e6
        return True

    return confirm


def test_a_recharge_before_the_steps_first_poll_is_not_the_last_steps_travel(tmp_path):
    """The last step's travel ends when the next step opens, before its prompts: the operator's
    recharge (x_L to 0) is not counted in how far the step ran over the model's travel (counted,
    it made that 0 here; on the served bench 24.78 from a recharge at x_L ~0.15 m, and the
    sweep tripped on `stroke`)."""
    rig = FakeRig(simulated=False)  # 0.108 m a step at any frequency; the model's ~0.01 m
    proto = protocol_text(freqs="[25]").replace("axis: frequency_hz", "axis: accumulator_mpa")
    proto = proto.replace("accumulator_mpa: 0.4,", "frequency_hz: 25,")
    p = tmp_path / "acc.yaml"
    p.write_text(proto.replace("values: [25]", "values: [0.4, 0.6, 0.4]"))
    r = runner(tmp_path, rig, str(p), confirm=recharging(rig))
    out = r.run()
    assert out.status == "completed", out.reason
    # learnt after steps 0 and 1: 0.108 m against the model's ~0.01 m at 25 Hz, ~10x (the
    # model's travel is the model's, not the fake's: a wide band around it)
    assert len(r.stroke.overruns) == 2 and all(5 < o < 20 for o in r.stroke.overruns)


def test_the_wait_for_a_fresh_x_l_naps_the_runners_poll_interval(tmp_path, monkeypatch):
    """After a prompt the keeper polls until an x_L newer than the prompt has come, with the
    Runner's nap between polls (poll_s, 0 here; at most 10 ms), not a fixed 10 ms of wall
    time per poll (rig time on a virtual clock passes by polling)."""
    from types import SimpleNamespace

    from rig.run import stroke

    naps: list[float] = []
    clock = SimpleNamespace(monotonic=stroke.time.monotonic, sleep=naps.append)
    monkeypatch.setattr(stroke, "time", clock)
    rig = FakeRig(simulated=False)
    plan, out = run(tmp_path, rig, yes=True)  # (it trips at step 2: --yes cannot re-centre)
    assert naps and set(naps) == {0.0}


def test_the_simulated_operator_keeps_the_piston_off_the_end_while_the_runner_waits(tmp_path):
    """Simulated rig (the fake): 4 s of waiting for a late twin before a step's prompts, the
    drive on (0.48 m at 0.12 m/s, past the 0.355 m limit, were it rig time): the run completes,
    the piston re-centred before every step. (On a virtual clock the wait now costs no rig time
    at all, rig/run/drive.py passing: the operator's re-centre meanwhile is a second guard.)"""
    rig = FakeRig()
    proto = protocol_text(freqs="[200]").replace("axis: frequency_hz", "axis: load_kg")
    proto = proto.replace("load_kg: 0,", "load_kg: 0, frequency_hz: 200,")
    p = tmp_path / "p2.yaml"
    p.write_text(proto.replace("values: [200]", "values: [0, 2]"))
    plan, out = run(tmp_path, rig, str(p), live=SlowTwin(400))
    assert out.status == "completed", out.reason
    assert rig.names().count("recentre") >= len(plan)  # before each step
    with S.open(out.path) as s:
        x = np.concatenate([s.channel(i, "x_L").value for i in range(len(plan))])
    assert np.nanmax(np.abs(x)) < 0.355  # never near the end
