"""`rig sessions [DIR]`: list session files with protocol, status, steps done and duration."""
from __future__ import annotations

from pathlib import Path

import click


def _dur(s: float | None) -> str:
    if s is None:
        return "-"
    s = max(0.0, float(s))
    if s < 60:
        return f"{s:.1f} s"
    m, sec = divmod(s, 60)
    if m < 60:
        return f"{int(m)} min {int(sec):02d} s"
    h, m = divmod(m, 60)
    return f"{int(h)} h {int(m):02d} min"


def describe(path: Path) -> dict[str, str]:
    """One row of the listing (never raises: an unreadable file is listed as such)."""
    from rig import session as S  # h5py and pandas only when the command runs
    try:
        with S.open(path) as s:
            reason = s.reason
            return {"file": path.name, "protocol": s.protocol, "status": s.status,
                    "steps": f"{s.steps_done}/{s.n_steps}", "duration": _dur(s.duration_s),
                    "started": S._iso(s.started) if s.started else "-", "reason": reason}
    except Exception as e:  # noqa: BLE001 - a listing must show every file
        return {"file": path.name, "protocol": "-", "status": "unreadable", "steps": "-",
                "duration": "-", "started": "-", "reason": f"{type(e).__name__}: {e}"[:120]}


@click.command("sessions")
@click.argument("directory", required=False, default="sessions", metavar="[DIR]")
def sessions(directory: str) -> None:
    """List the session files in DIR (default: sessions/): protocol, status, steps done and
    duration. A session whose writer died without closing it is shown as `crashed`."""
    from rig import session as S
    d = Path(directory)
    if not d.exists():
        click.echo(f"error: no such directory: {d}", err=True)
        raise SystemExit(2)
    files = S.list_sessions(d)
    if not files:
        click.echo(f"no sessions in {d}")
        return
    rows = [describe(p) for p in files]
    cols = ["file", "protocol", "status", "steps", "duration", "started"]
    w = {c: max(len(c), *(len(r[c]) for r in rows)) for c in cols}
    click.echo("  ".join(f"{c:<{w[c]}}" for c in cols) + "  reason")
    for r in rows:
        click.echo("  ".join(f"{r[c]:<{w[c]}}" for c in cols) + (f"  {r['reason']}" if r["reason"] else ""))
