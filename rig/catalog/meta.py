"""A session's searchable metadata for the catalog, read by the session reader: JSON values
only (Tiled stores and searches them), names in SI or with their unit."""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import socket
from pathlib import Path
from typing import Any

#: the spec Tiled records on every registered session (a search can ask for it)
SPEC = "meha-rig-session"
#: the media type of a session file, served by rig.catalog.adapter:SessionAdapter
MIMETYPE = "application/x-meha-rig-session"


def _json(text: object, default: Any) -> Any:  # a JSON value
    if not isinstance(text, str):
        return text if text is not None else default
    try:
        return json.loads(text)
    except ValueError:
        return default


def flow_error_stats(values: list[float]) -> dict[str, float | int | None]:
    """The steps' flow error (model vs measured, %): count, mean, RMS and largest magnitude;
    None where no step has one (no twin)."""
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    if not v:
        return {"n": 0, "mean_pct": None, "rms_pct": None, "max_abs_pct": None}
    return {
        "n": len(v),
        "mean_pct": sum(v) / len(v),
        "rms_pct": math.sqrt(sum(x * x for x in v) / len(v)),
        "max_abs_pct": max(abs(x) for x in v),
    }


def file_sha256(path: Path) -> str:
    """The file's SHA-256 (what `rig fit` records of the sessions it read)."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def session_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The catalog entry's metadata of one session file (SessionFileError if it is not one)."""
    from rig import session as S

    p = Path(path).resolve()
    with S.open(p) as s:
        attrs = s.meta
        summary = s.summary
        st = p.stat()
        errs = summary["flow_error_pct"].tolist() if "flow_error_pct" in summary else []
        return {
            "protocol": s.protocol,
            "rig": str(attrs.get("rig_name", "")),
            "rig_simulated": bool(attrs.get("rig_simulated", False)),
            "actuator_serial": str(attrs.get("actuator_serial", "")),
            "started": str(attrs.get("started", "")),
            "ended": str(attrs.get("ended", "")),
            "status": s.status,
            "reason": s.reason,
            "n_steps": s.n_steps,
            "steps_done": s.steps_done,
            "operator": str(attrs.get("operator", "")),
            "host": str(attrs.get("host", "")),
            "calibrations": _json(attrs.get("calibrations"), {}),
            "params_sha256": attrs["sha256"].get("parameters.yaml", ""),
            "protocol_sha256": attrs["sha256"].get("protocol.yaml", ""),
            "flow_error": flow_error_stats(errs),
            "layout_version": s.layout_version,
            "package_version": str(attrs.get("package_version", "")),
            "file": {
                "name": p.name,
                "path": str(p),
                "size_bytes": st.st_size,
                "mtime_ns": st.st_mtime_ns,
                "sha256": file_sha256(p),
            },
        }


def catalog_key(md: dict[str, Any]) -> str:
    """The entry's name in the catalog: the rig's name, the session file's stem and 8 hex digits
    of the file's host and path (two benches, even of one name, may start a session in the same
    second; the same file is the same entry), in characters a URL path keeps as they are."""
    stem = Path(md["file"]["name"]).stem
    rig = re.sub(r"[^A-Za-z0-9_.-]+", "-", md.get("rig", "")).strip("-")
    where = hashlib.sha256(f"{socket.gethostname()}:{md['file']['path']}".encode()).hexdigest()
    return f"{rig}_{stem}_{where[:8]}" if rig else f"{stem}_{where[:8]}"
