"""A session read from somewhere other than a local file: the commands that read sessions
(report, fit, trend, export) take one wherever they take a file's path. rig.catalog.remote's is a
session in a Tiled catalog, read through Tiled's client (docs/catalog.md)."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class SessionSource(Protocol):
    """`path`: how outputs name the session (not a local file); `open_session()`: a reader with
    the API of rig.session.Session; `file_sha256()`: the SHA-256 of the session's file as its
    source recorded it ('' if it did not); `mtime_s()`: its modification time (POSIX s)."""

    @property
    def path(self) -> str: ...

    def open_session(self) -> Any: ...

    def file_sha256(self) -> str: ...

    def mtime_s(self) -> float: ...
