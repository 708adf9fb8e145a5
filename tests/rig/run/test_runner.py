"""The runner (rig/run/runner.py): walking a plan, the session it writes, trips, Ctrl-C, cleanup.

Most tests drive a small fake rig (same methods as drivers.bench.rig.Rig, synthetic signals on a
virtual clock that moves 10 ms per read_blocks call), so the logic is checked exactly and fast.
The last ones run the real built-in simulated rig in --fast mode.
"""

from __future__ import annotations

import dataclasses
import math
import re
import os
import signal
import textwrap

import numpy as np
import pytest

from drivers.core.blocks import Block
from drivers.core.errors import SensorSilent
from drivers.bench.rigfile import load_rig
from rig.protocol import load as P
from rig.run import runner as R
from rig import session as S
from drivers.bench.fake import A_L, CAN_CHANNELS, CHANNELS, FakeRig


def protocol_text(
    name="t",
    *,
    steps="[150, 200]",
    axis="frequency_hz",
    settle=0.2,
    measure=0.3,
    ramp=0.05,
    max_p=4.0,
    max_i=5.0,
    extra_defaults="",
    sweeps=None,
) -> str:
    sweeps = sweeps or f"  - axis: {axis}\n    values: {steps}\n"
    return (
        textwrap.dedent(f"""\
        name: {name}
        description: "runner test"
        limits:
          max_pressure_mpa: {max_p}
          max_coil_current_a: {max_i}
          max_vpp_v: 8.0
          min_frequency_hz: 1.0
          max_frequency_hz: 450.0
          max_load_kg: 18.0
        defaults:
          frequency_hz: 200
          vpp_v: 4
          accumulator_mpa: 0.4
          settle_s: {settle}
          measure_s: {measure}
          ramp_s: {ramp}
        {extra_defaults}
        sweeps:
        """)
        + sweeps
    )


def plan_of(text: str) -> P.Plan:
    return P.parse(text, "test.yaml")


def run_fake(tmp_path, text=None, rig=None, **kw):
    plan = plan_of(text or protocol_text())
    rig = rig or FakeRig()
    kw.setdefault("poll_s", 0.0)
    kw.setdefault("echo", lambda line: None)
    kw.setdefault("progress", False)
    r = R.Runner(plan, rig, out_dir=tmp_path / "s", params_text="fake: 1\n", area_m2=A_L, **kw)
    return plan, rig, r.run()


# --------------------------------------------------------------------------------------------
# a normal run


