"""The calibration expiry rule on the commands (rig/cli/calibration.py): `rig check` and `rig run`
refuse a past-due calibration, exit 2, one line per channel, before anything connects and with no
session written; `--allow-expired-calibration` runs and the session records it (an attribute and
an event) beside the calibrations in force and every channel's uncertainty budget; `rig devices`
shows each due date and warns 30 days ahead. Today is injected (drivers.bench.calibration.today)."""

from __future__ import annotations

import datetime
import json

import h5py
import pytest
from click.testing import CliRunner

from drivers.bench.fake import FakeRig
from drivers.channels import CHANNEL_UNITS
from drivers.bench.rigfile import builtin_path
from rig import session as S
from rig.cli.devices import devices
from rig.cli.protocols import check
from rig.cli.run import run

TODAY = datetime.date(2026, 6, 2)  # p_h due 2026-06-01: expired; p_l due 2026-06-20: due soon
CALS = """calibration:
  p_h: {scale: 1.002, offset: -350, units: Pa, certificate: "DKD-1234", date: 2025-06-01, due: 2026-06-01, U: 0.1 %}
  p_acc: {units: Pa, certificate: "DKD-77", due: 2026-05-30}
  p_l: {units: Pa, certificate: "DKD-5", due: 2026-06-20}
  x_L: {units: m, scale: 1.0}
"""
REFUSED = [
    "error: calibration of p_h expired on 2026-06-01 (certificate DKD-1234): recalibrate, or "
    "run with --allow-expired-calibration",
    "error: calibration of p_acc expired on 2026-05-30 (certificate DKD-77): recalibrate, or "
    "run with --allow-expired-calibration",
]


@pytest.fixture
def rig_file(tmp_path, monkeypatch):
    monkeypatch.setattr("drivers.bench.calibration.today", lambda: TODAY)
    f = tmp_path / "rig.yaml"
    f.write_text(builtin_path().read_text() + CALS)
    return f


