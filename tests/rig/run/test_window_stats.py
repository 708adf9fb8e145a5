"""Statistics over the time samples cover (rig/run/window_stats.py): even spacing gives the plain
mean and deviation; a burst of samples crowded into one instant (SYNCs caught up after a stall)
counts as one instant; a gap is not given to the sample before it."""

from __future__ import annotations

import math

import numpy as np

from rig.run import plausibility as pl
from rig.run.commissioning import Tolerances
from rig.run.window_stats import GAP_FACTOR, coverage, time_weights, weighted_mean_std

F = 200.0  # the pump's frequency [Hz]
V = 0.066  # the piston's mean speed [m/s]
A = 0.085  # its ripple at F [m/s], as in the probe that CI refused at load


def test_evenly_spaced_samples_give_the_plain_mean_and_deviation():
    t = np.arange(0.0, 0.3, 1e-3)
    v = np.sin(2 * math.pi * F * t) + 0.3 * t
    m, sd = weighted_mean_std(t, v)
    # (float spacing of arange: the weights equal to ~1e-16 relative)
    assert math.isclose(m, float(np.mean(v)), rel_tol=1e-9, abs_tol=1e-12)
    assert math.isclose(sd, float(np.std(v)), rel_tol=1e-9)


def test_a_burst_at_one_instant_counts_as_that_instant():
    t = np.arange(0.0, 0.1, 1e-3)
    v = np.arange(t.size, dtype=float)
    # 40 copies of sample 90 crowded 6 us apart after it (a caught-up SYNC burst)
    tb = np.concatenate([t[:91], t[90] + 6e-6 * np.arange(1, 41), t[91:]])
    vb = np.concatenate([v[:91], np.full(40, v[90]), v[91:]])
    assert math.isclose(weighted_mean_std(tb, vb)[0], float(np.mean(v)), rel_tol=1e-3)
    assert not math.isclose(float(np.mean(vb)), float(np.mean(v)), rel_tol=1e-2)  # plain: off


def test_a_gap_weighs_its_first_sample_at_most_the_gap_factor():
    t = np.concatenate([np.arange(0.0, 0.01, 1e-3), 0.06 + np.arange(0.0, 0.01, 1e-3)])
    w = time_weights(t)
    assert math.isclose(w[9], GAP_FACTOR * 1e-3, rel_tol=1e-9)  # the 51 ms gap after it
    assert np.allclose(np.delete(w, 9), 1e-3)
    assert time_weights(np.array([1.0])).tolist() == [1.0]
    assert time_weights(np.zeros(3)).tolist() == [1.0, 1.0, 1.0]  # all at one instant
    assert all(math.isnan(x) for x in weighted_mean_std(np.empty(0), np.empty(0)))


def _crowded_window() -> tuple[dict[str, pl.Window], float, float]:
    """A step's window sampled at 1 kHz with a 50 ms stall caught up as 50 samples 6 us apart,
    at the ripple's crest (x_L and v_L of one piston: x = V t + A sin(wt)/w)."""
    w = 2 * math.pi * F
    t_even = np.arange(0.0, 0.3, 1e-3)
    keep = (t_even < 0.0275) | (t_even > 0.0805)
    t_burst = 0.0775 + 6e-6 * np.arange(50)  # phase: 200 Hz x 0.0775 s = 15.5 cycles
    t_burst += 0.08 - 0.0775  # on the crest, cos(wt) = 1 (16 cycles)
    t = np.sort(np.concatenate([t_even[keep], t_burst]))
    x = V * t + A * np.sin(w * t) / w
    v = V + A * np.cos(w * t)
    ok = np.ones(t.size, bool)
    return {"x_L": (t, x, ok), "v_L": (t, v, ok)}, 0.0, 0.3


def test_the_velocity_check_is_not_moved_by_a_caught_up_burst():
    win, t0, t1 = _crowded_window()
    drive = pl.StepDrive(F, 2.0, 1.0, 0.8)
    (c,) = [
        c for c in pl.step_checks(win, t0, t1, drive, 1.9e-4, Tolerances()) if c.name == "velocity"
    ]
    assert c.ok, c.detail
    t, v, _ = win["v_L"]
    plain = float(np.mean(v))
    assert abs(plain - V) > 3 * c.tolerance  # what a plain sample mean would have judged


def test_bursts_filling_most_intervals_leave_the_regular_ones_whole():
    """Two thirds of the intervals in bursts (as at load 9): the 1 ms ones still count whole."""
    regular = np.arange(0.0, 0.1, 1e-3)
    bursts = np.concatenate([k * 1e-2 + 1e-4 + 2e-5 * np.arange(20) for k in range(10)])
    t = np.sort(np.concatenate([regular, bursts]))
    w = time_weights(t)
    assert math.isclose(w.sum(), 0.1 - 1e-3 + w[-1], rel_tol=1e-6)  # the span, none cut


def test_coverage_of_a_full_schedule_a_burst_and_nothing():
    t = np.arange(0.0, 0.3, 1e-3)
    assert math.isclose(coverage(t, 0.0, 0.3, 1e-3), 1.0)
    burst = 0.215 + 6e-6 * np.arange(88)  # all of a window's samples in 0.5 ms (seen at load 16)
    got = coverage(burst, 0.0, 0.3, 1e-3)
    assert got < 0.02 and math.isclose(
        got, (burst[-1] - burst[0] + 2 * 1.5e-3) / 0.3
    )  # span, two ends
    assert coverage(np.empty(0), 0.0, 0.3, 1e-3) == 0.0
    half = t[t < 0.15]
    assert math.isclose(coverage(half, 0.0, 0.3, 1e-3), (0.15 + 0.5e-3) / 0.3, rel_tol=1e-3)


def test_a_step_window_in_one_burst_is_not_judged_and_names_its_channel():
    win, t0, t1 = _crowded_window()
    tol = Tolerances()
    assert pl.thin_channel(win, t0, t1, tol) is None  # 50 ms missing of 300: judged
    t, x, ok = win["x_L"]
    keep = (t > 0.2) & (t < 0.2005)
    win["x_L"] = (t[keep], x[keep], ok[keep])
    thin = pl.thin_channel(win, t0, t1, tol)
    assert thin is not None and thin[0] == "x_L" and thin[1] < 0.05
    assert pl.step_checks(win, t0, t1, pl.StepDrive(F, 2.0, 1.0, 0.8), 1.9e-4, tol) == []
