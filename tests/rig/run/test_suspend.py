"""Suspend and resume (rig/run/suspend.py) on the fake rig: deterministic, 10 ms of rig time per
read. A suspender holds the drive, the step is re-run from its settle once the condition has
been clear for resume_after_s, the samples taken meanwhile stay in the session and count in no
result; one that cannot clear aborts after max_suspend_s; Ctrl-C while suspended aborts as
usual; the operator's pause (the control file of `rig pause`, the terminal's keys)."""

from __future__ import annotations

import json
import os
import signal
import textwrap
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from click.testing import CliRunner

from drivers.bench.fake import A_L, CAN_CHANNELS, FakeRig
from drivers.bench.riglike import RigEvent
from rig import session as S
from rig.cli.protocols import check
from rig.cli.run import run
from rig.run import control as C
from rig.protocol import load as P
from rig.run import runner as R
from rig.run.listener_docs import (
    BlocksMeasured,
    Drained,
    MeasureBegan,
    MeasureEnded,
    RunStateChanged,
    StepBegan,
    WindowsDiscarded,
)
from rig.run.suspend import Conditions
from rig.protocol.suspend_schema import Suspend

from tests.rig.run.test_suspend_sim import protocol as sim_protocol

FLOW_LPM = A_L * FakeRig.V_PER_VPP * 4 * R.M3S_TO_LPM  # the fake's flow at 4 Vpp


def text(suspend: str = "", steps: str = "[150, 200]") -> str:
    block = textwrap.indent(textwrap.dedent(suspend), "    ") if suspend else ""
    return (
        textwrap.dedent("""\
        name: t
        description: "suspend test"
        limits:
          max_pressure_mpa: 4.0
          max_coil_current_a: 5.0
          max_vpp_v: 8.0
          min_frequency_hz: 1.0
          max_frequency_hz: 450.0
          max_load_kg: 18.0
        defaults:
          frequency_hz: 200
          vpp_v: 4
          accumulator_mpa: 0.4
          settle_s: 0.2
          measure_s: 0.3
          ramp_s: 0.05
        """)
        + ("  suspend:\n" + block if block else "")
        + f"sweeps:\n  - axis: frequency_hz\n    values: {steps}\n"
    )


BAND = """\
p_acc_min_mpa: 0.3
p_acc_max_mpa: 0.5
resume_after_s: 0.2
"""


def runner(tmp_path, txt, rig, **kw):
    kw.setdefault("poll_s", 0.0)
    kw.setdefault("echo", lambda line: None)
    kw.setdefault("progress", False)
    kw.setdefault("keys", False)
    plan = P.parse(txt, "test.yaml")
    return R.Runner(plan, rig, out_dir=tmp_path / "s", params_text="f: 1\n", area_m2=A_L, **kw)


def acc_between(rig: FakeRig, t0: float, t1: float, out_pa: float = 6e5) -> None:
    """The fake's accumulator pressure at out_pa for reads ending in [t0, t1), 0.4 MPa else."""
    rig.on_read = lambda t: setattr(rig, "acc_pa", out_pa if t0 <= t < t1 else 4e5)


def assert_every_sample_once_in_order(s: S.Session, rig: FakeRig, n_steps: int) -> None:
    """Every sample the rig handed out is in the session once: each step's times strictly
    increasing, each step after the one before, and all of them together what was produced."""
    for ch in CAN_CHANNELS + ("flow",):
        parts = [s.channel(i, ch).t_s for i in range(n_steps)]
        for t in parts:
            assert np.all(np.diff(t) > 0), ch
        for a, b in zip(parts, parts[1:]):
            assert a[-1] < b[0], ch
        got = np.concatenate(parts)
        want = np.concatenate(rig.produced[ch])
        # the last few samples after the final safe state may still be unread: a prefix
        assert got.size <= want.size and np.array_equal(got, want[: got.size]), ch
        assert want.size - got.size <= 20, ch


