"""`--rerun-rate HZ|full` of `rig run` and `rig replay`: the rerun stream's rate
(rig/live/stream_envelope.py). A number: each series as its min/max envelope in bins of 1/HZ s of
rig time (at most 2 x HZ points a second per series, every spike kept); full: every sample. The
HDF5 session keeps every sample either way."""

from __future__ import annotations

from typing import Callable, TypeVar

import click

#: the default rate (rig.live.stream_envelope.DEFAULT_RATE_HZ; not imported here: numpy would
#: load with `rig --help`); tests/rig/cli/test_rerun_rate.py checks they agree
DEFAULT_HZ = 20.0
_META = "rig.rerun_rate_hz"
#: a command's function, as click's decorators take and give it back
F = TypeVar("F", bound=Callable[..., object])


def _parse(ctx: click.Context, param: click.Parameter, value: str) -> float | None:
    from rig.live.stream_envelope import parse_rate

    try:
        hz = parse_rate(value)
    except ValueError as e:
        raise click.BadParameter(str(e), ctx=ctx, param=param) from None
    ctx.meta[_META] = hz
    return hz


def rerun_rate_hz() -> float | None:
    """The running command's --rerun-rate: Hz, or None for full (DEFAULT_HZ outside one)."""
    ctx = click.get_current_context(silent=True)
    return DEFAULT_HZ if ctx is None else ctx.meta.get(_META, DEFAULT_HZ)


def rerun_rate_option(f: F) -> F:
    """The option (not a parameter of the command: read with `rerun_rate_hz()`)."""
    return click.option(
        "--rerun-rate",
        "rerun_rate",
        default=f"{DEFAULT_HZ:g}",
        show_default=True,
        metavar="HZ|full",
        callback=_parse,
        expose_value=False,
        help="The rerun stream's rate: each series as its min/max envelope in bins of 1/HZ s "
        "(at most 2 x HZ points a second, every spike kept; the saved .rrd ~30 kB per second "
        "of rig time), or full: every sample (~400 kB/s). The session keeps every sample.",
    )(f)
