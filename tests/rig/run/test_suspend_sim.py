"""Suspend and resume on the built-in simulated rig (--fast), the fault schedule of the rig file
moving the accumulator pressure out of its band in the middle of a sweep: the step is suspended
with the drive off, re-run, and its flow is the uninterrupted run's; `rig pause` / `rig resume`
from another process on a running `rig run --fast`; a bad suspender field refused in one line.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from drivers.bench.rigfile import CHECK_NAMES
from click.testing import CliRunner

from drivers.bench.rigfile import builtin_path
from rig import session as S
from rig.cli.run import run

ROOT = Path(__file__).resolve().parents[3]


def protocol(tmp_path: Path, steps: str = "[150, 200, 250]", suspend: str = "") -> Path:
    suspend = suspend or "p_acc_min_mpa: 0.2\np_acc_max_mpa: 0.8\nresume_after_s: 0.2\n"
    p = tmp_path / "sus.yaml"
    p.write_text(
        textwrap.dedent("""\
        name: sus
        description: "suspend on the simulated rig"
        limits: {max_pressure_mpa: 4.0, max_coil_current_a: 5.0, max_vpp_v: 8.0,
                 min_frequency_hz: 1.0, max_frequency_hz: 450.0, max_load_kg: 18.0}
        defaults:
          frequency_hz: 200
          vpp_v: 4
          accumulator_mpa: 0.4
          settle_s: 0.25
          measure_s: 0.3
          ramp_s: 0.05
          suspend:
        """)
        + textwrap.indent(suspend, "    ")
        + f"sweeps:\n  - axis: frequency_hz\n    values: {steps}\n"
    )
    return p


def rig_file(tmp_path: Path, faults: list[dict], channels: dict | None = None) -> Path:
    d = yaml.safe_load(builtin_path().read_text())
    d["simulation"]["faults"] = faults
    # the faults' times are for the steps: no commissioning probe before them (rig/run/probe.py)
    d["checks"] = {n: {"commissioning": "off"} for n in CHECK_NAMES}
    if channels:
        d["channels"] = {**d.get("channels", {}), **channels}
    f = tmp_path / "rig.yaml"
    f.write_text(yaml.safe_dump(d))
    return f


def run_fast(
    tmp_path: Path, name: str, faults: list[dict], channels: dict | None = None
) -> tuple[object, Path]:
    out = tmp_path / name
    out.mkdir()
    res = CliRunner().invoke(
        run,
        [
            str(protocol(out)),
            "--fast",
            "--rig",
            str(rig_file(out, faults, channels)),
            "--rerun",
            "off",
            "--no-twin",
            "--out",
            str(out / "s"),
        ],
    )
    return res, next((out / "s").glob("*.h5"))


# step 1 (200 Hz) measures over ~0.82..1.12 s of rig time: p_acc +1 MPa (out of the band
# [0.2, 0.8] MPa around its 0.4 MPa) from 0.95 s, back at 1.1 s
P_ACC_OUT = [
    {"at_s": 0.95, "instrument": "plant", "fault": "pressure_offset_p_acc", "value": 1.0e6},
    {"at_s": 1.1, "instrument": "plant", "fault": "pressure_offset_p_acc", "value": 0.0},
]


def armed(s) -> float:
    """The rig time the fault schedule was armed at (the rig's start of acquisition)."""
    ev = s.events
    return float(ev.loc[ev["kind"] == "fault_schedule", "t_s"].iloc[0])


def test_a_suspension_mid_sweep_on_the_simulated_rig(tmp_path):
    res0, plain = run_fast(tmp_path, "plain", [])
    res, path = run_fast(tmp_path, "sus", P_ACC_OUT)
    assert res0.exit_code == 0 and res.exit_code == 0, res.output
    assert "SUSPENDED step 2" in res.output and "resumed at" in res.output
    with S.open(plain) as s0, S.open(path) as s:
        assert s.status == "completed" and s.steps_done == 3
        sus = s.suspensions
        assert len(sus) == 1, sus
        row = sus.iloc[0]
        assert row["step"] == 1 and row["ended"] == "resumed" and "p_acc" in row["cause"]
        # the condition from the first sample out of the band: the fault's SYNC, 1 ms steps
        # (at_s counts from the rig's start of acquisition: `armed`, a few ms of rig time)
        a = armed(s)
        assert a + 0.95 <= row["t0_s"] <= a + 0.95 + 0.005
        # the hold within 50 ms of rig time of it, as the runner saw it ...
        assert row["t_hold_s"] - row["t0_s"] <= 0.05
        # ... and as the instruments say: the coil current gone (below 0.05 A, 25x the
        # simulated monitor's 2 mA noise; it runs at ~3 A) from 50 ms after the condition on
        i = s.channel(1, "i_coil")
        held = (i.t_s >= row["t0_s"] + 0.05) & (i.t_s < row["t1_s"])
        assert held.sum() > 200 and np.max(np.abs(i.value[held])) < 0.05
        # resumed once clear (from ~1.1 s) for resume_after_s 0.2 s
        assert a + 1.3 <= row["t1_s"] <= a + 1.3 + 0.05
        # 0 duplicate or out-of-order samples: every CAN channel's samples over the steps in
        # order, one per 1 ms SYNC, none twice, none missing (the suspended ones included)
        for ch in ("p_ch", "p_h", "p_l", "p_acc", "x_L", "v_L", "i_coil"):
            parts = [s.channel(k, ch).t_s for k in range(3)]
            t = np.concatenate(parts)
            d = np.diff(t)
            assert d.min() > 0.5e-3 and d.max() < 1.5e-3, (ch, d.min(), d.max())
        # the held samples are in step 1's data, and in none of its results: its measurement
        # is the re-run's, from its own settle after the resume
        summ, summ0 = s.summary, s0.summary
        assert summ.loc[1, "measure_start_s"] >= row["t1_s"] + 0.25 - 1e-6
        p = s.channel(1, "p_acc")
        assert np.max(p.value[(p.t_s > 0.96) & (p.t_s < 1.09)]) > 1.2e6
        assert summ.loc[1, "p_acc_mean_mpa"] == pytest.approx(0.4, abs=0.01)
        # the re-run step's flow is the uninterrupted run's: within 0.2 %. Two uninterrupted
        # --fast runs differ by ~0.01 % (1 um position noise over a 0.3 s window, a few ms of
        # timing); the re-run (from rest, output off) measured 0.014 % off. A held sample in
        # the window would show: 10 ms of a still piston in the 0.3 s window is 3 %
        for k in range(3):
            assert summ.loc[k, "flow_lpm"] == pytest.approx(summ0.loc[k, "flow_lpm"], rel=2e-3)


def test_an_emcy_the_rig_file_makes_a_warning_suspends_on_the_simulated_rig(tmp_path):
    """The p_h sensor's node raises EMCY 0x4210 (temperature) in step 1's measurement; the rig
    file says `channels.p_h.emcy: warn`: the CAN master reads the EMCY on the bus, its sensor
    driver gives it the rig file's effect, and that effect (not the event's text) suspends."""
    emcy = [{"at_s": 0.95, "instrument": "p_h", "fault": "emcy", "value": 0x4210}]
    res, path = run_fast(tmp_path, "emcy", emcy, {"p_h": {"emcy": "warn", "stuck_frames": 500}})
    assert res.exit_code == 0, res.output
    with S.open(path) as s:
        assert s.status == "completed" and s.steps_done == 3
        sus = s.suspensions
        assert len(sus) >= 1, sus
        row = sus.iloc[0]
        assert row["step"] == 1 and row["ended"] == "resumed", row
        assert "EMCY warning" in row["cause"] and "0x4210" in row["cause"], row["cause"]
        # the EMCY travels the bus as a frame: received within a few SYNC periods of 0.95 s
        assert armed(s) + 0.95 <= row["t0_s"] <= armed(s) + 0.95 + 0.02, row
        assert row["t_hold_s"] - row["t0_s"] <= 0.05
        # the same EMCY under the built-in rig file's `flag`: p_h's readings are invalid from
        # it on (no EMCY 0x0000 follows): the EMCY suspends nothing; p_h is then silent (the
        # silence suspender holds) until its trip time ends the run
    res0, flagged = run_fast(tmp_path, "flag", emcy)
    assert res0.exit_code == 3, res0.output
    assert "p_h: no valid reading" in res0.output
    with S.open(flagged) as s0:
        causes = list(s0.suspensions["cause"])
        assert s0.status == "aborted" and not [c for c in causes if "EMCY" in c], causes
        assert all("p_h silent" in c for c in causes), causes


def _rig(*args: str, timeout: float = 30) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "rig", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=ROOT,
    )


