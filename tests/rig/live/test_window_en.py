"""The live interlock on E_n (issue 28, rig/live/window_en.py): a residual window's E_n is its
residual mean over sqrt(U_meas^2 + U_model^2), checked here against a hand computation, through
Live as the twin's blocks reach it; the limits residuals.warn.en / abort.en; a step whose
U_model is not yet known judged on U_meas alone (stricter), and said so."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.core.blocks import Block
from drivers.uncertainty import Budget, Component
from rig.live.residuals import Live
from rig.live.window_en import WindowEn, window_en
from rig.protocol import load as P
from rig.run.listener import JudgesOnEn

PROTOCOL = """\
name: en
description: window E_n
limits: {{max_pressure_mpa: 4.0, max_coil_current_a: 6.0, max_vpp_v: 8.0, min_frequency_hz: 1.0,
          max_frequency_hz: 450.0, max_load_kg: 18.0}}
defaults: {{frequency_hz: 200, vpp_v: 6, accumulator_mpa: 0.4, settle_s: 0.3, measure_s: 0.4}}
sweeps:
  - axis: load_kg
    values: [6]
residuals: {{window_cycles: 20{bands}}}
"""

# a pressure transmitter: 0.5 % and 0.2 % of a 10 MPa span and a 50 Pa half-step, rectangular
P_H = Budget(
    "p_h",
    "Pa",
    "test",
    10e6,
    (
        Component("accuracy", 0.5, "% of span", "rectangular", "test"),
        Component("non_linearity", 0.2, "% of span", "rectangular", "test"),
        Component("resolution", 50.0, "Pa", "rectangular", "test"),
    ),
)
# a velocity: 1 % of reading and a 0.05 mm/s half-step, rectangular
V_L = Budget(
    "v_L",
    "m/s",
    "test",
    None,
    (
        Component("accuracy", 1.0, "% of reading", "rectangular", "test"),
        Component("resolution", 5e-5, "m/s", "rectangular", "test"),
    ),
)
R3 = math.sqrt(3.0)
#: U (k = 2) of P_H, by hand: u = sqrt(50 kPa^2 + 20 kPa^2 + 50 Pa^2) / sqrt(3)
U_P_H = 2 * math.sqrt(50e3**2 + 20e3**2 + 50.0**2) / R3


def _blocks(ch: str, t: np.ndarray, model: float, residual: float, units: str) -> list:
    ok = np.ones(t.shape, bool)
    return [
        ("model", 0, Block(ch, t, np.full_like(t, model), ok, units)),
        ("residual", 0, Block(ch, t, np.full_like(t, residual), ok, units)),
    ]


def _live(bands: str, u_model_of) -> tuple[Live, object]:
    plan = P.parse(PROTOCOL.format(bands=bands), "en.yaml")
    live = Live(plan, {"p_h": "Pa", "v_L": "m/s", "p_l": "Pa"}, params=None, twin=False)
    live.uncertainties({"p_h": P_H, "v_L": V_L}, u_model_of)
    step = plan.steps[0]
    live.begin_step(step, {"frequency_hz": 200.0, "vpp_v": 6.0, "offset_v": 3.0}, 0.0)
    return live, step


def test_window_en_is_the_residual_mean_over_the_combined_uncertainty_by_hand():
    # p_h: model 0.8 MPa, measured 0.95 MPa (residual +0.15 MPa), U_model 30 kPa
    e = window_en("p_h", 0.15e6, 0.8e6, P_H, 30e3)
    assert e is not None
    assert e.u_meas == pytest.approx(U_P_H, rel=1e-12)  # 62.2 kPa: % of span, not of reading
    assert e.en == pytest.approx(-0.15e6 / math.hypot(U_P_H, 30e3), rel=1e-12)  # -2.17
    assert e.en == pytest.approx(-2.173, abs=1e-3) and e.u_model_known
    # v_L: a % of reading term: U_meas at the MEASURED mean (model 70 mm/s, residual -2 mm/s)
    u_v = 2 * math.sqrt((0.01 * 0.068) ** 2 + 5e-5**2) / R3
    e = window_en("v_L", -0.002, 0.070, V_L, 0.75e-3)
    assert e is not None and e.u_meas == pytest.approx(u_v, rel=1e-12)
    assert e.en == pytest.approx(0.002 / math.hypot(u_v, 0.75e-3), rel=1e-12)  # +1.84
    # U_model not yet known: U_meas alone, so |E_n| is larger (stricter), and it says so
    e0 = window_en("v_L", -0.002, 0.070, V_L, None)
    assert e0 is not None and not e0.u_model_known and e0.u_model == 0.0
    assert e0.en == pytest.approx(0.002 / u_v, rel=1e-12) and abs(e0.en) > abs(e.en)
    assert "not yet known" in e0.line("m/s")
    assert window_en("p_h", math.nan, 0.8e6, P_H, 30e3) is None  # nothing to judge


def test_live_windows_carry_their_en_and_trip_on_the_abort_limit():
    live, step = _live(", warn: {en: 1.0}, abort: {en: 2.0}", lambda i: {"p_h": 30e3, "v_L": 1e-3})
    assert isinstance(live, JudgesOnEn)  # the runner offers it the uncertainties
    live.begin_measure(step, 0.3, 0.7)
    t = np.arange(0.3, 0.75, 1e-3)
    # p_h +0.15 MPa off its model (E_n -2.17: beyond both limits); v_L within (E_n +0.01);
    # p_l has no U_model (not judged on E_n, whatever its residual)
    out = _blocks("p_h", t, 0.8e6, 0.15e6, "Pa") + _blocks("v_L", t, 0.07, -1e-5, "m/s")
    out += _blocks("p_l", t, 0.4e6, 5e6, "Pa")
    live._consume(out)
    w = live.windows
    assert len(w) == 4  # 20 cycles at 200 Hz: 0.1 s windows in the 0.4 s measure
    for row in w:
        assert row["p_h_En"] == pytest.approx(-0.15e6 / math.hypot(U_P_H, 30e3), rel=1e-9)
        assert abs(row["v_L_En"]) < 0.05 and "p_l_En" not in row
        assert row["U_model_known"] == 1.0
    levels = [(e.level, e.channel) for e in live.events]
    assert levels == [("abort", "p_h"), ("warn", "p_h")] * 4
    ev = live.events[0]
    assert ev.value == pytest.approx(-2.173, abs=1e-3) and ev.limit == 2.0
    assert "E_n of p_h -2.17" in ev.message and "abort limit |E_n| 2" in ev.message


def test_the_model_samples_are_kept_only_for_the_open_window():
    """A run of hours (or a settle of minutes): the model's samples before the measure phase are
    not kept, and each window lets go of its own once judged."""
    live, step = _live(", warn: {en: 1.0}", lambda i: {"v_L": 0.75e-3})
    assert live.en is not None

    def kept() -> int:
        return sum(p[0].size for parts in live.en._model.values() for p in parts)

    live._consume(_blocks("v_L", np.arange(0.0, 0.3, 1e-3), 0.35, -0.002, "m/s"))  # the settle
    assert kept() == 0
    live.begin_measure(step, 0.3, 0.7)
    live._consume(_blocks("v_L", np.arange(0.3, 0.75, 1e-3), 0.070, -0.002, "m/s"))
    assert len(live.windows) == 4 and kept() <= 51  # past the last window's end only
    u_v = 2 * math.sqrt((0.01 * 0.068) ** 2 + 5e-5**2) / R3
    en = 0.002 / math.hypot(u_v, 0.75e-3)
    assert [r["v_L_En"] for r in live.windows] == pytest.approx([en] * 4, rel=1e-9)
    assert [e.level for e in live.events] == ["warn"] * 4


def test_a_step_whose_u_model_is_not_known_is_judged_on_u_meas_alone_never_passed():
    known: dict[int, dict[str, float]] = {}
    # E_n -2.17 with U_model 30 kPa, -2.41 without: an abort limit of 2.3 between the two
    live, step = _live(", abort: {en: 2.3}", known.get)
    live.begin_measure(step, 0.3, 0.7)
    t = np.arange(0.3, 0.45, 1e-3)  # the first window
    live._consume(_blocks("p_h", t, 0.8e6, 0.15e6, "Pa"))
    assert live.windows[0]["U_model_known"] == 0.0
    assert live.windows[0]["p_h_En"] == pytest.approx(-0.15e6 / U_P_H, rel=1e-9)
    assert len(live.events) == 1 and "U_meas alone" in live.events[0].message
    known[step.index] = {"p_h": 30e3}  # the perturbed runs done: the full E_n, within 2.3
    t = np.arange(0.45, 0.75, 1e-3)
    live._consume(_blocks("p_h", t, 0.8e6, 0.15e6, "Pa"))
    assert [r["U_model_known"] for r in live.windows[1:]] == [1.0, 1.0, 1.0]
    assert len(live.events) == 1


def test_no_limits_no_events_and_no_uncertainties_no_en():
    live, step = _live("", lambda i: {"p_h": 30e3})
    live.begin_measure(step, 0.3, 0.7)
    t = np.arange(0.3, 0.75, 1e-3)
    live._consume(_blocks("p_h", t, 0.8e6, 0.15e6, "Pa"))
    assert live.events == [] and all("p_h_En" in r for r in live.windows)  # recorded anyway
    plan = P.parse(PROTOCOL.format(bands=", abort: {en: 1.0}"), "en.yaml")
    bare = Live(plan, {"p_h": "Pa"}, params=None, twin=False)  # never offered: no E_n
    bare.begin_step(step, {"frequency_hz": 200.0, "vpp_v": 6.0, "offset_v": 3.0}, 0.0)
    bare.begin_measure(step, 0.3, 0.7)
    bare._consume(_blocks("p_h", t, 0.8e6, 0.15e6, "Pa"))
    assert bare.events == [] and not any("p_h_En" in r for r in bare.windows)
    assert WindowEn({"p_l": P_H}, lambda i: None).budgets == {}  # p_l: no U_model, not judged
