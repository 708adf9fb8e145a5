"""Out of range is not "no reading": a pressure the transmitter reports beyond its measuring range
trips at that sample (rig.run.safety.Monitor runs this beside `over_limit`).

Where a block marks samples out of range (`Block.out_of_range`, set by the CAN master from the
transmitter's own over-/under-range status or from the rig file's `channels.<p>.range_mpa`):

* **over range** (+1) on a pressure channel is an *over-pressure*, at once: the pressure is at
  least the range's high end, above which nothing is known, so it cannot be shown to be below
  `max_pressure`. The message names the channel, the reading the transmitter reported (or
  "beyond range" where it gave none), the range and the limit.
* **under range** (-1) on a pressure channel is a *sensor fault*, at once: a gauge reading below
  the transmitter's low end (a rig file's low end is at least -0.1 MPa, the vacuum) is a broken
  element or wiring, and a broken transmitter cannot be trusted to see an over-pressure. A line
  that really goes below a transmitter's low end (suction below 0 bar on a 0..X bar transmitter)
  needs a compound-range (-1..X bar) transmitter.

A sample the transmitter flags as faulty (CiA 404 status b0) stays what it was: not valid, and
the channel's silence check (`sensor_timeout_s`) trips if no valid sample follows.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import numpy as np

from drivers.core.blocks import Block
from drivers.bench.rigfile import RigConfig
from model.units import MPA_TO_PA
from rig.run.acquisition import Channel
from rig.protocol.limits import LimitsInForce
from rig.run.results import Trip

__all__ = ["range_trip", "earliest", "range_text"]


def range_text(r: tuple[float, float] | None) -> str:
    """'sensor range -0.1..10 MPa' (r in Pa), or that the rig file gives none."""
    if r is None:
        return "sensor range not in the rig file"
    return f"sensor range {r[0] / MPA_TO_PA:g}..{r[1] / MPA_TO_PA:g} MPa"


def _first(
    blocks: Iterable[Block], channel: Callable[[str, str], Channel]
) -> tuple[float, Channel, int, float] | None:
    """The earliest out-of-range sample of a pressure channel: (t, channel, +1/-1, reading)."""
    best: tuple[float, Channel, int, float] | None = None
    for b in blocks:
        if b.out_of_range is None or b.reported is None or not len(b.t_s):
            continue
        c = channel(b.channel, b.units)
        if c.kind != "pressure":
            continue
        hit = b.out_of_range != 0
        if hit.any():
            k = int(np.argmax(hit))
            if best is None or b.t_s[k] < best[0]:
                best = (float(b.t_s[k]), c, int(b.out_of_range[k]), float(b.reported[k]))
    return best


def range_trip(
    blocks: Iterable[Block],
    channel: Callable[[str, str], Channel],
    limits: LimitsInForce,
    config: RigConfig,
) -> Trip | None:
    """The earliest pressure sample reported out of range in these blocks, as a Trip (see the
    module docstring). channel(name, units): as for `rig.run.safety.over_limit`."""
    hit = _first(blocks, channel)
    if hit is None:
        return None
    t, c, sign, x = hit
    rng = range_text(config.range_pa_of(c.name))
    reading = f"{x / MPA_TO_PA:.4g} MPa" if math.isfinite(x) else "beyond range"
    src = limits.source.get("max_pressure_pa", "")
    if sign > 0:
        msg = (
            f"over-pressure: {c.name}: {reading} reported over range ({rng}; max_pressure "
            f"{c.limit / MPA_TO_PA:g} MPa ({src})) at t = {t:.4f} s"
        )
        value = x if math.isfinite(x) else math.inf
        return Trip(
            "over-pressure", msg, channel=c.name, value=value, limit=c.limit, units="Pa", t_s=t
        )
    msg = (
        f"sensor fault: {c.name}: {reading} reported under range ({rng}): a broken "
        f"transmitter or its wiring; the pressure cannot be checked against max_pressure "
        f"{c.limit / MPA_TO_PA:g} MPa at t = {t:.4f} s"
    )
    value = x if math.isfinite(x) else -math.inf
    return Trip("sensor fault", msg, channel=c.name, value=value, limit=c.limit, units="Pa", t_s=t)


def earliest(*trips: Trip | None) -> Trip | None:
    """The trip at the earliest sample of those found (None if none)."""
    found = [t for t in trips if t is not None]
    return min(found, key=lambda t: t.t_s) if found else None
