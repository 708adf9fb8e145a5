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
def devices(rig_file, as_json):
    """Connect to every instrument; print identity, state and a few live readings with units.

    Ctrl-C or SIGTERM at any moment: the rig (if connected) is closed, exit 130."""
    from rig.cli.stopping import EXIT_INTERRUPTED, SetupInterrupted, StopSignals, exit_command

    stop = StopSignals().install()
    try:
        _devices(rig_file, as_json)
    except SetupInterrupted:
        click.echo(f"aborted: {stop.reason}; nothing was changed", err=True)
        stop.restore()
        exit_command(EXIT_INTERRUPTED)
    finally:
        stop.restore()


def _devices(rig_file, as_json):
    from drivers.core.errors import InstrumentError
    from drivers.bench.rig import Rig
    from drivers.bench.rigfile import RigFileError

    from rig.cli import RigUsageError

    try:
        from drivers.bench.rigfile import load_rig

        if load_rig(rig_file)[0].simulated:  # the simulated plant's model, announced
            from rig.cli.model import ensure_model_compiled

            ensure_model_compiled()
        rig = Rig.open(rig_file)
    except RigFileError as e:
        raise RigUsageError(str(e)) from None
    except InstrumentError as e:
        raise click.ClickException(f"cannot connect the rig: {e}") from None
    with rig:
        try:
            st = rig.status()
        except InstrumentError as e:
            raise click.ClickException(f"reading the instruments failed: {e}") from None
        st["rig"] = {"name": rig.config.name, "file": str(rig.rig_path), "simulated": rig.simulated}
        if as_json:
            click.echo(json.dumps(st, default=float))
            return
        g, a, f, c = st["generator"], st["amplifier"], st["flowmeter"], st["can"]
        click.echo(
            f"rig: {rig.config.name} ({'simulated' if rig.simulated else 'hardware'}; {rig.rig_path})"
        )
        click.echo(f"signal generator  {g['identity']}")
        click.echo(
            f"    output {'ON' if g['output_on'] else 'off'}, {g['function']} "
            f"{g['frequency_hz']:g} Hz, {g['vpp_v']:g} Vpp, offset {g['offset_v']:g} V"
        )
        click.echo(f"power amplifier   {a['identity']}")
        click.echo(
            f"    output {'ON' if a['enabled'] else 'off'}, input {a['input'] or 'none'}, gain "
            f"{a['gain']:g} (rig file), faults: {', '.join(a['faults']) or 'none'}, heat sink "
            f"{a['temperature_c']:g} °C; coil current {a['current_a']:.4f} A, voltage "
            f"{a['voltage_v']:.3f} V (monitor outputs, CAN)"
        )
        click.echo(f"flow meter        {f['identity']}")
        click.echo(f"    flow {f['flow_lpm']:.4f} L/min, totaliser {f['total_l']:.4f} L")
        click.echo(f"CAN bus           load {c['bus_load']:.1%} at {c['sync_hz']:g} Hz SYNC")
        units = rig.channels
        for nid, n in c["nodes"].items():
            vals = ", ".join(f"{ch} {v:.6g} {units.get(ch, '')}" for ch, v in n["readings"].items())
            click.echo(f"    node {nid}: {vals}")
