"""The sensors' counts stored as counts (layout 4, rig.session.counts): every value read back is
the driver's, bit for bit, whatever it was (on the grid, NaN, +-inf, off the grid), and the
counts take fewer bytes than the float32 values did."""

from __future__ import annotations

import json
import math

import h5py
import numpy as np
import pytest

from rig import session as S
from rig.session import counts as C

# a CiA 404 INT32 in 0.001 bar (10**-3 x 1e5 Pa, as drivers/canopen/sensors.py computes the
# factor) with a rig-file calibration; a position step of 1000 nm; an INT16 monitor
K_P = 10.0**-3 * 1e5 * 1.0013
O_P = -12.5
K_X = 1000 * 1e-9 * 1.0
QUANTA = {"p_h": (K_P, O_P), "x_L": (K_X, 0.0)}
CHANNELS = {"p_h": "Pa", "x_L": "m", "i_coil": "A"}


def _driver(counts: np.ndarray, k: float, o: float) -> np.ndarray:
    """What the driver gives: `x * self._k + self._o` per sample, Python floats."""
    return np.array([int(x) * k + o for x in counts], np.float64)


def _session(tmp_path, n=3000, quanta=QUANTA, i_noise=0.1):
    rng = np.random.default_rng(1)
    t = np.arange(n) * 1e-3
    cp = np.round(1e4 + 3000 * np.sin(2 * np.pi * 200 * t) + rng.normal(0, 3, n)).astype(int)
    cx = np.round(20000 + 5000 * np.sin(2 * np.pi * 200 * t + 1)).astype(int)
    p, x = _driver(cp, K_P, O_P), _driver(cx, K_X, 0.0)
    ok = np.ones(n, bool)
    p[5], ok[5] = np.nan, False  # a status != 0
    p[6] = math.inf  # over range, as decode gives it
    p[7] = -math.inf
    p[8] = 1234.5678  # off the grid (the sensor re-commissioned with another scale, say)
    i = rng.normal(3.0, i_noise, n).astype(np.float32).astype(np.float64)
    w = S.SessionWriter(
        tmp_path,
        "counts",
        [{"settle_s": 1.0, "measure_s": 2.0}],
        CHANNELS,
        quanta=quanta,
        compact=False,
    )
    w.begin_step(0, t_s=0.0)
    for sl in (slice(0, 1000), slice(1000, None)):
        w.write_block(0, "channels", "p_h", t[sl], p[sl], ok[sl])
        w.write_block(0, "channels", "x_L", t[sl], x[sl])
        w.write_block(0, "channels", "i_coil", t[sl], i[sl])
    w.end_step(0)
    return w.close(), t, p, x, i, ok


def test_counts_read_back_bit_for_bit(tmp_path):
    path, t, p, x, i, ok = _session(tmp_path)
    with h5py.File(path, "r") as f:
        ds = f["steps/000/channels.can"]
        assert ds.dtype["p_h"] == np.int32 and ds.dtype["x_L"] == np.int32
        assert ds.dtype["i_coil"] == np.float32  # no quantum given: float32 as before
        q = C.quanta_of(f.attrs["quanta"])
        assert q == {"p_h": (K_P, O_P), "x_L": (K_X, 0.0)}
        rows = ds[()]
        assert (rows["p_h"][5:9] == C.MISSING).all() and rows["p_h:exact"][8] == 1234.5678
        assert (rows["p_h:exact"][9:] == 0).all() and (rows["x_L"] != C.MISSING).all()
    with S.open(path) as s:
        ph, xl = s.channel(0, "p_h"), s.channel(0, "x_L")
        assert s.channels["channels"] == CHANNELS and s.steps[0].n_samples == 3 * t.size
    assert ph.value.view(np.int64).tolist() == p.view(np.int64).tolist()  # NaN, infs too
    assert xl.value.view(np.int64).tolist() == x.view(np.int64).tolist()
    assert ph.valid.tolist() == ok.tolist()
    np.testing.assert_array_equal(ph.t_s, t)