def test_p_acc_out_of_band_suspends_holds_and_the_step_is_re_run(tmp_path):
    rig = FakeRig()
    acc_between(rig, 0.35, 0.45)
    seen: list[tuple[float, str, str]] = []
    r = runner(tmp_path, text(BAND), rig)
    inner = rig.on_read

    def on_read(t):
        inner(t)
        if r.session is not None and 0.5 <= t < 0.51:  # during the hold: /state says so
            with S.open(r.session.path) as live:
                seen.append((t, live.status, live.reason))

    rig.on_read = on_read
    out = r.run()
    assert out.status == "completed", out.reason
    assert out.steps_done == 2
    assert (
        seen and seen[0][1] == "suspended" and "p_acc = 0.52 MPa outside [0.3, 0.5]" in seen[0][2]
    ), seen
    with S.open(out.path) as s:
        sus = s.suspensions
        assert len(sus) == 1, sus
        row = sus.iloc[0]
        assert row["step"] == 0 and row["ended"] == "resumed" and "p_acc" in row["cause"]
        # the condition: the read at t = 0.35 (samples 0.34..0.349) the first at 0.6 MPa; the
        # mean of 5 samples in a row leaves [0.3, 0.5] at its third (0.44, 0.48, 0.52 MPa)
        assert row["t0_s"] == pytest.approx(0.342, abs=1e-9)
        # the hold (the safe state: output off) at the same poll, rig time not moved by it
        t_safe = [c[1] for c in rig.calls if c[0] == "safe_state" and c[1] > 0.3]
        assert t_safe and 0 <= t_safe[0] - row["t0_s"] <= 0.05
        assert row["t_hold_s"] == pytest.approx(t_safe[0])
        # clear from the block read at 0.45 (samples from 0.44), + resume_after_s 0.2
        assert row["t1_s"] == pytest.approx(0.44 + 0.2, abs=0.011)
        summ = s.summary
        # the re-run's measurement: after the resume, a settle of 0.2 s from its drive change
        assert summ.loc[0, "measure_start_s"] >= row["t1_s"] + 0.2 - 1e-9
        # nothing of the suspension in the result: p_acc 0.6 MPa while held; the mean is 0.4
        # (the fake's p_acc is exact: any held sample would move the mean by > 1e-3)
        assert summ.loc[0, "p_acc_mean_mpa"] == pytest.approx(0.4, rel=1e-12)
        assert summ.loc[0, "flow_lpm"] == pytest.approx(FLOW_LPM, rel=1e-3)  # as test_runner's
        assert summ.loc[1, "flow_lpm"] == pytest.approx(FLOW_LPM, rel=1e-3)
        # ... but the held samples are in the step's data
        p = s.channel(0, "p_acc")
        held = (p.t_s >= row["t0_s"]) & (p.t_s < row["t1_s"])
        assert held.sum() >= 290 and np.all(p.value[(p.t_s >= 0.35) & (p.t_s < 0.44)] > 5e5)
        assert_every_sample_once_in_order(s, rig, 2)
        kinds = list(s.events["kind"])
        assert {"suspended", "resumed", "suspension"} <= set(kinds)
        # `rig export`: the suspended interval in the step's record (MDF4 event comments,
        # parquet metadata; TDMS: the group's suspended_s)
        from rig.offline.export_collect import collect
        from rig.offline.export_data import step_comment

        b = collect(s, steps=None, kinds=("channels",)).steps[0]
        assert b.suspended == ((row["t0_s"], row["t1_s"]),)
        assert json.loads(step_comment(b))["suspended"] == [[row["t0_s"], row["t1_s"]]]
    # the drive: off at the hold, back on (ramped from zero) for the re-run
    names = [c[0] for c in rig.calls if c[1] > 0.3]
    assert names.index("safe_state") < names.index("drive_on")


def test_the_drive_held_at_a_set_point(tmp_path):
    rig = FakeRig()
    acc_between(rig, 0.35, 0.45)
    hold = BAND + "hold: setpoint\nhold_vpp_v: 1.0\nhold_frequency_hz: 100\n"
    out = runner(tmp_path, text(hold), rig).run()
    assert out.status == "completed", out.reason
    applied = [c for c in rig.calls if c[0] == "apply_drive" and 0.34 <= c[1] < 0.4]
    assert applied and applied[0][2:] == (100.0, 1.0, 0.5)  # bias default: hold_vpp_v / 2
    with S.open(out.path) as s:
        assert s.suspensions.iloc[0]["hold"] == "at 100 Hz, 1 Vpp, bias 0.5 V"
        x = s.channel(0, "v_L")
        held = (x.t_s > 0.36) & (x.t_s < 0.6)
        # the fake moves at 0.02 m/s per Vpp: 0.02 m/s held at 1 Vpp
        assert np.allclose(x.value[held], 0.02, rtol=1e-9)


