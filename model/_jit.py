"""The one place that decides how the model's physics is compiled.

Every physics function is a small numba `njit` function, compiled once and cached on disk
(`cache=True`), so the CLI starts fast. With NUMBA_DISABLE_JIT=1 the same functions run as plain
Python (used by the scipy baseline in benchmarks/model_speed.py).

`jit_inline` is for the kernel's small helpers (drive, bulk modulus, series flow, interpolation):
inlined at numba IR level into the right-hand side. The right-hand side itself is a plain `jit`
function called from the integrator's five sites: inlining it at IR level as well (five copies of
it, each with its own inlined helpers) made the first compile of the integrator take 18.8 s of a
cold `rig model point`'s 24 s; as a call it takes 3.4 s (the whole cold point 5-6 s), the results
are bit-identical and a run takes a few per cent longer (0.5 s simulated: 0.028 s against 0.027 s
on a quiet machine; benchmarks/compile.py, model_speed.py).

The functions the Python side calls are `Entry`s, each with the one signature it is called with:
`compile_entries` compiles them (or loads them from the disk cache) in a known order, reporting
each one, and `entry_status` says without compiling whether an entry is in memory, on disk or
neither. An `exclusive` entry accepts no other signature once compiled (a call with other types
is converted or refused, never silently compiled again).

Numba keys a function's disk cache on its own source file only: the integrator's cache holds the
stage functions it calls, compiled from other files, and outlived an edit of them (halving the
orifice coefficient in hydraulic.py left the flow unchanged). So the digest of every source file
the entries are compiled from is kept beside the cache (`SOURCES_STAMP`); when it differs the
entries' caches are dropped and compiled again, and until then they count as 'stale'.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal

from numba import njit
from numba.core import config as _numba_config
from numba.core.dispatcher import Dispatcher
from numba.core.types import Type

#: decorator for every physics function and the kernel
jit = njit(cache=True, nogil=True)
jit_inline = njit(cache=True, nogil=True, inline="always")
#: for the integrators' own loops, whose divisors are positive by construction (step sizes,
#: error scales): IEEE division without numba's zero check per division, which also kept LLVM
#: from vectorising the error norm's loop
jit_ieee = njit(cache=True, nogil=True, error_model="numpy")

Source = Literal["compiled", "cache", "memory", "python"]
Status = Literal["memory", "cache", "stale", "missing", "python"]

#: the file, in the cache directory, holding the digest of the sources the cache was compiled from
SOURCES_STAMP = "meha-model-sources.sha256"


#: `RIG_NUMBA_EXTENSIONS=off` (the `rig` command sets it for itself and its children): numba's
#: third-party extensions are not loaded. Before its first compile or cache load numba runs
#: every installed `numba_extensions` entry point (numba.core.entrypoints.init_all): for other
#: packages' types (awkward and sparse in the test environment, pulling pyarrow and pandas:
#: 0.34-0.36 CPU s in each process that loads the model, at load 3). The model uses none.
EXTENSIONS_ENV = "RIG_NUMBA_EXTENSIONS"


def skip_numba_extensions() -> bool:
    """Mark numba's extensions as loaded if EXTENSIONS_ENV says `off`; -> whether it did."""
    if os.environ.get(EXTENSIONS_ENV, "").lower() != "off":
        return False
    from numba.core import entrypoints

    if getattr(entrypoints, "_already_initialized", None) is False:  # (numba 0.59-0.68)
        entrypoints._already_initialized = True  # type: ignore[attr-defined]  # numba's own flag
    return True


skip_numba_extensions()  # (a child of the `rig` command: before any compile)


def jit_enabled() -> bool:
    """False with NUMBA_DISABLE_JIT=1 (the functions are plain Python: nothing to compile)."""
    return not _numba_config.DISABLE_JIT  # type: ignore[attr-defined]  # set at numba's import


@dataclass(frozen=True)
class Entry:
    """A compiled function the Python side calls, and the argument types it is called with."""

    name: str
    function: Callable[..., object]  # a numba dispatcher (plain Python with the JIT off)
    signature: tuple[Type, ...]
    exclusive: bool = False  # once compiled, refuse to compile any other signature


@dataclass(frozen=True)
class Progress:
    """One report of `compile_entries`: an entry is starting (done False) or finished."""

    name: str
    index: int  # 1-based position among `total`
    total: int
    done: bool
    source: Source | None  # how it became ready (None while starting)
    entry_s: float  # wall time spent on this entry (0 while starting)
    elapsed_s: float  # wall time since compile_entries began


