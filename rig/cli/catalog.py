"""`rig catalog serve [DIR ...]`: the sessions served by Tiled (rig/catalog; docs/catalog.md);
`rig catalog register DIR|FILE ...`: register sessions already on disk; `rig catalog search`:
the sessions a --where query finds. Also the registration `rig run --catalog`, `rig sessions
--catalog` and `rig recover --catalog` do."""

from __future__ import annotations

import functools
import signal
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import click

from rig.cli.errors import RigUsageError

if TYPE_CHECKING:
    from rig.catalog.remote import CatalogSource

#: a command's function, as click's decorators take and give it back
F = TypeVar("F", bound=Callable[..., object])
T = TypeVar("T")

#: the catalog's URL and API key, for every command that takes one
URL_ENV = "RIG_CATALOG"
KEY_ENV = "TILED_API_KEY"
#: the click context's record of a command's --catalog URL and --where EXPR
QUERY_META = "rig.catalog.query"


def catalog_option(
    required: bool = False, help_text: str = "The catalog's URL."
) -> Callable[[F], F]:
    return click.option(
        "--catalog",
        "catalog",
        metavar="URL",
        default=None,
        envvar=URL_ENV,
        required=required,
        help=f"{help_text} [env: {URL_ENV}]",
    )


def api_key_option() -> Callable[[F], F]:
    return click.option(
        "--api-key",
        "api_key",
        metavar="KEY",
        default=None,
        envvar=KEY_ENV,
        help=f"The catalog's API key (Tiled's; default: catalog.key beside the sessions "
        f"folder, for `serve`). [env: {KEY_ENV}]",
    )


@click.group("catalog")
def catalog() -> None:
    """One catalog of the sessions of many benches, served by Tiled (docs/catalog.md)."""


@catalog.command("serve")
@click.argument("dirs", nargs=-1, metavar="[DIR ...]", type=click.Path(file_okay=False))
@click.option(
    "--database",
    metavar="URL",
    default=None,
    help="The catalog's database: postgresql://user@host/db for a shared one "
    "(default: SQLite, catalog.db beside the first DIR).",
)
@click.option(
    "--host",
    default="127.0.0.1",
    show_default=True,
    help="The address to listen on (0.0.0.0: the lab's network; keep the API key).",
)
@click.option("--port", default=8765, show_default=True, type=click.IntRange(1, 65535))
@api_key_option()
def serve(
    dirs: Sequence[str], database: str | None, host: str, port: int, api_key: str | None
) -> None:
    """Serve the sessions in DIR ... (default: sessions/) through Tiled until Ctrl-C. The files
    stay where they are: Tiled reads them there (it serves files under these folders only)."""
    from rig.catalog import server as srv

    folders = [Path(d) for d in (dirs or ("sessions",))]
    for d in folders:
        if not d.is_dir():
            raise RigUsageError(f"no such directory: {d}")
    db = srv.database_uri(database) if database else srv.default_database(folders)
    keyf = srv.key_file(folders)
    key = api_key or srv.load_or_make_key(keyf)
    cfg = srv.write_config(folders[0].resolve().parent / "catalog.yml", db, folders, host, port)
    url = f"http://{host}:{port}"
    click.echo(f"catalog   {db}")
    click.echo(f"serving   {', '.join(str(d.resolve()) for d in folders)} at {url}")
    click.echo(f"api key   {'given' if api_key else keyf}  (Tiled configuration: {cfg})")
    proc = srv.start(cfg, key)
    signal.signal(signal.SIGTERM, _interrupt)  # SIGTERM as Ctrl-C: Tiled is stopped with us
    try:
        srv.wait_ready(url, proc)
        click.echo(f"ready     rig catalog register DIR --catalog {url}")
        proc.wait()
    except KeyboardInterrupt:
        pass
    except RuntimeError as e:
        raise RigUsageError(str(e)) from None
    finally:
        srv.stop(proc)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _session_files(items: Iterable[str]) -> list[Path]:
    from rig import session as S

    out: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            out.extend(S.list_sessions(p))
        elif p.is_file():
            out.append(p)
        else:
            raise RigUsageError(f"{p}: no such session file or directory")
    return out


def report(results: Iterable[object]) -> None:
    for r in results:
        path, outcome, detail = r.path, r.outcome, r.detail  # type: ignore[attr-defined]
        if outcome == "pending":
            click.echo(
                f"catalog   {path.name}: not registered ({detail}); left pending: "
                f"`rig catalog register {path.parent}` registers it later"
            )
        elif outcome == "refused":
            click.echo(f"catalog   {path.name}: not registered: {detail}", err=True)
        else:
            click.echo(f"catalog   {path.name}: {outcome}")


def register_with_pending(
    url: str | None, files: Sequence[Path], dirs: Sequence[Path], api_key: str | None
) -> list[object]:
    """Register `files` in `url` and every pending session in `dirs` (in the URL it waits
    for); the outcomes, printed."""
    from rig.catalog import client as C

    results: list[object] = []
    if url and files:
        results += C.register_paths(url, files, api_key)
    waiting: dict[str, list[Path]] = {}
    for p, want in C.pending_sessions(dirs):
        if p not in files and p.is_file():
            waiting.setdefault(want or url or "", []).append(p)
    for want, ps in waiting.items():
        if want:
            results += C.register_paths(want, ps, api_key)
    report(results)
    return results