def test_a_suspender_that_cannot_clear_aborts_after_max_suspend_s(tmp_path):
    rig = FakeRig()
    acc_between(rig, 0.35, 99.0)
    out = runner(tmp_path, text(BAND + "max_suspend_s: 0.5\n"), rig).run()
    assert out.status == "aborted" and out.trip is not None
    assert out.trip.kind == "suspended too long" and "max_suspend_s = 0.5 s" in out.reason
    assert "p_acc" in out.reason
    # the condition from 0.34; given up at the first poll past 0.84 (10 ms reads)
    assert out.trip.t_s == pytest.approx(0.85, abs=0.011)
    with S.open(out.path) as s:
        assert s.status == "aborted"
        sus = s.suspensions
        assert len(sus) == 1 and sus.iloc[0]["ended"] == "aborted"
        assert s.summary.loc[0, "status"] == "aborted"
    assert rig.names()[-2:] == ["safe_state", "close"]


def test_a_step_suspended_too_often_aborts(tmp_path):
    rig = FakeRig()
    # out of band again in every re-run's settle
    rig.on_read = lambda t: setattr(rig, "acc_pa", 6e5 if (t % 0.6) > 0.3 else 4e5)
    out = runner(tmp_path, text(BAND.replace("0.2", "0.0") + "max_suspensions: 2\n"), rig).run()
    assert out.status == "aborted" and "max_suspensions = 2" in out.reason
    with S.open(out.path) as s:
        assert len(s.suspensions) == 3 and s.steps_done == 0


def test_ctrl_c_while_suspended_aborts_in_the_safe_state(tmp_path):
    rig = FakeRig()
    acc_between(rig, 0.35, 99.0)
    r = runner(tmp_path, text(BAND), rig)
    inner = rig.on_read

    def on_read(t):
        inner(t)
        if abs(t - 0.6) < 1e-9:
            r.stop.on_signal(signal.SIGINT, None)

    rig.on_read = on_read
    out = r.run()
    assert out.status == "aborted" and out.reason == "interrupted by operator"
    assert out.trip is None
    with S.open(out.path) as s:
        assert s.status == "aborted" and s.reason == "interrupted by operator"
        assert s.suspensions.iloc[0]["ended"] == "aborted"
        assert s.summary.loc[0, "status"] == "aborted"
    # the safe state again at the stop (after the hold's), the rig closed
    assert [c for c in rig.calls if c[0] == "safe_state" and c[1] >= 0.6]
    assert rig.closed


def test_a_sensor_silent_less_than_its_trip_time_suspends_then_resumes(tmp_path):
    rig = FakeRig()  # the built-in rig file: sensor_timeout_s 0.5, so silent 0.25 s suspends

    def on_read(t):
        rig.acc_pa = 4e5
        # no valid reading (the CAN master flags a missing sample; a pressure must be valid)
        rig.invalid = (0.3, "p_h") if t < 0.65 else None

    rig.on_read = on_read
    out = runner(tmp_path, text("resume_after_s: 0.1\n"), rig).run()
    assert out.status == "completed", out.reason
    with S.open(out.path) as s:
        row = s.suspensions.iloc[0]
        assert "p_h silent" in row["cause"], row
        # silent from its last sample 0.299 s: held at 0.299 + 0.25 s (a read's 10 ms late)
        assert 0.549 <= row["t_hold_s"] <= 0.549 + 0.011
        assert s.summary.loc[0, "status"] == "completed"


