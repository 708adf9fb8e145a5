"""rig run with the live twin and the rerun stream (issue 5), on the simulated rig in fast mode."""

import json
import subprocess
import sys

import numpy as np

import rig.session as S

PROTOCOL = """\
name: live
description: live twin test
limits: {{max_pressure_mpa: 4.0, max_coil_current_a: 6.0, max_vpp_v: 8.0, min_frequency_hz: 1.0,
          max_frequency_hz: 450.0, max_load_kg: 18.0}}
defaults: {{frequency_hz: 225, vpp_v: 6, accumulator_mpa: 0.4, settle_s: 0.3, measure_s: 0.4, ramp_s: 0.0}}
sweeps:
  - axis: load_kg
    values: [0, 4]
{residuals}
"""


def rig_run(tmp_path, residuals="", *extra):
    p = tmp_path / "live.yaml"
    p.write_text(PROTOCOL.format(residuals=residuals))
    out = tmp_path / "out"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "rig",
            "run",
            str(p),
            "--fast",
            "--out",
            str(out),
            "--rerun",
            "save",
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=240,
    )
    files = sorted(out.glob("*.h5"))
    return r, (files[-1] if files else None)


def test_run_with_twin_records_model_residuals_and_rrd(tmp_path):
    r, path = rig_run(tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "| model" in r.stdout and "error" in r.stdout  # the step lines carry the twin
    with S.open(path) as s:
        summ = s.summary
        # every step's model is complete, except that the session's first step may be marked
        # incomplete when the twin's process was still starting (a fresh, loaded CI machine):
        # then it says so (model_complete 0, model results NaN) rather than inventing them
        assert (summ.loc[1:, "model_complete"] == 1.0).all()
        done = summ.index[summ["model_complete"] == 1.0]
        if summ.loc[0, "model_complete"] != 1.0:
            assert np.isnan(summ.loc[0, "flow_model_lpm"]) and "model incomplete" in r.stdout
        # plant and twin share the nominal parameters: the flow from the displacement agrees to
        # 1 % (sensor noise and the step-start history only)
        assert (summ.loc[done, "flow_error_pct"].abs() < 1.0).all(), summ["flow_error_pct"]
        # so the twin's verdict (the default band, 25 %) finds every step inside: no false alarm
        assert (summ.loc[done, "model_outside"] == 0.0).all() and "OUTSIDE" not in r.stdout
        assert s.status == "completed"
        # one definition of the measured flow (rig/run/flow.py): the error column is the measured
        # flow against the model's, as the summary shows them (float rounding only)
        d = summ.loc[done]
        np.testing.assert_allclose(
            d["flow_error_pct"],
            100 * (d["flow_lpm"] - d["flow_model_lpm"]) / d["flow_model_lpm"].abs(),
            rtol=1e-6,
            atol=1e-9,
        )
        assert np.isfinite(summ.loc[1, "flow_model_lpm"])
        if 0 in done:
            assert summ.loc[1, "flow_model_lpm"] < summ.loc[0, "flow_model_lpm"]  # 4 kg pumps less
        for i in done:
            model = s.step(i, kind="model")
            res = s.step(i, kind="residual")
            meas = s.step(i)
            assert {"p_ch", "p_h", "x_L", "i_coil", "flow"} <= set(model.columns)
            # residual = measured - model, sample by sample, where both exist; the session
            # stores all three as float32 (docs/sessions.md), each rounded by at most 2^-24 of
            # itself, so they agree to 2^-24 of the sum of their magnitudes (float64: 1e-6),
            # and a counted channel's model to half its step (docs/sessions.md "The model's
            # step": 0.5 Pa of p_h's 100 Pa count)
            half = json.loads(s.file.attrs.get("model_step", "{}")).get("p_h", 0.0) / 2
            j = res.index.intersection(meas.index)
            m, mo, r = meas.loc[j, "p_h"], model.loc[j, "p_h"], res.loc[j, "p_h"]
            d = (m - mo - r).dropna()
            bound = (2.0**-24 * (m.abs() + mo.abs() + r.abs()) + 1e-6 + half).loc[d.index]
            assert len(d) > 100 and (np.abs(d) <= bound).all()
            # the piston position is compared from the re-centred start of the drive: the
            # residual stays within 2 mm (the piston travels tens of mm per step; a reference
            # taken before the re-centring showed as a 50 mm offset)
            assert np.nanmax(np.abs(res["x_L"])) < 2e-3, (i, np.nanmax(np.abs(res["x_L"])))
        ev = s.events
        assert (ev["kind"] == "residual_windows").sum() == 2
        # the windows read back whole: every window_cycles (default) pump cycles of each
        # step's 0.4 s measure phase at 225 Hz, each channel's mean, amplitude and RMS
        w = s.residual_windows
        assert set(w["step"]) == {0, 1}
        assert {"t0_s", "t1_s", "p_h_mean", "p_h_amp", "p_h_rms", "i_coil_rms"} <= set(w.columns)
        assert w.attrs["units"]["p_h_rms"] == "Pa" and w.attrs["units"]["t0_s"] == "s"
        for i, g in w.groupby("step"):
            row = summ.loc[i]
            assert (g["t0_s"] >= row["measure_start_s"] - 1e-9).all()
            assert (g["t1_s"] <= row["measure_end_s"] + 1e-9).all()
            assert len(g) >= 2 and (np.diff(g["t0_s"]) > 0).all()
            assert (g["p_h_rms"] >= g["p_h_mean"].abs() - 1e-6).all()  # RMS >= |mean|
        assert (ev["kind"] == "twin").sum() == 1
    rrd = path.with_suffix(".rrd")
    assert rrd.exists() and rrd.stat().st_size > 10_000
    import rerun as rr

    paths = set()
    for chunk in rr.chunk.RrdReader(str(rrd)).stream():
        paths.add(str(chunk.entity_path))
    for e in ("/measured/pressure/p_h", "/model/pressure/p_h", "/residual/pressure/p_h"):
        assert e in paths, sorted(paths)[:20]


def test_tight_residual_band_trips_the_interlock(tmp_path):
    bands = "residuals: {window_cycles: 10, abort: {pressure_rms_mpa: 0.0001}}"
    r, path = rig_run(tmp_path, bands)
    assert r.returncode == 3, r.stdout + r.stderr  # aborted by a trip
    assert "residual interlock" in r.stderr
    with S.open(path) as s:
        assert s.status == "aborted"
        assert "residual interlock" in s.reason and "exceeds the abort band" in s.reason
        ev = s.events
        assert (ev["kind"] == "trip").sum() == 1
        assert "safe_state" in set(ev["kind"])


def test_warn_band_warns_and_the_run_completes(tmp_path):
    bands = "residuals: {warn: {flow_error_pct: 0.00001}}"
    r, path = rig_run(tmp_path, bands)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "warning: flow error" in r.stdout
    with S.open(path) as s:
        assert s.status == "completed"
        assert (s.events["kind"] == "residual_warning").sum() >= 1


def test_no_twin(tmp_path):
    r, path = rig_run(tmp_path, "", "--no-twin")
    assert r.returncode == 0, r.stdout + r.stderr
    with S.open(path) as s:
        assert s.summary["flow_model_lpm"].isna().all()


def test_residual_windows_stay_inside_the_measure_phase():
    """Residual data past the planned end of measurement can come back from the twin before the
    runner calls end_measure (the runner waits there for lagging CAN samples while the coil
    current runs on): no window may run past that end. (A CI run had one window 44 ms past it.)"""
    from drivers.core.blocks import Block
    from rig.protocol import load as P
    from rig.live.residuals import Live

    plan = P.parse(PROTOCOL.format(residuals=""), "live.yaml")
    live = Live(plan, {"p_h": "Pa"}, params=None, twin=False)
    step = plan.steps[0]  # 225 Hz, 10-cycle windows
    live.begin_step(step, {"frequency_hz": 225.0, "vpp_v": 6.0, "offset_v": 3.0}, 0.0)
    t0, t1 = 0.3, 0.7
    live.begin_measure(step, t0, t1)
    t = np.arange(0.3, 0.85, 1e-3)  # 0.15 s past the end
    live._consume([("residual", 0, Block("p_h", t, np.ones_like(t), np.ones(t.shape, bool), "Pa"))])
    w = live.windows
    period = 10 / 225.0
    assert len(w) == int((t1 - t0) / period + 1e-9) == 9  # whole windows inside [t0, t1] only
    assert w[-1]["t1_s"] <= t1 + 1e-9 and w[0]["t0_s"] == t0
    np.testing.assert_allclose(np.diff([r["t0_s"] for r in w]), period)
    assert all(r["p_h_rms"] == 1.0 for r in w)
    # a measure phase shorter than one window has none
    live.begin_step(step, {"frequency_hz": 225.0, "vpp_v": 6.0, "offset_v": 3.0}, 1.0)
    live.begin_measure(step, 1.0, 1.03)
    t = np.arange(1.0, 1.2, 1e-3)
    live._consume([("residual", 0, Block("p_h", t, np.ones_like(t), np.ones(t.shape, bool), "Pa"))])
    assert len(live.windows) == 9


def test_a_window_closes_once_every_channel_has_reached_its_end():
    """The twin sends a stretch of rig time per channel at once (its blocks joined per channel):
    one poll brings p_ch for the whole measure phase, then p_h for it. Every window holds both
    channels (the first channel's block once closed every window before p_h's came: NaN RMS)."""
    from drivers.core.blocks import Block
    from rig.protocol import load as P
    from rig.live.residuals import Live

    plan = P.parse(PROTOCOL.format(residuals=""), "live.yaml")
    live = Live(plan, {"p_h": "Pa", "p_ch": "Pa"}, params=None, twin=False)
    step = plan.steps[0]  # 225 Hz, 10-cycle windows
    live.begin_step(step, {"frequency_hz": 225.0, "vpp_v": 6.0, "offset_v": 3.0}, 0.0)
    live.begin_measure(step, 0.3, 0.7)
    t = np.arange(0.3, 0.75, 1e-3)
    ok = np.ones(t.shape, bool)
    live._consume(
        [
            ("residual", 0, Block("p_ch", t, np.full_like(t, 2.0), ok, "Pa")),
            ("residual", 0, Block("p_h", t, np.full_like(t, 3.0), ok, "Pa")),
        ]
    )
    w = live.windows
    assert len(w) == 9
    assert all(r["p_ch_rms"] == 2.0 and r["p_h_rms"] == 3.0 for r in w)


def test_windows_of_stored_steps_are_not_kept():
    """A run of hours: the windows the runner has stored (forget_windows, after each step) are
    dropped, so Live keeps only its open steps' windows however many steps ran."""
    from drivers.core.blocks import Block
    from rig.protocol import load as P
    from rig.live.residuals import Live

    plan = P.parse(PROTOCOL.format(residuals=""), "live.yaml")
    live = Live(plan, {"p_h": "Pa"}, params=None, twin=False)
    step = plan.steps[0]
    for i in range(300):
        t0 = float(i)
        live.begin_step(step, {"frequency_hz": 225.0, "vpp_v": 6.0, "offset_v": 3.0}, t0)
        live.begin_measure(step, t0 + 0.3, t0 + 0.7)
        t = np.arange(t0 + 0.3, t0 + 0.75, 1e-3)
        b = Block("p_h", t, np.ones_like(t), np.ones(t.shape, bool), "Pa")
        live._consume([("residual", step.index, b)])
        assert len(live.windows) == 9  # this step's (the earlier ones were stored)
        live.forget_windows(step.index)
    assert live.windows == []