def test_completed_run_writes_every_step_channel_and_result(tmp_path):
    plan, rig, out = run_fake(tmp_path)
    assert out.status == "completed", out.reason
    assert out.steps_done == len(plan.steps) == 2
    with S.open(out.path) as s:
        assert s.status == "completed" and s.steps_done == 2
        summ = s.summary
        assert list(summ.index) == [0, 1] and set(summ["status"]) == {"completed"}
        assert s.files["protocol.yaml"] == plan.text
        assert s.files["rig.yaml"] == rig.rig_text
        assert s.files["parameters.yaml"] == "fake: 1\n"
        for i in range(2):
            df = s.step(i)
            assert set(df.columns) == set(CHANNELS)
            assert df["p_h"].count() > 300 and df["flow"].count() >= 4
        # flow from the displacement: the fake moves at exactly 0.02 m/s per Vpp; the ripple is
        # periodic and cancels over whole cycles (at 150 Hz the cycle is not a whole number of
        # 1 ms samples; the linear interpolation's leftover is < 1e-3 of the flow)
        want = A_L * FakeRig.V_PER_VPP * 4 * R.M3S_TO_LPM
        for i in range(2):
            assert summ.loc[i, "flow_lpm"] == pytest.approx(want, rel=1e-3)
            assert summ.loc[i, "flow_meter_lpm"] == pytest.approx(want, rel=1e-12)
            assert summ.loc[i, "p_acc_mean_mpa"] == pytest.approx(0.4, rel=1e-12)
            # p_h = 0.4 MPa + 0.1 MPa/Vpp * 4 Vpp + 0.02 MPa sin: the peak sample lies between
            # cos(pi f / fs) of the amplitude and the amplitude (1 kHz samples of <= 200 Hz)
            assert 0.8 + 0.02 * 0.8 <= summ.loc[i, "p_h_peak_mpa"] <= 0.82 + 1e-12
            assert 2.8 * 0.8 <= summ.loc[i, "i_peak_a"] <= 2.8 + 1e-12
            assert summ.loc[i, "invalid_samples"] == 0
            # measure window 0.3 s: 300 samples of each 1 kHz channel (+-1: the window's ends are
            # sums of floats, the sample grid is k/1000) and 4-5 flow meter readings (15 Hz)
            assert 8 * 299 + 2 * 4 <= summ.loc[i, "measure_samples"] <= 8 * 301 + 2 * 5
            assert summ.loc[i, "flow_cycles"] == 2 * ((0.3 * plan.steps[i].frequency_hz) // 2)
        assert json_units(s)["flow_lpm"] == "L/min"
    assert rig.closed
    names = rig.names()
    assert names[0] == "safe_state" and names[1] == "start"  # safe first, then acquire
    assert names[-2:] == ["safe_state", "close"]


def json_units(s):
    import json

    return json.loads(s.file["summary"].attrs["units"])


def test_nothing_measured_is_lost_and_steps_split_at_the_end_of_measurement(tmp_path):
    # write_interval_s=0: every poll writes, so the split at each step's end is exercised on
    # the way (not only at the end of the step); reads of 7 ms do not line up with the steps'
    # ends (multiples of 10 ms), so reads straddle them
    plan, rig, out = run_fake(
        tmp_path,
        protocol_text(steps="[150, 200, 250]"),
        rig=FakeRig(dt_read=0.007),
        write_interval_s=0.0,
    )
    assert out.status == "completed"
    with S.open(out.path) as s:
        summ = s.summary
        for ch in CHANNELS:
            produced = np.concatenate(rig.produced[ch])
            stored = np.concatenate([s.channel(i, ch).t_s for i in range(3)])
            np.testing.assert_array_equal(stored, produced)  # every sample, once, in order
        for i in range(2):  # split exactly at t_end_s
            t_end = summ.loc[i, "t_end_s"]
            # (t_end is a sum of floats, the samples are k/1000: equal to within rounding)
            assert (
                s.channel(i, "p_h").t_s.max() < t_end <= s.channel(i + 1, "p_h").t_s.min() + 1e-12
            )
        # the session's own statistics cover the measure window only (begin_measure .. t_end),
        # so its p_h max equals the runner's peak for every step, the last one included
        for i in range(3):
            assert summ.loc[i, "p_h_max"] / 1e6 == pytest.approx(
                summ.loc[i, "p_h_peak_mpa"], rel=1e-12
            )


def test_a_sync_stall_does_not_make_the_can_channels_look_slow():
    """After a stall of the SYNC the first CAN block may hold one sample, or a gap: the sample
    interval must stay the channel's (seen: a one-sample block after an 80 ms stall made every CAN
    channel look slow, and a step ended before 80 ms of its samples had come)."""
    plan = plan_of(protocol_text())
    r = R.Runner(plan, FakeRig(), out_dir="unused", progress=False, echo=lambda line: None)
    t = 1.0 + 1e-3 * np.arange(10)

    def blocks(tt):
        return [
            Block(ch, tt, np.zeros(tt.size), np.ones(tt.size, bool), "Pa") for ch in ("p_ch", "p_h")
        ]

    r.acq.ingest(blocks(t))  # 1 kHz
    r.acq.ingest(blocks(np.array([1.089])))  # one sample after an 80 ms stall
    r.acq.ingest(blocks(np.array([1.090, 1.091, 1.170, 1.171])))  # a gap inside a block
    for ch in ("p_ch", "p_h"):
        assert r.acq.channels[ch].dt == pytest.approx(1e-3, rel=0.01), r.acq.channels[ch].dt
    # so the data are waited for: not reached at a time past the newest sample (+ one interval)
    now = r.rig.clock.now()
    assert not r.acq.reached(1.1745, now) and r.acq.reached(1.1715, now)


def test_lagging_can_samples_stay_in_their_step(tmp_path):
    """The SYNC master may run up to 0.25 s behind before it skips slots: the CAN samples then
    reach the runner that late. The runner waits for them, so every sample still goes to the step
    it was measured in. 0.3 s of lag is more than the 0.05 s ramp and the 0.1 s grace a slow
    channel gets (when any channel 0.1 s past the end stopped the wait, the step's last 0.2 s of
    CAN samples went to the next step's group)."""
    rig = FakeRig(dt_read=0.007)
    rig.can_lag_s = 0.3
    plan, rig, out = run_fake(
        tmp_path, protocol_text(steps="[150, 200, 250]"), rig=rig, write_interval_s=0.0
    )
    assert out.status == "completed", out.reason
    with S.open(out.path) as s:
        summ = s.summary
        for ch in CHANNELS:
            # every sample handed out, once, in order (the last 0.3 s of CAN samples were
            # still held back when the run ended)
            delivered = np.concatenate(rig.produced[ch])
            if ch in CAN_CHANNELS:
                delivered = delivered[delivered < rig.clock.now() - rig.can_lag_s]
            stored = np.concatenate([s.channel(i, ch).t_s for i in range(3)])
            np.testing.assert_array_equal(stored, delivered)
        for i in range(2):  # (the last step stays open to the safe state: no split there)
            t_end = summ.loc[i, "t_end_s"]
            for ch in CAN_CHANNELS:
                # the step has its samples up to its end of measurement (1 kHz: the last within
                # 1 ms) and the next starts after it (t_end is a sum of floats, the samples
                # k/1000: equal to within rounding)
                assert t_end - 1.5e-3 < s.channel(i, ch).t_s.max() < t_end, ch
                assert t_end <= s.channel(i + 1, ch).t_s.min() + 1e-12, ch


def test_ramp_from_zero_then_between_steps(tmp_path):
    text = protocol_text(steps="[4, 6, 6]", axis="vpp_v", ramp=0.1)
    plan, rig, out = run_fake(tmp_path, text)
    assert out.status == "completed"
    applies = [c for c in rig.calls if c[0] == "apply_drive"]
    on = rig.names().index("drive_on")
    first_apply = rig.names().index("apply_drive")
    assert first_apply < on  # amplitude set before output on
    a0 = applies[0]
    assert a0[3] <= R.RAMP_MIN_VPP and a0[4] == 0.0  # from (almost) zero, no offset
    # step 0: ramp to 4 Vpp (bias 2 V) in 5 settings 20 ms apart; step 1: 4 -> 6 Vpp likewise;
    # step 2 has the same drive: no setting at all
    ramp0, ramp1 = applies[1:6], applies[6:11]
    assert len(applies) == 11
    assert [round(c[3], 9) for c in ramp0] == pytest.approx(
        [R.RAMP_MIN_VPP + (4 - R.RAMP_MIN_VPP) * k / 5 for k in range(1, 6)]
    )
    assert ramp0[-1][3:] == (4.0, 2.0) and ramp1[-1][3:] == (6.0, 3.0)
    assert [round(c[3], 9) for c in ramp1] == pytest.approx([4.4, 4.8, 5.2, 5.6, 6.0])
    gaps = np.diff([c[1] for c in ramp1])
    # the fake's clock moves in 10 ms reads: each setting waits for its 20 ms slot (+- a read)
    assert np.all(gaps >= 0.02 - 1e-9) and np.all(gaps <= 0.03 + 1e-9)


def _marks(timeline, what):
    return {i: t_rig for w, i, _wall, t_rig in timeline if w == what}


def test_the_ramp_runs_inside_the_settle(tmp_path):
    """settle_s counts from the start of the drive change: the measurement starts settle_s after
    the ramp began (not ramp_s + settle_s), so a step takes settle_s + measure_s of rig time."""
    text = protocol_text(steps="[4, 6, 6]", axis="vpp_v", settle=0.2, ramp=0.1)
    plan = plan_of(text)
    assert [s.ramp_s for s in plan.steps] == [0.1, 0.1, 0.0]
    rig = FakeRig()
    r = R.Runner(
        plan,
        rig,
        out_dir=tmp_path / "s",
        params_text="fake: 1\n",
        area_m2=A_L,
        poll_s=0.0,
        echo=lambda line: None,
        progress=False,
    )
    out = r.run()
    assert out.status == "completed", out.reason
    ramp, measure, measured = (_marks(r.timeline, w) for w in ("ramp", "measure", "measured"))
    applies = [c[1] for c in rig.calls if c[0] == "apply_drive"]
    for st in plan.steps:
        i = st.index
        # the fake's clock moves in 10 ms reads
        assert measure[i] - ramp[i] == pytest.approx(0.2, abs=0.011)
        assert measured[i] - measure[i] == pytest.approx(0.3, abs=0.011)
        # every generator setting of the step's ramp is inside its settle
        assert all(t < measure[i] for t in applies if ramp[i] <= t < measured[i])
    assert measured[2] == pytest.approx(3 * 0.5, abs=0.04)  # 3 x (settle + measure)
    assert out.rig_steps_s == pytest.approx(plan.total_s, abs=0.04)
    with S.open(out.path) as s:
        assert bool(s.meta["settle_includes_ramp"]) is True
        summ = s.summary
        d = summ["t_end_s"] - summ["t_start_s"]
        assert np.allclose(d, 0.5, atol=0.011)


class SlowGeneratorRig(FakeRig):
    """Every generator setting takes 40 ms of rig time (a slow serial round trip)."""

    def apply_drive(self, frequency_hz, vpp_v, offset_v):
        out = super().apply_drive(frequency_hz, vpp_v, offset_v)
        self._t += 0.04
        self.clock.advance_to(self._t)
        return out


def test_a_ramp_longer_than_its_settle_delays_the_measurement(tmp_path):
    """If the generator's settings take longer than the whole settle, the measurement starts
    when the ramp is done, never while the drive is still changing."""
    text = protocol_text(steps="[4, 6]", axis="vpp_v", settle=0.05, ramp=0.05)
    rig = SlowGeneratorRig()
    plan = plan_of(text)
    r = R.Runner(
        plan,
        rig,
        out_dir=tmp_path / "s",
        params_text="fake: 1\n",
        area_m2=A_L,
        poll_s=0.0,
        echo=lambda line: None,
        progress=False,
    )
    out = r.run()
    assert out.status == "completed", out.reason
    ramp, measure = _marks(r.timeline, "ramp"), _marks(r.timeline, "measure")
    applies = [c[1] for c in rig.calls if c[0] == "apply_drive"]
    for i in range(2):
        last = max(t for t in applies if t >= ramp[i] and (i == 1 or t < ramp[1]))
        assert measure[i] >= last + 0.04 - 1e-9  # after the last setting completed
        assert measure[i] - ramp[i] > 0.05  # later than planned


def test_prompts_on_the_simulated_rig_set_the_plant(tmp_path):
    sweeps = "  - axis: load_kg\n    values: [0, 2]\n  - axis: accumulator_mpa\n    values: [0.6]\n"
    lines = []
    plan, rig, out = run_fake(tmp_path, protocol_text(sweeps=sweeps), echo=lines.append)
    assert out.status == "completed"
    done = [(c[0][4:], c[2]) for c in rig.calls if c[0] in ("set_load", "set_accumulator")]
    # the plan's prompts, in order: accumulator and load first, load 2 kg, then back to the
    # defaults' 0 kg with the accumulator at 0.6 MPa
    want = [(p.kind, p.value) for s in plan.steps for p in s.prompts]
    assert [k for k, _ in want] == ["accumulator", "load", "load", "accumulator", "load"]
    assert done == want
    assert any("answered automatically" in ln for ln in lines)
    with S.open(out.path) as s:
        ev = s.events
        assert (ev["kind"] == "prompt").sum() == plan.prompt_count
        assert s.summary.loc[2, "p_acc_mean_mpa"] == pytest.approx(0.6)
    # re-centred before every step (simulated rig)
    assert rig.names().count("recentre") == 3


def test_prompts_on_a_real_rig_switch_the_drive_off_and_ask(tmp_path):
    sweeps = "  - axis: load_kg\n    values: [0, 2]\n"
    asked = []

    def confirm(text):
        asked.append(text)
        return True

    rig = FakeRig(simulated=False)
    rig.acc_pa = 4e5
    plan, rig, out = run_fake(tmp_path, protocol_text(sweeps=sweeps), rig=rig, confirm=confirm)
    assert out.status == "completed", out.reason
    assert len(asked) == plan.prompt_count == 3
    assert "set_load" not in rig.names() and "recentre" not in rig.names()
    # before the second step's load change the drive went off, and came back on after it
    names = rig.names()
    off = names.index("drive_off")
    assert names.index("drive_on") < off < len(names) - 1 - names[::-1].index("drive_on")
    with S.open(out.path) as s:
        assert (s.events["message"].str.contains("confirmed by the operator")).sum() == 3


def test_declined_prompt_aborts(tmp_path):
    rig = FakeRig(simulated=False)
    plan, rig, out = run_fake(tmp_path, rig=rig, confirm=lambda text: False)
    assert out.status == "aborted" and "declined" in out.reason
    assert "drive_on" not in rig.names()


def test_yes_answers_prompts_on_a_real_rig(tmp_path):
    rig = FakeRig(simulated=False)
    rig.acc_pa = 4e5  # charged as the protocol asks (the check below)
    plan, rig, out = run_fake(
        tmp_path, rig=rig, yes=True, confirm=lambda text: pytest.fail("asked despite --yes")
    )
    assert out.status == "completed"
    with S.open(out.path) as s:
        assert s.events["message"].str.contains("verified: accumulator asked 0.40 MPa").any()


def test_yes_trips_when_the_accumulator_is_not_as_asked(tmp_path):
    """--yes confirms without asking; the rig still measures p_acc (0.3 MPa, asked 0.4 MPa)."""
    rig = FakeRig(simulated=False)  # its accumulator at 0.3 MPa
    plan, rig, out = run_fake(tmp_path, rig=rig, yes=True)
    assert out.status == "aborted" and out.trip is not None
    assert "operator action not done: accumulator asked 0.40 MPa, measured 0.300 MPa" in (
        out.reason
    )
    assert "drive_on" not in rig.names()  # before the step's drive, before its measurement
    assert out.steps_done == 0


def test_the_operator_is_asked_again_until_the_accumulator_is_as_asked(tmp_path):
    rig = FakeRig(simulated=False)
    asked: list[str] = []

    def confirm(text):
        asked.append(text)
        if "measured" in text:  # asked again: the operator charges it now
            rig.acc_pa = 4e5
        return True

    plan, rig, out = run_fake(tmp_path, rig=rig, confirm=confirm)
    assert out.status == "completed", out.reason
    again = [t for t in asked if "measured" in t]
    assert len(again) == 1 and "accumulator asked 0.40 MPa, measured 0.300 MPa" in again[0]
    # asked again, then declined: the run stops there, as for any declined prompt
    rig = FakeRig(simulated=False)
    _, rig, out = run_fake(tmp_path, rig=rig, confirm=lambda text: "measured" not in text)
    assert out.status == "aborted" and "operator declined" in out.reason
    assert "drive_on" not in rig.names()


def test_the_accumulator_check_naps_the_runners_poll_interval(tmp_path, monkeypatch):
    """p_acc is measured after a prompt polling with the Runner's own nap between polls (its
    poll_s; here 0, as the other tests run), not a fixed 10 ms of wall time per poll: rig time
    on a virtual clock passes by polling, so the nap only adds wall time."""
    from rig.run import prompts

    naps: list[float] = []
    measure = prompts.measure_mean

    def recording(acq, channel, now, poll, nap_s, *a, **kw):
        naps.append(nap_s)
        return measure(acq, channel, now, poll, nap_s, *a, **kw)

    monkeypatch.setattr(prompts, "measure_mean", recording)

    def charged() -> FakeRig:
        rig = FakeRig(simulated=False)
        rig.acc_pa = 4e5  # as the protocol asks
        return rig

    plan, rig, out = run_fake(tmp_path, rig=charged(), yes=True, poll_s=0.0)
    assert out.status == "completed", out.reason
    assert naps and set(naps) == {0.0}
    # without poll_s: the Runner's default on a virtual clock, 10 ms, as before
    runner = R.Runner(plan, charged(), out_dir=tmp_path / "d", params_text="", area_m2=A_L)
    assert runner.poll_s == runner.prompts.nap_s == 0.01


# --------------------------------------------------------------------------------------------
# trips


def _events(path):
    with S.open(path) as s:
        return s.events, s.summary, s.status, s.reason


def test_over_pressure_trips_at_once_and_records(tmp_path, monkeypatch):
    rig = FakeRig()
    rig.spike = (0.4, "p_h", 5e6)
    order = []
    real_event = S.SessionWriter.event

    def event(self, kind, message, t_s=None, step=None):
        order.append(("event", kind))
        return real_event(self, kind, message, t_s, step)

    monkeypatch.setattr(S.SessionWriter, "event", event)
    real_safe = rig.safe_state

    def safe_state():
        order.append(("safe_state", rig.clock.now()))
        return real_safe()

    rig.safe_state = safe_state
    plan, rig, out = run_fake(tmp_path, rig=rig)
    assert out.status == "aborted"
    assert out.trip is not None and out.trip.channel == "p_h"
    assert "p_h" in out.reason and "max_pressure 4 MPa" in out.reason
    assert out.trip.t_s == pytest.approx(0.4)
    assert out.trip.value > 4e6 and out.trip.limit == 4e6
    # the safe state came first, at the poll that saw the sample (one 10 ms read later at most),
    # and before the trip was written anywhere
    i_safe = next(k for k, o in enumerate(order) if o[0] == "safe_state" and o[1] > 0.1)
    i_trip = order.index(("event", "trip"))
    assert i_safe < i_trip and order[i_safe][1] <= 0.4 + 0.0101
    assert not rig.gen["on"] and not rig.amp_on
    ev, summ, status, reason = _events(out.path)
    assert status == "aborted" and "p_h" in reason and "4 MPa" in reason
    trip = ev[ev["kind"] == "trip"].iloc[0]
    assert trip["t_s"] == pytest.approx(0.4) and "p_h" in trip["message"]
    assert summ.iloc[-1]["status"] == "aborted"
    # the samples that tripped are in the file
    with S.open(out.path) as s:
        i = int(summ.iloc[-1].name)
        assert np.nanmax(s.channel(i, "p_h").value) > 4e6


def test_rig_limit_stricter_than_protocol_wins(tmp_path):
    rig = FakeRig()
    rig.config = rig.config.model_copy(
        update={"limits": rig.config.limits.model_copy(update={"max_pressure_mpa": 0.7})}
    )
    # p_h reaches 0.82 MPa at 4 Vpp: above the rig's 0.7 MPa, below the protocol's 4 MPa
    plan, rig, out = run_fake(tmp_path, rig=rig)
    assert out.status == "aborted"
    assert "max_pressure 0.7 MPa (rig)" in out.reason, out.reason


def test_negative_over_current_trips(tmp_path):
    rig = FakeRig()
    rig.spike = (0.3, "i_coil", -9.0)
    plan, rig, out = run_fake(tmp_path, rig=rig)
    assert out.status == "aborted" and out.trip.channel == "i_coil"
    assert "max_coil_current 5 A" in out.reason


@pytest.mark.parametrize("how", ["silent", "invalid"])
def test_pressure_sensor_lost_trips(tmp_path, how):
    rig = FakeRig()
    setattr(rig, how, (0.3, "p_l"))
    plan, rig, out = run_fake(tmp_path, rig=rig)
    assert out.status == "aborted" and out.trip.kind == "sensor silent"
    assert out.trip.channel == "p_l" and "p_l" in out.reason
    # judged on rig time: tripped once 0.5 s had passed without a valid reading (+ one read)
    assert 0.8 <= out.trip.t_s <= 0.8 + 0.0201
    assert not rig.gen["on"]


def test_flow_meter_flagging_readings_does_not_trip_but_is_counted(tmp_path):
    rig = FakeRig()
    rig.invalid = (0.0, "flow")
    plan, rig, out = run_fake(tmp_path, rig=rig)
    # every flow reading flagged: no trip (the flow meter's when_invalid default is 'mark'), but
    # never a silent success either: each step invalid_data, the session says so
    assert out.status == "completed_with_invalid_data" and "no valid flow" in out.reason
    with S.open(out.path) as s:
        assert (s.summary["invalid_samples"] >= 4).all()
        assert s.summary["flow_meter_lpm"].isna().all()
        assert (s.summary["status"] == "invalid_data").all() and s.steps_done == len(plan.steps)


def test_flow_meter_silent_trips(tmp_path):
    rig = FakeRig()
    rig.silent = (0.3, "flow")
    plan, rig, out = run_fake(tmp_path, rig=rig)
    assert out.status == "aborted" and out.trip.channel == "flow"


def test_instrument_fault_from_check_trips(tmp_path):
    rig = FakeRig()
    rig.check_fault_at = 0.35
    plan, rig, out = run_fake(tmp_path, rig=rig)
    assert out.status == "aborted" and out.trip.kind == "instrument fault"
    assert "amplifier" in out.reason and "over_temperature" in out.reason
    assert not rig.gen["on"] and not rig.amp_on


def test_sensor_silent_error_from_the_rig_trips(tmp_path):
    rig = FakeRig()
    rig.raise_at = (0.35, SensorSilent(0x12, "p_h", "heartbeat lost"))
    plan, rig, out = run_fake(tmp_path, rig=rig)
    assert out.status == "aborted" and "heartbeat lost" in out.reason


class ReadBackRig(FakeRig):
    """A generator whose read-back of the amplitude is missing (NaN) or beyond what was asked."""

    read_back_vpp = math.nan

    def apply_drive(self, frequency_hz, vpp_v, offset_v):
        got = super().apply_drive(frequency_hz, vpp_v, offset_v)
        return dataclasses.replace(got, vpp_v=self.read_back_vpp)


def test_a_missing_generator_read_back_trips_and_is_said_missing(tmp_path):
    """A read-back that is not there is reported as missing, never taken for the command."""
    rig = ReadBackRig()
    plan, rig, out = run_fake(tmp_path, rig=rig)
    assert out.status == "aborted" and out.trip.kind == "generator", out.reason
    assert "read-back missing (amplitude" in out.reason
    assert out.steps_done == 0 and not rig.gen["on"] and not rig.amp_on
    ev, summ, status, reason = _events(out.path)
    assert "trip" in list(ev["kind"])


def test_a_generator_read_back_beyond_the_limits_trips(tmp_path):
    rig = ReadBackRig()
    rig.read_back_vpp = 9.5  # the protocol's max_vpp_v is 8
    plan, rig, out = run_fake(tmp_path, rig=rig)
    assert out.status == "aborted" and out.trip.kind == "generator", out.reason
    assert "generator read back" in out.reason and "9.5 Vpp" in out.reason


def test_the_runner_takes_the_limits_in_force_it_is_given(tmp_path):
    """The limits checked once (rig.protocol.load.load_on_rig) are the runner's: not computed
    again. Stricter ones given: a trip the plan's own limits would not make."""
    plan = plan_of(protocol_text())
    rig = FakeRig()
    lim = dataclasses.replace(R.effective_limits(plan, rig.config), max_pressure_pa=0.7e6)
    r = R.Runner(
        plan,
        rig,
        out_dir=tmp_path / "s",
        params_text="fake: 1\n",
        area_m2=A_L,
        poll_s=0.0,
        echo=lambda line: None,
        progress=False,
        limits=lim,
    )
    assert r.limits is lim
    out = r.run()
    assert out.status == "aborted" and out.trip.kind == "over-pressure", out.reason


def test_unexpected_exception_fails_safely(tmp_path):
    rig = FakeRig()
    rig.raise_at = (0.35, ZeroDivisionError("boom"))
    plan, rig, out = run_fake(tmp_path, rig=rig)
    assert out.status == "failed" and out.reason == "ZeroDivisionError: boom"
    assert "Traceback" in out.traceback
    assert rig.names()[-2:] == ["safe_state", "close"] and rig.closed
    ev, summ, status, reason = _events(out.path)
    assert status == "failed" and reason == "ZeroDivisionError: boom"
    assert summ.iloc[-1]["status"] == "failed"


def test_initial_safe_state_failure_runs_nothing(tmp_path):
    rig = FakeRig()
    rig.safe_state_errors = ["amplifier standby failed: no reply"]
    plan, rig, out = run_fake(tmp_path, rig=rig)
    assert out.status == "failed" and "safe state" in out.reason
    assert "drive_on" not in rig.names() and "start" not in rig.names()
    assert rig.names().count("safe_state") == 2 and rig.closed  # tried again in cleanup


def test_close_failure_does_not_hide_the_outcome(tmp_path):
    rig = FakeRig()
    rig.close_raises = True
    plan, rig, out = run_fake(tmp_path, rig=rig)
    assert out.status == "completed"
    assert any("rig close" in e for e in out.cleanup_errors)
    _, _, status, _ = _events(out.path)
    assert status == "completed"


def test_stalled_rig_fails(tmp_path):
    rig = FakeRig()
    real = rig.read_blocks

    def read():
        blocks = real()
        return [] if rig.clock.now() > 0.3 else blocks

    rig.read_blocks = read
    # virtual time: the silence check follows the data, so only the (wall) watchdog can see it
    plan, rig, out = run_fake(tmp_path, rig=rig, stall_timeout_s=0.3, poll_s=0.01)
    assert out.status == "failed" and "no data" in out.reason


def test_sigint_twice_aborts_after_the_safe_state(tmp_path):
    rig = FakeRig()
    sent = []

    def on_read(t):
        if t >= 0.3 and not sent:
            sent.append(t)
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)  # a second Ctrl-C: must not skip cleanup

    rig.on_read = on_read
    before = signal.getsignal(signal.SIGINT)
    plan, rig, out = run_fake(tmp_path, rig=rig)
    assert out.status == "aborted" and out.reason == "interrupted by operator"
    assert rig.names()[-2:] == ["safe_state", "close"]
    assert signal.getsignal(signal.SIGINT) is before  # handler restored
    ev, summ, status, reason = _events(out.path)
    assert status == "aborted" and "interrupted" in reason
    assert "safe_state" in set(ev["kind"])


