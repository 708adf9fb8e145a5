"""Protocols: schema, validation errors (file, line, field), expansion, shipped files, CLI."""

from __future__ import annotations

import dataclasses

import subprocess
import sys
import textwrap
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from rig.protocol import load as P
from rig.cli.protocols import check, protocols

GOOD = textwrap.dedent("""\
    name: t
    description: a test protocol
    operator: tester
    limits:
      max_pressure_mpa: 2.0
      max_coil_current_a: 5.0
      max_vpp_v: 8.0
      min_frequency_hz: 1
      max_frequency_hz: 450
      max_load_kg: 16
    defaults:
      frequency_hz: 200
      settle_s: 0.3
      measure_s: 0.5
      ramp_s: 0.1
    sweeps:
      - axis: accumulator_mpa
        values: [0.4, 0.6]
        inner:
          axis: load_kg
          values: {start: 0, stop: 16, step: 8}
          inner:
            axis: vpp_v
            values: [4, 6]
    """)


def write(tmp_path: Path, text: str, name: str = "p.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def line_of(text: str, needle: str) -> int:
    for i, ln in enumerate(text.splitlines(), 1):
        if needle in ln:
            return i
    raise AssertionError(needle)


# ---------------------------------------------------------------- shipped protocols

EXPECTED_STEPS = {
    "sweep_200Hz.yaml": 36,
    "sweep_250Hz.yaml": 36,
    "freq_sweep_free.yaml": 128,
    "freq_sweep_2kg.yaml": 32,
    "freq_sweep_4kg.yaml": 32,
    "smoke.yaml": 3,
    "bias_sweep.yaml": 16,
    "accumulator_sweep.yaml": 7,
}


def test_shipped_set():
    assert {p.name for p in P.shipped()} == set(EXPECTED_STEPS)


@pytest.mark.parametrize("name", sorted(EXPECTED_STEPS))
def test_shipped_validates_and_expands(name):
    plan = P.load(name)  # a bare name resolves to the shipped file
    assert len(plan) == EXPECTED_STEPS[name]
    assert plan.text is not None and plan.source.name == name
    assert plan.total_s > 0
    for i, s in enumerate(plan.steps):
        assert s.index == i
        sp = s.setpoints
        if name != "bias_sweep.yaml":  # (its axis is the bias)
            assert sp.bias_v == pytest.approx(sp.vpp_v / 2)  # bias Vpp/2 unless given
        if name != "accumulator_sweep.yaml":  # (its axis is the pre-charge)
            assert sp.accumulator_pa in (4e5, 6e5)  # SI inside
        assert 1e5 <= sp.accumulator_pa <= 1e6  # SI inside: Pa, not MPa
        assert s.measure_s > 0 and s.settle_s >= 0
        assert s.ramp_s <= s.settle_s  # the ramp is part of the settle
    assert plan.steps[0].prompts  # the first step sets up the rig


@pytest.mark.parametrize("name", sorted(EXPECTED_STEPS))
def test_shipped_keep_their_settling_after_the_ramp(name):
    """Since the ramp became part of the settle, the shipped files give settle_s = ramp + the
    settling they had after the ramp before (0.3 s; smoke 0.2 s): same physics, same duration."""
    plan = P.load(name)
    d = plan.protocol.defaults
    after = 0.2 if name == "smoke.yaml" else 0.3
    assert d.settle_s - d.ramp_s == pytest.approx(after)
    assert all(s.settle_s == d.settle_s for s in plan.steps)


def test_sweep_200hz_matches_fig4():
    plan = P.load("sweep_200Hz.yaml")
    sps = [s.setpoints for s in plan]
    assert {sp.frequency_hz for sp in sps} == {200.0}
    assert {sp.vpp_v for sp in sps} == {4.0, 6.0}
    assert {sp.accumulator_pa for sp in sps} == {4e5, 6e5}
    assert sorted({sp.load_kg for sp in sps}) == [float(x) for x in range(0, 17, 2)]
    assert len({(sp.vpp_v, sp.accumulator_pa, sp.load_kg) for sp in sps}) == 36
    # measuring time is sensible for a < 60 s --fast run (the plant runs ~10x real time)
    assert plan.measure_s <= 30 and plan.total_s <= 60
    assert plan.total_s == pytest.approx(36 * (0.4 + 0.5))  # 32.4 s, as before the ramp moved
    # load changes ask the operator, once per load per accumulator charge
    texts = [p.text for s in plan for p in s.prompts]
    assert "Set the load mass to 8 kg" in texts
    assert sum(1 for t in texts if "load" in t) == 18
    assert sum(1 for t in texts if "accumulator" in t) == 2


def test_freq_sweep_free_matches_fig3():
    plan = P.load("freq_sweep_free")
    sps = [s.setpoints for s in plan]
    assert {sp.vpp_v for sp in sps} == {3.0, 4.0, 5.0, 6.0}
    assert {sp.load_kg for sp in sps} == {0.0}
    fs = sorted({sp.frequency_hz for sp in sps})
    assert fs[0] == 25 and fs[-1] == 400 and len(fs) == 16


def test_smoke_is_short():
    plan = P.load("smoke")
    assert 2 <= len(plan) <= 3
    assert 0.5 <= plan.measure_s <= 1.5


def test_resolve(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert P.resolve("sweep_200Hz.yaml") == P.shipped_dir() / "sweep_200Hz.yaml"
    assert P.resolve("sweep_200Hz") == P.shipped_dir() / "sweep_200Hz.yaml"
    assert P.resolve("protocols/smoke.yaml") == P.shipped_dir() / "smoke.yaml"
    local = write(tmp_path, GOOD, "sweep_200Hz.yaml")  # a file in the working directory wins
    assert P.resolve("sweep_200Hz.yaml") == Path("sweep_200Hz.yaml")
    assert local.exists()
    with pytest.raises(P.ProtocolError, match="no such protocol"):
        P.resolve("nope.yaml")
    with pytest.raises(P.ProtocolError):
        P.resolve("../etc/passwd")


# ---------------------------------------------------------------- expansion


def test_expansion_order_prompts_ramps(tmp_path):
    plan = P.load(write(tmp_path, GOOD))
    assert len(plan) == 2 * 3 * 2
    s = plan.steps
    assert [(x.accumulator_pa, x.load_kg, x.vpp_v) for x in s[:4]] == [
        (4e5, 0, 4),
        (4e5, 0, 6),
        (4e5, 8, 4),
        (4e5, 8, 6),
    ]
    assert [p.text for p in s[0].prompts] == [
        "Charge the accumulator to 0.4 MPa",
        "Remove the load mass (free load, 0 kg)",
    ]
    assert s[1].prompts == ()
    assert [p.text for p in s[2].prompts] == ["Set the load mass to 8 kg"]
    assert s[2].prompts[0].kind == "load" and s[2].prompts[0].value == 8.0
    acc = [p for x in s for p in x.prompts if p.kind == "accumulator"]
    assert [p.value for p in acc] == [4e5, 6e5]
    assert all(x.ramp_s == 0.1 for x in s)  # the drive changes on every step
    # the ramp runs inside the settle: a step is settle + measure
    assert all(x.duration_s == pytest.approx(0.3 + 0.5) for x in s)
    assert plan.total_s == pytest.approx(12 * 0.8)
    assert plan.settle_s == pytest.approx(12 * 0.3) and plan.ramp_s == pytest.approx(12 * 0.1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s[0].index = 5  # frozen


def test_value_forms_and_overrides(tmp_path):
    text = GOOD.split("sweeps:")[0] + textwrap.dedent("""\
        sweeps:
          - axis: frequency_hz
            values: {start: 4, stop: 400, num: 3, log: true}
            fixed: {vpp_v: 4, accumulator_mpa: 0.4, bias_v: 1.5}
            measure_s: 1.0
            repeats: 2
          - axis: vpp_v
            values: {start: 1, stop: 2, num: 3}
            fixed: {accumulator_mpa: 0.5, frequency_hz: 100}
            ramp_s: 0
          - axis: bias_v
            values: {start: 0.3, stop: 0.9, step: 0.3}
            fixed: {vpp_v: 2, accumulator_mpa: 0.5}
        repeats: 2
        """)
    plan = P.load(write(tmp_path, text))
    per = 3 * 2 + 3 + 3
    assert len(plan) == 2 * per
    f = [s.frequency_hz for s in plan.steps[:6]]
    assert f == pytest.approx([4, 40, 400, 4, 40, 400])
    assert all(s.bias_v == 1.5 and s.measure_s == 1.0 for s in plan.steps[:6])
    assert [s.vpp_v for s in plan.steps[6:9]] == [1.0, 1.5, 2.0]
    assert [s.bias_v for s in plan.steps[6:9]] == [0.5, 0.75, 1.0]
    assert all(s.ramp_s == 0 for s in plan.steps[6:9])
    assert [s.bias_v for s in plan.steps[9:12]] == [0.3, 0.6, 0.9]  # no 0.6000000000000001
    assert plan.steps[per].repeat == 1


# ---------------------------------------------------------------- bad input


def bad(tmp_path, text) -> P.ProtocolError:
    p = write(tmp_path, text)
    with pytest.raises(P.ProtocolError) as ei:
        P.load(p)
    e = ei.value
    assert str(p) in str(e)
    assert e.line is not None and e.field
    return e


def test_unknown_key(tmp_path):
    text = GOOD.replace("operator: tester", "operator: tester\nowner: me")
    e = bad(tmp_path, text)
    assert e.line == line_of(text, "owner:") and e.field == "owner"
    assert "unknown key 'owner'" in str(e)


def test_misspelt_limit_is_never_dropped(tmp_path):
    text = GOOD.replace("max_pressure_mpa", "max_presure_mpa")
    e = bad(tmp_path, text)
    fields = {x.field: x for x in e.errors}
    assert "limits.max_presure_mpa" in fields
    assert fields["limits.max_presure_mpa"].line == line_of(text, "max_presure_mpa")
    assert "did you mean 'max_pressure_mpa'" in str(e)
    assert "limits.max_pressure_mpa" in fields  # and the real one is missing


def test_misspelt_key_in_nested_sweep(tmp_path):
    text = GOOD.replace("      axis: load_kg", "      axis: load_kg\n      setle_s: 1")
    e = bad(tmp_path, text)
    assert e.field == "sweeps[0].inner.setle_s" and e.line == line_of(text, "setle_s")
    assert "settle_s" in str(e)


def test_value_outside_limit_names_step_and_limit(tmp_path):
    text = GOOD.replace("stop: 16, step: 8", "stop: 24, step: 8")
    e = bad(tmp_path, text)
    assert e.line == line_of(text, "stop: 24")
    assert e.field == "sweeps[0].inner.values"
    assert "step 6 " in str(e) and "limits.max_load_kg = 16 kg" in str(e)


def test_vpp_outside_limit_in_list(tmp_path):
    text = GOOD.replace("values: [4, 6]", "values: [4,\n              9]")
    e = bad(tmp_path, text)
    assert e.line == line_of(text, "9]") and e.field == "sweeps[0].inner.inner.values[1]"
    assert "limits.max_vpp_v" in str(e)


def test_wrong_type(tmp_path):
    text = GOOD.replace("frequency_hz: 200", "frequency_hz: fast")
    e = bad(tmp_path, text)
    assert e.field == "defaults.frequency_hz" and e.line == line_of(text, "fast")
    assert "number" in str(e)


def test_bool_is_not_a_number(tmp_path):
    e = bad(tmp_path, GOOD.replace("settle_s: 0.3", "settle_s: yes"))
    assert e.field == "defaults.settle_s"


def test_bad_axis_and_values_form(tmp_path):
    text = GOOD.replace("axis: vpp_v\n        values: [4, 6]", "axis: vpp\n        values: 5")
    e = bad(tmp_path, text)
    fields = {x.field for x in e.errors}
    assert {"sweeps[0].inner.inner.axis", "sweeps[0].inner.inner.values"} <= fields
    assert "'vpp_v'" in str(e) and "{start, stop, step}" in str(e)


def test_malformed_yaml(tmp_path):
    text = GOOD.replace("values: [0.4, 0.6]", "values: [0.4, 0.6")
    e = bad(tmp_path, text)
    assert "not valid YAML" in str(e)
    assert abs(e.line - line_of(text, "[0.4, 0.6")) <= 1


def test_python_tag_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    text = GOOD.replace(
        "operator: tester", f"operator: !!python/object/apply:os.system ['touch {marker}']"
    )
    e = bad(tmp_path, text)
    assert e.field == "operator" and e.line == line_of(text, "!!python")
    assert "not allowed" in str(e)
    assert not marker.exists()


def test_duplicate_key(tmp_path):
    text = GOOD.replace("  max_load_kg: 16", "  max_load_kg: 16\n  max_load_kg: 50")
    e = bad(tmp_path, text)
    assert e.field == "limits.max_load_kg" and e.line == line_of(text, "max_load_kg: 50")


def test_name_cannot_be_a_path(tmp_path):
    e = bad(tmp_path, GOOD.replace("name: t", "name: ../../etc/x"))
    assert e.field == "name"


def test_missing_setpoint(tmp_path):
    e = bad(tmp_path, GOOD.replace("  frequency_hz: 200\n", ""))
    assert "frequency_hz" in str(e)


def test_huge_range_refused(tmp_path):
    with pytest.raises(P.ProtocolError):
        P.load(write(tmp_path, GOOD.replace("stop: 16, step: 8", "stop: 16, step: 0.0000001")))


# ---------------------------------------------------------------- CLI


@click.group()
def rig():
    pass


rig.add_command(check)
rig.add_command(protocols)


def test_cli_check_ok():
    r = CliRunner().invoke(rig, ["check", "sweep_200Hz.yaml"])
    assert r.exit_code == 0, r.output
    out = r.output
    assert "[Hz]" in out and "[MPa]" in out and "[kg]" in out
    assert "limits in force" in out and "<= 18 kg" in out and "1 .. 450 Hz" in out
    assert "36 steps" in out and "estimated duration" in out
    assert "Set the load mass to 16 kg" in out


def test_cli_protocols_lists_all():
    r = CliRunner().invoke(rig, ["protocols"])
    assert r.exit_code == 0, r.output
    for name in EXPECTED_STEPS:
        assert name in r.output
    assert "Fig 4" in r.output


def test_cli_bad_exits_2_without_traceback(tmp_path):
    p = write(tmp_path, GOOD.replace("max_pressure_mpa", "max_presure_mpa"))
    r = CliRunner().invoke(rig, ["check", str(p)])
    assert r.exit_code == 2
    assert "Traceback" not in r.output
    assert f"{p}:{line_of(p.read_text(), 'max_presure_mpa')}: limits.max_presure_mpa" in r.output


def test_cli_subprocess_exit_code(tmp_path):
    """The real process: exit status 2, message on stderr, no traceback."""
    p = write(tmp_path, GOOD.replace("frequency_hz: 200", "frequency_hz: [1"))
    code = (
        "import click, sys; from rig.cli.protocols import check; "
        "g = click.Group(); g.add_command(check); g(['check', sys.argv[1]])"
    )
    r = subprocess.run(
        [sys.executable, "-c", code, str(p)], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2
    assert "Traceback" not in r.stderr + r.stdout
    assert str(p) in r.stderr and "not valid YAML" in r.stderr


def test_ramp_longer_than_settle_in_defaults(tmp_path):
    text = GOOD.replace("ramp_s: 0.1", "ramp_s: 0.5")
    e = bad(tmp_path, text)
    assert e.field == "defaults.ramp_s" and e.line == line_of(text, "ramp_s: 0.5")
    assert (
        "ramp_s = 0.5 s (defaults.ramp_s) is longer than settle_s = 0.3 s (defaults.settle_s)"
        in str(e)
    )
    assert "between 0 and settle_s = 0.3 s" in str(e)
    assert len(e.errors) == 1  # once, not once per step


def test_ramp_equal_to_settle_is_allowed(tmp_path):
    plan = P.load(write(tmp_path, GOOD.replace("ramp_s: 0.1", "ramp_s: 0.3")))
    assert plan.total_s == pytest.approx(12 * 0.8)


def test_sweep_settle_shorter_than_the_default_ramp(tmp_path):
    """The error points at the value set nearer the step (here the sweep's settle_s)."""
    text = GOOD.replace(
        "    inner:\n      axis: load_kg", "    settle_s: 0.05\n    inner:\n      axis: load_kg"
    )
    assert "settle_s: 0.05" in text
    e = bad(tmp_path, text)
    assert e.field == "sweeps[0].settle_s" and e.line == line_of(text, "settle_s: 0.05")
    assert (
        "step 0 " in str(e) and "(defaults.ramp_s)" in str(e) and "(sweeps[0].settle_s)" in str(e)
    )
    assert len(e.errors) == 1


def test_inner_sweep_ramp_longer_than_settle(tmp_path):
    text = GOOD.replace("        axis: vpp_v", "        axis: vpp_v\n        ramp_s: 0.4")
    e = bad(tmp_path, text)
    assert e.field == "sweeps[0].inner.inner.ramp_s" and e.line == line_of(text, "ramp_s: 0.4")
    assert "longer than settle_s = 0.3 s" in str(e)


def test_cli_ramp_longer_than_settle_exits_2(tmp_path):
    p = write(tmp_path, GOOD.replace("ramp_s: 0.1", "ramp_s: 0.5"))
    r = CliRunner().invoke(rig, ["check", str(p)])
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert f"{p}:{line_of(p.read_text(), 'ramp_s: 0.5')}: defaults.ramp_s: " in r.output
    assert "between 0 and settle_s" in r.output


def test_cli_check_duration_is_settle_plus_measure():
    r = CliRunner().invoke(rig, ["check", "-q", "sweep_200Hz.yaml"])
    assert r.exit_code == 0, r.output
    assert (
        "estimated duration 32.4 s (settle 14.4 s, of which drive ramps 3.6 s; measure 18.0 s;"
    ) in r.output


def test_too_many_steps_in_total(tmp_path, monkeypatch):
    from rig.protocol import expand as E  # the expansion counts against its MAX_STEPS

    monkeypatch.setattr(E, "MAX_STEPS", 10)
    e = bad(tmp_path, GOOD)
    assert "more than 10 steps" in str(e)


# ---------------------------------------------------------------- bounds (issue 13)


@pytest.mark.parametrize(
    "values",
    [
        "{start: -1.0e+308, stop: 1.0e+308, step: 1}",
        "{start: -1.0e+308, stop: 1.0e+308, num: 3}",
        "{start: 0, stop: 1.0e+300, step: 1.0e-300}",
    ],
)
def test_ranges_that_overflow_are_refused(tmp_path, values):
    e = bad(tmp_path, GOOD.replace("{start: 0, stop: 16, step: 8}", values))
    assert e.field == "sweeps[0].inner.values"


def test_steps_counted_before_expansion(tmp_path):
    """8 x 10^12 steps: refused by counting (expanding them would never end)."""
    n = P.MAX_STEPS
    text = GOOD.replace("values: [0.4, 0.6]", f"values: {{start: 0.1, stop: 1, num: {n}}}")
    text = text.replace("{start: 0, stop: 16, step: 8}", f"{{start: 0, stop: 16, num: {n}}}")
    text = text.replace("values: [4, 6]", f"values: {{start: 1, stop: 8, num: {n}}}")
    e = bad(tmp_path, text)
    assert e.field == "sweeps" and f"expands to {n**3} steps" in str(e)


@pytest.mark.parametrize(
    "old, new",
    [
        ("settle_s: 0.3", "settle_s: 86401"),
        ("measure_s: 0.5", "measure_s: 86401"),
        ("ramp_s: 0.1", "ramp_s: 86401"),
    ],
)
def test_durations_bounded(tmp_path, old, new):
    e = bad(tmp_path, GOOD.replace(old, new))
    assert e.field == f"defaults.{old.split(':')[0]}" and "less than or equal to 86400" in str(e)


def test_plan_over_24_h_needs_allow_long(tmp_path):
    text = GOOD.replace("measure_s: 0.5", "measure_s: 7500")  # 12 steps of 7500.3 s: 25 h
    e = bad(tmp_path, text)
    assert e.field == "sweeps" and e.line == line_of(text, "sweeps:")
    assert "25 h of rig time" in str(e) and "--allow-long" in str(e)
    plan = P.load(write(tmp_path, text), allow_long=True)
    assert plan.total_s == pytest.approx(12 * 7500.3)


def test_nan_refused_from_python_too():
    """The schema refuses NaN and inf itself (a Protocol built in Python, not from YAML)."""
    with pytest.raises(Exception, match="finite"):
        P.Defaults(settle_s=0.3, measure_s=float("nan"))
    with pytest.raises(Exception, match="finite"):
        P.Fixed(bias_v=float("inf"))


def test_load_on_rig_checks_the_rig_limits(tmp_path):
    """Inside the protocol's limits (450 Hz) but not the rig's: a rig file allowing 300 Hz."""
    rig_file = tmp_path / "rig.yaml"
    rig_file.write_text(
        (Path(P.__file__).parents[2] / "drivers" / "simulated_rig.yaml")
        .read_text()
        .replace("max_frequency_hz: 1000", "max_frequency_hz: 150")
    )
    p = write(tmp_path, GOOD)
    with pytest.raises(P.ProtocolError) as ei:
        P.load_on_rig(p, rig_file)
    e = ei.value
    assert (e.file, e.line, e.field) == (
        str(p),
        line_of(GOOD, "frequency_hz: 200"),
        "defaults.frequency_hz",
    )
    assert f"above max_frequency_hz = 150 Hz (rig), set by the rig file {rig_file}" in str(e)
    ok = P.load_on_rig(p)  # the built-in rig: 1000 Hz
    assert ok.limits.max_frequency_hz == 450 and ok.limits.source["max_frequency_hz"] == "protocol"
    assert len(ok.plan) == 12 and ok.config.simulated


def test_load_on_rig_bad_rig_file(tmp_path):
    from drivers.bench.rigfile import RigFileError

    f = tmp_path / "rig.yaml"
    f.write_text("name: &n x\n")
    with pytest.raises(RigFileError, match=rf"^{f}:1: field 'name': YAML anchor &n"):
        P.load_on_rig(write(tmp_path, GOOD), f)


@pytest.mark.parametrize("name", sorted(EXPECTED_STEPS))
def test_shipped_run_on_the_builtin_rig(name):
    assert len(P.load_on_rig(name).plan) == EXPECTED_STEPS[name]