def _start_run(tmp_path: Path, out: Path) -> subprocess.Popen:
    """`rig run --fast` of six steps in a process of its own, once its control file is there."""
    p = protocol(tmp_path, steps="[150, 175, 200, 225, 250, 275]", suspend="operator: true\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "rig", "run", str(p), "--fast", "--rerun", "off"]
    proc = subprocess.Popen(
        cmd + ["--no-twin", "--out", str(out)],
        stdin=subprocess.DEVNULL,  # not the terminal pytest may run in: no keys
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        cwd=ROOT,
    )
    t0 = time.monotonic()
    while not list(out.glob(".*.h5.run")) and time.monotonic() - t0 < 60:
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    return proc


def test_ctrl_c_while_suspended_by_rig_pause(tmp_path):
    out = tmp_path / "s"
    proc = _start_run(tmp_path, out)
    try:
        paused = _rig("pause", "--out", str(out))
        assert paused.returncode == 0, paused.stderr
        assert "suspended" in paused.stdout
        proc.send_signal(signal.SIGINT)
        text_out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, text_out
    assert "safe state: generator output off, amplifier standby" in text_out
    path = next(out.glob("*.h5"))
    with S.open(path) as s:
        assert s.status == "aborted" and s.reason == "interrupted by operator"
        sus = s.suspensions
        assert len(sus) == 1 and sus.iloc[0]["ended"] == "aborted"
        assert s.steps_done < 6
    assert not list(out.glob(".*.h5.run"))  # the control file gone with the run


def test_rig_pause_and_resume_on_a_running_rig_run(tmp_path):
    out = tmp_path / "s"
    proc = _start_run(tmp_path, out)
    try:
        paused = _rig("pause", "--out", str(out))
        assert paused.returncode == 0, paused.stderr
        assert "suspended (operator pause (rig pause))" in paused.stdout
        time.sleep(0.5)
        resumed = _rig("resume", "--out", str(out))
        assert resumed.returncode == 0, resumed.stderr
        assert "running" in resumed.stdout
        text_out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, text_out
    path = next(out.glob("*.h5"))
    with S.open(path) as s:
        assert s.status == "completed" and s.steps_done == 6
        sus = s.suspensions
        assert len(sus) == 1 and sus.iloc[0]["cause"] == "operator pause (rig pause)"
        assert sus.iloc[0]["ended"] == "resumed"
    # the run over: no session running any more, said in one line, within seconds
    t = time.monotonic()
    gone = _rig("pause", "--out", str(out))
    assert gone.returncode == 2 and time.monotonic() - t < 10
    assert gone.stderr.strip().count("\n") == 0 and "no running session" in gone.stderr
