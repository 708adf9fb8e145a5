"""The flow from the piston's displacement (rig/run/flow.py), shared by the runner and the twin."""

import math

import numpy as np
import pytest

from rig.run.flow import flow_from_displacement


def test_flow_is_area_times_displacement_rate_over_whole_cycles():
    # 0.1 m/s plus a ripple at the pump frequency: over whole cycles the ripple averages out
    t = np.linspace(0, 1, 1001)
    x = 0.1 * t + 1e-3 * np.sin(2 * math.pi * 200 * t)
    A = 2e-4
    q, n = flow_from_displacement(t, x, 0.2, 0.7, 200.0, A)
    assert n == 100 and q == pytest.approx(A * 0.1, rel=1e-9)


def test_flow_from_a_window_the_samples_only_partly_cover_uses_what_is_there():
    t = np.linspace(0, 1, 1001)
    q, n = flow_from_displacement(t, 0.05 * t, 0.5, 1.5, 200.0, 1e-4)
    assert q == pytest.approx(5e-6, rel=1e-9) and n == 100  # 0.5 .. 1.0 s: 100 cycles
    assert math.isnan(flow_from_displacement(t[:1], t[:1], 0, 1, 200.0, 1e-4)[0])
