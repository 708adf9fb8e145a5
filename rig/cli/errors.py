"""Errors the `rig` command turns into messages."""

import click


class RigUsageError(click.ClickException):
    """Bad input (a parameter, a protocol, a rig file): message and exit code 2, no traceback."""

    exit_code = 2
