"""The reader's views of a session, served by Tiled under `/<entry>/reader` (rig.catalog.adapter):
what our session reader gives of the file, so that a client (rig.catalog.remote) reads a session
through Tiled's client as a local command reads it with the reader, node by node, in chunks:

    reader/session              metadata `json`: meta, state, status, files, verify, steps, ...
    reader/check                metadata `damaged`: '' or the reader's line (Session.check)
    reader/summary, events      tables (the reader's frames; index and units in the metadata)
    reader/commissioning        table: /commissioning/checks (texts decoded), if recorded
    reader/steps/<i>            metadata: the step's channels per kind, its measure window
    reader/steps/<i>/<kind>/<channel>   array (3, n): time s, value (SI), valid (0/1), chunked

The file is opened for each request; only the node asked for is computed (a node's parents are
walked on every request, so their metadata is cheap). A channel is read once for its chunks
(a small cache keyed by the file's size and mtime)."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np
import pandas as pd
from tiled.adapters.array import ArrayAdapter
from tiled.adapters.mapping import MapAdapter
from tiled.adapters.table import TableAdapter

from rig import session as S
from rig.session.layout import _text

#: samples per chunk of a channel's array: 3 x 65536 float64 = 1.5 MiB per request
CHUNK_SAMPLES = 65536
#: the column a frame's unnamed index travels in (Tiled reserves names starting with '_')
INDEX_COLUMN = "rig.index"
#: rows per partition of a table
PARTITION_ROWS = 200_000

#: a node the reader's views serve
Adapter: TypeAlias = MapAdapter | ArrayAdapter | TableAdapter


def _plain(v: object) -> object:
    """json.dumps's default: numpy scalars and arrays as Python values, the rest as text."""
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    return str(v)


def dumps(doc: object) -> str:
    """JSON text keeping NaN and infinities (Python's json; Tiled's metadata would not)."""
    return json.dumps(doc, default=_plain)


def session_view(s: S.Session) -> dict[str, Any]:
    """Everything of a session the reader gives as values (not its tables or samples)."""
    started, ended = s.started, s.ended
    return {
        "meta": s.meta,
        "state": s.state,
        "attrs": {k: _text(v) for k, v in s.file.attrs.items()},
        "status": s.status,
        "stored_status": s.stored_status,
        "reason": s.reason,
        "protocol": s.protocol,
        "started": started.isoformat() if started else None,
        "ended": ended.isoformat() if ended else None,
        "n_steps": s.n_steps,
        "steps_done": s.steps_done,
        "channels": s.channels,
        "layout_version": s.layout_version,
        "files": s.files,
        "verify": s.verify(),
        "steps": [dataclasses.asdict(i) for i in s.steps],
        "has_event_text": "event_text" in s.file,
        "has_commissioning": "commissioning/checks" in s.file,
    }


def _frame_table(df: pd.DataFrame) -> TableAdapter:
    """A reader's frame as a Tiled table: its index a column, its name and units in metadata."""
    column = INDEX_COLUMN if df.index.name is None else str(df.index.name)
    flat = df.reset_index(names=column)
    md = {"index": column, "index_name": df.index.name, "units": dict(df.attrs.get("units", {}))}
    md["rows"] = len(df)
    md["dtypes"] = {str(k): str(v) for k, v in flat.dtypes.items()}
    parts = max(1, -(-len(flat) // PARTITION_ROWS))
    return TableAdapter.from_pandas(flat, npartitions=parts, metadata=md)


def _commissioning(s: S.Session) -> TableAdapter:
    rows = s.file["commissioning/checks"][:]
    cols = {
        n: [b.decode("utf-8", "replace") for b in rows[n]] if rows.dtype[n].kind == "S" else rows[n]
        for n in rows.dtype.names or ()
    }
    df = pd.DataFrame(cols)
    return TableAdapter.from_pandas(df, npartitions=1, metadata={"rows": len(df)})


@functools.lru_cache(maxsize=8)
def _channel_array(
    path: str, stamp: tuple[int, int], i: int, kind: str, name: str
) -> tuple[np.ndarray, str]:
    """Step i's channel as (3, n): time s, value, valid 0/1; and its units."""
    with S.open(path) as s:
        c = s.channel(i, name, kind)
    return np.stack([c.t_s, c.value, c.valid.astype(np.float64)]).reshape(3, -1), c.units


def _stamp(path: Path) -> tuple[int, int]:
    st = path.stat()
    return st.st_size, st.st_mtime_ns


def _window(s: S.Session, i: int) -> list[float | bool]:
    try:
        w = s.measure_window(i)
    except (KeyError, IndexError, ValueError):
        return [math.nan, math.nan, False]
    return [w.t0_s, w.t1_s, w.recorded]


class _Lazy(Mapping[str, Adapter]):
    """Named adapters, each made when asked for."""

    def __init__(self, makers: dict[str, Callable[[], Adapter]]) -> None:
        self._makers = makers

    def __iter__(self) -> Iterator[str]:
        return iter(self._makers)

    def __len__(self) -> int:
        return len(self._makers)

    def __getitem__(self, key: str) -> Adapter:
        return self._makers[key]()


def _step(path: Path, i: int) -> MapAdapter:
    with S.open(path) as s:
        have = s.step_channels(i)
        md = {"channels": have, "window": dumps(_window(s, i))}

    def channel(kind: str, name: str) -> Callable[[], ArrayAdapter]:
        def make() -> ArrayAdapter:
            arr, units = _channel_array(str(path), _stamp(path), i, kind, name)
            chunks = ((3,), tuple(_chunks(arr.shape[1])))
            md = {"rows": "time_s value valid", "units": units}
            return ArrayAdapter.from_array(arr, chunks=chunks, metadata=md)

        return make

    def kind_node(kind: str) -> Callable[[], MapAdapter]:
        return lambda: MapAdapter(_Lazy({n: channel(kind, n) for n in have[kind]}))

    return MapAdapter(_Lazy({kind: kind_node(kind) for kind in have}), metadata=md)


def _chunks(n: int) -> list[int]:
    if n == 0:
        return [0]
    return [min(CHUNK_SAMPLES, n - a) for a in range(0, n, CHUNK_SAMPLES)]


def reader_node(path: Path) -> MapAdapter:
    """`/<entry>/reader`: the views above, each made when asked for."""
    with S.open(path) as s:
        steps = [i.index for i in s.steps]
        commissioning = "commissioning/checks" in s.file

    def with_session(f: Callable[[S.Session], Adapter]) -> Callable[[], Adapter]:
        def make() -> Adapter:
            with S.open(path) as s:
                return f(s)

        return make

    def check(s: S.Session) -> MapAdapter:
        try:
            s.check()
            damaged = ""
        except S.SessionFileError as e:
            damaged = str(e)
        return MapAdapter({}, metadata={"damaged": damaged})

    def step_node(i: int) -> Callable[[], MapAdapter]:
        return lambda: _step(path, i)

    makers: dict[str, Callable[[], Adapter]] = {
        "session": with_session(
            lambda s: MapAdapter({}, metadata={"json": dumps(session_view(s))})
        ),
        "check": with_session(check),
        "summary": with_session(lambda s: _frame_table(s.summary)),
        "events": with_session(lambda s: _frame_table(s.events)),
        "steps": lambda: MapAdapter(_Lazy({f"{i}": step_node(i) for i in steps})),
    }
    if commissioning:
        makers["commissioning"] = with_session(_commissioning)
    return MapAdapter(_Lazy(makers))
