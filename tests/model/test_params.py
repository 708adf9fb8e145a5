"""The parameter file: Table 1 verbatim, every omitted parameter sourced, overrides validated."""

import dataclasses
import math

import pytest
import yaml

from model import ParameterError, ParameterSet, load_params
from model.params import PARAM_NAMES, nominal_path

TABLE1 = {  # name: (value as printed, unit as printed, SI)
    "r_G": (6.4, "mm", 6.4e-3),
    "l_G": (80, "mm", 0.08),
    "mu_G": (5, "1", 5.0),
    "mu0": (4 * math.pi * 1e-7, "H/m", 4 * math.pi * 1e-7),
    "N": (1000, "1", 1000.0),
    "E_G": (14, "GPa", 14e9),
    "c_G": (1280, "N s/m", 1280.0),
    "m_G": (0.12, "kg", 0.12),
    "m_p": (0.042, "kg", 0.042),
    "L_p": (0.5, "mm", 0.5e-3),
    "r_ch": (23.4, "mm", 23.4e-3),
    "beta_f": (1800, "MPa", 1.8e9),
    "w": (0.0126, "m", 0.0126),
    "rho": (860, "kg/m^3", 860.0),
    "h_R": (0.15, "mm", 0.15e-3),
}


def test_table1_verbatim():
    doc = yaml.safe_load(nominal_path().read_text())
    p = load_params()
    for name, (v, unit, si) in TABLE1.items():
        e = doc["table1"][name]
        assert e["value"] == pytest.approx(v, rel=1e-12) and e["unit"] == unit
        assert e["source"].startswith("Table 1")
        assert getattr(p, name) == pytest.approx(si, rel=1e-12)


def test_every_parameter_has_value_unit_range_and_source():
    doc = yaml.safe_load(nominal_path().read_text())
    seen = {}
    for group in doc.values():
        seen.update(group)
    assert set(seen) == set(PARAM_NAMES)
    for name, e in seen.items():
        assert e["source"].strip(), name
        lo, hi = e["range"]
        assert lo <= e["value"] <= hi, name
        if name not in TABLE1:
            assert any(
                w in e["source"]
                for w in ("literature", "assumed", "calibrated", "numerical", "Boyle", "standard")
            ), name


def test_params_are_immutable():
    p = load_params()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.K = 2.0


def test_override_strings_and_file(tmp_path):
    p = load_params(overrides=["K=0.9", "E_G=20"])
    assert p.K == 0.9 and p.E_G == 20e9  # nominal units (GPa) on input
    f = tmp_path / "p.yaml"
    f.write_text("fn_amp: 300\nhydraulic:\n  V_th: {value: 9.0e-5}\n")
    q = load_params(f)
    assert q.fn_amp == 300 and q.V_th == 9e-5
    assert "overridden by" in ParameterSet().override_file(f).to_yaml()


@pytest.mark.parametrize(
    "item, words",
    [
        ("m_pist=-1", ["m_pist", "-1", "0 to 1000 kg"]),
        ("dV_air=1", ["dV_air", "0 to 0.999999"]),
        ("K=abc", ["K", "not a number"]),
        ("Kk=1", ["unknown parameter 'Kk'", "did you mean 'K'"]),
        ("K", ["NAME=VALUE"]),
    ],
)
def test_bad_overrides_name_parameter_and_range(item, words):
    with pytest.raises(ParameterError) as e:
        load_params(overrides=[item])
    for w in words:
        assert w in str(e.value)


def test_malformed_file(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("K: [1,\n")
    with pytest.raises(ParameterError, match=r"bad.yaml:\d+: .*not valid YAML"):
        load_params(f)
    with pytest.raises(ParameterError, match="cannot read"):
        load_params(tmp_path / "missing.yaml")
    f.write_text("!!python/object/apply:os.system ['echo hi']\n")
    with pytest.raises(ParameterError):
        load_params(f)


# ---------------------------------------------------------------- strict reading (model/yamlsafe.py)

LAUGHS_PARAMS = (
    "K: &a [1, 1, 1, 1, 1, 1, 1, 1, 1]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a]\n"
    "c: [*b, *b, *b, *b, *b, *b, *b, *b, *b]\n"
)


@pytest.mark.parametrize(
    "text, where, word",
    [
        (LAUGHS_PARAMS, ":1: K: ", "anchor &a"),
        ("K: " + "[" * 5000 + "]" * 5000 + "\n", ":1: K: ", "nested too deep"),
        ("K: 0.8\nzeta: .nan\n", ":2: zeta: ", "not a finite number"),
        (
            "hydraulic:\n  V_th: {value: .inf}\n",
            ":2: hydraulic.V_th.value: ",
            "not a finite number",
        ),
        ("K: 0.8\nK: 0.9\n", ":2: K: ", "twice"),
    ],
)
def test_bad_parameter_file_names_line_and_field(tmp_path, text, where, word):
    f = tmp_path / "p.yaml"
    f.write_text(text)
    with pytest.raises(ParameterError) as e:
        load_params(f)
    assert str(e.value).startswith(f"{f}{where}") and word in str(e.value)


def test_random_bytes_parameter_file(tmp_path):
    import os

    f = tmp_path / "p.yaml"
    f.write_bytes(b"\xff" + os.urandom(4096))
    with pytest.raises(ParameterError, match=rf"^{f}:1: not UTF-8 text"):
        load_params(f)


def test_override_text_read_strictly():
    with pytest.raises(ParameterError, match=r"^session:/meta/parameters.yaml:1: K: YAML anchor"):
        ParameterSet().override_text("K: &a 0.9\n", "session:/meta/parameters.yaml")
    assert ParameterSet().override_text("K: 0.9\n", "s").params().K == 0.9


@pytest.mark.parametrize(
    "old, new, word",
    [
        (
            'range: [0, 100], tol_pct: 0.5,    source: "calibrated: flow',
            'range: 5, tol_pct: 0.5,    source: "calibrated: flow',
            "range must be",
        ),
        ("unit: A/V,", "unit: [A, V],", "unknown unit"),
    ],
)
def test_bad_base_file_entry(tmp_path, old, new, word):
    """A parameter set given as the base (load_params(base=...)): one message, no TypeError."""
    text = nominal_path().read_text()
    assert old in text
    f = tmp_path / "base.yaml"
    f.write_text(text.replace(old, new, 1))
    with pytest.raises(ParameterError, match=rf"^{f}: parameter 'electromagnetic.K': {word}"):
        load_params(base=f)
