"""Calibration records and uncertainty budgets in the rig file (drivers/bench/rigfile.py,
drivers/bench/calibration.py): the forms allowed, each wrong one named by file, line and field;
the expiry rule (in force through the due date) and the 30-day warning, on an injected today;
each channel's budget with the rig file's overrides and its calibration's U."""

from __future__ import annotations

import datetime
import math

import pytest

from drivers.bench import calibration as C
from drivers.channels import CHANNEL_UNITS
from drivers.bench.rigfile import RigFileError, builtin_path, load_rig

BUILTIN = builtin_path().read_text()
D = datetime.date


def rig_with(tmp_path, tail: str):
    f = tmp_path / "rig.yaml"
    f.write_text(BUILTIN + tail)
    return load_rig(f)[0]


def refused(tmp_path, tail: str) -> tuple[str, str, int]:
    """(message, file, line of the tail's last line in the file)."""
    f = tmp_path / "rig.yaml"
    text = BUILTIN + tail
    f.write_text(text)
    with pytest.raises(RigFileError) as e:
        load_rig(f)
    return str(e.value), str(f), len(text.rstrip("\n").splitlines())


FULL = """calibration:
  p_h: {scale: 1.002, offset: -350, units: Pa, certificate: "DKD-1234", date: 2026-06-01, due: 2027-06-01, U: 0.1 %}
"""


def test_a_full_record_reads_with_dates_and_u(tmp_path):
    cal = rig_with(tmp_path, FULL).calibration["p_h"]
    assert (cal.scale, cal.offset, cal.units, cal.certificate) == (1.002, -350.0, "Pa", "DKD-1234")
    assert (cal.date, cal.due) == (D(2026, 6, 1), D(2027, 6, 1))
    assert cal.expanded() == (0.1, "% of reading") and cal.k == 2.0


def test_the_forms_allowed(tmp_path):
    cfg = rig_with(
        tmp_path,
        """calibration:
  p_h: {scale: 1.0, offset: 0, units: Pa}
  p_l: {units: Pa, certificate: C-1, date: 2026-06-01, due: 2027-06-01}
  p_acc: {units: Pa, due: "2027-06-01", U: 350 Pa, k: 2.5}
  flow: {units: m^3/s, U: 0.2%}
""",
    )
    c = cfg.calibration
    assert c["p_h"].due is None and c["p_h"].expanded() is None  # the old form: still valid
    assert c["p_l"].due == D(2027, 6, 1) and c["p_l"].U is None
    assert c["p_acc"].due == D(2027, 6, 1) and c["p_acc"].expanded() == (350.0, "Pa")
    assert c["flow"].expanded() == (0.2, "% of reading")


@pytest.mark.parametrize(
    "entry, field, says",
    [
        ("{units: Pa, due: 20270601}", "calibration.p_h.due", "ISO date YYYY-MM-DD"),
        ('{units: Pa, due: "next June"}', "calibration.p_h.due", "ISO date YYYY-MM-DD"),
        ("{units: Pa, due: 2027-06-01 10:00:00}", "calibration.p_h.due", "ISO date YYYY-MM-DD"),
        ("{units: Pa, date: 2027-13-01}", "calibration.p_h.date", "not a valid timestamp"),
        ("{units: Pa, U: 0.1 percent}", "calibration.p_h.U", "must be % (of reading) or Pa"),
        ("{units: Pa, U: about 1 %}", "calibration.p_h.U", "'<number> %'"),
        ("{units: Pa, U: -1 %}", "calibration.p_h.U", "the number > 0"),
        ("{units: Pa, U: 0.1}", "calibration.p_h.U", "valid string"),
        ("{units: Pa, U: 0.1 %, k: 0.5}", "calibration.p_h.k", "greater than or equal to 1"),
        ("{units: Pa, date: 2026-06-01, due: 2026-05-31}", "calibration.p_h", "before"),
        ("{units: Pa, U: 3 bar}", "calibration.p_h.U", "% (of reading) or Pa"),
        ("{units: Pa, certificate: ''}", "calibration.p_h.certificate", "at least 1"),
        ("{units: Pa, due_date: 2027-06-01}", "calibration.p_h.due_date", "Extra inputs"),
    ],
)
def test_a_wrong_form_names_file_line_and_field(tmp_path, entry, field, says):
    msg, f, line = refused(tmp_path, f"calibration:\n  p_h: {entry}\n")
    assert msg.startswith(f"{f}:{line}: field '{field}"), msg
    assert says in msg, msg
    assert "\n" not in msg


