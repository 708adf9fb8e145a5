"""`rig report` (rig/offline/report.py, rig/cli/report.py): reports of sessions recorded on the simulated
rig, their JSON summary against the sessions, the HTML rendered in headless Chromium, several
sessions side by side, --params, a crashed session, and the error paths."""

from __future__ import annotations

import json
import math
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from rig import session as S
from rig.cli import main

REPO = Path(__file__).resolve().parents[3]
ARTIFACTS = REPO / "tests" / "artifacts"  # gitignored; the screenshot is kept there
SMOKE = (REPO / "protocols" / "smoke.yaml").read_text()


def _record(out: Path, protocol: Path | str, *extra: str) -> Path:
    """A session on the simulated rig. In fast mode on a loaded machine the simulated flow meter
    can fall silent for 0.5 s and trip the run (exit 3, a runner/simulator matter, not the
    report's): then it is recorded once more, in a fresh directory."""
    for attempt in range(2):
        d = out / f"try{attempt}"
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "rig",
                "run",
                str(protocol),
                "--fast",
                "--rerun",
                "off",
                "--out",
                str(d),
                *extra,
            ],
            capture_output=True,
            text=True,
            # a hang guard: this --fast run takes seconds alone, 106 s at nice 15 beside two
            # spinners (the suite's workers sit at nice 15 while the real-time group runs), and
            # went past 240 s in the busy suite of ea72658 beside that group too
            timeout=600,
        )
        if r.returncode != 3 or "trip" not in r.stdout + r.stderr:
            break
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    files = sorted(d.glob("*.h5"))
    assert len(files) == 1, files
    return files[0]


@pytest.fixture(scope="module", autouse=True)
def model_cache(tmp_path_factory):
    """This module's reports keep their model runs in a cache of their own, not the user's."""
    d = tmp_path_factory.mktemp("model_runs")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RIG_MODEL_CACHE", str(d))
        yield d


