"""`rig model point` / `rig model sweep` as a user runs them (a real subprocess for exit codes)."""

import csv
import json
import subprocess
import sys

import pytest
from click.testing import CliRunner

from rig.cli import main


def rig(*args):
    return subprocess.run(
        [sys.executable, "-m", "rig", *args], capture_output=True, text=True, timeout=120
    )


def test_point_json_has_the_documented_keys():
    r = CliRunner().invoke(
        main,
        [
            "model",
            "point",
            "--frequency",
            "225",
            "--vpp",
            "6",
            "--bias",
            "3",
            "--accumulator",
            "0.4",
            "--load",
            "0",
            "--json",
        ],
    )
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    for k in ("flow_lpm", "frequency_hz", "vpp_v", "bias_v", "accumulator_mpa", "load_kg"):
        assert k in d
    assert 1.1 < d["flow_lpm"] < 1.4 and d["accumulator_mpa"] == 0.4


def test_point_text_ablation_and_override():
    runner = CliRunner()
    full = json.loads(runner.invoke(main, ["model", "point", "--json"]).stdout)["flow_lpm"]
    r = runner.invoke(main, ["model", "point", "--json", "--ablate", "prestress"])
    assert json.loads(r.stdout)["flow_lpm"] != pytest.approx(full, rel=1e-2)
    r = runner.invoke(main, ["model", "point", "--json", "--set", "A_L=1.5e-4"])
    assert json.loads(r.stdout)["flow_lpm"] != pytest.approx(full, rel=1e-2)
    r = runner.invoke(main, ["model", "point", "--duration", "0.3"])
    assert r.exit_code == 0 and "L/min" in r.output


@pytest.mark.parametrize(
    "args, words",
    [
        (["--set", "m_pist=-1"], ["m_pist", "0 to 1000 kg"]),
        (["--set", "dV_air=1.5"], ["dV_air", "0 to 0.999999"]),
        (["--set", "nonsense=3"], ["unknown parameter 'nonsense'"]),
        (["--frequency", "-5"], ["--frequency", "-5"]),
        (["--load", "-1"], ["--load"]),
        (["--duration", "0.001", "--frequency", "25"], ["--duration", "too short"]),
        (["--duration", "1e300"], ["--duration", "3600"]),  # was a numpy traceback, exit 1
    ],
)
def test_bad_input_exit_2_without_traceback(args, words):
    r = rig("model", "point", *args)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    for w in words:
        assert w in r.stderr


def test_malformed_params_file(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text("K: [0.8\n")
    r = rig("model", "point", "--params", str(f))
    assert r.returncode == 2 and "p.yaml" in r.stderr and "Traceback" not in r.stderr


def test_sweep_table_csv_json_plot(tmp_path):
    out = tmp_path / "s.csv"
    png = tmp_path / "s.png"
    r = CliRunner().invoke(
        main,
        [
            "model",
            "sweep",
            "--load",
            "0:16:8",
            "--frequency",
            "200",
            "--csv",
            str(out),
            "--plot",
            str(png),
            "--workers",
            "2",
        ],
    )
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader(out.open()))
    assert [float(x["load_kg"]) for x in rows] == [0.0, 8.0, 16.0]
    q = [float(x["flow_lpm"]) for x in rows]
    assert q[0] > q[1] > q[2]
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    r = CliRunner().invoke(main, ["model", "sweep", "--vpp", "3,6", "--json", "--workers", "1"])
    rows = json.loads(r.stdout)
    assert [x["bias_v"] for x in rows] == [1.5, 3.0]  # bias follows Vpp/2


def test_sweep_rejects_two_axes_and_bad_ranges():
    r = rig("model", "sweep", "--frequency", "100:200:50", "--load", "0,4")
    assert r.returncode == 2 and "one axis" in r.stderr
    r = rig("model", "sweep", "--frequency", "400:0:25")
    assert r.returncode == 2 and "START:STOP:STEP" in r.stderr


def test_sweep_table_header_names_the_unit_of_its_values():
    """The swept axis's column is headed by the unit of the values it shows: the accumulator's
    pre-charge in MPa, as given on the command line (not `accumulator_pa` over MPa values)."""
    r = CliRunner().invoke(
        main,
        ["model", "sweep", "--accumulator", "0.2:0.8:0.3", "--duration", "0.3", "--workers", "1"],
    )
    assert r.exit_code == 0, r.output
    lines = r.stdout.splitlines()
    header = next(line for line in lines if "flow L/min" in line)
    assert header.split()[0] == "accumulator_mpa" and "accumulator_pa" not in r.stdout
    values = [float(line.split()[1]) for line in lines[lines.index(header) + 1 :]]
    assert values == [0.2, 0.5, 0.8]


def test_a_compiled_model_is_loaded_only_when_asked(monkeypatch):
    """rig run makes sure of the compile before anything waits on it, but loads the model into
    its process later, while the simulated bench starts (run_setup's Rig.open `meanwhile`)."""
    import model
    from rig.cli.model_compile import ensure_model_compiled

    loads: list[int] = []
    monkeypatch.setattr(model, "is_compiled", lambda: True)
    monkeypatch.setattr(model, "warm_up", lambda *a: loads.append(1))
    assert ensure_model_compiled(load=False) is None and loads == []
    assert ensure_model_compiled() is None and loads == [1]


def test_rig_run_loads_the_model_while_the_rig_opens(monkeypatch):
    import model
    from drivers.bench.rig import Rig
    from rig.cli import run_setup

    asked: dict = {}
    monkeypatch.setattr(Rig, "open", staticmethod(lambda path, **kw: asked.update(kw) or "rig"))
    checked = type("Checked", (), {"rig_path": "rig.yaml"})()
    assert run_setup._open_rig(checked, "wall") == "rig"  # type: ignore[arg-type]
    assert asked == {"fast": False, "paced": False, "meanwhile": model.warm_up}
