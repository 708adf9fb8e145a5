"""A session in the catalog read through Tiled's client, node by node (rig.catalog.views serves
them): `RemoteSession` has the reader's API (rig.session.Session) for what `rig report`, `fit`,
`trend` and `export` read; its values come from one metadata request, its tables from Tiled's
table client, a channel from Tiled's array client in chunks, each when first asked for. No
file travels: a fit reads the summary and the texts, not the samples."""

from __future__ import annotations

import functools
import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar, overload

import httpx
import numpy as np
import pandas as pd

from rig.session import Session, SessionFileError, StepInfo
from rig.session.frames import residual_windows_frame
from rig.session.layout import _parse_iso
from drivers.core.blocks import Block

from rig.session.series import MeasureWindow

if TYPE_CHECKING:
    import datetime as _dt

    from tiled.client.container import Container
    from tiled.client.dataframe import DataFrameClient

T = TypeVar("T")

#: the most a channel's read asks for in one request (Tiled's client splits a larger read at
#: the array's chunks, rig.catalog.views.CHUNK_SAMPLES): a long channel travels piece by piece
REQUEST_BYTES = 16 * 1024 * 1024


def read_frame(node: DataFrameClient) -> pd.DataFrame:
    """A reader's frame served by rig.catalog.views: its index, dtypes and units restored."""
    md = node.metadata
    df = node.read() if md.get("rows", 1) else pd.DataFrame(columns=list(md["dtypes"]))
    for col, dtype in md.get("dtypes", {}).items():
        if col in df.columns and str(df[col].dtype) != dtype:
            try:
                df[col] = df[col].astype(dtype)
            except (TypeError, ValueError):
                pass
    index = md.get("index")
    if index in df.columns:
        df = df.set_index(index)
        df.index.name = md.get("index_name")
    df.attrs["units"] = dict(md.get("units", {}))
    return df


class _Rows:
    """/commissioning/checks as the report reads it from a file: rows of bytes fields."""

    def __init__(self, df: pd.DataFrame) -> None:
        self._rows = [
            {k: v.encode("utf-8") if isinstance(v, str) else v for k, v in r.items()}
            for r in df.to_dict("records")
        ]

    @overload
    def __getitem__(self, sel: int) -> dict[str, Any]: ...
    @overload
    def __getitem__(self, sel: slice) -> list[dict[str, Any]]: ...
    def __getitem__(self, sel: int | slice) -> dict[str, Any] | list[dict[str, Any]]:
        return self._rows[sel]

    def __len__(self) -> int:
        return len(self._rows)


class _File:
    """What the offline tools read of `Session.file`: its root attributes, and the recorded
    commissioning checks."""

    def __init__(self, attrs: dict[str, Any], node: Container, commissioning: bool) -> None:
        self.attrs = attrs
        self._node, self._commissioning = node, commissioning

    def __contains__(self, name: str) -> bool:
        return name == "commissioning/checks" and self._commissioning

    def __getitem__(self, name: str) -> _Rows:
        if name not in self:
            raise KeyError(name)
        return _Rows(self._node["commissioning"].read())

    def __iter__(self) -> Iterator[str]:
        return iter(["commissioning/checks"] if self._commissioning else [])


