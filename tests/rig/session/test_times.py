"""Time stamps stored as ticks of their clock's period plus a rest (layout 5, rig.session.times):
every stamp read back is the one written, bit for bit, whatever it was (a SYNC slot, a jittered
receive time, a stamp near 0, -0.0, NaN, a huge one), and a grid clock's stamps take almost no
bytes."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from rig import session as S
from rig.session import times as T
from rig.session.columns import decoded_table

CHANNELS = {"p_h": "Pa", "x_L": "m", "flow": "m^3/s"}
_T = 1.0 / 1000.0  # the SYNC's period, as drivers/canopen/sync.py computes it


def _bits(x: np.ndarray) -> list[int]:
    return np.asarray(x, np.float64).view(np.int64).tolist()


def _stamps() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    k = np.arange(3000)
    return {
        # the virtual clock: t0 + k * T (drivers/canopen/sync.py), t0 an arbitrary start
        "grid": 12.345678901 + k * _T,
        # a real bus: the slot plus a receive jitter of tens of microseconds
        "jitter": 1234.5 + k * _T + rng.normal(0, 3e-5, k.size),
        # near 0 and around half a tick (where the rounding to a tick turns), and the odd ones
        "odd": np.array(
            [0.0, -0.0, 1e-300, 5e-324, 4e-4, 6e-4, 1e-3, -7e-4, np.nan, np.inf, -np.inf]
            + [2.0**60, -(2.0**60), 1e18 + 0.5, 1 / 3, 0.0005, 0.0015, 0.0025]
        ),
    }


@pytest.mark.parametrize("kind", ["grid", "jitter", "odd"])
@pytest.mark.parametrize("tick_s", [_T, 1.0 / 15.0, 1.0 / 3.0])
def test_encode_decode_gives_every_stamp_back_bit_for_bit(kind, tick_s):
    t = _stamps()[kind]
    ticks, rest = T.encode(t, tick_s)
    assert ticks.dtype == np.int64 and rest.dtype == np.float64
    assert _bits(T.decode(ticks, rest, tick_s)) == _bits(t)


def test_grid_stamps_are_ticks_and_a_few_rests_jittered_ones_stay_whole():
    st = _stamps()
    ticks, rest = T.encode(st["grid"], _T)
    assert (np.diff(ticks) == 1).all()  # one tick a row
    # the rest is t0's place between two ticks and float64's rounding of k x T: a few values
    assert np.unique(rest).size <= T.GRID_RESTS, np.unique(rest).size
    ticks, rest = T.encode(st["jitter"], _T)
    assert (ticks == 0).all() and _bits(rest) == _bits(st["jitter"])


def _session(tmp_path, t_can, t_flow, step=(1.0, 2.0), **kw):
    w = S.SessionWriter(
        tmp_path,
        "times",
        [{"settle_s": step[0], "measure_s": step[1]}],
        CHANNELS,
        model={"p_h": "Pa"},
        residual={"p_h": "Pa"},
        compact=False,
        **kw,
    )
    rng = np.random.default_rng(1)
    p = np.round(rng.normal(1e6, 1e3, t_can.size))
    w.begin_step(0, t_s=float(t_can[0]))
    half = t_can.size // 2
    for sl in (slice(0, half), slice(half, None)):
        w.write_block(0, "channels", "p_h", t_can[sl], p[sl])
        w.write_block(0, "channels", "x_L", t_can[sl], np.full(t_can[sl].size, 1e-3))
        w.write_block(0, "model", "p_h", t_can[sl], p[sl] + 10.0)
        w.write_block(0, "residual", "p_h", t_can[sl], -np.full(t_can[sl].size, 10.0))
    w.write_block(0, "channels", "flow", t_flow, np.ones(t_flow.size))
    w.end_step(0)
    return w.close()


@pytest.mark.parametrize("kind", ["grid", "jitter"])
def test_a_session_gives_its_stamps_back_bit_for_bit(tmp_path, kind):
    st = _stamps()
    t_can = st[kind]
    t_flow = np.concatenate([st["odd"][:8], 20.0 + np.arange(40) / 15.0 + 1e-4])
    path = _session(tmp_path, t_can, t_flow)
    with h5py.File(path, "r") as f:
        ds = f["steps/000/channels.can"]
        assert ds.dtype[T.TICK] == np.int64 and ds.dtype[T.REST] == np.float64
        assert "time" not in ds.dtype.names and f.attrs["layout_version"] == 5
        assert json.loads(f.attrs[T.TICKS_ATTR])["channels.can"] == _T
        tables = {n: decoded_table(f[f"steps/000/{n}"]) for n in ("channels.can", "twin.can")}
        flow_table = decoded_table(f["steps/000/channels.flow"])
    with S.open(path) as s:
        s.check()
        chans = [s.channel(0, "p_h"), s.channel(0, "x_L"), s.channel(0, "p_h", "model")]
        flow = s.channel(0, "flow")
        res = s.channel(0, "p_h", "residual")
    for c in chans:
        assert _bits(c.t_s) == _bits(t_can)
    assert _bits(flow.t_s) == _bits(t_flow)
    assert _bits(tables["channels.can"]["time"]) == _bits(t_can)
    assert _bits(tables["twin.can"]["time"]) == _bits(t_can)
    assert _bits(flow_table["time"]) == _bits(t_flow)
    assert res.valid.all() and (res.value == -10.0).all()  # derived: measured - model


def test_grid_stamps_take_almost_no_bytes(tmp_path):
    """The table as stored against the same rows with float64 stamps (layouts 3-4), written with
    the same filters: a sweep_200Hz step's (0.9 s, the SYNC's slots from the start it had in a
    --fast run), ~1.4 bytes a row after deflate as float64 seconds."""
    t = 10.151 + np.arange(900) * _T
    path = _session(tmp_path, t, 20.0 + np.arange(13) / 15.0, step=(0.4, 0.5))
    with h5py.File(path, "r") as f:
        ds = f["steps/000/channels.can"]
        rows, new = ds[()], ds.id.get_storage_size()
        chunk = ds.chunks
    rest = [n for n in rows.dtype.names if not T.is_time_field(n)]
    old_rows = np.zeros(rows.shape, [("time", "<f8")] + [(n, rows.dtype[n]) for n in rest])
    old_rows["time"] = t
    for n in rest:
        old_rows[n] = rows[n]
    with h5py.File(tmp_path / "old.h5", "w") as f:
        kw = {"shuffle": True, "compression": "gzip", "compression_opts": 4, "fletcher32": True}
        d = f.create_dataset("t", data=old_rows, chunks=chunk, maxshape=(None,), **kw)
        old = d.id.get_storage_size()
    # measured here (2026-12-25): 0.84 bytes a row fewer (3263 -> 2505 bytes); a sweep_200Hz
    # run's tables: 0.88. 0.5 leaves room for zlib's versions
    assert old - new > 0.5 * t.size, (old, new, t.size)


def test_a_table_without_its_period_is_one_clear_error(tmp_path):
    t = _stamps()["grid"][:100]
    path = _session(tmp_path, t, 20.0 + np.arange(4) / 15.0)
    with h5py.File(path, "r+") as f:
        f.attrs[T.TICKS_ATTR] = json.dumps({"channels.flow": 1 / 15})
    with S.open(path) as s, pytest.raises(S.SessionFileError, match="time_tick_s"):
        s.channel(0, "p_h")
