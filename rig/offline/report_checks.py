"""The report's lines on the rig's plausibility checks: what the commissioning checks before the
first step found (/commissioning/checks) and which steps a per-step monitor found implausible
(the summary's plausible_<check> columns; rig/run/plausibility.py)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rig.offline.report_sessions import SessionLike

__all__ = ["checks_notes"]


def _commissioning(s: SessionLike) -> list[str]:
    f = s.file
    if "commissioning/checks" not in f:
        return ["commissioning checks: none recorded (a session from before them)"]
    rows = f["commissioning/checks"][:]
    if not len(rows):
        return ["commissioning checks: not run (every check off, or the run ended before them)"]
    dec = lambda b: b.decode(errors="replace")  # noqa: E731
    res = [dec(r["result"]) for r in rows]
    out = [
        f"commissioning checks: {res.count('pass')} passed, {res.count('fail')} failed, "
        f"{res.count('off')} off"
    ]
    for r in rows:
        if dec(r["result"]) == "fail":
            out.append(
                f"commissioning check {dec(r['check'])} ({dec(r['effect'])}): "
                f"{dec(r['instrument'])}: {dec(r['detail'])}"
            )
        elif dec(r["result"]) == "off":
            out.append(f"commissioning check {dec(r['check'])}: off (the rig file)")
    return out


def _monitors(s: SessionLike) -> list[str]:
    sm = s.summary
    cols = [c for c in sm.columns if str(c).startswith("plausible_")]
    if not cols:
        return []
    out = []
    for c in cols:
        v = [float(x) for x in sm[c]]
        judged = [x for x in v if math.isfinite(x)]
        bad = [i + 1 for i, x in enumerate(v) if math.isfinite(x) and x == 0]
        name = str(c).removeprefix("plausible_")
        if bad:
            out.append(f"plausibility {name}: NOT plausible in step(s) {', '.join(map(str, bad))}")
        else:
            out.append(f"plausibility {name}: plausible in {len(judged)} of {len(v)} step(s)")
    return out


def checks_notes(s: SessionLike) -> list[str]:
    """The report's notes on the checks (never raises for a session without them)."""
    try:
        return _commissioning(s) + _monitors(s)
    except Exception as e:  # noqa: BLE001 - a note, never the report's failure
        return [f"the plausibility checks could not be read: {type(e).__name__}: {e}"]
