"""A session file's size and the disk's room for it: the estimate a run checks before it starts,
the free-space check, the reserve file the writer keeps to close a session on a full disk, the
last resort of closing a file HDF5 can no longer flush, and the compaction after close (SWMR
never reuses the space of rewritten chunks).

A full disk: the writer checks the free space at every flush and keeps a small reserve file
beside the session; when space runs out it closes the session (`failed`, valid up to that
flush) and raises `SessionDiskFull`. `estimate_session_bytes` and `check_free_space` let a run
check before it starts.
"""

from __future__ import annotations

import contextlib
import errno as _errno
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import h5py

from rig.session.layout import (
    LIBVER,
    RESERVE_BYTES,
    Clock,
    SessionDiskFull,
    _step_dict,
    _step_seconds,
    storage_dtype,
)

#: per step and channel group: object headers, chunk index, attributes (measured: ~1.1 kB)
_OBJECT_BYTES = 1500
#: the file's fixed part: superblock, root attributes, /state, /summary, /events (measured ~40 kB)
_FIXED_BYTES = 64 << 10
#: the last step's group stays open to the safe state: this much more of every series
_TAIL_S = 5.0


def estimate_session_bytes(
    steps: Sequence[Any],
    clocks: Mapping[str, Clock],
    model: Sequence[str] = (),
    residual: Sequence[str] = (),
    texts_bytes: int = 0,
) -> int:
    """An upper bound of a session file's size [bytes] from the plan's steps (settle_s +
    measure_s each), the clocks' rates and channels, and the twin's model / residual channels:
    every sample at its stored width uncompressed (compression only shrinks it; a chunk
    rewritten at each flush leaves at most that much again, reclaimed as the file grows) plus
    each object's overhead and the stored texts."""
    sd = [_step_dict(s) for s in steps]
    total_s = sum(_step_seconds(s) for s in sd) + _TAIL_S
    per_s = 0.0
    n_groups = 0
    for ck in clocks.values():
        for kinds, names in (
            (1, ck.channels),
            (2, [c for c in ck.channels if c in model or c in residual]),
        ):
            if not names:
                continue
            per_s += ck.rate_hz * 16  # a stamp: int64 tick + float64 rest (times.py)
            for c in names:
                k = (c in model) + (c in residual) if kinds == 2 else 1
                per_s += ck.rate_hz * k * (int(storage_dtype(c)[1]) + 1)  # value + valid
                n_groups += k
    n_groups = (n_groups + 2 * len(clocks)) * max(1, len(sd))
    return int(_FIXED_BYTES + texts_bytes + n_groups * _OBJECT_BYTES + 2 * per_s * total_s)


@dataclass(frozen=True)
class FreeSpace:
    directory: Path
    free_bytes: int
    needed_bytes: int

    @property
    def ok(self) -> bool:
        return self.free_bytes >= self.needed_bytes

    @property
    def message(self) -> str:
        mb = 1 << 20
        return (
            f"{self.directory}: {self.free_bytes / mb:.1f} MB free, the session needs up to "
            f"{self.needed_bytes / mb:.1f} MB" + ("" if self.ok else ": not enough space")
        )


def check_free_space(directory: str | os.PathLike, needed_bytes: int) -> FreeSpace:
    """Free space in `directory` (the nearest existing parent if it does not exist yet) against
    needed_bytes plus the writer's reserve; `.ok` and `.message` say whether a run fits."""
    d = Path(directory)
    probe = d
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    st = os.statvfs(probe)
    return FreeSpace(d, int(st.f_bavail * st.f_frsize), int(needed_bytes) + RESERVE_BYTES)


#: the records appended a row or a message at a time in small chunks (so that each append
#: rewrites little under SWMR): rewritten at compaction in chunks of up to REPACK_CHUNK_BYTES,
#: deflated at level 9. /event_text's JSON deflated 4096 bytes at a time was 116 kB of a
#: sweep_200Hz session; whole, at level 9, 92 kB (measured 2026-12-25)
REPACKED = ("event_text", "events", "summary")
REPACK_CHUNK_BYTES = 1 << 20
REPACK_LEVEL = 9


