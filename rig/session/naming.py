"""Session file names and where they are: `<UTC start>_<protocol>.h5` (sanitised, never
overwriting: `_2`, `_3`, ... when the name is taken), the hidden `.part` file a session is set up
in before it gets its name, and the sessions of a directory.
"""

from __future__ import annotations

import datetime as _dt
import os
import re
import unicodedata
from pathlib import Path

import h5py

from rig.session.layout import LIBVER, MDC_BYTES, RECORDS_CHUNK_CACHE_BYTES


def sanitize_name(name: str, default: str = "session") -> str:
    """A safe file-name part: ASCII letters, digits, '_', '-', '.'; no path separators, no '..',
    no leading dot; at most 64 characters."""
    s = unicodedata.normalize("NFKD", str(name)).encode("ascii", "ignore").decode("ascii")
    s = re.sub(r"[^A-Za-z0-9_.-]+", "_", s)
    while ".." in s:
        s = s.replace("..", "_")
    s = s.strip("._-")[:64].rstrip("._-")
    return s or default


def session_filename(protocol_name: str, started: _dt.datetime, suffix: str = "") -> str:
    stamp = started.astimezone(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    return f"{stamp}_{sanitize_name(protocol_name)}{suffix}.h5"


def _free_name(
    d: Path, protocol_name: str, started: _dt.datetime, start: int = 1
) -> tuple[int, Path]:
    for k in range(start, 10_000):
        p = d / session_filename(protocol_name, started, "" if k == 1 else f"_{k}")
        if not p.exists():
            return k, p
    raise FileExistsError(f"no free session file name in {d}")


def create_part_file(d: Path, protocol_name: str, started: _dt.datetime) -> tuple[h5py.File, Path]:
    """Create the file under a hidden temporary name; `publish` gives it its real name once it
    is complete enough to survive a crash (SWMR on, flushed)."""
    for k in range(10_000):
        tmp = d / f".{session_filename(protocol_name, started)}.{os.getpid()}.{k}.part"
        try:
            # "x": create, fail if it exists (O_EXCL)
            f = h5py.File(tmp, "x", libver=LIBVER, rdcc_nbytes=RECORDS_CHUNK_CACHE_BYTES)
        except FileExistsError:
            continue
        except OSError:
            if tmp.exists():
                continue
            raise
        fixed_metadata_cache(f, MDC_BYTES)
        return f, tmp
    raise FileExistsError(f"cannot create a temporary file in {d}")


def fixed_metadata_cache(f: h5py.File, size: int) -> None:
    """HDF5's metadata cache of `f` held at `size` bytes: no adaptive growth (see MDC_BYTES)."""
    c = f.id.get_mdc_config()
    c.set_initial_size = True
    c.initial_size = c.max_size = int(size)
    c.min_size = int(size) // 2
    c.incr_mode = c.flash_incr_mode = c.decr_mode = 0  # H5C_incr__off, flash off, decr off
    f.id.set_mdc_config(c)


def publish(tmp: Path, protocol_name: str, started: _dt.datetime) -> Path:
    """Link the finished temporary file to its session name, never replacing a file."""
    k = 1
    while True:
        k, final = _free_name(tmp.parent, protocol_name, started, k)
        try:
            os.link(tmp, final)  # fails if `final` exists: no overwrite, no race
        except FileExistsError:
            k += 1
            continue
        except OSError:  # no hard links here: check, then rename
            if final.exists():
                k += 1
                continue
            os.rename(tmp, final)
            return final
        os.unlink(tmp)
        return final


def list_sessions(directory: str | os.PathLike = "sessions") -> list[Path]:
    d = Path(directory)
    if d.is_file():
        return [d]
    return sorted(p for p in d.glob("*.h5") if p.is_file())