def test_counts_take_fewer_bytes_than_float32(tmp_path):
    a, *_ = _session(tmp_path / "counts", i_noise=0.0)  # i_coil constant: the others count
    b, *_ = _session(tmp_path / "floats", quanta=None, i_noise=0.0)
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        na = fa["steps/000/channels.can"].id.get_storage_size()
        nb = fb["steps/000/channels.can"].id.get_storage_size()
    # measured here (2026-12-24): 0.77 of the float32 table's bytes (the time and the float
    # i_coil column are in both); 0.85 leaves room for zlib's versions
    assert na < 0.85 * nb, (na, nb)


@pytest.mark.parametrize("q", [(0.0, 0.0), (math.nan, 0.0), (1.0, math.inf)])
def test_a_bad_quantum_is_refused(tmp_path, q):
    with pytest.raises(ValueError, match="quanta"):
        S.SessionWriter(tmp_path, "bad", [{}], {"p_h": "Pa"}, quanta={"p_h": q})


def test_encode_keeps_what_does_not_fit_int32():
    v = np.array([3.0 * 2**31, -(2.0**31) * 3.0, 5.0, 2.0**31 - 1.0])
    c, ex = C.encode(v, 1.0, 0.0)
    assert c.tolist() == [C.MISSING, C.MISSING, 5, 2**31 - 1]
    assert C.values(c, ex, 1.0, 0.0).tolist() == v.tolist()


def test_a_layout_3_session_reads_as_before(tmp_path):
    """Layout 3 (every value float32, every residual stored, no /types, no quanta): the same
    tables without the column kinds layout 4 added; made by hand in that layout."""
    from rig.session.layout import _EVENT_DT, _STATE_DT

    path = tmp_path / "v3.h5"
    t = 1.0 + np.arange(6) * 1e-3
    meas = np.array([1e5, 2e5, np.nan, 4e5, 5e5, 6e5], np.float32)
    with h5py.File(path, "w") as f:
        f.attrs.update(
            {
                "layout": "meha-rig session",
                "layout_version": 3,
                "protocol": "v3",
                "started": "2026-12-16T00:00:00.000Z",
                "n_steps": 1,
                "channels": '{"channels": {"p_h": "Pa"}, "model": {"p_h": "Pa"}, '
                '"residual": {"p_h": "Pa"}}',
                "results": "{}",
            }
        )
        st = np.zeros(1, _STATE_DT)
        st["status"], st["steps_done"] = b"completed", 1
        f["state"] = st
        f["summary"] = np.zeros(0, [("index", "i4"), ("status", "S16")])
        f["events"] = np.zeros(0, _EVENT_DT)
        f.create_group("meta")["protocol.yaml"] = "name: v3\n"
        g = f.create_group("steps/000")
        c = np.zeros(6, [("time", "<f8"), ("p_h", "<f4"), ("p_h:valid", "u1")])
        c["time"], c["p_h"], c["p_h:valid"] = t, meas, [1, 1, 0, 1, 1, 255]
        g.create_dataset("channels.can", data=c, shuffle=True, compression="gzip")
        tw = np.zeros(
            6,
            [("time", "<f8"), ("model.p_h", "<f4"), ("residual.p_h", "<f4")]
            + [("model.p_h:valid", "u1"), ("residual.p_h:valid", "u1")],
        )
        tw["time"], tw["model.p_h"], tw["residual.p_h"] = t, 1.5e5, meas - 1.5e5
        tw["model.p_h:valid"], tw["residual.p_h:valid"] = 1, [1, 1, 0, 1, 1, 1]
        g.create_dataset("twin.can", data=tw, shuffle=True, compression="gzip")
    with S.open(path) as s:
        s.check()
        assert s.layout_version == 3 and s.steps[0].n_samples == 5  # the 255 row not written
        ch, res = s.channel(0, "p_h"), s.channel(0, "p_h", "residual")
    np.testing.assert_array_equal(ch.value, meas[:5].astype(np.float64))
    assert ch.valid.tolist() == [True, True, False, True, True]
    np.testing.assert_array_equal(res.value, (meas - np.float32(1.5e5)).astype(np.float64))
    assert res.valid.tolist() == [True, True, False, True, True, True]


