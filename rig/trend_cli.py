"""`rig trend SESSIONS... --params NAME[,NAME]`: the actuator's health across sessions (rig/trend.py)."""
from __future__ import annotations

import click


@click.command()
def trend():
    """(not yet)"""
    raise click.ClickException("rig trend: not implemented yet")