class RemoteSession:
    """A session of the catalog (its entry's `reader` node), read as rig.session.Session reads a
    file. `path`: how outputs name it (the catalog's URL, the entry, the file's name)."""

    def __init__(self, entry: Container, path: str, file_sha256: str = "") -> None:
        self.path = path
        self.file_sha256 = file_sha256  # the file's, as registered ('' if not recorded)
        self._node = self._ask(lambda: entry["reader"])
        v = json.loads(self._ask(lambda: self._node["session"].metadata["json"]))
        self._v = v
        self.meta: dict[str, Any] = v["meta"]
        self.state: dict[str, Any] = v["state"]
        self.status: str = v["status"]
        self.stored_status: str = v["stored_status"]
        self.reason: str = v["reason"]
        self.protocol: str = v["protocol"]
        self.n_steps: int = v["n_steps"]
        self.steps_done: int = v["steps_done"]
        self.channels: dict[str, dict[str, str]] = v["channels"]
        self.layout_version: int = v["layout_version"]
        self.files: dict[str, str] = v["files"]
        self.file = _File(v["attrs"], self._node, bool(v["has_commissioning"]))
        self._steps: dict[int, Container] = {}

    def _ask(self, read: Callable[[], T]) -> T:
        """A read through Tiled's client; the catalog's failure (the file gone from the server,
        the server down) as SessionFileError, one line naming the session."""
        try:
            return read()
        except (httpx.HTTPError, OSError, RuntimeError, ValueError) as e:
            first = (str(e).strip().splitlines() or [type(e).__name__])[0]
            raise SessionFileError(
                f"{self.path}: cannot be read from the catalog ({type(e).__name__}: {first})"
            ) from None

    # the reader's own code, over this session's primitives (channel, measure_window, events)
    series = Session.series
    step = Session.step
    suspensions = Session.suspensions
    safe_state_attempts = Session.safe_state_attempts
    crashed = Session.crashed
    duration_s = Session.duration_s

    def __repr__(self) -> str:
        return f"<RemoteSession {Path(self.path).name}: {self.protocol}, {self.status}>"

    def __enter__(self) -> "RemoteSession":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Nothing is held open: each read is its own request."""

    def refresh(self) -> None:
        """Nothing to do: each read asks the server."""

    def check(self) -> None:
        """The server's reader read every dataset of the file once: SessionFileError if it
        found one damaged (the line names the file on the server)."""
        damaged = self._ask(lambda: self._node["check"].metadata.get("damaged", ""))
        if damaged:
            raise SessionFileError(f"{self.path}: {damaged}")

    def verify(self) -> dict[str, bool]:
        return dict(self._v["verify"])

    @property
    def started(self) -> _dt.datetime | None:
        return _parse_iso(self._v["started"] or "")

    @property
    def ended(self) -> _dt.datetime | None:
        return _parse_iso(self._v["ended"] or "")

    @property
    def steps(self) -> list[StepInfo]:
        return [StepInfo(**d) for d in self._v["steps"]]

    @functools.cached_property
    def summary(self) -> pd.DataFrame:
        return self._ask(lambda: read_frame(self._node["summary"]))

    @functools.cached_property
    def events(self) -> pd.DataFrame:
        return self._ask(lambda: read_frame(self._node["events"]))

    @property
    def residual_windows(self) -> pd.DataFrame:
        ev = self.events if self._v["has_event_text"] else pd.DataFrame(columns=["kind", "message"])
        return residual_windows_frame(ev, self.channels.get("residual", {}))

    def _step_node(self, i: int) -> Container:
        if i not in self._steps:
            try:
                self._steps[i] = self._ask(lambda: self._node["steps"][str(int(i))])
            except KeyError:
                raise IndexError(
                    f"step {i} is not in this session (0..{self.n_steps - 1})"
                ) from None
        return self._steps[i]

    def step_channels(self, i: int) -> dict[str, list[str]]:
        return {k: list(v) for k, v in self._step_node(i).metadata["channels"].items()}

    def measure_window(self, i: int) -> MeasureWindow:
        t0, t1, recorded = json.loads(self._step_node(i).metadata["window"])
        return MeasureWindow(float(t0), float(t1), bool(recorded))

    def channel(self, i: int, name: str, kind: str = "channels") -> Block:
        """One channel of step i, read through Tiled's array client chunk by chunk."""
        if name not in self.step_channels(i).get(kind, []):
            raise KeyError(f"step {i} has no {kind} channel {name!r}")
        node = self._ask(lambda: self._step_node(i)[kind][name])
        node.RESPONSE_BYTESIZE_LIMIT = REQUEST_BYTES  # Tiled's client: larger reads split
        arr = np.asarray(self._ask(node.read), dtype=np.float64).reshape(3, -1)
        units = str(node.metadata.get("units", ""))
        return Block(name, arr[0].copy(), arr[1].copy(), arr[2] == 1.0, units)


class CatalogSource:
    """One entry of the catalog as a rig.session.SessionSource: the commands open it where they
    would open a file."""

    def __init__(self, url: str, key: str, entry: Container) -> None:
        self._url, self._key, self._entry = url.rstrip("/"), key, entry
        self._file = dict(entry.metadata.get("file", {}))
        self.path = f"{self._url}/{key}/{self._file.get('name', key + '.h5')}"

    def __str__(self) -> str:
        return self.path

    def open_session(self) -> RemoteSession:
        return RemoteSession(self._entry, self.path, self.file_sha256())

    def file_sha256(self) -> str:
        return str(self._file.get("sha256", ""))

    def mtime_s(self) -> float:
        return float(self._file.get("mtime_ns", 0)) / 1e9
