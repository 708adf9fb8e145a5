"""`rig export SESSION.h5 --format mdf4|tdms|csv|parquet`: a session for the tools test engineers
use (rig/offline/export.py; docs/export.md)."""

from __future__ import annotations

import time

import click

from rig.cli.catalog import catalog_query_options
from rig.cli.errors import RigUsageError


@click.command()
@click.argument(
    "session_path", metavar="SESSION.h5", required=False, type=click.Path(dir_okay=False)
)
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["mdf4", "tdms", "csv", "parquet"]),
    required=True,
    help="ASAM MDF4 (asammdf, CANape, MATLAB mdfRead), NI TDMS "
    "(DIAdem, LabVIEW, npTDMS), or one CSV / parquet table per "
    "sample rate.",
)
@click.option(
    "--out",
    "out",
    type=click.Path(dir_okay=False),
    default=None,
    help="The file (default: beside the session, .mf4 / .tdms); for csv and parquet "
    "each table goes to OUT's name plus _<table>.",
)
@click.option(
    "--steps",
    "steps",
    metavar="I,J-K",
    default=None,
    help="Steps to export, e.g. 0,2,5-7 (default: every step with data).",
)
@click.option(
    "--kinds",
    "kinds",
    metavar="KIND[,KIND]",
    default="measured,model,residual",
    show_default=True,
    help="measured, model (the live twin's predictions), residual.",
)
@catalog_query_options("session_path", one=True)
def export(session_path, fmt, out, steps, kinds):
    """Export a recorded session (also one left by a crash, which the file then says).

    MDF4: one channel group per kind and acquisition (the CAN sensors on the SYNC, the coil
    current and voltage from the analog-input node, the flow meter's polls, the twin) with its
    time master; every channel with its unit, comment and source; step boundaries as events;
    the protocol, rig file, parameters and provenance attached. TDMS: a group per step and kind,
    unit_string, wf_increment where the sampling is uniform, provenance as file properties.

    Example: rig export sessions/x.h5 --format mdf4 --out x.mf4; or the one session a catalog
    query finds: rig export --catalog URL --where "..." --format csv --out x (default --out:
    the session file's name in the current folder)
    """
    from rig.offline import export as E
    from rig.session import SessionFileError

    t0 = time.perf_counter()
    try:
        sel = E.parse_steps(steps)
        kind_sel = E.parse_kinds(kinds)
        data, paths = E.export_session(session_path, fmt, out, sel, kind_sel)
    except (E.ExportError, SessionFileError) as e:  # a damaged chunk found mid-read: one line
        raise RigUsageError(str(e)) from None
    dt = time.perf_counter() - t0
    n = sum(c.value.size for g in data.groups for c in g.channels)
    note = f"  (CRASHED session: {data.reason})" if data.crashed else ""
    click.echo(
        f"{data.path.name}: {len(data.steps)} steps, {len(data.groups)} channel groups, "
        f"{n} samples -> {fmt} in {dt:.2f} s{note}"
    )
    for p in paths:
        click.echo(f"  {p}  ({p.stat().st_size / 1e6:.2f} MB)")
