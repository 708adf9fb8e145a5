"""`rig devices`: connect to every instrument and show identity, state and live readings."""

from __future__ import annotations

import json

import click


@click.command()
@click.option(
    "--rig",
    "rig_file",
    type=click.Path(dir_okay=False),
    help="Rig file (default: the built-in simulated rig).",
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@click.option(
    "--check",
    is_flag=True,
    help="Also run the commissioning checks (drive off, then a one-second low-level probe: "
    "docs/hardware.md); a failed one: exit 3.",
)
def devices(rig_file, as_json, check):
    """Connect to every instrument; print identity, state and a few live readings with units.

    Ctrl-C or SIGTERM at any moment: the rig (if connected) is closed, exit 130 (SIGHUP: 129)."""
    from rig.cli.stopping import SetupInterrupted, CommandSignals, exit_command

    stop = CommandSignals().install()
    try:
        _devices(rig_file, as_json, check)
    except SetupInterrupted:
        click.echo(f"aborted: {stop.reason}; nothing was changed", err=True)
        stop.restore()
        exit_command(stop.exit_code)
    finally:
        stop.restore()


def _devices(rig_file, as_json, check=False):
    from drivers.core.errors import InstrumentError
    from drivers.bench.rig import Rig
    from drivers.bench.rigfile import RigFileError

    from rig.cli import RigUsageError

    try:
        from drivers.bench.rigfile import load_rig

        if check or load_rig(rig_file)[0].simulated:  # the model (plant, probe), announced
            from rig.cli.model_compile import ensure_model_compiled

            ensure_model_compiled()
        rig = Rig.open(rig_file, safe_if_failed=False)  # (it only looks: nothing is changed)
    except RigFileError as e:
        raise RigUsageError(str(e)) from None
    except InstrumentError as e:
        raise click.ClickException(f"cannot connect the rig: {e}") from None
    with rig:
        try:
            status = rig.status()
            st = status.to_json()
            described = rig.describe()  # read once: the JSON and the lines below both show it
            st["describe"] = {n: [r._asdict() for r in rows] for n, rows in described.items()}
        except InstrumentError as e:
            raise click.ClickException(f"reading the instruments failed: {e}") from None
        st["rig"] = {"name": rig.config.name, "file": str(rig.rig_path), "simulated": rig.simulated}
        st["calibrations"] = _calibration_json(rig.config)
        verdict = _check(rig) if check else None
        if verdict is not None:
            st["commissioning"] = verdict[1]
            st["commissioning_notes"] = verdict[3]
        if as_json:
            click.echo(json.dumps(st, default=float))
            return
        click.echo(
            f"rig: {rig.config.name} ({'simulated' if rig.simulated else 'hardware'}; {rig.rig_path})"
        )
        _print_instruments(rig, described)
        c = status.can
        click.echo(f"CAN bus           load {c.bus_load:.1%} at {c.sync_hz:g} Hz SYNC")
        _print_calibrations(rig.config)
        if verdict is not None:
            for line in verdict[0]:
                click.echo(line)
    if verdict is not None and verdict[2]:
        from rig.cli.stopping import exit_command

        click.echo(f"refused: {verdict[2]}", err=True)
        exit_command(3)


def _calibration_json(config) -> dict[str, dict[str, str]]:
    from drivers.bench.calibration import due_rows

    return {ch: {"due": text, "warning": warn} for ch, text, warn in due_rows(config)}


def _print_calibrations(config) -> None:
    """A row per calibrated channel with its due date; a warning within 30 days or past due."""
    from drivers.bench.calibration import due_rows

    rows = due_rows(config)
    if not rows:
        click.echo("calibration       none in the rig file")
    for ch, text, _warn in rows:
        click.echo(f"calibration {ch:<5s} {text}")
    for _ch, _text, warn in rows:
        if warn:
            click.echo(f"warning: {warn}", err=True)


def _check(rig) -> tuple[list[str], list[dict], str, list[str]]:
    """The commissioning checks (rig.run.probe): (lines, rows, the refusal's line or "", the
    notes: a probe not judged)."""
    from drivers.core.errors import InstrumentError
    from rig.run.probe import check_rig, rig_limits
    from rig.run.results import Trip

    try:
        res = check_rig(rig, rig_limits(rig))
    except (InstrumentError, Trip, RuntimeError) as e:  # (the rig put in its safe state)
        raise click.ClickException(f"commissioning checks stopped: {e}") from None
    lines = [
        f"check {c.name:<14} {'pass' if c.ok else 'FAIL'}  {c.instrument}: {c.detail}"
        for c in res.checks
    ]
    lines += [
        f"check {n:<14} off   (checks.{n} in the rig file)"
        for n, e in res.effects.items()
        if e == "off"
    ]
    lines += [f"note: {line}" for line in res.notes]  # (a probe not judged: no check for it)
    rows = [
        {k: (v.decode() if isinstance(v, bytes) else v) for k, v in r.items()} for r in res.rows()
    ]
    return lines, rows, res.refusal.line() if res.refusal else "", list(res.notes)


def _row_text(value: object, units: str) -> str:
    if isinstance(value, bool):
        return "ON" if value else "off"
    text = f"{value:.6g}" if isinstance(value, float) else str(value)
    return f"{text} {units}".rstrip()


def _print_instruments(rig, described) -> None:
    """One line per instrument (its name and identity), then its rows: a loop over the rig's
    instruments, each as its Instrument.describe() gave it (name, value, units), read once
    inside the command's InstrumentError guard (an SDO without an answer is one line)."""
    idents = rig.identities()
    for name in described:
        ident = idents.get(name) or next(
            (f"{k.split(' (')[0]}: {v}" for k, v in idents.items() if k.endswith(f"({name})")), ""
        )
        click.echo(f"{name:<17s} {ident}")
        rows = ", ".join(f"{r.name} {_row_text(r.value, r.units)}" for r in described[name])
        click.echo(f"    {rows}")
