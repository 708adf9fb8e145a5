"""`rig run PROTOCOL.yaml` (rig/cli/run.py): the built-in simulated rig end to end, bad input,
and real signals to a real run in a subprocess: Ctrl-C twice, and kill -9."""

from __future__ import annotations

import os
import queue
import contextlib
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from rig import session as S
from rig.cli.run import run

from tests.procs import children, cmdline, running
from drivers.bench.fake import CHANNELS, FakeRig
from tests.rig.run.test_runner import protocol_text

REPO = Path(__file__).resolve().parents[3]


def invoke(args, **kw):
    return CliRunner().invoke(run, [str(a) for a in args], catch_exceptions=False, **kw)


def only_session(d: Path) -> Path:
    files = sorted(Path(d).glob("*.h5"))
    assert len(files) == 1, files
    return files[0]


# --------------------------------------------------------------------------------------------
# the built-in simulated rig


def test_smoke_fast_on_the_simulated_rig(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a bare name is found among the shipped ones
    res = invoke(["smoke.yaml", "--fast", "--out", "tmp"])
    assert res.exit_code == 0, res.output
    path = only_session(tmp_path / "tmp")
    assert str(path.name) in res.output and "rig.session.open(" in res.output
    # the seconds between the connect and the first step line are said, not silent
    assert "starting  the twin and the rerun stream" in res.output
    # what to do next, by name: the report of this session, its recording (saved: no display)
    assert f"rig report {Path('tmp') / path.name}" in res.output
    assert f"rerun {Path('tmp') / path.with_suffix('.rrd').name}" in res.output
    lines = [ln for ln in res.output.splitlines() if re.match(r"^\[\d/3\] ", ln)]
    assert len(lines) == 3 and "200 Hz  4 Vpp" in lines[1] and "L/min" in lines[1]
    with S.open(path) as s:
        assert s.status == "completed" and s.steps_done == s.n_steps == 3
        summ = s.summary
        assert len(summ) == 3 and list(summ["status"]) == ["completed"] * 3
        assert s.verify() and all(s.verify().values())
        assert "max_pressure_mpa" in s.files["protocol.yaml"]
        assert "simulated: true" in s.files["rig.yaml"]
        assert "A_L" in s.files["parameters.yaml"]
        for st in s.steps:
            df = s.step(st.index)
            assert set(df.columns) == set(CHANNELS)
            n = df.count()
            # ramp + settle + measure >= 0.55 s at 1 kHz (CAN, coil monitors too) and 15 Hz
            # (flow meter): >= 550 samples; 500 leaves room for the first step's start. (Before
            # virtual-time holds, a loaded machine lost up to 25 % of a step's CAN samples in
            # --fast; seen since, with three CPU hogs: >= 564.)
            assert (n[["p_ch", "p_h", "p_l", "p_acc", "x_L", "v_L"]] >= 500).all(), n
            assert (n[["i_coil", "u_coil"]] >= 500).all() and n["flow"] >= 7, n
        # sane values: the accumulator holds its 0.4 MPa charge (pumping moves it little), the
        # high side sits above it and below the 4 MPa limit; flow is positive at 150/200 Hz,
        # 4 Vpp and comes out the same from the piston's displacement and from the flow meter
        # (independent paths: 15 Hz readings of a pulsating flow over 0.3 s scatter by ~5 %)
        assert np.allclose(summ["p_acc_mean_mpa"], 0.4, atol=0.05)
        assert ((summ["p_h_mean_mpa"] > 0.35) & (summ["p_h_peak_mpa"] < 4.0)).all()
        assert (summ["flow_lpm"] > 0.1).all()
        # what acquisition delivered is on record; in --fast nothing is skipped or missing
        import json

        acq = json.loads(s.events.set_index("kind").loc["acquisition", "message"])
        assert acq["can_sync_skipped"] == 0 and acq["can_missing"] == 0, acq
        assert acq["can_sync_sent"] > 1500 and acq["can_bad_frames"] == 0, acq
        rel = (summ["flow_lpm"] - summ["flow_meter_lpm"]).abs() / summ["flow_meter_lpm"]
        assert (rel < 0.15).all(), summ[["flow_lpm", "flow_meter_lpm"]]
        # the 2 kg load of step 2 costs flow at the same drive (paper Fig 4: flow falls with load)
        assert summ.loc[2, "flow_lpm"] < summ.loc[1, "flow_lpm"]
        assert (summ["i_peak_a"] > 1.0).all() and (summ["i_peak_a"] < 5.0).all()


def test_rerun_serve_says_the_address_to_open(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = invoke(["smoke.yaml", "--fast", "--no-twin", "--rerun", "serve", "--out", "s"])
    assert res.exit_code == 0, res.output
    m = re.search(r"serving the run at (rerun\+http://127\.0\.0\.1:\d+/\w+)", res.output)
    assert m and f"`rerun {m.group(1)}`" in res.output, res.output
    assert "rerun s/" not in res.output  # nothing saved: no recording to name


def test_default_out_is_sessions_under_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(
        "drivers.bench.rig.Rig.open", classmethod(lambda cls, f=None, **kw: FakeRig())
    )
    res = invoke(["smoke"])
    assert res.exit_code == 0, res.output
    assert only_session(tmp_path / "sessions").name.endswith("_smoke.h5")


def test_trip_exits_3_with_the_reason(tmp_path, monkeypatch):
    def fake(cls, f=None, **kw):
        rig = FakeRig()
        rig.spike = (0.3, "p_ch", 9e6)
        return rig

    monkeypatch.setattr("drivers.bench.rig.Rig.open", classmethod(fake))
    res = invoke(["smoke", "--out", tmp_path])
    assert res.exit_code == 3, res.output
    assert "aborted: trip: over-pressure: p_ch" in res.output and "max_pressure 4 MPa" in res.output
    with S.open(only_session(tmp_path)) as s:
        assert s.status == "aborted"


def test_unexpected_error_exits_1_in_one_line(tmp_path, monkeypatch):
    def fake(cls, f=None, **kw):
        rig = FakeRig()
        rig.raise_at = (0.3, KeyError("no such thing"))
        return rig

    monkeypatch.setattr("drivers.bench.rig.Rig.open", classmethod(fake))
    res = invoke(["smoke", "--out", tmp_path])
    assert res.exit_code == 1
    assert "error: run failed: KeyError: 'no such thing'" in res.output
    assert "Traceback" not in res.output and "--debug" in res.output
    res = invoke(["smoke", "--out", tmp_path, "--debug"])
    assert res.exit_code == 1 and "Traceback" in res.output


# --------------------------------------------------------------------------------------------
# bad input: exit 2, no traceback, nothing touched


@pytest.fixture
def no_rig(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("the rig was opened for bad input")

    monkeypatch.setattr("drivers.bench.rig.Rig.open", classmethod(refuse))


def test_unknown_key_in_protocol(tmp_path, no_rig):
    p = tmp_path / "bad.yaml"
    p.write_text(protocol_text().replace("max_pressure_mpa:", "max_presure_mpa:"))
    res = invoke([p, "--out", tmp_path])
    assert res.exit_code == 2
    assert re.search(rf"{re.escape(str(p))}:4: limits\.max_presure_mpa: unknown key", res.output)
    assert "did you mean 'max_pressure_mpa'" in res.output and "Traceback" not in res.output
    assert not list(tmp_path.glob("*.h5"))


def test_bad_value_in_protocol(tmp_path, no_rig):
    p = tmp_path / "bad.yaml"
    p.write_text(protocol_text().replace("settle_s: 0.2", "settle_s: fast"))
    res = invoke([p, "--out", tmp_path])
    assert res.exit_code == 2
    m = re.search(rf"{re.escape(str(p))}:(\d+): defaults\.settle_s: ", res.output)
    assert m, res.output
    assert p.read_text().splitlines()[int(m.group(1)) - 1].strip() == "settle_s: fast"


def test_missing_protocol(tmp_path, no_rig):
    res = invoke([tmp_path / "nope.yaml"])
    assert res.exit_code == 2 and "no such protocol file" in res.output


REAL_RIG = textwrap.dedent("""\
    name: bench rig
    simulated: false
    can: {interface: socketcan, channel: can0}
    generator: {port: /dev/ttyUSB0}
    amplifier: {port: /dev/ttyUSB1}
    flowmeter: {port: /dev/ttyUSB2}
    cylinder: {stroke_m: 0.2, recentre_to_m: -0.09}   # room for smoke's steps (rig/run/stroke.py)
    """)


def test_fast_on_a_real_rig_is_refused(tmp_path, no_rig):
    rf = tmp_path / "bench.yaml"
    rf.write_text(REAL_RIG)
    res = invoke(["smoke", "--rig", rf, "--fast", "--out", tmp_path])
    assert res.exit_code == 2
    assert "--fast" in res.output and "simulated: false" in res.output


def test_protocol_rig_file_is_used_and_checked(tmp_path, no_rig):
    """The protocol names a rig file (relative to itself): it is loaded, and --fast refused."""
    (tmp_path / "bench.yaml").write_text(REAL_RIG)
    p = tmp_path / "p.yaml"
    p.write_text(protocol_text().replace("limits:", "rig: bench.yaml\nlimits:"))
    res = invoke([p, "--fast", "--out", tmp_path])
    assert res.exit_code == 2 and str(tmp_path / "bench.yaml") in res.output


def test_bad_rig_file(tmp_path, no_rig):
    rf = tmp_path / "r.yaml"
    rf.write_text(REAL_RIG.replace("generator:", "generatr:"))
    res = invoke(["smoke", "--rig", rf])
    assert res.exit_code == 2 and "rig file rejected" in res.output and "generatr" in res.output


def test_protocol_beyond_the_rigs_hard_limits(tmp_path, no_rig):
    rf = tmp_path / "sim.yaml"
    rf.write_text(
        (REPO / "drivers" / "simulated_rig.yaml")
        .read_text()
        .replace("max_vpp_v: 10.0", "max_vpp_v: 3.0")
    )
    res = invoke(["smoke", "--rig", rf, "--fast"])
    assert res.exit_code == 2
    assert "vpp_v = 4 V is above max_vpp_v = 3 V (rig)" in res.output


def test_registered_on_the_rig_group():
    from rig.cli import main

    if "run" not in main.commands:
        pytest.skip(
            "`run` is not registered on the rig group yet (rig/cli/app.py: the lead's file)"
        )
    assert main.commands["run"] is run


# --------------------------------------------------------------------------------------------
# real signals to a real run (subprocess, real time)


class Proc:
    """`python -m rig.cli.run ...` with its stdout read line by line in a thread."""

    def __init__(self, args, cwd):
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.p = subprocess.Popen(
            [sys.executable, "-m", "rig.cli.run", *map(str, args)],
            cwd=cwd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        self.lines: list[str] = []
        self.q: queue.Queue[str] = queue.Queue()
        self.t = threading.Thread(target=self._read, daemon=True)
        self.t.start()

    def _read(self):
        for line in self.p.stdout:
            self.lines.append(line)
            self.q.put(line)

    def wait_for(self, pattern, timeout):
        deadline = time.monotonic() + timeout
        rx = re.compile(pattern)
        while time.monotonic() < deadline:
            try:
                line = self.q.get(timeout=0.1)
            except queue.Empty:
                if self.p.poll() is not None:
                    break
                continue
            if rx.search(line):
                return line
        self.p.kill()
        raise AssertionError(
            f"{pattern!r} not seen; stdout:\n{''.join(self.lines)}\nstderr:\n{self.p.stderr.read()}"
        )


def real_time_protocol(tmp_path, steps, settle, measure):
    p = tmp_path / "rt.yaml"
    p.write_text(
        protocol_text(
            name="rt", steps=steps, axis="vpp_v", settle=settle, measure=measure, ramp=0.05
        )
    )
    return p


def test_ctrl_c_twice_aborts_after_the_safe_state(tmp_path):
    p = real_time_protocol(tmp_path, "[4, 5, 6]", settle=0.5, measure=2.0)  # 7.7 s rig time
    proc = Proc([p, "--out", tmp_path / "out"], cwd=tmp_path)
    proc.wait_for(r"operator: Remove the load mass", timeout=60)  # connected, step 1 running
    time.sleep(1.0)  # (the paced clock may run at half speed here)
    proc.p.send_signal(signal.SIGINT)
    time.sleep(0.05)
    proc.p.send_signal(signal.SIGINT)  # a second Ctrl-C during the safe state
    rc = proc.p.wait(timeout=30)
    proc.t.join(5)
    err = proc.p.stderr.read()
    out = "".join(proc.lines)
    assert rc == 130, (out, err)
    assert "stopping: putting the rig in its safe state" in err
    assert "still stopping" in err and "Traceback" not in err
    assert "safe state: generator output off, amplifier standby" in out
    path = only_session(tmp_path / "out")
    with S.open(path) as s:
        assert s.status == "aborted" and s.reason == "interrupted by operator"
        ev = s.events
        assert (ev["kind"] == "safe_state").sum() == 2  # before the run, and at the end
        assert "FAILED" not in " ".join(ev["message"])
        assert s.summary.iloc[-1]["status"] == "aborted"
        # the data up to the stop are kept: the last samples are from the safe state's time,
        # less 50 ms (a few SYNC periods) and however late the SYNC master ran at worst (a
        # stall there delays the last samples, it does not lose buffered ones), and the step
        # holds 0.4 s or more of them (1 s of wall time after the step began, on a paced clock
        # that a busy machine may slow to half speed, less its start)
        import json

        acq = json.loads(ev.loc[ev["kind"] == "acquisition", "message"].iloc[-1])
        t_stop = ev.loc[ev["kind"] == "aborted", "t_s"].iloc[0]
        c = s.channel(0, "p_h")
        assert c.t_s.max() >= t_stop - 0.05 - acq["can_late_max_s"], (c.t_s.max(), t_stop, acq)
        assert c.t_s.max() - c.t_s.min() >= 0.4


def test_kill_9_leaves_every_completed_step(tmp_path):
    p = real_time_protocol(tmp_path, "[4, 5, 6, 4]", settle=0.2, measure=0.6)
    proc = Proc([p, "--out", tmp_path / "out"], cwd=tmp_path)
    proc.wait_for(r"^\[2/4\] ", timeout=60)  # two steps completed
    kids = children(proc.p.pid)  # the simulated rig's process, the twin's
    assert len(kids) >= 2, kids
    proc.p.send_signal(signal.SIGKILL)
    proc.p.wait(timeout=10)
    # they notice their parent is gone and end (polled every 0.5 s; 10 s is plenty)
    deadline = time.monotonic() + 10
    while any(running(c) for c in kids) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = {c: cmdline(c) for c in kids if running(c)}
    assert not left, f"orphans left running: {left}"
    path = only_session(tmp_path / "out")
    with S.open(path) as s:
        assert s.status == "crashed"
        assert s.steps_done >= 2, (s.summary[["status"]], "".join(proc.lines)[-600:])
        summ = s.summary
        for i in (0, 1):
            row = summ.loc[i]
            assert row["status"] == "completed" and row["flow_lpm"] > 0
            # every sample the step had when it ended (the summary row counts them) is in the
            # file, for every channel, and all of them are from before its end of measurement
            stored = 0
            for ch in CHANNELS:
                c = s.channel(i, ch)
                stored += c.t_s.size
                assert c.t_s.size and c.t_s.max() < row["t_end_s"], ch
            assert stored == row["n_samples"] > 0
            assert set(s.step(i).columns) == set(CHANNELS)
            # the runner waits for every fast channel (CAN, coil current) to reach the end of
            # measurement, however late it runs, so none of a step's samples lands in the next
            # step's group (when it did not wait, a lagging SYNC put a step's last 0.2 s there).
            # Checked on whatever of the next step's data reached the file before the kill.
            if i + 1 < s.n_steps:
                for ch in CHANNELS:
                    if ch in ("flow", "volume"):
                        continue
                    nxt = s.channel(i + 1, ch).t_s
                    assert nxt.size == 0 or nxt.min() >= row["t_end_s"], (
                        ch,
                        nxt.min(),
                        row["t_end_s"],
                    )


def _charged(rig: FakeRig) -> FakeRig:
    """The fake real rig's accumulator at smoke's 0.4 MPa: its p_acc is checked after the prompt."""
    rig.acc_pa = 4e5
    return rig


def test_real_rig_prompts_ask_the_operator(tmp_path, monkeypatch):
    """On a real rig (here the fake, simulated=False) each prompt asks; --yes answers them."""
    monkeypatch.setattr(
        "drivers.bench.rig.Rig.open",
        classmethod(lambda cls, f=None, **kw: _charged(FakeRig(simulated=False))),
    )
    res = CliRunner().invoke(run, ["smoke", "--out", str(tmp_path / "a")], input="y\ny\ny\n")
    assert res.exit_code == 0, res.output
    assert res.output.count("Done? [Y/n]") == 3  # smoke: 3 prompts
    assert "Set the load mass to 2 kg" in res.output
    res = CliRunner().invoke(run, ["smoke", "--out", str(tmp_path / "b")], input="n\n")
    assert res.exit_code == 130 and "operator declined" in res.output
    res = CliRunner().invoke(run, ["smoke", "--out", str(tmp_path / "c"), "--yes"])
    assert res.exit_code == 0 and "Done?" not in res.output
    assert res.output.count("(answered yes: --yes)") == 3


def test_a_failed_connect_leaves_a_session_saying_so(tmp_path, monkeypatch):
    """Like a run's start and stop documents: the run passed validation, so it is on record,
    with the reason and what was opened and identified before the connect failed."""
    from drivers.core.errors import SensorSilent

    def fail(cls, f=None, **kw):
        e = SensorSilent(0x13, "p_l", "no SDO answer to a ping", command="SDO 0x1000")
        e.identified = (
            "CAN bus (socketcand, meha): opened",
            "CAN node 0x11 (p_ch): Danfoss DST P92C, commissioned",
        )
        raise e

    monkeypatch.setattr("drivers.bench.rig.Rig.open", classmethod(fail))
    res = invoke(["smoke", "--out", tmp_path])
    assert res.exit_code == 1 and "cannot connect the rig" in res.output
    with S.open(only_session(tmp_path)) as s:
        assert s.status == "failed" and "0x13" in s.reason and s.steps_done == 0
        ev = s.events
        msg = ev.loc[ev["kind"] == "connect", "message"].iloc[0]
        assert "CAN node 0x11 (p_ch)" in msg and "socketcand" in msg


def test_a_disk_that_fills_mid_run_ends_in_one_line(tmp_path):
    """The free-space check passes (8 MB for a session of at most ~5 MB), then another program
    fills the disk during step 2: one line naming the folder and the step, exit 1, the file valid
    up to its last flush (a tmpfs of our own: needs root, as CI is)."""
    import subprocess

    from tests.procs import RigRun

    mnt = tmp_path / "small"
    mnt.mkdir()
    if (
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(mnt)], capture_output=True
        ).returncode
        != 0
    ):
        pytest.skip("cannot mount a small tmpfs here (not root)")
    try:
        run = RigRun(
            ["sweep_200Hz.yaml", "--no-twin", "--rerun", "off", "--out", mnt], cwd=tmp_path
        )
        run.wait_line(r"^\[\s*2/36\]", 60)
        with open(mnt / "filler", "wb") as f:  # the other program
            with contextlib.suppress(OSError):
                while True:
                    f.write(b"\0" * (1 << 16))
        rc = run.wait(60)
        assert rc == 1, (run.stdout, run.stderr)
        errors = [ln for ln in run.stderr.splitlines() if ln.strip()]
        assert len(errors) == 1 and errors[0].startswith(f"error: no space left on {mnt}"), (
            run.stderr
        )
        assert "session kept up to step" in errors[0] and "Traceback" not in run.stderr
        (mnt / "filler").unlink()
        with S.open(only_session(mnt)) as s:
            assert s.status == "failed" and "no space left" in s.reason and s.steps_done >= 2
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_a_pause_key_pressed_before_the_first_step_takes_effect_at_it(tmp_path):
    """`p` typed while the rig connects (the terminal still the shell's, cooked) was echoed and
    then thrown away when the run switched the terminal to cbreak: the run never paused."""
    import fcntl
    import select
    import termios

    master, slave = os.openpty()
    before = termios.tcgetattr(slave)

    def ctty() -> None:  # the pty is the run's controlling terminal, its group in front
        fcntl.ioctl(0, termios.TIOCSCTTY, 0)

    out = tmp_path / "s"
    proc = subprocess.Popen(
        [sys.executable, "-m", "rig", "run", "smoke.yaml", "--fast", "--no-twin"]
        + ["--rerun", "off", "--out", str(out)],
        stdin=slave,
        stdout=slave,
        stderr=slave,
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(REPO), "COLUMNS": "200"},
        start_new_session=True,
        preexec_fn=ctty,
    )
    os.write(master, b"p")  # at once: before the protocol is even read
    seen = bytearray()
    resumed = False
    t_end = time.monotonic() + 120  # a hang guard (a --fast smoke run takes ~10 s)
    try:
        while proc.poll() is None and time.monotonic() < t_end:
            if select.select([master], [], [], 0.2)[0]:
                try:
                    seen += os.read(master, 4096)
                except OSError:
                    break
            if not resumed and b"SUSPENDED" in seen:
                os.write(master, b"r")
                resumed = True
        proc.wait(timeout=30)
        after = termios.tcgetattr(slave)
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)
    text = seen.decode("utf-8", "replace")
    assert proc.returncode == 0, text[-2000:]
    assert resumed, text[-2000:]
    with S.open(only_session(out)) as s:
        sus = s.suspensions
        assert len(sus) == 1 and sus.iloc[0]["step"] == 0, sus
        assert sus.iloc[0]["cause"] == "operator pause (key p)"
        assert s.status == "completed" and s.steps_done == 3
    assert after == before  # the terminal's own mode back
    os.close(slave)