def test_progress_bar_on_stderr(tmp_path, capsys):
    plan, rig, out = run_fake(tmp_path, progress=True, echo=None)
    cap = capsys.readouterr()
    assert out.status == "completed"
    assert "step 2/2" in cap.err and "rig time left" in cap.err
    assert cap.out.count("->  flow") == 2 and "[1/2] 150 Hz  4 Vpp" in cap.out


# --------------------------------------------------------------------------------------------
# limits and results (pure functions)


def test_effective_limits_take_the_stricter_and_check_plan():
    config, _, _ = load_rig(None)  # rig: 6 MPa, 8 A, 10 Vpp, 0..1000 Hz, 25 kg
    plan = plan_of(protocol_text(max_p=7.0, max_i=5.0))
    lim = R.effective_limits(plan, config)
    assert lim.max_pressure_pa == 6e6 and lim.source["max_pressure_pa"] == "rig"
    assert lim.max_coil_current_a == 5.0 and lim.source["max_coil_current_a"] == "protocol"
    assert lim.min_frequency_hz == 1.0 and lim.max_frequency_hz == 450.0
    R.check_plan(plan, lim)
    strict = config.model_copy(
        update={"limits": config.limits.model_copy(update={"max_vpp_v": 3.0})}
    )
    with pytest.raises(R.LimitsError, match=r"vpp_v = 4 V is above max_vpp_v = 3 V \(rig\)"):
        R.check_plan(plan, R.effective_limits(plan, strict))