def test_an_emcy_warning_suspends(tmp_path):
    rig = FakeRig()
    fired = []

    def take_events():
        if rig.clock.now() >= 0.3 and not fired:
            fired.append(rig.clock.now())
            msg = "node 0x12 (p_h): EMCY 0x4210 temperature -> warn"
            return [RigEvent("emcy", msg, 0.3, "warn")]
        return []

    rig.take_events = take_events
    rig.on_read = lambda t: setattr(rig, "acc_pa", 4e5)
    out = runner(tmp_path, text("resume_after_s: 0.1\n"), rig).run()
    assert out.status == "completed", out.reason
    with S.open(out.path) as s:
        row = s.suspensions.iloc[0]
        assert row["t0_s"] == 0.3 and "EMCY 0x4210" in row["cause"]
        assert row["t1_s"] == pytest.approx(0.4, abs=0.011)


def test_without_a_suspend_block_nothing_but_the_operator_suspends(tmp_path):
    rig = FakeRig()
    acc_between(rig, 0.35, 0.45)  # no band: nothing to see
    out = runner(tmp_path, text(), rig).run()
    assert out.status == "completed"
    with S.open(out.path) as s:
        assert len(s.suspensions) == 0 and "suspended" not in set(s.events["kind"])


# ------------------------------------------------------------------ the operator


def _wait_for(pred, timeout_s=20.0):
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout_s:
            return False
        time.sleep(0.01)
    return True


def test_rig_pause_and_resume_through_the_control_file(tmp_path):
    rig = FakeRig()
    rig.on_read = lambda t: (setattr(rig, "acc_pa", 4e5), time.sleep(0.002))
    r = runner(tmp_path, text(steps="[150, 200, 250]"), rig)
    d = tmp_path / "s"
    answers: list[object] = []

    def operator() -> None:
        assert _wait_for(lambda: bool(C.running_sessions(d)))
        answers.append(C.send_request(d, "pause", timeout_s=10))
        assert _wait_for(lambda: C.running_sessions(d)[0].state == "suspended")
        time.sleep(0.3)
        answers.append(C.send_request(d, "resume", timeout_s=10))

    th = threading.Thread(target=operator, daemon=True)
    th.start()
    out = r.run()
    th.join(5)
    assert out.status == "completed", out.reason
    assert len(answers) == 2
    with S.open(out.path) as s:
        sus = s.suspensions
        assert len(sus) == 1 and sus.iloc[0]["cause"] == "operator pause (rig pause)"
        ev = s.events
        msg = ev.loc[ev["kind"] == "resumed", "message"].iloc[0]
        assert "the operator resumed" in msg
        assert s.steps_done == 3
    assert not list(d.glob(".*.run")) and not list(d.glob(".*.request"))  # removed at the end


def test_the_p_and_r_keys_on_a_terminal(tmp_path, monkeypatch):
    import termios

    master, slave = os.openpty()
    before = termios.tcgetattr(slave)

    class Stdin:
        def fileno(self):
            return slave

    monkeypatch.setattr("sys.stdin", Stdin())
    # a terminal not ours in the foreground (a background job's: reading it would stop the
    # run with SIGTTIN) gives no keys; this pty is no process's controlling terminal
    assert not C.Keys(slave).enabled
    monkeypatch.setattr(C.Keys, "_foreground", lambda self: True)  # as if it were ours
    rig = FakeRig()
    sent = []

    def on_read(t):
        rig.acc_pa = 4e5
        time.sleep(0.001)
        if t >= 0.3 and not sent:
            sent.append("p")
            os.write(master, b"p")
        if r.suspend.current is not None and len(sent) == 1:
            sent.append("r")
            os.write(master, b"r")

    rig.on_read = on_read
    r = runner(tmp_path, text(), rig, keys=None)
    mode: list[int] = []
    monkeypatch.setattr(
        C.Keys,
        "open",
        lambda self, _o=C.Keys.open: (_o(self), mode.append(termios.tcgetattr(slave)[3])),
    )
    out = r.run()
    assert out.status == "completed", out.reason
    assert mode and not mode[0] & termios.ECHO and not mode[0] & termios.ICANON  # cbreak
    assert termios.tcgetattr(slave) == before  # restored at the end
    with S.open(out.path) as s:
        assert s.suspensions.iloc[0]["cause"] == "operator pause (key p)"
    os.close(master)
    os.close(slave)


