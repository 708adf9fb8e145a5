"""`rig catalog serve`: the Tiled server of a catalog, started as Tiled's own command
(`python -m tiled serve config FILE`) with a configuration written here: Tiled's catalog on
SQLite beside the sessions folder (or on the PostgreSQL given), the sessions' folders as its
readable storage, this package's adapter for the session media type, one API key (Tiled's
single-user key), bound to 127.0.0.1 unless told otherwise. No server code of our own."""

from __future__ import annotations

import os
import secrets
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import yaml

from rig.catalog.meta import MIMETYPE

DEFAULT_PORT = 8765
KEY_ENV = "TILED_SINGLE_USER_API_KEY"


def default_database(dirs: Sequence[Path]) -> str:
    """The embedded catalog: catalog.db beside the (first) sessions folder."""
    return f"sqlite:///{dirs[0].resolve().parent / 'catalog.db'}"


def database_uri(text: str) -> str:
    """A database URL as Tiled takes it (a plain file path: SQLite)."""
    if "://" in text:
        return text
    return f"sqlite:///{Path(text).resolve()}"


def config(database: str, dirs: Sequence[Path], host: str, port: int) -> dict:
    """Tiled's service configuration (the key is read from the environment: $KEY_ENV)."""
    return {
        "trees": [
            {
                "path": "/",
                "tree": "catalog",
                "args": {
                    "uri": database,
                    "readable_storage": [str(d.resolve()) for d in dirs],
                    "init_if_not_exists": True,
                    "adapters_by_mimetype": {MIMETYPE: "rig.catalog.adapter:SessionAdapter"},
                },
            }
        ],
        "authentication": {"single_user_api_key": f"${KEY_ENV}"},
        "uvicorn": {"host": host, "port": port},
    }


def key_file(dirs: Sequence[Path]) -> Path:
    return dirs[0].resolve().parent / "catalog.key"


def load_or_make_key(path: Path) -> str:
    """The catalog's API key from `path` (made once, readable by its owner only)."""
    if path.is_file():
        return path.read_text().strip()
    key = secrets.token_hex(32)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key + "\n")
    return key


def write_config(path: Path, database: str, dirs: Sequence[Path], host: str, port: int) -> Path:
    path.write_text(
        "# written by `rig catalog serve` (rig/catalog/server.py): Tiled's service configuration\n"
        + yaml.safe_dump(config(database, dirs, host, port), sort_keys=False)
    )
    return path


def command(config_path: Path) -> list[str]:
    return [sys.executable, "-m", "tiled", "serve", "config", str(config_path)]


def start(config_path: Path, api_key: str, log: Path | None = None) -> subprocess.Popen[bytes]:
    """Start Tiled on the configuration (its own process group: stop with `stop`)."""
    # the server only reads: every HDF5 open without file locks, our adapter's and the session
    # reader's alike (HDF5 refuses a second open of a file with other locking flags, as two
    # threads serving one session's nodes did)
    env = dict(os.environ, **{KEY_ENV: api_key, "HDF5_USE_FILE_LOCKING": "FALSE"})
    with open(log if log else os.devnull, "ab") as out:  # the child keeps its own copy
        return subprocess.Popen(
            command(config_path),
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )


def wait_ready(url: str, proc: subprocess.Popen[bytes], budget_s: float = 60.0) -> None:
    """Return once Tiled answers at `url`; RuntimeError if it exits or the budget passes."""
    import httpx

    end = time.monotonic() + budget_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"tiled exited with code {proc.returncode} before serving {url}")
        try:
            if httpx.get(f"{url.rstrip('/')}/api/v1/", timeout=2.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise RuntimeError(f"tiled did not answer at {url} within {budget_s:.0f} s")


def stop(proc: subprocess.Popen[bytes]) -> None:
    import signal

    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