@pytest.fixture
def no_rig(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("the rig was opened although a calibration is past due")

    monkeypatch.setattr("drivers.bench.rig.Rig.open", classmethod(refuse))


def invoke(cmd, args):
    return CliRunner().invoke(cmd, [str(a) for a in args], catch_exceptions=False)


def error_lines(output: str) -> list[str]:
    return [ln for ln in output.splitlines() if ln.startswith("error:")]


def test_rig_check_refuses_one_line_per_channel(rig_file, no_rig):
    res = invoke(check, ["smoke", "--rig", rig_file, "-q"])
    assert res.exit_code == 2, res.output
    assert error_lines(res.output) == REFUSED  # in channel order: p_h before p_acc
    assert "OK" not in res.output and "Traceback" not in res.output


def test_rig_check_allows_and_says_so(rig_file, no_rig):
    res = invoke(check, ["smoke", "--rig", rig_file, "-q", "--allow-expired-calibration"])
    assert res.exit_code == 0, res.output
    assert res.output.rstrip().endswith("OK")
    assert "warning: calibration of p_h expired on 2026-06-01" in res.output


def test_in_force_on_the_due_date(rig_file, no_rig, monkeypatch):
    monkeypatch.setattr("drivers.bench.calibration.today", lambda: datetime.date(2026, 5, 30))
    res = invoke(check, ["smoke", "--rig", rig_file, "-q"])
    assert res.exit_code == 0, res.output


def test_rig_run_refuses_before_anything_connects(rig_file, no_rig, tmp_path):
    out = tmp_path / "sessions"
    res = invoke(run, ["smoke", "--rig", rig_file, "--out", out, "--no-twin", "--rerun", "off"])
    assert res.exit_code == 2, res.output
    assert error_lines(res.output) == REFUSED
    assert not out.exists() or not list(out.iterdir())  # no session, nothing made


@pytest.fixture
def fake_rig(monkeypatch):
    monkeypatch.setattr(
        "drivers.bench.rig.Rig.open", classmethod(lambda cls, f=None, **kw: FakeRig(rig_file=f))
    )


def run_session(rig_file, tmp_path, *extra):
    out = tmp_path / "sessions"
    args = ["smoke", "--rig", rig_file, "--out", out, "--no-twin", "--rerun", "off", *extra]
    res = invoke(run, args)
    files = sorted(out.glob("*.h5"))
    return res, files


def test_allowed_run_records_the_flag_the_event_the_calibrations_and_budgets(
    rig_file, fake_rig, tmp_path
):
    res, files = run_session(rig_file, tmp_path, "--allow-expired-calibration")
    assert res.exit_code == 0, res.output
    assert "warning: calibration of p_acc expired on 2026-05-30" in res.output
    assert len(files) == 1
    with h5py.File(files[0], "r") as f:  # read back from the file, as any HDF5 reader would
        attrs = dict(f.attrs)
    assert bool(attrs["allow_expired_calibration"]) is True
    cals = json.loads(attrs["calibrations"])
    assert sorted(cals) == ["p_acc", "p_h", "p_l", "x_L"]  # (to_json sorts the keys)
    assert cals["p_h"]["certificate"] == "DKD-1234" and cals["p_h"]["due"] == "2026-06-01"
    assert cals["p_h"]["expired"] is True and cals["p_l"]["expired"] is False
    assert (cals["p_h"]["U"], cals["p_h"]["U_unit"], cals["p_h"]["k"]) == (0.1, "% of reading", 2)
    budgets = json.loads(attrs["uncertainty_budgets"])
    assert set(budgets) == set(CHANNEL_UNITS)
    ph = budgets["p_h"]
    assert ph["calibration"] == "DKD-1234" and ph["units"] == "Pa" and ph["k"] == 2
    names = [c["name"] for c in ph["components"]]
    assert names == ["temperature", "resolution", "calibration"]  # accuracy terms replaced
    for c in ph["components"]:
        assert c["type"] == "B" and c["source"] and c["distribution"] in ("rectangular", "normal")
    assert [c["name"] for c in budgets["flow"]["components"]] == ["accuracy", "zero_stability"]
    with S.open(files[0]) as s:
        ev = s.events
        msgs = list(ev[ev["kind"] == "calibration_expired"]["message"])
    assert msgs == [
        "calibration of p_h expired on 2026-06-01 (certificate DKD-1234): run with "
        "--allow-expired-calibration",
        "calibration of p_acc expired on 2026-05-30 (certificate DKD-77): run with "
        "--allow-expired-calibration",
    ]


def test_a_run_in_force_records_the_flag_false(rig_file, fake_rig, tmp_path, monkeypatch):
    monkeypatch.setattr("drivers.bench.calibration.today", lambda: datetime.date(2026, 5, 1))
    res, files = run_session(rig_file, tmp_path)
    assert res.exit_code == 0, res.output
    with h5py.File(files[0], "r") as f:
        assert bool(f.attrs["allow_expired_calibration"]) is False
        assert json.loads(f.attrs["calibrations"])["p_h"]["expired"] is False
    with S.open(files[0]) as s:
        assert not (s.events["kind"] == "calibration_expired").any()


def test_rig_devices_shows_due_dates_and_warns(rig_file):
    """On the simulated rig (connects its instruments, in this process's CLI)."""
    res = CliRunner().invoke(devices, ["--rig", str(rig_file)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    rows = [ln for ln in lines if ln.startswith("calibration ")]
    assert rows == [
        "calibration p_h   due 2026-06-01 (certificate DKD-1234, calibrated 2025-06-01)",
        "calibration p_l   due 2026-06-20 (certificate DKD-5)",
        "calibration p_acc due 2026-05-30 (certificate DKD-77)",
        "calibration x_L   no calibration record (scale and offset only, no due date)",
    ]
    warns = [ln for ln in lines if ln.startswith("warning: calibration")]
    assert warns == [
        "warning: calibration of p_h expired on 2026-06-01 (1 days ago)",
        "warning: calibration of p_l is due on 2026-06-20, in 18 days",
        "warning: calibration of p_acc expired on 2026-05-30 (3 days ago)",
    ]
    res = CliRunner().invoke(devices, ["--rig", str(rig_file), "--json"], catch_exceptions=False)
    doc = json.loads(next(ln for ln in res.output.splitlines() if ln.startswith("{")))
    assert (
        doc["calibrations"]["p_l"]["warning"]
        == "calibration of p_l is due on 2026-06-20, in 18 days"
    )


def test_a_failed_connect_session_records_the_calibrations_too(rig_file, tmp_path, monkeypatch):
    from drivers.core.errors import SensorSilent

    def fail(cls, f=None, **kw):
        raise SensorSilent(0x13, "p_l", "no SDO answer to a ping", command="SDO 0x1000")

    monkeypatch.setattr("drivers.bench.rig.Rig.open", classmethod(fail))
    res, files = run_session(rig_file, tmp_path, "--allow-expired-calibration")
    assert res.exit_code == 1 and "cannot connect the rig" in res.output
    with h5py.File(files[0], "r") as f:
        assert bool(f.attrs["connect_failed"]) and bool(f.attrs["allow_expired_calibration"])
        assert json.loads(f.attrs["calibrations"])["p_h"]["certificate"] == "DKD-1234"
        assert "p_h" in json.loads(f.attrs["uncertainty_budgets"])
