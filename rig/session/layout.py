"""The session file's layout: its version, the fixed-width records (/state, /events), the
statuses and kinds, the errors, the clocks and how series are chunked, and how texts and times
are stored. The layout is described in docs/sessions.md; the writer and the reader share this.

Compact (docs/sessions.md, "Storage"): every series is chunked to its step's expected length
(from the plan's durations and the channel's rate), shuffled and deflated, with a fletcher32
checksum (a corrupted chunk is a read error, never a wrong value); values are stored in the
width of their source (float32 for the rig's 32-bit sensors), and the channels stamped on one
clock (the CAN SYNC, the flow meter's polls) share one float64 time dataset per step (each
channel's `time` is a hard link to it). The file is written with the HDF5 1.10 format
(`libver=("v110", "v110")`, the lowest SWMR allows), so HDF5 1.10 tools read it.
"""

from __future__ import annotations

import datetime as _dt
import errno as _errno
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

LAYOUT_VERSION = 5
#: the HDF5 format bounds the writer uses: the lowest that SWMR allows (HDF5 1.10 reads it)
LIBVER = ("v110", "v110")
#: the writer's HDF5 metadata cache, a fixed size (bytes as HDF5 counts them): HDF5's default
#: (2 MB, growing to 32 MB) kept the object headers of every step written so far, ~11 entries a
#: step at ~3 kB of memory each against ~0.2 kB counted, so a 1000-step --fast run grew by
#: 34 kB a step from step ~600 on; at 256 kB it stayed flat (1.3 kB a step to step 1500), its
#: hit rate the same 0.95 (a step's writes touch that step's tables and the records only)
MDC_BYTES = 256 * 1024
#: HDF5's chunk cache of the file's datasets by default: none. The records (/state, /summary,
#: /events, /event_text) are written a row or an event at a time and flushed at once, so a cache
#: saves them nothing; with the library's default (HDF5 2.0: 8 MB a dataset) each keeps the
#: chunks it wrote until it is full (/event_text takes ~7 kB a step: 8 MB in ~1100 steps), and
#: the rig process grew ~8 kB a step (--fast sweep_200Hz repeated, twin on, steps 300-700: 10.9
#: kB a step, 2.3 with none for the records; 2026-12-24). Set on the file: H5Fstart_swmr_write
#: reopens the datasets open at that moment with the file's default, whatever they were opened
#: with (HDFGroup/hdf5 #1730; a per-dataset setting on the records was measured to change nothing)
RECORDS_CHUNK_CACHE_BYTES = 0
#: a step's tables have a chunk cache of their own (opened after SWMR starts, let go at the
#: step's end): the chunk being filled stays in memory between flushes, rewritten once a flush,
#: not once a write (without it the file grew a third faster, paced). Slots: a step holds a few
#: chunks a table (HDF5 1.x's default 521); bytes: HDF5 2.0's default, above the largest chunk
#: of up to 55 channels at one clock (16384 rows of 8 + 9 bytes a channel; a chunk larger than
#: the cache bypasses it, rewritten once a write); the shipped rig's largest is 156 kB
TABLE_CHUNK_CACHE = (521, 8 * 1024 * 1024, 0.75)  # slots, bytes, w0 (HDF5's default)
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
STATUSES = (
    "completed",
    "completed_with_invalid_data",
    "completed_model_disagrees",  # steps outside the twin's band (rig.run.verdict)
    "aborted",
    "failed",
)
#: the statuses of a session whose writer is at work: running, or suspended (rig.run.suspend:
#: the drive held, acquisition going on; /state's reason says why)
LIVE_STATUSES = ("running", "suspended")
#: how a step can end
STEP_STATUSES = ("completed", "invalid_data", "aborted", "failed", "incomplete")
#: kinds of per-step data: measured channels, the live twin's predictions, residuals
KINDS = ("channels", "model", "residual")
#: a session whose writer has not updated /state for this long is reported as crashed
HEARTBEAT_STALE_S = 10.0

_S_STATUS, _S_REASON, _S_TIME, _S_KIND, _S_MSG = 32, 256, 32, 32, 256
_CHANNEL_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.+-]{0,63}$")

_STATE_DT = np.dtype(
    [
        ("status", f"S{_S_STATUS}"),
        ("reason", f"S{_S_REASON}"),
        ("started", f"S{_S_TIME}"),
        ("ended", f"S{_S_TIME}"),
        ("updated", f"S{_S_TIME}"),
        ("current_step", "i4"),
        ("steps_done", "i4"),
        ("samples", "i8"),
    ]
)
_EVENT_DT = np.dtype(
    [
        ("t_s", "f8"),
        ("time", f"S{_S_TIME}"),
        ("step", "i4"),
        ("kind", f"S{_S_KIND}"),
        ("message", f"S{_S_MSG}"),
        ("text_offset", "i8"),
        ("text_bytes", "i8"),
    ]
)
#: setpoint/duration keys of a step, in the order of the summary's columns
_STEP_NUMERIC = (
    "frequency_hz",
    "vpp_v",
    "bias_v",
    "accumulator_pa",
    "load_kg",
    "ramp_s",
    "settle_s",
    "measure_s",
)


