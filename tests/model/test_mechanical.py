"""Stage 4: Karnopp friction (eq 36) and the load (eq 35)."""

import pytest

from model.mechanical import karnopp, load_accel

F_s, v_min = 10.0, 1e-4


@pytest.mark.parametrize("F", [0.0, 3.0, -9.99, 9.99])
def test_sticks_below_static_friction(F):
    assert karnopp(0.0, F, F_s, v_min) == F  # friction balances the force
    assert load_accel(0.0, F, 1.0, 0.0, F_s, v_min) == 0.0  # no motion


@pytest.mark.parametrize("F", [10.5, -25.0])
def test_breaks_away_above_static_friction(F):
    f = karnopp(5e-5, F, F_s, v_min)
    assert f == pytest.approx(F_s if F > 0 else -F_s)
    assert load_accel(5e-5, F, 2.0, 0.0, F_s, v_min) == pytest.approx((F - f) / 2.0)


@pytest.mark.parametrize("v", [2e-4, 0.1, -0.05])
def test_slips_with_dynamic_friction_a_third_of_static(v):
    f = karnopp(v, 100.0, F_s, v_min)
    assert f == pytest.approx((F_s / 3.0) * (1 if v > 0 else -1))


def test_load_damping():
    assert load_accel(0.1, 50.0, 2.0, 150.0, F_s, v_min) == pytest.approx(
        (50.0 - 15.0 - F_s / 3) / 2.0
    )
