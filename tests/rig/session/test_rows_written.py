"""How many samples a step holds (`Session.steps[i].n_samples`): each channel's rows up to its
last written one, the table's last row read once for all its channels, and only a channel that
has not written it read further back."""

from __future__ import annotations

import numpy as np

from rig import session as S

CHANNELS = {"p_h": "Pa", "x_L": "m", "i_coil": "A", "flow": "m^3/s"}


def _session(tmp_path, short: int):
    """One step: p_h and i_coil 3000 samples on the CAN clock, x_L `short` fewer (its tail not
    written), the flow meter 40 on its own clock."""
    t = 1.0 + np.arange(3000) * 1e-3
    w = S.SessionWriter(
        tmp_path, "rows", [{"settle_s": 1.0, "measure_s": 2.0}], CHANNELS, compact=False
    )
    w.begin_step(0, t_s=1.0)
    w.write_block(0, "channels", "p_h", t, np.full(t.size, 1e6))
    w.write_block(0, "channels", "i_coil", t, np.full(t.size, 3.0))
    w.write_block(0, "channels", "x_L", t[: t.size - short], np.full(t.size - short, 1e-3))
    w.write_block(0, "channels", "flow", 1.0 + np.arange(40) / 15.0, np.ones(40))
    w.end_step(0)
    return w.close()


def _count_reads(s, monkeypatch) -> list[str]:
    seen: list[str] = []
    read = s._read

    def counted(ds, sel=(), name=None):
        seen.append(name or ds.name)
        return read(ds, sel, name)

    monkeypatch.setattr(s, "_read", counted)
    return seen


def test_samples_count_each_channels_written_rows(tmp_path):
    for short in (0, 1, 100, 2999):
        with S.open(_session(tmp_path / str(short), short)) as s:
            assert s.steps[0].n_samples == 3000 * 3 - short + 40, short


def test_a_tables_last_row_is_read_once_for_all_its_channels(tmp_path, monkeypatch):
    with S.open(_session(tmp_path, 0)) as s:
        reads = _count_reads(s, monkeypatch)
        assert s.steps[0].n_samples == 3000 * 3 + 40
    # channels.can (3 channels) and channels.flow: one read each, not one per channel (4)
    tables = sorted(r.rsplit("/", 1)[-1] for r in reads if r.startswith("/steps/"))
    assert tables == ["channels.can", "channels.flow"]
