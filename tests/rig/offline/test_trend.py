"""`rig trend` on the simulated rig: ten short sessions (smoke.yaml, three steps, each with its own
noise seed), a 10 % change of one plant parameter from session 6 on. It must be flagged at >= 3
sigma from session 6 on, never before, and attributed to the parameter that changed.

Cost: the five baseline sessions are recorded once for the three tests, in this process on the
--fast clock without the twin (~2 s each); each trend fits one parameter on ten sessions of
three steps (~30-50 model runs each) on two worker processes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from rig.cli import main

N_BASE = 5  # sessions 1-5 as the plant was
N_CHANGED = 5  # sessions 6-10 after the change


def _record(out: Path, seeds: range, sets: list[str]) -> list[Path]:
    from drivers.bench.rig import Rig
    from drivers.bench.rigfile import builtin_path
    from rig.protocol import load as P
    from rig.run import runner as R

    base = builtin_path().read_text()
    assert "  seed: 0" in base and "  set: []" in base
    # smoke.yaml at 150 and 175 Hz rather than 150 and 200: on the 1 kHz SYNC a 200 Hz drive is
    # sampled at only 5 phases of its cycle, so that step's peaks and pressure/current means hang
    # on where the drive's phase fell (the attribution leaves them out there: phases_per_cycle),
    # and two of smoke's three steps gave the attribution flow and p_acc alone: dV_air was once
    # named k_R in CI. 175 Hz is sampled at 40 phases, 150 Hz at 20: every feature counts.
    smoke = P.load("smoke.yaml")
    assert smoke.text is not None and "values: [150, 200]" in smoke.text
    text = smoke.text.replace("frequency_hz: 200", "frequency_hz: 175").replace(
        "values: [150, 200]", "values: [150, 175]"
    )
    plan = P.parse(text, out / "smoke_150_175.yaml")
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for seed in seeds:
        rf = out / f"rig_{seed}.yaml"
        rf.write_text(
            base.replace("  seed: 0", f"  seed: {seed}").replace(
                "  set: []", f"  set: {json.dumps(sets)}"
            )
        )
        outcome = R.Runner(
            plan,
            Rig.open(rf, fast=True),
            out_dir=out,
            yes=True,
            live=None,
            echo=lambda s: None,
            progress=False,
        ).run()
        assert outcome.status == "completed", outcome.reason
        paths.append(Path(outcome.path))
    return paths


@pytest.fixture(scope="module")
def baseline_sessions(tmp_path_factory) -> list[Path]:
    return _record(tmp_path_factory.mktemp("trend_base"), range(1, N_BASE + 1), [])


def _trend(paths: list[Path], out: Path, *args: str) -> dict:
    r = CliRunner().invoke(
        main,
        [
            "trend",
            *map(str, paths),
            "--out",
            str(out),
            "--baseline",
            str(N_BASE),
            "--workers",
            "2",
            *args,
        ],
    )
    assert r.exit_code == 0, r.output
    return json.loads(out.with_suffix(".json").read_text())


@pytest.mark.parametrize(
    "changed, value, fitted",
    [
        # the reed stiffness +10 % (6000 -> 6600 N/m), fitted itself
        ("k_R", 6600.0, "k_R"),
        # the entrained air fraction +10 % (0.005 -> 0.0055), fitted itself
        ("dV_air", 0.0055, "dV_air"),
        # the amplifier gain +10 % (0.8 -> 0.88 A/V) while k_R is what is fitted: the fit moves k_R
        # to make up for it, and the attribution must still name the amplifier
        ("K", 0.88, "k_R"),
    ],
)
def test_a_change_from_session_6_is_flagged_and_attributed(
    baseline_sessions, tmp_path, changed, value, fitted
):
    later = _record(
        tmp_path / "changed", range(N_BASE + 1, N_BASE + N_CHANGED + 1), [f"{changed}={value}"]
    )
    out = tmp_path / "trend.html"
    doc = _trend(baseline_sessions + later, out, "--params", fitted)
    rows = doc["sessions"]
    assert [r["path"] for r in rows] == [str(p) for p in baseline_sessions + later]
    z = [r["parameters"][fitted]["z"] for r in rows]
    # flagged at >= 3 sigma from session 6 on, never before
    assert [r["flagged"] for r in rows] == [False] * N_BASE + [True] * N_CHANGED, z
    assert all(abs(x) < 3 for x in z[:N_BASE]) and all(abs(x) >= 3 for x in z[N_BASE:])
    # attributed to the part that changed, in every flagged session, and the change it implies
    # has the right sign (the Jacobian is the model's at the baseline, a linearisation)
    for r in rows[N_BASE:]:
        a = r["attribution"]
        assert a["most_likely"] == changed, a
        top = a["ranking"][0]
        assert top["parameter"] == changed and top["implied_change_pct"] > 0, a
        assert a["evidence"]
    # (whether the accumulator's gas volume counts as observable depends on the noise of the
    # ten sessions: it flipped in one CI run, so it is reported, not asserted here)
    # the table and the page
    csv = out.with_suffix(".csv").read_text().splitlines()
    assert len(csv) == 1 + N_BASE + N_CHANGED and f"{fitted}_z" in csv[0]
    page = out.read_text()
    assert (
        "<svg" in page
        and "src=" not in page
        and "http://" not in page.replace('xmlns="http://www.w3.org/2000/svg"', "")
    )
    assert "FLAGGED" in page


def test_baseline_file_and_bad_input(baseline_sessions, tmp_path):
    out = tmp_path / "base.html"
    doc = _trend(baseline_sessions, out, "--params", "k_R", "--max-evals", "20")
    assert not doc["flagged"]
    # an earlier trend's JSON as the baseline: the same band
    again = _trend(
        baseline_sessions[:2],
        tmp_path / "again.html",
        "--params",
        "k_R",
        "--baseline",
        str(out.with_suffix(".json")),
        "--max-evals",
        "20",
    )
    assert again["baseline"]["parameters"] == doc["baseline"]["parameters"]
    for args, words in (
        (["--params", "k_R", "--baseline", "1"], ["--baseline 1", "2..2"]),
        (["--params", "kR"], ["unknown parameter 'kR'"]),
        (["--params", "k_R", "--baseline", "nofile.json"], ["nofile.json"]),
        (["--params", "k_R", "--candidates", "K,foo"], ["'foo'"]),
    ):
        r = CliRunner().invoke(
            main,
            ["trend", *map(str, baseline_sessions[:2]), "--out", str(tmp_path / "x.html"), *args],
        )
        msg = r.output.strip().splitlines()
        assert r.exit_code == 2 and len(msg) == 1 and all(w in msg[0] for w in words), r.output


def test_phases_per_cycle_closed_forms():
    from rig.offline.trend_attribution import phases_per_cycle

    # f / f_s in lowest terms: 200/1000 = 1/5, 150/1000 = 3/20, 225/1000 = 9/40
    assert phases_per_cycle(200.0, 1000.0) == 5
    assert phases_per_cycle(150.0, 1000.0) == 20
    assert phases_per_cycle(225.0, 1000.0) == 40
    assert phases_per_cycle(1000.0, 1000.0) == 1
    assert phases_per_cycle(190.0, 1000.0) == 100
    # no drive: as many phases as the cap
    assert phases_per_cycle(0.0, 1000.0) == 10_000


def test_a_phase_locked_step_leaves_its_peaks_and_means_out():
    """At 200 Hz on a 1 kHz SYNC the window's peaks and means hang on the drive's phase: a huge
    departure of those features there must not move the attribution; at 150 Hz it must."""
    import numpy as np
    from model import Conditions
    from rig.offline import trend as T

    names = [f.name for f in T.FEATURES]
    n = len(names)
    cands = ["a", "b"]

    def cond(f):
        return Conditions(frequency_hz=f, vpp_v=4, bias_v=2, accumulator_pa=0.4e6, load_kg=0)

    def attribution(f):
        st = T.StepFeatures(0, cond(f), tuple([1.0] * n))
        # flow departs by +2 sigma (what candidate a explains), i_coil peak by +50 (what b does)
        x = [1.0] * n
        x[names.index("flow")] = 1.0 + 2.0
        x[names.index("i_coil peak")] = 1.0 + 50.0
        rec = T.SessionRecord(
            "s.h5", None, "p", "completed", (T.StepFeatures(0, cond(f), tuple(x)),), 1000.0
        )
        band = T.FeatureBand(tuple([1.0] * n), tuple([1.0] * n))
        base = T.Baseline("b", (), {}, {T.cond_key(st.conditions): band}, {})
        J = np.zeros((2, 1, n))
        J[0, 0, names.index("flow")] = 40.0  # a: +5 % moves flow by 2 sigma
        J[1, 0, names.index("i_coil peak")] = 400.0  # b: +5 % moves the peak current by 20 sigma
        return T.attribute(0, rec, base, np.zeros((1, n)), J, cands, {})

    assert attribution(200.0).best.name == "a"
    assert attribution(150.0).best.name == "b"