def test_uncertainty_overrides_are_checked_against_the_channel(tmp_path):
    msg, f, line = refused(
        tmp_path,
        "uncertainty:\n  p_h:\n    components:\n"
        "      accuracy: {value: 0.2, unit: bar, source: data sheet}\n",
    )
    assert msg.startswith(f"{f}:") and "uncertainty.p_h.components.accuracy.unit" in msg, msg
    assert "'% of span', '% of reading', 'Pa'" in msg
    msg, *_ = refused(tmp_path, "uncertainty:\n  p_h: {product: PROMASS_83}\n")
    assert "uncertainty.p_h: product PROMASS_83 does not measure pressure" in msg, msg
    msg, *_ = refused(tmp_path, "uncertainty:\n  nope: {product: PROMASS_83}\n")
    assert "uncertainty: unknown channel 'nope'" in msg, msg
    msg, *_ = refused(
        tmp_path,
        "uncertainty:\n  flow:\n    components:\n"
        "      drift: {value: 0.1, unit: '% of span', source: bench}\n",
    )
    assert "uncertainty.flow.span: a component in % of span needs the span" in msg, msg
    msg, *_ = refused(tmp_path, "uncertainty:\n  p_h: {components: {accuracy: {value: 1}}}\n")
    assert "uncertainty.p_h.components.accuracy.unit" in msg and "Field required" in msg


# --------------------------------------------------------------------------------------------
# the expiry rule and the warning, today injected


CALS = """calibration:
  p_h: {units: Pa, certificate: DKD-1234, date: 2025-06-01, due: 2026-06-01}
  p_l: {units: Pa, due: 2026-07-01}
  x_L: {units: m, scale: 1.0}
"""


def test_in_force_through_the_due_date_expired_the_day_after(tmp_path):
    cfg = rig_with(tmp_path, CALS)
    assert C.expired(cfg, D(2026, 6, 1)) == []
    late = C.expired(cfg, D(2026, 6, 2))
    assert [e.channel for e in late] == ["p_h"]
    assert late[0].refusal() == (
        "calibration of p_h expired on 2026-06-01 (certificate DKD-1234): recalibrate, or run "
        "with --allow-expired-calibration"
    )
    assert [e.channel for e in C.expired(cfg, D(2026, 7, 2))] == ["p_h", "p_l"]


def test_today_is_the_system_clock_unless_replaced(tmp_path, monkeypatch):
    cfg = rig_with(tmp_path, CALS)
    assert C.today() == datetime.date.today()
    monkeypatch.setattr(C, "today", lambda: D(2026, 6, 2))
    assert [e.channel for e in C.expired(cfg)] == ["p_h"]


def test_due_rows_warn_30_days_ahead_and_say_when_there_is_no_record(tmp_path):
    cfg = rig_with(tmp_path, CALS)
    rows = {ch: (text, warn) for ch, text, warn in C.due_rows(cfg, D(2026, 5, 1))}
    assert rows["p_h"] == ("due 2026-06-01 (certificate DKD-1234, calibrated 2025-06-01)", "")
    assert rows["x_L"][0].startswith("no calibration record") and rows["x_L"][1] == ""
    warn = {ch: w for ch, _t, w in C.due_rows(cfg, D(2026, 5, 2))}  # 30 days before p_h's
    assert warn["p_h"] == "calibration of p_h is due on 2026-06-01, in 30 days"
    assert warn["p_l"] == ""  # 60 days
    warn = {ch: w for ch, _t, w in C.due_rows(cfg, D(2026, 6, 3))}
    assert warn["p_h"] == "calibration of p_h expired on 2026-06-01 (2 days ago)"
    assert warn["p_l"] == "calibration of p_l is due on 2026-07-01, in 28 days"