def test_model_step_is_a_power_of_two_at_most_a_64th_of_the_count():
    assert C.model_step(100.0) == 1.0  # 100/64 = 1.5625: the power of two below it
    assert C.model_step(1e-6) == 2.0**-26  # 1e-6/64 = 1.56e-8, the power of two below it
    for k in (K_P, K_X, 1.9073486328125e-05, -0.0001):
        s = C.model_step(k)
        assert s <= abs(k) / 64 < 2 * s and math.log2(s) == round(math.log2(s))
    v = np.array([0.2, 0.8, -0.8, math.nan, math.inf, 1e6 + 0.3])
    assert C.to_step(v, 0.5)[:3].tolist() == [0.0, 1.0, -1.0]
    assert math.isnan(C.to_step(v, 0.5)[3]) and C.to_step(v, 0.5)[4] == math.inf


def _modelled(tmp_path, quanta):
    """A step's p_h and its twin model (a smooth wave, float64 as the twin computes it)."""
    t = np.arange(4000) * 1e-3
    model = 1e6 + 3e5 * np.sin(2 * np.pi * 200 * t) + 1e3 * np.sin(2 * np.pi * 7 * t)
    meas = _driver(np.round((model - O_P) / K_P).astype(int), K_P, O_P)
    w = S.SessionWriter(
        tmp_path,
        "modelled",
        [{"settle_s": 1.0, "measure_s": 3.0}],
        {"p_h": "Pa"},
        model={"p_h": "Pa"},
        residual={"p_h": "Pa"},
        quanta=quanta,
        compact=False,
    )
    w.begin_step(0, t_s=0.0)
    w.write_block(0, "channels", "p_h", t, meas)
    w.write_block(0, "model", "p_h", t, model)
    w.write_block(0, "residual", "p_h", t, meas - model)
    w.end_step(0)
    return w.close(), model, meas


def test_a_counted_channels_model_is_stored_to_its_step(tmp_path):
    a, model, meas = _modelled(tmp_path / "step", {"p_h": (K_P, O_P)})
    b, *_ = _modelled(tmp_path / "full", None)  # no counts: the model's float32 as computed
    step = C.model_step(K_P)
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        assert json.loads(fa.attrs[C.MODEL_STEP_ATTR]) == {"p_h": step}
        assert C.MODEL_STEP_ATTR not in fb.attrs
        stored = fa["steps/000/twin.can"]["model.p_h"].astype(np.float64)
        na = fa["steps/000/twin.can"].id.get_storage_size()
        nb = fb["steps/000/twin.can"].id.get_storage_size()
    assert np.all(np.mod(stored, step) == 0)  # multiples of the step, exactly
    # to half a step, plus float32's rounding (2^-24 of 1.3 MPa: 0.08 Pa)
    assert np.max(np.abs(stored - model)) <= step / 2 + 1.3e6 * 2.0**-24
    with S.open(a) as s:
        res = s.channel(0, "p_h", kind="residual")
        got = s.channel(0, "p_h", kind="model")
    np.testing.assert_array_equal(got.value, stored)
    # the derived residual: measured (exact, counted) minus the stored model
    np.testing.assert_array_equal(res.value, meas - stored)
    # the twin's table: 0.92 of the full float32's bytes measured here (2026-12-25: a 1 Pa step
    # zeroes 4 of the mantissa's bits at 1 MPa; the rig's eight channels gained 0.79); 0.97
    # leaves room for zlib's versions
    assert na < 0.97 * nb, (na, nb)
