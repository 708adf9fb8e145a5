"""`rig fit`: parameters identified back from sessions whose plant had known perturbed parameters."""

import hashlib
import subprocess
import sys
from pathlib import Path

import h5py
import pytest
import yaml
from click.testing import CliRunner

from model import Conditions, load_params
from model.params import ParameterError, ParameterSet
from rig import session as S
from rig.cli import main
from rig.offline.fit import FitOptions, fit
from rig.offline.fit_data import load_sessions
from rig.offline.executor import Executor, Job, run_job, session_params

# A few steps that separate fn_amp (the amplifier's corner: its effect on the flow grows with the
# frequency, ~0 at 100 Hz, ~2.4 %/% at 250 Hz under load) from lam_s (the flow scales with it at
# every step): a free-load frequency sweep and one loaded step. 5 x 0.55 s of rig time.
PROTOCOL = """\
name: fit_test
description: "fit test: free-load frequency sweep 100-275 Hz and 6 kg at 250 Hz, 6 Vpp"
limits: {max_pressure_mpa: 4.0, max_coil_current_a: 5.0, max_vpp_v: 8.0,
         min_frequency_hz: 1.0, max_frequency_hz: 450.0, max_load_kg: 18.0}
defaults: {vpp_v: 6, accumulator_mpa: 0.4, load_kg: 0, settle_s: 0.25, measure_s: 0.3, ramp_s: 0.05}
sweeps:
  - axis: frequency_hz
    values: [100, 175, 225, 275]
  - axis: load_kg
    fixed: {frequency_hz: 250}
    values: [6]
"""
NOMINAL = load_params()
TRUE = {"fn_amp": 294.0, "lam_s": 0.00111}  # +5 % and -7.5 % (file units: Hz, 1)


def rig_session(tmp: Path, sets: dict[str, float], channel: str) -> Path:
    """Record PROTOCOL on the simulated rig whose plant has `sets` (NAME=VALUE, file units)."""
    from drivers.bench.rigfile import builtin_path

    text = builtin_path().read_text()
    assert "  set: []" in text
    items = ", ".join(f"{k}={v}" for k, v in sets.items())
    rig_file = tmp / "rig.yaml"
    rig_file.write_text(text.replace("  set: []", f"  set: [{items}]"))
    proto = tmp / "fit_test.yaml"
    proto.write_text(PROTOCOL)
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "rig",
            "run",
            str(proto),
            "--rig",
            str(rig_file),
            "--fast",
            "--rerun",
            "off",
            "--no-twin",
            "--out",
            str(tmp / "s"),
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    (path,) = (tmp / "s").glob("*.h5")
    return path


@pytest.fixture(scope="module")
def perturbed(tmp_path_factory):
    return rig_session(tmp_path_factory.mktemp("fit"), TRUE, "meha-fit-test")


def write_synthetic_session(
    directory: Path, params, conditions, statuses=None, params_text: str | None = None
) -> Path:
    """A session file written directly (no rig) whose measured flows are the model's own at
    `params` (run_job at the fit's default tolerance); `statuses` per step (default completed)."""
    steps = [
        {
            "index": i,
            "frequency_hz": c.frequency_hz,
            "vpp_v": c.vpp_v,
            "bias_v": c.bias_v,
            "accumulator_pa": c.accumulator_pa,
            "load_kg": c.load_kg,
            "ramp_s": 0.05,
            "settle_s": 0.2,
            "measure_s": 0.3,
        }
        for i, c in enumerate(conditions)
    ]
    statuses = statuses or ["completed"] * len(steps)
    w = S.SessionWriter(
        directory,
        "synthetic",
        steps,
        {"x_L": "m"},
        results={"flow_lpm": "L/min"},
        params_text=params_text or ParameterSet().to_yaml(),
        autoflush=False,
    )
    for i, c in enumerate(conditions):
        w.begin_step(i, t_s=float(i))
        q = run_job(Job(params, c, rtol=FitOptions().rtol))["flow_lpm"]
        w.end_step(
            i,
            statuses[i],
            results={"flow_lpm": q} if statuses[i] == "completed" else {},
            t_s=i + 0.5,
        )
    return w.close()


CONDS = [
    Conditions(frequency_hz=f, vpp_v=6, bias_v=3, accumulator_pa=a, load_kg=m)
    for f, a, m in (
        (100, 0.4e6, 0),
        (200, 0.4e6, 0),
        (250, 0.4e6, 0),
        (200, 0.4e6, 8),
        (250, 0.6e6, 4),
    )
]


