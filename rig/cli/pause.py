"""`rig pause` / `rig resume`: ask a running `rig run` (another terminal's) to suspend its step
with the drive held, or to resume it (the step re-run from its settle): rig.run.suspend.

The run is found by its control file beside its session (rig.run.control) in --out (default
`sessions`, as `rig run`'s); with more than one running there, name the session. The command
waits for the run's answer (at most --timeout seconds) and says in one line what the run does.
Exit codes: 0 answered; 1 the run did not answer in time; 2 no running session, or one whose
protocol takes no pause (one line); 130 interrupted.
"""

from __future__ import annotations

import time
from pathlib import Path

import click

from rig.cli.stopping import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE

__all__ = ["pause", "resume"]

_OUT = click.option(
    "--out",
    "out_dir",
    metavar="DIR",
    default="sessions",
    show_default=True,
    help="The directory the run writes its session to (rig run --out).",
)
_TIMEOUT = click.option(
    "--timeout",
    "timeout_s",
    type=click.FloatRange(0.1, 60.0),
    default=5.0,
    show_default=True,
    help="Seconds to wait for the run's answer.",
)


def _ask(what: str, out_dir: str, session: str | None, timeout_s: float) -> int:
    from rig.run.control import ControlError, _read_json, send_request

    want = "suspended" if what == "pause" else "running"
    t0 = time.monotonic()
    try:
        run = send_request(Path(out_dir), what, session, timeout_s)
    except KeyboardInterrupt:
        click.echo(f"error: rig {what}: interrupted before the run answered", err=True)
        return EXIT_INTERRUPTED
    except ControlError as e:
        no_run = str(e).startswith("no running") or " sessions are running" in str(e)
        no_run = no_run or "takes no pause" in str(e)
        click.echo(f"error: rig {what}: {e}", err=True)
        return EXIT_USAGE if no_run else EXIT_FAILED
    # answered: the run acts at its next check (a step's prompts, or its end, come first)
    state, cause = run.state, run.cause
    while state != want and time.monotonic() - t0 < timeout_s:
        time.sleep(0.05)
        d = _read_json(run.control)
        if d is None:
            break
        state, cause = str(d.get("state", "")), str(d.get("cause", ""))
    name = run.session.name
    if state == "suspended":
        click.echo(f"{name}: suspended ({cause}); `rig resume` re-runs the step from its settle")
    elif what == "pause":
        click.echo(f"{name}: pause asked; the run suspends at its next step that may be")
    else:
        click.echo(f"{name}: running; a suspended step is re-run from its settle")
    return EXIT_OK


@click.command("pause")
@click.argument("session", required=False, metavar="[SESSION]")
@_OUT
@_TIMEOUT
def pause(session: str | None, out_dir: str, timeout_s: float) -> None:
    """Suspend the running session's step: the drive held, acquisition going on.

    SESSION: the session file's name, if more than one run writes to DIR."""
    raise SystemExit(_ask("pause", out_dir, session, timeout_s))


@click.command("resume")
@click.argument("session", required=False, metavar="[SESSION]")
@_OUT
@_TIMEOUT
def resume(session: str | None, out_dir: str, timeout_s: float) -> None:
    """Resume a paused run: its step is re-run from its settle (once no other suspender holds).

    SESSION: the session file's name, if more than one run writes to DIR."""
    raise SystemExit(_ask("resume", out_dir, session, timeout_s))
