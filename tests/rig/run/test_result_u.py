"""Each step result's expanded uncertainty (rig/run/result_u.py): the GUM's law against its
closed form on synthetic windows, type A from the cycle-to-cycle scatter, type B from budgets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.uncertainty import AREA_L, CLOCK, Budget, Component
from model.units import M3S_TO_LPM
from rig.run.result_u import UNCERTAIN, flow_u, result_uncertainties

F_HZ, AREA = 200.0, 1.9e-4
T0, T1 = 0.0, 0.5
V = 0.05  # m/s: 0.57 L/min through A_L


def _budget(bound_m: float) -> Budget:
    c = Component("bound", bound_m, "m", "rectangular", "test")
    return Budget("x_L", "m", "TEST", None, (c,) if bound_m else ())


def _x(noise_m: float, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0.0, 0.5, 1e-3)
    ripple = 20e-6 * np.sin(2 * np.pi * F_HZ * t)
    rng = np.random.default_rng(seed)
    return t, V * t + ripple + rng.normal(0.0, noise_m, t.size)


def test_flow_u_without_scatter_is_the_closed_form_of_its_type_b_terms():
    t, x = _x(0.0)
    u = flow_u(t, x, T0, T1, F_HZ, AREA, _budget(10e-6))
    # 100 cycles: halves of m = 50 cycles, 0.25 s apart; each half's mean known to 10/sqrt3 um
    m, span = 50, 50 / F_HZ
    dx = V * span
    flow = AREA * dx / span
    u_dx = math.sqrt(2.0) * 10e-6 / math.sqrt(3.0)
    expect = math.sqrt(
        (dx / span * AREA * AREA_L.standard(1.0, None)) ** 2
        + (AREA / span * u_dx) ** 2
        + (flow * CLOCK.standard(1.0, None)) ** 2
    )
    # the sine ripple integrates to zero over whole cycles: no residual, no type A (1e-9 m
    # relative of the interpolated means' rounding)
    assert u == pytest.approx(expect, rel=1e-6)
    assert m == 50


def test_type_a_is_the_scatter_of_the_cycle_means():
    t, x = _x(1e-3)  # 1 mm: well above the area term
    u = flow_u(t, x, T0, T1, F_HZ, AREA, _budget(0.0))
    # white noise sigma on 5 samples per cycle: each cycle mean ~ sigma/sqrt(5); the difference
    # of two halves' means of 50 cycles: sqrt(2/50) of that
    s = 1e-3 / math.sqrt(5.0)
    u_a = AREA / 0.25 * s * math.sqrt(2.0 / 50.0)
    u_b = AREA * V * AREA_L.standard(1.0, None)
    expect = math.hypot(u_a, u_b)
    # the residual's estimate from 100 cycle means: its relative standard error ~ 1/sqrt(2*98)
    # = 7 %; 25 % is 3.5 of them
    assert u == pytest.approx(expect, rel=0.25)
    assert u > 2 * u_b  # the scatter counts


def test_the_columns_of_a_window_and_nan_where_it_cannot_be_judged():
    t, x = _x(5e-6)
    ok = np.ones(t.size, bool)
    p = 4e5 + 1e3 * np.sin(2 * np.pi * F_HZ * t)
    window = {"x_L": (t, x, ok), "p_h": (t, p, ok)}
    b = {
        "x_L": _budget(1e-6),
        "p_h": Budget(
            "p_h", "Pa", "T", 1e7, (Component("acc", 0.5, "% of span", "rectangular", "t"),)
        ),
    }
    out = result_uncertainties(window, T0, T1, F_HZ, AREA, b)
    assert set(out) == set(UNCERTAIN)
    # type B of the mean pressure: 0.5 % of 10 MPa, rectangular, k = 2 (the batches of a pure
    # sine over whole cycles agree to rounding)
    assert out["p_h_mean_mpa_U"] == pytest.approx(2 * 5e4 / math.sqrt(3) / 1e6, rel=1e-6)
    assert out["p_h_peak_mpa_U"] == pytest.approx(2 * 5e4 / math.sqrt(3) / 1e6, rel=1e-3)
    assert out["flow_lpm_U"] > 0 and math.isfinite(out["flow_lpm_U"])
    assert out["flow_lpm_U"] == pytest.approx(
        2 * flow_u(t, x, T0, T1, F_HZ, AREA, b["x_L"]) * M3S_TO_LPM
    )
    for missing in ("flow_meter_lpm_U", "p_ch_peak_mpa_U", "i_peak_a_U"):
        assert math.isnan(out[missing])
    # fewer than four whole cycles: no scatter to judge, NaN rather than a type B alone
    short = {"x_L": (t[:15], x[:15], ok[:15])}
    assert math.isnan(result_uncertainties(short, T0, 0.015, F_HZ, AREA, b)["flow_lpm_U"])


@pytest.mark.parametrize(
    "noise_m, bound_m, what",
    [
        (5e-6, None, "the area dominates (the Temposonics' own budget)"),
        (1e-3, None, "the cycle-to-cycle scatter dominates"),
        (5e-6, 300e-6, "the position's rectangular bound dominates"),
    ],
)
def test_monte_carlo_agrees_with_the_law_within_5_percent(noise_m, bound_m, what):
    """JCGM 101 against JCGM 100 where the law holds: flow = A (x2 - x1)/(m T) is linear in
    each input to first order, its inputs' relative uncertainties well below 1 %."""
    from drivers.uncertainty import product_components
    from rig.run.result_u import flow_monte_carlo

    if bound_m is None:
        b = Budget(
            "x_L", "m", "TEMPOSONICS_E", 0.1, product_components("TEMPOSONICS_E", "position")
        )
    else:
        b = _budget(bound_m)
    t, x = _x(noise_m, seed=3)
    law_u = flow_u(t, x, T0, T1, F_HZ, AREA, b)
    mc = flow_monte_carlo(t, x, T0, T1, F_HZ, AREA, b, n=200_000, seed=7)
    # 200 000 draws: the MC's own u is known to ~1/sqrt(2n) = 0.16 %, far inside the 5 %
    assert mc.u == pytest.approx(law_u, rel=0.05), what
    assert mc.estimate == pytest.approx(AREA * V, rel=0.01)
    # the 95 % interval: about +-2u (k = 2) wherever the sum is near normal; a dominating
    # rectangular term gives a narrower one (+-1.65u for a lone rectangle), never a wider
    half = (mc.high - mc.low) / 2
    assert 1.6 * law_u < half < 2.05 * law_u, what


def test_the_shares_from_a_summary_row_are_the_windows_terms():
    """flow_shares (the report's 'top contributors', from flow_lpm and flow_lpm_U alone) against
    flow_terms computed from the window itself."""
    from rig.run.result_u import flow_shares, flow_terms

    t, x = _x(20e-6)
    b = _budget(10e-6)
    terms = flow_terms(t, x, T0, T1, F_HZ, AREA, b)
    u2 = sum(v * v for v in terms.values())
    out = result_uncertainties(
        {"x_L": (t, x, np.ones(t.size, bool))}, T0, T1, F_HZ, AREA, {"x_L": b}
    )
    shares = dict(flow_shares(V * AREA * M3S_TO_LPM, out["flow_lpm_U"]))
    # the flow's estimate is V A to ~1e-4 relative (noise 20 um on 21 mm): the area's share alike
    assert shares["effective area"] == pytest.approx(
        100 * terms["effective_area"] ** 2 / u2, rel=1e-3
    )
    rest = 100 * (terms["x_L"] ** 2 + terms["cycle_scatter"] ** 2) / u2
    assert shares["x_L and cycle scatter"] == pytest.approx(rest, rel=1e-2)
