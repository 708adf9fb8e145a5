"""`rig trend`'s baseline weighs each session's estimate by its uncertainty (issue 28)."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from rig.offline.trend_band import SessionFit, SessionRecord, make_baseline, weighted_mean


def _fit(v: float, se: float) -> SessionFit:
    rec = SessionRecord("s.h5", dt.datetime.now(dt.timezone.utc), "p", "completed", (), 1000.0)
    return SessionFit(rec, {"K": v}, {"K": se}, {"K": "A/V"}, 0.0, True, 1, None)  # type: ignore[arg-type]


def test_the_inverse_variance_mean():
    # se 0.01 against 0.03: weights 9 : 1
    assert weighted_mean(np.array([0.80, 0.90]), np.array([0.01, 0.03])) == pytest.approx(
        (9 * 0.80 + 0.90) / 10
    )
    # a session without a standard error: the plain mean, as before
    assert weighted_mean(np.array([0.80, 0.90]), np.array([0.01, np.nan])) == pytest.approx(0.85)


def test_the_baseline_mean_leans_to_the_better_known_session():
    b = make_baseline([_fit(0.80, 0.01), _fit(0.90, 0.03), _fit(0.81, 0.01)], ["K"], "first 3")
    assert b.params["K"].mean == pytest.approx((9 * 0.80 + 0.90 + 9 * 0.81) / 19)
    assert b.params["K"].mean < np.mean([0.80, 0.90, 0.81]) - 0.01  # not the plain mean