def test_the_loader_skips_the_fit_metadata_key_and_nothing_else(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text(
        "fit: {sessions: [{path: a.h5, sha256: abc}], parameters: [lam_s]}\n"
        "magnetoelastic:\n  lam_s: {value: 0.0011, unit: '1', range: [0, 0.01], "
        "source: x, std_error: 1.0e-6}\n"
    )
    assert ParameterSet().override_file(f).params().lam_s == 0.0011
    f.write_text("fitt: {parameters: [lam_s]}\n")  # a misspelt key is not skipped
    with pytest.raises(ParameterError, match="unknown parameter 'parameters'"):
        ParameterSet().override_file(f)


def test_model_generated_session_is_fitted_back_exactly(tmp_path):
    """Flows that are the model's own at k_R +6 %, dV_air -10 %: the minimum is the truth up to
    the integrator's scatter (~5e-7 of the flow at rtol 1e-4) over sensitivities of 0.05-0.3
    %/%, i.e. ~1e-5 relative; 1e-3 leaves room for the stopping tolerance (xtol 1e-5) and is 60x
    smaller than the perturbation."""
    true = NOMINAL.replace(k_R=NOMINAL.k_R * 1.06, dV_air=NOMINAL.dV_air * 0.9)
    path = write_synthetic_session(tmp_path, true, CONDS, statuses=["completed"] * 4 + ["aborted"])
    data = load_sessions([path])
    assert len(data.steps) == 4  # the aborted step is left out
    with Executor(workers=2) as ex:
        r = fit(data, ["k_R", "dV_air"], ex)
    assert r.success, r.message
    assert r.value("k_R").fitted == pytest.approx(true.k_R, rel=1e-3)
    assert r.value("dV_air").fitted == pytest.approx(true.dV_air, rel=1e-3)
    assert r.rms_after_lpm < 1e-4 < r.rms_before_lpm
    assert r.model_evaluations == (r.residual_evaluations + 2 * r.jacobian_evaluations) * 4


def test_perturbed_rig_sessions_are_fitted_back(perturbed, tmp_path):
    """The rig's measured flows differ from the model's operating points by up to ~0.3 % per step
    even when plant and model agree (measured on a nominal plant with this protocol: -0.24 % at
    100 Hz, +0.14..+0.29 % elsewhere; the rig settles 0.2 s from the previous step's state, the
    model 0.15 s from rest). Through the fit (sensitivities 0.03-2.4 %/% for fn_amp, ~1.1 %/% for
    lam_s, correlation about -0.9) that moves the fitted values by a few 0.1 %: tolerance 1 % for
    fn_amp (a fifth of its 5 % perturbation) and 0.5 % for lam_s (a fifteenth of its 7.5 %)."""
    out = tmp_path / "fitted.yaml"
    r = CliRunner().invoke(
        main,
        ["fit", str(perturbed), "--params", "fn_amp,lam_s", "--out", str(out), "--workers", "2"],
    )
    assert r.exit_code == 0, r.output
    p = ParameterSet().override_file(out).params()
    assert p.fn_amp == pytest.approx(TRUE["fn_amp"], rel=0.01)
    assert p.lam_s == pytest.approx(TRUE["lam_s"], rel=0.005)
    assert abs(p.fn_amp - NOMINAL.fn_amp) > 0.8 * abs(TRUE["fn_amp"] - NOMINAL.fn_amp)
    doc = yaml.safe_load(out.read_text())
    meta = doc["fit"]
    assert meta["sessions"][0]["path"] == str(perturbed)
    assert meta["sessions"][0]["sha256"] == hashlib.sha256(perturbed.read_bytes()).hexdigest()
    assert meta["rms_flow_residual_after_lpm"] < 0.1 * meta["rms_flow_residual_before_lpm"]
    lam = doc["magnetoelastic"]["lam_s"]
    assert lam["unit"] == "1" and lam["range"] == [0.0, 0.01] and "rig fit" in lam["source"]
    assert 0 < lam["std_error"] < 1e-4
    fn = doc["electromagnetic"]["fn_amp"]
    assert fn["unit"] == "Hz" and 0 < fn["std_error"] < 5
    # the other parameters are the session's, unchanged
    with S.open(perturbed) as sess:
        ran = session_params(sess)
    assert p.replace(fn_amp=ran.fn_amp, lam_s=ran.lam_s) == ran
    # residuals before and after, per step (measured, before, after, ...), and their RMS
    lines = r.output.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.split()[:3] == ["step", "f", "Hz"])
    rms = next(i for i, ln in enumerate(lines) if ln.startswith("RMS flow residual:"))
    rows = [ln.split() for ln in lines[head + 1 : rms]]
    assert [int(x[0]) for x in rows] == [0, 1, 2, 3, 4]
    for x in rows:  # after is closer to measured than before
        assert abs(float(x[7]) - float(x[5])) < abs(float(x[6]) - float(x[5]))
    assert "iteration 1: cost" in r.output  # progress (stderr, mixed in)


