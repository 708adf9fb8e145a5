"""The commissioning checks catch what they are for (issue 26): on the served bench (`rig sim
serve`, reached as hardware), each wiring or configuration fault in its own rig file refuses
`rig run` before the first step, exit 3, with the instrument named; and the right rig file runs.

One served bench for the module; the swapped node ids get a bench of their own (after a run
with p_h and p_l swapped the served bench's node 0x14 stopped answering, seen twice: whatever
that is, it must not decide the other tests)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import pytest
import yaml

RIG = [sys.executable, "-m", "rig"]
ROOT = Path(__file__).resolve().parents[3]


def _serve(state: Path):
    p = subprocess.Popen(
        RIG + ["sim", "serve", "--json", "--state", str(state)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = p.stdout.readline()
    if not line:
        p.kill()
        raise AssertionError(p.stderr.read())
    return p, json.loads(line)


def _stop(p) -> None:
    p.send_signal(signal.SIGTERM)
    try:
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()


#: the module's served bench's state file: its piston re-centred before each run (each probe and
#: run moves it; with the cylinder's end stops a bench used by many runs ends at a stop, where the
#: pressure rises and the probe's pressure check fails, as it should on a real bench)
_BENCH_STATE: list[Path] = []


def _recentre() -> None:
    for state in _BENCH_STATE:
        r = subprocess.run(
            RIG + ["sim", "set", "recentre=0", "--state", str(state)],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert r.returncode == 0, r.stderr


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    state = tmp_path_factory.mktemp("bench") / "state.json"
    p, info = _serve(state)
    _BENCH_STATE.append(state)
    try:
        yield yaml.safe_load(open(info["rig_file"]))
    finally:
        _BENCH_STATE.remove(state)
        _stop(p)


@pytest.fixture
def own_bench(tmp_path):
    p, info = _serve(tmp_path / "state.json")
    try:
        yield yaml.safe_load(open(info["rig_file"]))
    finally:
        _stop(p)


def _run(doc: dict, tmp_path: Path, protocol: str = "protocols/smoke.yaml"):
    _recentre()
    f = tmp_path / "rig.yaml"
    f.write_text(yaml.safe_dump(doc))
    out = tmp_path / "sessions"
    r = subprocess.run(
        RIG
        + ["run", protocol, "--rig", str(f), "--yes", "--rerun", "off", "--no-twin"]
        + ["--out", str(out)],
        capture_output=True,
        text=True,
        timeout=180,
        cwd=str(ROOT),
    )
    sessions = list(out.glob("*.h5"))
    return r, sessions


def _refused(r, sessions, check: str, instrument: str) -> dict:
    """Exit 3 before any step, the one line naming the check and the instrument, the session's
    /commissioning holding the failed check; -> that row."""
    assert r.returncode == 3, r.stdout + r.stderr
    assert "[1/" not in r.stdout, r.stdout  # no step ran
    (line,) = [x for x in r.stderr.splitlines() if x.startswith("aborted:")]
    assert f"commissioning check {check}: {instrument}" in line, line
    assert "likely causes" in line, line
    (path,) = sessions
    with h5py.File(path, "r") as f:
        rows = f["commissioning/checks"][:]
        assert f["summary"].shape[0] == 0  # no step ended, none begun
    failed = [r for r in rows if r["result"] == b"fail" and r["check"] == check.encode()]
    assert failed, rows
    return {k: failed[0][k] for k in rows.dtype.names}


def _nodes_swapped(doc: dict) -> dict:
    d = json.loads(json.dumps(doc))
    n = d["pressure"]["nodes"]
    n["p_h"], n["p_l"] = n["p_l"], n["p_h"]
    return d


def test_the_right_rig_file_passes_and_the_session_holds_the_probe(bench, tmp_path):
    r, (path,) = _run(bench, tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "commissioning: 13/13 checks passed" in r.stdout
    with h5py.File(path, "r") as f:
        rows = f["commissioning/checks"][:]
        assert {x["result"] for x in rows} == {b"pass"} and len(rows) == 13
        (probe,) = f["commissioning/probe"][:]
        assert probe["frequency_hz"] == 200 and probe["vpp_v"] == 3.0
        s = f["commissioning/samples"][:]
        kinds = {(x["phase"], x["source"]) for x in s}
        assert kinds == {(b"rest", b"measured"), (b"probe", b"measured"), (b"probe", b"model")}
    # the probe's samples are not in step 1's data: they begin after the probe's end
    import rig.session

    with rig.session.open(path) as s:
        t = s.channel(0, "p_h").t_s
    assert t.size and t[0] >= probe["window_end_s"] - 0.01


def test_flow_meter_byte_order_wrong_is_refused(bench, tmp_path):
    d = json.loads(json.dumps(bench))
    d["flowmeter"]["byte_order"] = "0-1-2-3"  # the Promass sends 1-0-3-2 (C D A B)
    _refused(*_run(d, tmp_path), "flow", "flow meter")


def test_pressure_calibration_off_by_ten_is_refused_at_rest(bench, tmp_path):
    d = json.loads(json.dumps(bench))
    d["calibration"]["p_l"] = {"scale": 10.0, "units": "Pa"}
    # 0.4 MPa read as 4 MPa: within a protocol limit of 6 MPa (smoke's 4 MPa would trip as
    # over-pressure first, which is exit 3 too, but not this check)
    proto = tmp_path / "smoke6.yaml"
    proto.write_text(
        (ROOT / "protocols/smoke.yaml")
        .read_text()
        .replace("max_pressure_mpa: 4.0", "max_pressure_mpa: 6.0")
    )
    row = _refused(*_run(d, tmp_path, str(proto)), "rest_pressure", "pressure transmitter p_l")
    assert row["channel"] == b"p_l"


def test_flow_meter_unit_wrong_is_refused(bench, tmp_path):
    d = json.loads(json.dumps(bench))
    # the Promass 83's volume flow register (2009, PDU 2008) in L/min, the rig file says L/h
    d["flowmeter"]["registers"] = {
        "volume_flow": {"address": 2008, "type": "float32", "unit": "L/h"}
    }
    _refused(*_run(d, tmp_path), "flow", "flow meter")


def test_coil_current_sign_reversed_is_refused(bench, tmp_path):
    d = json.loads(json.dumps(bench))
    d["calibration"]["i_coil"] = {"scale": -1.0, "units": "A"}  # the monitor wired reversed
    row = _refused(*_run(d, tmp_path), "current", "current monitor (i_coil)")
    assert b"sign is reversed" in row["detail"]


def test_position_resolution_off_by_ten_is_refused(bench, tmp_path):
    d = json.loads(json.dumps(bench))
    # x_L's step taken as 10 um where the sensor's 0x6005:01 says 1 um (calibration.x_L: the
    # rig file's only handle on it; v_L keeps its own step, 0x6005:02)
    d["calibration"]["x_L"] = {"scale": 10.0, "units": "m"}
    r, sessions = _run(d, tmp_path)
    assert r.returncode == 3, r.stdout + r.stderr
    (line,) = [x for x in r.stderr.splitlines() if x.startswith("aborted:")]
    # refused by the commissioning check, or before it by the stroke's position limit (x_L x 10
    # puts a piston resting off x_L = 0 beyond its end stop): x_L named either way
    assert ("position sensor (x_L)" in line and "commissioning check" in line) or (
        "position limit: x_L" in line
    ), line
    assert not any(x.startswith("[1/") for x in r.stdout.splitlines())  # before any step


def test_p_h_and_p_l_node_ids_swapped_are_refused(own_bench, tmp_path):
    r, sessions = _run(_nodes_swapped(own_bench), tmp_path)
    row = _refused(r, sessions, "pressure", "pressure transmitters p_h and p_l")
    assert b"swapped" in row["detail"]


def test_rig_devices_check_runs_the_same_checks(bench, tmp_path):
    d = json.loads(json.dumps(bench))
    f_ok = tmp_path / "ok.yaml"
    f_ok.write_text(yaml.safe_dump(d))
    d["flowmeter"]["registers"] = {
        "volume_flow": {"address": 2008, "type": "float32", "unit": "L/h"}
    }
    f_bad = tmp_path / "bad.yaml"
    f_bad.write_text(yaml.safe_dump(d))
    _recentre()
    r = subprocess.run(
        RIG + ["devices", "--rig", str(f_ok), "--check"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    lines = [x for x in r.stdout.splitlines() if x.startswith("check ")]
    assert len(lines) == 13 and all(" pass " in x for x in lines), lines
    r = subprocess.run(
        RIG + ["devices", "--rig", str(f_bad), "--check"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 3, r.stdout + r.stderr
    assert "refused: commissioning check flow: flow meter" in r.stderr