def _report(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rig", "report", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    """Recorded once: smoke.yaml with the live twin (0.4 MPa), and the same at 0.6 MPa without
    the twin (its waveforms and residuals must come from the offline re-simulation)."""
    d = tmp_path_factory.mktemp("report_sessions")
    twin = _record(d / "twin", "smoke.yaml")
    p06 = d / "smoke_06.yaml"
    p06.write_text(
        SMOKE.replace("accumulator_mpa: 0.4", "accumulator_mpa: 0.6").replace(
            "name: smoke", "name: smoke_06"
        )
    )
    notwin = _record(d / "notwin", p06, "--no-twin")
    return {"twin": twin, "notwin": notwin, "dir": d}


@pytest.fixture(scope="module")
def single(sessions, tmp_path_factory):
    out = tmp_path_factory.mktemp("report_single") / "report.html"
    r = _report(sessions["twin"], "--out", out, "--workers", "2")
    assert r.returncode == 0, r.stdout + r.stderr
    return {"html": out, "json": json.loads(out.with_suffix(".json").read_text()), "run": r}


# --------------------------------------------------------------------------------------------
# reading: each step's tables read at once give what the reader gives channel by channel


def test_tables_read_at_once_are_the_readers_channels(sessions):
    from rig.offline.report_sessions import open_session, step_series

    for key in ("twin", "notwin"):
        s = open_session(sessions[key])
        try:
            n = 0
            for st in s.steps:
                got = step_series(s, st.index)
                assert got, (key, st.index)  # layout 3: the fast path is taken
                for kind, chans in s.channels.items():
                    for ch in chans:
                        try:
                            c = s.session.channel(st.index, ch, kind)
                        except KeyError:
                            assert (st.index, ch, kind) not in got
                            continue
                        ser = got[(st.index, ch, kind)]
                        assert np.array_equal(ser.t, c.t_s)
                        assert np.array_equal(
                            ser.v, np.where(c.valid, c.value, np.nan), equal_nan=True
                        )
                        n += 1
            assert n > 0
        finally:
            s.close()


def test_recorded_windows_are_the_sessions(sessions):
    """A step's measure window from its summary row, without the file read again: the session's
    own `measure_window` (every step of sessions recording the runner's window)."""
    from rig.offline.executor import session_points
    from rig.offline.report_sessions import measure_window, open_session

    for key in ("twin", "notwin"):
        s = open_session(sessions[key])
        try:
            points = session_points(s)
            for p in points:
                w = measure_window(s.reader, p, p is points[-1], [], 0.0)
                x = s.session.measure_window(p.index)
                assert x.recorded and (w.t0_s, w.t1_s) == (x.t0_s, x.t1_s), (key, p.index)
        finally:
            s.close()


def test_the_measured_side_is_made_while_the_model_runs(sessions, monkeypatch):
    """build_report given a function that waits for the model runs (rig report starts them
    before it) makes what needs no model run first: with the live twin, every step's residuals
    and the waveform figures, then it waits; without the twin the residuals need the runs'
    waveforms, so it waits first. The report is the one made from the results themselves."""
    from rig.cli.report import _run_models
    from rig.offline import report as R
    from rig.offline import report_build as RB

    draw = RB.draw_waveforms
    for key, first in (("twin", "drawn"), ("notwin", "waited")):
        s = R.open_session(sessions[key])
        try:
            opts = R.Options(steps=None, params_file=None, ablations=True)
            plan = R.plan_tasks([s], opts)
            results = _run_models(plan, None, 1, False)[0]  # the module's cache left empty
            order: list[str] = []

            def drawn(ss, order=order):
                draw(ss)
                order.append("drawn")

            def wait(order=order, results=results):
                order.append("waited")
                return results

            monkeypatch.setattr(RB, "draw_waveforms", drawn)
            late = R.build_report([s], plan, wait, opts)
            assert order[0] == first and sorted(order) == ["drawn", "waited"], (key, order)
            now = R.build_report([s], plan, results, opts)
            a, b = R.report_json(late), R.report_json(now)
            a["report"].pop("generated_utc"), b["report"].pop("generated_utc")
            assert a == b
            pngs = [[w.png for w in sr.waveforms] for sr in (late.sessions[0], now.sessions[0])]
            assert pngs[0] == pngs[1] and all(pngs[0])
        finally:
            s.close()


# --------------------------------------------------------------------------------------------
# one session: the JSON summary against the session file


def test_a_second_report_takes_its_model_runs_from_the_cache(sessions, single, tmp_path):
    """The same session reported again: every operating point from the model-run cache (no
    worker started), the same numbers; --no-cache runs them all again, with the same numbers."""
    first = single["json"]
    assert first["report"]["model_runs_cached"] == 0
    body = {k: v for k, v in first.items() if k != "report"}
    for extra, cached in (((), 15), (("--no-cache",), 0)):
        out = tmp_path / f"again{len(extra)}.html"
        r = _report(sessions["twin"], "--out", out, *extra)
        assert r.returncode == 0, r.stdout + r.stderr
        js = json.loads(out.with_suffix(".json").read_text())
        assert js["report"]["model_runs"] == 15
        assert js["report"]["model_runs_cached"] == cached
        assert ("all from the model-run cache" in r.stderr) == (cached == 15), r.stderr
        assert {k: v for k, v in js.items() if k != "report"} == body


def test_summary_holds_the_session(sessions, single):
    rep, r = single["json"], single["run"]
    assert "model runs" in r.stderr and "report" in r.stdout  # progress on stderr
    assert len(rep["sessions"]) == 1
    js = rep["sessions"][0]
    with S.open(sessions["twin"]) as s:
        summ, meta = s.summary, s.meta
        assert js["status"] == "completed" and js["stopped_at"] is None
        assert js["protocol"] == "smoke" and js["steps_completed"] == js["n_steps"] == 3
        assert js["git_commit"] == meta["git_commit"]
        assert {k: v["sha256"] for k, v in js["files"].items()} == meta["sha256"]
        assert all(v["verified"] for v in js["files"].values())
        steps = {st["step"]: st for st in js["steps"]}
        assert sorted(steps) == sorted(summ.index)
        for i, row in summ.iterrows():
            st = steps[int(i)]
            # the measured flows are the session's own (exact: JSON keeps every float digit)
            assert st["flow_lpm"] == row["flow_lpm"]
            assert st["flow_meter_lpm"] == row["flow_meter_lpm"]
            assert st["accumulator_mpa"] == pytest.approx(row["accumulator_pa"] / 1e6)
            # the offline model against the live twin's: the offline operating point starts at
            # the bias equilibrium and averages 0.1 s after 0.15 s of settling; the twin carries
            # the state over from the step before and averages the step's measure window. On a
            # recorded sweep_200Hz (36 steps) they differed by at most 1.8 %; 3 % allowed
            if np.isfinite(row["flow_model_lpm"]):
                assert st["flow_live_model_lpm"] == row["flow_model_lpm"]
                assert st["flow_model_lpm"] == pytest.approx(row["flow_model_lpm"], rel=0.03)
            assert st["flow_error_pct"] == pytest.approx(
                100 * (st["flow_lpm"] - st["flow_model_lpm"]) / st["flow_model_lpm"]
            )
            # residuals: the same definitions and the same samples as the twin's own statistics
            # (the whole pump cycles of the measure window the runner recorded, the last step's
            # too), so they agree where the twin gave them: to 2^-24 of the model's peak + 1e-9
            # (layout 4: a residual that is measured - model is read back as the exact measured
            # value minus the model stored as float32, so each sample is off by at most 2^-24 of
            # the model's value, and the RMS by at most that (|RMS(a) - RMS(b)| <= max|a - b|);
            # a residual stored as float32 is off by 2^-24 of itself, less; the peaks bounded by
            # smoke's limits, 4 MPa and 5 A, twice for margin; then float64 rounding; when the
            # last step's window was estimated from the twin's series, 2 ms past its end, they
            # differed by up to 12 %)
            if row.get("model_complete") == 1.0:
                for ch in ("p_ch", "p_h", "i_coil"):
                    unit = "Pa" if ch.startswith("p_") else "A"
                    peak = 8e6 if ch.startswith("p_") else 10.0
                    assert st["residuals"][ch][f"rmse_{unit}"] == pytest.approx(
                        row[f"res_{ch}_rmse"], rel=1e-9, abs=2.0**-24 * peak
                    ), (i, ch)
        # ablations are real re-simulations: every one changes the flow of some step by > 0.5 %
        for a in ("eddy", "inertance", "bulk", "prestress"):
            assert all(math.isfinite(st["flow_ablated_lpm"][a]) for st in steps.values())
            assert (
                max(
                    abs(st["flow_ablated_lpm"][a] / st["flow_model_lpm"] - 1)
                    for st in steps.values()
                )
                > 0.005
            ), a
    # the overall statistics pool every step's samples
    for ch, o in js["residuals_overall"].items():
        assert o["n_samples"] == sum(st["residuals"][ch]["n_samples"] for st in js["steps"])
    # default waveforms: the first, the middle and the last step, from the stored twin series
    assert [w["step"] for w in js["waveforms"]] == [0, 1, 2]
    assert all(w["source"] == "live twin" for w in js["waveforms"])
    assert js["swept_axis"] == "frequency_hz"
    assert rep["report"]["model_runs"] == 3 * 5


def test_html_is_self_contained(single):
    h = single["html"].read_text()
    assert not re.search(r"""(src|href)\s*=\s*["']?\s*(https?:)?//""", h, re.I)
    assert "http://" not in h and "https://" not in h
    srcs = re.findall(r"<img[^>]*\ssrc=\"([^\"]*)\"", h)
    # sweep + error (Figs 3-7, 9), ablation flow + error (Figs 8-9), three waveforms
    assert len(srcs) == 7
    assert all(s.startswith("data:image/png;base64,") for s in srcs)


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        p = shutil.which(name)
        if p:
            return p
    return None


def _chrome(exe: str, profile: Path, *args: str) -> subprocess.CompletedProcess:
    cmd = [
        exe,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--disable-dev-shm-usage",
        f"--user-data-dir={profile}",
        *args,
    ]
    p = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        out, err = p.communicate(timeout=90)
    except subprocess.TimeoutExpired:
        import os

        os.killpg(p.pid, signal.SIGKILL)  # only the Chromium this test started
        out, err = p.communicate()
        pytest.fail(f"chromium did not finish in 90 s: {err[-2000:]}")
    return subprocess.CompletedProcess(cmd, p.returncode, out, err)


def test_report_renders_in_headless_chromium(single, tmp_path):
    exe = _chromium()
    if exe is None:
        pytest.skip("chromium not found on PATH (.ci/run installs Debian's chromium)")
    url = single["html"].resolve().as_uri()
    r = _chrome(exe, tmp_path / "profile", "--virtual-time-budget=5000", "--dump-dom", url)
    assert r.returncode == 0, r.stderr[-2000:]
    body = re.search(r"<body[^>]*>", r.stdout)
    assert body, r.stdout[:500]
    total = re.search(r'data-images-total="(\d+)"', body.group(0))
    loaded = re.search(r'data-images-loaded="(\d+)"', body.group(0))
    assert total and loaded, body.group(0)  # the report's load script ran
    assert int(total.group(1)) == 7 and int(loaded.group(1)) == 7
    assert r.stdout.count('data-loaded="1"') == 7 and 'data-loaded="0"' not in r.stdout
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shot = ARTIFACTS / "report.png"
    shot.unlink(missing_ok=True)
    r = _chrome(
        exe,
        tmp_path / "profile",
        "--hide-scrollbars",
        "--window-size=1200,4000",
        f"--screenshot={shot}",
        url,
    )
    assert r.returncode == 0 and shot.is_file() and shot.stat().st_size > 10_000, r.stderr[-2000:]
    print(f"screenshot: {shot}")


# --------------------------------------------------------------------------------------------
# two sessions side by side, a --no-twin session, --params


def test_two_sessions_side_by_side_with_params(sessions, tmp_path):
    from model.params import ParameterSet

    nominal_K = ParameterSet().params().K
    pf = tmp_path / "fitted.yaml"  # the nominal layout, as rig fit writes it
    pf.write_text(ParameterSet().override_strings((f"K={nominal_K * 1.05}",)).to_yaml())
    out = tmp_path / "cmp" / "report.html"
    r = _report(
        sessions["twin"],
        sessions["notwin"],
        "--out",
        out,
        "--params",
        pf,
        "--no-ablations",
        "--steps",
        "1",
        "--workers",
        "2",
    )
    assert r.returncode == 0, r.stdout + r.stderr
    rep = json.loads(out.with_suffix(".json").read_text())
    assert rep["report"]["params_file"] == str(pf)
    a, b = rep["sessions"]
    assert (a["protocol"], b["protocol"]) == ("smoke", "smoke_06")
    assert {st["accumulator_mpa"] for st in a["steps"]} == {0.4}
    assert {st["accumulator_mpa"] for st in b["steps"]} == {0.6}
    h = out.read_text()
    assert a["name"] in h and b["name"] in h
    # sweep + error on shared axes; per session the variants' flow and error panels (nominal
    # and --params) and one waveform
    assert len(re.findall(r"<img ", h)) == 2 + 2 * (2 + 1)
    for js in (a, b):
        assert list(js["model_variants"]) == ["full", "params"]
        for st in js["steps"]:
            assert "flow_ablated_lpm" not in st
            # a 5 % larger amplifier gain drives more current, so more flow
            assert st["flow_params_model_lpm"] > st["flow_model_lpm"] * 1.01
    # the no-twin session: residuals and waveforms from the offline re-simulation, aligned in
    # phase with the measured coil current (misaligned, the current's R^2 would be below 0)
    assert "offline re-simulation" in b["residual_source"]
    (w,) = b["waveforms"]
    assert w["step"] == 1 and w["source"] == "offline re-simulation" and w["phase_aligned"]
    for st in b["steps"]:
        assert st["flow_live_model_lpm"] is None
        # the simulated plant runs the nominal model: measured and offline model agree; 3 % as
        # in test_summary_holds_the_session
        assert st["flow_model_lpm"] == pytest.approx(st["flow_lpm"], rel=0.03)
        assert st["residuals"]["i_coil"]["r2"] > 0.99
        assert st["residuals"]["p_ch"]["r2"] > 0.95


# --------------------------------------------------------------------------------------------
# a crashed session (its writer killed) still reports what it holds


def test_crashed_session_reports_what_it_holds(tmp_path):
    out = tmp_path / "crash"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rig",
            "run",
            "smoke.yaml",
            "--fast",
            "--rerun",
            "off",
            "--no-twin",
            "--out",
            str(out),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        t_end = time.monotonic() + 120
        for line in p.stdout:  # kill -9 once the first step has been recorded
            if line.startswith("[1/3]") or time.monotonic() > t_end:
                break
        p.send_signal(signal.SIGKILL)
    finally:
        p.wait(timeout=30)
    (path,) = sorted(out.glob("*.h5"))
    with S.open(path) as s:
        if s.status != "crashed":  # it finished before the kill landed
            pytest.skip(f"the run ended {s.status} before it was killed")
        done = [st.index for st in s.steps if st.status == "completed"]
    html = tmp_path / "crash.html"
    r = _report(path, "--out", html, "--no-ablations", "--workers", "1")
    assert r.returncode == 0, r.stdout + r.stderr
    js = json.loads(html.with_suffix(".json").read_text())["sessions"][0]
    assert js["status"] == "crashed" and js["steps_completed"] == len(done) >= 1
    assert [st["step"] for st in js["steps"]] == done
    assert js["stopped_at"]["reason"] and "crashed" in html.read_text()


# --------------------------------------------------------------------------------------------
# errors: exit code 2, a message naming the file, no traceback


def _cli(*args) -> object:
    return CliRunner().invoke(main, ["report", *map(str, args)])


def test_missing_file(tmp_path):
    missing = tmp_path / "nope.h5"
    res = _cli(missing, "--out", tmp_path / "r.html")
    assert res.exit_code == 2 and str(missing) in res.output and "no such file" in res.output
    assert "Traceback" not in res.output and not (tmp_path / "r.html").exists()


def test_not_a_session_file(tmp_path):
    text = tmp_path / "notes.h5"
    text.write_text("not HDF5 at all\n")
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = np.arange(3)
    for p in (text, other):
        res = _cli(p, "--out", tmp_path / "r.html")
        assert res.exit_code == 2, res.output
        assert str(p) in res.output and "not a meha-rig session" in res.output
        assert "Traceback" not in res.output


def test_session_without_completed_steps(tmp_path):
    w = S.SessionWriter(
        tmp_path,
        "empty",
        steps=[
            dict(
                frequency_hz=200.0,
                vpp_v=4.0,
                bias_v=2.0,
                accumulator_pa=0.4e6,
                load_kg=0.0,
                ramp_s=0.05,
                settle_s=0.2,
                measure_s=0.3,
            )
        ],
        channels={"p_h": "Pa"},
        results={"flow_lpm": "L/min"},
    )
    w.close("aborted", "operator stopped before the first step")
    res = _cli(w.path, "--out", tmp_path / "r.html")
    assert res.exit_code == 2 and str(w.path) in res.output
    assert "no completed steps" in res.output and "aborted" in res.output


def test_bad_steps_option(sessions, tmp_path):
    res = _cli(sessions["twin"], "--steps", "first", "--out", tmp_path / "r.html")
    assert res.exit_code == 2 and "--steps" in res.output
