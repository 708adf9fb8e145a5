"""A step's tables as the writer holds them: `_Table` (one compound dataset per clock, its rows
buffered until every channel has written them), `_Chan` (a channel's columns there), `_Stats`
(a channel's running summary statistics) and `_Maker`, which creates the groups and tables
through h5py's low-level API before SWMR is switched on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import h5py
import numpy as np
from numpy.typing import ArrayLike
from h5py import h5d, h5f, h5g, h5p, h5s, h5t

from rig.session.counts import EXACT, encode, to_step
from rig.session.layout import TABLE_CHUNK_CACHE
from rig.session.times import REST, TICK, decode, encode as encode_times


def as_samples(
    channel: str, t: ArrayLike, value: ArrayLike, valid: ArrayLike | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A block's time (float64), values (float64) and validity (uint8, default all valid) as
    flat arrays of one length."""
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    ok = (
        np.ones(t.shape, np.uint8)
        if valid is None
        else np.asarray(valid).astype(np.uint8, copy=False).reshape(-1)
    )
    if not (t.shape == v.shape == ok.shape):
        raise ValueError(
            f"{channel}: time, value and valid differ in length ({t.size}, {v.size}, {ok.size})"
        )
    return t, v, ok


@dataclass
class _Table:
    """One step's table of one clock: a compound dataset, one row per instant (`time`, then a
    value and a validity column per channel). Channels are written one by one; `buf` holds the
    rows not yet complete (from the least advanced channel on), so that every write puts whole
    rows, and checks that each channel brings the stamps its clock already has."""

    path: str
    dtype: np.dtype
    fill: np.ndarray
    members: list[tuple[str, str]]
    tick_s: float  # the clock's period: the stamps' tick (times.py)
    rows: int = 0  # rows with data: the most advanced channel
    done: int = 0  # rows every channel has written, all in the file
    extent: int = 0  # the dataset's length
    base: int = 0  # the row buf[0] is
    buf: np.ndarray | None = None
    ds: h5py.Dataset | None = None
    chans: list["_Chan"] = field(default_factory=list)
    _mtype: h5t.TypeID | None = None  # the rows' memory type (put_rows), made once

    def rows_of(self, start: int, end: int) -> np.ndarray:
        """buf for rows [start, end), grown and filled as needed."""
        assert self.buf is not None and start >= self.base
        need = end - self.base
        if need > self.buf.size:
            grown = np.empty(max(need, 2 * self.buf.size, 256), self.dtype)
            grown[:] = self.fill
            grown[: self.buf.size] = self.buf
            self.buf = grown
        return self.buf[start - self.base : end - self.base]

    def take(self, ch: "_Chan", t: np.ndarray, v: np.ndarray, ok: np.ndarray) -> int:
        """Append to channel ch (one of this table's): its rows get its values (in their stored
        width) and validity, and the time stamps where it is the first channel there (another
        channel of the clock may have brought them already: they must be the same). Returns the
        rows every channel has now."""
        n, m = ch.n, t.size
        end = n + m
        if self.buf is None:
            self.buf = np.empty(0, self.dtype)
        rows = self.rows_of(n, end)
        have = max(0, min(self.rows, end) - n)  # stamps of this block already in the table
        known = rows[:have]
        if have and not np.array_equal(decode(known[TICK], known[REST], self.tick_s), t[:have]):
            raise ValueError(
                f"{ch.path}: its time stamps differ from those its clock already "
                f"has ({self.path}): each channel of a clock must be sampled at the "
                f"same instants"
            )
        rows[TICK][have:], rows[REST][have:] = encode_times(t[have:], self.tick_s)
        if ch.quantum is None:
            rows[ch.vfield] = v if ch.step is None else to_step(v, ch.step)
        else:  # the sensor's counts (rig.session.counts)
            rows[ch.vfield], rows[ch.vfield + EXACT] = encode(v, *ch.quantum)
        rows[ch.okfield] = ok
        ch.n = end
        self.rows = max(self.rows, end)
        return min(c.n for c in self.chans)

    def put_rows(self, f: h5py.File, end: int) -> None:
        """Write rows [done, end) from the buffer to the file (whole rows; a row some channel has
        not reached yet holds the fill there, NOT_WRITTEN, and is written again when it has)."""
        start = self.done
        if end <= start:
            return
        if self.ds is None:  # the step's first samples: open its table
            dapl = h5p.create(h5p.DATASET_ACCESS)
            dapl.set_chunk_cache(*TABLE_CHUNK_CACHE)  # the file's default is none (layout.py)
            self.ds = h5py.Dataset(h5d.open(f.id, self.path.encode("ascii"), dapl=dapl))
        # through the dataset's low-level id (what h5py's resize and slice assignment end in,
        # without their ~0.1-0.2 ms of Python a call: the dataset's dtype, shape and chunks
        # read back, the selection built; ~20 writes a second in a real-time run, issue 29)
        did = self.ds.id
        if end > self.extent:
            did.set_extent((end,))
            self.extent = end
        fspace = did.get_space()
        fspace.select_hyperslab((start,), (end - start,))
        if self._mtype is None:
            self._mtype = h5t.py_create(self.dtype)
        did.write(h5s.create_simple((end - start,)), fspace, self.rows_of(start, end), self._mtype)
        if min(c.n for c in self.chans) >= end:
            self.done = end

    def trim(self, lowest: int) -> None:
        """Let go of the rows every channel has written (they stay in the file)."""
        assert self.buf is not None
        k = lowest - self.base
        if k >= 4096:
            rest = self.buf[k:]
            self.buf = np.empty(max(rest.size, 256), self.dtype)
            self.buf[:] = self.fill
            self.buf[: rest.size] = rest
            self.base = lowest


