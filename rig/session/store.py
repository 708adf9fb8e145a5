"""Session files (HDF5): a crash-safe writer and a reader. The layout is in docs/sessions.md.

Writer (used by the runner; one thread writes, an internal thread flushes):

    w = SessionWriter.from_plan(plan, channels={"p_h": "Pa", ...}, directory="sessions",
                                rig_text=..., params_text=..., results={"flow_mean_m3_s": "m^3/s"})
    w.begin_step(0, t_s=rig_time)
    w.write_block(0, "channels", "p_h", t, value, valid)      # or w.write(0, block)
    w.end_step(0, "completed", results={"flow_mean_m3_s": 1.9e-5}, t_s=rig_time)
    w.close("completed")                                      # or "aborted"/"failed", reason

The file is written under SWMR (single writer, multiple readers): every group and dataset is
created from the plan before SWMR is switched on (through h5py's low-level API, with shared
property lists: a few thousand objects in ~0.1 s, see benchmarks/session.py), data are appended
to chunked, resizable datasets (each step's opened at its first write), and the file is flushed
at least once a second. A `kill -9` leaves a file that opens
(h5py needs swmr=True for it; `open()` does that) with every completed step and all data up to
the last flush. Attributes cannot be changed under SWMR, so what changes while running (the
session status, the current step, the step results) lives in small datasets: `/state`,
`/summary` and `/events`. The root attributes are brought up to date when the file is closed.

Compact (docs/sessions.md, "Storage"): every series is chunked to its step's expected length
(from the plan's durations and the channel's rate), shuffled and deflated, with a fletcher32
checksum (a corrupted chunk is a read error, never a wrong value); values are stored in the
width of their source (float32 for the rig's 32-bit sensors), and the channels stamped on one
clock (the CAN SYNC, the flow meter's polls) share one float64 time dataset per step (each
channel's `time` is a hard link to it). The file is written with the HDF5 1.10 format
(`libver=("v110", "v110")`, the lowest SWMR allows), so HDF5 1.10 tools read it.

A full disk: the writer checks the free space at every flush and keeps a small reserve file
beside the session; when space runs out it closes the session (`failed`, valid up to that
flush) and raises `SessionDiskFull`. `estimate_session_bytes` and `check_free_space` let a run
check before it starts.

Reader:

    s = rig.session.open(path)      # also opens files left by a crash
    s.meta, s.status, s.steps, s.step(3) -> DataFrame, s.summary -> DataFrame, s.events

A file left by a crash keeps HDF5's "open for SWMR writing" flag, which plain HDF5 readers
refuse: `recover(path)` clears it once the writer is gone (`rig recover`, `rig sessions`).
Untrusted files (truncated, corrupted, foreign) give `SessionFileError`, one line naming the file.
"""
from __future__ import annotations

import datetime as _dt
import errno as _errno
import hashlib
import json
import math
import os
import re
import socket
import subprocess
import sys
import threading
import time
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import h5py
import numpy as np
import pandas as pd
from h5py import h5d, h5g, h5p, h5s, h5t

__all__ = ["SessionWriter", "Session", "StepInfo", "Channel", "Clock", "open", "list_sessions",
           "sanitize_name", "session_filename", "LAYOUT_VERSION", "STATUSES", "STEP_STATUSES",
           "KINDS", "SessionFileError", "SessionDiskFull", "default_clocks", "recover",
           "RecoverResult", "estimate_session_bytes", "check_free_space", "FreeSpace",
           "clean_stale_parts", "open_or_raise",
           "superblock", "Superblock"]

#: 2: /events rows point into /event_text for their full message; 3: compact storage (values in
#: their source's width, one time dataset per clock, shuffle + deflate + fletcher32, HDF5 1.10)
LAYOUT_VERSION = 3
#: the HDF5 format bounds the writer uses: the lowest that SWMR allows (HDF5 1.10 reads it)
LIBVER = ("v110", "v110")
#: deflate level of every series (1-9): 4 compresses within a few % of 9 at about 3x its speed
DEFLATE_LEVEL = 4
#: no chunk longer than this (samples)
MAX_CHUNK_SAMPLES = 16384
#: nor longer than this much of its clock's time: a chunk is rewritten at every flush while it
#: fills, and under SWMR HDF5 never reuses the space of the old copy (readers may still be
#: reading it), so the file grows by each partial copy until `close` compacts it
MAX_CHUNK_S = 2.0
#: the chunk's length is the step's expected samples times this (a step runs a little over)
CHUNK_MARGIN = 1.05
#: a channel whose rate is not known (no clock declares one) is sized as if sampled at this
DEFAULT_RATE_HZ = 1000.0
#: bytes the writer keeps in reserve (a file beside the session) to close it on a full disk
RESERVE_BYTES = 1 << 20
#: final statuses a session can be closed with ("running" is the status while it is written)
STATUSES = ("completed", "completed_with_invalid_data", "aborted", "failed")
#: how a step can end
STEP_STATUSES = ("completed", "invalid_data", "aborted", "failed", "incomplete")
#: kinds of per-step data: measured channels, the live twin's predictions, residuals
KINDS = ("channels", "model", "residual")
#: a session whose writer has not updated /state for this long is reported as crashed
HEARTBEAT_STALE_S = 10.0

_S_STATUS, _S_REASON, _S_TIME, _S_KIND, _S_MSG = 32, 256, 32, 32, 256
_CHANNEL_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.+-]{0,63}$")

_STATE_DT = np.dtype([("status", f"S{_S_STATUS}"), ("reason", f"S{_S_REASON}"),
                      ("started", f"S{_S_TIME}"), ("ended", f"S{_S_TIME}"),
                      ("updated", f"S{_S_TIME}"), ("current_step", "i4"),
                      ("steps_done", "i4"), ("samples", "i8")])
_EVENT_DT = np.dtype([("t_s", "f8"), ("time", f"S{_S_TIME}"), ("step", "i4"),
                      ("kind", f"S{_S_KIND}"), ("message", f"S{_S_MSG}"),
                      ("text_offset", "i8"), ("text_bytes", "i8")])
#: setpoint/duration keys of a step, in the order of the summary's columns
_STEP_NUMERIC = ("frequency_hz", "vpp_v", "bias_v", "accumulator_pa", "load_kg",
                 "ramp_s", "settle_s", "measure_s")


# --------------------------------------------------------------------------------------------
# errors, clocks, storage widths

class SessionFileError(ValueError):
    """A file that cannot be read as a session (not HDF5, truncated, corrupted, not ours): the
    message is one line and names the file."""


class SessionDiskFull(OSError):
    """The disk filled while a session was written: the file was closed (status `failed`) and
    holds everything up to its last flush; `path` is the session, `step` the last step in it."""

    def __init__(self, directory: Path, path: Path, step: int) -> None:
        kept = (f"session kept up to step {step}" if step >= 0 else
                "session kept, before its first step" if path.exists() else "no session written")
        super().__init__(_errno.ENOSPC, f"no space left on {directory}: {kept}")
        self.directory, self.path, self.step = directory, path, step

    def __str__(self) -> str:
        return str(self.strerror)


@dataclass(frozen=True)
class Clock:
    """Channels stamped on one clock (every sample k of each at the same instant): they share one
    time dataset per step. rate_hz sizes the chunks and the estimate of the file's size."""
    rate_hz: float
    channels: tuple[str, ...]


#: the rig's channels and the width of their sources: every CAN sensor delivers 32 bits or less
#: (CiA 404 REAL32, INT32 with decimals, WIKA INT32; CiA 406 INT32 position / velocity; CiA 401
#: INT32 or INT16) and the flow meter's registers are REAL32. float32 holds each exactly (a
#: REAL32, an INT16) or to 2^-24 of its value (an INT32 count above 2^24, a calibrated value),
#: below every sensor's resolution; the model and residual series are float32 as well (the model's
#: own tolerance, >= 1e-6 relative, is far above float32's 6e-8).
def _rig_channels() -> tuple[dict[str, str], dict[str, str]]:
    from drivers.rigfile import CAN_CHANNELS, FLOW_CHANNELS
    return dict(CAN_CHANNELS), dict(FLOW_CHANNELS)


def default_clocks(channels: Mapping[str, str] | Sequence[str], sync_hz: float = 1000.0,
                   poll_hz: float = 15.0) -> dict[str, Clock]:
    """The rig's clocks among `channels`: `can` (every CAN sensor, stamped with its SYNC,
    sync_hz) and `flow` (the flow meter's polls, poll_hz); other channels have a clock each."""
    can, flow = _rig_channels()
    names = list(channels)
    out = {}
    for cname, table, rate in (("can", can, sync_hz), ("flow", flow, poll_hz)):
        members = tuple(n for n in names if n in table)
        if members:
            out[cname] = Clock(float(rate), members)
    return out


def storage_dtype(name: str, dtypes: Mapping[str, str] | None = None) -> str:
    """The stored width of channel `name`: `dtypes[name]` if given, float32 for the rig's own
    channels (32-bit sources, see above), float64 for anything else."""
    if dtypes and name in dtypes:
        dt = np.dtype(dtypes[name])
        if dt.kind != "f" or dt.itemsize not in (4, 8):
            raise ValueError(f"channel {name!r}: dtype {dtypes[name]!r}: allowed are float32 "
                             f"(f4) and float64 (f8)")
        return f"f{dt.itemsize}"
    can, flow = _rig_channels()
    return "f4" if name in can or name in flow else "f8"


def _step_seconds(step: Mapping[str, Any]) -> float:
    """A step's expected length: settle + measure (its ramp runs within the settle)."""
    total = 0.0
    for k in ("settle_s", "measure_s"):
        v = step.get(k)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0:
            total += float(v)
    return total


