"""Residuals stored as measured - model where they are exactly that (layout 4,
rig.session.derived): the bytes saved, and every residual read back as the twin gave it (to the
stored widths' rounding where derived, bit for bit where stored)."""

from __future__ import annotations

import h5py
import numpy as np

from rig import session as S
from rig.session.derived import DERIVED

CAN = {"p_h": "Pa", "x_L": "m"}


def _twin(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = 1.0 + np.arange(n) * 1e-3
    counts = np.round(rng.normal(1e4, 300, n))
    v = counts * 100.0  # a CiA 404 INT32 in 0.001 bar: 100 Pa a count
    mv = 1e6 + 3e5 * np.sin(2 * np.pi * 200 * t) + rng.normal(0, 1, n)
    ok = np.ones(n, bool)
    ok[7] = False
    v[7] = np.nan
    return t, v, ok, mv


def _write(path, n=2000):
    t, v, ok, mv = _twin(n)
    w = S.SessionWriter(
        path,
        "twin",
        [{"settle_s": 1.0, "measure_s": 1.0}],
        CAN,
        model={"p_h": "Pa"},
        residual={"p_h": "Pa"},
        compact=False,
    )
    w.begin_step(0, t_s=t[0])
    w.write_block(0, "channels", "p_h", t, v, ok)
    w.write_block(0, "channels", "x_L", t, np.full(n, 0.01))
    r = np.where(ok, v - mv, np.nan)
    r[100] += 1.0  # not measured - model: stored as given
    tail = t[-1] + 1e-3 * np.arange(1, 11)  # stamps the step has no measured sample of
    mt = np.concatenate([t, tail])
    mvv = np.concatenate([mv, np.full(10, 2e6)])
    rr = np.concatenate([r, np.full(10, 123.0)])
    k = n // 2  # in two blocks, the model of each before its residual
    for sl in (slice(0, k), slice(k, None)):
        w.write_block(0, "model", "p_h", mt[sl], mvv[sl], np.isfinite(mvv[sl]))
        w.write_block(
            0,
            "residual",
            "p_h",
            mt[sl],
            rr[sl],
            (np.concatenate([ok, [True] * 10]) & np.isfinite(mvv))[sl],
        )
    w.end_step(0)
    return w.close(), mt, rr, mvv


def test_residuals_equal_to_measured_minus_model_are_derived_and_read_back(tmp_path):
    path, mt, rr, mvv = _write(tmp_path)
    with h5py.File(path, "r") as f:
        tw = f["steps/000/twin.can"][()]
        code = tw["residual.p_h:valid"]
    n = mt.size
    derived = code == DERIVED
    # all but the flagged sample, the one changed and the ten without a measured sample
    assert derived.sum() == n - 12 and not derived[[7, 100]].any() and not derived[-10:].any()
    assert (tw["residual.p_h"][derived] == 0).all()
    with S.open(path) as s:
        res = s.channel(0, "p_h", "residual")
        meas = s.channel(0, "p_h")
        model = s.channel(0, "p_h", "model")
    np.testing.assert_array_equal(res.t_s, mt)
    assert res.valid.tolist() == (np.isfinite(rr)).tolist()
    # derived: the stored measured value minus the stored model, exactly (float64)
    np.testing.assert_array_equal(
        res.value[derived], meas.value[derived[: meas.value.size]] - model.value[derived]
    )
    # and that is the twin's residual to the float32 rounding of the two stored values
    # (2^-24 relative of each: <= 0.06 Pa at 1 MPa, 0.0006 Pa of a 10^4-Pa measured value)
    tol = 2.0**-24 * (np.abs(mvv) + np.abs(meas.value[0])) * 2
    assert (np.abs(res.value[derived] - rr[derived]) <= tol[derived]).all()
    # stored: float32 of what was given
    stored = ~derived & np.isfinite(rr)
    np.testing.assert_array_equal(res.value[stored], rr[stored].astype(np.float32))
    assert np.isnan(res.value[7]) and not res.valid[7]


def test_derived_residuals_shrink_the_twin_table(tmp_path):
    path, *_ = _write(tmp_path, n=4000)
    with h5py.File(path, "r") as f:
        twin = f["steps/000/twin.can"].id.get_storage_size()
        rows = f["steps/000/twin.can"].shape[0]
    # measured here (2026-12-24): 5.4 bytes a row with the residual stored, 2.2 derived (time
    # and model; the derived column compresses to almost nothing): 3.0 leaves room for zlib
    assert twin / rows < 3.0, twin / rows


def test_a_residual_whose_measured_sample_is_lost_reads_invalid():
    from rig.session.derived import residual_values

    t = np.array([1.0, 2.0, 3.0])
    code = np.array([DERIVED, 1, DERIVED], np.uint8)
    v, ok = residual_values(
        t,
        np.array([0.0, 5.0, 0.0], np.float32),
        code,
        np.array([1.0, 1.0, 1.0], np.float32),
        (np.array([1.0]), np.array([4.0]), np.array([True])),
    )
    assert v[0] == 3.0 and v[1] == 5.0 and np.isnan(v[2])
    assert ok.tolist() == [True, True, False]
