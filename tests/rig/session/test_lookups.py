"""The reader's lookups the report and the fit share: a step's measure window (the runner's
record, or derived from the step's end in older sessions) and a channel's series in it."""

from __future__ import annotations

import numpy as np
import pytest

from rig import session as S

STEPS = [{"frequency_hz": 10.0, "settle_s": 1.0, "measure_s": 2.0}] * 3
RESULTS = {"measure_start_s": "s", "measure_end_s": "s"}


def _t(step: int) -> np.ndarray:
    return step * 3.0 + np.arange(300) / 100.0  # 100 Hz, 3 s a step


def _write(tmp_path):
    """Step 0 records its window [0.995, 3.055] (past its own samples: its neighbour's first
    ones are in it); step 1 records none (ended at 6.0); step 2 never ends (the file is closed
    while it runs: no end time)."""
    w = S.SessionWriter(
        tmp_path, "lookups", STEPS, {"p_h": "Pa"}, results=RESULTS, dtypes={"p_h": "f8"}
    )
    for i in range(3):
        w.begin_step(i, t_s=3.0 * i)
        t = _t(i)
        valid = np.ones(t.size, bool)
        valid[::7] = False
        w.write_block(i, "channels", "p_h", t, 2.0 * t, valid)
        if i == 0:
            w.end_step(0, results={"measure_start_s": 0.995, "measure_end_s": 3.055}, t_s=3.0)
        elif i == 1:
            w.end_step(1, t_s=6.0)
    return w.close("aborted", "test")


def test_measure_window_recorded_derived_and_without_an_end(tmp_path):
    with S.open(_write(tmp_path)) as s:
        assert s.measure_window(0) == S.MeasureWindow(0.995, 3.055, True)
        assert s.measure_window(1) == S.MeasureWindow(4.0, 6.0, False)  # measure_s before t_end
        w2 = s.measure_window(2)  # its last sample, 8.99
        assert not w2.recorded and w2.t1_s == pytest.approx(8.99) and w2.t0_s == pytest.approx(6.99)
        with pytest.raises(IndexError):
            s.measure_window(3)


def test_series_in_the_window_with_units_and_validity(tmp_path):
    with S.open(_write(tmp_path)) as s:
        c = s.series(0, "p_h")
        t = _t(0)
        sel = (t >= 0.995) & (t <= 3.055)
        assert c.channel == "p_h" and c.units == "Pa"
        np.testing.assert_array_equal(c.t_s, t[sel])
        np.testing.assert_array_equal(c.value, 2.0 * t[sel])
        np.testing.assert_array_equal(c.valid, (np.arange(300) % 7 != 0)[sel])

        near = s.series(0, "p_h", around=1)  # step 1's first samples, 3.00 .. 3.05
        np.testing.assert_allclose(near.t_s[-6:], 3.0 + np.arange(6) / 100.0)
        assert near.t_s.size == c.t_s.size + 6 and np.all(np.diff(near.t_s) > 0)

        whole = s.series(1, "p_h", window=False)
        np.testing.assert_array_equal(whole.t_s, _t(1))
        part = s.series(1, "p_h", window=(4.5, 4.6))
        np.testing.assert_allclose(part.t_s, 4.5 + np.arange(11) / 100.0)
        derived = s.series(1, "p_h")
        assert derived.t_s[0] >= 4.0 and derived.t_s[-1] <= 6.0 and derived.t_s.size == 200
        with pytest.raises(KeyError):
            s.series(0, "q")
