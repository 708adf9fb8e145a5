"""Bad input as a user gives it to `rig check` and `rig run` (real processes): every case is
refused with exit code 2 and one message naming the file, the line and the field, without a
traceback, and `rig run` writes nothing (no session file). `rig check` applies the rig's limits
exactly as `rig run` does."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from rig.protocol import load as P
from tests.model.test_yamlsafe import LAUGHS

REPO = Path(__file__).resolve().parents[3]
SMOKE = (REPO / "protocols" / "smoke.yaml").read_text()
BUILTIN_RIG = (REPO / "drivers" / "simulated_rig.yaml").read_text()
DEEP = "[" * 5000 + "]" * 5000
# a refusal takes well under a second (benchmarks/bad_input.py times it); this only keeps a
# regression (a hang) from stalling the suite. 600 s, not 60: beside two CPU-bound processes (the
# suite's run for issue 27, load ~6) these tests run on workers at nice 15 while the real-time
# group runs, and nine `rig run` / `rig check` refusals took more than 60 s there to import
GUARD_S = 600


def rig(cwd: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
    }
    return subprocess.run(
        [sys.executable, "-m", "rig", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=GUARD_S,
    )


def edit(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def line_of(text: str, needle: str) -> int:
    return next(i for i, ln in enumerate(text.splitlines(), 1) if needle in ln)


@dataclass(frozen=True)
class Case:
    """A bad protocol, and the `line: field` its refusal must name (`needle` finds the line)."""

    text: str | bytes
    field: str
    needle: str | None  # None: line 1 (binary content)
    words: tuple[str, ...]


E12 = SMOKE
for _old, _new in [
    ("max_pressure_mpa: 4.0", "max_pressure_mpa: 1.0e+12"),
    ("max_vpp_v: 8.0", "max_vpp_v: 1.0e+12"),
    ("max_frequency_hz: 450.0", "max_frequency_hz: 1.0e+12"),
    ("max_load_kg: 18.0", "max_load_kg: 1.0e+12"),
    ("frequency_hz: 200", "frequency_hz: 1.0e+12"),
    ("vpp_v: 4", "vpp_v: 1.0e+12"),
    ("accumulator_mpa: 0.4", "accumulator_mpa: 1.0e+12"),
    ("values: [150, 200]", "values: [1.0e+12, 1.0e+12]"),
    ("values: [2]", "values: [1.0e+12]"),
]:
    E12 = edit(E12, _old, _new)

CASES = {
    "billion_laughs": Case(
        SMOKE + "\nbomb:\n" + "".join("  " + ln for ln in LAUGHS.splitlines(True)),
        "bomb.a",
        "  a: &a",
        ("anchor &a", "not allowed"),
    ),
    "deep_nesting": Case(
        edit(SMOKE, "values: [2]", f"values: {DEEP}"),
        "values",
        f"values: {DEEP[:5]}",
        ("nested too deep", "at most 32"),
    ),
    "random_bytes": Case(b"\xff\xfe" + os.urandom(4096), "", None, ("not UTF-8",)),
    "settle_inf": Case(
        edit(SMOKE, "settle_s: 0.25", "settle_s: .inf"),
        "defaults.settle_s",
        "settle_s: .inf",
        ("not a finite number",),
    ),
    "measure_1e300": Case(
        edit(SMOKE, "measure_s: 0.3", "measure_s: 1.0e+300"),
        "defaults.measure_s",
        "measure_s: 1.0e+300",
        ("less than or equal to 86400",),
    ),
    "nan_in_values": Case(
        edit(SMOKE, "values: [150, 200]", "values: [150, .nan]"),
        "sweeps[0].values[1]",
        "values: [150, .nan]",
        ("not a finite number",),
    ),
    "nan_bias": Case(
        edit(SMOKE, "  vpp_v: 4\n", "  vpp_v: 4\n  bias_v: .nan\n"),
        "defaults.bias_v",
        "bias_v: .nan",
        ("not a finite number",),
    ),
    # inside the protocol's own limits, far outside the simulated rig's (1000 Hz, 10 Vpp, 6 MPa)
    "1e12_against_the_rig": Case(
        E12,
        "defaults.vpp_v",
        "  vpp_v: 1.0e+12",
        ("above max_vpp_v = 10 V (rig), set by the rig file",),
    ),
    # a terminal title sequence (OSC ... BEL) written as YAML escapes: never sent to the terminal
    "osc_in_description": Case(
        edit(SMOKE, 'description: "Smoke test:', 'description: "\\e]0;owned\\aSmoke test:'),
        "description",
        "description:",
        ("control character",),
    ),
    "longer_than_24h": Case(
        edit(SMOKE, "measure_s: 0.3", "measure_s: 30000"),
        "sweeps",
        "sweeps:",
        ("needs --allow-long",),
    ),
}


def write_case(tmp_path: Path, case: Case) -> Path:
    p = tmp_path / "p.yaml"
    if isinstance(case.text, bytes):
        p.write_bytes(case.text)
    else:
        p.write_text(case.text)
    return p


def assert_refused(r: subprocess.CompletedProcess[str], where: str, words: tuple[str, ...]) -> None:
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stdout + r.stderr
    assert where in r.stderr, r.stderr
    for w in words:
        assert w in r.stderr, r.stderr


def where_of(p: Path, case: Case) -> str:
    line = 1 if case.needle is None else line_of(p.read_text(), case.needle)
    return f"{p}:{line}: {case.field}: " if case.field else f"{p}:{line}: "


@pytest.mark.parametrize("name", sorted(CASES))
def test_rig_check_refuses(tmp_path, name):
    case = CASES[name]
    p = write_case(tmp_path, case)
    assert_refused(rig(tmp_path, "check", str(p)), where_of(p, case), case.words)


@pytest.mark.parametrize("name", sorted(CASES))
def test_rig_run_refuses_and_writes_nothing(tmp_path, name):
    case = CASES[name]
    p = write_case(tmp_path, case)
    out = tmp_path / "sessions"
    r = rig(tmp_path, "run", str(p), "--fast", "--rerun", "off", "--no-twin", "--out", str(out))
    assert_refused(r, where_of(p, case), case.words)
    assert not out.exists() or not any(out.iterdir())
    assert "connected" not in r.stdout  # no instrument was touched


def test_check_and_run_name_the_same_limits(tmp_path):
    """Both print the limits in force from the one check (the stricter of protocol and rig)."""
    p = tmp_path / "p.yaml"
    p.write_text(edit(SMOKE, "max_load_kg: 18.0", "max_load_kg: 40"))  # the rig allows 25 kg
    check = rig(tmp_path, "check", "-q", str(p))
    assert check.returncode == 0, check.stderr
    assert "load mass     <= 25 kg (rig)" in check.stdout
    bad = tmp_path / "bad.yaml"
    bad.write_text(edit(p.read_text(), "values: [2]", "values: [30]"))
    msgs = [
        rig(tmp_path, "check", str(bad)),
        rig(tmp_path, "run", str(bad), "--fast", "--rerun", "off", "--out", str(tmp_path / "s")),
    ]
    lines = []
    for r in msgs:
        assert_refused(
            r,
            f"{bad}:{line_of(bad.read_text(), 'values: [30]')}: sweeps[1].values[0]: ",
            ("load_kg = 30 kg is above max_load_kg = 25 kg (rig), set by the rig file",),
        )
        lines.append([ln for ln in r.stderr.splitlines() if "p.yaml" in ln or "bad.yaml" in ln])
    assert lines[0] == lines[1]  # word for word the same refusal
    assert not (tmp_path / "s").exists()


def test_allow_long(tmp_path):
    p = tmp_path / "long.yaml"
    # with no drive (vpp 0): no stroke needed; at 4 Vpp a 30000 s step needs km of it (refused)
    long = edit(SMOKE, "measure_s: 0.3", "measure_s: 30000")
    p.write_text(edit(long, "  vpp_v: 4\n", "  vpp_v: 0\n"))
    r = rig(tmp_path, "check", "-q", "--allow-long", str(p))
    assert r.returncode == 0, r.stderr
    assert "estimated duration 25 h 00 min" in r.stdout


@pytest.mark.parametrize("name", [p.name for p in P.shipped()])
def test_every_shipped_protocol_still_ok(tmp_path, name):
    r = rig(tmp_path, "check", "-q", name)
    assert r.returncode == 0, r.stderr
    assert r.stdout.rstrip().endswith("OK")


# ------------------------------------------------------------------ rig files and parameter files

RIG_CASES = {
    "billion_laughs": (
        BUILTIN_RIG + "\n" + LAUGHS.replace("a: &a", "x_bomb: &a", 1),
        "x_bomb",
        "x_bomb:",
        "anchor &a",
    ),
    "deep_nesting": (BUILTIN_RIG + f"\nextra: {DEEP}\n", "extra", "extra:", "nested too deep"),
    "random_bytes": (b"\x80" + os.urandom(4096), "(top level)", None, "not UTF-8"),
    # a NUL passed validation, then the run failed writing it to HDF5 (VLEN strings refuse NULs)
    "nul_in_name": (
        edit(BUILTIN_RIG, "name: simulated MEHA rig", 'name: "simulated\\0rig"'),
        "name",
        "name:",
        "control character",
    ),
    "nan_limit": (
        edit(BUILTIN_RIG, "max_vpp_v: 10.0", "max_vpp_v: .nan"),
        "limits.max_vpp_v",
        "max_vpp_v: .nan",
        "not a finite number",
    ),
}


@pytest.mark.parametrize("name", sorted(RIG_CASES))
@pytest.mark.parametrize("command", ["check", "run"])
def test_bad_rig_file_refused(tmp_path, name, command):
    text, field, needle, word = RIG_CASES[name]
    f = tmp_path / "rig.yaml"
    if isinstance(text, bytes):
        f.write_bytes(text)
    else:
        f.write_text(text)
    line = 1 if needle is None else line_of(f.read_text(), needle)
    extra = ["--fast", "--rerun", "off", "--out", str(tmp_path / "s")] if command == "run" else []
    r = rig(tmp_path, command, "smoke.yaml", "--rig", str(f), *extra)
    assert_refused(r, f"{f}:{line}: field '{field}': ", ("rig file rejected", word))
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("kind", ["a_file", "under_a_file"])
def test_bad_out_refused_before_anything_connects(tmp_path, kind):
    f = tmp_path / "afile"
    f.write_text("not a directory\n")
    out = f if kind == "a_file" else f / "sub"
    r = rig(
        tmp_path, "run", "smoke.yaml", "--fast", "--rerun", "off", "--no-twin", "--out", str(out)
    )
    assert r.returncode == 2 and "Traceback" not in r.stdout + r.stderr, r.stdout + r.stderr
    assert f"--out {out}" in r.stderr and "not a directory" in r.stderr, r.stderr
    assert "connected" not in r.stdout and "safe state" not in r.stdout  # nothing was touched
    assert f.read_text() == "not a directory\n"


PARAM_CASES = {
    "billion_laughs": (LAUGHS, "a", 1, "anchor &a"),
    "deep_nesting": (f"K: {DEEP}\n", "K", 1, "nested too deep"),
    "random_bytes": (b"\xff" + os.urandom(4096), "", 1, "not UTF-8"),
    "nan": ("K: 0.8\nzeta: .nan\n", "zeta", 2, "not a finite number"),
}


@pytest.mark.parametrize("name", sorted(PARAM_CASES))
def test_bad_parameter_file_refused_by_rig_model(tmp_path, name):
    text, field, line, word = PARAM_CASES[name]
    f = tmp_path / "params.yaml"
    if isinstance(text, bytes):
        f.write_bytes(text)
    else:
        f.write_text(text)
    r = rig(tmp_path, "model", "point", "--params", str(f))
    assert_refused(r, f"{f}:{line}: {field + ': ' if field else ''}", (word,))


def test_bad_parameter_file_of_the_simulated_rig_refused_before_the_run(tmp_path):
    """The rig file's simulation.params is read by the check: exit 2, not 'cannot connect'."""
    pf = tmp_path / "params.yaml"
    pf.write_text(f"K: {DEEP}\n")
    f = tmp_path / "rig.yaml"
    f.write_text(edit(BUILTIN_RIG, "params: null", f"params: {pf}"))
    for command in ("check", "run"):
        extra = (
            ["--fast", "--rerun", "off", "--out", str(tmp_path / "s")] if command == "run" else []
        )
        r = rig(tmp_path, command, "smoke.yaml", "--rig", str(f), *extra)
        assert_refused(r, f"{f}: simulation parameters: {pf}:1: K: ", ("nested too deep",))
    assert not (tmp_path / "s").exists()