def test_flow_from_displacement():
    t = np.arange(501) / 1000.0
    f = 200.0
    for v, ripple in ((0.01, 0.0), (0.01, 1e-4), (-0.003, 2e-4)):
        x = 0.002 + v * t + ripple * np.sin(2 * np.pi * f * t + 0.3)
        q, n = R.flow_from_displacement(t, x, 0.0, 0.5, f, A_L)
        # 200 Hz at 1 kHz: 5 samples per cycle, the interpolated ripple is periodic and cancels
        assert q == pytest.approx(A_L * v, rel=1e-9, abs=1e-15) and n == 100
        # the window [0, 0.5) as the runner has it: the last sample 1 ms before the end; the
        # line through the last two samples stands in for 1 ms of ripple (<= 2 pi f * 1 ms *
        # ripple = 1.3e-6 m) in a mean over 0.25 s, against v * 0.25 s = 2.5e-3 m: < 1e-3
        q, n = R.flow_from_displacement(t[:-1], x[:-1], 0.0, 0.5, f, A_L)
        assert q == pytest.approx(A_L * v, rel=1e-3) and n == 100
    # no whole cycles (frequency 0): least-squares slope
    q, n = R.flow_from_displacement(t, 0.01 * t, 0.0, 0.5, 0.0, A_L)
    assert q == pytest.approx(A_L * 0.01) and n == 0
    assert math.isnan(R.flow_from_displacement(t[:1], t[:1], 0, 1, f, A_L)[0])


