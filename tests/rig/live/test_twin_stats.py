"""rig.live.twin_stats: the twin's pure functions (the rest are tested in test_twin.py)."""

from __future__ import annotations

import math

import numpy as np


def test_first_order_lag_is_lfilter_to_the_bit_and_has_the_lags_closed_form():
    """The flow meter's lag in the twin (no scipy.signal in its process): the same numbers as
    scipy's lfilter with the same initial condition, and a step's response 1 - a^(n+1)."""
    from scipy.signal import lfilter

    from rig.live.twin_stats import first_order_lag

    rng = np.random.default_rng(7)
    x = rng.normal(1e-5, 3e-6, 2000)
    for a, y0 in ((math.exp(-1e-3 / 0.1), 2e-5), (0.5, 0.0), (0.999, -1.0)):
        want, _ = lfilter([1 - a], [1, -a], x, zi=[a * y0])
        assert np.array_equal(first_order_lag(x, a, y0), want)
    a = math.exp(-1e-3 / 0.05)
    step = first_order_lag(np.ones(300), a, 0.0)
    # the closed form of a unit step from rest; 1e-12: rounding over 300 recursions
    assert np.allclose(step, 1.0 - a ** np.arange(1, 301), rtol=0, atol=1e-12)