def chunk_samples_for(seconds: float, rate_hz: float, max_samples: int = MAX_CHUNK_SAMPLES) -> int:
    """A series' chunk: its step's expected samples (plus CHUNK_MARGIN), at most max_samples;
    max_samples when the step's length is not known."""
    cap = max(16, min(int(max_samples), int(math.ceil(MAX_CHUNK_S * rate_hz))))
    if not seconds > 0:
        return cap
    n = int(math.ceil(seconds * rate_hz * CHUNK_MARGIN)) + 16
    max_samples = cap
    return max(16, min(int(max_samples), n))


# --------------------------------------------------------------------------------------------
# the file's superblock: checked before HDF5 sees a file, cleared after a crash

_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_FLAG_WRITE, _FLAG_SWMR = 0x01, 0x04     # superblock v2/v3 status flags (file open for write, SWMR)


@dataclass(frozen=True)
class Superblock:
    offset: int          # where the superblock starts (0, 512, 1024, ...)
    version: int
    flags: int           # status flags (versions 2/3; 0 for older superblocks)
    base: int            # base address
    eof: int             # the end-of-file address HDF5 recorded (relative to base)
    size: int            # the file's size on disk
    checksum_ok: bool    # versions 2/3: the superblock's checksum; True for older ones

    @property
    def swmr_writing(self) -> bool:
        return bool(self.flags & _FLAG_SWMR)

    @property
    def truncated(self) -> bool:
        return self.base + self.eof > self.size


def _rot(x: int, k: int) -> int:
    return ((x << k) | (x >> (32 - k))) & 0xFFFFFFFF


def lookup3(data: bytes, initval: int = 0) -> int:
    """Bob Jenkins' lookup3 hashlittle (the checksum of HDF5's metadata), written from its
    published description: 12-byte blocks mixed into three 32-bit words, the tail zero-padded."""
    m = 0xFFFFFFFF
    n = len(data)
    a = b = c = (0xDEADBEEF + n + initval) & m
    i = 0
    while n - i > 12:
        a = (a + int.from_bytes(data[i:i + 4], "little")) & m
        b = (b + int.from_bytes(data[i + 4:i + 8], "little")) & m
        c = (c + int.from_bytes(data[i + 8:i + 12], "little")) & m
        a = (a - c) & m; a ^= _rot(c, 4); c = (c + b) & m         # noqa: E702 - the mix, as written
        b = (b - a) & m; b ^= _rot(a, 6); a = (a + c) & m         # noqa: E702
        c = (c - b) & m; c ^= _rot(b, 8); b = (b + a) & m         # noqa: E702
        a = (a - c) & m; a ^= _rot(c, 16); c = (c + b) & m        # noqa: E702
        b = (b - a) & m; b ^= _rot(a, 19); a = (a + c) & m        # noqa: E702
        c = (c - b) & m; c ^= _rot(b, 4); b = (b + a) & m         # noqa: E702
        i += 12
    if n - i == 0:
        return c
    tail = data[i:] + bytes(12 - (n - i))
    a = (a + int.from_bytes(tail[0:4], "little")) & m
    b = (b + int.from_bytes(tail[4:8], "little")) & m
    c = (c + int.from_bytes(tail[8:12], "little")) & m
    c ^= b; c = (c - _rot(b, 14)) & m       # noqa: E702 - the final mix
    a ^= c; a = (a - _rot(c, 11)) & m       # noqa: E702
    b ^= a; b = (b - _rot(a, 25)) & m       # noqa: E702
    c ^= b; c = (c - _rot(b, 16)) & m       # noqa: E702
    a ^= c; a = (a - _rot(c, 4)) & m        # noqa: E702
    b ^= a; b = (b - _rot(a, 14)) & m       # noqa: E702
    c ^= b; c = (c - _rot(b, 24)) & m       # noqa: E702
    return c


def _sb_v23_len(head: bytes, o: int) -> int:
    return 12 + 4 * head[o + 9]          # up to the checksum: 12 bytes + 4 addresses


def superblock(path: str | os.PathLike) -> Superblock:
    """Read the HDF5 superblock of `path` (SessionFileError if it is not an HDF5 file)."""
    p = Path(path)
    try:
        size = p.stat().st_size
        with p.open("rb") as fh:
            off = 0
            while True:
                fh.seek(off)
                head = fh.read(96)
                if head[:8] == _SIGNATURE:
                    break
                off = 512 if off == 0 else off * 2
                if off >= size or off > (1 << 30):
                    raise SessionFileError(f"{p}: not a meha-rig session file: not an HDF5 file "
                                           f"(no HDF5 signature)")
    except OSError as e:
        raise SessionFileError(f"{p}: cannot be read ({e.strerror or e})") from None
    ver = head[8] if len(head) > 8 else -1
    try:
        if ver in (2, 3):
            so = head[9]
            if so not in (2, 4, 8) or len(head) < 12 + 4 * so + 4:
                raise ValueError
            addr = [int.from_bytes(head[12 + k * so:12 + (k + 1) * so], "little")
                    for k in range(4)]
            n = _sb_v23_len(head, 0)
            ok = lookup3(head[:n]) == int.from_bytes(head[n:n + 4], "little")
            return Superblock(off, ver, head[11], addr[0], addr[2], size, ok)
        if ver in (0, 1):
            so = head[13]
            base_at = 24 + (4 if ver == 1 else 0)
            if so not in (2, 4, 8) or len(head) < base_at + 4 * so:
                raise ValueError
            addr = [int.from_bytes(head[base_at + k * so:base_at + (k + 1) * so], "little")
                    for k in range(4)]
            return Superblock(off, ver, 0, addr[0], addr[2], size, True)
    except (ValueError, IndexError):
        pass
    raise SessionFileError(f"{p}: not a meha-rig session file: not a readable HDF5 file "
                           f"(superblock version {ver} unknown or cut short)")


def _check_superblock(p: Path) -> Superblock:
    sb = superblock(p)
    if not sb.checksum_ok:
        raise SessionFileError(f"{p}: damaged (the HDF5 superblock's checksum does not match)")
    if sb.truncated:
        raise SessionFileError(f"{p}: truncated ({sb.size} bytes on disk, HDF5 recorded "
                               f"{sb.base + sb.eof}): the file was cut short (copy interrupted?)")
    return sb


def _clear_swmr_flags(p: Path, sb: Superblock) -> None:
    """Clear the "open for (SWMR) writing" status flags of a v2/v3 superblock in place (what
    `h5clear -s` does), its checksum recomputed."""
    with p.open("r+b") as fh:
        fh.seek(sb.offset)
        head = bytearray(fh.read(96))
        n = _sb_v23_len(bytes(head), 0)
        head[11] &= ~(_FLAG_WRITE | _FLAG_SWMR) & 0xFF
        head[n:n + 4] = lookup3(bytes(head[:n])).to_bytes(4, "little")
        fh.seek(sb.offset)
        fh.write(bytes(head[:n + 4]))
        fh.flush()
        os.fsync(fh.fileno())


@dataclass(frozen=True)
class RecoverResult:
    path: Path
    cleared: bool        # True: the flags were set and are now cleared
    message: str         # one line, for the operator


def recover(path: str | os.PathLike) -> RecoverResult:
    """Make a session left by a crash readable by plain HDF5 readers (h5py.File(path), h5dump):
    clear its superblock's SWMR-writing flags, but only when its writer is gone (its pid no
    longer runs on this host, or its heartbeat is older than HEARTBEAT_STALE_S). A live session,
    a closed one and a foreign file are left as they are."""
    p = Path(path)
    sb = _check_superblock(p)
    if not sb.flags & (_FLAG_WRITE | _FLAG_SWMR):
        return RecoverResult(p, False, f"{p.name}: nothing to recover (closed cleanly)")
    if sb.version not in (2, 3):
        return RecoverResult(p, False, f"{p.name}: not a session file (superblock v{sb.version})")
    with open(p) as s:
        status = s.status
    if status == "running":
        return RecoverResult(p, False, f"{p.name}: its writer is still running: left as it is")
    _clear_swmr_flags(p, sb)
    (p.parent / f".{p.name}.reserve").unlink(missing_ok=True)    # the writer's, left behind
    return RecoverResult(p, True, f"{p.name}: writer gone (session {status}): SWMR flag cleared, "
                                  f"plain HDF5 readers open it now")


# --------------------------------------------------------------------------------------------
# the file's size, and the space for it

#: per step and channel group: object headers, chunk index, attributes (measured: ~1.1 kB)
_OBJECT_BYTES = 1500
#: the file's fixed part: superblock, root attributes, /state, /summary, /events (measured ~40 kB)
_FIXED_BYTES = 64 << 10
#: the last step's group stays open to the safe state: this much more of every series
_TAIL_S = 5.0


def estimate_session_bytes(steps: Sequence[Any], clocks: Mapping[str, Clock],
                           model: Sequence[str] = (), residual: Sequence[str] = (),
                           texts_bytes: int = 0) -> int:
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
        for kinds, names in ((1, ck.channels), (2, [c for c in ck.channels
                                                   if c in model or c in residual])):
            if not names:
                continue
            per_s += ck.rate_hz * 8                                  # one float64 time stamp
            for c in names:
                k = (c in model) + (c in residual) if kinds == 2 else 1
                per_s += ck.rate_hz * k * (int(storage_dtype(c)[1]) + 1)   # value + valid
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
        return (f"{self.directory}: {self.free_bytes / mb:.1f} MB free, the session needs up to "
                f"{self.needed_bytes / mb:.1f} MB" + ("" if self.ok else ": not enough space"))