def test_keys_off_when_stdin_is_not_a_terminal(tmp_path):
    rd, wr = os.pipe()
    os.write(wr, b"p")
    k = C.Keys(rd)
    assert not k.enabled and k.take() == []  # a pipe: its bytes are not keys
    k.open()
    k.close()
    os.close(rd)
    os.close(wr)


def test_rig_pause_without_a_running_session_says_so(tmp_path):
    with pytest.raises(C.ControlError, match=r"no running session in .*--out DIR"):
        C.send_request(tmp_path, "pause")
    # a control file left by a process that is gone is not a running session
    (tmp_path / ".x.h5.run").write_text(json.dumps({"pid": 2**22 + 12345, "host": "h"}))
    assert C.running_sessions(tmp_path) == []


# ------------------------------------------------------------------ the conditions


def test_residual_warning_held_for_n_windows():
    from drivers.bench.rigfile import load_rig
    from rig.protocol.limits import effective_limits

    cfg = Suspend(residual_windows=3)
    plan = P.parse(text(), "t.yaml")
    config = load_rig(None)[0]
    c = Conditions(cfg, effective_limits(plan, config), config)
    # windows of 0.05 s: warned at the ends 0.2, 0.25, (0.3 clean), 0.35, 0.4 (twice: two
    # channels), then 0.45 of another step, then 0.5, 0.55, 0.6 of step 0 again
    for t, step in ((0.2, 0), (0.25, 0), (0.35, 0), (0.4, 0), (0.4, 0), (0.45, 1), (0.5, 0)):
        c.warning(t, step, 0.05)
        assert c.first() is None, t
    c.warning(0.55, 0, 0.05)
    assert c.first() is None
    c.warning(0.6, 0, 0.05)
    got = c.first()
    assert got is not None and got[0] == "residual" and got[1].since == pytest.approx(0.6)


def test_operator_false_refuses_rig_pause(tmp_path):
    rig = FakeRig()
    rig.on_read = lambda t: (setattr(rig, "acc_pa", 4e5), time.sleep(0.002))
    r = runner(tmp_path, text("operator: false\n", steps="[150, 200, 250]"), rig)
    d = tmp_path / "s"
    errors: list[str] = []

    def operator() -> None:
        assert _wait_for(lambda: bool(C.running_sessions(d)))
        try:
            C.send_request(d, "pause", timeout_s=2)
        except C.ControlError as e:
            errors.append(str(e))

    th = threading.Thread(target=operator, daemon=True)
    th.start()
    out = r.run()
    th.join(5)
    assert out.status == "completed"
    assert (
        len(errors) == 1
        and "takes no pause: its protocol says suspend.operator: false" in (errors[0])
    )
    with S.open(out.path) as s:
        assert len(s.suspensions) == 0


def test_p_acc_off_the_steps_accumulator_by_more_than_its_tolerance(tmp_path):
    """An accumulator sweep: the band follows each step's accumulator_mpa (0.4, then 0.6)."""
    rig = FakeRig()  # the simulated fake: the prompt sets acc_pa to the step's

    def on_read(t):
        if 0.35 <= t < 0.45:
            rig.acc_pa = 5e5  # 25 % over step 0's 0.4 MPa
        elif abs(rig.acc_pa - 5e5) < 1:
            rig.acc_pa = 4e5

    rig.on_read = on_read
    sweep = "[0.4, 0.6]\n    "
    txt = text("p_acc_tolerance_pct: 10\nresume_after_s: 0.1\n", steps=sweep).replace(
        "axis: frequency_hz", "axis: accumulator_mpa"
    )
    out = runner(tmp_path, txt, rig).run()
    assert out.status == "completed", out.reason
    with S.open(out.path) as s:
        sus = s.suspensions
        # once: 0.6 MPa at step 1 is inside its own band [0.54, 0.66]
        assert len(sus) == 1 and sus.iloc[0]["step"] == 0, sus
        # (the mean of 5 samples: 0.42, 0.44, 0.46 MPa: out at the third)
        assert "p_acc = 0.46 MPa outside [0.36, 0.44] MPa" == sus.iloc[0]["cause"]
        assert s.summary.loc[1, "p_acc_mean_mpa"] == pytest.approx(0.6, rel=1e-12)


