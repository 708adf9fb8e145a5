"""Registering sessions in a Tiled catalog, searching it and reading sessions back, through
Tiled's own client (`tiled.client.from_uri`, `Container.new`, `search(Key(...) == ...)`,
and the session's nodes, rig.catalog.remote). A catalog that cannot be reached never stops the caller: `register` leaves a
pending file beside the session (`<session>.h5.catalog-pending`), which the next `rig catalog
register`, `rig sessions` or `rig run --catalog` registers."""

from __future__ import annotations

import ast
import datetime as _dt
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from rig.catalog.meta import MIMETYPE, SPEC, catalog_key, session_metadata

if TYPE_CHECKING:
    from tiled.client.container import Container
    from tiled.structures.data_source import DataSource

    from rig.catalog.remote import CatalogSource

PENDING_SUFFIX = ".catalog-pending"
#: what the client does when the catalog does not answer: no retries (a run is ending)
CONNECT_TIMEOUT_S = 5.0


class CatalogError(Exception):
    """The catalog cannot be reached or refused a request: one line, naming the URL."""


class QueryError(ValueError):
    """A --where expression outside the grammar: one line naming the part."""


def connect(url: str, api_key: str | None = None) -> Container:
    """The catalog's root container (Tiled's client), or CatalogError naming the URL."""
    import httpx
    from tiled.client import from_uri

    key = api_key or os.environ.get("TILED_API_KEY")
    try:
        # one attempt first: Tiled's client retries a refused connection for up to 45 s
        httpx.get(f"{url.rstrip('/')}/api/v1/", timeout=CONNECT_TIMEOUT_S).raise_for_status()
        return from_uri(url, api_key=key, timeout=httpx.Timeout(CONNECT_TIMEOUT_S, read=60.0))
    except httpx.HTTPStatusError as e:
        if e.response.status_code in (401, 403):
            raise CatalogError(
                f"catalog {url}: refused the API key ({e.response.status_code}); give the "
                f"catalog's key as TILED_API_KEY or --api-key"
            ) from None
        raise CatalogError(f"catalog {url}: answered {e.response.status_code}") from None
    except httpx.HTTPError as e:
        raise CatalogError(f"catalog {url}: not reachable ({type(e).__name__}: {e})") from None
    except (OSError, RuntimeError, ValueError) as e:  # Tiled's client: no key, a wrong key
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        if "api key" in first.lower() or "401" in first:
            raise CatalogError(
                f"catalog {url}: refused the API key ({first}); give the catalog's key as "
                f"TILED_API_KEY or --api-key"
            ) from None
        raise CatalogError(f"catalog {url}: not usable ({type(e).__name__}: {first})") from None


def _data_source(path: Path) -> DataSource:
    from tiled.structures.core import StructureFamily
    from tiled.structures.data_source import Asset, DataSource, Management

    return DataSource(
        structure_family=StructureFamily.container,
        mimetype=MIMETYPE,
        structure=None,
        parameters={},
        management=Management.external,
        assets=[Asset(data_uri=path.as_uri(), is_directory=False, parameter="data_uri")],
    )


def register_file(root: Container, path: str | os.PathLike) -> str:
    """Register one session where it lies (the file is neither copied nor changed): its entry
    is `catalog_key`, its metadata `session_metadata`. Returns 'registered', 'updated' (the file
    changed since: e.g. a crashed session recovered) or 'unchanged'."""
    p = Path(path).resolve()
    md = session_metadata(p)
    key = catalog_key(md)
    if key in root:
        old = root[key].metadata
        if old.get("file", {}) == md["file"] and old.get("status") == md["status"]:
            return "unchanged"
        root[key].replace_metadata(metadata=md)
        return "updated"
    root.new("container", [_data_source(p)], key=key, metadata=md, specs=[SPEC])
    return "registered"


@dataclass(frozen=True)
class Registration:
    path: Path
    outcome: str  # registered, updated, unchanged, pending, refused
    detail: str = ""


def pending_file(session: Path) -> Path:
    return session.with_name(session.name + PENDING_SUFFIX)


def mark_pending(session: Path, url: str, why: str) -> None:
    doc = {"url": url, "since": _dt.datetime.now(_dt.timezone.utc).isoformat(), "why": why}
    pending_file(session).write_text(json.dumps(doc) + "\n")