@catalog.command("register")
@click.argument("items", nargs=-1, required=True, metavar="DIR|FILE ...")
@catalog_option(required=True)
@api_key_option()
def register(items: Sequence[str], catalog: str, api_key: str | None) -> None:
    """Register the sessions in DIR (or the FILEs) where they lie: nothing is copied or
    changed; a session already registered and unchanged is left as it is. Also the sessions
    left pending there (a catalog that was down). Exit code 1 if any is left pending."""
    files = _session_files(items)
    dirs = sorted({p.parent for p in files} | {Path(i) for i in items if Path(i).is_dir()})
    res = register_with_pending(catalog, files, dirs, api_key)
    if any(getattr(r, "outcome", "") == "pending" for r in res):
        raise SystemExit(1)


@catalog.command("search")
@click.option(
    "--where",
    "where",
    default=None,
    metavar="EXPR",
    help="e.g. \"protocol == 'smoke' and rig == 'bench-2'\" (metadata names: docs/catalog.md).",
)
@catalog_option(required=True)
@api_key_option()
def search(where: str | None, catalog: str, api_key: str | None) -> None:
    """List the catalog's sessions that --where finds: entry, protocol, rig, status, start."""
    for key, md in search_entries(catalog, where, api_key):
        click.echo(
            f"{key}  {md.get('protocol')}  {md.get('rig')}  {md.get('status')}  {md.get('started')}"
        )


def search_entries(url: str, where: str | None, api_key: str | None) -> list[tuple[str, dict]]:
    from rig.catalog import client as C

    try:
        node = C.search(C.connect(url, api_key), where)
        return [(k, dict(v.metadata)) for k, v in node.items()]
    except (C.CatalogError, C.QueryError) as e:
        raise RigUsageError(str(e)) from None


def fetch_from_catalog(url: str, where: str | None, api_key: str | None) -> list[CatalogSource]:
    """The sessions --where finds, as sources read through Tiled (for trend, report, fit,
    export: rig.catalog.remote)."""
    from rig.catalog import client as C

    try:
        found = C.sources(C.search(C.connect(url, api_key), where), url)
    except (C.CatalogError, C.QueryError) as e:
        raise RigUsageError(str(e)) from None
    if not found:
        raise RigUsageError(f"--where {where!r}: no session in the catalog {url} matches")
    return found


def catalog_query_options(
    arg: str = "sessions", one: bool = False, as_type: Callable[[str], object] = str
) -> Callable[[Callable[..., T]], Callable[..., T]]:
    """--catalog URL, --where EXPR, --api-key KEY on a command that reads sessions: with
    --catalog, its `arg` (the session files) becomes the sessions --where finds, read through
    Tiled (`one`: the command takes one session, and --where must find exactly one)."""

    def wrap(f: Callable[..., T]) -> Callable[..., T]:
        @functools.wraps(f)
        def inner(
            *a: object, catalog: str | None, where: str | None, api_key: str | None, **kw: Any
        ) -> T:
            given = kw[arg]
            given = ([given] if given else []) if one else list(given)
            found = sessions_or_query(given, catalog, where, api_key)
            if catalog:  # what the command records of where its sessions came from
                click.get_current_context().meta[QUERY_META] = (catalog, where)
            if one and len(found) != 1:
                raise RigUsageError(f"--where: {len(found)} sessions match; this command takes one")
            from rig.session.source import SessionSource

            typed = [p if isinstance(p, SessionSource) else as_type(p) for p in found]
            kw[arg] = typed[0] if one else tuple(typed)
            return f(*a, **kw)

        g = click.option(
            "--where",
            "where",
            default=None,
            metavar="EXPR",
            help="With --catalog: which sessions, e.g. \"protocol == 'smoke' and rig == "
            "'bench-2'\" (all of them without it).",
        )(inner)
        g = api_key_option()(g)
        return catalog_option(help_text="Read the sessions from this catalog (rig catalog).")(g)

    return wrap


def sessions_or_query(
    sessions: Sequence[str], catalog: str | None, where: str | None, api_key: str | None
) -> list[str] | list[CatalogSource]:
    """The files given, or (--catalog) the sessions --where finds, read through Tiled."""
    if catalog and sessions:
        raise RigUsageError("give session files or --catalog (with --where), not both")
    if not catalog:
        if where:
            raise RigUsageError("--where needs --catalog URL")
        if not sessions:
            raise RigUsageError("no session given: SESSION.h5 ... or --catalog URL --where EXPR")
        return list(sessions)
    return fetch_from_catalog(catalog, where, api_key)


def register_after_run(path: Path | None) -> None:
    """`rig run --catalog URL`: the session registered as the run ends (never stops the run:
    a catalog that is down leaves it pending, said so)."""
    ctx = click.get_current_context(silent=True)
    url = ctx.meta.get("rig.catalog") if ctx else None
    if not url or path is None:
        return
    try:
        register_with_pending(url, [Path(path)], [Path(path).parent], None)
    except Exception as e:  # noqa: BLE001 - the run has ended and its session is kept: say so
        click.echo(
            f"catalog   {Path(path).name}: not registered ({type(e).__name__}: {e}); "
            f"`rig catalog register {Path(path).parent} --catalog {url}` registers it"
        )