@pytest.mark.parametrize("channels", [("p_h",), ("p_h", "p_ch")], ids=["p_h", "p_h+p_ch"])
def test_waveform_fit_recovers_the_same_parameters(perturbed, channels):
    """The pressure waveforms on top of the flows: the free-load steps match at the sensor noise
    (2-4 kPa of a 320-520 kPa ripple) with the true parameters; the loaded step (after a load
    change the plant's piston keeps moving) does not, which widens the errors. Same tolerances as
    the flow fit (measured: within 0.2 % and 0.1 %); p_ch with p_h, one time shift per step."""
    data = load_sessions([perturbed], waveforms=True, channels=channels)
    with Executor(workers=2) as ex:
        r = fit(
            data, ["fn_amp", "lam_s"], ex, FitOptions(waveforms=True, waveform_channels=channels)
        )
    assert r.n_residuals > 5 * 100 * len(channels)
    assert r.value("fn_amp").fitted == pytest.approx(TRUE["fn_amp"], rel=0.01)
    assert r.value("lam_s").fitted == pytest.approx(TRUE["lam_s"], rel=0.005)


@pytest.mark.parametrize(
    "args, words",
    [
        (["--params", "lam_z"], ["unknown parameter 'lam_z'", "lam_s"]),
        (
            ["--params", "lam_s", "--waveforms", "--waveform-channels", "p_h,x_L"],
            ["--waveform-channels: x_L", "allowed are p_h, p_ch, p_l"],
        ),
        (["--params", "fn_ampp,lam_s"], ["did you mean", "fn_amp"]),
        (["--params", "h_R"], ["h_R does not influence", "singular"]),
    ],
)
def test_bad_parameters_are_clear_errors(tmp_path, args, words):
    path = write_synthetic_session(tmp_path, NOMINAL, CONDS[:3])
    r = CliRunner().invoke(
        main, ["fit", str(path), "--workers", "1", "--out", str(tmp_path / "f.yaml"), *args]
    )
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output and isinstance(r.exception, SystemExit)
    for w in words:
        assert w in r.output, r.output
    assert not (tmp_path / "f.yaml").exists()


def test_bad_sessions_are_clear_errors(tmp_path):
    text = tmp_path / "notes.h5"
    text.write_text("not hdf5")
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = 1
    aborted = write_synthetic_session(tmp_path, NOMINAL, CONDS[:2], statuses=["aborted"] * 2)
    for path, words in (
        (tmp_path / "missing.h5", "no such session file"),
        (text, "not a meha-rig session file"),
        (other, "not a meha-rig session file"),
        (aborted, "no completed step"),
    ):
        r = CliRunner().invoke(main, ["fit", str(path), "--params", "lam_s", "--workers", "1"])
        assert r.exit_code == 2 and words in r.output, r.output
        assert isinstance(r.exception, SystemExit)


def test_help_says_what_it_does():
    r = CliRunner().invoke(main, ["fit", "--help"])
    assert r.exit_code == 0
    for w in (
        "--params",
        "--out",
        "--waveforms",
        "--scheduler",
        "--workers",
        "Standard errors",
        "least squares",
    ):
        assert w.lower() in r.output.lower(), w


def test_waveforms_of_one_step_share_one_time_shift():
    """Measured waveforms made from the model itself, p_h and p_ch shifted alike: both residuals
    vanish. p_ch shifted 0.4 ms more than p_h: one shift cannot fit both (one drive, one clock),
    so the residual shows it, while p_ch alone is fitted by its own shift."""
    import numpy as np

    from model import Model
    from rig.offline.fit_data import MeasuredWave
    from rig.offline.fit import waveform_residuals

    cond = Conditions(frequency_hz=200.0, vpp_v=6.0, bias_v=3.0, accumulator_pa=4e5, load_kg=0.0)
    job = Job(NOMINAL, cond, rtol=1e-6)
    t = np.linspace(0.30, 0.35, 200)
    m = Model(NOMINAL, rtol=1e-6)
    fine = np.linspace(0.0, 0.36, 72_001)
    _, r = m.advance(m.start(cond), 0.36, t_out=fine)

    def wave(ch, shift):
        return MeasuredWave(ch, "Pa", t, np.interp(t + shift, fine, r[ch]))

    ptp = {ch: np.ptp(r[ch][fine > 0.3]) for ch in ("p_h", "p_ch")}

    def rms(x, ch):  # of the residual, as a share of the channel's ripple
        return float(np.sqrt(np.mean(x**2)) / ptp[ch])

    # a shift both share is found: what is left is the two model runs' integration and grid
    # differences (measured 0.04-0.12 % RMS; 0.5 % allowed); 0.4 ms apart, measured 8-15 %
    res = waveform_residuals(job, [wave("p_h", 1e-3), wave("p_ch", 1e-3)])
    assert rms(res[0], "p_h") < 5e-3 and rms(res[1], "p_ch") < 5e-3
    res = waveform_residuals(job, [wave("p_h", 1e-3), wave("p_ch", 1.4e-3)])
    assert max(rms(res[0], "p_h"), rms(res[1], "p_ch")) > 0.05
    (alone,) = waveform_residuals(job, [wave("p_ch", 1.4e-3)])
    assert rms(alone, "p_ch") < 5e-3