def _repack(ds: h5py.Dataset, dst: h5py.File, name: str) -> None:
    """Dataset ds (1-D) copied to dst/name with the same type, shape, filters and attributes, in
    chunks of up to REPACK_CHUNK_BYTES at deflate level REPACK_LEVEL."""
    n = ds.shape[0]
    chunk = max(1, min(n, REPACK_CHUNK_BYTES // max(1, ds.dtype.itemsize)))
    out = dst.create_dataset(
        name,
        shape=ds.shape,
        maxshape=(None,),
        chunks=(chunk,),
        dtype=ds.dtype,
        shuffle=ds.shuffle,
        compression="gzip",
        compression_opts=REPACK_LEVEL,
        fletcher32=ds.fletcher32,
        track_times=False,
    )
    for k in range(0, n, chunk):
        out[k : k + chunk] = ds[k : k + chunk]
    for key, value in ds.attrs.items():
        out.attrs[key] = value


def compact_file(path: Path) -> bool:
    """Rewrite a closed session without the dead space of its rewritten chunks (SWMR never
    reuses it): every object copied as it is (HDF5's object copy: the compressed chunks move
    unchanged), but the small appended records (REPACKED), rewritten in large chunks, into a
    hidden file, which then replaces the session by an atomic rename. A crash
    meanwhile leaves the session as it was (and a hidden .part file); so does too little free
    space. Returns whether it compacted."""
    tmp = path.parent / f".{path.name}.{os.getpid()}.compact.part"
    try:
        st = os.statvfs(path.parent)
        if st.f_bavail * st.f_frsize < path.stat().st_size + (1 << 20):
            return False
        with h5py.File(path, "r") as src, h5py.File(tmp, "x", libver=LIBVER) as dst:
            for k in src.attrs:
                dst.attrs[k] = src.attrs[k]
            for name in src:
                if name in REPACKED and isinstance(src[name], h5py.Dataset):
                    _repack(src[name], dst, name)
                else:
                    src.copy(src[name], dst, name=name)
        with tmp.open("rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        try:
            fd = os.open(path.parent, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError:
            pass
        return True
    except (OSError, RuntimeError, ValueError):
        tmp.unlink(missing_ok=True)
        return False


def _is_enospc(e: BaseException) -> bool:
    if isinstance(e, OSError) and e.errno == _errno.ENOSPC:
        return True
    text = str(e)
    return "errno = 28" in text or "No space left" in text


# --------------------------------------------------------------------------------------------


def make_reserve(path: Path, nbytes: int) -> Path | None:
    """A hidden file of nbytes beside the session `path`, given back when the disk fills so that
    the session can still be closed (its last state and HDF5's metadata need some room)."""
    if nbytes <= 0:
        return None
    r = path.parent / f".{path.name}.reserve"
    try:
        fd = os.open(r, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError:
        return None
    try:
        os.posix_fallocate(fd, 0, nbytes)
    except OSError:
        os.close(fd)
        r.unlink(missing_ok=True)
        return None
    os.close(fd)
    return r


class DiskRoom:
    """The room a writer keeps on its disk: a reserve file beside the session (given back to
    close it when the disk fills), and how much the file grows between flushes: the session
    stops when less than four flushes' worth of growth and 64 kB (the last state and HDF5's
    metadata) are free."""

    def __init__(self, directory: Path, path: Path, reserve_bytes: int) -> None:
        self.directory, self.path = directory, path
        self.reserve = make_reserve(path, reserve_bytes)
        self.growth = 0
        self.size_at_flush = self.file_size()

    def file_size(self) -> int:
        try:
            return self.path.stat().st_size
        except OSError:
            return 0

    def needed(self) -> int:
        return 4 * self.growth + (64 << 10)

    def enough(self) -> bool:
        try:
            st = os.statvfs(self.directory)
        except OSError:
            return True
        return st.f_bavail * st.f_frsize >= self.needed()

    def flushed(self) -> None:
        size = self.file_size()
        self.growth = max(size - self.size_at_flush, self.growth // 2)
        self.size_at_flush = size

    def give_back(self) -> None:
        if self.reserve is not None:
            self.reserve.unlink(missing_ok=True)
            self.reserve = None


def _vfd_handle(f: h5py.File) -> int:
    try:
        return int(f.id.get_vfd_handle())
    except Exception:  # noqa: BLE001
        return -1


def _to_devnull(fd: int) -> bool:
    if fd < 0:
        return False
    null = os.open(os.devnull, os.O_RDWR)
    try:
        os.dup2(null, fd)
    finally:
        os.close(null)
    return True


def release_file(f: h5py.File, drop_objects: Callable[[], None]) -> None:
    """Close a file on a full disk. `drop_objects()` first lets go of every identifier of the
    file the writer holds, then the file is closed: nothing of it is left for h5py to close at
    exit (a file whose flush failed, closed there, crashed the interpreter with SIGSEGV). If HDF5
    still cannot flush (the disk is full even after the reserve went), its descriptor is first
    pointed at /dev/null, so that closing completes (what it writes goes nowhere): the file on
    disk stays as its last flush left it (SWMR keeps a partly flushed file readable), its SWMR
    flag set, as after a crash."""
    fd = _vfd_handle(f)
    try:
        f.flush()
        redirected = False
    except Exception:  # noqa: BLE001 - no room even for that
        redirected = _to_devnull(fd)
    drop_objects()
    with contextlib.suppress(Exception):  # still no room: redirected, closed again below
        f.close()
        return
    if not redirected and _to_devnull(fd):
        with contextlib.suppress(Exception):  # nothing more can be done for it
            f.close()


def abandon_file(f: h5py.File, path: Path, directory: Path, e: BaseException) -> None:
    """A new session file whose setting up failed (with e): closed and removed; a full disk
    said as SessionDiskFull."""
    with contextlib.suppress(Exception):  # the error that got us here is the one to report
        f.close()
    try:
        path.unlink()
    except OSError:
        pass
    if isinstance(e, (OSError, RuntimeError)) and _is_enospc(e):
        raise SessionDiskFull(directory, path, -1) from None