def test_the_calibrations_in_force_as_recorded(tmp_path):
    cfg = rig_with(tmp_path, CALS + "  p_acc: {units: Pa, U: 350 Pa}\n")
    rec = C.calibrations_in_force(cfg, D(2026, 6, 2))
    assert list(rec) == ["p_h", "p_l", "p_acc", "x_L"]
    assert rec["p_h"]["due"] == "2026-06-01" and rec["p_h"]["expired"] is True
    assert rec["p_l"]["expired"] is False and rec["p_l"]["judged_on"] == "2026-06-02"
    assert (rec["p_acc"]["U"], rec["p_acc"]["U_unit"], rec["p_acc"]["k"]) == (350.0, "Pa", 2.0)


# --------------------------------------------------------------------------------------------
# budgets from the rig file


def test_a_budget_from_the_products_defaults_and_the_transmitters_range(tmp_path):
    cfg = rig_with(tmp_path, "")
    b = C.channel_budget(cfg, "p_h")  # DST P92C by default, range_mpa [-0.1, 10]: span 10.1 MPa
    assert b.product == "DANFOSS_DST_P92C" and b.span == pytest.approx(10.1e6)
    names = [c.name for c in b.components]
    assert names == ["accuracy", "non_linearity", "temperature", "resolution"]
    span = 10.1e6  # 0.5 %, 0.2 %, 0.05 % of span and 50 Pa, each rectangular
    want = math.sqrt(
        sum((a / math.sqrt(3)) ** 2 for a in (5e-3 * span, 2e-3 * span, 5e-4 * span, 50.0))
    )
    assert b.standard_uncertainty(3e6) == pytest.approx(want, rel=1e-12)  # closed form, fp order
    coil = C.channel_budget(cfg, "i_coil")  # the module's half count through amps_per_volt
    res = next(c for c in coil.components if c.name == "resolution")
    assert res.value == pytest.approx(1.9073486328125e-05 * 1.0 / 2)


def test_the_rig_file_overrides_and_the_calibration_replaces(tmp_path):
    cfg = rig_with(
        tmp_path,
        """uncertainty:
  p_h:
    product: WIKA_D20_9
    span: 4.0e+6
    components:
      temperature: null
      mounting: {value: 20, unit: Pa, source: "bench: 10 degree incline, WIKA CPT-2x p. 59"}
calibration:
  p_h: {units: Pa, certificate: DKD-9, U: 0.05 %}
""",
    )
    b = C.channel_budget(cfg, "p_h")
    assert b.product == "WIKA_D20_9" and b.span == 4.0e6 and b.calibration == "DKD-9"
    assert [c.name for c in b.components] == ["resolution", "mounting", "calibration"]
    x = 2e6  # U 0.05 % of 2 MPa at k 2 -> 500 Pa; 50 Pa and 20 Pa rectangular
    want = math.sqrt(500.0**2 + (50 / math.sqrt(3)) ** 2 + (20 / math.sqrt(3)) ** 2)
    assert b.standard_uncertainty(x) == pytest.approx(want, rel=1e-12)
    assert set(C.budgets(cfg)) == set(CHANNEL_UNITS)


def test_the_flow_budget_in_litres_per_minute(tmp_path):
    """Promass 83: 0.10 % of reading and a zero-point stability of 0.030 kg/h in oil of 870
    kg/m^3 (0.5747 mL/min), both rectangular; at 1.3 L/min, in L/min."""
    b = C.channel_budget(rig_with(tmp_path, ""), "flow")
    lpm = 1e3 * 60  # m^3/s -> L/min
    q = 1.3 / lpm
    zero_lpm = 0.030 / 870 * 1e3 / 60  # kg/h -> m^3/h -> L/h -> L/min
    want_lpm = 2 * math.sqrt((1e-3 * 1.3) ** 2 + zero_lpm**2) / math.sqrt(3)
    # the same closed form in other units: only the conversion's rounding differs
    assert b.expanded(q) * lpm == pytest.approx(want_lpm, rel=1e-9)
