"""The step line (rig/run/results.py): near zero model flow the flow error is given in L/min,
elsewhere in % of the model flow."""

from __future__ import annotations

from rig.protocol.plan import Setpoints, Step
from rig.run.results import FLOW_ERROR_ABS_BELOW_LPM, format_step_line

STEP = Step(0, Setpoints(200.0, 4.0, 2.0, 4e5, 16.0), settle_s=0.5, measure_s=0.3, ramp_s=0.0)


def _line(measured: float, model: float) -> str:
    r = {
        "flow_lpm": measured,
        "flow_model_lpm": model,
        "flow_error_pct": 100.0 * (measured - model) / model,
    }
    return format_step_line(STEP, 1, r)


def test_near_zero_flow_the_error_is_absolute():
    line = _line(0.003846, 0.001)  # was "error +284.6 %"
    assert "error +0.003 L/min" in line and "%" not in line.split("|")[1]


def test_a_flow_the_percentage_says_something_of():
    assert "error +2.0 %" in _line(0.51, 0.5)
    # at the boundary the relative error is used again
    assert "%" in _line(FLOW_ERROR_ABS_BELOW_LPM * 1.1, FLOW_ERROR_ABS_BELOW_LPM)


def test_the_line_gives_each_flow_with_its_uncertainty_and_the_verdict_on_e_n():
    r = {
        "flow_lpm": 0.490,
        "flow_lpm_U": 0.004,
        "flow_meter_lpm": 0.489,
        "flow_meter_lpm_U": 0.002,
        "flow_model_lpm": 0.488,
        "flow_error_pct": 0.4,
        "flow_En": -0.44,
        "model_complete": 1.0,
    }
    line = format_step_line(STEP, 1, r)
    assert "flow 0.490 ± 0.004 L/min (meter 0.489 ± 0.002)" in line
    assert line.endswith("error +0.4 %; E_n -0.44: agrees within uncertainty")
    # no uncertainty known: the value alone, as before
    assert "flow 0.490 L/min (meter 0.489)" in format_step_line(
        STEP, 1, {**r, "flow_lpm_U": float("nan"), "flow_meter_lpm_U": float("nan")}
    )
