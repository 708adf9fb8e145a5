"""The simulated sensors' own errors drawn from their budgets (drivers/bench/simulated.py)."""

from __future__ import annotations

import pytest

from drivers.bench.calibration import channel_budget
from drivers.bench.rigfile import load_rig
from drivers.bench.simulated import sensings, sensor_errors


def _cfg(mode: str, seed: int):
    cfg, _, _ = load_rig(None)
    sim = cfg.simulation.model_copy(update={"sensor_errors": mode, "seed": seed})
    return cfg.model_copy(update={"simulation": sim})


def test_none_is_the_default_and_leaves_the_sensors_exact():
    cfg, _, _ = load_rig(None)
    assert cfg.simulation.sensor_errors == "none"
    assert set(sensor_errors(cfg).values()) == {(1.0, 0.0)}
    assert sensings(cfg)["p_h"].quantum == 100.0 and sensings(cfg)["p_h"].offset == 0.0


def test_budget_draws_are_seeded_and_inside_the_budgets_bounds():
    a, b, c = (
        sensor_errors(_cfg("budget", 1)),
        sensor_errors(_cfg("budget", 1)),
        sensor_errors(_cfg("budget", 2)),
    )
    assert a == b and a != c
    cfg = _cfg("budget", 1)
    for key, ch in (("p_h", "p_h"), ("p_acc", "p_acc"), ("x_L", "x_L")):
        bud = channel_budget(cfg, ch)
        bound = sum(k.bound(0.0, bud.span) for k in bud.components if k.name != "resolution")
        assert 0 < abs(a[key][1]) <= bound and a[key][0] == 1.0  # % of span: an offset
    gain, _ = a["flow"]  # the Promass's 0.10 % of reading: a gain
    assert gain != 1.0 and abs(gain - 1.0) <= 0.001
    assert sensings(cfg)["p_h"].offset == pytest.approx(a["p_h"][1])


def test_a_wrong_mode_is_refused_naming_the_field_and_what_is_allowed(tmp_path):
    from drivers.bench.rigfile import RigFileError, builtin_path

    f = tmp_path / "rig.yaml"
    text = (
        builtin_path()
        .read_text()
        .replace("  seed: 0\n", "  seed: 0\n  sensor_errors: datasheet\n", 1)
    )
    f.write_text(text)
    with pytest.raises(RigFileError) as e:
        load_rig(f)
    msg = str(e.value)
    assert "simulation.sensor_errors" in msg and "'none'" in msg and "'budget'" in msg, msg