def check_free_space(directory: str | os.PathLike, needed_bytes: int) -> FreeSpace:
    """Free space in `directory` (the nearest existing parent if it does not exist yet) against
    needed_bytes plus the writer's reserve; `.ok` and `.message` say whether a run fits."""
    d = Path(directory)
    probe = d
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    st = os.statvfs(probe)
    return FreeSpace(d, int(st.f_bavail * st.f_frsize), int(needed_bytes) + RESERVE_BYTES)


def _compact(path: Path) -> bool:
    """Rewrite a closed session without the dead space of its rewritten chunks (SWMR never
    reuses it): every object copied as it is (HDF5's object copy: the compressed chunks move
    unchanged) into a hidden file, which then replaces the session by an atomic rename. A crash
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
# helpers

def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0][:200] if text else type(e).__name__


def _now() -> _dt.datetime:
    return _dt.datetime.now(_dt.timezone.utc)


def _iso(t: _dt.datetime | None) -> str:
    if t is None:
        return ""
    return t.astimezone(_dt.timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _parse_iso(s: str) -> _dt.datetime | None:
    if not s:
        return None
    try:
        return _dt.datetime.fromisoformat(s.replace("Z", "+00:00"))
    except ValueError:
        return None


def _fixed(s: Any, n: int) -> bytes:
    """UTF-8 bytes of s, cut to at most n bytes without splitting a character."""
    b = str(s).encode("utf-8")
    if len(b) <= n:
        return b
    return b[:n].decode("utf-8", "ignore").encode("utf-8")


def _text(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.bytes_):
        return bytes(v).decode("utf-8", "replace")
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return [_text(x) for x in v.tolist()]
    return v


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


def _package_version() -> str:
    try:
        from importlib.metadata import version
        return version("meha-rig")
    except Exception:  # noqa: BLE001
        try:
            from rig import __version__
            return __version__
        except Exception:  # noqa: BLE001
            return ""


def _git_commit() -> str:
    """The commit of the source tree this package runs from, if it is a git checkout."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=3, check=False)
        return out.stdout.strip() if out.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        return ""


def _as_text(v: str | bytes | os.PathLike) -> tuple[str, str]:
    """-> (text, source path or '')"""
    if isinstance(v, os.PathLike):
        p = Path(v)
        return p.read_bytes().decode("utf-8"), str(p)
    if isinstance(v, bytes):
        return v.decode("utf-8"), ""
    return str(v), ""


def _step_dict(step: Any) -> dict[str, Any]:
    if isinstance(step, Mapping):
        d = dict(step)
    elif hasattr(step, "as_dict"):
        d = step.as_dict()
    else:
        raise TypeError(f"a step must be a Mapping or have as_dict(), not {type(step).__name__}")
    if "accumulator_mpa" in d and "accumulator_pa" not in d:
        d["accumulator_pa"] = float(d.pop("accumulator_mpa")) * 1e6
    return d


#: a validity byte never written (the table's fill value): that channel has no sample there yet
NOT_WRITTEN = 255


def _value_field(kind: str, name: str) -> str:
    return name if kind == "channels" else f"{kind}.{name}"


def _table_name(scope: str, clock: str) -> str:
    return f"{scope}.{clock}"


@dataclass
class _Table:
    """One step's table of one clock: a compound dataset, one row per instant (`time`, then a
    value and a validity column per channel). Channels are written one by one; `buf` holds the
    rows not yet complete (from the least advanced channel on), so that every write puts whole
    rows, and checks that each channel brings the stamps its clock already has."""
    path: str
    dtype: np.dtype
    fill: np.ndarray
    members: list[tuple[str, str]]
    rows: int = 0                    # rows with data: the most advanced channel
    done: int = 0                    # rows every channel has written, all in the file
    extent: int = 0                  # the dataset's length
    base: int = 0                    # the row buf[0] is
    buf: np.ndarray | None = None
    ds: h5py.Dataset | None = None
    chans: list["_Chan"] = field(default_factory=list)

    def rows_of(self, start: int, end: int) -> np.ndarray:
        """buf for rows [start, end), grown and filled as needed."""
        assert self.buf is not None and start >= self.base
        need = end - self.base
        if need > self.buf.size:
            grown = np.empty(max(need, 2 * self.buf.size, 256), self.dtype)
            grown[:] = self.fill
            grown[:self.buf.size] = self.buf
            self.buf = grown
        return self.buf[start - self.base:end - self.base]

    def trim(self, lowest: int) -> None:
        """Let go of the rows every channel has written (they stay in the file)."""
        assert self.buf is not None
        k = lowest - self.base
        if k >= 4096:
            rest = self.buf[k:]
            self.buf = np.empty(max(rest.size, 256), self.dtype)
            self.buf[:] = self.fill
            self.buf[:rest.size] = rest
            self.base = lowest


@dataclass
class _Chan:
    """One channel of one step: its table, its columns there, how many samples it has."""
    path: str                        # table path + "/" + kind + "/" + name (for messages)
    units: str
    table: _Table
    vfield: str
    okfield: str
    dtype: np.dtype
    n: int = 0


class _Maker:
    """Creates the steps' groups and tables through h5py's low-level API: one group and one
    dataset-creation property list per table layout and chunk length (chunk, fill value,
    shuffle, deflate, fletcher32 in h5py's order), shared, no per-object Python wrappers; the
    same objects as h5py's high-level create_dataset(shape (0,), maxshape (None,), chunks,
    fillvalue, shuffle=True, compression="gzip", compression_opts=level, fletcher32=True,
    track_times=False) makes (tests/rig/session/test_store.py checks the filters and the fill)."""

    def __init__(self, level: int) -> None:
        self.level = int(level)
        self.gcpl = h5p.create(h5p.GROUP_CREATE)
        self.gcpl.set_obj_track_times(False)
        self.space = h5s.create_simple((0,), (h5s.UNLIMITED,))
        self._types: dict[str, Any] = {}
        self._dcpl: dict[tuple[str, int], Any] = {}

    def group(self, parent: Any, name: str) -> Any:
        return h5g.create(parent, name.encode("ascii"), gcpl=self.gcpl)

    def table(self, parent: Any, name: str, dt: np.dtype, fill: np.ndarray, chunk: int) -> None:
        tid = self._types.get(name)
        if tid is None:
            tid = self._types[name] = h5t.py_create(dt, logical=True)
        pl = self._dcpl.get((name, chunk))
        if pl is None:
            pl = self._dcpl[(name, chunk)] = h5p.create(h5p.DATASET_CREATE)
            pl.set_chunk((int(chunk),))
            pl.set_obj_track_times(False)
            pl.set_fill_value(fill)
            pl.set_shuffle()
            pl.set_deflate(self.level)
            pl.set_fletcher32()
        h5d.create(parent, name.encode("ascii"), tid, self.space, dcpl=pl).close()


@dataclass
class _Stats:
    n: int = 0
    s: float = 0.0
    lo: float = math.inf
    hi: float = -math.inf


# --------------------------------------------------------------------------------------------
# writer