class WarningListener:
    """A listener (RunListener: documents in, drains out) that closes a residual window every
    10 pump cycles of each measurement (the protocol's window_cycles, as the live twin) and warns
    in the windows `warn(step, attempt, k)` says: the twin, without its lag. `step_result` and
    `result_ready` are its answers to Until("result") / Until("arrived")."""

    def __init__(self, warn) -> None:
        self.warn = warn
        self.events: list = []  # not yet drained
        self.windows: list[dict] = []
        self.attempts: dict[int, int] = {}
        self.states: list[tuple] = []
        self._m: tuple[int, float, float, int] | None = None  # step, t0, t1, windows done
        self._period = 0.0

    def emit(self, doc) -> None:
        match doc:
            case StepBegan() | MeasureEnded():
                self._m = None
            case MeasureBegan(step, t0, t1):
                self.attempts[step.index] = self.attempts.get(step.index, 0) + 1
                self._m = (step.index, t0, t1, 0)
                self._period = 10 / step.frequency_hz
            case BlocksMeasured(_, blocks):
                self._measured(blocks)
            case WindowsDiscarded(upto_step):
                self.windows = [r for r in self.windows if r["step"] > upto_step]
            case RunStateChanged(state, _, step, t_s, drive, output_on):
                self.states.append((state, step.index, t_s, drive, output_on))

    def _measured(self, blocks):
        if self._m is None or not blocks:
            return
        i, t0, t1, k = self._m
        newest = max(float(b.t_s[-1]) for b in blocks if b.channel == "x_L" and len(b.t_s))
        p = self._period
        while t0 + p * (k + 1) <= min(newest, t1) + 1e-9:
            w0, w1 = t0 + p * k, t0 + p * (k + 1)
            self.windows.append({"step": i, "t0_s": w0, "t1_s": w1})
            if self.warn(i, self.attempts[i], k):
                self.events.append(
                    SimpleNamespace(
                        level="warn",
                        step=i,
                        t_s=w1,
                        channel="p_ch",
                        value=2e-3,
                        limit=1e-4,
                        message=f"window {k} warned",
                    )
                )
            k += 1
        self._m = (i, t0, t1, k)

    def step_result(self, step):
        return {}

    def result_ready(self, step):
        return True

    def drain(self, until=None):
        events, self.events = self.events, []
        windows, self.windows = self.windows, []
        what = until.what if until is not None else None
        return Drained(
            events=events,
            windows=windows,
            ready=self.result_ready(until.step) if what == "arrived" else True,
            results=self.step_result(until.step) if what == "result" else None,
        )

    def close(self):
        return {}


def test_the_residual_warning_held_for_n_windows_suspends_and_the_re_run_is_clean(tmp_path):
    rig = FakeRig()
    rig.on_read = lambda t: (setattr(rig, "acc_pa", 4e5), time.sleep(0.005))
    # step 0, first attempt: windows 0, 1 warn, 2 clean, 3, 4, 5 warn: 3 in a row end at 5
    live = WarningListener(lambda i, attempt, k: i == 0 and attempt == 1 and k in (0, 1, 3, 4, 5))
    txt = text("residual_windows: 3\nresume_after_s: 0.1\n").replace(
        "measure_s: 0.3", "measure_s: 0.5"
    )
    out = runner(tmp_path, txt, rig, live=live).run()
    assert out.status == "completed", out.reason
    with S.open(out.path) as s:
        sus = s.suspensions
        assert len(sus) == 1 and sus.iloc[0]["cause"] == "residual warning held for 3 windows"
        row = sus.iloc[0]
        t_m0 = 0.2  # the first attempt's measure start (settle 0.2 s from the drive change at 0)
        assert row["t0_s"] == pytest.approx(t_m0 + 6 * 10 / 150, abs=1e-9)  # window 5's end
        # the fake's twin tells at once; the runner asks its listener at 20 Hz of wall time
        # (ListenerLink.blocks): 50 ms of wall, at most 10 reads of 10 ms here (each sleeps
        # 5 ms), and the poll that sees it holds
        assert 0 <= row["t_hold_s"] - row["t0_s"] <= 0.11
        assert live.attempts == {0: 2, 1: 1}  # step 0 re-run, clean
        assert s.summary.loc[0, "measure_start_s"] >= row["t1_s"] + 0.2 - 1e-9
        assert (s.events["kind"] == "residual_warning").sum() == 5
    # the listener told of the hold (output off: no drive) and of the resume
    assert [x[0] for x in live.states] == ["suspended", "resumed"]
    assert live.states[0][3] == (150.0, 0.0, 0.0) and live.states[0][4] is False