@dataclass
class _Chan:
    """One channel of one step: its table, its columns there, how many samples it has."""

    path: str  # table path + "/" + kind + "/" + name (for messages)
    units: str
    table: _Table
    vfield: str
    okfield: str
    dtype: np.dtype
    quantum: tuple[float, float] | None = None  # (scale, offset): stored as counts
    step: float | None = None  # stored to multiples of this (a counted channel's model)
    n: int = 0


class _Maker:
    """Creates the steps' groups and tables through h5py's low-level API: one group and one
    dataset-creation property list per table layout and chunk length (chunk, fill value,
    shuffle, deflate, fletcher32 in h5py's order), shared, no per-object Python wrappers; the
    same objects as h5py's high-level create_dataset(shape (0,), maxshape (None,), chunks,
    fillvalue, shuffle=True, compression="gzip", compression_opts=level, fletcher32=True,
    track_times=False) makes (tests/rig/session/test_store.py checks the filters and the fill)."""

    def __init__(self, level: int) -> None:
        self.level = int(level)
        self.gcpl = h5p.create(h5p.GROUP_CREATE)
        self.gcpl.set_obj_track_times(False)
        # a step's attributes (its ~13 setpoints) in its object header: past HDF5's default of 8
        # they went to a fractal heap and a B-tree of their own, ~1.9 kB a step (h5stat)
        self.gcpl.set_attr_phase_change(64, 48)
        self.space = h5s.create_simple((0,), (h5s.UNLIMITED,))
        self._types: dict[str, h5t.TypeID] = {}
        self._dcpl: dict[tuple[str, int], h5p.PropDCID] = {}

    def group(self, parent: h5f.FileID | h5g.GroupID, name: str) -> h5g.GroupID:
        return h5g.create(parent, name.encode("ascii"), gcpl=self.gcpl)

    def table(
        self, parent: h5g.GroupID, name: str, dt: np.dtype, fill: np.ndarray, chunk: int
    ) -> None:
        tid = self._types.get(name)
        if tid is None:  # one committed (named) type a table, /types/<table>: each step's
            # table refers to it instead of holding its ~1 kB description of 25-31 fields
            tid = self._types[name] = h5t.py_create(dt, logical=True)
            tid.commit(parent, f"/types/{name}".encode("ascii"))
        pl = self._dcpl.get((name, chunk))
        if pl is None:
            pl = self._dcpl[(name, chunk)] = h5p.create(h5p.DATASET_CREATE)
            pl.set_chunk((int(chunk),))
            pl.set_obj_track_times(False)
            pl.set_fill_value(fill)
            pl.set_shuffle()
            pl.set_deflate(self.level)
            pl.set_fletcher32()
        h5d.create(parent, name.encode("ascii"), tid, self.space, dcpl=pl).close()


@dataclass
class _Stats:
    n: int = 0
    s: float = 0.0
    lo: float = math.inf
    hi: float = -math.inf

    def add(self, x: np.ndarray) -> None:
        """Count the samples x (valid, finite, in the measure window)."""
        self.n += x.size
        self.s += float(x.sum())
        self.lo = min(self.lo, float(x.min()))
        self.hi = max(self.hi, float(x.max()))
