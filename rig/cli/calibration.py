"""The calibration expiry rule of `rig check` and `rig run` (docs/hardware.md): a channel whose
calibration is past due is refused, one line per channel, exit 2, before anything connects;
`--allow-expired-calibration` lets it run, said on the terminal and recorded in the session."""

from __future__ import annotations

from typing import TYPE_CHECKING

import click

if TYPE_CHECKING:
    from drivers.bench.rigfile import RigConfig

#: the flag's name on both commands, and the session attribute that records it
FLAG = "allow_expired_calibration"

allow_expired_option = click.option(
    "--allow-expired-calibration",
    FLAG,
    is_flag=True,
    help="Run although a channel's calibration is past due (the session records it).",
)


def allowed() -> bool:
    """Whether the running command was given --allow-expired-calibration."""
    ctx = click.get_current_context(silent=True)
    return bool(ctx is not None and ctx.params.get(FLAG, False))


def refuse_expired(config: RigConfig, allow: bool) -> None:
    """Past-due calibrations: one line each on stderr, then exit 2 unless `allow` (then each
    line is a warning and the command goes on)."""
    from drivers.bench.calibration import expired

    late = expired(config)
    if not late:
        return
    if allow:
        for e in late:
            click.echo(
                f"warning: calibration of {e.channel} expired on {e.due.isoformat()} "
                f"(certificate {e.certificate or 'not given'}): allowed by "
                f"--allow-expired-calibration, recorded in the session",
                err=True,
            )
        return
    for e in late:
        click.echo(f"error: {e.refusal()}", err=True)
    raise SystemExit(2)


def session_attrs(allow: bool) -> dict[str, object]:
    """What `rig run` adds to the session's attributes for the flag."""
    return {FLAG: True} if allow else {}