def _dispatcher(e: Entry) -> Dispatcher | None:
    return e.function if isinstance(e.function, Dispatcher) else None


def sources_digest(sources: tuple[str, ...]) -> str:
    """SHA-256 over the contents of the source files, in a fixed order."""
    h = hashlib.sha256()
    for f in sorted(sources):
        h.update(Path(f).read_bytes())
    return h.hexdigest()


def _stamp_path(entries: tuple[Entry, ...]) -> Path | None:
    d = cache_dir(entries[0]) if entries else None
    return Path(d) / SOURCES_STAMP if d else None


def sources_fresh(entries: tuple[Entry, ...], sources: tuple[str, ...]) -> bool:
    """True if the disk cache was written from these very sources (its stamp matches)."""
    path = _stamp_path(entries)
    if path is None:
        return True
    try:
        return path.read_text().strip() == sources_digest(sources)
    except OSError:
        return False


def _record_sources(entries: tuple[Entry, ...], sources: tuple[str, ...]) -> None:
    path = _stamp_path(entries)
    if path is None:
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        # a temporary created exclusively (mkstemp: O_EXCL, never through a planted symlink)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "w") as f:
                f.write(sources_digest(sources) + "\n")
            os.replace(tmp, path)
        except OSError:
            os.unlink(tmp)
            raise
    except OSError:  # an unwritable cache: numba compiles in memory only anyway
        pass


def entry_status(e: Entry, fresh: bool = True) -> Status:
    """Where the entry's compiled code is: 'memory' (this process has it), 'cache' (in the disk
    cache for this machine, this numba and, if `fresh`, these sources), 'stale' (cached from
    other sources: it would be compiled again), 'missing' (it would be compiled) or 'python'
    (JIT disabled). Reads the cache's index only; compiles nothing."""
    d = _dispatcher(e)
    if d is None:
        return "python"
    if e.signature in d.overloads:
        return "memory"
    with contextlib.suppress(Exception):  # an unreadable or unknown cache counts as absent
        cache = d._cache  # type: ignore[attr-defined]  # numba's FunctionCache (private API)
        index = cache._cache_file._load_index()  # {} if absent or for another source
        data_name = index.get(cache._index_key(e.signature, d.targetctx.codegen()))  # type: ignore[attr-defined]
        if data_name and os.path.exists(cache._cache_file._data_path(data_name)):
            return "cache" if fresh else "stale"
    return "missing"


def cache_dir(e: Entry) -> str | None:
    """The directory numba caches this entry in (None with the JIT disabled)."""
    d = _dispatcher(e)
    if d is None:
        return None
    try:
        return str(d._cache.cache_path)  # type: ignore[attr-defined]  # private API
    except AttributeError:
        return None


_lock = threading.Lock()


def compile_entries(
    entries: tuple[Entry, ...],
    sources: tuple[str, ...],
    progress: Callable[[Progress], None] | None = None,
) -> tuple[Source, ...]:
    """Make every entry ready, in order: compile it for its signature, or load it from the disk
    cache if that was compiled from these `sources` (else drop it first). Numba writes the cache
    as each compile ends, so a process that exits right after leaves it behind. Returns how each
    entry became ready."""
    t0 = time.perf_counter()
    out: list[Source] = []
    n = len(entries)
    skip_numba_extensions()  # (the `rig` command's own process sets it after importing this)
    with _lock:
        stale = jit_enabled() and not sources_fresh(entries, sources)
        if stale:
            for e in entries:
                d = _dispatcher(e)
                if d is not None and e.signature not in d.overloads:
                    with contextlib.suppress(OSError):  # (unwritable: numba will not save either)
                        d._cache.flush()  # type: ignore[attr-defined]  # an empty index: the next compile writes afresh
        for k, e in enumerate(entries, 1):
            if progress:
                progress(Progress(e.name, k, n, False, None, 0.0, time.perf_counter() - t0))
            t1 = time.perf_counter()
            d = _dispatcher(e)
            if d is None:
                src: Source = "python"
            elif e.signature in d.overloads:
                src = "memory"
            else:
                hits = d.stats.cache_hits.get(e.signature, 0)  # type: ignore[call-overload]  # keyed by signature
                d.compile(e.signature)
                now = d.stats.cache_hits.get(e.signature, 0)  # type: ignore[call-overload]
                src = "cache" if now > hits else "compiled"
            if d is not None and e.exclusive:
                d.disable_compile()
            out.append(src)
            if progress:
                t2 = time.perf_counter()
                progress(Progress(e.name, k, n, True, src, t2 - t1, t2 - t0))
        if stale:
            _record_sources(entries, sources)
    return tuple(out)