# ------------------------------------------------------------------ the protocol's block
# (nothing is connected: a bad block is refused before, `rig check` connects nothing)


def test_a_bad_suspender_field_is_refused_in_one_line(tmp_path):
    p = sim_protocol(tmp_path, suspend="p_acc_min_mpa: 0.5\np_acc_max_mpa: 0.4\n")
    for cmd in (check, run):
        res = CliRunner().invoke(cmd, [str(p)] + (["--fast"] if cmd is run else []))
        assert res.exit_code == 2, res.output
        lines = res.output.strip().splitlines()
        assert lines[0] == "error: protocol rejected" and len(lines) == 2, lines
        assert lines[1].startswith(f"{p}:") and "defaults.suspend" in lines[1]
        assert "p_acc_min_mpa = 0.5 MPa must be below p_acc_max_mpa = 0.4 MPa" in lines[1]
        assert "Traceback" not in res.output
    p = sim_protocol(tmp_path, suspend="resume_after_s: -1\n")
    res = CliRunner().invoke(check, [str(p)])
    assert res.exit_code == 2
    assert "defaults.suspend.resume_after_s: Input should be greater than or equal to 0" in (
        res.output
    )
    p = sim_protocol(tmp_path, suspend="hold: setpoint\nhold_vpp_v: 9\n")  # above max_vpp_v 8 V
    res = CliRunner().invoke(check, [str(p)])
    assert res.exit_code == 2 and "defaults.suspend.hold_vpp_v: hold_vpp_v = 9 V is above" in (
        res.output
    )


def test_rig_check_shows_the_suspenders(tmp_path):
    res = CliRunner().invoke(check, [str(sim_protocol(tmp_path))])
    assert res.exit_code == 0, res.output
    assert "suspend: the accumulator outside [0.2, 0.8] MPa" in res.output
    assert "resume 0.2 s after it is clear" in res.output
    res = CliRunner().invoke(check, ["smoke.yaml"])  # no suspend block: the operator only
    assert res.exit_code == 0 and "suspend: the operator's pause only (key p" in res.output


# ---------------------------------------------------------------- files in a shared folder


def _plant(link: Path, victim: Path) -> None:
    link.parent.mkdir(parents=True, exist_ok=True)
    os.symlink(victim, link)


def test_control_file_never_written_through_a_planted_symlink(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    session = tmp_path / "shared" / "20261224T000000Z_smoke.h5"
    n = session.name
    # the names the control file's writer used to use, and the control file's own name
    _plant(session.parent / f".{n}.run.{os.getpid()}.tmp", victim)
    _plant(session.parent / f".{n}.run", victim)
    cf = C.ControlFile(session)
    cf.state("operator", 1.0)
    assert victim.read_text() == "precious\n"  # was overwritten with the control JSON
    assert (session.parent / f".{n}.run").is_file()
    assert not (session.parent / f".{n}.run").is_symlink()  # the link replaced, not followed
    cf.close()


def test_pause_request_never_written_through_a_planted_symlink(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    session = tmp_path / "shared" / "20261224T000000Z_smoke.h5"
    session.parent.mkdir()
    cf = C.ControlFile(session)  # this process plays the running `rig run`
    req = session.parent / f".{session.name}.request"
    _plant(req.with_name(req.name + f".{os.getpid()}.tmp"), victim)
    _plant(req, victim)
    with pytest.raises(C.ControlError, match="did not answer"):
        C.send_request(session.parent, "pause", timeout_s=0.2)  # nobody takes it: times out
    assert victim.read_text() == "precious\n"
    cf.close()