class SessionWriter:
    """Writes one session file. Create it with the whole plan (the steps and every channel name):
    under SWMR nothing can be created once writing has begun.

    Parameters
    ----------
    directory : where the file goes (created if missing); default `sessions`.
    protocol_name : names the file: `<UTC start>_<name>.h5` (sanitised; never overwrites:
        `_2`, `_3`, ... are added when a file of that name exists).
    steps : the plan's steps (`rig.run.protocol.Step`, or Mappings with the same keys).
    channels : measured channel name -> units (SI), e.g. {"p_h": "Pa", "q": "m^3/s"}.
    model, residual : the same for the live twin's predictions and the residuals (optional;
        their datasets are pre-created too, so they must be known now).
    results : per-step result name -> units, the summary's extra columns, given at end_step.
    protocol_text, rig_text, params_text : stored verbatim under /meta with their SHA-256
        (text, bytes, or a path to read). `meta` adds more such files by name.
    operator, started : recorded as root attributes (started defaults to now, UTC).
    flush_interval_s : the file is flushed at least this often while open (default 0.5 s).
    clocks : name -> Clock(rate_hz, channels): channels stamped on one clock share one time
        dataset per step (model and residual series share theirs); default `default_clocks`
        (the CAN SYNC at 1 kHz, the flow meter at 15 Hz). A channel in no clock has its own.
    dtypes : channel -> "f4" | "f8", the stored width of its values (default `storage_dtype`).
    chunk_samples : the longest chunk; each series' chunk is its step's expected samples.
    reserve_bytes : kept free in a reserve file beside the session, given back to close the file
        when the disk fills (0: none; the free-space check at every flush remains).
    compact : at close, copy the file without the space its flushes left behind (`_compact`).
    """

    def __init__(self, directory: str | os.PathLike = "sessions", protocol_name: str = "session",
                 steps: Sequence[Any] = (), channels: Mapping[str, str] | None = None, *,
                 model: Mapping[str, str] | None = None,
                 residual: Mapping[str, str] | None = None,
                 results: Mapping[str, str] | None = None,
                 protocol_text: str | bytes | os.PathLike | None = None,
                 rig_text: str | bytes | os.PathLike | None = None,
                 params_text: str | bytes | os.PathLike | None = None,
                 meta: Mapping[str, str | bytes | os.PathLike] | None = None,
                 operator: str = "", started: _dt.datetime | None = None,
                 attrs: Mapping[str, Any] | None = None,
                 git_commit: str | None = None,
                 flush_interval_s: float = 0.5, chunk_samples: int = MAX_CHUNK_SAMPLES,
                 autoflush: bool = True, clocks: Mapping[str, Clock] | None = None,
                 dtypes: Mapping[str, str] | None = None,
                 deflate_level: int = DEFLATE_LEVEL,
                 reserve_bytes: int = RESERVE_BYTES, compact: bool = True) -> None:
        self._lock = threading.RLock()
        self._closed = True
        self._full: SessionDiskFull | None = None
        self.protocol_name = str(protocol_name)
        self.started = started or _now()
        self.flush_interval_s = float(flush_interval_s)
        kinds = {"channels": dict(channels or {})}
        if model:
            kinds["model"] = dict(model)
        if residual:
            kinds["residual"] = dict(residual)
        for kind, chans in kinds.items():
            for name, units in chans.items():
                if not _CHANNEL_RE.match(name):
                    raise ValueError(f"{kind} channel name {name!r}: use letters, digits, _ . + - "
                                     f"(at most 64, no '/')")
                if not isinstance(units, str):
                    raise ValueError(f"{kind} channel {name!r}: units must be a string")
        self.kinds = kinds
        all_names = list(dict.fromkeys(n for chans in kinds.values() for n in chans))
        self.clocks = dict(default_clocks(all_names) if clocks is None else clocks)
        clock_of: dict[str, str] = {}
        for cname, ck in self.clocks.items():
            if not re.match(r"^[A-Za-z0-9_][A-Za-z0-9_.+-]{0,63}$", cname):
                raise ValueError(f"clock name {cname!r}: use letters, digits, _ . + -")
            if not (isinstance(ck.rate_hz, (int, float)) and math.isfinite(ck.rate_hz)
                    and ck.rate_hz > 0):
                raise ValueError(f"clock {cname!r}: rate_hz must be > 0, not {ck.rate_hz!r}")
            for c in ck.channels:
                if c in clock_of:
                    raise ValueError(f"channel {c!r} is in two clocks ({clock_of[c]}, {cname})")
                clock_of[c] = cname
        for c in all_names:                  # a channel of its own: its own clock, named by it
            if c not in clock_of:
                if c in self.clocks:
                    raise ValueError(f"channel {c!r} has no clock but a clock has its name")
                clock_of[c] = c
        self._clock_of = clock_of
        self.dtypes = {c: storage_dtype(c, dtypes) for c in all_names}
        self.results = dict(results or {})
        self.steps = [_step_dict(s) for s in steps]
        self.n_steps = len(self.steps)
        self._width = max(3, len(str(max(self.n_steps - 1, 0))))
        files: dict[str, str | bytes | os.PathLike] = {}
        if protocol_text is not None:
            files["protocol.yaml"] = protocol_text
        if rig_text is not None:
            files["rig.yaml"] = rig_text
        if params_text is not None:
            files["parameters.yaml"] = params_text
        for k, v in (meta or {}).items():
            files[sanitize_name(k, "meta")] = v

        # -- summary columns: fixed, setpoints, per-channel statistics, results
        stat_cols = [f"{c}_{s}" for c in kinds["channels"] for s in ("mean", "min", "max")]
        cols: list[tuple[str, str]] = [
            ("index", "i4"), ("status", f"S{_S_STATUS}"), ("reason", f"S{_S_REASON}"),
            ("started", f"S{_S_TIME}"), ("ended", f"S{_S_TIME}"), ("t_start_s", "f8"),
            ("t_end_s", "f8"), ("n_samples", "i8")]
        cols += [(k, "f8") for k in _STEP_NUMERIC]
        cols += [(k, "f8") for k in stat_cols]
        cols += [(k, "f8") for k in self.results]
        names = [c for c, _ in cols]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"summary column names collide: {sorted(dup)}")
        self._summary_dt = np.dtype(cols)
        units = {"t_start_s": "s", "t_end_s": "s", "frequency_hz": "Hz", "vpp_v": "V",
                 "bias_v": "V", "accumulator_pa": "Pa", "load_kg": "kg", "ramp_s": "s",
                 "settle_s": "s", "measure_s": "s", "n_samples": "1"}
        for c, u in kinds["channels"].items():
            for s in ("mean", "min", "max"):
                units[f"{c}_{s}"] = u
        units.update(self.results)

        # -- create the file (never overwrite)
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        self.path = self._create(d)
        f = self._f
        try:
            a = f.attrs
            a["layout"] = "meha-rig session"
            a["layout_version"] = LAYOUT_VERSION
            a["protocol"] = self.protocol_name
            a["started"] = _iso(self.started)
            a["status_dataset"] = "/state"   # status, reason, ended live there (see docs)
            a["operator"] = str(operator)
            a["package_version"] = _package_version()
            a["git_commit"] = _git_commit() if git_commit is None else git_commit
            a["host"] = socket.gethostname()
            a["pid"] = os.getpid()
            a["python"] = sys.version.split()[0]
            a["h5py_version"] = h5py.version.version
            a["hdf5_version"] = h5py.version.hdf5_version
            a["n_steps"] = self.n_steps
            a["channels"] = json.dumps(kinds)
            a["results"] = json.dumps(self.results)
            for k, v in (attrs or {}).items():
                a[str(k)] = v

            m = f.create_group("meta")
            for name, v in files.items():
                text, src = _as_text(v)
                raw = text.encode("utf-8")
                # one fixed-length UTF-8 string, compressed (a variable-length string would sit
                # uncompressed in HDF5's global heap); h5dump shows it as the text
                ds = m.create_dataset(name, shape=(1,), chunks=(1,),
                                      dtype=h5py.string_dtype("utf-8", max(1, len(raw))),
                                      compression="gzip", compression_opts=9, fletcher32=True)
                ds[0] = raw
                ds.attrs["sha256"] = hashlib.sha256(text.encode("utf-8")).hexdigest()
                ds.attrs["bytes"] = len(text.encode("utf-8"))
                ds.attrs["source"] = src

            st = f.create_dataset("state", shape=(1,), maxshape=(1,), chunks=(1,), dtype=_STATE_DT,
                                  fletcher32=True)
            st.attrs["doc"] = "mutable session state, overwritten in place (attributes can't be under SWMR)"
            self._state = st
            self._state_row = np.zeros((), _STATE_DT)
            self._state_row["status"] = b"running"
            self._state_row["started"] = _fixed(_iso(self.started), _S_TIME)
            self._state_row["current_step"] = -1

            filt = {"shuffle": True, "compression": "gzip", "compression_opts": int(deflate_level),
                    "fletcher32": True}
            sm = f.create_dataset("summary", shape=(0,), maxshape=(None,),
                                  chunks=(max(1, min(256, self.n_steps or 1)),), dtype=self._summary_dt,
                                  **filt)
            sm.attrs["units"] = json.dumps(units)
            sm.attrs["doc"] = "one row per ended step, appended as steps end"
            self._summary = sm
            ev = f.create_dataset("events", shape=(0,), maxshape=(None,), chunks=(64,), dtype=_EVENT_DT,
                                  **filt)
            ev.attrs["doc"] = ("trips, prompts, operator actions and other events, appended; "
                               "message holds the first 256 bytes, the whole message is "
                               "event_text[text_offset:text_offset + text_bytes] (UTF-8)")
            self._events = ev
            et = f.create_dataset("event_text", shape=(0,), maxshape=(None,), chunks=(4096,),
                                  dtype="u1", **filt)
            et.attrs["doc"] = "the events' messages in full, UTF-8 bytes, appended (see /events)"
            self._event_text = et

            # the steps: one table per clock (measured) and one per clock for the twin's model
            # and residual series (both are given at the same instants)
            mk = _Maker(deflate_level)
            self._chans: dict[tuple[int, str, str], _Chan] = {}
            self._tables: dict[tuple[int, str], _Table] = {}
            tables: dict[str, list[tuple[str, str]]] = {}
            for kind, chans in kinds.items():
                scope = "channels" if kind == "channels" else "twin"
                for name in chans:
                    tables.setdefault(_table_name(scope, clock_of[name]), []).append((kind, name))
            layouts = {}
            for tname, members in tables.items():
                fields: list[tuple[str, str]] = [("time", "<f8")]
                fields += [(_value_field(k, n), "<" + self.dtypes[n]) for k, n in members]
                fields += [(_value_field(k, n) + ":valid", "u1") for k, n in members]
                dt = np.dtype(fields)
                fill = np.zeros((), dt)
                for fname in dt.names:
                    fill[fname] = NOT_WRITTEN if fname.endswith(":valid") else np.nan
                ck = self.clocks.get(tname.split(".", 1)[1])
                layouts[tname] = (dt, fill, ck.rate_hz if ck else DEFAULT_RATE_HZ)
            steps_g = mk.group(f.id, "steps")
            for i, sd in enumerate(self.steps):
                sname = self._sname(i)
                gid = mk.group(steps_g, sname)
                ga = h5py.AttributeManager(h5py.Group(gid))
                for k, v in sd.items():
                    if v is None:
                        continue
                    if isinstance(v, (list, tuple, dict)):
                        ga[k] = json.dumps(list(v) if isinstance(v, tuple) else v)
                    else:
                        ga[k] = v
                ga["index"] = i
                seconds = _step_seconds(sd)
                for tname, members in tables.items():
                    dt, fill, rate = layouts[tname]
                    mk.table(gid, tname, dt, fill, chunk_samples_for(seconds, rate, chunk_samples))
                    tb = _Table(f"/steps/{sname}/{tname}", dt, fill, members)
                    self._tables[(i, tname)] = tb
                    for kind, name in members:
                        vf = _value_field(kind, name)
                        ch = _Chan(f"/steps/{sname}/{kind}/{name}", kinds[kind][name], tb, vf,
                                   vf + ":valid", np.dtype(self.dtypes[name]))
                        self._chans[(i, kind, name)] = ch
                        tb.chans.append(ch)
                del ga
                gid.close()
            steps_g.close()
            self._write_state()
            f.swmr_mode = True
            f.flush()
            self.path = self._publish(self.path)
        except BaseException as e:
            try:
                f.close()
            except Exception:  # noqa: BLE001 - the error that got us here is the one to report
                pass
            try:
                self.path.unlink()
            except OSError:
                pass
            if isinstance(e, (OSError, RuntimeError)) and _is_enospc(e):
                raise SessionDiskFull(d, self.path, -1) from None
            raise
        self._dir = d
        self.compact = bool(compact)
        self.compacted = False
        self._reserve = self._make_reserve(int(reserve_bytes))
        self._flush_growth = 0
        self._size_at_flush = self._file_size()
        self._closed = False
        self._last_flush = time.monotonic()
        self._dirty = False
        self._current: int | None = None
        self._step_started: dict[int, tuple[str, float]] = {}
        self._step_ended: set[int] = set()
        self._measure_from: dict[int, float] = {}
        self._stats: dict[int, dict[str, _Stats]] = {}
        self._samples = 0
        self._stop = threading.Event()
        self._flusher: threading.Thread | None = None
        if autoflush:
            self._flusher = threading.Thread(target=self._autoflush, name="session-flush",
                                             daemon=True)
            self._flusher.start()

    @classmethod
    def from_plan(cls, plan: Any, channels: Mapping[str, str], directory: str | os.PathLike = "sessions",
                  **kw: Any) -> "SessionWriter":
        """A writer for a `rig.run.protocol.Plan`: its name, steps, protocol text and operator."""
        kw.setdefault("protocol_text", plan.text)
        kw.setdefault("operator", getattr(plan.protocol, "operator", ""))
        return cls(directory, plan.name, plan.steps, channels, **kw)

    # -- file creation
    def _free_name(self, d: Path, start: int = 1) -> tuple[int, Path]:
        for k in range(start, 10_000):
            p = d / session_filename(self.protocol_name, self.started, "" if k == 1 else f"_{k}")
            if not p.exists():
                return k, p
        raise FileExistsError(f"no free session file name in {d}")

    def _create(self, d: Path) -> Path:
        """Create the file under a hidden temporary name; `_publish` gives it its real name once
        it is complete enough to survive a crash (SWMR on, flushed)."""
        for k in range(10_000):
            tmp = d / f".{session_filename(self.protocol_name, self.started)}.{os.getpid()}.{k}.part"
            try:
                # "x": create, fail if it exists (O_EXCL)
                self._f = h5py.File(tmp, "x", libver=LIBVER)
                return tmp
            except FileExistsError:
                continue
            except OSError:
                if tmp.exists():
                    continue
                raise
        raise FileExistsError(f"cannot create a temporary file in {d}")

    def _publish(self, tmp: Path) -> Path:
        """Link the finished temporary file to its session name, never replacing a file."""
        k = 1
        while True:
            k, final = self._free_name(tmp.parent, k)
            try:
                os.link(tmp, final)          # fails if `final` exists: no overwrite, no race
            except FileExistsError:
                k += 1
                continue
            except OSError:                  # no hard links here: check, then rename
                if final.exists():
                    k += 1
                    continue
                os.rename(tmp, final)
                return final
            os.unlink(tmp)
            return final

    def _sname(self, i: int) -> str:
        return f"{i:0{self._width}d}"

    # -- state
    def _write_state(self) -> None:
        self._state_row["updated"] = _fixed(_iso(_now()), _S_TIME)
        try:
            self._state[0] = self._state_row
        except (OSError, RuntimeError) as e:
            self._raise_if_full(e)
            raise

    def _check_open(self) -> None:
        if self._full is not None:
            raise self._full
        if self._closed:
            raise ValueError(f"session {self.path.name} is closed")

    # -- a full disk
    def _make_reserve(self, nbytes: int) -> Path | None:
        """A hidden file of nbytes beside the session, given back when the disk fills so that
        the session can still be closed (its last state and HDF5's metadata need some room)."""
        if nbytes <= 0:
            return None
        r = self.path.parent / f".{self.path.name}.reserve"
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

    def _drop_reserve(self) -> None:
        if self._reserve is not None:
            self._reserve.unlink(missing_ok=True)
            self._reserve = None

    def _file_size(self) -> int:
        try:
            return self.path.stat().st_size
        except OSError:
            return 0

    def _space_needed(self) -> int:
        """Free space below which the session stops: four flushes' worth of growth, and room for
        the last state and HDF5's metadata (64 kB)."""
        return 4 * self._flush_growth + (64 << 10)

    def _guard_space(self) -> None:
        try:
            st = os.statvfs(self._dir)
        except OSError:
            return
        if st.f_bavail * st.f_frsize < self._space_needed():
            self._disk_full()

    def _raise_if_full(self, e: BaseException) -> None:
        if self._full is not None:
            raise self._full from None
        if _is_enospc(e):
            self._disk_full()

    def _disk_full(self) -> None:
        """Close the file on a full disk (the reserve given back first): status `failed` with the
        reason, everything up to this flush kept; then raise SessionDiskFull (and again on every
        later call). The current step stays without a summary row: the reader calls it
        `incomplete`."""
        if self._current is not None:
            step = self._current
        else:
            step = max(self._step_ended) if self._step_ended else -1
        err = SessionDiskFull(self._dir, self.path, step)
        self._full = err
        self._drop_reserve()
        self._state_row["status"] = _fixed("failed", _S_STATUS)
        self._state_row["reason"] = _fixed(str(err), _S_REASON)
        self._state_row["ended"] = _fixed(_iso(_now()), _S_TIME)
        self._state_row["samples"] = self._samples
        self._state_row["updated"] = _fixed(_iso(_now()), _S_TIME)
        self._closed = True
        self._stop.set()
        try:
            self._state[0] = self._state_row
            self._f.flush()
        except Exception:  # noqa: BLE001 - the file keeps its last good flush
            pass
        self._let_go()
        raise err

    def _let_go(self) -> None:
        """Close every identifier of the file, then the file: nothing of it is left for h5py to
        close at exit (a file whose flush failed, closed there, crashed the interpreter with
        SIGSEGV). If HDF5 still cannot flush (the disk is full even after the reserve went),
        its descriptor is first pointed at /dev/null, so that closing completes (what it writes
        goes nowhere): the file on disk stays as its last flush left it (SWMR keeps a partly
        flushed file readable), its SWMR flag set, as after a crash."""
        try:
            fd = int(self._f.id.get_vfd_handle())
        except Exception:  # noqa: BLE001
            fd = -1
        try:
            self._f.flush()
            redirected = False
        except Exception:  # noqa: BLE001 - no room even for that
            redirected = self._to_devnull(fd)
        for tb in self._tables.values():
            tb.ds = tb.buf = None
        self._state = self._summary = self._events = self._event_text = None  # type: ignore[assignment]
        try:
            self._f.close()
            return
        except Exception:  # noqa: BLE001
            pass
        if not redirected and self._to_devnull(fd):
            try:
                self._f.close()
            except Exception:  # noqa: BLE001 - nothing more can be done for it
                pass

    @staticmethod
    def _to_devnull(fd: int) -> bool:
        if fd < 0:
            return False
        null = os.open(os.devnull, os.O_RDWR)
        try:
            os.dup2(null, fd)
        finally:
            os.close(null)
        return True

    def _check_step(self, i: int) -> None:
        if not (0 <= i < self.n_steps):
            raise IndexError(f"step {i} is not in the plan (0..{self.n_steps - 1})")

    def begin_step(self, i: int, t_s: float | None = None) -> None:
        """Mark step i as running (t_s: its start on the rig clock)."""
        with self._lock:
            self._check_open()
            self._check_step(i)
            if i in self._step_ended:
                raise ValueError(f"step {i} has already ended")
            self._current = i
            self._step_started[i] = (_iso(_now()), math.nan if t_s is None else float(t_s))
            self._stats.setdefault(i, {})
            self._state_row["current_step"] = i
            self._write_state()
            self._maybe_flush()

    def begin_measure(self, i: int, t_s: float) -> None:
        """From rig time t_s on, samples of step i count towards its summary statistics
        (without it, every sample of the step counts)."""
        with self._lock:
            self._check_step(i)
            self._measure_from[i] = float(t_s)

    def write_block(self, step: int, kind: str, channel: str, t: Any, value: Any,
                    valid: Any = None, units: str | None = None) -> None:
        """Append samples of one channel to a step. kind: 'channels' | 'model' | 'residual'.
        t: rig-clock seconds; value: SI units; valid: bool mask (default all valid)."""
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        v = np.asarray(value, dtype=np.float64).reshape(-1)
        ok = (np.ones(t.shape, np.uint8) if valid is None
              else np.asarray(valid).astype(np.uint8, copy=False).reshape(-1))
        if not (t.shape == v.shape == ok.shape):
            raise ValueError(f"{channel}: time, value and valid differ in length "
                             f"({t.size}, {v.size}, {ok.size})")
        with self._lock:
            self._check_open()
            try:
                ch = self._chans[(step, kind, channel)]
            except KeyError:
                self._check_step(step)
                if kind not in self.kinds:
                    raise ValueError(f"kind {kind!r} was not declared (declared: "
                                     f"{list(self.kinds)})") from None
                raise ValueError(f"{kind} channel {channel!r} was not declared (declared: "
                                 f"{list(self.kinds[kind])})") from None
            if units is not None and units != ch.units:
                raise ValueError(f"{channel}: units {units!r}, but the channel was declared in "
                                 f"{ch.units!r}")
            if step in self._step_ended:
                raise ValueError(f"step {step} has already ended")
            m = t.size
            if m:
                self._append(ch, t, v, ok)
                self._samples += m
                self._dirty = True
                if kind == "channels":
                    self._stat(step, channel, t, v, ok)
            self._maybe_flush()

    def _append(self, ch: _Chan, t: np.ndarray, v: np.ndarray, ok: np.ndarray) -> None:
        """Append to a channel: its rows of its clock's table get its values (in their stored
        width) and validity, and the time stamps where it is the first channel there (another
        channel of the clock may have brought them already: they must be the same). Whole rows
        are written."""
        tb, n, m = ch.table, ch.n, t.size
        end = n + m
        if tb.buf is None:
            tb.buf = np.empty(0, tb.dtype)
        rows = tb.rows_of(n, end)
        have = max(0, min(tb.rows, end) - n)       # stamps of this block already in the table
        if have and not np.array_equal(rows["time"][:have], t[:have]):
            raise ValueError(f"{ch.path}: its time stamps differ from those its clock already "
                             f"has ({tb.path}): each channel of a clock must be sampled at the "
                             f"same instants")
        rows["time"][have:] = t[have:]
        rows[ch.vfield] = v
        rows[ch.okfield] = ok
        ch.n = end
        tb.rows = max(tb.rows, end)
        lowest = min(c.n for c in tb.chans)
        if lowest > tb.done:                     # rows every channel has: to the file, once
            self._put_rows(tb, lowest)
            tb.trim(lowest)

    def _put_rows(self, tb: _Table, end: int) -> None:
        """Write rows [done, end) of a table from its buffer (whole rows; a row some channel has
        not reached yet holds the fill there, NOT_WRITTEN, and is written again when it has)."""
        start = tb.done
        if end <= start:
            return
        try:
            if tb.ds is None:                     # the step's first samples: open its table
                tb.ds = h5py.Dataset(h5d.open(self._f.id, tb.path.encode("ascii")))
            if end > tb.extent:
                tb.ds.resize((end,))
                tb.extent = end
            tb.ds[start:end] = tb.rows_of(start, end)
        except (OSError, RuntimeError) as e:
            self._raise_if_full(e)
            raise
        if min(c.n for c in tb.chans) >= end:
            tb.done = end

    def _put_pending(self, step: int | None = None) -> None:
        """Before a flush (and at a step's end): the rows not every channel has reached yet go
        to the file as they are, so that the file holds every sample written so far."""
        for (s, _n), tb in self._tables.items():
            if tb.buf is not None and tb.rows > tb.done and (step is None or s == step):
                self._put_rows(tb, tb.rows)

    def write(self, step: int, block: Any, kind: str = "channels") -> None:
        """Append a block (anything with channel, t_s, value, valid, units: drivers.blocks.Block)."""
        self.write_block(step, kind, block.channel, block.t_s, block.value, block.valid,
                         getattr(block, "units", None))

    def _stat(self, step: int, channel: str, t: np.ndarray, v: np.ndarray, ok: np.ndarray) -> None:
        sel = ok.astype(bool) & np.isfinite(v)
        t0 = self._measure_from.get(step)
        if t0 is not None:
            sel &= t >= t0
        if not sel.any():
            return
        x = v[sel]
        st = self._stats.setdefault(step, {}).setdefault(channel, _Stats())
        st.n += x.size
        st.s += float(x.sum())
        st.lo = min(st.lo, float(x.min()))
        st.hi = max(st.hi, float(x.max()))

    def end_step(self, i: int, status: str = "completed", results: Mapping[str, float] | None = None,
                 reason: str = "", t_s: float | None = None) -> None:
        """End step i: append its row to /summary (setpoints, statistics, results) and flush.
        status: 'completed', 'aborted', 'failed' or 'incomplete'. Unknown result names are errors."""
        with self._lock:
            self._check_open()
            self._check_step(i)
            if i in self._step_ended:
                raise ValueError(f"step {i} has already ended")
            if status not in STEP_STATUSES:
                raise ValueError(f"step status must be one of {STEP_STATUSES}, not {status!r}")
            results = dict(results or {})
            unknown = set(results) - set(self.results)
            if unknown:
                raise ValueError(f"results not declared: {sorted(unknown)} (declared: "
                                 f"{list(self.results)})")
            row = np.zeros((), self._summary_dt)
            for name in self._summary_dt.names:
                if self._summary_dt[name].kind == "f":
                    row[name] = np.nan
            sd = self.steps[i]
            started, t0 = self._step_started.get(i, ("", math.nan))
            row["index"] = i
            row["status"] = _fixed(status, _S_STATUS)
            row["reason"] = _fixed(reason, _S_REASON)
            row["started"] = _fixed(started, _S_TIME)
            row["ended"] = _fixed(_iso(_now()), _S_TIME)
            row["t_start_s"] = t0
            row["t_end_s"] = math.nan if t_s is None else float(t_s)
            row["n_samples"] = sum(c.n for (s, k, _n), c in self._chans.items()
                                   if s == i and k == "channels")
            for k in _STEP_NUMERIC:
                if isinstance(sd.get(k), (int, float)) and not isinstance(sd.get(k), bool):
                    row[k] = float(sd[k])
            for ch, st in self._stats.get(i, {}).items():
                if st.n:
                    row[f"{ch}_mean"] = st.s / st.n
                    row[f"{ch}_min"] = st.lo
                    row[f"{ch}_max"] = st.hi
            for k, v in results.items():
                row[k] = float(v)
            n = self._summary.shape[0]
            try:
                self._summary.resize((n + 1,))
                self._summary[n] = row
            except (OSError, RuntimeError) as e:
                self._raise_if_full(e)
                raise
            self._step_ended.add(i)
            self._put_pending(i)
            for (s, _n), tb in self._tables.items():     # nothing more goes to this step
                if s == i:
                    tb.ds, tb.buf = None, None
            if status in ("completed", "invalid_data"):      # run through, its data on record
                self._state_row["steps_done"] += 1
            if self._current == i:
                self._current = None
                self._state_row["current_step"] = -1
            self._state_row["samples"] = self._samples
            self._write_state()
            self._flush_locked()

    def event(self, kind: str, message: str, t_s: float | None = None, step: int | None = None) -> None:
        """Record an event (a trip, a prompt answered, ...) in /events and flush at once."""
        with self._lock:
            self._check_open()
            row = np.zeros((), _EVENT_DT)
            row["t_s"] = math.nan if t_s is None else float(t_s)
            row["time"] = _fixed(_iso(_now()), _S_TIME)
            row["step"] = -1 if step is None else int(step)
            row["kind"] = _fixed(kind, _S_KIND)
            row["message"] = _fixed(message, _S_MSG)
            text = str(message).encode("utf-8")
            # the whole message (a JSON record is often longer than the row's 256 bytes) goes
            # to /event_text, written before the row that points at it
            k = self._event_text.shape[0]
            try:
                self._event_text.resize((k + len(text),))
                if text:
                    self._event_text[k:] = np.frombuffer(text, dtype="u1")
                row["text_offset"], row["text_bytes"] = k, len(text)
                n = self._events.shape[0]
                self._events.resize((n + 1,))
                self._events[n] = row
            except (OSError, RuntimeError) as e:
                self._raise_if_full(e)
                raise
            self._flush_locked()

    # -- flushing
    def flush(self) -> None:
        """Write everything to disk now (the file on disk then holds all data written so far)."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def _flush_locked(self, guard: bool = True) -> None:
        if guard:
            self._guard_space()
        self._put_pending()
        self._state_row["samples"] = self._samples
        self._write_state()
        try:
            self._f.flush()
        except (OSError, RuntimeError) as e:
            self._raise_if_full(e)
            raise
        size = self._file_size()
        self._flush_growth = max(size - self._size_at_flush, self._flush_growth // 2)
        self._size_at_flush = size
        self._last_flush = time.monotonic()
        self._dirty = False

    def _maybe_flush(self) -> None:
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self._flush_locked()

    def _autoflush(self) -> None:
        # also a heartbeat: /state.updated moves on while the writer lives, even when idle
        while not self._stop.wait(self.flush_interval_s / 2):
            with self._lock:
                if self._closed:
                    return
                if time.monotonic() - self._last_flush >= self.flush_interval_s:
                    try:
                        self._flush_locked()
                    except Exception:  # noqa: BLE001 - the writer thread will see the error
                        return

    # -- closing
    def close(self, status: str = "completed", reason: str = "") -> Path:
        """End the session: status 'completed', 'aborted' or 'failed' (with the reason). A step
        still running is ended as 'incomplete' (completed session) or with the session's status.
        Returns the file's path. Calling it again does nothing."""
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, not {status!r}")
        with self._lock:
            if self._closed:             # also after a full disk: closed there, as `failed`
                return self.path
            if self._current is not None:
                self.end_step(self._current, "incomplete" if status == "completed" else status,
                              reason=reason)
            ended = _iso(_now())
            self._state_row["status"] = _fixed(status, _S_STATUS)
            self._state_row["reason"] = _fixed(reason, _S_REASON)
            self._state_row["ended"] = _fixed(ended, _S_TIME)
            self._drop_reserve()             # the last flush may use the reserve's room
            self._flush_locked(guard=False)
            self._closed = True
            self._stop.set()
            self._f.close()
            self._drop_reserve()
            if self.compact:
                self.compacted = _compact(self.path)
        if self._flusher is not None and self._flusher is not threading.current_thread():
            self._flusher.join(timeout=5)
        return self.path

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(self, et: Any, ev: Any, tb: Any) -> None:
        if self._closed:
            return
        if et is None:
            self.close("completed")
        elif issubclass(et, KeyboardInterrupt):
            self.close("aborted", "interrupted (Ctrl-C)")
        else:
            self.close("failed", f"{et.__name__}: {ev}")

    def __del__(self) -> None:  # pragma: no cover - a last resort; the runner closes explicitly
        try:
            if not self._closed:
                self._stop.set()
        except Exception:  # noqa: BLE001
            pass


