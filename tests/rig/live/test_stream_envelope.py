"""The rerun stream's rate (rig/live/stream_envelope.py): the min/max envelope is a true min/max
of the raw samples (a spike is never hidden), does not depend on how the samples came in blocks,
and `--rerun-rate` values are checked."""

from __future__ import annotations

import numpy as np
import pytest

from rig.live.stream_envelope import (
    DEFAULT_RATE_HZ,
    MAX_RATE_HZ,
    MIN_RATE_HZ,
    Envelope,
    envelope,
    parse_rate,
)


def raw(n: int = 5000, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """5 s at 1 kHz of a 200 Hz pressure-like wave with noise, and one spike."""
    rng = np.random.default_rng(seed)
    t = 0.1 + np.arange(n) * 1e-3
    v = 4e5 + 3e5 * np.sin(2 * np.pi * 200 * t) + rng.normal(0, 1e4, n)
    return t, v


def per_bin(t: np.ndarray, v: np.ndarray, bin_s: float) -> dict[int, tuple[float, float]]:
    k = np.floor(t / bin_s).astype(int)
    return {int(b): (float(v[k == b].min()), float(v[k == b].max())) for b in np.unique(k)}


def test_the_envelope_is_the_raw_blocks_min_and_max_spike_included():
    t, v = raw()
    spike = 2345
    v[spike] = 3.9e6  # one sample, 1 ms wide, 10x the wave: a trip-worthy spike
    v[spike + 1000] = -2e6  # and a dip
    bin_s = 1 / DEFAULT_RATE_HZ
    te, ve = envelope(t, v, bin_s)
    assert per_bin(te, ve, bin_s) == per_bin(t, v, bin_s)  # every bin: the same min and max
    # the spike and the dip: there, at their own times
    assert ve.max() == 3.9e6 and te[np.argmax(ve)] == t[spike]
    assert ve.min() == -2e6 and te[np.argmin(ve)] == t[spike + 1000]
    # each point a real sample, in time order, at most two a bin
    idx = np.searchsorted(t, te)
    np.testing.assert_array_equal(t[idx], te)
    np.testing.assert_array_equal(v[idx], ve)
    assert np.all(np.diff(te) > 0)
    n_bins = len(per_bin(t, v, bin_s))
    assert n_bins < te.size <= 2 * n_bins
    # at most 2 x rate points a second (+ a part-filled bin at either end)
    assert te.size <= 2 * (DEFAULT_RATE_HZ * (t[-1] - t[0]) + 2)
    # a decimation (every 40th sample) would have hidden the spike: the test can tell them apart
    assert v[::40].max() < 1e6


def test_blocks_and_batches_do_not_change_the_envelope():
    t, v = raw(seed=2)
    bin_s = 0.04
    whole = envelope(t, v, bin_s)
    rng = np.random.default_rng(3)
    cuts = np.sort(rng.choice(np.arange(1, t.size), size=60, replace=False))
    env = Envelope(bin_s)
    parts = [env.push(a, b) for a, b in zip(np.split(t, cuts), np.split(v, cuts))]
    assert env.held > 0  # the newest bin waits for what comes after it
    parts.append(env.flush())
    assert env.held == 0
    np.testing.assert_array_equal(np.concatenate([p[0] for p in parts]), whole[0])
    np.testing.assert_array_equal(np.concatenate([p[1] for p in parts]), whole[1])


def test_a_slow_channel_keeps_its_samples_and_late_samples_are_not_lost():
    t = np.arange(0.0, 2.0, 1 / 15)  # the flow meter: 15 Hz, under one sample a bin
    v = np.cos(t)
    te, ve = envelope(t, v, 1 / DEFAULT_RATE_HZ)
    np.testing.assert_array_equal(te, t)
    np.testing.assert_array_equal(ve, v)
    env = Envelope(0.1)
    a = env.push(np.array([1.0, 1.01, 1.25]), np.array([1.0, 5.0, 2.0]))
    late = env.push(np.array([0.5, 1.3]), np.array([-7.0, 0.0]))  # an older sample, then newer
    rest = env.flush()
    got = np.concatenate([a[1], late[1], rest[1]])
    assert sorted(got) == [-7.0, 0.0, 1.0, 2.0, 5.0]  # none lost, none twice


def test_rates_full_or_in_range():
    assert parse_rate("full") is None and parse_rate(" FULL ") is None
    assert parse_rate("25") == 25.0 and parse_rate("2.5") == 2.5
    assert parse_rate(str(MIN_RATE_HZ)) == MIN_RATE_HZ and parse_rate("1000") == MAX_RATE_HZ
    for bad in ("0", "-5", "1001", "nan", "inf", "fast", ""):
        with pytest.raises(ValueError, match="'full' or a rate in Hz from 1 to 1000"):
            parse_rate(bad)
    with pytest.raises(ValueError, match="bin_s"):
        Envelope(0.0)