def register_paths(
    url: str, paths: Iterable[Path], api_key: str | None = None
) -> list[Registration]:
    """Register each session; if the catalog cannot be reached, leave each one pending (said in
    its Registration). A file that is not a session is 'refused' with the reader's line."""
    from rig.session import SessionFileError

    paths = [Path(p) for p in paths]
    try:
        root = connect(url, api_key)
    except CatalogError as e:
        for p in paths:
            mark_pending(p, url, str(e))
        return [Registration(p, "pending", str(e)) for p in paths]
    out = []
    for p in paths:
        try:
            out.append(Registration(p, register_file(root, p)))
        except SessionFileError as e:
            out.append(Registration(p, "refused", str(e)))
            continue
        except Exception as e:  # noqa: BLE001 - the catalog's failure (HTTP, server) of any kind
            mark_pending(p, url, f"{type(e).__name__}: {e}")
            out.append(Registration(p, "pending", f"{type(e).__name__}: {e}"))
            continue
        pending_file(p).unlink(missing_ok=True)
    return out


def pending_sessions(dirs: Iterable[Path]) -> list[tuple[Path, str]]:
    """(session, the URL it waits for) of every pending file in these folders."""
    out = []
    for d in dirs:
        for f in sorted(Path(d).glob(f"*.h5{PENDING_SUFFIX}")):
            try:
                url = json.loads(f.read_text()).get("url", "")
            except (OSError, ValueError):
                url = ""
            out.append((f.with_name(f.name[: -len(PENDING_SUFFIX)]), url))
    return out


# -- --where: a small grammar over the metadata, made into Tiled queries --------------------------

_OPS = {ast.Eq: "==", ast.NotEq: "!=", ast.Lt: "<", ast.LtE: "<=", ast.Gt: ">", ast.GtE: ">="}


def _name(node: ast.expr) -> str:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return f"{_name(node.value)}.{node.attr}"
    raise QueryError(f"--where: {ast.unparse(node)!r} is not a metadata name (e.g. protocol)")


def _term(node: ast.expr) -> tuple[str, str, object]:
    if not (isinstance(node, ast.Compare) and len(node.ops) == 1 and type(node.ops[0]) in _OPS):
        raise QueryError(
            f"--where: {ast.unparse(node)!r}: allowed NAME OP VALUE joined by 'and', "
            f"OP one of == != < <= > >="
        )
    value = node.comparators[0]
    if not isinstance(value, ast.Constant):
        raise QueryError(f"--where: {ast.unparse(value)!r} is not a quoted text or a number")
    return _name(node.left), _OPS[type(node.ops[0])], value.value


def parse_where(text: str) -> list[tuple[str, str, object]]:
    """'protocol == "smoke" and rig == "bench-2"' -> [(name, op, value), ...] (all must hold)."""
    try:
        tree = ast.parse(text.strip(), mode="eval").body
    except SyntaxError as e:
        raise QueryError(f"--where {text!r}: not an expression ({e.msg})") from None
    if isinstance(tree, ast.BoolOp):
        if not isinstance(tree.op, ast.And):
            raise QueryError(f"--where {text!r}: only 'and' joins terms")
        return [_term(v) for v in tree.values]
    return [_term(tree)]


def search(root: Container, where: str | None) -> Container:
    """The catalog's sessions matching `where` (all the sessions without it), a Tiled container."""
    from tiled.queries import Key, SpecsQuery

    node = root.search(SpecsQuery(include=[SPEC], exclude=[]))
    for name, op, value in parse_where(where) if where else []:
        k = Key(name)
        q = {
            "==": k == value,
            "!=": k != value,
            "<": k < value,
            "<=": k <= value,
            ">": k > value,
            ">=": k >= value,
        }[op]
        node = node.search(q)
    return node


def sources(node: Container, url: str) -> list[CatalogSource]:
    """Each session of a search result as a rig.session.SessionSource (rig.catalog.remote): the
    commands read it through Tiled's client, node by node, not as a file."""
    from rig.catalog.remote import CatalogSource

    return [CatalogSource(url, key, entry) for key, entry in node.items()]