# --------------------------------------------------------------------------------------------
# the real (built-in simulated) rig, --fast


def test_trip_on_the_simulated_rig_puts_it_in_the_safe_state(tmp_path):
    from drivers.bench.rig import Rig

    plan = plan_of(protocol_text(steps="[200]", settle=0.3, measure=0.5))
    rig = Rig.open(None, fast=True)
    real_read = rig.read_blocks
    injected = []

    def read_blocks():
        # an over-pressure in the plant once the step's drive has run 0.3 s: +5 MPa on p_h
        # (within the simulated transmitter's 10 MPa range; beyond it:
        # tests/rig/run/test_fault_schedule.py); not in the commissioning probe before the step
        in_step = runner.book.open is not None
        if not injected and in_step and rig.clock.now() > t_step[0] + 0.3:
            rig.plant.inject_pressure_offset("p_h", 5e6)
            injected.append(rig.clock.now())
        if not in_step:
            t_step[0] = rig.clock.now()
        return real_read()

    t_step = [0.0]
    rig.read_blocks = read_blocks
    runner = R.Runner(plan, rig, out_dir=tmp_path, progress=False, echo=lambda line: None)
    out = runner.run()
    assert injected, (out.status, out.reason)
    assert out.status == "aborted", out.reason
    assert out.trip.kind == "over-pressure" and out.trip.channel == "p_h"
    assert "p_h" in out.reason and "max_pressure 4 MPa" in out.reason
    assert out.trip.value > 4e6 and out.trip.t_s >= injected[0] - 0.05
    # the simulated instruments themselves: generator output off, amplifier in standby, and
    # so the plant's inputs
    gen, amp = rig.sim["generator"], rig.sim["amplifier"]
    assert gen.state.output_on is False and amp.enabled is False
    assert rig.plant.inputs.output_on is False and rig.plant.inputs.amp_enabled is False
    assert rig._closed
    with S.open(out.path) as s:
        assert s.status == "aborted" and "p_h" in s.reason
        ev = s.events
        assert set(ev["kind"]) >= {"trip", "safe_state", "drive"}
        # how long the safe state took after the trip is on record (its speed is a benchmark's)
        after = [
            m
            for m in ev.loc[ev["kind"] == "safe_state", "message"]
            if m.startswith("after the trip")
        ]
        assert len(after) == 1 and re.search(
            r"generator output off in \d+ ms, amplifier standby in "
            r"\d+ ms",
            after[0],
        ), after
        assert s.summary.iloc[0]["status"] == "aborted"
        # every channel was written up to the trip (and a little after: the safe state)
        df = s.step(0)
        assert set(df.columns) == set(rig.channels)
        assert df["p_h"].max() > 4e6 and df.index.max() >= out.trip.t_s