# --------------------------------------------------------------------------------------------
# errors, clocks, storage widths


class SessionFileError(ValueError):
    """A file that cannot be read as a session (not HDF5, truncated, corrupted, not ours): the
    message is one line and names the file."""


class SessionDiskFull(OSError):
    """The disk filled while a session was written: the file was closed (status `failed`) and
    holds everything up to its last flush; `path` is the session, `step` the last step in it."""

    def __init__(self, directory: Path, path: Path, step: int) -> None:
        kept = (
            f"session kept up to step {step}"
            if step >= 0
            else "session kept, before its first step"
            if path.exists()
            else "no session written"
        )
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
#: own tolerance, >= 1e-6 relative, is far above float32's 6e-8; a counted channel's model is stored
#: to its step, rig.session.counts.model_step).
def _rig_channels() -> tuple[dict[str, str], dict[str, str]]:
    from drivers.channels import CAN_CHANNELS, FLOW_CHANNELS

    return dict(CAN_CHANNELS), dict(FLOW_CHANNELS)


def default_clocks(
    channels: Mapping[str, str] | Sequence[str], sync_hz: float = 1000.0, poll_hz: float = 15.0
) -> dict[str, Clock]:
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
            raise ValueError(
                f"channel {name!r}: dtype {dtypes[name]!r}: allowed are float32 "
                f"(f4) and float64 (f8)"
            )
        return f"f{dt.itemsize}"
    can, flow = _rig_channels()
    return "f4" if name in can or name in flow else "f8"


def field_names(dt: np.dtype) -> tuple[str, ...]:
    """The fields of a structured dtype (an HDF5 compound type); TypeError for a plain one."""
    if dt.names is None:
        raise TypeError(f"dtype {dt} is not a structured (compound) type")
    return dt.names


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
# the plan's steps and channels, as the layout takes them; the tables' field names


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


def declared_kinds(
    channels: Mapping[str, str] | None,
    model: Mapping[str, str] | None,
    residual: Mapping[str, str] | None,
) -> dict[str, dict[str, str]]:
    """kind -> {channel: units} of a session (model and residual only if given), checked."""
    kinds = {"channels": dict(channels or {})}
    if model:
        kinds["model"] = dict(model)
    if residual:
        kinds["residual"] = dict(residual)
    check_channel_names(kinds)
    return kinds


def check_channel_names(kinds: Mapping[str, Mapping[str, str]]) -> None:
    """Every channel name a valid dataset field (no '/'), its units a string."""
    for kind, chans in kinds.items():
        for name, units in chans.items():
            if not _CHANNEL_RE.match(name):
                raise ValueError(
                    f"{kind} channel name {name!r}: use letters, digits, _ . + - "
                    f"(at most 64, no '/')"
                )
            if not isinstance(units, str):
                raise ValueError(f"{kind} channel {name!r}: units must be a string")


def clock_of_channels(clocks: Mapping[str, Clock], names: Sequence[str]) -> dict[str, str]:
    """channel -> the name of its clock (checked: valid names, rates > 0, one clock each); a
    channel in no clock has a clock of its own, named by it."""
    clock_of: dict[str, str] = {}
    for cname, ck in clocks.items():
        if not re.match(r"^[A-Za-z0-9_][A-Za-z0-9_.+-]{0,63}$", cname):
            raise ValueError(f"clock name {cname!r}: use letters, digits, _ . + -")
        if not (
            isinstance(ck.rate_hz, (int, float)) and math.isfinite(ck.rate_hz) and ck.rate_hz > 0
        ):
            raise ValueError(f"clock {cname!r}: rate_hz must be > 0, not {ck.rate_hz!r}")
        for c in ck.channels:
            if c in clock_of:
                raise ValueError(f"channel {c!r} is in two clocks ({clock_of[c]}, {cname})")
            clock_of[c] = cname
    for c in names:  # a channel of its own: its own clock, named by it
        if c not in clock_of:
            if c in clocks:
                raise ValueError(f"channel {c!r} has no clock but a clock has its name")
            clock_of[c] = c
    return clock_of


# --------------------------------------------------------------------------------------------
# texts and times as stored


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


def _fixed(s: object, n: int) -> bytes:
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
