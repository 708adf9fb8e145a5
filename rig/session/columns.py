"""How the reader finds a step's series in its tables (layout 3): each table's columns (kind,
channel, value and validity fields, units), read from the field names, and how many rows a
channel has written (its validity bytes not NOT_WRITTEN); and in the per-channel groups of
layouts 1 and 2 (`<kind>/<channel>/{time,value,valid}`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Mapping, TypeAlias

import h5py
import numpy as np

from rig.session.counts import EXACT, QUANTA_ATTR, quanta_of, values
from rig.session.derived import DERIVED, residual_values
from rig.session.layout import NOT_WRITTEN, SessionFileError, _text
from drivers.core.blocks import Block
from rig.session.times import REST, TICK, TICKS_ATTR, decode, is_time_field, ticks_of, time_fields

if TYPE_CHECKING:
    from h5py._hl.dataset import FieldsView

#: a table's checked read (the reader's Session._read): read(the table or a view of some of its
#: fields, ds.fields(...); the rows; the name its error gives)
TableRead: TypeAlias = "Callable[[h5py.Dataset | FieldsView, slice, str], np.ndarray]"


@dataclass(frozen=True)
class Column:
    """One channel's columns in a step's table."""

    kind: str  # channels | model | residual
    channel: str
    value: str  # the value field
    valid: str  # its validity field
    units: str


def step_tables(
    g: h5py.Group, units: Mapping[str, Mapping[str, str]], swmr: bool
) -> list[tuple[h5py.Dataset, list[Column]]]:
    """A step's tables (`channels.<clock>`, `twin.<clock>`) and their columns: in a `channels.`
    table a value field is the channel's name, in a `twin.` table it is `model.<channel>` or
    `residual.<channel>`; `<value field>:valid` is its validity. units: kind -> channel ->
    units (the session's `channels`)."""
    out = []
    for name in g:
        ds = g[name]
        if not isinstance(ds, h5py.Dataset) or ds.dtype.names is None:
            continue
        scope = name.split(".", 1)[0]
        if scope not in ("channels", "twin"):
            continue
        if swmr:
            ds.refresh()
        cols = []
        for fname in ds.dtype.names:
            if is_time_field(fname) or fname.endswith((":valid", EXACT)):
                continue
            kind, ch = ("channels", fname) if scope == "channels" else fname.split(".", 1)
            cols.append(Column(kind, ch, fname, fname + ":valid", units.get(kind, {}).get(ch, "")))
        out.append((ds, cols))
    return out


def rows_written(ds: h5py.Dataset, okfield: str, read: TableRead) -> int:
    """How many rows of a table a channel has written: up to its last validity byte that is not
    NOT_WRITTEN (channels are written one after another, so only a tail can be unwritten; its
    tail is read, not the whole column). read(ds, selection, name): the reader's checked read."""
    rows = ds.shape[0]
    k = min(rows, 1)  # mostly the last row is the channel's: one row read
    while k:
        ok = read(ds.fields(okfield), np.s_[rows - k : rows], ds.name)
        idx = np.flatnonzero(ok != NOT_WRITTEN)
        if idx.size:
            return rows - k + int(idx[-1]) + 1
        if k == rows:
            return 0
        k = min(rows, 64 * k)
    return 0


def table_rows_written(ds: h5py.Dataset, okfields: list[str], read: TableRead) -> list[int]:
    """`rows_written` of each of okfields, the table's last row read once for all of them (mostly
    every channel has written it); the others' tails read as `rows_written` reads them."""
    rows = ds.shape[0]
    if not rows or not okfields:
        return [0] * len(okfields)
    last = read(ds.fields(okfields), np.s_[rows - 1 : rows], ds.name)
    return [rows if last[f][-1] != NOT_WRITTEN else rows_written(ds, f, read) for f in okfields]


def table_channel(
    ds: h5py.Dataset, c: Column, n: int, read: TableRead, measured: Callable[[], Block]
) -> Block:
    """Channel c of a step's table (its first n rows) as a Block: t_s, value as float64 (values are
    stored in their source's width: float32 for the rig's sensors), valid. A residual's DERIVED samples
    (layout 4) are the measured value (measured(): the step's channel) minus the stored model."""
    names = ds.dtype.names or ()
    fields = [*time_fields(names), c.value, c.valid]
    model = f"model.{c.channel}"
    derive = c.kind == "residual" and model in names
    counted = ds.dtype[c.value].kind == "i"  # the sensor's counts (layout 4)
    more = [model] if derive else [c.value + EXACT] if counted else []
    rows = read(ds.fields(fields + more), np.s_[:n], ds.name)
    return rows_channel(ds, c, rows, stamps(ds, rows), measured)


def rows_channel(
    ds: h5py.Dataset, c: Column, rows: np.ndarray, t: np.ndarray, measured: Callable[[], Block]
) -> Block:
    """Channel c of rows read from a step's table ds (its fields, or those `table_channel` reads),
    t their stamps (`stamps`): what `table_channel` gives. A reader that decodes every channel of
    a table from one read of it passes the same rows and stamps to each (ds: for the root
    attributes and the names in errors)."""
    names = rows.dtype.names or ()
    model = f"model.{c.channel}"
    derive = c.kind == "residual" and model in names
    code = rows[c.valid]
    if rows.dtype[c.value].kind == "i":  # the sensor's counts (layout 4)
        try:
            scale, offset = quanta_of(ds.file.attrs[QUANTA_ATTR])[c.channel]
        except (KeyError, ValueError, TypeError, AttributeError, OSError):
            raise SessionFileError(
                f"{ds.file.filename}: {ds.name}: {c.value} holds counts but the root "
                f"attribute {QUANTA_ATTR!r} gives no scale and offset for them"
            ) from None
        v = values(rows[c.value], rows[c.value + EXACT], scale, offset)
        return Block(c.channel, t, v, code == 1, c.units)
    if derive and (code == DERIVED).any():
        try:
            m = measured()
            have: tuple[np.ndarray, np.ndarray, np.ndarray] | None = (m.t_s, m.value, m.valid)
        except KeyError:
            have = None
        value, valid = residual_values(t, rows[c.value], code, rows[model], have)
        return Block(c.channel, t, value, valid, c.units)
    return Block(c.channel, t, rows[c.value].astype(np.float64), code == 1, c.units)


def stamps(ds: h5py.Dataset, rows: np.ndarray) -> np.ndarray:
    """The time stamps (float64 s) of rows read from table ds: its `time` (layouts 3-4), or its
    ticks times the table's period plus the rests (layout 5, rig.session.times)."""
    if TICK not in (rows.dtype.names or ()):
        return rows["time"].astype(np.float64)
    table = ds.name.rsplit("/", 1)[-1]
    try:
        tick_s = ticks_of(ds.file.attrs[TICKS_ATTR])[table]
    except (KeyError, ValueError, TypeError, AttributeError, OSError):
        raise SessionFileError(
            f"{ds.file.filename}: {ds.name}: its stamps are ticks but the root attribute "
            f"{TICKS_ATTR!r} gives no period for {table!r}"
        ) from None
    return decode(rows[TICK], rows[REST], tick_s)


def legacy_samples(g: h5py.Group, kind: str, swmr: bool) -> int:
    """Layouts 1-2: the samples of a step's channels of one kind."""
    if kind not in g:
        return 0
    total = 0
    for cg in g[kind].values():
        ds = cg["value"]
        if swmr:
            ds.refresh()
        total += ds.shape[0]
    return total


def legacy_channel(
    g: h5py.Group, kind: str, name: str, swmr: bool, read: Callable[..., np.ndarray]
) -> Block:
    """Layouts 1-2: one channel of a step."""
    cg = g[kind][name]
    ds = [cg[n] for n in ("time", "value", "valid")]
    if swmr:
        for d in ds:
            d.refresh()
    n = min(d.shape[0] for d in ds)  # a crash can leave them a block apart
    t, v, ok = (read(d, np.s_[:n]) for d in ds)
    return Block(
        name,
        t.astype(np.float64, copy=False),
        v.astype(np.float64, copy=False),
        ok.astype(bool),
        _text(ds[1].attrs.get("units", "")),
    )


def decoded_table(ds: h5py.Dataset) -> np.ndarray:
    """A step's table (layouts 3-5) as its values: `time` first (float64 s; layout 5's ticks and
    rests decoded), a counted channel's column float64 values (its `:exact` column dropped), a
    derived residual's measured - model; every other field as stored. For readers that serve
    the tables whole (rig.catalog)."""
    arr = ds[()]
    names = [n for n in arr.dtype.names or () if not n.endswith(EXACT) and not is_time_field(n)]
    scope = ds.name.rsplit("/", 1)[-1].split(".", 1)
    cols: dict[str, np.ndarray] = {}
    quanta = quanta_of(ds.file.attrs[QUANTA_ATTR]) if QUANTA_ATTR in ds.file.attrs else {}
    # the step's measured table of the clock, decoded (a structured array)
    measured: np.ndarray | None = None
    cols["time"] = stamps(ds, arr)
    for n in names:
        col = arr[n]
        if col.dtype.kind == "i" and n in quanta:
            col = values(col, arr[n + EXACT], *quanta[n])
        elif n.startswith("residual.") and not n.endswith(":valid"):
            ch = n.split(".", 1)[1]
            if measured is None and len(scope) == 2:
                sib = ds.parent.get(f"channels.{scope[1]}")
                measured = decoded_table(sib) if isinstance(sib, h5py.Dataset) else np.zeros(0)
            have = None
            if measured is not None and ch in (measured.dtype.names or ()):
                have = (measured["time"], measured[ch], measured[ch + ":valid"] == 1)
            code = arr[n + ":valid"]
            col, _ok = residual_values(cols["time"], col, code, arr[f"model.{ch}"], have)
        cols[n] = col
    out = np.empty(arr.shape, [(n, cols[n].dtype) for n in cols])
    for n in cols:
        out[n] = cols[n]
    return out