def test_trip_in_the_next_ramp_keeps_the_previous_step_completed(tmp_path):
    """Step 0 ends at 0.5 s (settle 0.2, its first 0.05 s the ramp, + measure 0.3); its row is
    written after step 1's ramp (0.50-0.55 s). A trip inside that ramp must still leave step 0
    completed, with its results."""
    rig = FakeRig()
    rig.spike = (0.52, "p_h", 5e6)
    lines = []
    plan, rig, out = run_fake(tmp_path, rig=rig, echo=lines.append)
    assert out.status == "aborted" and out.trip.t_s == pytest.approx(0.52)
    assert out.steps_done == 1
    with S.open(out.path) as s:
        summ = s.summary
        assert summ.loc[0, "status"] == "completed" and summ.loc[1, "status"] == "aborted"
        assert summ.loc[0, "flow_lpm"] > 0 and s.steps_done == 1
        assert s.channel(0, "p_h").t_s.max() < summ.loc[0, "t_end_s"]
        assert np.nanmax(s.channel(1, "p_h").value) > 4e6
    assert sum(ln.startswith("[1/2]") for ln in lines) == 1


def test_writes_come_every_second_on_a_virtual_clock_every_quarter_second_in_real_time():
    """The session's writes of buffered blocks: 1 s of wall time apart on a virtual clock (the
    simulated rig: ~0.2 ms a channel-write whatever its length, issue 29), 0.25 s in real time;
    a given interval is kept."""
    from drivers.core.clock import WallClock

    plan = plan_of(protocol_text())
    quiet = dict(out_dir="unused", progress=False, echo=lambda line: None)
    assert R.Runner(plan, FakeRig(), **quiet).write_interval_s == 1.0
    assert R.Runner(plan, FakeRig(), write_interval_s=0.1, **quiet).write_interval_s == 0.1
    wall = FakeRig()
    wall.clock = WallClock()
    assert R.Runner(plan, wall, **quiet).write_interval_s == 0.25


def test_the_default_write_interval_keeps_every_sample_in_its_step(tmp_path):
    """Written once a second (a virtual clock's default), every sample is stored once, in order,
    in the step it was measured in."""
    plan, rig, out = run_fake(
        tmp_path, protocol_text(steps="[150, 200, 250]"), rig=FakeRig(dt_read=0.007)
    )
    assert out.status == "completed"
    with S.open(out.path) as s:
        summ = s.summary
        for ch in CHANNELS:
            produced = np.concatenate(rig.produced[ch])
            stored = np.concatenate([s.channel(i, ch).t_s for i in range(3)])
            np.testing.assert_array_equal(stored, produced)
        for i in range(2):  # (t_end is a sum of floats, the samples k/1000: 1e-12 for rounding)
            t_end = summ.loc[i, "t_end_s"]
            assert (
                s.channel(i, "p_h").t_s.max() < t_end <= s.channel(i + 1, "p_h").t_s.min() + 1e-12
            )
