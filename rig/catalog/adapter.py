"""The Tiled adapter of a session file (media type `application/x-meha-rig-session`), given to
the Tiled server through its documented extension point (`adapters_by_mimetype` in the tree's
args, rig.catalog.server). Tiled's own HDF5 adapter fails on the session's compound tables
(`ValueError: invalid shape in fixed-type tuple`, a 500 for /summary, /state, /events and every
step table) and lists /meta empty; this one serves:

    /<entry>            the registered metadata (rig.catalog.meta), container
      summary, state, events, steps/<i>/<table>   tables (one column per field; text decoded)
      meta              a container whose metadata holds the stored texts (protocol.yaml, ...)
      event_text        the events' text bytes (array)
      reader            the reader's views of the session (rig.catalog.views): what the
                        commands read (rig.catalog.remote), channels as chunked arrays

Read lazily: the file is opened for each request and only the node asked for is read; a table is
served in partitions of PARTITION_ROWS rows (the client fetches them one by one)."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np
import pandas as pd
from tiled.adapters.array import ArrayAdapter
from tiled.adapters.mapping import MapAdapter
from tiled.adapters.table import TableAdapter
from tiled.structures.core import Spec
from tiled.utils import path_from_uri

from rig.catalog.meta import SPEC
from rig.catalog.views import Adapter, reader_node
from rig.session.columns import decoded_table

if TYPE_CHECKING:
    from tiled.catalog.orm import Node
    from tiled.structures.data_source import DataSource

PARTITION_ROWS = 200_000
#: the entry's node of the reader's views (rig.catalog.views), beside the file's own objects
READER = "reader"


def table_frame(arr: np.ndarray) -> pd.DataFrame:
    """A compound array as a DataFrame: text fields decoded, an array field one column per
    element (`name_0`, `name_1`, ...)."""
    cols: dict[str, Any] = {}
    for name in arr.dtype.names or ():
        col = arr[name]
        if col.dtype.kind == "S":
            cols[name] = [b.decode("utf-8", "replace") for b in col]
        elif col.ndim > 1:
            for k in range(int(np.prod(col.shape[1:]))):
                cols[f"{name}_{k}"] = col.reshape(len(col), -1)[:, k]
        else:
            cols[name] = col
    return pd.DataFrame(cols)


def _texts(group: h5py.Group) -> dict[str, str]:
    out = {}
    for k, ds in group.items():
        raw = ds[()]
        v = (raw[0] if raw.size else b"") if isinstance(raw, np.ndarray) else raw
        out[k] = v.decode("utf-8", "replace") if isinstance(v, bytes) else str(v)
    return out


class _Group(Mapping[str, Adapter]):
    """The adapters of one HDF5 group's members, each made when asked for."""

    def __init__(self, path: Path, name: str) -> None:
        self._path, self._name = path, name
        with h5py.File(path, "r", locking=False) as f:
            self._keys = sorted(f[name]) if name != "/" else [*f, READER]

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys)

    def __len__(self) -> int:
        return len(self._keys)

    def __getitem__(self, key: str) -> Adapter:
        if key not in self._keys:
            raise KeyError(key)
        if self._name == "/" and key == READER:
            return reader_node(self._path)
        full = f"{self._name.rstrip('/')}/{key}"
        with h5py.File(self._path, "r", locking=False) as f:
            obj = f[full]
            if isinstance(obj, h5py.Group):
                if full == "/meta":
                    return MapAdapter({}, metadata={"texts": _texts(obj)})
                return MapAdapter(_Group(self._path, full), metadata=_attrs(obj))
            if isinstance(obj, h5py.Datatype):  # /types (layout 4): a table's record type
                return MapAdapter({}, metadata={"fields": list(obj.dtype.names or ())})
            # a step's table as its values (counts decoded, residuals derived: layout 4)
            arr = decoded_table(obj) if full.startswith("/steps/") else obj[()]
        if arr.dtype.names:
            df = table_frame(np.atleast_1d(arr))
            parts = max(1, -(-len(df) // PARTITION_ROWS))
            return TableAdapter.from_pandas(df, npartitions=parts)
        return ArrayAdapter.from_array(np.atleast_1d(arr))


def _attrs(obj: h5py.HLObject) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in obj.attrs.items():
        if isinstance(v, bytes):
            out[k] = v.decode("utf-8", "replace")
        elif isinstance(v, np.generic):
            out[k] = v.item()
        elif isinstance(v, (str, int, float, bool)):
            out[k] = v
    return out


class SessionAdapter:
    """Tiled's entry point for the media type: `from_catalog` (the server reading an entry) and
    `from_uris` (a file on its own)."""

    structure_family = "container"

    @classmethod
    def from_catalog(cls, data_source: DataSource, node: Node, /, **kwargs: object) -> MapAdapter:
        uri = data_source.assets[0].data_uri
        return cls.from_uris(uri, metadata=node.metadata_, specs=node.specs)

    @classmethod
    def from_uris(
        cls,
        data_uri: str,
        *,
        metadata: dict[str, Any] | None = None,
        specs: list[Spec] | None = None,
    ) -> MapAdapter:
        path = Path(path_from_uri(data_uri))
        return MapAdapter(_Group(path, "/"), metadata=metadata or {}, specs=specs or [Spec(SPEC)])
