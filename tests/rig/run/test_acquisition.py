"""rig/run/acquisition.py: a channel's sample interval from its blocks."""

from __future__ import annotations

import numpy as np
import pytest

from rig.run.acquisition import _median_diff


@pytest.mark.parametrize("n", [3, 4, 5, 20, 21, 250])
def test_median_diff_is_numpys_median_of_the_diffs(n):
    """Odd and even counts of intervals, a gap inside the block, irregular stamps: the same
    number as np.median(np.diff(t)), exactly (the same two middle values, averaged alike)."""
    rng = np.random.default_rng(n)
    t = np.cumsum(rng.uniform(0.5e-3, 1.5e-3, n)) + 1234.5
    t[n // 2 :] += 0.3  # a stall of the SYNC inside the block
    assert _median_diff(t) == float(np.median(np.diff(t)))
