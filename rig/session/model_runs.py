"""Model runs kept on disk: a model run is a pure function of its inputs, so its result is stored
under a digest of everything it depends on and reused by the next process that needs the same
run — the stroke plan of a protocol run again (rig.protocol.stroke), each step's U_model
(rig.run.model_u), the report's operating points (rig.offline.report_cache).

The key: SHA-256 over the caller's description of the run (its repr: parameters, conditions,
timing; floats as their exact repr), the caller's own source file, the contents of the `model`
package's source files, and the Python, numpy and numba versions. A change to any of them is a new key, never a stale hit.

Where: $RIG_MODEL_CACHE (a directory; `off` turns the cache off), else
$XDG_CACHE_HOME/meha-rig/model-runs, else ~/.cache/meha-rig/model-runs. One JSON file per run,
written atomically; an unreadable or unwritable entry is a miss, never an error.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import platform
import tempfile
from pathlib import Path

__all__ = ["CACHE_ENV", "OFF", "cache_dir", "model_digest", "run_key", "path", "get", "put"]

CACHE_ENV = "RIG_MODEL_CACHE"
OFF = "off"


def cache_dir() -> Path | None:
    """The cache directory ($RIG_MODEL_CACHE, the XDG cache, ~/.cache), None when turned off."""
    env = os.environ.get(CACHE_ENV, "").strip()
    if env.lower() == OFF:
        return None
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME", "").strip() or str(Path.home() / ".cache")
    return Path(base) / "meha-rig" / "model-runs"


@functools.lru_cache(maxsize=1)
def model_digest() -> str:
    """SHA-256 over the model package's sources and the versions its numbers depend on."""
    import model
    import numba
    import numpy

    h = hashlib.sha256()
    for f in sorted(Path(model.__file__).parent.glob("*.py")):
        h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    h.update(f"{platform.python_version()} {numpy.__version__} {numba.__version__}".encode())
    return h.hexdigest()


def run_key(description: str, *sources: str | Path) -> str:
    """The key of a run described by `description` (a repr of what it is a function of), made by
    the code in `sources` too (the caller's module: a change to how it uses the model is a new
    key)."""
    h = hashlib.sha256(f"{model_digest()}\n{description}".encode())
    for f in sources:
        h.update(b"\0" + Path(f).read_bytes())
    return h.hexdigest()


def path(key: str, root: Path) -> Path:
    """Where run `key` is kept under `root`."""
    return root / key[:2] / f"{key}.json"


def get(key: str, root: Path | None = None) -> dict | None:
    """The stored result of run `key` (a JSON object), or None (a miss, the cache off)."""
    root = cache_dir() if root is None else root
    if root is None:
        return None
    try:
        d = json.loads(path(key, root).read_text())
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) else None


def put(key: str, result: dict, root: Path | None = None) -> None:
    """Store run `key`'s result (atomically); a read-only or full cache is left as it is."""
    root = cache_dir() if root is None else root
    if root is None:
        return
    p = path(key, root)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=".tmp-", suffix=".json")
        with os.fdopen(fd, "w") as fh:
            json.dump(result, fh, allow_nan=True)
        os.replace(tmp, p)
    except (OSError, TypeError, ValueError):
        pass
