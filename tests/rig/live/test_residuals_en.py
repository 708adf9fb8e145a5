"""The criterion `en` on the simulated rig (issue 28's last item; --fast runs with the twin): the
step verdict on |E_n| <= 1 and the live interlock on each residual window's E_n. The nominal
plant trips nothing; the plant's reed stiffness k_R +10 % (`simulation.set`: the measured flow
-2 to -3 %, beyond the steps' uncertainties: tests/rig/run/test_en_sweep.py) is flagged by the
steps' E_n and warns (or aborts) on the windows' E_n of the load velocity, while the same change
judged on the (wide) fixed bands passes: E_n decides."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

import drivers
import rig.session as S

PROTOCOL = """\
name: en_live
description: the live interlock on E_n
limits: {{max_pressure_mpa: 4.0, max_coil_current_a: 6.0, max_vpp_v: 8.0, min_frequency_hz: 1.0,
          max_frequency_hz: 450.0, max_load_kg: 18.0}}
defaults: {{frequency_hz: 200, vpp_v: 6, accumulator_mpa: 0.4, settle_s: 0.3, measure_s: 0.4}}
sweeps:
  - axis: load_kg
    values: [0, 6]
residuals:
  window_cycles: 20
{residuals}
"""
EN = "  verdict: {criterion: en}\n  warn: {en: 1.0}\n  abort: {en: 3.0}\n"
K_R = 6600.0  # N/m: the nominal 6000 (model/parameters.yaml) +10 %


def _run(
    tmp_path: Path, residuals: str, k_r: float | None, faults: str = ""
) -> tuple[subprocess.CompletedProcess, Path]:
    (tmp_path / "p.yaml").write_text(PROTOCOL.format(residuals=residuals))
    rig_text = (Path(drivers.__file__).parent / "simulated_rig.yaml").read_text()
    assert "\n  set: []\n" in rig_text
    if k_r is not None:
        rig_text = rig_text.replace("\n  set: []\n", f'\n  set: ["k_R={k_r:g}"]\n')
    if faults:
        rig_text = rig_text.replace("\n  set: []\n", f"\n  set: []\n  faults:\n{faults}")
    (tmp_path / "rig.yaml").write_text(rig_text)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "rig", "run", str(tmp_path / "p.yaml"), "--rig"]
    cmd += [str(tmp_path / "rig.yaml"), "--fast", "--out", str(out), "--rerun", "off"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    files = sorted(out.glob("*.h5"))
    assert files, r.stdout + r.stderr
    return r, files[-1]


def _judged(summ):
    """The steps the twin caught up on (the session's first may not be: test_residuals.py)."""
    done = summ[summ["model_complete"] == 1.0]
    assert len(done) >= 1, summ
    return done


def test_nominal_plant_agrees_within_uncertainty_and_trips_nothing(tmp_path):
    r, path = _run(tmp_path, EN, None)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "warning:" not in r.stdout and "(the verdict, on E_n)" in r.stdout
    with S.open(path) as s:
        assert s.status == "completed" and s.meta["model_criterion"] == "en"
        done = _judged(s.summary)
        assert (done["model_judged_en"] == 1.0).all() and (done["model_outside"] == 0.0).all()
        assert (done["flow_En"].abs() <= 1.0).all(), done["flow_En"]
        w = s.residual_windows
        assert {"v_L_En", "p_h_En", "p_ch_En", "p_acc_En"} <= set(w.columns)
        assert w.attrs["units"]["v_L_En"] == "1"
        # plant and twin share the model: every window well within (seen: |E_n| <= 0.07)
        en = w[["v_L_En", "p_h_En", "p_ch_En", "p_acc_En"]].to_numpy()
        assert np.isfinite(en).any() and np.nanmax(np.abs(en)) < 1.0
        assert (s.events["kind"] != "residual_warning").all()


def test_k_r_plus_10_percent_is_flagged_by_en_and_the_windows_warn(tmp_path):
    r, path = _run(tmp_path, EN, K_R)
    assert r.returncode == 5, r.stdout + r.stderr  # completed, the model disagrees
    assert "DISAGREES beyond uncertainty (the verdict, on E_n)" in r.stdout
    assert "warning: E_n of v_L" in r.stdout
    with S.open(path) as s:
        assert s.status == "completed_model_disagrees"
        assert "beyond their uncertainty (|E_n| > 1)" in s.reason
        done = _judged(s.summary)
        # the flow -2 to -3 % against U's of ~1 %: E_n ~ +2 (seen +2.14, +2.16)
        assert (done["flow_En"] > 1.0).all() and (done["model_outside"] == 1.0).all()
        assert (done["flow_error_pct"].abs() < 25.0).all()  # the band would have passed them
        ev = s.events
        warn = ev[ev["kind"] == "residual_warning"]
        assert len(warn) >= 2 and warn["message"].str.contains("E_n of v_L").all()
        # the load's mean velocity is the flow over A_L: the windows see it as the step does
        # (seen +1.56 to +1.80); the pressures' means are not moved beyond theirs
        w = s.residual_windows
        assert (w["v_L_En"].dropna() > 1.0).all() and (w["p_h_En"].dropna().abs() < 1.0).all()


def test_k_r_plus_10_percent_trips_the_abort_limit_on_en(tmp_path):
    r, path = _run(tmp_path, "  verdict: {criterion: en}\n  abort: {en: 1.2}\n", K_R)
    assert r.returncode == 3, r.stdout + r.stderr  # aborted by a trip
    with S.open(path) as s:
        assert s.status == "aborted"
        assert "residual interlock: E_n of v_L" in s.reason and "abort limit |E_n| 1.2" in s.reason
        assert (s.events["kind"] == "trip").sum() == 1 and "safe_state" in set(s.events["kind"])


def test_the_same_change_on_wide_fixed_bands_passes(tmp_path):
    """The control: judged on the bands (the default criterion, its 25 % band; the interlock's
    flow band ±10 % and pressure RMS bands), k_R +10 % is not seen, while E_n (computed beside)
    says it is beyond the uncertainties: E_n, not the plant, decides the tests above."""
    bands = (
        "  warn: {flow_error_pct: 10, pressure_rms_mpa: 1.0}\n  abort: {pressure_rms_mpa: 2.0}\n"
    )
    r, path = _run(tmp_path, bands, K_R)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "warning:" not in r.stdout and "(the verdict, on E_n)" not in r.stdout
    with S.open(path) as s:
        assert s.status == "completed" and s.meta["model_criterion"] == "band"
        done = _judged(s.summary)
        assert (done["model_outside"] == 0.0).all() and (done["model_judged_en"] == 0.0).all()
        assert (done["flow_En"] > 1.0).all()


def test_a_pressure_offset_trips_the_abort_limit_on_the_pressures_en(tmp_path):
    """p_h reads +0.3 MPa from the second step's settle on (a fault after the commissioning,
    which catches it at the start: rig/run/commissioning.py): its windows' E_n ~ -4.7 (U_meas
    ~63 kPa, the Danfoss budget's; U_model ~0.6 kPa) against the abort limit 3."""
    fault = "    - {at_s: 2.0, instrument: plant, fault: pressure_offset_p_h, value: 3.0e+5}\n"
    r, path = _run(tmp_path, EN, None, fault)
    assert r.returncode == 3, r.stdout + r.stderr
    with S.open(path) as s:
        assert s.status == "aborted"
        assert "residual interlock: E_n of p_h -4." in s.reason, s.reason
        assert s.summary.loc[0, "status"] == "completed"  # the first step, before the fault