def test_messages_are_one_line_per_problem(tmp_path):
    """Each refusal above is `file:line: field: message` lines after the one heading line."""
    p = write_case(tmp_path, CASES["1e12_against_the_rig"])
    r = rig(tmp_path, "check", str(p))
    lines = r.stderr.strip().splitlines()
    assert lines[0] == "error: protocol rejected"
    assert lines[1:] and all(
        re.match(rf"{re.escape(str(p))}:\d+: [\w.\[\]]+: step \d+ ", ln) for ln in lines[1:]
    )


@pytest.mark.parametrize("command", ["check", "run"])
def test_a_refused_protocol_is_refused_before_the_model_is_compiled(tmp_path, command):
    """On a machine whose model cache is empty (a fresh clone), a protocol with a typo was refused
    only after the model's compile (62 s seen at load): the compile comes after every check that
    does not need the model now. An empty NUMBA_CACHE_DIR here: no 'compiling' line, exit 2."""
    f = tmp_path / "typo.yaml"
    f.write_text(edit(SMOKE, "settle_s: 0.25", "setle_s: 0.25"))
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
        "NUMBA_CACHE_DIR": str(tmp_path / "empty-cache"),
    }
    r = subprocess.run(
        [sys.executable, "-m", "rig", command, str(f)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=GUARD_S,
    )
    assert r.returncode == 2, r.stdout + r.stderr
    assert "setle_s" in r.stderr and "compiling the model" not in r.stderr, r.stderr
    # nothing compiled into the cache (looking for it may make its empty folder)
    assert not [q for q in (tmp_path / "empty-cache").rglob("*") if q.is_file()]
