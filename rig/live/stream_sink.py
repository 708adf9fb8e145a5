"""What both flavours of the rerun stream (`Stream` in this process, `StreamProcess` in a child)
share, and where a stream goes: the sink names and their checks, the choice of a sink (a spawn
with no display falls back to a saved .rrd), the kinds of series and the stats record.
No rerun import here: the child process's parent side uses it before rerun is loaded.
"""

from __future__ import annotations

import os
import socket
import warnings
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any, Mapping

#: the sinks a Stream can have
SINKS = ("spawn", "save", "connect", "serve", "off")
APPLICATION_ID = "meha-rig"
#: the kinds of series: measured (a session's "channels"), model (the twin), residual
KINDS = ("measured", "model", "residual")
KIND_ALIASES = {
    "measured": "measured",
    "channels": "measured",
    "model": "model",
    "residual": "residual",
}


def relay_path() -> str:
    """The path of a rerun server's URL: "relay" from rerun-sdk 0.47 on (which still accepts
    "proxy"), "proxy" before. From the installed version, without importing rerun."""
    try:
        major, minor = (int(x) for x in version("rerun-sdk").split(".")[:2])
    except (PackageNotFoundError, ValueError):
        return "relay"
    return "relay" if (major, minor) >= (0, 47) else "proxy"


#: where "connect" goes when no URL is given
DEFAULT_CONNECT_URL = f"rerun+http://127.0.0.1:9876/{relay_path()}"


def kind_of(kind: str) -> str:
    """The series kind of `kind` ("channels" means measured); ValueError if it is none."""
    k = KIND_ALIASES.get(kind)
    if k is None:
        raise ValueError(f"kind must be one of {KINDS}, not {kind!r}")
    return k


@dataclass
class StreamStats:
    """What the stream did (a snapshot; `Stream.stats`)."""

    sink: str
    target: str  # the .rrd path, the URL connected to, or the served URI
    queued_blocks: int  # blocks taken in by log_blocks
    sent_blocks: int
    sent_samples: int  # valid samples handed to rerun by send_columns (whether a
    # remote viewer got them is rerun's business: see errors)
    invalid_samples: int  # samples not sent because they were flagged invalid
    dropped_blocks: int  # dropped because the queue was full (or the sink had failed)
    dropped_samples: int
    dropped_events: int  # step/event/sweep items dropped (only if the worker is stuck)
    send_calls: int  # send_columns calls
    errors: int  # rerun calls that raised
    first_error: str
    failed: bool  # the sink could not be set up: nothing more is sent
    notes: tuple[str, ...]  # e.g. "no display: spawn fell back to save"
    parts: int = 1  # .rrd files written (save: a new part every part_s; rrd_part_path)
    rate_hz: float | None = None  # the envelope's bins a second; None: every sample sent
    reduced_samples: int = 0  # valid samples the envelope stood for, not sent themselves
    cpu_s: float | None = None  # a StreamProcess's child: its CPU seconds (user + system), all told


def has_display(env: Mapping[str, str] | None = None) -> bool:
    """Whether a viewer window can be opened here (DISPLAY or WAYLAND_DISPLAY is set)."""
    env = os.environ if env is None else env
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def default_sink(env: Mapping[str, str] | None = None) -> str:
    """`spawn` when a display is present, else `save` (an .rrd beside the session)."""
    return "spawn" if has_display(env) else "save"


def rrd_path_for(session_path: str | os.PathLike) -> Path:
    """The default .rrd of a session: beside its .h5, same name."""
    return Path(session_path).with_suffix(".rrd")


def rrd_part_path(path: str | os.PathLike, part: int) -> Path:
    """Part `part` (1, 2, ...) of a saved stream: the first is `path` itself, the next ones
    beside it as <name>.part002.rrd, ... (one recording: a viewer given them all merges them)."""
    p = Path(path)
    return p if part <= 1 else p.with_name(f"{p.stem}.part{part:03d}{p.suffix}")


def rrd_parts(path: str | os.PathLike) -> list[Path]:
    """Every part of the saved stream at `path` that exists, in order."""
    p = Path(path)
    more = sorted(p.parent.glob(f"{p.stem}.part[0-9][0-9][0-9]{p.suffix}"))
    return ([p] if p.exists() else []) + more


def free_local_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on `host` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def check_sink(sink: str, kw: Mapping[str, Any]) -> None:
    """ValueError unless `sink` is one of SINKS with what it needs (a path to save to, a rerun
    URL to connect to) in `kw`."""
    if sink not in SINKS:
        raise ValueError(f"rerun sink must be one of {', '.join(SINKS)}, not {sink!r}")
    if sink == "save" and kw.get("path") is None:
        raise ValueError("rerun sink 'save' needs a path for the .rrd file")
    url = kw.get("url")
    if (
        sink == "connect"
        and url
        and not url.startswith(("rerun://", "rerun+http://", "rerun+https://"))
    ):
        raise ValueError(
            f"rerun URL must start with rerun://, rerun+http:// or "
            f"rerun+https:// (e.g. rerun+http://127.0.0.1:9876/relay), not {url!r}"
        )


@dataclass(frozen=True)
class SinkChoice:
    """The sink a stream ends up with and where its data goes."""

    sink: str
    path: Path | None
    url: str | None
    bind: str
    port: int | None
    target: str  # the .rrd path, the URL, or the URI served ("" for spawn, off)
    notes: tuple[str, ...] = field(default_factory=tuple)


def resolve_sink(
    sink: str,
    *,
    path: str | os.PathLike | None,
    url: str | None,
    bind: str,
    port: int | None,
    env: Mapping[str, str] | None,
) -> SinkChoice:
    """The sink as it will be used (checked before, `check_sink`): "spawn" with no display is
    not tried, it falls back to "save" at `path` with a warning (to "off" if no path is given);
    "connect" gets the default URL; "serve" its port (0: a free one; default 9876)."""
    notes: tuple[str, ...] = ()
    if sink == "spawn" and not has_display(env):
        if path is not None:
            msg = (
                f"no display (DISPLAY/WAYLAND_DISPLAY unset): not spawning a viewer; "
                f"saving to {path} instead"
            )
            sink = "save"
        else:
            msg = "no display (DISPLAY/WAYLAND_DISPLAY unset) and no .rrd path: rerun off"
            sink = "off"
        notes = (msg,)  # also in stats.notes, for the terminal
        warnings.warn(msg, RuntimeWarning, stacklevel=3)  # (at the Stream's caller)
    if sink == "connect":
        url = url or DEFAULT_CONNECT_URL
    if sink == "serve":
        port = (
            free_local_port(bind if bind not in ("0.0.0.0", "") else "127.0.0.1")
            if port == 0
            else (9876 if port is None else int(port))
        )
    p = Path(path) if path is not None else None
    target = ""
    if sink == "save":
        target = str(p)
    elif sink == "connect":
        target = str(url)
    elif sink == "serve":
        target = f"rerun+http://{bind or '0.0.0.0'}:{port}/{relay_path()}"
    return SinkChoice(sink, p, url, bind, port, target, notes)
