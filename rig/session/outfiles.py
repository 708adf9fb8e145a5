"""Output files created safely: never written through a symlink, never over a file by accident.

A sessions folder (or any folder we write into) may hold a name planted in advance: a symlink
`<time>_smoke.rrd -> victim` made the run overwrite the victim. Every file we make is therefore
created exclusively (O_CREAT|O_EXCL|O_NOFOLLOW: it fails on any existing name, a dangling
symlink included), or, when a library opens the file by name itself, made under a private
temporary directory beside it and then hard-linked to its name (link(2) fails if the name
exists and never follows a symlink there).

    fd = create_new(path)                        # an fd of a new, empty file
    write_new(path, text)                        # a new file with this content
    with library_file(path) as tmp: lib.save(tmp)  # a library's file, published at `path`
    replace_file(path, text)                     # a file the user named and may re-make:
                                                 # replaces the name, never what it points to
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

_NEW = (
    os.O_WRONLY
    | os.O_CREAT
    | os.O_EXCL
    | getattr(os, "O_NOFOLLOW", 0)
    | getattr(os, "O_CLOEXEC", 0)
)


class OutputExistsError(FileExistsError):
    """The output's name is taken (a file, a directory or a symlink): nothing was written."""

    def __init__(self, path: Path) -> None:
        kind = "a symlink" if path.is_symlink() else "a file" if path.exists() else "something"
        super().__init__(
            f"{path}: {kind} of that name exists already; not written (an output "
            f"is only ever created new, never through a symlink)"
        )
        self.path = path


def create_new(path: str | os.PathLike[str], mode: int = 0o644) -> int:
    """Create `path` as a new empty file and return its descriptor (open for writing).
    Raises OutputExistsError if the name exists in any form."""
    p = Path(path)
    try:
        return os.open(p, _NEW, mode)
    except FileExistsError:
        raise OutputExistsError(p) from None
    except OSError:
        # ELOOP: O_NOFOLLOW met a symlink (some systems report it instead of EEXIST)
        if p.is_symlink():
            raise OutputExistsError(p) from None
        raise


def write_new(path: str | os.PathLike[str], data: str | bytes, encoding: str = "utf-8") -> Path:
    """Write `data` to a new file `path` (never an existing name, never through a symlink)."""
    raw = data.encode(encoding) if isinstance(data, str) else data
    fd = create_new(path)
    with os.fdopen(fd, "wb") as f:
        f.write(raw)
    return Path(path)


def replace_file(path: str | os.PathLike[str], data: str | bytes, encoding: str = "utf-8") -> Path:
    """Write `data` to `path`, replacing what has that name: written to a new temporary file in
    the same folder, then renamed over the name. rename(2) replaces a symlink itself, never the
    file it points to; a reader sees the old file or the whole new one."""
    p = Path(path)
    raw = data.encode(encoding) if isinstance(data, str) else data
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".part", dir=p.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(raw)
        os.chmod(tmp, 0o644)
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return p


def publish(tmp: Path, final: Path) -> None:
    """Give the file `tmp` the name `final` (same folder's file system) unless that name exists:
    a hard link, or where there are none, the name claimed exclusively and then replaced."""
    try:
        os.link(tmp, final, follow_symlinks=False)
        return
    except FileExistsError:
        raise OutputExistsError(final) from None
    except OSError:
        pass  # no hard links here (some file systems)
    os.close(create_new(final))  # claim the name (fails if taken) ...
    os.replace(tmp, final)  # ... then put the file in its place


@contextlib.contextmanager
def library_file(path: str | os.PathLike[str]) -> Iterator[Path]:
    """For a library that opens its output by name (rerun's `save`): yields a path in a private
    temporary folder beside `path` (mode 0700, a name nobody else can plant), and once the body
    has created the file there, publishes it at `path` (OutputExistsError if the name is taken:
    then the library's file is left nameless and nothing else is touched). The library may keep
    writing through its open descriptor afterwards: both names are the same file."""
    final = Path(path)
    d = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))
    tmp = d / final.name
    try:
        yield tmp
        publish(tmp, final)
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        with contextlib.suppress(OSError):
            os.rmdir(d)


@contextlib.contextmanager
def replacing(paths_dir: str | os.PathLike[str]) -> Iterator[Path]:
    """For outputs a user names and may make again (exports): yields a private temporary folder
    (mode 0700) beside `paths_dir`'s files; the body writes its files there under their final
    names, and each is then renamed into `paths_dir`, replacing what has that name (rename(2)
    replaces a symlink itself, never the file it points to). Nothing is published if the body
    fails."""
    final_dir = Path(paths_dir)
    d = Path(tempfile.mkdtemp(prefix=".export.", dir=final_dir))
    try:
        yield d
        for f in sorted(d.iterdir()):
            os.replace(f, final_dir / f.name)
    finally:
        for f in d.iterdir() if d.exists() else ():
            with contextlib.suppress(OSError):
                f.unlink()
        with contextlib.suppress(OSError):
            os.rmdir(d)
