"""The report's reading of a step's tables at once (`report_sessions.step_series`): every series
the reader gives channel by channel, bit for bit (counted channels, derived residuals, stamps as
ticks), with each table's stamps decoded once rather than once per channel."""

from __future__ import annotations

import numpy as np

from rig import session as S
from rig.offline.report_sessions import step_series
from rig.session import columns

QUANTA = {"p_h": (10.0**-3 * 1e5 * 1.0013, -12.5)}  # a CiA 404 INT32 in 0.001 bar, calibrated
CHANNELS = {"p_h": "Pa", "x_L": "m", "flow": "m^3/s"}


def _session(tmp_path):
    rng = np.random.default_rng(7)
    n = 2000
    t = 3.25 + np.arange(n) * 1e-3 + rng.normal(0, 2e-5, n)  # a jittered bus: stamps not a grid
    counts = np.round(1e4 + 3000 * np.sin(2 * np.pi * 200 * t) + rng.normal(0, 3, n))
    k, o = QUANTA["p_h"]
    p = np.array([int(c) * k + o for c in counts], np.float64)  # as the driver gives them
    ok = np.ones(n, bool)
    p[11], ok[11] = np.nan, False
    t_flow = 3.25 + np.arange(30) / 15.0
    w = S.SessionWriter(
        tmp_path,
        "reading",
        [{"settle_s": 1.0, "measure_s": 2.0}],
        CHANNELS,
        model={"p_h": "Pa"},
        residual={"p_h": "Pa"},
        quanta=QUANTA,
        compact=False,
    )
    w.begin_step(0, t_s=float(t[0]))
    for sl in (slice(0, n // 2), slice(n // 2, None)):
        w.write_block(0, "channels", "p_h", t[sl], p[sl], ok[sl])
        w.write_block(0, "channels", "x_L", t[sl], 1e-3 + 1e-6 * np.sin(t[sl]))
        w.write_block(0, "model", "p_h", t[sl], p[sl] + 10.0)
        w.write_block(0, "residual", "p_h", t[sl], -np.full(t[sl].size, 10.0))
    w.write_block(0, "channels", "flow", t_flow, np.linspace(1e-6, 2e-6, t_flow.size))
    w.end_step(0)
    return w.close()


def _bits(x: np.ndarray) -> list[int]:
    return np.asarray(x, np.float64).view(np.int64).tolist()


def test_a_step_read_at_once_is_the_readers_channels_bit_for_bit(tmp_path):
    with S.open(_session(tmp_path)) as s:
        got = step_series(s, 0)
        n = 0
        for kind, chans in s.channels.items():
            for ch in chans:
                c = s.channel(0, ch, kind)
                ser = got[(0, ch, kind)]
                assert _bits(ser.t) == _bits(c.t_s)
                assert _bits(ser.v) == _bits(np.where(c.valid, c.value, np.nan))
                n += 1
    assert n == 5  # p_h, x_L, flow measured; p_h's model and residual


def test_a_tables_stamps_are_decoded_once(tmp_path, monkeypatch):
    calls: list[str] = []
    stamps = columns.stamps

    def counted(ds, rows):
        calls.append(ds.name)
        return stamps(ds, rows)

    monkeypatch.setattr(columns, "stamps", counted)
    with S.open(_session(tmp_path)) as s:
        got = step_series(s, 0)
        tables = [ds.name for ds, _ in columns.step_tables(s.file["steps/000"], s.channels, False)]
    assert len(got) == 5
    # channels.can, channels.flow, twin.can: once each, not once per channel (5)
    assert sorted(calls) == sorted(tables) and len(tables) == 3


def test_the_tables_the_check_read_are_not_read_again(tmp_path, monkeypatch):
    from rig.offline.report_sessions import ReportSession

    path = _session(tmp_path)
    with S.open(path) as plain:
        want = step_series(plain, 0)  # read from the file
    with S.open(path) as s:
        rs = ReportSession(s)
        s.check(rs.keep_table)
        names = [ds.name for ds, _ in columns.step_tables(s.file["steps/000"], s.channels, False)]
        assert sorted(rs.tables) == sorted(names)  # the step's tables kept, nothing else
        reads: list[str] = []
        read = s._read
        monkeypatch.setattr(
            s,
            "_read",
            lambda ds, sel=(), name=None: (reads.append(ds.name), read(ds, sel, name))[1],
        )
        got = step_series(rs, 0)
    assert reads == [] and rs.tables == {}  # each taken from what the check read
    assert got.keys() == want.keys()
    for k, ser in got.items():
        assert _bits(ser.t) == _bits(want[k].t) and _bits(ser.v) == _bits(want[k].v)