# --------------------------------------------------------------------------------------------
# reader

@dataclass
class StepInfo:
    index: int
    setpoints: dict[str, float]           # frequency_hz, vpp_v, bias_v, accumulator_pa, load_kg
    settle_s: float
    measure_s: float
    ramp_s: float
    prompts: list[str]
    status: str                           # completed/aborted/failed/incomplete/running/not run
    n_samples: int
    results: dict[str, Any] = field(default_factory=dict)
    attrs: dict[str, Any] = field(default_factory=dict)


@dataclass
class Channel:
    name: str
    units: str
    time: np.ndarray
    value: np.ndarray
    valid: np.ndarray


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True


class Session:
    """A session file opened for reading (`rig.session.open`). Works on closed files, on files
    still being written (SWMR: call `refresh()` to see new data) and on files left by a crash."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        # the superblock first: a truncated file opened for SWMR reading makes HDF5 retry its
        # reads (for minutes); SWMR only for a file whose writer is (or was) writing it
        sb = _check_superblock(self.path)
        self._swmr = sb.swmr_writing
        try:
            self._f = h5py.File(self.path, "r", swmr=self._swmr)
        except OSError as e:
            raise SessionFileError(f"{self.path}: cannot be opened as HDF5 "
                                   f"({_first_line(e)})") from None
        try:
            layout = self._f.attrs.get("layout")
        except (OSError, RuntimeError, KeyError) as e:
            self._f.close()
            raise SessionFileError(f"{self.path}: damaged ({_first_line(e)})") from None
        if layout not in ("meha-rig session", b"meha-rig session"):
            self._f.close()
            raise SessionFileError(f"{self.path}: not a meha-rig session file (an HDF5 file "
                                   f"without the session layout)")
        try:
            missing = [n for n in ("state", "summary", "steps", "meta") if n not in self._f]
            if missing:
                raise KeyError(f"no /{', /'.join(missing)}")
            self.state                    # noqa: B018 - reads /state: damaged or not
            self.layout_version = int(self._f.attrs.get("layout_version", 1))
        except (OSError, RuntimeError, KeyError, ValueError, IndexError) as e:
            self._f.close()
            raise SessionFileError(f"{self.path}: damaged: {_first_line(e)}") from None

    # -- basics
    def check(self) -> None:
        """Read every dataset of the file once (each chunk's fletcher32 checksum and deflate
        stream checked): SessionFileError names the first damaged one. Commands that read a
        whole session (report, fit, replay) call it first, so a damaged file fails at once."""
        def visit(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Dataset):
                if self._swmr:
                    obj.refresh()
                self._read(obj)
        try:
            self._f.visititems(visit)
        except (OSError, RuntimeError, KeyError) as e:     # a damaged group or object header
            raise SessionFileError(f"{self.path}: damaged ({_first_line(e)})") from None

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<Session {self.path.name}: {self.protocol}, {self.status}>"

    @property
    def file(self) -> h5py.File:
        return self._f

    def _ds(self, name: str) -> h5py.Dataset:
        ds = self._f[name]
        if self._swmr:
            ds.refresh()
        return ds

    def _read(self, ds: Any, sel: Any = (), name: str | None = None) -> np.ndarray:
        """ds[sel] (a dataset or its fields), a damaged chunk (fletcher32, deflate) said as
        SessionFileError."""
        try:
            return ds[sel]
        except (OSError, RuntimeError, ValueError) as e:
            raise SessionFileError(f"{self.path}: {name or ds.name} cannot be read, the file is "
                                   f"damaged ({_first_line(e)})") from None

    def refresh(self) -> None:
        """Nothing to do: every read refreshes the datasets it touches (SWMR)."""

    @property
    def state(self) -> dict[str, Any]:
        row = self._read(self._ds("state"), 0)
        return {k: _text(row[k]) for k in row.dtype.names}

    @property
    def meta(self) -> dict[str, Any]:
        """Root attributes (protocol, started, operator, package_version, git_commit, host, ...)
        with the live fields (status, reason, ended, steps_done) taken from /state, plus
        `files`: the texts stored under /meta, and `sha256`: theirs."""
        d = {k: _text(v) for k, v in self._f.attrs.items()}
        st = self.state
        d["stored_status"] = st["status"]
        d["status"] = self.status
        d["reason"] = st["reason"]
        d["ended"] = st["ended"]
        d["updated"] = st["updated"]
        d["steps_done"] = st["steps_done"]
        d["samples"] = st["samples"]
        for k in ("channels", "results"):
            if isinstance(d.get(k), str):
                d[k] = json.loads(d[k])
        d["files"] = self.files
        d["sha256"] = {k: _text(self._f["meta"][k].attrs.get("sha256", "")) for k in self._f["meta"]}
        return d

    @property
    def files(self) -> dict[str, str]:
        """The files stored verbatim under /meta (protocol.yaml, rig.yaml, parameters.yaml, ...)."""
        out = {}
        for k, ds in self._f["meta"].items():
            v = self._read(ds)
            if isinstance(v, np.ndarray):        # layout 3: shape (1,), fixed-length UTF-8
                v = v[0] if v.size else b""
            out[k] = _text(v) if isinstance(v, (bytes, np.bytes_)) else str(v)
        return out

    def verify(self) -> dict[str, bool]:
        """For each /meta file, whether its text still matches its SHA-256 attribute."""
        out = {}
        for k, text in self.files.items():
            want = _text(self._f["meta"][k].attrs.get("sha256", ""))
            out[k] = hashlib.sha256(text.encode("utf-8")).hexdigest() == want
        return out

    @property
    def protocol(self) -> str:
        return _text(self._f.attrs.get("protocol", ""))

    @property
    def stored_status(self) -> str:
        """The status as written: 'running' if the writer never closed the file."""
        return self.state["status"]

    @property
    def status(self) -> str:
        """'completed', 'aborted', 'failed'; 'running' while a live writer holds it; 'crashed'
        when it was left 'running' by a writer that is gone (killed, power lost)."""
        st = self.state
        if st["status"] != "running":
            return st["status"]
        return "running" if self._writer_alive(st) else "crashed"

    def _writer_alive(self, st: dict[str, Any]) -> bool:
        upd = _parse_iso(st.get("updated", ""))
        fresh = upd is not None and (_now() - upd).total_seconds() < HEARTBEAT_STALE_S
        host = _text(self._f.attrs.get("host", ""))
        pid = int(self._f.attrs.get("pid", 0) or 0)
        if host == socket.gethostname() and pid:
            return fresh and _pid_alive(pid)
        return fresh

    @property
    def crashed(self) -> bool:
        return self.status == "crashed"

    @property
    def reason(self) -> str:
        st = self.state
        if st["status"] == "running" and self.status == "crashed":
            return st["reason"] or (f"the writer stopped without closing the file "
                                    f"(last update {st['updated']})")
        return st["reason"]

    @property
    def started(self) -> _dt.datetime | None:
        return _parse_iso(_text(self._f.attrs.get("started", "")))

    @property
    def ended(self) -> _dt.datetime | None:
        """When it was closed; for a crashed or running session, its last update."""
        st = self.state
        return _parse_iso(st["ended"]) or _parse_iso(st["updated"])

    @property
    def duration_s(self) -> float | None:
        a, b = self.started, self.ended
        return (b - a).total_seconds() if a and b else None

    @property
    def n_steps(self) -> int:
        return int(self._f.attrs.get("n_steps", len(self._f["steps"])))

    @property
    def steps_done(self) -> int:
        return int(self.state["steps_done"])

    @property
    def channels(self) -> dict[str, dict[str, str]]:
        """kind -> {channel: units}"""
        return json.loads(_text(self._f.attrs.get("channels", "{}")))

    # -- tables
    def _summary_records(self) -> np.ndarray:
        return self._read(self._ds("summary"))

    @property
    def summary(self) -> pd.DataFrame:
        """One row per ended step (index: step), setpoints, statistics and results.
        Units in `df.attrs['units']`."""
        arr = self._summary_records()
        df = pd.DataFrame.from_records(arr) if arr.size else pd.DataFrame(
            {n: pd.Series(dtype=arr.dtype[n].str if arr.dtype[n].kind != "S" else object)
             for n in arr.dtype.names})
        for c in df.columns:
            if arr.dtype[c].kind == "S":
                df[c] = [_text(x) for x in df[c]]
        df = df.set_index("index")
        df.attrs["units"] = json.loads(_text(self._f["summary"].attrs.get("units", "{}")))
        return df

    @property
    def events(self) -> pd.DataFrame:
        arr = self._read(self._ds("events"))
        names = list(arr.dtype.names or _EVENT_DT.names)
        df = pd.DataFrame.from_records(arr) if arr.size else pd.DataFrame(columns=names)
        for c in ("time", "kind", "message"):
            if arr.size:
                df[c] = [_text(x) for x in df[c]]
        if arr.size and "text_bytes" in names and "event_text" in self._f:
            # layout 2: the whole message (layout 1 files keep their first 256 bytes only)
            text = self._read(self._ds("event_text")).tobytes()
            full = []
            for m, o, nb in zip(df["message"], arr["text_offset"], arr["text_bytes"]):
                chunk = text[int(o):int(o) + int(nb)]
                full.append(chunk.decode("utf-8", "replace") if len(chunk) == nb else m)
            df["message"] = full
        return df.drop(columns=[c for c in ("text_offset", "text_bytes") if c in df.columns])

    @property
    def residual_windows(self) -> pd.DataFrame:
        """The live twin's residual windows (every `window_cycles` whole pump cycles of each
        measure phase): one row per window, `step`, `t0_s`, `t1_s` and, per channel, the
        residual's `<ch>_mean`, `<ch>_amp` (half the peak-to-peak) and `<ch>_rms`, in the
        channel's SI units (`df.attrs['units']`). Empty without a twin. Read from the
        `residual_windows` events (one JSON list per step; sessions of layout 1 kept only their
        first 256 bytes, so their windows are not read)."""
        rows: list[dict[str, Any]] = []
        ev = self.events if "event_text" in self._f else pd.DataFrame(columns=["kind", "message"])
        for msg in ev.loc[ev["kind"] == "residual_windows", "message"]:
            try:
                rows.extend(json.loads(msg))
            except ValueError:
                continue
        df = pd.DataFrame(rows)
        units = {}
        chans = self.channels.get("residual", {})
        for c in df.columns:
            base = c.rsplit("_", 1)[0]
            if c in ("t0_s", "t1_s"):
                units[c] = "s"
            elif base in chans:
                units[c] = chans[base]
        df.attrs["units"] = units
        return df

    def _step_group(self, i: int) -> h5py.Group:
        names = {int(n): n for n in self._f["steps"]}
        if i not in names:
            raise IndexError(f"step {i} is not in this session (0..{self.n_steps - 1})")
        return self._f["steps"][names[i]]

    @property
    def steps(self) -> list[StepInfo]:
        rows = {int(r["index"]): r for r in self._summary_records()}
        names = self._summary_records().dtype.names or ()
        fixed = {"index", "status", "reason", "started", "ended", "t_start_s", "t_end_s", "n_samples"}
        running = self.stored_status == "running"
        alive = running and self.status == "running"
        out = []
        for name in sorted(self._f["steps"], key=int):
            g = self._f["steps"][name]
            i = int(name)
            a = {k: _text(v) for k, v in g.attrs.items()}
            prompts = a.get("prompts", "[]")
            try:
                prompts = json.loads(prompts) if isinstance(prompts, str) else list(prompts)
            except ValueError:
                prompts = [prompts]
            n = self._n_samples(g)
            if i in rows:
                r = rows[i]
                status = _text(r["status"])
                results = {k: _text(r[k]) for k in names if k not in fixed and k not in _STEP_NUMERIC}
                results.update({k: _text(r[k]) for k in ("reason", "started", "ended",
                                                         "t_start_s", "t_end_s")})
            else:
                results = {}
                cur = int(self.state["current_step"])
                if n or cur == i:
                    status = "running" if alive else "incomplete"
                else:
                    status = "not run"
            sp = {k: float(a[k]) for k in ("frequency_hz", "vpp_v", "bias_v", "accumulator_pa",
                                            "load_kg") if k in a}
            out.append(StepInfo(index=i, setpoints=sp, settle_s=float(a.get("settle_s", math.nan)),
                                measure_s=float(a.get("measure_s", math.nan)),
                                ramp_s=float(a.get("ramp_s", math.nan)), prompts=prompts,
                                status=status, n_samples=n, results=results, attrs=a))
        return out

    def _tables(self, g: h5py.Group) -> list[tuple[h5py.Dataset, list[dict[str, str]]]]:
        """Layout 3: a step's tables (`channels.<clock>`, `twin.<clock>`) and their columns
        (kind, channel, value field, valid field, units), read from the field names: in a
        `channels.` table a value field is the channel's name, in a `twin.` table it is
        `model.<channel>` or `residual.<channel>`; `<value field>:valid` is its validity."""
        units = self.channels
        out = []
        for name in g:
            ds = g[name]
            if not isinstance(ds, h5py.Dataset) or ds.dtype.names is None:
                continue
            scope = name.split(".", 1)[0]
            if scope not in ("channels", "twin"):
                continue
            if self._swmr:
                ds.refresh()
            cols = []
            for fname in ds.dtype.names:
                if fname == "time" or fname.endswith(":valid"):
                    continue
                kind, ch = ("channels", fname) if scope == "channels" else fname.split(".", 1)
                cols.append({"kind": kind, "channel": ch, "value": fname,
                             "valid": fname + ":valid",
                             "units": units.get(kind, {}).get(ch, "")})
            out.append((ds, cols))
        return out

    def _written(self, ds: h5py.Dataset, okfield: str) -> int:
        """How many rows of a table a channel has written: up to its last validity byte that is
        not NOT_WRITTEN (channels are written one after another, so only a tail can be unwritten;
        its tail is read, not the whole column)."""
        rows = ds.shape[0]
        k = min(rows, 1)                  # mostly the last row is the channel's: one row read
        while k:
            ok = self._read(ds.fields(okfield), np.s_[rows - k:rows], ds.name)
            idx = np.flatnonzero(ok != NOT_WRITTEN)
            if idx.size:
                return rows - k + int(idx[-1]) + 1
            if k == rows:
                return 0
            k = min(rows, 64 * k)
        return 0

    def step_channels(self, i: int) -> dict[str, list[str]]:
        """kind -> the channels step i has data places for (declared order first)."""
        g = self._step_group(i)
        found: dict[str, list[str]] = {}
        if self.layout_version >= 3:
            for _ds, cols in self._tables(g):
                for c in cols:
                    found.setdefault(c["kind"], []).append(c["channel"])
        else:
            for kind in KINDS:
                if kind in g:
                    found[kind] = list(g[kind])
        out = {}
        for kind, names in found.items():
            declared = list(self.channels.get(kind, {}))
            out[kind] = [n for n in declared if n in names] + sorted(set(names) - set(declared))
        return out

    def _n_samples(self, g: h5py.Group, kind: str = "channels") -> int:
        if self.layout_version >= 3:
            return sum(self._written(ds, c["valid"]) for ds, cols in self._tables(g)
                       for c in cols if c["kind"] == kind)
        if kind not in g:
            return 0
        total = 0
        for cg in g[kind].values():
            ds = cg["value"]
            if self._swmr:
                ds.refresh()
            total += ds.shape[0]
        return total

    # -- data
    def channel(self, i: int, name: str, kind: str = "channels") -> Channel:
        """One channel of step i as arrays (time s, value float64, valid bool)."""
        g = self._step_group(i)
        if self.layout_version >= 3:
            for ds, cols in self._tables(g):
                for c in cols:
                    if c["kind"] == kind and c["channel"] == name:
                        n = self._written(ds, c["valid"])
                        rows = self._read(ds.fields(["time", c["value"], c["valid"]]), np.s_[:n],
                                          ds.name)
                        # values are stored in their source's width (float32 for the rig's
                        # sensors) and given as float64, as before
                        return Channel(name, c["units"], rows["time"].astype(np.float64),
                                       rows[c["value"]].astype(np.float64),
                                       rows[c["valid"]] == 1)
            raise KeyError(f"step {i} has no {kind} channel {name!r}")
        cg = g[kind][name]
        ds = [cg[n] for n in ("time", "value", "valid")]
        if self._swmr:
            for d in ds:
                d.refresh()
        n = min(d.shape[0] for d in ds)  # a crash can leave them a block apart
        t, v, ok = (self._read(d, np.s_[:n]) for d in ds)
        return Channel(name, _text(ds[1].attrs.get("units", "")), t.astype(np.float64, copy=False),
                       v.astype(np.float64, copy=False), ok.astype(bool))

    def step(self, i: int, kind: str = "channels", mask_invalid: bool = True) -> pd.DataFrame:
        """Step i as a DataFrame: index `time_s` (rig clock), one column per channel (SI units,
        in `df.attrs['units']`); invalid samples are NaN unless mask_invalid=False. Channels on
        different time bases are joined on time (NaN where a channel has no sample)."""
        have = self.step_channels(i)
        if kind not in have:
            raise KeyError(f"step {i} has no {kind!r} data (has: {list(have)})")
        chans = [self.channel(i, name, kind) for name in have[kind]]
        units = {c.name: c.units for c in chans}
        if not chans:
            df = pd.DataFrame(index=pd.Index([], name="time_s", dtype="f8"))
        else:
            vals = {}
            for c in chans:
                v = c.value.copy()
                if mask_invalid:
                    v[~c.valid] = np.nan
                vals[c.name] = v
            t0 = chans[0].time
            if all(c.time.shape == t0.shape and np.array_equal(c.time, t0) for c in chans):
                df = pd.DataFrame(vals, index=pd.Index(t0, name="time_s"))
            else:
                series = []
                for c in chans:
                    s = pd.Series(vals[c.name], index=c.time, name=c.name)
                    series.append(s[~s.index.duplicated(keep="last")])
                df = pd.concat(series, axis=1).sort_index()
                df.index.name = "time_s"
        df.attrs["units"] = units
        return df


def open(path: str | os.PathLike) -> Session:  # noqa: A001 - rig.session.open, as in the issue
    """Open a session file for reading (also one still being written, or left by a crash)."""
    return Session(path)


def open_or_raise(path: str | os.PathLike, error: type[Exception]) -> Session:
    """`open`, for a command given a file: an absent file or one that is not a session raises
    `error` with one line naming the file."""
    p = Path(path)
    if not p.is_file():
        raise error(f"{p}: no such session file")
    try:
        return Session(p)
    except (OSError, ValueError) as e:
        raise error(f"{p}: not a meha-rig session file ({e})") from None


_PART_RE = re.compile(r"^\..+\.h5\.(\d+)\.(\d+|compact)\.part$")


def clean_stale_parts(directory: str | os.PathLike = "sessions") -> list[Path]:
    """Remove the hidden files a killed writer left in `directory`: a session being set up
    (`.<name>.<pid>.<n>.part`) or being compacted (`.<name>.<pid>.compact.part`, the session
    itself is whole beside it), when that pid no longer runs. Returns what it removed."""
    d = Path(directory)
    if not d.is_dir():
        return []
    gone = []
    for q in d.glob(".*.part"):
        m = _PART_RE.match(q.name)
        if m and not _pid_alive(int(m.group(1))):
            try:
                q.unlink()
                gone.append(q)
            except OSError:
                pass
    return gone


def list_sessions(directory: str | os.PathLike = "sessions") -> list[Path]:
    d = Path(directory)
    if d.is_file():
        return [d]
    return sorted(p for p in d.glob("*.h5") if p.is_file())
